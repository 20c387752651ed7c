"""The ``bpe-mav`` command line: wiring only (parse, load, build, run, exit code)."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from bpe_mav import __version__
from bpe_mav.config import load_scenario
from bpe_mav.errors import BpeMavError, ConfigError
from bpe_mav.formation.excitation import ExcitationReport, desired_excitation
from bpe_mav.formation.metrics import Summary, linearised_rate, summarize
from bpe_mav.formation.scenario import Scenario, grid_scenario
from bpe_mav.formation.simulate import simulate_continuous, simulate_sampled
from bpe_mav.plan import PACK_AUTO_FROM, PACK_AUTO_PROCESSES
from bpe_mav.report import summary_json

log = logging.getLogger("bpe_mav")


def _positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not x > 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return x


def _non_negative(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not x >= 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a non-negative number, got {text!r}")
    return x


def _write_json(path: Path, data: dict) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write: {exc}") from None


# check lists every edge's margin up to this many edges, then the smallest ones.
EDGES_LISTED = 20


def _edge_label(scenario: Scenario, k: int) -> str:
    i, j = scenario.edges[k]
    return f"{i + 1}-{j + 1}"


# ---------------------------------------------------------------- check


def excitation_json(scenario: Scenario, report: ExcitationReport) -> dict:
    return {
        "scenario": scenario.name,
        "bpe": report.bpe,
        "window_s": report.window_s,
        "mu": report.mu,
        "mu_per_window": report.mu / report.window_s,
        "mu_stride_s": report.mu_stride_s,
        "edges": [
            {"edge": [i + 1, j + 1], "pe_margin": float(mk), "pe": bool(pe)}
            for (i, j), mk, pe in zip(scenario.edges, report.edge_margins, report.edge_is_pe)
        ],
        "bearing_laplacian_rank": report.bearing_laplacian_rank,
        "rigid_rank": report.rigid_rank,
        "connected": report.connected,
        "acyclic": report.acyclic,
        "lemma": report.lemma,
    }


def cmd_check(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.config)
    horizon = args.horizon if args.horizon is not None else scenario.duration_s
    if args.window >= horizon:
        raise ConfigError(f"--window {args.window:g} s must be shorter than the horizon {horizon:g} s")
    report = desired_excitation(scenario.graph(), scenario.motion(), horizon_s=horizon, window_s=args.window)
    t = report.window_s
    out = sys.stdout
    print(f"{scenario.name}: {scenario.n} agents, {len(scenario.edges)} edges, d = {scenario.dimension} ({scenario.source})", file=out)
    shape = ("connected" if report.connected else "NOT connected") + (", acyclic" if report.acyclic else ", with cycles")
    print(f"graph: {shape}; rank L_B = {report.bearing_laplacian_rank} (bearing rigid: {report.rigid_rank})", file=out)
    print(f"  {report.lemma}", file=out)
    print(f"window T = {t:g} s, starts over [0, {horizon - t:g}] s", file=out)
    margins, pe = report.edge_margins, report.edge_is_pe
    shown = range(len(margins)) if len(margins) <= EDGES_LISTED else (
        [int(k) for k in np.argsort(margins, kind="stable")[:EDGES_LISTED]])
    if len(margins) > EDGES_LISTED:
        print(f"  {len(margins)} edges, {int(pe.sum())} PE; the {EDGES_LISTED} smallest margins (all edges: --json):", file=out)
    for k in shown:
        print(f"  edge {_edge_label(scenario, k):>7}  PE margin {margins[k]:9.4g} s ({margins[k] / t:6.4f} T)  {'PE' if pe[k] else 'not PE'}", file=out)
    verdict = "yes" if report.bpe else "NO"
    searched = "" if report.mu_stride_s <= 1.5 * report.sample_s else f", over window starts {report.mu_stride_s:.3g} s apart (a graph this large)"
    print(f"BPE: {verdict}, mu(T) = {report.mu:.4g} s ({report.mu / t:.4f} T){searched}", file=out)
    if args.json:
        _write_json(args.json, excitation_json(scenario, report))
    return 0 if report.bpe else 1


# ---------------------------------------------------------------- simulate


def print_summary(summary: Summary, predicted_rate: float, *, file=None) -> None:
    s, file = summary, file or sys.stdout
    print(f"  |p~|    {s.p_tilde_norm[0]:.4g} -> {s.p_tilde_norm[-1]:.4g} m", file=file)
    moved = math.sqrt(max(s.delta_norm[-1] ** 2 - s.shape_error_m ** 2, 0.0))
    print(f"  |delta| {s.delta_norm[0]:.4g} -> {s.delta_norm[-1]:.4g} m (translation {moved:.3g}, shape {s.shape_error_m:.3g})", file=file)
    ttd = "not reached" if s.time_to_delta is None else f"{s.time_to_delta:.2f} s"
    rate = "n/a" if s.decay_rate_per_s is None else f"{s.decay_rate_per_s:.4f} /s"
    print(f"  time to |delta| < 1e-2: {ttd}; fitted rate {rate} (linearised {predicted_rate:.4f} /s)", file=file)
    i, j = s.min_distance_pair
    print(f"  min inter-agent distance {s.min_distance_m:.4g} m (agents {i + 1}-{j + 1} at t = {s.min_distance_time_s:.2f} s)", file=file)
    print(f"  centroid of p~ {np.array2string(s.centroid, precision=4)} m, drift {s.centroid_drift_m:.2g} m", file=file)
    if s.saturated_fraction:
        print(f"  saturated {100 * s.saturated_fraction:.1f}% of agent-steps", file=file)


def warn_if_unstable(scenario: Scenario, rate_hz: float) -> float:
    """Warn (stderr) when the sampled law is unstable at this rate: k_p dt lambda_max(L_B) >= 2
    for the initial or the desired bearings. Returns the larger of the two."""
    from bpe_mav.formation.bearing import bearings
    from bpe_mav.formation.control import sampled_gain

    graph = scenario.graph()
    worst = max(sampled_gain(graph, bearings(p, graph.tails, graph.heads), scenario.control.kp, 1.0 / rate_hz)
                for p in (scenario.initial_positions(), scenario.motion().positions(0.0)))
    if worst >= 2.0:
        print(f"bpe-mav: warning: k_p dt lambda_max(L_B) = {worst:.3g} >= 2: the law sampled at {rate_hz:g} Hz is unstable (its fastest mode overshoots each step); "
              f"lower control.kp (now {scenario.control.kp:g}) below {2.0 * scenario.control.kp / worst:.3g} or raise the rate",
              file=sys.stderr)
    return worst


def require_offline_memory(scenario: Scenario, duration_s: float, rate_hz: float | None, command: str) -> None:
    """Refuse, before any work, an offline law whose series would not fit in memory."""
    from bpe_mav.formation.simulate import samples_of, series_bytes
    from bpe_mav.resources import require_memory

    samples = samples_of(duration_s, rate_hz)
    what = f"the offline law of {command} ({duration_s:g} s" + (f" at {rate_hz:g} Hz" if rate_hz else ", continuous") + f", {scenario.n} agents)"
    require_memory(series_bytes(scenario.n, len(scenario.edges), scenario.dimension, samples), what,
                   "shorten duration_s (--duration)" + (" or lower control.rate_hz (--rate)" if rate_hz else ""))


def cmd_simulate(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.config)
    graph, motion, p0 = scenario.graph(), scenario.motion(), scenario.initial_positions()
    duration = args.duration if args.duration is not None else scenario.duration_s
    kp, vmax = scenario.control.kp, scenario.control.max_speed_m_s
    rate = args.rate if args.rate is not None else scenario.control.rate_hz
    require_offline_memory(scenario, duration, None if args.continuous else rate, "simulate")
    if args.continuous:
        if args.delay:
            raise ConfigError("--delay applies to the sampled law only (drop --continuous)")
        run = simulate_continuous(graph, motion, p0, kp=kp, duration_s=duration, max_speed_m_s=vmax)
        mode = "continuous"
    else:
        warn_if_unstable(scenario, rate)
        flown = vehicle_flight(scenario, args, args.flavour, rate)
        run = simulate_sampled(
            graph, motion, p0, kp=kp, rate_hz=rate, duration_s=duration,
            delay_s=args.delay, stamp_bearings=not args.naive_delay, max_speed_m_s=vmax, response=flown.model, command=flown.command, lead_s=flown.lead_s,
        )
        mode = f"sampled {rate:g} Hz, {flown.describe()}" + (f", bearing delay {args.delay:g} s" if args.delay else "")
        if args.delay:
            mode += ", naive p*_ij" if args.naive_delay else ", p*_ij at bearing time"
    summary = summarize(run.t_s, run.positions_m, run.desired_m, run.saturated)
    predicted = linearised_rate(graph, motion, kp)
    print(f"{scenario.name}: {mode}, {duration:g} s")
    print_summary(summary, predicted)
    if args.json:
        _write_json(args.json, summary_json(scenario, summary, mode=mode))
    if args.plots:
        from bpe_mav.plots import plot_errors, plot_formation

        try:
            args.plots.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"{args.plots}: cannot create plot directory: {exc}") from None
        title = f"{scenario.name} ({mode})"
        f1 = plot_formation(args.plots / "formation.png", run.t_s, run.positions_m, run.desired_m, scenario.edges, title=title)
        f2 = plot_errors(args.plots / "errors.png", summary.t_s, summary.p_tilde_norm, summary.delta_norm, title=title)
        print(f"  plots: {f1}, {f2}")
    return 0


# ---------------------------------------------------------------- vehicle response


def _response(text: str):
    from bpe_mav.formation.response import resolve

    if text == "autopilot":
        return text  # the identified model of the autopilot flown (the flavour's; the one detected)
    try:
        resolve(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _add_vehicle_flags(p: argparse.ArgumentParser, *, lead: bool = True, default: str = "the scenario's [vehicle] response") -> None:
    g = p.add_argument_group("vehicle response and command path (override the scenario's [vehicle])")
    g.add_argument("--response", type=_response, metavar="MODEL",
                   help="how the vehicles follow targets: ideal (the paper's p' = v), arducopter, px4-sih, "
                        "a .json from 'identify --model', or autopilot (the identified model of the autopilot flown); "
                        f"default: {default}")
    from bpe_mav.formation.command import PATHS

    g.add_argument("--command", dest="command_path", choices=PATHS, help="position: position + velocity + acceleration targets led by the "
                   "response's lag (default); velocity: velocity-only targets")
    if lead:
        g.add_argument("--lead", type=_non_negative, metavar="S", help="command lead (default: the response's phase lag)")


def vehicle_flight(scenario: Scenario, args: argparse.Namespace, autopilot: str, rate_hz: float):
    """The response, command path and lead flown: the scenario's [vehicle] with the command
    line's overrides (bpe_mav/plan.py: vehicle_flight)."""
    from bpe_mav.plan import vehicle_flight as flight

    return flight(scenario, response=getattr(args, "response", None), command=getattr(args, "command_path", None),
                  lead_s=getattr(args, "lead", None), autopilot=autopilot, rate_hz=rate_hz)


