"""What happened in a run, from its recordings (``bpe-mav analyze``).

- Convergence from the simulator's ground truth against the desired formation (the
  same figures as ``simulate``).
- Per vehicle, from its controller's steps: command rate and jitter, time saturated,
  the age of the bearings it used, neighbours left out.
- Persistence of excitation (Definitions 2-4): the BPE margin mu(T) over time, from
  the desired formation and from the bearings the controllers actually measured, per
  edge, with the edges that were not exciting named.
- Theorem 1: the observer p_hat' = v - L_B(t) p_hat run on the recorded bearings and
  velocity commands alone, and its error against ground truth.

Works on partial recordings (a process killed mid-run): what is missing is listed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bpe_mav.errors import ConfigError
from bpe_mav.formation.excitation import PE_TOLERANCE, bpe_margins, edge_margins, window_integrals
from bpe_mav.formation.metrics import Summary, separation_breaches, summarize
from bpe_mav.formation.observer import observer_error, run_observer
from bpe_mav.scenario import Scenario, parse_scenario
from bpe_mav.record.reader import damage, is_complete, read_columns, read_last, read_messages, read_metadata


@dataclass(frozen=True, slots=True, eq=False)
class Truth:
    """The simulator's ground truth. t_s: (N,) mission time; positions_m: (N, n, d) scenario coordinates."""

    t_s: np.ndarray
    positions_m: np.ndarray
    frames: int


def load_truth(path: str | Path, scenario: Scenario) -> Truth:
    """Read ``/truth/swarm`` from a simulator recording (complete or cut short)."""
    meta = read_metadata(path).get("run", {})
    epoch = int(meta.get("epoch_unix_us", 0))
    start = int(meta.get("mission_start_unix_us", epoch))
    offset = (epoch - start) / 1e6
    _, cols = read_columns(path, "/truth/swarm")
    if not cols:
        return Truth(np.zeros(0), np.zeros((0, scenario.n, scenario.dimension)), 0)
    t = cols["t_s"].astype(float) + offset
    return Truth(t, scenario.from_enu(np.asarray(cols["positions_m"], dtype=float)), len(t))


def truth_summary(truth: Truth, scenario: Scenario) -> Summary:
    """Convergence figures from mission time 0 on (the same definitions as ``simulate``)."""
    keep = truth.t_s >= -1e-9
    t = truth.t_s[keep]
    p = truth.positions_m[keep]
    desired = scenario.motion().positions(t)
    return summarize(t, p, desired, np.zeros(p.shape[:2], dtype=bool))


# ---------------------------------------------------------------- loading a run


@dataclass(slots=True, eq=False)
class RunFiles:
    """The recordings of one run, found in a directory or given one by one."""

    sim: Path | None = None
    controllers: dict[int, list[Path]] = field(default_factory=dict)  # vehicle (1-based) -> its files (more than one after a restart)
    notes: list[str] = field(default_factory=list)  # what is missing or cut short


def find_files(paths: list[Path]) -> RunFiles:
    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            files += sorted(p.glob("*.mcap"))
        elif p.exists():
            files.append(p)
        else:
            raise ConfigError(f"{p}: no such file or directory")
    run = RunFiles()
    scenario_of: dict[str, Path] = {}  # a recorded scenario -> the first file that has it
    start_of: dict[int, Path] = {}  # a recorded mission start -> the first file that has it: one run, one start
    for f in files:
        everything = read_metadata(f)
        meta = everything.get("run", {})
        kind = meta.get("process")
        recorded = everything.get("scenario", {}).get("json")
        if kind in ("sim", "log", "controller") and recorded is not None:
            scenario_of.setdefault(recorded, f)
            if len(scenario_of) > 1:
                first = next(iter(scenario_of.values()))
                raise ConfigError(f"{first} and {f} record different scenarios: give the files of one run")
        start = str(meta.get("mission_start_unix_us", ""))  # metadata values are strings
        if kind in ("sim", "log", "controller") and start.lstrip("-").isdigit():
            start_of.setdefault(int(start), f)
            if len(start_of) > 1:
                (a, first), (b, _) = list(start_of.items())[:2]
                raise ConfigError(f"{first} and {f} are of different runs (mission starts {a} and {b} us): give the files of one run")
        if kind in ("sim", "log"):  # a converted telemetry log carries its truth like the simulator
            if run.sim is not None:
                raise ConfigError(f"two ground-truth recordings, {run.sim} and {f}: give the files of one run")
            run.sim = f
        elif kind == "controller":
            run.controllers.setdefault(int(meta["vehicle"]), []).append(f)
        elif kind == "scene":  # made from the others (bpe_mav/replay.py)
            continue
        else:
            run.notes.append(f"{f}: not a bpe-mav recording (no run metadata); skipped")
            continue
        if not is_complete(f):
            run.notes.append(f"{f}: cut short (no summary section): read up to the damage")
        chunks, lost = damage(f)
        if chunks:
            run.notes.append(f"{f}: {chunks} damaged chunk(s) skipped (they fail their CRC): {lost} records lost, the rest read")
    return run


