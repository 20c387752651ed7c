"""`bpe-mav analyze`: a run explained from its recordings."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bpe_mav.commands.args import non_negative, positive, write_json
from bpe_mav.commands.simulate import print_summary, warn_rejected
from bpe_mav.formation.metrics import linearised_rate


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
        write_json(args.json, report)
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
    if args.scene:
        from bpe_mav.replay import write_scene

        path, count = write_scene(args.paths)
        print(f"  the scene: {count} frames in {path} (open it in Foxglove with the layout of bpe-mav layout)")
    return 0


def add(sub) -> None:
    p = sub.add_parser("analyze", help="explain a run from its MCAP recordings",
                       description="Convergence, PE margins of the desired and measured bearings, link quality, the observer and each "
                                   "vehicle's fitted response, from a run directory or MCAP files.")
    p.add_argument("paths", type=Path, nargs="+", metavar="RUN_DIR_OR_FILES", help="a run directory or MCAP files")
    p.add_argument("--window", type=positive, default=10.0, metavar="S", help="PE window T in seconds (default 10)")
    p.add_argument("--json", type=Path, metavar="PATH", help="write the report as JSON")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write the figures (formation, errors, excitation, link, response) here")
    p.add_argument("--csv", type=Path, metavar="DIR", help="one CSV per channel")
    p.add_argument("--scene", action="store_true", help="write the run's Foxglove scene, scene.mcap, beside its recordings "
                   "(every run writes it; this makes it for older runs and converted telemetry logs)")
    p.add_argument("--min-separation", type=non_negative, metavar="M", help="report every pair closer than M metres (default: the scenario's [safety])")
    p.set_defaults(func=cmd_analyze)