# ---------------------------------------------------------------- sim


def _port(text: str) -> int:
    try:
        p = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range: {p}")
    return p


def _base_port(text: str) -> int:
    """A base port: vehicle i uses base + i, so 0 (any port) makes no sense."""
    p = _port(text)
    if p == 0:
        raise argparse.ArgumentTypeError("must be 1-65535 (vehicle i uses this port + i)")
    return p


def _port_block(flag: str, base: int, n: int) -> None:
    """Vehicle i uses port base + i: all n of them must fit below 65536."""
    if base + n - 1 > 65535:
        raise ConfigError(f"{flag} {base}: {n} vehicles need ports {base}-{base + n - 1}, past 65535; give a lower {flag}")


def _offsets(text: str) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of seconds: {text!r}") from None
    if not all(math.isfinite(x) and abs(x) <= 3600 for x in out):
        raise argparse.ArgumentTypeError(f"offsets must be finite and within an hour: {text!r}")
    return out


def _probability(text: str) -> float:
    x = _non_negative(text)
    if x > 1:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1], got {text!r}")
    return x


def _add_impairment_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("link impairment (overrides the scenario's [link])")
    g.add_argument("--loss", type=_probability, metavar="P", help="packet loss probability")
    g.add_argument("--latency", type=_non_negative, metavar="S", help="one-way delay (s)")
    g.add_argument("--jitter", type=_non_negative, metavar="S", help="extra uniform delay up to S")
    g.add_argument("--duplicate", type=_probability, metavar="P", help="duplication probability")
    g.add_argument("--reorder", type=_probability, metavar="P", help="probability that a packet is held back 50 ms")
    g.add_argument("--seed", type=int, metavar="N", help="seed of the impairment")


