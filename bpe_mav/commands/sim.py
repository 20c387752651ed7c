"""`bpe-mav sim`: the multi-vehicle MAVLink simulator."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from bpe_mav.commands.args import (add_impairment_flags, base_port, gcs_port, link_spec, live_address, non_negative, offsets, plan_only, port, port_block, unix_us,
                                   positive, response_model, write_json)
from bpe_mav.config import load_scenario
from bpe_mav.errors import ConfigError
from bpe_mav.scenario import Scenario, grid_scenario

log = logging.getLogger("bpe_mav")


def cmd_sim(args: argparse.Namespace) -> int:
    import time

    from bpe_mav.sim.server import SimConfig

    from bpe_mav.mavlink.codec import load_key

    epoch = args.epoch_us if args.epoch_us is not None else int(time.time()) * 1_000_000
    key = load_key(args.key_file) if args.key_file else None
    if args.plan is not None:
        plan = plan_only(args, "sim", {"epoch_us", "mission_start_us", "record", "key_file", "stats", "live", "controller_host"})
        scenario = plan.scenario()
        cfg = plan.sim_config(scenario, epoch_unix_us=epoch, signing_key=key,
                              mission_start_unix_us=args.mission_start_us if args.mission_start_us is not None else epoch)
        if args.controller_host != "127.0.0.1":  # the run's controllers on other hosts (run --scheduler)
            from dataclasses import replace

            cfg = replace(cfg, controller_host=args.controller_host)
        return _simulate(scenario, cfg, args)
    if (args.config is None) == (args.count is None):
        raise ConfigError("give a scenario file or --count N (not both)")
    if args.count is not None:  # before the swarm is made: a port and a socket a vehicle
        port_block("--base-port", args.base_port, max(args.count, 1))
    scenario = load_scenario(args.config) if args.config is not None else grid_scenario(args.count)
    port_block("--base-port", args.base_port, scenario.n)
    vehicles = range(args.base_port, args.base_port + scenario.n)
    if args.gcs_port and args.gcs_port in vehicles:
        raise ConfigError(f"--gcs-port {args.gcs_port}: inside the vehicles' ports {vehicles.start}-{vehicles.stop - 1} "
                          "(--base-port); give another, or 0 for none")
    gcs = gcs_port(args.gcs_port, vehicles)
    cfg = SimConfig(
        flavour=args.flavour, start=args.start, lockstep=args.lockstep, speedup=args.speedup or 1.0,
        rate_hz=args.rate, duration_s=args.duration, base_port=args.base_port,
        controller_host=args.controller_host, gcs_host=args.gcs_host, gcs_port=gcs,
        epoch_unix_us=epoch, mission_start_unix_us=args.mission_start_us if args.mission_start_us is not None else epoch,
        ready_s=args.ready_s,
        progress_every_s=args.progress or None,
    )
    from dataclasses import replace

    from bpe_mav.config import response_model

    cfg = replace(cfg, impairment=link_spec(args, scenario), signing_key=key,
                  response=response_model(args.response or scenario.vehicle.response, args.flavour), clock_offsets_s=args.clock_offsets or ())
    return _simulate(scenario, cfg, args)


def _simulate(scenario: Scenario, cfg, args: argparse.Namespace) -> int:
    from dataclasses import replace

    from bpe_mav.launcher import start_live, stop_live
    from bpe_mav.live import FLUSH_S
    from bpe_mav.sim.server import Simulator, install_signal_handlers

    live = None
    if args.live is not None:
        if args.record is None:
            raise ConfigError(f"--live {args.live}: give --record PATH too (the live view follows the recording)")
        live = start_live([args.record], args.live, scenario.n, progress=lambda line: print(line, flush=True))
        cfg = replace(cfg, record_flush_s=FLUSH_S["sim"])
    try:
        sim = Simulator(scenario, cfg, record=args.record)
        install_signal_handlers(sim)
        mode = "lockstep" if cfg.lockstep else f"real time x{cfg.speedup:g}"
        log.info("sim: %d %s vehicles (%s start), %s, frames at %g Hz, streaming to %s:%d+i, GCS %s",
                 scenario.n, cfg.flavour, cfg.start, mode, 1.0 / sim.dt, cfg.controller_host, cfg.base_port,
                 f"{cfg.gcs_host}:{cfg.gcs_port}" if cfg.gcs_port else "off")
        frames = sim.run()
    finally:
        stop_live(live)
    log.info("sim: stopped after %d frames (%.2f s simulated)", frames, frames * sim.dt)
    if args.stats:
        write_json(args.stats, sim.stats())
    return 0


def add(sub) -> None:
    p = sub.add_parser("sim", help="the multi-vehicle MAVLink simulator (PX4 or ArduPilot flavour)",
                       description="Point-mass vehicles that speak MAVLink over UDP like SITL autopilots: vehicle i streams to P+i and "
                                   "takes SET_POSITION_TARGET_LOCAL_NED there; a ground-station stream of every vehicle goes to the GCS port. "
                                   "Real time (--speedup) or lockstep with the controllers.")
    p.add_argument("config", type=Path, nargs="?", help="scenario TOML file, or a shipped scenario's name (bpe-mav scenarios)")
    p.add_argument("--count", type=int, metavar="N", help="instead of a scenario: N vehicles on a 5 m grid")
    p.add_argument("--plan", type=Path, metavar="PLAN", help="instead of a scenario and settings: those of a run's plan.json "
                   "(run writes it and starts its simulator so; --epoch-us, --mission-start-us, --record, --key-file, --stats still apply)")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4", help="which autopilot the vehicles behave like: modes, bring-up, streams (default px4)")
    p.add_argument("--start", choices=("paper", "ground"), default="paper", help="paper: armed, airborne, in offboard mode at the initial positions; ground: disarmed at home")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true", help="advance a frame only when every participating vehicle answered")
    clock.add_argument("--speedup", type=positive, metavar="K", help="real time times K (default 1)")
    p.add_argument("--rate", type=positive, metavar="HZ", help="frame rate (default: the scenario's control rate)")
    p.add_argument("--duration", type=positive, metavar="S", help="stop after S simulated seconds (default: run until Ctrl-C)")
    p.add_argument("--base-port", type=base_port, default=14540, metavar="P", help="vehicle i streams to P+i (default 14540)")
    p.add_argument("--controller-host", default="127.0.0.1", metavar="HOST", help="where the controllers listen: one host, or one per vehicle, comma-separated (default 127.0.0.1)")
    p.add_argument("--gcs-host", default="127.0.0.1", metavar="HOST", help="where the ground-station stream goes (default 127.0.0.1)")
    p.add_argument("--gcs-port", type=port, metavar="P", help="ground-station stream of every vehicle (0: off; default 14550, "
                   "unless the vehicles' ports reach it)")
    p.add_argument("--epoch-us", type=unix_us, metavar="US", help="Unix time of frame 0 in microseconds (default: now)")
    p.add_argument("--mission-start-us", type=unix_us, metavar="US", help="mission start, recorded so analyses use mission time (default: frame 0)")
    p.add_argument("--ready-s", type=non_negative, metavar="S", help="seconds until arming is allowed (default: ArduPilot 40, PX4 5)")
    p.add_argument("--response", type=response_model, metavar="MODEL", help="how the vehicles follow targets: ideal, arducopter, px4-sih or an 'identify --model' .json (default: the scenario's [vehicle] response; 'autopilot' there: the flavour's)")
    p.add_argument("--clock-offsets", type=offsets, metavar="S1,S2,...", help="seconds added to each vehicle's GPS clock (SYSTEM_TIME), one per vehicle: SITL instances started one after another disagree by up to 0.7 s")
    p.add_argument("--record", type=Path, metavar="PATH", help="write ground truth to this MCAP file")
    p.add_argument("--live", type=live_address, metavar="[HOST:]PORT", help="with --record: serve the vehicles to Foxglove as they fly "
                   "(a Foxglove WebSocket on 127.0.0.1 unless a host is given; port 0: a free one)")
    p.add_argument("--progress", type=non_negative, default=10.0, metavar="S", help="print a progress line every S simulated seconds (default 10; 0: none)")
    p.add_argument("--key-file", type=Path, metavar="PATH", help="MAVLink 2 signing key (64 hex digits): sign everything, accept only signed input")
    p.add_argument("--stats", type=Path, metavar="PATH", help="write the final counters and timing as JSON")
    add_impairment_flags(p)
    p.set_defaults(func=cmd_sim)