def scenario_of(run: RunFiles) -> Scenario:
    for f in ([run.sim] if run.sim else []) + [f for fs in run.controllers.values() for f in fs]:
        meta = read_metadata(f).get("scenario", {})
        if meta.get("toml"):
            return parse_scenario(meta["toml"], meta.get("source", str(f)))
    raise ConfigError("none of the recordings carries its scenario")


def load_steps(paths: list[Path]) -> list[dict]:
    """The control steps of one vehicle, from all its controllers' files, in time order."""
    steps = [r.data for path in paths for r in read_messages(path, ["/controller/step"])]
    steps.sort(key=lambda s: s["t_s"])
    return steps


# ---------------------------------------------------------------- the analysis


def vehicle_report(steps: list[dict], stats: dict[str, str]) -> dict:
    """Command rate and jitter, saturation, bearing ages of one controller."""
    if not steps:
        return {"steps": 0}
    t = np.array([s["t_s"] for s in steps])
    dt = np.diff(t)
    ages = np.array([b["age_s"] for s in steps for b in s["bearings"]]) if any(s["bearings"] for s in steps) else np.zeros(1)
    return {
        "steps": len(steps),
        "command_rate_hz": float((len(t) - 1) / (t[-1] - t[0])) if len(t) > 1 and t[-1] > t[0] else None,
        "command_interval_jitter_ms": float(np.std(dt) * 1e3) if dt.size else None,
        "saturated_fraction": float(np.mean([s["saturated"] for s in steps])),
        "bearing_age_p50_s": float(np.percentile(ages, 50)),
        "bearing_age_p99_s": float(np.percentile(ages, 99)),
        "bearing_age_max_s": float(ages.max()),
        "steps_with_a_neighbour_left_out": int(sum(1 for s in steps if s["stale"])),
        "latency_p50_ms": float(stats["latency_p50_ms"]) if "latency_p50_ms" in stats else None,
        "latency_p99_ms": float(stats["latency_p99_ms"]) if "latency_p99_ms" in stats else None,
    }


