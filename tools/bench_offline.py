"""Benchmark: offline simulation throughput in agent-steps per second.

    python tools/bench_offline.py [--agents 1000] [--seconds 20]

Runs the sampled law (50 Hz, zero-order hold) and the continuous law (RK4) on the
paper's 2-D scenario and on a random rotating (BPE) 3-D formation of --agents agents,
and prints agent-steps per second for each (an RK4 step counts once).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from bpe_mav.config import load_scenario
from bpe_mav.formation.generate import random_formation
from bpe_mav.vehicle.simulate import simulate_continuous, simulate_sampled

ROOT = Path(__file__).resolve().parent.parent


def measure(label: str, n: int, steps: int, fn) -> None:
    fn()  # warm up
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    print(f"{label:<44} {n:>5} agents {steps:>6} steps  {best:7.3f} s  {n * steps / best:12,.0f} agent-steps/s  {1e6 * best / steps:8.1f} us/step")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run")
    args = ap.parse_args()

    sc = load_scenario(ROOT / "configs" / "paper_2d_square.toml")
    g, m, p0, kp = sc.graph(), sc.motion(), sc.initial_positions(), sc.control.kp
    steps = int(args.seconds * 50)
    measure("paper 2-D, sampled 50 Hz", sc.n, steps, lambda: simulate_sampled(g, m, p0, kp=kp, rate_hz=50, duration_s=args.seconds))
    measure("paper 2-D, continuous RK4 dt=5 ms", sc.n, int(args.seconds / 0.005), lambda: simulate_continuous(g, m, p0, kp=kp, duration_s=args.seconds))

    rng = np.random.default_rng(0)
    n = args.agents
    g, m, p0 = random_formation(rng, n, 3, extra_edges=2 * n, spread_m=100.0)
    measure(f"random 3-D BPE, {g.m} edges, sampled 50 Hz", n, steps, lambda: simulate_sampled(g, m, p0, kp=1.0, rate_hz=50, duration_s=args.seconds))
    measure(f"random 3-D BPE, {g.m} edges, RK4 dt=20 ms", n, steps, lambda: simulate_continuous(g, m, p0, kp=1.0, duration_s=args.seconds, step_s=0.02))


if __name__ == "__main__":
    from figures import figures  # --figures: what it prints also goes to docs/figures/ (tools/figures.py)

    with figures("bench_offline"):
        main()
