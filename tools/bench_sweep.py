"""Benchmark: studies on Dask against a plain loop.

    python tools/bench_sweep.py offline [--points 1000] [--workers 2]
    python tools/bench_sweep.py flown [--seeds 20] [--seconds 30] [--workers 2]

offline: a study of ``--points`` points of the offline sampled law (the paper's square,
10 s each, a seeded initial spread), computed by a plain loop over ``run_point`` in this
process, then by ``bpe_mav.sweep`` on a local cluster of ``--workers`` processes made as
``sweep`` makes its own (Dask's profiler off), started before the clock starts, as a study
on a running cluster sees it; the loop's half before
the sweep and half after; and, for the machine's own ceiling, the points split between
``--workers`` plain processes (multiprocessing, no Dask). Prints points a second of
each, the ratios, and the scheduling
overhead a point: the workers' time from the first point submitted to the last one back,
beyond the points' own compute time, per point.

flown: a 2 x 3 x ``--seeds`` study flown through MAVLink in one process in lockstep
(``fly``; stamped and naive bearings, three link delays, seeded jitter and loss), on a
local cluster: wall time, the points' summed compute time and the CPU use of the cluster.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bpe_mav.study import parse_study  # noqa: E402
from bpe_mav.sweeps import run_point, sweep  # noqa: E402


def loop(part: list) -> float:
    """The points one after the other in this process: seconds a point."""
    t0 = time.perf_counter()
    for p in part:
        run_point(p)
    return (time.perf_counter() - t0) / len(part)


def offline(points: int, workers: int) -> None:
    from distributed import Client, LocalCluster

    seeds = max(1, points // 4)
    text = f"""
name = "bench_offline"
scenario = "paper_2d_square"
runs = "simulate"
seeds = {seeds}
initial_spread_m = 0.3
[set]
duration_s = 10.0
[axes]
"control.kp" = [0.5, 1.0, 1.5, 2.0]
"""
    study = parse_study(text)
    pts = study.points()

    before = loop(pts[: len(pts) // 2])  # the loop before and after the sweep: this machine's speed drifts
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(workers) as pool:  # the machine's own ceiling: plain processes, no Dask
        t0 = time.perf_counter()
        pool.map(loop, [pts[k::workers] for k in range(workers)])
        plain_s = time.perf_counter() - t0
    import dask

    with tempfile.TemporaryDirectory() as tmp, dask.config.set({"distributed.worker.profile.enabled": False}), \
            LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, Client(cluster) as client:
        client.wait_for_workers(workers)
        result = sweep(study, client=client, out=Path(tmp) / "study")
    after = loop(pts[len(pts) // 2:])
    per_point = (before + after) / 2
    compute_s = sum(r["wall_s"] for r in result.rows)
    n = len(pts)
    print(f"{n} offline points (the paper's square, 10 s each): a loop {1 / per_point:.1f} points/s ({per_point * 1e3:.1f} ms a point: "
          f"{before * 1e3:.1f} before the sweep, {after * 1e3:.1f} after)")
    print(f"{workers} plain processes (multiprocessing, the points split between them, no Dask): {n / plain_s:.1f} points/s "
          f"({plain_s:.1f} s, start-up included): {per_point * n / plain_s:.2f}x the loop")
    print(f"sweep on {workers} workers: {n / result.compute_wall_s:.1f} points/s from the first point submitted to the last back "
          f"({result.compute_wall_s:.1f} s): {per_point * n / result.compute_wall_s:.2f}x the loop; {n / result.wall_s:.1f} points/s "
          f"({result.wall_s:.1f} s) with the points checked, the tables and the plots")
    print(f"scheduling overhead: {(result.compute_wall_s * workers - compute_s) / n * 1e3:.1f} ms a point of the workers' time beyond "
          f"the points' own {compute_s / n * 1e3:.1f} ms")


def flown(seeds: int, seconds: float, workers: int) -> None:
    import resource

    text = f"""
name = "bench_flown"
scenario = "paper_2d_square"
runs = "fly"
seeds = {seeds}
[set]
duration_s = {seconds!r}
"link.jitter_s" = 0.02
"link.loss" = 0.05
[axes]
stamp_bearings = [true, false]
"link.latency_s" = [0.0, 0.05, 0.1]
"""
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "flown.toml"
        f.write_text(text)
        t0 = time.perf_counter()
        c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        s0 = resource.getrusage(resource.RUSAGE_SELF)
        result = sweep(f, out=Path(tmp) / "study", workers=workers)
        wall = time.perf_counter() - t0
        c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        s1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime) + (s1.ru_utime + s1.ru_stime - s0.ru_utime - s0.ru_stime)
    compute = sum(r["wall_s"] for r in result.rows)
    print(f"2 x 3 x {seeds} flown study (fly, lockstep, {seconds:g} s each), {len(result.rows)} points on {workers} workers: "
          f"{wall:.0f} s wall, the points' own {compute:.0f} s ({compute / len(result.rows):.1f} s a point), "
          f"CPU {cpu:.0f} s ({cpu / wall / workers:.0%} of {workers} cores), {result.failed} failed")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("offline", "flown"))
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if args.what == "offline":
        offline(args.points, args.workers)
    else:
        flown(args.seeds, args.seconds, args.workers)


if __name__ == "__main__":
    from figures import figures  # --figures: what it prints also goes to docs/figures/ (tools/figures.py)

    with figures("bench_sweep"):
        main()