def measured_bearings(scenario: Scenario, steps_by_vehicle: dict[int, list[dict]], grid_s: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """(N, m, d) bearings of every edge on ``grid_s`` from the controllers' steps, held between
    samples; edge (i, j) from controller i, else from j (reversed). Missing edges are NaN."""
    m, d = len(scenario.edges), scenario.dimension
    out = np.full((grid_s.size, m, d), np.nan)
    missing = []
    for k, (i, j) in enumerate(scenario.edges):
        series = None
        for owner, other, sign in ((i, j, 1.0), (j, i, -1.0)):
            steps = steps_by_vehicle.get(owner + 1)
            if not steps:
                continue
            ts, gs = [], []
            for s in steps:
                for b in s["bearings"]:
                    if b["vehicle"] == other + 1:
                        ts.append(s["t_s"])
                        gs.append(sign * np.array(b["g"]))
            if ts:
                series = (np.array(ts), np.array(gs))
                break
        if series is None:
            missing.append(f"{i + 1}-{j + 1}")
            continue
        ts, gs = series
        idx = np.searchsorted(ts, grid_s + 1e-9, side="right") - 1
        ok = idx >= 0
        out[ok, k] = gs[idx[ok]]
    return out, missing


def excitation_over_time(scenario: Scenario, bearings: np.ndarray, dt_s: float, window_s: float) -> dict:
    """mu(T) of each window start, per-edge margins and the verdict, for a bearing series (N, m, d)."""
    valid = ~np.isnan(bearings).any(axis=(1, 2))
    if valid.sum() < 3 or int(round(window_s / dt_s)) >= int(valid.sum()):
        return {"window_s": window_s, "available": False}
    first = int(np.argmax(valid))
    series = bearings[first:][valid[first:]]
    integrals = window_integrals(series, dt_s, window_s)
    mu = bpe_margins(scenario.graph(), integrals)
    per_edge = edge_margins(integrals)
    tol = PE_TOLERANCE * window_s
    not_pe = [f"{i + 1}-{j + 1}" for (i, j), mk in zip(scenario.edges, per_edge) if mk <= tol]
    return {
        "window_s": window_s, "available": True,
        "t_s": (np.arange(mu.size) * dt_s).tolist(), "mu": mu.tolist(), "mu_min": float(mu.min()),
        "bpe": bool(mu.min() > tol),
        "edges": [{"edge": [i + 1, j + 1], "pe_margin": float(mk), "pe": bool(mk > tol)} for (i, j), mk in zip(scenario.edges, per_edge)],
        "not_exciting": not_pe,
    }


def analyze(paths: list[Path], *, window_s: float = 10.0, every_s: float = 0.1,
            min_separation_m: float | None = None) -> tuple[dict, dict]:
    """Everything ``bpe-mav analyze`` reports. Returns (JSON-ready report, arrays for plots).

    min_separation_m: breach distance of the separation report (default: the scenario's
    [safety], and no report when that is 0).
    """
    run = find_files(paths)
    scenario = scenario_of(run)
    report: dict = {"scenario": scenario.name, "notes": list(run.notes)}
    arrays: dict = {"scenario": scenario}
    if run.sim is None:
        report["notes"].append("no simulator recording: no ground truth, so no |p~|, |delta| or observer error")
    missing_ctl = [v for v in range(1, scenario.n + 1) if v not in run.controllers]
    if missing_ctl:
        report["notes"].append(f"no controller recording for vehicles {missing_ctl}")
    steps = {v: load_steps(f) for v, f in run.controllers.items()}

    truth = None
    if run.sim is not None:
        truth = load_truth(run.sim, scenario)
        if truth.frames:
            summary = truth_summary(truth, scenario)
            report.update(summary.to_json(every_s))
            arrays["truth"] = truth
            arrays["summary"] = summary
        last = read_last(run.sim, "/sim/stats")
        stats = last.data if last is not None else None
        if stats:
            report["links"] = [
                {"vehicle": v["sysid"], "setpoints_applied": v["setpoints_applied"], "setpoints_rejected": v["setpoints_rejected"],
                 "malformed": v["malformed"], "bad_signature": v.get("bad_signature", 0)} for v in stats["vehicles"]]
            for entry, imp in zip(report["links"], stats.get("impairment") or []):
                down, up = imp["down"], imp["up"]
                entry["loss_to_controller"] = down["dropped"] / max(1, down["offered"])
                entry["loss_to_vehicle"] = up["dropped"] / max(1, up["offered"])
                entry["mean_delay_s"] = down["mean_delay_s"]

    arrays["bearing_age"] = {
        v: (np.array([s["t_s"] for s in st]), np.array([max([b["age_s"] for b in s["bearings"]], default=np.nan) for s in st]))
        for v, st in steps.items() if st}
    report["vehicles"] = [
        {"vehicle": v, **vehicle_report(steps.get(v, []), read_metadata(run.controllers[v][0]).get("stats", {}) if v in run.controllers else {}),
         "controller_files": len(run.controllers.get(v, []))}
        for v in range(1, scenario.n + 1)]

    # the time grid of the analysis: the controllers' steps (mission time), at the control rate
    dt = 1.0 / scenario.control.rate_hz
    t_end = max([s[-1]["t_s"] for s in steps.values() if s] + [0.0])
    grid = np.arange(0.0, t_end + 1e-9, dt)
    if window_s >= max(t_end, scenario.duration_s):  # as check refuses it: a window longer than the mission says nothing
        raise ConfigError(f"--window {window_s:g} s must be shorter than the mission ({max(t_end, scenario.duration_s):g} s)")
    horizon = max(t_end, window_s + 2 * dt)
    desired = excitation_over_time(scenario, _desired_bearings(scenario, np.arange(0.0, horizon + 1e-9, dt)), dt, window_s)
    report["excitation_desired"] = _compact(desired)
    arrays["excitation_desired"] = desired
    limit = scenario.safety.min_separation_m if min_separation_m is None else min_separation_m
    if limit > 0:
        report["separation"] = _separation(run, truth, limit)
    if grid.size > 2 and steps:
        measured, missing_edges = measured_bearings(scenario, steps, grid)
        exc = excitation_over_time(scenario, measured, dt, window_s)
        if not exc["available"]:
            report["notes"].append(f"the controllers' steps span {t_end:.3g} s, too little for the excitation of the measured "
                                   f"bearings over windows of {window_s:g} s (give a shorter --window)")
        exc["edges_never_measured"] = missing_edges
        report["excitation_measured"] = _compact(exc)
        arrays["excitation_measured"] = exc
        arrays["excitation_grid"] = grid
        if truth is not None and truth.frames and not missing_edges:
            report["observer"], arrays["observer"] = _observer(scenario, steps, measured, grid, truth, dt)
    tracking = _tracking(steps, grid)
    if tracking is not None:
        report["tracking"] = tracking
    if run.controllers:
        report["response"], arrays["response"] = _responses(run)
    return report, arrays


def _tracking(steps: dict[int, list[dict]], grid: np.ndarray) -> dict | None:
    """How far each vehicle sat off its reference rho = p*_i + sigma on the position
    command path, e = p - rho, from the fade-in's end (FADE_IN_S) on; and the part of it
    common to every vehicle (the mean over them at each instant), which moves the whole
    formation where bearings cannot see it, against each vehicle's own. None without a
    position path (the ideal vehicle flies velocity targets, with no reference)."""
    from bpe_mav.vehicle.command import FADE_IN_S

    t_grid = grid[grid >= FADE_IN_S]
    errors = {}
    for v, st in sorted(steps.items()):
        rows = [s for s in st if s.get("sigma_m") is not None and s["t_s"] >= FADE_IN_S]
        if len(rows) < 2:
            continue
        t = np.array([s["t_s"] for s in rows])
        e = np.array([np.subtract(np.subtract(s["position_m"], s["desired_position_m"]), s["sigma_m"]) for s in rows])
        inside = (t_grid >= t[0]) & (t_grid <= t[-1])
        errors[v] = (inside, np.stack([np.interp(t_grid, t, e[:, k]) for k in range(e.shape[1])], axis=1))
    if not errors or t_grid.size < 2:
        return None
    both = np.all([inside for inside, _ in errors.values()], axis=0)  # instants every vehicle covers
    e = np.array([x[both] for _, x in errors.values()])  # (vehicles, instants, d)
    if e.shape[1] < 2:
        return None
    common = e.mean(axis=0)
    rms = lambda x: float(np.sqrt(np.mean(np.sum(x * x, axis=-1))))  # noqa: E731
    return {"from_s": FADE_IN_S, "common_rms_m": rms(common),
            "vehicles": [{"vehicle": v, "rms_m": rms(x), "own_rms_m": rms(x - common)} for v, x in zip(errors, e)]}


RESPONSE_VEHICLES = 16  # vehicles whose response analyze fits (a few seconds each)


def _responses(run: RunFiles) -> tuple[list[dict], dict]:
    """Each vehicle's commanded against achieved velocity and its fitted response: what the
    controller sent (/mavlink/out) against what the vehicle reported (/mavlink/in), fitted
    by ``bpe_mav.identify`` per stretch of one kind of target."""
    from bpe_mav.vehicle.response import simulate
    from bpe_mav.identify import identify, read_tracks

    report, arrays = [], {}
    for v in sorted(run.controllers)[:RESPONSE_VEHICLES]:
        tracks = {k: tr for k, tr in read_tracks(list(run.controllers[v])).items() if k == v}
        tr = tracks.get(v)
        if tr is None or not tr.cmd_t or not (tr.local_t or tr.global_t):
            continue
        try:
            fits = identify(tracks)
        except ValueError:
            continue
        report += [f.to_dict() for f in fits]
        order = np.argsort(tr.cmd_t, kind="stable")
        t_cmd, cmd = np.array(tr.cmd_t)[order], np.array(tr.cmd)[order]
        if tr.local_t:
            lo = np.argsort(tr.local_t, kind="stable")
            t_meas, v_meas = np.array(tr.local_t)[lo], np.array(tr.local)[lo][:, 2:4]
        else:
            go = np.argsort(tr.global_t, kind="stable")
            t_meas, v_meas = np.array(tr.global_t)[go], np.array(tr.global_v)[go]
        model = []
        for f in fits:  # the first-order velocity model of each stretch, as fitted
            targets = np.zeros((len(t_cmd), 3, 2))
            targets[:, 1] = cmd[:, 2:4]
            sel = (t_meas >= f.start_s) & (t_meas <= f.end_s)
            g, _, vm = simulate(f.velocity.response, False, t_cmd, targets, f.start_s, f.end_s, np.zeros(2), v_meas[sel][0])
            model.append((g, vm))
        arrays[v] = {"t_cmd": t_cmd, "v_cmd": cmd[:, 2:4], "t_meas": t_meas, "v_meas": v_meas, "model": model,
                     "fits": fits}
    return report, arrays


def _separation(run: RunFiles, truth, limit: float) -> dict:
    """Every breach of the minimum separation in the ground truth, and what the controllers saw."""
    out: dict = {"min_separation_m": limit}
    if truth is not None and truth.frames:
        keep = truth.t_s >= -1e-9
        out["breaches"] = separation_breaches(truth.t_s[keep], truth.positions_m[keep], limit)
    seen = [r.data for fs in run.controllers.values() for f in fs for r in read_messages(f, ["/controller/separation"])]
    out["controller_reports"] = sorted(seen, key=lambda d: (d["t_s"], d["vehicle"]))
    return out


def _desired_bearings(scenario: Scenario, t: np.ndarray) -> np.ndarray:
    from bpe_mav.formation.bearing import bearings

    g = scenario.graph()
    return bearings(scenario.motion().positions(t), g.tails, g.heads)


def _compact(exc: dict) -> dict:
    """The JSON form: mu over time sampled every second."""
    out = dict(exc)
    if exc.get("available"):
        step = max(1, len(exc["t_s"]) // max(1, int(exc["t_s"][-1]) + 1))
        out["t_s"] = exc["t_s"][::step]
        out["mu"] = exc["mu"][::step]
    return out


def _observer(scenario: Scenario, steps: dict[int, list[dict]], bearings: np.ndarray, grid: np.ndarray, truth: Truth, dt: float):
    """Theorem 1 on the recording: bearings and velocity commands only, started from zero."""
    n, d = scenario.n, scenario.dimension
    vel = np.zeros((grid.size, n, d))
    for v, st in steps.items():
        ts = np.array([s["t_s"] for s in st])
        cmd = np.array([s["command_enu_m_s"][:d] for s in st])
        idx = np.searchsorted(ts, grid + 1e-9, side="right") - 1
        ok = idx >= 0
        vel[ok, v - 1] = cmd[idx[ok]]
    valid = ~np.isnan(bearings).any(axis=(1, 2))
    first = int(np.argmax(valid))
    g = scenario.graph()
    est = run_observer(g.tails, g.heads, bearings[first:], vel[first:], dt, np.zeros((n, d)))
    t_obs = grid[first:]
    ti = np.searchsorted(truth.t_s, t_obs - 1e-9)
    ti = np.clip(ti, 0, truth.frames - 1)
    err = observer_error(est, truth.positions_m[ti])
    k = max(1, int(round(1.0 / dt)))
    return ({"t_s": t_obs[::k].tolist(), "error_norm_m": err[::k].tolist(), "initial_error_m": float(err[0]),
             "final_error_m": float(err[-1])}, (t_obs, err))


def write_csv(paths: list[Path], out_dir: Path) -> list[Path]:
    """One CSV per channel of every recording (nested values as JSON), for pandas users."""
    import csv

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for f in _all_files(paths):
        writers: dict[str, tuple] = {}
        try:
            for rec in read_messages(f):
                if rec.topic not in writers:
                    name = f.stem + rec.topic.replace("/", "__") + ".csv"
                    fh = open(out_dir / name, "w", newline="")
                    keys = list(rec.data)
                    w = csv.writer(fh)
                    w.writerow(["log_time_ns", *keys])
                    writers[rec.topic] = (fh, w, keys)
                    written.append(out_dir / name)
                fh, w, keys = writers[rec.topic]
                w.writerow([rec.log_time_ns, *(_cell(rec.data.get(k)) for k in keys)])
        finally:
            for fh, _, _ in writers.values():
                fh.close()
    return written


def _all_files(paths: list[Path]) -> list[Path]:
    out = []
    for p in paths:
        out += sorted(p.glob("*.mcap")) if p.is_dir() else [p]
    return out


def _cell(v):
    return json.dumps(v) if isinstance(v, (list, dict)) else v


def export_tlog(recordings: list[Path], out: Path) -> int:
    """The MAVLink traffic of recordings as one telemetry log: every frame, byte for byte as
    it went on the wire, stamped with the recording process's clock when it was received or
    sent; several files merged by that time. Returns the frames written."""
    import heapq

    from bpe_mav.record.reader import mavlink_frames
    from bpe_mav.record.tlog import TlogWriter

    with TlogWriter(out) as w:
        for ns, _, frame in heapq.merge(*(mavlink_frames(p) for p in recordings), key=lambda x: x[0]):
            w.write(ns // 1000, frame)
        return w.frames


def convert_tlog(tlog: Path, out: Path, scenario: Scenario | None, mission_start_unix_us: int | None) -> dict:
    """A telemetry log as MCAP: every message on /mavlink/in and, with a scenario, the swarm's
    positions (GLOBAL_POSITION_INT of sysids 1..n, about the scenario origin) on /truth/swarm,
    timed like the controllers time them (each vehicle's SYSTEM_TIME maps its time_boot_ms to
    GPS time), so ``analyze`` treats a real flight like a simulated one."""
    from bpe_mav.mavlink.clock import EARLIEST_GPS_TIME_US, MissionClock
    from bpe_mav.mavlink.codec import Codec
    from bpe_mav.mavlink.frames import EnuFrame, GeodeticOrigin
    from bpe_mav.record.tlog import read_tlog
    from bpe_mav.record.writer import Recorder
    from bpe_mav.record.schemas import SWARM_STATE

    codec = Codec(0, 0)
    frames = list(read_tlog(tlog, codec))
    if not frames:
        raise ConfigError(f"{tlog}: no MAVLink message found (not a telemetry log?)")
    if mission_start_unix_us is None:  # default: the first GPS time in the log, else its first record
        times = [m.time_unix_usec for _, m in frames if m.get_type() == "SYSTEM_TIME" and m.time_unix_usec >= EARLIEST_GPS_TIME_US]
        mission_start_unix_us = times[0] if times else frames[0][0]
    start = mission_start_unix_us
    meta = {"run": {"process": "log", "source": str(tlog), "epoch_unix_us": start, "mission_start_unix_us": start}}
    if scenario is not None:
        meta["scenario"] = {"json": json.dumps(scenario.to_dict()), "toml": scenario.text, "source": scenario.source}
    counts = {"messages": 0, "swarm_states": 0}
    clock = MissionClock(start)
    with Recorder(out, metadata=meta) as rec:
        if scenario is not None:
            rec.channel("/truth/swarm", SWARM_STATE.name, SWARM_STATE.schema)
            site = scenario.site
            frame = EnuFrame(GeodeticOrigin(site.origin_lat_deg, site.origin_lon_deg, site.origin_alt_m))
            latest: dict[int, tuple[float, list[float]]] = {}
            last_t = None
            period = 1.0 / scenario.control.rate_hz
        for ts, msg in frames:
            rec.write_mavlink("in", ts * 1000, msg.get_msgbuf())
            counts["messages"] += 1
            if scenario is None or not 1 <= msg.get_srcSystem() <= scenario.n:
                continue
            kind = msg.get_type()
            if kind == "SYSTEM_TIME":
                clock.observe(msg.get_srcSystem(), msg.time_unix_usec, msg.time_boot_ms)
            elif kind == "GLOBAL_POSITION_INT":
                t = clock.mission_time_s(msg.get_srcSystem(), msg.time_boot_ms)
                if t is None:
                    continue
                latest[msg.get_srcSystem()] = (t, list(frame.to_enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)))
                if len(latest) == scenario.n and (last_t is None or t - last_t >= period - 1e-6):
                    last_t = t
                    rec.write("/truth/swarm", int(start * 1000 + t * 1e9), SWARM_STATE.encode({
                        "t_s": t, "time_boot_ms": msg.time_boot_ms,
                        "positions_m": [latest[k][1] for k in range(1, scenario.n + 1)],
                        "fix_ages_s": [t - latest[k][0] for k in range(1, scenario.n + 1)],
                        "velocities_m_s": [[0.0, 0.0, 0.0]] * scenario.n, "commands_m_s": [None] * scenario.n,
                        "armed": [True] * scenario.n, "modes": [""] * scenario.n}))
                    counts["swarm_states"] += 1
    counts["malformed"] = codec.stats.malformed
    return counts
