"""The ``bpe-mav`` command line: wiring only (parse, load, build, run, exit code)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from bpe_mav import __version__
from bpe_mav.config import load_scenario
from bpe_mav.errors import BpeMavError, ConfigError
from bpe_mav.formation.excitation import ExcitationReport, desired_excitation
from bpe_mav.formation.metrics import Summary, linearised_rate, summarize
from bpe_mav.formation.scenario import Scenario
from bpe_mav.formation.simulate import simulate_continuous, simulate_sampled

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
    for k, (mk, pe) in enumerate(zip(report.edge_margins, report.edge_is_pe)):
        print(f"  edge {_edge_label(scenario, k):>7}  PE margin {mk:9.4g} s ({mk / t:6.4f} T)  {'PE' if pe else 'not PE'}", file=out)
    verdict = "yes" if report.bpe else "NO"
    print(f"BPE: {verdict}, mu(T) = {report.mu:.4g} s ({report.mu / t:.4f} T)", file=out)
    if args.json:
        _write_json(args.json, excitation_json(scenario, report))
    return 0


# ---------------------------------------------------------------- simulate


def _sample_grid(t_s: np.ndarray, every_s: float) -> np.ndarray:
    """Indices that keep one sample every ``every_s`` (at most), first and last included."""
    dt = float(t_s[1] - t_s[0]) if t_s.size > 1 else every_s
    stride = max(1, int(round(every_s / dt)))
    idx = np.arange(0, t_s.size, stride)
    return idx if idx[-1] == t_s.size - 1 else np.append(idx, t_s.size - 1)


def summary_json(scenario: Scenario, summary: Summary, *, mode: str, extra: dict | None = None) -> dict:
    keep = _sample_grid(summary.t_s, 0.1)
    data = summary.to_json()
    for key in ("t_s", "p_tilde_norm", "delta_norm"):
        data[key] = [data[key][i] for i in keep]
    data = {"scenario": scenario.name, "mode": mode, **data}
    data["linearised_rate_per_s"] = linearised_rate(scenario.graph(), scenario.motion(), scenario.control.kp)
    if extra:
        data.update(extra)
    return data


def print_summary(summary: Summary, predicted_rate: float, *, file=None) -> None:
    s, file = summary, file or sys.stdout
    print(f"  |p~|    {s.p_tilde_norm[0]:.4g} -> {s.p_tilde_norm[-1]:.4g} m", file=file)
    print(f"  |delta| {s.delta_norm[0]:.4g} -> {s.delta_norm[-1]:.4g} m", file=file)
    ttd = "not reached" if s.time_to_delta is None else f"{s.time_to_delta:.2f} s"
    rate = "n/a" if s.decay_rate_per_s is None else f"{s.decay_rate_per_s:.4f} /s"
    print(f"  time to |delta| < 1e-2: {ttd}; fitted rate {rate} (linearised {predicted_rate:.4f} /s)", file=file)
    i, j = s.min_distance_pair
    print(f"  min inter-agent distance {s.min_distance_m:.4g} m (agents {i + 1}-{j + 1} at t = {s.min_distance_time_s:.2f} s)", file=file)
    print(f"  centroid of p~ {np.array2string(s.centroid, precision=4)} m, drift {s.centroid_drift_m:.2g} m", file=file)
    if s.saturated_fraction:
        print(f"  saturated {100 * s.saturated_fraction:.1f}% of agent-steps", file=file)


def cmd_simulate(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.config)
    graph, motion, p0 = scenario.graph(), scenario.motion(), scenario.initial_positions()
    duration = args.duration if args.duration is not None else scenario.duration_s
    kp, vmax = scenario.control.kp, scenario.control.max_speed_m_s
    if args.continuous:
        if args.delay:
            raise ConfigError("--delay applies to the sampled law only (drop --continuous)")
        run = simulate_continuous(graph, motion, p0, kp=kp, duration_s=duration, max_speed_m_s=vmax)
        mode = "continuous"
    else:
        rate = args.rate if args.rate is not None else scenario.control.rate_hz
        run = simulate_sampled(
            graph, motion, p0, kp=kp, rate_hz=rate, duration_s=duration,
            delay_s=args.delay, stamp_bearings=not args.naive_delay, max_speed_m_s=vmax,
        )
        mode = f"sampled {rate:g} Hz" + (f", bearing delay {args.delay:g} s" if args.delay else "")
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


# ---------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bpe-mav",
        description="Bearing-only formation control of drone swarms over MAVLink.",
    )
    parser.add_argument("--version", action="version", version=f"bpe-mav {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("check", help="is the desired formation bearing persistently exciting?")
    p.add_argument("config", type=Path, help="scenario TOML file")
    p.add_argument("--window", type=_positive, default=10.0, metavar="S", help="PE window T in seconds (default 10)")
    p.add_argument("--horizon", type=_positive, default=None, metavar="S", help="window starts cover [0, S - T] (default: the scenario's duration)")
    p.add_argument("--json", type=Path, metavar="PATH", help="also write the report as JSON")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("simulate", help="offline closed-loop simulation of the law (no MAVLink)")
    p.add_argument("config", type=Path, help="scenario TOML file")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--rate", type=_positive, metavar="HZ", help="control rate of the sampled law (default: the scenario's)")
    mode.add_argument("--continuous", action="store_true", help="the continuous-time law (RK4)")
    p.add_argument("--duration", type=_positive, metavar="S", help="seconds to simulate (default: the scenario's)")
    p.add_argument("--delay", type=_non_negative, default=0.0, metavar="S", help="bearing measurement delay (sampled law)")
    p.add_argument("--naive-delay", action="store_true", help="pair delayed bearings with the current p*_ij (the paper's law used naively)")
    p.add_argument("--json", type=Path, metavar="PATH", help="write the summary and series as JSON")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write formation.png and errors.png here")
    p.set_defaults(func=cmd_simulate)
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


if __name__ == "__main__":
    sys.exit(main())