def _impairment_given(args: argparse.Namespace) -> bool:
    return any(getattr(args, flag) is not None for flag in ("loss", "latency", "jitter", "duplicate", "reorder", "seed"))


def _link_spec(args: argparse.Namespace, scenario: Scenario):
    """The scenario's [link] with the impairment flags given on the command line applied."""
    from dataclasses import replace

    flags = {"loss": args.loss, "latency_s": args.latency, "jitter_s": args.jitter, "duplicate": args.duplicate,
             "reorder": args.reorder, "seed": args.seed}
    return replace(scenario.link, **{k: v for k, v in flags.items() if v is not None})


def cmd_sim(args: argparse.Namespace) -> int:
    import time

    from sim.server import SimConfig, Simulator, install_signal_handlers

    from bpe_mav.mavlink.codec import load_key

    epoch = args.epoch_us if args.epoch_us is not None else int(time.time()) * 1_000_000
    key = load_key(args.key_file) if args.key_file else None
    if args.plan is not None:
        plan = _plan_only(args, "sim", {"epoch_us", "mission_start_us", "record", "key_file", "stats"})
        scenario = plan.scenario()
        cfg = plan.sim_config(scenario, epoch_unix_us=epoch, signing_key=key,
                              mission_start_unix_us=args.mission_start_us if args.mission_start_us is not None else epoch)
        return _simulate(scenario, cfg, args)
    if (args.config is None) == (args.count is None):
        raise ConfigError("give a scenario file or --count N (not both)")
    scenario = load_scenario(args.config) if args.config is not None else grid_scenario(args.count)
    _port_block("--base-port", args.base_port, scenario.n)
    cfg = SimConfig(
        flavour=args.flavour, start=args.start, lockstep=args.lockstep, speedup=args.speedup or 1.0,
        rate_hz=args.rate, duration_s=args.duration, base_port=args.base_port,
        controller_host=args.controller_host, gcs_host=args.gcs_host, gcs_port=args.gcs_port or None,
        epoch_unix_us=epoch, mission_start_unix_us=args.mission_start_us if args.mission_start_us is not None else epoch,
        ready_s=args.ready_s,
        progress_every_s=args.progress or None,
    )
    from dataclasses import replace

    from bpe_mav.formation.response import for_vehicle

    cfg = replace(cfg, impairment=_link_spec(args, scenario), signing_key=key,
                  response=for_vehicle(args.response or scenario.vehicle.response, args.flavour), clock_offsets_s=args.clock_offsets or ())
    return _simulate(scenario, cfg, args)


def _plan_only(args: argparse.Namespace, command: str, allowed: set[str]):
    """The run plan of ``COMMAND --plan FILE`` (a process of ``run``, which writes it); any
    setting the plan holds given as well is refused."""
    from bpe_mav.plan import RunPlan

    if getattr(args, "config", None) is not None:
        raise ConfigError(f"--plan {args.plan}: the plan holds its scenario; give no CONFIG")
    defaults = vars(build_parser().parse_args([command, "--plan", str(args.plan)] + (["--vehicle", "1"] if command == "controller" else [])))
    given = sorted(k for k, v in vars(args).items()
                   if k not in allowed | {"plan", "command", "func", "vehicle", "link"} and defaults.get(k) != v)
    if given:
        raise ConfigError(f"--plan {args.plan}: the plan holds the run's settings (got --{given[0].replace('_', '-')} as well)")
    return RunPlan.read(args.plan)


def _simulate(scenario: Scenario, cfg, args: argparse.Namespace) -> int:
    from sim.server import Simulator, install_signal_handlers

    sim = Simulator(scenario, cfg, record=args.record)
    install_signal_handlers(sim)
    mode = "lockstep" if cfg.lockstep else f"real time x{cfg.speedup:g}"
    log.info("sim: %d %s vehicles (%s start), %s, frames at %g Hz, streaming to %s:%d+i, GCS %s",
             scenario.n, cfg.flavour, cfg.start, mode, 1.0 / sim.dt, cfg.controller_host, cfg.base_port,
             f"{cfg.gcs_host}:{cfg.gcs_port}" if cfg.gcs_port else "off")
    frames = sim.run()
    log.info("sim: stopped after %d frames (%.2f s simulated)", frames, frames * sim.dt)
    if args.stats:
        _write_json(args.stats, sim.stats())
    return 0


# ---------------------------------------------------------------- controller


def cmd_controller(args: argparse.Namespace) -> int:
    import signal
    import time

    from bpe_mav.controller.core import ControllerConfig
    from bpe_mav.controller.host import Host, open_controller
    from bpe_mav.mavlink.codec import load_key

    plan = _plan_only(args, "controller", {"record", "mission_start_us", "mission_start", "key_file"}) if args.plan is not None else None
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
    _port_block("--swarm-base-port", args.swarm_base_port, scenario.n)
    key = load_key(args.key_file) if args.key_file else None
    ctls = []
    try:
        for k, v in enumerate(vehicles):
            link = args.link[k] if args.link else f"udpin:0.0.0.0:{14540 + v - 1}"
            if plan is not None:
                cfg = plan.controller_config(v - 1, link=link, mission_start_unix_us=start, signing_key=key)
                ctls.append(open_controller(scenario, cfg, record=args.record[k] if args.record else None))
                continue
            cfg = ControllerConfig(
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


# ---------------------------------------------------------------- run


MAX_SYSID = 255  # MAVLink system ids are one byte; 0 is broadcast
PLAN_FLAGS_ALLOWED = {"plan", "out", "overwrite", "command", "func"}  # what run --plan may be given besides the plan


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
                        ("--loss/--latency/--jitter/--duplicate/--reorder", _impairment_given(args))):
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
    swarm_base = _run_ports("--swarm-base-port", args.swarm_base_port, 15540, scenario.n, taken)
    base = _run_ports("--base-port", args.base_port, 14540, scenario.n, taken) if sitl is None else 14540
    flavour = args.sitl or args.flavour
    return RunPlan(
        scenario_toml=scenario.to_toml(), scenario_source=scenario.source,
        duration_s=args.duration if args.duration is not None else scenario.duration_s,
        lockstep=not args.speedup and sitl is None, speedup=args.speedup or 1.0, flavour=flavour,
        start="ground" if sitl else args.start,
        bringup_s=args.bringup if args.bringup is not None else bringup_s(flavour, args.start, sitl=sitl is not None),
        # real firmware: fly (and predict) the identified response of the firmware flown
        response=args.response if args.response is not None or sitl is None else "autopilot",
        command=args.command_path, lead_s=args.lead, stamp_bearings=not args.naive_bearings,
        impairment=_link_spec(args, scenario), clock_offsets_s=tuple(args.clock_offsets or ()),
        hosting="in-process" if args.in_process else "processes", pack=pack_size(args.pack, scenario.n),
        base_port=base, swarm_base_port=swarm_base, gcs_port=None if args.in_process else (args.gcs_port or None),
        sign=args.sign, restart=args.restart, sitl=sitl)


