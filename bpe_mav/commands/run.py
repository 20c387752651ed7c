"""`bpe-mav run`: a scenario flown through MAVLink, from its plan (bpe_mav/plan.py)."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from bpe_mav.commands.args import (MAX_SYSID, add_impairment_flags, add_vehicle_flags, base_port, gcs_port, impairment_given, link_spec,
                                   live_address, non_negative, offsets, pack, port, port_block, positive, write_json)
from bpe_mav.commands.simulate import print_summary, warn_if_unstable, warn_rejected
from bpe_mav.resources import require_offline_memory
from bpe_mav.config import load_scenario
from bpe_mav.errors import ConfigError
from bpe_mav.formation.metrics import linearised_rate
from bpe_mav.launcher import busy_port, run_ports
from bpe_mav.plan import PACK_AUTO_FROM, PACK_AUTO_PROCESSES


PLAN_FLAGS_ALLOWED = {"plan", "out", "overwrite", "live", "scheduler", "command", "func"}  # what run --plan may be given besides the plan


def _sitl_spec(args: argparse.Namespace):
    """The firmware flown (bpe_mav/plan.py: SitlSpec), located; the flags that do not apply
    to real firmware refused."""
    from bpe_mav.plan import SitlSpec
    from bpe_mav.sitl import Firmware

    if args.sitl_bin is None:
        raise ConfigError(f"--sitl {args.sitl}: give the firmware binary with --sitl-bin PATH")
    if args.lockstep:
        raise ConfigError("--lockstep: real firmware runs in its own time; use --speedup K (default 1)")
    for flag, value in (("--clock-offsets", args.clock_offsets),
                        ("--loss/--latency/--jitter/--duplicate/--reorder", impairment_given(args))):
        if value:
            raise ConfigError(f"{flag}: only for the built-in simulator (with --sitl the vehicles start on the ground and the link is real)")
    fw = Firmware.locate(args.sitl, args.sitl_bin, args.sitl_data)
    return SitlSpec(args.sitl, str(fw.binary), str(fw.data) if fw.data else None)


def run_plan(args: argparse.Namespace):
    """``run``'s command line resolved into the plan every process of the run starts from
    (bpe_mav/plan.py); the ports taken are checked free, or moved to a free block."""
    from bpe_mav.plan import RunPlan, bringup_s, pack_size

    scenario = load_scenario(args.config)
    if scenario.n > MAX_SYSID:
        raise ConfigError(f"{args.config}: {scenario.n} vehicles; one controller per vehicle needs a MAVLink system id each (1-{MAX_SYSID})")
    sitl = _sitl_spec(args) if args.sitl else None
    if args.in_process:
        clash = [flag for flag, on in (("--sitl", args.sitl), ("--sign", args.sign), ("--restart", args.restart),
                                       ("--pack", args.pack != "auto")) if on]
        if clash:
            raise ConfigError(f"--in-process: not with {', '.join(clash)} (one process, no sockets to sign or restart)")
    taken: list[tuple[int, int]] = []
    for flag, given, default in (("--swarm-base-port", args.swarm_base_port, 15540), ("--base-port", args.base_port, 14540)):
        port_block(flag, given if given is not None else default, scenario.n)
    swarm_base = run_ports("--swarm-base-port", args.swarm_base_port, 15540, scenario.n, taken)
    if sitl is not None and sitl.autopilot == "px4":  # PX4 SITL's own offboard ports, which no other run may hold
        busy = busy_port(14540, scenario.n)
        if busy is not None:
            raise ConfigError(f"--sitl px4: UDP port {busy} of PX4 SITL's offboard ports 14540-{14540 + scenario.n - 1} is in use "
                              "(another run or simulator on the default ports?): stop it first")
        taken.append((14540, 14540 + scenario.n - 1))
    base = run_ports("--base-port", args.base_port, 14540, scenario.n, taken) if sitl is None else 14540
    flavour = args.sitl or args.flavour
    plan = RunPlan(
        scenario_toml=scenario.to_toml(), scenario_source=scenario.source,
        duration_s=args.duration if args.duration is not None else scenario.duration_s,
        lockstep=not args.speedup and sitl is None, speedup=args.speedup or 1.0, flavour=flavour,
        start="ground" if sitl else args.start,
        bringup_s=args.bringup if args.bringup is not None else bringup_s(flavour, args.start, sitl=sitl is not None),
        # real firmware: fly (and predict) the identified response of the firmware flown
        response=args.response if args.response is not None or sitl is None else "autopilot",
        command=args.command_path, lead_s=args.lead, stamp_bearings=not args.naive_bearings,
        impairment=link_spec(args, scenario), clock_offsets_s=tuple(args.clock_offsets or ()),
        hosting="in-process" if args.in_process else "processes", pack=pack_size(args.pack, scenario.n),
        base_port=base, swarm_base_port=swarm_base,
        gcs_port=None if args.in_process else gcs_port(args.gcs_port, range(base, base + scenario.n), range(swarm_base, swarm_base + scenario.n)),
        sign=args.sign, restart=args.restart, sitl=sitl, live=args.live)
    plan.check_ports(scenario.n)
    return plan


def _replayed_plan(args: argparse.Namespace):
    """``run --plan FILE``: the plan a run wrote, to fly again; any other setting given is
    refused (the plan holds them all); its ports, when taken now, moved to free ones."""
    from dataclasses import replace

    from bpe_mav.cli import build_parser
    from bpe_mav.plan import RunPlan

    if args.config is not None:
        raise ConfigError(f"--plan {args.plan}: the plan holds its scenario; give no CONFIG")
    defaults = vars(build_parser().parse_args(["run", "--plan", str(args.plan)]))
    given = sorted(k for k, v in vars(args).items() if k not in PLAN_FLAGS_ALLOWED and defaults.get(k) != v)
    if given:
        raise ConfigError(f"--plan {args.plan}: the plan holds every setting of the run; give only --out, --overwrite, --live and --scheduler "
                          f"(got --{given[0].replace('_', '-')})")
    plan = replace(RunPlan.read(args.plan), live=args.live)  # a live view is this run's, not the plan's
    if plan.hosting == "in-process" or plan.sitl is not None:
        return plan
    n = plan.scenario().n
    taken: list[tuple[int, int]] = []
    ports = {"swarm_base_port": run_ports("--swarm-base-port", None, plan.swarm_base_port, n, taken),
             "base_port": run_ports("--base-port", None, plan.base_port, n, taken)}
    plan = replace(plan, **ports)
    plan.check_ports(n)
    return plan


def cmd_run(args: argparse.Namespace) -> int:
    from bpe_mav.launcher import RunError, fly_plan, not_flown, port_lock, prepare_out

    if args.plan is None and args.config is None:
        raise ConfigError("give a scenario (CONFIG) or a run's plan (--plan runs/NAME/plan.json)")
    # the ports are chosen under a lock held until this run's processes hold them, so that two
    # runs started at once never choose the same free ports
    if args.scheduler is not None:
        clash = [flag for flag, on in (("--in-process", args.in_process), ("--sitl", args.sitl), ("--sign", args.sign),
                                       ("--restart", args.restart), ("--live", args.live)) if on]
        if clash:
            raise ConfigError(f"--scheduler: not with {', '.join(clash)} (the run's processes go to the cluster's workers)")
    client = None
    if args.scheduler is not None:  # before anything is written
        from bpe_mav.cluster import connect

        client = connect(args.scheduler)
    release_ports = port_lock()
    plan = _replayed_plan(args) if args.plan is not None else run_plan(args)
    scenario = plan.scenario()
    require_offline_memory(scenario, plan.duration_s, scenario.control.rate_hz, "run")  # its prediction, before anything starts
    out = prepare_out(args.out or Path("runs") / scenario.name, explicit=args.out is not None, overwrite=args.overwrite)
    warn_if_unstable(scenario, scenario.control.rate_hz)
    world = f"real {plan.flavour} SITL ({plan.sitl.binary})" if plan.sitl else f"{plan.flavour} vehicles"
    print(f"{scenario.name}: {scenario.n} {world}, {plan.mode}, {plan.duration_s:g} s"
          + (f" after {plan.bringup_s:g} s of bring-up" if plan.bringup_s else "") + f" -> {out}/")
    def terminated(*_: object) -> None:
        raise Terminated()

    signal.signal(signal.SIGTERM, terminated)  # the in-process swarm stops gracefully on it instead (launcher.fly_in_process)
    try:
        flown = fly_plan(plan, out, progress=lambda line: print(line, flush=True), ports_held=release_ports, client=client)
    except Terminated:
        print(f"bpe-mav run: stopped by SIGTERM: its processes stopped, the recordings so far kept in {out}/", file=sys.stderr)
        return 128 + signal.SIGTERM
    finally:
        if client is not None:
            client.close()
    truth, summary, predicted, delay, data = flown.truth, flown.summary, flown.predicted, flown.delay_s, flown.data
    speed = truth.t_s[-1] - truth.t_s[0]
    wall = data["wall_s"]
    rate = scenario.control.rate_hz
    print(f"MAVLink run ({wall:.1f} s wall, {speed / wall:.1f}x real time):")
    print_summary(summary, linearised_rate(scenario.graph(), scenario.motion(), scenario.control.kp))
    print(f"offline sampled law at {rate:g} Hz, {plan.flight(scenario).describe()}" + (f", {delay:g} s delay" if delay else "")
          + f": |delta| {predicted.delta_norm[-1]:.4g} m, |p~| {predicted.p_tilde_norm[-1]:.4g} m, "
          f"time to 1e-2 {f'{predicted.time_to_delta:.2f} s' if predicted.time_to_delta is not None else 'not reached'}")
    write_json(out / "summary.json", data)
    warn_rejected([(v["vehicle"], v.get("sim_setpoints_rejected", 0), v.get("sim_setpoints_applied", 0)) for v in data["vehicles"]])
    from bpe_mav.plots import plot_errors, plot_formation

    title = f"{scenario.name} (" + (f"{plan.flavour} SITL" if plan.sitl else "MAVLink") + f", {plan.mode})"
    keep = truth.t_s >= -1e-9
    plot_formation(out / "formation.png", truth.t_s[keep], truth.positions_m[keep], scenario.motion().positions(truth.t_s[keep]), scenario.edges, title=title)
    plot_errors(out / "errors.png", summary.t_s, summary.p_tilde_norm, summary.delta_norm, title=title,
                reference=(predicted.t_s, predicted.delta_norm, f"|delta| offline {rate:g} Hz"))
    print(f"wrote {out}/plan.json, summary.json, formation.png, errors.png and the MCAP files")
    why = not_flown(data, truth.frames)
    if why is not None:
        raise RunError(why)
    return 0


class Terminated(BaseException):
    """SIGTERM to run: its processes are stopped on the way out, as on Ctrl-C."""


def add(sub) -> None:
    p = sub.add_parser("run", help="fly a scenario through MAVLink: simulator + one controller per vehicle",
                       description="Starts the simulator (or, with --sitl, real firmware instances) and one controller process per "
                                   "vehicle, records everything to MCAP and writes summary.json and the plots, beside the offline prediction.")
    p.add_argument("config", type=Path, nargs="?", help="scenario TOML file, or a shipped scenario's name (bpe-mav scenarios)")
    p.add_argument("--plan", type=Path, metavar="PLAN", help="fly a run again from the plan.json it wrote (every setting in it; "
                   "only --out and --overwrite besides)")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true", help="deterministic, as fast as the processes answer (the default)")
    clock.add_argument("--speedup", type=positive, metavar="K", help="real time times K instead of lockstep")
    p.add_argument("--duration", type=positive, metavar="S", help="mission seconds (default: the scenario's)")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4", help="the simulator's autopilot flavour (default px4; --sitl sets it)")
    p.add_argument("--start", choices=("paper", "ground"), default="paper", help="paper: vehicles start flying at the initial positions; ground: arm and take off first")
    p.add_argument("--bringup", type=non_negative, metavar="S", help="seconds between the simulator's start and mission start (ground start default: ArduPilot 60, PX4 20; --sitl: ArduPilot 90, PX4 30)")
    p.add_argument("--out", type=Path, metavar="DIR", help="output directory (default runs/SCENARIO, or runs/SCENARIO-2, -3, ... when that holds an earlier run)")
    p.add_argument("--overwrite", action="store_true", help="with --out: replace the earlier run's files there (default: refuse)")
    p.add_argument("--base-port", type=base_port, metavar="P", help="vehicle i's link to its controller on UDP P+i (default 14540, or free ports if those are taken)")
    p.add_argument("--swarm-base-port", type=base_port, metavar="P", help="controller i hears its neighbours on UDP P+i (default 15540, or free ports if those are taken)")
    p.add_argument("--gcs-port", type=port, metavar="P", help="ground-station stream of every vehicle (0: off; default 14550, "
                   "unless the vehicles' or controllers' ports reach it)")
    p.add_argument("--sign", action="store_true", help="create a signing key in the output directory; every process signs and verifies")
    p.add_argument("--naive-bearings", action="store_true", help="controllers pair bearings with the current p*_ij (for comparison)")
    p.add_argument("--restart", action="store_true", help="start a controller that dies again (default: a death stops the run)")
    p.add_argument("--pack", type=pack, default="auto", metavar="K",
                   help=f"vehicles per controller process (default auto: 1 up to {PACK_AUTO_FROM - 1} vehicles, "
                        f"else {PACK_AUTO_PROCESSES} processes): one process wakes once per step for all its vehicles")
    p.add_argument("--in-process", action="store_true",
                   help="fly the simulator and every controller in this one process over in-memory links "
                        "(the same MAVLink bytes and recordings; no ground-station stream)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="place the simulator and the controller processes on the workers of the Dask cluster at ADDRESS (tcp://HOST:PORT): "
                        "the simulator on the first worker, the controllers (--pack K a process) on the others, MAVLink over UDP between them")
    p.add_argument("--live", type=live_address, metavar="[HOST:]PORT",
                   help="serve the run to Foxglove as it flies: a Foxglove WebSocket on 127.0.0.1 unless a host is given "
                        "(port 0: a free one); the address is printed. The layout: bpe-mav layout")
    p.add_argument("--clock-offsets", type=offsets, metavar="S1,S2,...", help="the simulated vehicles' GPS clocks this far apart (see sim --clock-offsets)")
    g = p.add_argument_group("real firmware in software-in-the-loop instead of the built-in simulator")
    g.add_argument("--sitl", choices=("ardupilot", "px4"), help="start one instance of this firmware per vehicle (homes below the initial positions, "
                   "sysid I, one shared start time), record their telemetry as ground truth; the vehicles start on the ground")
    g.add_argument("--sitl-bin", type=Path, metavar="PATH", help="the firmware's SITL binary: ArduPilot's build/sitl/bin/arducopter, PX4's build/px4_sitl_default/bin/px4")
    g.add_argument("--sitl-data", type=Path, metavar="PATH", help="ArduPilot: the parameter defaults file (default: Tools/autotest/default_params/copter.parm "
                   "of the binary's source tree); PX4: the build's etc/ folder (default: beside bin/)")
    add_vehicle_flags(p, default="the scenario's [vehicle] response; with --sitl, the autopilot's")
    add_impairment_flags(p)
    p.set_defaults(func=cmd_run)

