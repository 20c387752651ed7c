"""`bpe-mav simulate`: the law offline, without MAVLink; the summary every command prints."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from bpe_mav.commands.args import add_vehicle_flags, non_negative, positive, vehicle_flight, write_json
from bpe_mav.config import load_scenario
from bpe_mav.errors import ConfigError
from bpe_mav.formation.metrics import Summary, linearised_rate, summarize
from bpe_mav.scenario import Scenario
from bpe_mav.vehicle.simulate import simulate_continuous, simulate_sampled
from bpe_mav.report import summary_json
from bpe_mav.resources import require_offline_memory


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
        write_json(args.json, summary_json(scenario, summary, mode=mode))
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


def warn_rejected(counts: list[tuple[int, int, int]]) -> None:
    """Warn (stderr) when vehicles rejected setpoints: [(vehicle, rejected, applied)]."""
    from bpe_mav.sim.server import vehicle_list

    bad = [(v, r, a) for v, r, a in counts if r]
    if bad:
        rejected, applied = sum(r for _, r, _ in bad), sum(a for _, _, a in counts)
        print(f"bpe-mav: warning: the vehicles rejected {rejected} setpoints and applied {applied} (vehicles {vehicle_list([v for v, _, _ in bad])}): "
              "a non-finite target or one over the autopilot's limits, e.g. from an unstable law (see summary.json sim_setpoints_rejected)",
              file=sys.stderr)


def add(sub) -> None:
    p = sub.add_parser("simulate", help="offline closed-loop simulation of the law (no MAVLink)",
                       description="The paper's law in numpy, sampled at the control rate (or continuous, RK4), through the vehicles' "
                                   "response model: the prediction that run prints beside every flight.")
    p.add_argument("config", type=Path, help="scenario TOML file, or a shipped scenario's name (bpe-mav scenarios)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--rate", type=positive, metavar="HZ", help="control rate of the sampled law (default: the scenario's)")
    mode.add_argument("--continuous", action="store_true", help="the continuous-time law (RK4)")
    p.add_argument("--duration", type=positive, metavar="S", help="seconds to simulate (default: the scenario's)")
    p.add_argument("--delay", type=non_negative, default=0.0, metavar="S", help="bearing measurement delay (sampled law)")
    p.add_argument("--naive-delay", action="store_true", help="pair delayed bearings with the current p*_ij (the paper's law used naively)")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4", help="the autopilot whose identified response [vehicle] response = 'autopilot' means (default px4)")
    add_vehicle_flags(p)
    p.add_argument("--json", type=Path, metavar="PATH", help="write the summary and series as JSON")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write formation.png and errors.png here")
    p.set_defaults(func=cmd_simulate)