def _replayed_plan(args: argparse.Namespace):
    """``run --plan FILE``: the plan a run wrote, to fly again; any other setting given is
    refused (the plan holds them all); its ports, when taken now, moved to free ones."""
    from dataclasses import replace

    from bpe_mav.plan import RunPlan

    if args.config is not None:
        raise ConfigError(f"--plan {args.plan}: the plan holds its scenario; give no CONFIG")
    defaults = vars(build_parser().parse_args(["run", "--plan", str(args.plan)]))
    given = sorted(k for k, v in vars(args).items() if k not in PLAN_FLAGS_ALLOWED and defaults.get(k) != v)
    if given:
        raise ConfigError(f"--plan {args.plan}: the plan holds every setting of the run; give only --out and --overwrite "
                          f"(got --{given[0].replace('_', '-')})")
    plan = RunPlan.read(args.plan)
    if plan.hosting == "in-process" or plan.sitl is not None:
        return plan
    n = plan.scenario().n
    taken: list[tuple[int, int]] = []
    ports = {"swarm_base_port": _run_ports("--swarm-base-port", None, plan.swarm_base_port, n, taken),
             "base_port": _run_ports("--base-port", None, plan.base_port, n, taken)}
    return replace(plan, **ports)


def cmd_run(args: argparse.Namespace) -> int:
    from bpe_mav.launcher import fly_plan, prepare_out

    if args.plan is None and args.config is None:
        raise ConfigError("give a scenario (CONFIG) or a run's plan (--plan runs/NAME/plan.json)")
    plan = _replayed_plan(args) if args.plan is not None else run_plan(args)
    scenario = plan.scenario()
    require_offline_memory(scenario, plan.duration_s, scenario.control.rate_hz, "run")  # its prediction, before anything starts
    out = prepare_out(args.out or Path("runs") / scenario.name, explicit=args.out is not None, overwrite=args.overwrite)
    warn_if_unstable(scenario, scenario.control.rate_hz)
    world = f"real {plan.flavour} SITL ({plan.sitl.binary})" if plan.sitl else f"{plan.flavour} vehicles"
    print(f"{scenario.name}: {scenario.n} {world}, {plan.mode}, {plan.duration_s:g} s"
          + (f" after {plan.bringup_s:g} s of bring-up" if plan.bringup_s else "") + f" -> {out}/")
    flown = fly_plan(plan, out, progress=lambda line: print(line, flush=True))
    truth, summary, predicted, delay, data = flown.truth, flown.summary, flown.predicted, flown.delay_s, flown.data
    speed = truth.t_s[-1] - truth.t_s[0]
    wall = data["wall_s"]
    rate = scenario.control.rate_hz
    print(f"MAVLink run ({wall:.1f} s wall, {speed / wall:.1f}x real time):")
    print_summary(summary, linearised_rate(scenario.graph(), scenario.motion(), scenario.control.kp))
    print(f"offline sampled law at {rate:g} Hz, {plan.flight(scenario).describe()}" + (f", {delay:g} s delay" if delay else "")
          + f": |delta| {predicted.delta_norm[-1]:.4g} m, |p~| {predicted.p_tilde_norm[-1]:.4g} m, "
          f"time to 1e-2 {f'{predicted.time_to_delta:.2f} s' if predicted.time_to_delta is not None else 'not reached'}")
    _write_json(out / "summary.json", data)
    warn_rejected([(v["vehicle"], v.get("sim_setpoints_rejected", 0), v.get("sim_setpoints_applied", 0)) for v in data["vehicles"]])
    from bpe_mav.plots import plot_errors, plot_formation

    title = f"{scenario.name} (" + (f"{plan.flavour} SITL" if plan.sitl else "MAVLink") + f", {plan.mode})"
    keep = truth.t_s >= -1e-9
    plot_formation(out / "formation.png", truth.t_s[keep], truth.positions_m[keep], scenario.motion().positions(truth.t_s[keep]), scenario.edges, title=title)
    plot_errors(out / "errors.png", summary.t_s, summary.p_tilde_norm, summary.delta_norm, title=title,
                reference=(predicted.t_s, predicted.delta_norm, f"|delta| offline {rate:g} Hz"))
    print(f"wrote {out}/plan.json, summary.json, formation.png, errors.png and the MCAP files")
    return 0


def _pack(text: str) -> str | int:
    if text == "auto":
        return text
    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a whole number nor auto") from None
    if k < 1:
        raise argparse.ArgumentTypeError(f"{k}: at least one vehicle per process")
    return k


def _run_ports(flag: str, given: int | None, default: int, n: int, taken: list[tuple[int, int]]) -> int:
    """The base of n UDP ports for ``run``: the one given, which must be free; else the
    default, or a free block when another swarm holds it (said in one line). Appends the
    block to ``taken``."""
    from bpe_mav.launcher import busy_port, free_block

    base = default if given is None else given
    _port_block(flag, base, n)
    busy = busy_port(base, n)
    if busy is not None and given is not None:
        raise ConfigError(f"{flag} {given}: UDP port {busy} is in use (another swarm or autopilot?): give another {flag}, "
                          "or leave it out to use free ports")
    if busy is not None:
        base = free_block(n, taken)
        print(f"UDP port {busy} is in use (another swarm?): {flag} {base} instead of {default}")
    taken.append((base, base + n - 1))
    return base


