"""`bpe-mav controller`: one vehicle's controller (or several in one process)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from bpe_mav.commands.args import MAX_SYSID, add_vehicle_flags, base_port, plan_only, port_block, positive, unix_s, unix_us
from bpe_mav.config import load_scenario, response_files
from bpe_mav.errors import ConfigError

log = logging.getLogger("bpe_mav")


def cmd_controller(args: argparse.Namespace) -> int:
    import signal
    import time

    from bpe_mav.controller.core import ControllerConfig
    from bpe_mav.controller.host import Host, open_controller
    from bpe_mav.mavlink.codec import load_key

    plan = plan_only(args, "controller", {"record", "mission_start_us", "mission_start", "key_file", "swarm_hosts"}) if args.plan is not None else None
    if plan is None and args.config is None:
        raise ConfigError("give a scenario (CONFIG), or a run's plan (--plan)")
    scenario = plan.scenario() if plan is not None else load_scenario(args.config)
    vehicles = args.vehicle
    for flag, given in (("--link", args.link), ("--record", args.record)):
        if given and len(given) != len(vehicles):
            raise ConfigError(f"{flag}: {len(given)} given for {len(vehicles)} --vehicle (give one per vehicle, in order)")
    for v in vehicles:
        if v > MAX_SYSID:
            raise ConfigError(f"--vehicle {v}: MAVLink system ids go up to {MAX_SYSID}; a controller flies vehicles 1-{MAX_SYSID}")
    if len(set(vehicles)) != len(vehicles):
        raise ConfigError(f"--vehicle: {', '.join(map(str, vehicles))} names a vehicle twice")
    start = args.mission_start_us
    if start is None:
        if args.mission_start is None:
            raise ConfigError("give the shared mission start: --mission-start UNIX_SECONDS (the same on every vehicle)")
        start = int(round(args.mission_start * 1e6))
    port_block("--swarm-base-port", args.swarm_base_port, scenario.n)
    key = load_key(args.key_file) if args.key_file else None
    ctls = []
    try:
        for k, v in enumerate(vehicles):
            link = args.link[k] if args.link else f"udpin:0.0.0.0:{14540 + v - 1}"
            if plan is not None:
                cfg = plan.controller_config(v - 1, link=link, mission_start_unix_us=start, signing_key=key,
                                             swarm_hosts=tuple(args.swarm_hosts.split(",")) if args.swarm_hosts else ())
                ctls.append(open_controller(scenario, cfg, record=args.record[k] if args.record else None))
                continue
            cfg = ControllerConfig(response_files=response_files(args.response, scenario.vehicle.response),
                vehicle=v - 1, link=link,
                mission_start_unix_us=start, autopilot=args.autopilot, lockstep=args.lockstep,
                swarm_hosts=tuple(args.swarm_hosts.split(",")) if args.swarm_hosts else (),
                swarm_base_port=args.swarm_base_port, connect_timeout_s=args.connect_timeout,
                takeoff=not args.no_takeoff, signing_key=key,
                telemetry_rate_hz=args.telemetry_rate, stamp_bearings=not args.naive_bearings,
                response=args.response, command=args.command_path, lead_s=args.lead,
            )
            ctls.append(open_controller(scenario, cfg, record=args.record[k] if args.record else None))
    except BaseException:
        Host(ctls).close()
        raise
    host = Host(ctls)
    signal.signal(signal.SIGTERM, host.request_stop)
    signal.signal(signal.SIGINT, host.request_stop)
    t0 = time.monotonic()
    code = host.run()
    for h in ctls:
        st = h.core.stats()
        log.info("controller %d: %d commands in %.1f s, latency p50 %.2f ms p99 %.2f ms", h.core.sysid,
                 st["commands_sent"], time.monotonic() - t0, st["latency_p50_ms"], st["latency_p99_ms"])
    return code


def add(sub) -> None:
    p = sub.add_parser("controller", help="fly one vehicle (or several) with the bearing-only law",
                       description="One vehicle's controller: reads its own and its neighbours' positions, turns them into bearings, "
                                   "runs the law and sends targets, on a link to the built-in simulator, ArduPilot or PX4 (SITL or real). "
                                   "Repeat --vehicle (with a --link and a --record each) to fly several from one process. "
                                   "The vehicle response flown, unless --response says: against the built-in simulator (which "
                                   "says so in AUTOPILOT_VERSION) the scenario's [vehicle] response; against real firmware the "
                                   "response identified on that autopilot (px4-sih for PX4, arducopter for ArduPilot), whatever "
                                   "the scenario says.")
    p.add_argument("config", type=Path, nargs="?", help="scenario TOML file, or a shipped scenario's name (bpe-mav scenarios)")
    p.add_argument("--plan", type=Path, metavar="PLAN", help="instead of a scenario and settings: those of a run's plan.json "
                   "(run writes it and starts its controllers so; the vehicles, links, recordings, mission start and key still apply)")
    p.add_argument("--vehicle", type=int, required=True, action="append", metavar="I", help="vehicle number, 1-based (MAVLink sysid I); repeat for several")
    p.add_argument("--link", action="append", metavar="URL", help="connection string: udpin:0.0.0.0:14540 (PX4 SITL), tcp:127.0.0.1:5760 (ArduPilot SITL), udpout:, serial: (default udpin:0.0.0.0:14540+I-1); one per --vehicle")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), help="default: detect from HEARTBEAT")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--mission-start", type=unix_s, metavar="UNIX_S", help="Unix time of mission t = 0, the same on every vehicle")
    start.add_argument("--mission-start-us", type=unix_us, metavar="UNIX_US", help=argparse.SUPPRESS)
    p.add_argument("--lockstep", action="store_true", help="wait (bounded) for the neighbours' positions of the same instant")
    p.add_argument("--swarm-hosts", metavar="H1,H2,...", help="host of each vehicle's controller (default: all 127.0.0.1)")
    p.add_argument("--swarm-base-port", type=base_port, default=15540, metavar="P", help="controller j hears neighbours on P+j-1 (default 15540)")
    p.add_argument("--connect-timeout", type=positive, default=30.0, metavar="S", help="give up without a HEARTBEAT after S seconds (default 30)")
    p.add_argument("--no-takeoff", action="store_true", help="never arm or take off; only fly a vehicle already in GUIDED/OFFBOARD")
    p.add_argument("--record", type=Path, action="append", metavar="PATH", help="write this controller's MCAP file; one per --vehicle")
    p.add_argument("--key-file", type=Path, metavar="PATH", help="MAVLink 2 signing key (64 hex digits)")
    p.add_argument("--telemetry-rate", type=positive, metavar="HZ", help="position stream rate to ask for (default: the control rate; steps stay at the control rate)")
    p.add_argument("--naive-bearings", action="store_true", help="pair each bearing with p*_ij at the command's time instead of the bearing's (the paper's law used naively; for comparison)")
    add_vehicle_flags(p, default="the scenario's [vehicle] response on the built-in simulator, the autopilot's on real firmware")
    p.set_defaults(func=cmd_controller)

