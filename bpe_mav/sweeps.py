"""A study's points computed on Dask distributed, kept point by point, tabled.

``sweep(study)`` starts a local cluster on the machine's cores (a worker process per core,
one thread and one BLAS thread each: Dask's nanny sets OMP/MKL/OPENBLAS_NUM_THREADS=1 in
every worker it starts; Dask's profiler off), or uses the cluster of the ``client`` it is given, and submits
every point of the study not already computed. Each point is a pure function of itself
(``run_point``): the offline sampled law (``simulate``), the swarm in one process over
in-memory MAVLink in lockstep (``fly``), or a real ``bpe-mav run`` in lockstep (processes
and UDP). Dask runs a point again elsewhere when its worker dies.

The study's folder::

    points/KEY.json    one per point computed (written whole, then renamed: never half)
    results.csv        one row per point, in the study's order
    summary.csv        per setting (every axis but the seed): each metric's mean, spread,
                       low and high over the seeds
    plots/*.png        each metric against each axis, the seeds' band (bpe_mav/plots.py)
    flights/KEY/       with keep: a flown point's MCAP recordings and summary

A study started again in the same folder computes only the points without a result there
(a point that failed is tried again).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bpe_mav.errors import BpeMavError, ConfigError
from bpe_mav.study import Point, Study, load_study

METRICS = ("final_delta_m", "final_p_tilde_m", "shape_error_m", "time_to_1e-2_s", "decay_rate_per_s", "min_distance_m",
           "rejected_setpoints", "predicted_final_delta_m", "mu", "linearised_rate_per_s")
ROW_TAIL = ("status", "error", *METRICS, "wall_s", "host", "worker")
TABLE_EVERY_S = 2.0  # the table and the progress line at most this often while points come in


def run_point(point: Point, keep: str | None = None) -> dict[str, Any]:
    """One point's row: its settings, seed and what it measured (``status`` "ok"), or why it
    could not be flown (``status`` "failed", ``error`` one line). Deterministic but for
    ``wall_s``, ``host`` and ``worker``."""
    from bpe_mav.api import check, fly, simulate
    from bpe_mav.formation.metrics import linearised_rate
    from bpe_mav.scenario import parse_scenario

    t0 = time.perf_counter()
    row: dict[str, Any] = {"key": point.key, **dict(point.settings), "seed": point.seed, **{m: None for m in METRICS}}
    rejected = None  # (the offline law sends no setpoints)
    try:
        sc = parse_scenario(point.scenario_toml, f"point {point.key}")
        if point.runs == "simulate":
            summary = simulate(sc, duration_s=point.duration_s)
            row.update(_figures(summary.to_json(), float(summary.delta_norm[-1])))
        elif point.runs == "fly":
            out = Path(keep) / point.key if keep else None
            flight = fly(sc, duration_s=point.duration_s, out=out, stamp_bearings=point.stamp_bearings, flavour=point.flavour,
                         start=point.start)
            row.update(_figures(flight.report, float(flight.predicted.delta_norm[-1])))
            rejected = sum(v.get("sim_setpoints_rejected", 0) for v in flight.report["vehicles"])
        else:
            report = _run(point, keep)
            row.update(_figures(report, report["offline_final_delta_norm"]))
            rejected = sum(v.get("sim_setpoints_rejected", 0) for v in report["vehicles"])
        row["rejected_setpoints"] = rejected
        if point.duration_s > point.mu_window_s:
            row["mu"] = check(sc, window_s=point.mu_window_s).mu
        row["linearised_rate_per_s"] = linearised_rate(sc.graph(), sc.motion(), sc.control.kp)
        row.update(status="ok", error="")
    except BpeMavError as exc:
        row.update(status="failed", error=str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    row.update(wall_s=time.perf_counter() - t0, host=socket.gethostname(), worker=_worker())
    return row


def _figures(report: dict, predicted_final_delta_m: float) -> dict[str, Any]:
    """A row's figures from a run's summary (``Summary.to_json``, or what run writes to
    summary.json: the same keys)."""
    return {"final_delta_m": report["final_delta_norm"], "final_p_tilde_m": report["final_p_tilde_norm"],
            "shape_error_m": report["final_shape_error_m"], "time_to_1e-2_s": report["time_to_delta_1e-2_s"],
            "decay_rate_per_s": report["decay_rate_per_s"], "min_distance_m": report["min_distance_m"],
            "predicted_final_delta_m": predicted_final_delta_m}


def _worker() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return ""


def _run(point: Point, keep: str | None) -> dict:
    """A real ``bpe-mav run`` of the point in lockstep (processes and UDP, free ports): its
    summary.json."""
    with tempfile.TemporaryDirectory(prefix="bpe-mav-point-") as tmp:
        where = Path(keep) / point.key if keep else Path(tmp) / "run"
        cfg = Path(tmp) / f"point-{point.key}.toml"
        cfg.write_text(point.scenario_toml)
        argv = [sys.executable, "-m", "bpe_mav.cli", "run", str(cfg), "--lockstep", "--duration", repr(point.duration_s),
                "--flavour", point.flavour, "--start", point.start, "--out", str(where), "--gcs-port", "0", "--overwrite"]
        if not point.stamp_bearings:
            argv.append("--naive-bearings")
        proc = subprocess.run(argv, capture_output=True, text=True)
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
            raise BpeMavError(f"bpe-mav run exited {proc.returncode}: {last}")
        return json.loads((where / "summary.json").read_text())


@dataclass(frozen=True, slots=True)
class StudyResult:
    """What ``sweep`` did: the folder, the table and its rows, how many points it computed
    now, found computed before, and saw fail; its wall time, and of that the time from
    the first point submitted to the last one back."""

    out: Path
    table: Path
    rows: list[dict[str, Any]]
    computed: int
    reused: int
    failed: int
    wall_s: float
    compute_wall_s: float


def default_out(study: Study) -> Path:
    return Path("studies") / study.name


def sweep(study: Study | str | Path, *, client: Any = None, out: str | Path | None = None, keep: bool = False,
          workers: int | None = None, progress: Callable[[str], None] | None = None) -> StudyResult:
    """Compute a study's points on Dask and write its folder (module docstring).

    Parameters
    ----------
    study
        A study (``bpe_mav.study.load_study``) or its file.
    client
        A ``distributed.Client`` of the cluster to use; default: a local cluster of
        ``workers`` processes (default: the machine's cores), closed at the end.
    out
        The study's folder (default ``studies/NAME``); a study started again there
        computes only what is missing.
    keep
        Keep each flown point's recordings under ``out/flights/KEY`` (written there by the
        workers: on machines of their own, ``out`` on a file system they share).
    workers
        The local cluster's worker processes.
    progress
        Called with a line now and then (points done, failed, rate, time left).

    Raises
    ------
    ConfigError
        A bad study or point (before anything runs), or a folder that holds another study.
    """
    t0 = time.perf_counter()
    if not isinstance(study, Study):
        study = load_study(study)
    points = study.points()  # every point checked before anything starts
    out = Path(out) if out is not None else default_out(study)
    _claim(out, study)
    done = _stored(out, points)
    todo = [p for p in points if p.key not in done]
    say = progress or (lambda line: None)
    computed = 0
    compute_wall_s = 0.0
    if todo:
        cluster = None
        if client is None:
            import dask
            from distributed import Client, LocalCluster

            quiet = logging.getLogger("distributed").getEffectiveLevel() >= logging.ERROR
            with dask.config.set({"distributed.worker.profile.enabled": False}):  # its sampling of the stack, 4-5% of a point
                cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                                       dashboard_address=":0", silence_logs=logging.ERROR if quiet else logging.INFO)
            client = Client(cluster)
        try:
            dashboard = _dashboard(client)
            say(f"sweep {study.name}: {len(todo)} of {len(points)} points to compute ({len(done)} done before), "
                f"{_n_workers(client)} workers" + (f", dashboard {dashboard}" if dashboard else ""))
            keep_dir = str((out / "flights").resolve()) if keep and study.runs != "simulate" else None
            t_compute = time.perf_counter()
            computed = _compute(client, todo, keep_dir, out, points, done, say)
            compute_wall_s = time.perf_counter() - t_compute
        finally:
            if cluster is not None:
                client.close()
                cluster.close()
    rows = [done[p.key] for p in points]
    table = write_tables(out, study, rows)
    from bpe_mav.plots import plot_study

    plot_study(out / "plots", study, rows)
    return StudyResult(out=out, table=table, rows=rows, computed=computed, reused=len(points) - len(todo),
                       failed=sum(r["status"] != "ok" for r in rows), wall_s=time.perf_counter() - t0,
                       compute_wall_s=compute_wall_s)


def run_points(points: list[Point], keep: str | None = None) -> list[dict[str, Any]]:
    """Several points' rows, one after the other (a task of short points)."""
    return [run_point(p, keep) for p in points]