def warn_rejected(counts: list[tuple[int, int, int]]) -> None:
    """Warn (stderr) when vehicles rejected setpoints: [(vehicle, rejected, applied)]."""
    from sim.server import vehicle_list

    bad = [(v, r, a) for v, r, a in counts if r]
    if bad:
        rejected, applied = sum(r for _, r, _ in bad), sum(a for _, _, a in counts)
        print(f"bpe-mav: warning: the vehicles rejected {rejected} setpoints and applied {applied} (vehicles {vehicle_list([v for v, _, _ in bad])}): "
              "a non-finite target or one over the autopilot's limits, e.g. from an unstable law (see summary.json sim_setpoints_rejected)",
              file=sys.stderr)


# ---------------------------------------------------------------- analyze


def cmd_analyze(args: argparse.Namespace) -> int:
    from bpe_mav.analysis import analyze, write_csv
    from bpe_mav.plots import plot_errors, plot_formation, plot_link, plot_response, plot_series

    report, arrays = analyze(args.paths, window_s=args.window, min_separation_m=args.min_separation)
    sc = arrays["scenario"]
    print(f"{sc.name}: {sc.n} vehicles")
    for note in report["notes"]:
        print(f"  note: {note}")
    if "summary" in arrays:
        print_summary(arrays["summary"], linearised_rate(sc.graph(), sc.motion(), sc.control.kp))
    if report.get("links"):
        warn_rejected([(v["vehicle"], v["setpoints_rejected"], v["setpoints_applied"]) for v in report["links"]])
    for v in report["vehicles"]:
        if v["steps"]:
            print(f"  vehicle {v['vehicle']}: {v['steps']} commands at {v['command_rate_hz']:.1f} Hz (jitter {v['command_interval_jitter_ms']:.2f} ms), "
                  f"bearing age p99 {v['bearing_age_p99_s'] * 1e3:.0f} ms, saturated {100 * v['saturated_fraction']:.1f}%, "
                  f"neighbour left out in {v['steps_with_a_neighbour_left_out']} steps")
    for key, label in (("excitation_desired", "desired formation"), ("excitation_measured", "measured bearings")):
        exc = report.get(key)
        if exc and exc.get("available"):
            verdict = "BPE" if exc["bpe"] else f"NOT BPE (not exciting: {', '.join(exc['not_exciting']) or 'none alone'})"
            print(f"  excitation of the {label}: mu({exc['window_s']:g} s) >= {exc['mu_min']:.4g} s, {verdict}")
    if "separation" in report:
        sep = report["separation"]
        breaches = sep.get("breaches")
        if breaches is not None:
            print(f"  separation below {sep['min_separation_m']:g} m: {len(breaches)} breach(es)"
                  + "".join(f"\n    vehicles {b['pair'][0]}-{b['pair'][1]}: {b['start_s']:.2f} s to "
                            + (f"{b['end_s']:.2f} s" if b["end_s"] is not None else "the end") + f", closest {b['min_distance_m']:.3g} m"
                            for b in breaches))
        print(f"  controllers reported {len(sep['controller_reports'])} breach(es)")
    if "observer" in report:
        ob = report["observer"]
        print(f"  observer (Theorem 1) from bearings and commands alone: error {ob['initial_error_m']:.3g} -> {ob['final_error_m']:.3g} m")
    if "tracking" in report:
        tk = report["tracking"]
        own = [x["own_rms_m"] for x in tk["vehicles"]]
        print(f"  off their references after {tk['from_s']:g} s: {tk['common_rms_m']:.3f} m RMS common to all (moves the formation, "
              f"which bearings cannot see), {min(own):.3f}-{max(own):.3f} m RMS each its own")
    from bpe_mav.identify import KINDS

    for f in report.get("response", []):
        vel = f["velocity"]
        line = (f"  vehicle {f['sysid']} response to {KINDS[f['kind']]} targets ({f['start_s']:.0f}-{f['end_s']:.0f} s of its clock): "
                f"delay {vel['delay_s']:.3f} s, lag {vel['tau_s']:.3f} s, commanded vs achieved velocity {vel['residual_m_s']:.3f} m/s RMS off the fit")
        if "cascade" in f:
            c = f["cascade"]
            line += f"; position loop delay {c['delay_s']:.3f} s, tau {c['tau_s']:.3f} s, K {c['position_gain_per_s']:.3f}, gamma {c['accel_gain']:.3f}"
        if f.get("velocity_drift_rms_m_s") is not None:
            line += f"; velocity estimate drifts {f['velocity_drift_rms_m_s']:.3f} m/s RMS from the position's rate"
        print(line)
    if args.json:
        _write_json(args.json, report)
    if args.plots:
        args.plots.mkdir(parents=True, exist_ok=True)
        if "truth" in arrays:
            tr, sm = arrays["truth"], arrays["summary"]
            keep = tr.t_s >= -1e-9
            plot_formation(args.plots / "formation.png", tr.t_s[keep], tr.positions_m[keep], sc.motion().positions(tr.t_s[keep]), sc.edges, title=sc.name)
            plot_errors(args.plots / "errors.png", sm.t_s, sm.p_tilde_norm, sm.delta_norm, title=sc.name)
        series = [(np.array(e["t_s"]), np.array(e["mu"]), label) for e, label in
                  ((arrays.get("excitation_desired", {}), "desired"), (arrays.get("excitation_measured", {}), "measured")) if e.get("available")]
        if series:
            plot_series(args.plots / "excitation.png", series, title=f"BPE margin mu(T), T = {args.window:g} s", ylabel="mu (s)")
        if arrays.get("bearing_age"):
            plot_link(args.plots / "link.png", arrays["bearing_age"], title="Link quality: age of the oldest bearing used at each step")
        if "observer" in arrays:
            t, err = arrays["observer"]
            plot_series(args.plots / "observer.png", [(t, err, "|zeta|")], title="Observer error (Theorem 1)", ylabel="|zeta| (m)", log=True)
        if arrays.get("response"):
            plot_response(args.plots / "response.png", arrays["response"],
                          title="Commanded against achieved velocity, and the fitted response")
        print(f"  plots in {args.plots}")
    if args.csv:
        files = write_csv(args.paths, args.csv)
        print(f"  {len(files)} CSV files in {args.csv}")
    return 0


# ---------------------------------------------------------------- convert


def cmd_identify(args: argparse.Namespace) -> int:
    from bpe_mav.identify import KINDS, identify, read_tracks, response_model

    for path in args.logs:
        if not path.is_file():
            raise ConfigError(f"{path}: no such log")
    window = None
    if args.window:
        try:
            a, b = (float(x) for x in args.window.split(":"))
        except ValueError:
            raise ConfigError(f"--window {args.window!r}: give START:END in the vehicle's boot seconds, e.g. 58:112") from None
        window = (a, b)
    tracks = read_tracks(args.logs)
    if not any(tr.cmd_t for tr in tracks.values()):
        raise ConfigError(f"{', '.join(map(str, args.logs))}: no SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED) in the log: "
                          "nothing to fit (a tlog recorded by the sender, or a controller's MCAP, has them)")
    fits = identify(tracks, window=window)
    if not fits:
        raise ConfigError("no segment of one kind of target lasted 5 s with positions reported: nothing to fit")
    print(f"{'sysid':>5}  {'targets':<36} {'from-to (s)':>15}  {'drift':>6}  {'delay':>6} {'lag':>6} {'resid':>7}   cascade: delay tau K gamma resid")
    for f in fits:
        v = f.velocity
        drift = "   n/a" if f.drift_rms_m_s is None else f"{f.drift_rms_m_s:6.3f}"
        line = (f"{f.sysid:>5}  {KINDS[f.kind]:<36} {f.start_s:>7.1f}-{f.end_s:<7.1f}  {drift}  {v.response.delay_s:6.3f} "
                f"{v.response.tau_s:6.3f} {v.residual:7.4f}")
        if f.cascade is not None:
            c = f.cascade.response
            line += f"   {c.delay_s:.3f} {c.tau_s:.3f} {c.position_gain_per_s:.3f} {c.accel_gain:.3f} {f.cascade.residual:.4f} m"
        print(line)
    model = response_model(tracks, fits, name=args.model.stem if args.model else "identified")
    vel, pos = model.velocity, model.position
    print("drift: RMS of the velocity estimate less its position's rate (m/s), taken out of the targets before fitting")
    print(f"model: velocity targets delay {vel.delay_s:.3f} s, lag {vel.tau_s:.3f} s; targets with a position "
          f"delay {pos.delay_s:.3f} s, tau {pos.tau_s:.3f} s, K {pos.position_gain_per_s:.3f} /s, gamma {pos.accel_gain:.3f}"
          + (f"; drift b {model.drift.rms_m_s:.3f} m/s RMS, T {model.drift.time_constant_s:.2f} s, the vehicle moving against {model.drift.gain:.3f} b of {model.drift.lag_s:.3f} s before" if model.drift.rms_m_s > 0 else ""))
    data = {"logs": [str(p) for p in args.logs], "segments": [f.to_dict() for f in fits], "model": model.to_dict()}
    if args.json:
        _write_json(args.json, data)
    if args.model:
        _write_json(args.model, {"model": model.to_dict()})
        print(f"wrote {args.model} (fly it: sim/run/simulate --response {args.model})")
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    from bpe_mav.analysis import convert_tlog, export_tlog

    if args.output.resolve() == args.tlog.resolve():
        raise ConfigError(f"-o {args.output}: that is the input log; give another file")
    if args.tlog.suffix == ".mcap":
        if args.output.suffix == ".mcap":
            raise ConfigError(f"-o {args.output}: a recording exports to a telemetry log; give a .tlog file")
        if args.config or args.mission_start is not None:
            raise ConfigError("--config and --mission-start are for converting a tlog to MCAP, not for exporting one")
        frames = export_tlog([args.tlog], args.output)
        print(f"{args.tlog} -> {args.output}: {frames} MAVLink frames")
        return 0
    scenario = load_scenario(args.config) if args.config else None
    start = int(round(args.mission_start * 1e6)) if args.mission_start is not None else None
    counts = convert_tlog(args.tlog, args.output, scenario, start)
    print(f"{args.tlog} -> {args.output}: {counts['messages']} messages"
          + (f", {counts['swarm_states']} swarm states" if scenario else "") + f", {counts['malformed']} damaged bytes skipped")
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from bpe_mav.config import shipped_scenarios

    for name, path in shipped_scenarios().items():
        sc = load_scenario(path)
        print(f"{name:22} {sc.n} agents, {sc.dimension}-D, {sc.duration_s:g} s: {sc.description}")
    return 0