def _tasks(todo: list[Point], workers: int) -> list[list[Point]]:
    """The points in tasks: one a task when flown; short offline points in runs of up to
    OFFLINE_PER_TASK, at least TASKS_PER_WORKER tasks a worker (so that Dask's cost a task,
    a millisecond or more, is paid once for many points of tens of milliseconds)."""
    if not todo or todo[0].runs != "simulate":
        return [[p] for p in todo]
    size = max(1, min(OFFLINE_PER_TASK, len(todo) // (TASKS_PER_WORKER * max(1, workers))))
    return [todo[k:k + size] for k in range(0, len(todo), size)]


OFFLINE_PER_TASK, TASKS_PER_WORKER = 25, 8


def _compute(client: Any, todo: list[Point], keep: str | None, out: Path, points: list[Point], done: dict, say) -> int:
    """The points to do computed on the cluster, each row stored as it comes: how many."""
    from distributed import KilledWorker, as_completed

    tasks = _tasks(todo, _n_workers(client))
    futures = client.map(run_points, tasks, keep=keep, key=[f"bpe-mav-points-{t[0].key}-{len(t)}" for t in tasks], pure=False)
    by_key = {f.key: t for f, t in zip(futures, tasks)}
    t_start = last = time.monotonic()
    computed = failed = 0
    for fut in as_completed(futures):
        task = by_key[fut.key]
        try:
            rows = fut.result()
        except KilledWorker:
            rows = [{"key": p.key, **dict(p.settings), "seed": p.seed, **{m: None for m in METRICS}, "status": "failed",
                     "error": "its worker died every time it ran it", "wall_s": None, "host": "", "worker": ""} for p in task]
        for point, row in zip(task, rows):
            _store(out, row)
            done[point.key] = row
            computed += 1
            failed += row["status"] != "ok"
        now = time.monotonic()
        if now - last >= TABLE_EVERY_S or computed == len(todo):
            last = now
            rate = computed / max(now - t_start, 1e-9)
            left = (len(todo) - computed) / rate
            say(f"sweep: {computed}/{len(todo)} points, {failed} failed, {rate:.3g} points/s, about {left:.0f} s left")
            write_tables(out, None, [done[p.key] for p in points if p.key in done])
    return computed


def _dashboard(client: Any) -> str | None:
    try:
        info = client.scheduler_info()
        return client.dashboard_link if "dashboard" in info.get("services", {}) else None
    except Exception:  # no dashboard: bokeh not installed where the scheduler runs
        return None


def _n_workers(client: Any) -> int:
    return len(client.scheduler_info().get("workers", {}))


def _claim(out: Path, study: Study) -> None:
    """The folder made, or taken again for a study of the same name (its axes may have
    changed: the points it shares with the earlier one are kept); another study's refused."""
    mark = out / "study.json"
    if mark.exists():
        try:
            earlier = json.loads(mark.read_text()).get("name")
        except (OSError, ValueError, AttributeError):
            earlier = None
        if earlier != study.name:
            raise ConfigError(f"{out}: holds the study {earlier!r}, not {study.name!r}: give another --out")
    elif out.exists() and any(out.iterdir()):
        raise ConfigError(f"{out}: not empty and not a study's folder: give another --out")
    (out / "points").mkdir(parents=True, exist_ok=True)
    _atomic(mark, json.dumps({"name": study.name, "source": study.source, "points": study.size()}))
    _atomic(out / "study.toml", study.text)


def _stored(out: Path, points: list[Point]) -> dict[str, dict]:
    """The rows already computed for these points (status ok; a file that is not a row is
    ignored, and the point computed again)."""
    rows = {}
    for p in points:
        f = out / "points" / f"{p.key}.json"
        try:
            row = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(row, dict) and row.get("key") == p.key and row.get("status") == "ok":
            rows[p.key] = row
    return rows


def _store(out: Path, row: dict) -> None:
    _atomic(out / "points" / f"{row['key']}.json", json.dumps(row))


def _atomic(path: Path, text: str) -> None:
    """Written to a temporary file beside it, then renamed over it: never half-written."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def columns(rows: list[dict]) -> list[str]:
    """The table's columns: key, the settings (in the order first seen), seed, the metrics."""
    head: list[str] = []
    for r in rows:
        for k in r:
            if k not in head and k not in ROW_TAIL and k not in ("key", "seed"):
                head.append(k)
    return ["key", *head, "seed", *ROW_TAIL]


def _csv(rows: list[dict], cols: list[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow(["" if r.get(c) is None else (repr(r[c]) if isinstance(r[c], float) else r[c]) for c in cols])
    return buf.getvalue()


def write_tables(out: Path, study: Study | None, rows: list[dict]) -> Path:
    """results.csv (and, with the study, summary.csv), each written whole and renamed."""
    table = out / "results.csv"
    _atomic(table, _csv(rows, columns(rows)))
    if study is not None:
        srows, scols = summarize(study, rows)
        _atomic(out / "summary.csv", _csv(srows, scols))
    return table


SUMMARY_METRICS = ("final_delta_m", "shape_error_m", "time_to_1e-2_s", "decay_rate_per_s", "min_distance_m",
                   "rejected_setpoints", "predicted_final_delta_m", "wall_s")


def summarize(study: Study, rows: list[dict]) -> tuple[list[dict], list[str]]:
    """Per setting (the axes' values; the seeds pooled): ok and failed counts, and each
    metric's mean, standard deviation (over the seeds, ddof 1), low and high."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(json.dumps(r.get(a)) for a in study.axis_names), []).append(r)
    out = []
    for rs in groups.values():
        s: dict[str, Any] = {a: rs[0].get(a) for a in study.axis_names}
        ok = [r for r in rs if r["status"] == "ok"]
        s.update(points=len(rs), failed=len(rs) - len(ok))
        for m in SUMMARY_METRICS:
            v = np.array([r[m] for r in ok if r.get(m) is not None], dtype=float)
            s[f"{m}_mean"] = float(v.mean()) if v.size else None
            s[f"{m}_std"] = float(v.std(ddof=1)) if v.size > 1 else None
            s[f"{m}_min"] = float(v.min()) if v.size else None
            s[f"{m}_max"] = float(v.max()) if v.size else None
        out.append(s)
    cols = [*study.axis_names, "points", "failed"] + [f"{m}_{k}" for m in SUMMARY_METRICS for k in ("mean", "std", "min", "max")]
    return out, cols


def read_table(path: str | Path) -> list[dict[str, Any]]:
    """results.csv back as rows (numbers as floats, empty cells as None; strings as they are)."""
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            rows.append({k: v if k in TEXT_COLUMNS else _cell(v) for k, v in r.items()})
    return rows


TEXT_COLUMNS = ("key", "status", "error", "host", "worker")


def _cell(v: str) -> Any:
    if v == "":
        return None
    if v in ("True", "False"):
        return v == "True"
    try:
        x = float(v)
    except ValueError:
        return v
    return x if not math.isnan(x) else None