# ---------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bpe-mav",
        description="Bearing-only formation control of drone swarms over MAVLink.",
    )
    parser.add_argument("--version", action="version", version=f"bpe-mav {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("scenarios", help="list the scenarios shipped with bpe-mav (give their names instead of a file)",
                       description="The scenarios shipped with the package; every command that takes a scenario file takes their name too "
                                   "(bpe-mav run paper_2d_square).")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("check", help="is the desired formation bearing persistently exciting?",
                       description="Reports the graph, the lemma that applies and each bearing's PE margin over every window of T seconds. "
                                   "Exit status: 0 when the desired formation is BPE, 1 when it is not, 2 for a bad scenario or flag.")
    p.add_argument("config", type=Path, help="scenario TOML file, or a shipped scenario's name (bpe-mav scenarios)")
    p.add_argument("--window", type=_positive, default=10.0, metavar="S", help="PE window T in seconds (default 10)")
    p.add_argument("--horizon", type=_positive, default=None, metavar="S", help="window starts cover [0, S - T] (default: the scenario's duration)")
    p.add_argument("--json", type=Path, metavar="PATH", help="also write the report as JSON")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("simulate", help="offline closed-loop simulation of the law (no MAVLink)",
                       description="The paper's law in numpy, sampled at the control rate (or continuous, RK4), through the vehicles' "
                                   "response model: the prediction that run prints beside every flight.")
    p.add_argument("config", type=Path, help="scenario TOML file, or a shipped scenario's name (bpe-mav scenarios)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--rate", type=_positive, metavar="HZ", help="control rate of the sampled law (default: the scenario's)")
    mode.add_argument("--continuous", action="store_true", help="the continuous-time law (RK4)")
    p.add_argument("--duration", type=_positive, metavar="S", help="seconds to simulate (default: the scenario's)")
    p.add_argument("--delay", type=_non_negative, default=0.0, metavar="S", help="bearing measurement delay (sampled law)")
    p.add_argument("--naive-delay", action="store_true", help="pair delayed bearings with the current p*_ij (the paper's law used naively)")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4", help="the autopilot whose identified response [vehicle] response = 'autopilot' means (default px4)")
    _add_vehicle_flags(p)
    p.add_argument("--json", type=Path, metavar="PATH", help="write the summary and series as JSON")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write formation.png and errors.png here")
    p.set_defaults(func=cmd_simulate)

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
    clock.add_argument("--speedup", type=_positive, metavar="K", help="real time times K (default 1)")
    p.add_argument("--rate", type=_positive, metavar="HZ", help="frame rate (default: the scenario's control rate)")
    p.add_argument("--duration", type=_positive, metavar="S", help="stop after S simulated seconds (default: run until Ctrl-C)")
    p.add_argument("--base-port", type=_base_port, default=14540, metavar="P", help="vehicle i streams to P+i (default 14540)")
    p.add_argument("--controller-host", default="127.0.0.1", metavar="HOST", help="where the controllers listen: one host, or one per vehicle, comma-separated (default 127.0.0.1)")
    p.add_argument("--gcs-host", default="127.0.0.1", metavar="HOST", help="where the ground-station stream goes (default 127.0.0.1)")
    p.add_argument("--gcs-port", type=_port, default=14550, metavar="P", help="ground-station stream of every vehicle (0: off; default 14550)")
    p.add_argument("--epoch-us", type=int, metavar="US", help="Unix time of frame 0 in microseconds (default: now)")
    p.add_argument("--mission-start-us", type=int, metavar="US", help="mission start, recorded so analyses use mission time (default: frame 0)")
    p.add_argument("--ready-s", type=_non_negative, metavar="S", help="seconds until arming is allowed (default: ArduPilot 40, PX4 5)")
    p.add_argument("--response", type=_response, metavar="MODEL", help="how the vehicles follow targets: ideal, arducopter, px4-sih or an 'identify --model' .json (default: the scenario's [vehicle] response; 'autopilot' there: the flavour's)")
    p.add_argument("--clock-offsets", type=_offsets, metavar="S1,S2,...", help="seconds added to each vehicle's GPS clock (SYSTEM_TIME), one per vehicle: SITL instances started one after another disagree by up to 0.7 s")
    p.add_argument("--record", type=Path, metavar="PATH", help="write ground truth to this MCAP file")
    p.add_argument("--progress", type=_non_negative, default=10.0, metavar="S", help="print a progress line every S simulated seconds (default 10; 0: none)")
    p.add_argument("--key-file", type=Path, metavar="PATH", help="MAVLink 2 signing key (64 hex digits): sign everything, accept only signed input")
    p.add_argument("--stats", type=Path, metavar="PATH", help="write the final counters and timing as JSON")
    _add_impairment_flags(p)
    p.set_defaults(func=cmd_sim)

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
    start.add_argument("--mission-start", type=float, metavar="UNIX_S", help="Unix time of mission t = 0, the same on every vehicle")
    start.add_argument("--mission-start-us", type=int, metavar="UNIX_US", help=argparse.SUPPRESS)
    p.add_argument("--lockstep", action="store_true", help="wait (bounded) for the neighbours' positions of the same instant")
    p.add_argument("--swarm-hosts", metavar="H1,H2,...", help="host of each vehicle's controller (default: all 127.0.0.1)")
    p.add_argument("--swarm-base-port", type=_base_port, default=15540, metavar="P", help="controller j hears neighbours on P+j-1 (default 15540)")
    p.add_argument("--connect-timeout", type=_positive, default=30.0, metavar="S", help="give up without a HEARTBEAT after S seconds (default 30)")
    p.add_argument("--no-takeoff", action="store_true", help="never arm or take off; only fly a vehicle already in GUIDED/OFFBOARD")
    p.add_argument("--record", type=Path, action="append", metavar="PATH", help="write this controller's MCAP file; one per --vehicle")
    p.add_argument("--key-file", type=Path, metavar="PATH", help="MAVLink 2 signing key (64 hex digits)")
    p.add_argument("--telemetry-rate", type=_positive, metavar="HZ", help="position stream rate to ask for (default: the control rate; steps stay at the control rate)")
    p.add_argument("--naive-bearings", action="store_true", help="pair each bearing with p*_ij at the command's time instead of the bearing's (the paper's law used naively; for comparison)")
    _add_vehicle_flags(p, default="the scenario's [vehicle] response on the built-in simulator, the autopilot's on real firmware")
    p.set_defaults(func=cmd_controller)

    p = sub.add_parser("run", help="fly a scenario through MAVLink: simulator + one controller per vehicle",
                       description="Starts the simulator (or, with --sitl, real firmware instances) and one controller process per "
                                   "vehicle, records everything to MCAP and writes summary.json and the plots, beside the offline prediction.")
    p.add_argument("config", type=Path, nargs="?", help="scenario TOML file, or a shipped scenario's name (bpe-mav scenarios)")
    p.add_argument("--plan", type=Path, metavar="PLAN", help="fly a run again from the plan.json it wrote (every setting in it; "
                   "only --out and --overwrite besides)")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true", help="deterministic, as fast as the processes answer (the default)")
    clock.add_argument("--speedup", type=_positive, metavar="K", help="real time times K instead of lockstep")
    p.add_argument("--duration", type=_positive, metavar="S", help="mission seconds (default: the scenario's)")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4", help="the simulator's autopilot flavour (default px4; --sitl sets it)")
    p.add_argument("--start", choices=("paper", "ground"), default="paper", help="paper: vehicles start flying at the initial positions; ground: arm and take off first")
    p.add_argument("--bringup", type=_non_negative, metavar="S", help="seconds between the simulator's start and mission start (ground start default: ArduPilot 60, PX4 20; --sitl: ArduPilot 90, PX4 30)")
    p.add_argument("--out", type=Path, metavar="DIR", help="output directory (default runs/SCENARIO, or runs/SCENARIO-2, -3, ... when that holds an earlier run)")
    p.add_argument("--overwrite", action="store_true", help="with --out: replace the earlier run's files there (default: refuse)")
    p.add_argument("--base-port", type=_base_port, metavar="P", help="vehicle i's link to its controller on UDP P+i (default 14540, or free ports if those are taken)")
    p.add_argument("--swarm-base-port", type=_base_port, metavar="P", help="controller i hears its neighbours on UDP P+i (default 15540, or free ports if those are taken)")
    p.add_argument("--gcs-port", type=_port, default=14550, metavar="P", help="0: no ground-station stream")
    p.add_argument("--sign", action="store_true", help="create a signing key in the output directory; every process signs and verifies")
    p.add_argument("--naive-bearings", action="store_true", help="controllers pair bearings with the current p*_ij (for comparison)")
    p.add_argument("--restart", action="store_true", help="start a controller that dies again (default: a death stops the run)")
    p.add_argument("--pack", type=_pack, default="auto", metavar="K",
                   help=f"vehicles per controller process (default auto: 1 up to {PACK_AUTO_FROM - 1} vehicles, "
                        f"else {PACK_AUTO_PROCESSES} processes): one process wakes once per step for all its vehicles")
    p.add_argument("--in-process", action="store_true",
                   help="fly the simulator and every controller in this one process over in-memory links "
                        "(the same MAVLink bytes and recordings; no ground-station stream)")
    p.add_argument("--clock-offsets", type=_offsets, metavar="S1,S2,...", help="the simulated vehicles' GPS clocks this far apart (see sim --clock-offsets)")
    g = p.add_argument_group("real firmware in software-in-the-loop instead of the built-in simulator")
    g.add_argument("--sitl", choices=("ardupilot", "px4"), help="start one instance of this firmware per vehicle (homes below the initial positions, "
                   "sysid I, one shared start time), record their telemetry as ground truth; the vehicles start on the ground")
    g.add_argument("--sitl-bin", type=Path, metavar="PATH", help="the firmware's SITL binary: ArduPilot's build/sitl/bin/arducopter, PX4's build/px4_sitl_default/bin/px4")
    g.add_argument("--sitl-data", type=Path, metavar="PATH", help="ArduPilot: the parameter defaults file (default: Tools/autotest/default_params/copter.parm "
                   "of the binary's source tree); PX4: the build's etc/ folder (default: beside bin/)")
    _add_vehicle_flags(p, default="the scenario's [vehicle] response; with --sitl, the autopilot's")
    _add_impairment_flags(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("analyze", help="explain a run from its MCAP recordings",
                       description="Convergence, PE margins of the desired and measured bearings, link quality, the observer and each "
                                   "vehicle's fitted response, from a run directory or MCAP files.")
    p.add_argument("paths", type=Path, nargs="+", metavar="RUN_DIR_OR_FILES", help="a run directory or MCAP files")
    p.add_argument("--window", type=_positive, default=10.0, metavar="S", help="PE window T in seconds (default 10)")
    p.add_argument("--json", type=Path, metavar="PATH", help="write the report as JSON")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write the figures (formation, errors, excitation, link, response) here")
    p.add_argument("--csv", type=Path, metavar="DIR", help="one CSV per channel")
    p.add_argument("--min-separation", type=_non_negative, metavar="M", help="report every pair closer than M metres (default: the scenario's [safety])")
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("identify", help="fit how vehicles follow their targets (delay, lag, position loop) from a flight log",
                       description="Pairs every SET_POSITION_TARGET_LOCAL_NED a vehicle was sent with the positions it reported, "
                                   "on the vehicle's clock, and fits each stretch of one kind of target: the first-order velocity "
                                   "response (delay, lag), and for targets with a position the autopilot's cascade "
                                   "(delay, tau, K, gamma). Writes a response model that sim, run and simulate fly.")
    p.add_argument("logs", type=Path, nargs="+", metavar="LOG", help=".tlog (.tlog.gz) with the commands and the telemetry, or a controller's .mcap")
    p.add_argument("--window", metavar="START:END", help="fit only this stretch of the vehicle's clock (boot seconds)")
    p.add_argument("--json", type=Path, metavar="PATH", help="write every fit as JSON")
    p.add_argument("--model", type=Path, metavar="PATH", help="write the response model as JSON (for --response PATH)")
    p.set_defaults(func=cmd_identify)

    p = sub.add_parser("convert", help="a telemetry log (.tlog) as MCAP, for analyze; a recording's MAVLink as a tlog",
                       description="Every MAVLink message of a MAVProxy, QGroundControl or pymavlink tlog on /mavlink/in/<NAME>; with "
                                   "--config, the swarm's positions on /truth/swarm, timed by each vehicle's SYSTEM_TIME. Given a "
                                   "recording (.mcap), the other way: its MAVLink frames, byte for byte, as a tlog for MAVProxy, "
                                   "pymavlink or QGroundControl.")
    p.add_argument("tlog", type=Path, help="MAVProxy / QGroundControl / pymavlink telemetry log, or a bpe-mav recording (.mcap)")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="OUT", help="the MCAP file (or, from a recording, the tlog) to write (not the input)")
    p.add_argument("--config", type=Path, metavar="SCENARIO", help="the scenario flown: adds the swarm's positions for analyze")
    p.add_argument("--mission-start", type=float, metavar="UNIX_S", help="mission t = 0 (default: the log's first record)")
    p.set_defaults(func=cmd_convert)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    log.setLevel(logging.DEBUG if args.verbose else logging.INFO)
    try:
        return args.func(args)
    except BpeMavError as exc:
        print(f"bpe-mav {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bpe-mav {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of our output went away (| head): stop quietly, as Unix tools do
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:  # a file that cannot be written or read, anywhere below: one line naming it
        where = exc.filename if exc.filename is not None else ""
        print(f"bpe-mav {args.command}: error: {where}{': ' if where else ''}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"bpe-mav {args.command}: error: out of memory (a duration, rate or swarm too large for this machine?)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
