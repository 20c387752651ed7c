"""Benchmark: the whole MAVLink path (simulator + controllers), hosted three ways.

    python tools/bench_run.py lockstep            # the paper's 2-D run, 100 s at 50 Hz
    python tools/bench_run.py swarm [--counts 20,50,100] [--seconds 20] [--pack K]

Each figure comes after the floor's (tools/bench_floor.py: the same processes-and-UDP
pattern with no work in it) measured in the same run, so that runs on different machines
compare.

lockstep: multiples of real time of ``bpe-mav run configs/paper_2d_square.toml`` with one
controller process per vehicle, with the four packed into one process (``--pack 4``) and
with the simulator and controllers in one process (``--in-process``); start-up excluded:
timed from the end of the simulator's first frame. Then the
controllers' latency from the newest position read to the command sent, and the
simulator's answer latency: from publishing a position to the setpoint answering it
arriving (the round trip a vehicle sees, sockets and sleeps included).

swarm: N vehicles on a ring in real time, PX4 flavour streaming GLOBAL_POSITION_INT
and LOCAL_POSITION_NED at 50 Hz, controllers at 20 Hz, ``--pack`` vehicles per process
(default 1: one process each). Prints the
share of frames in which each vehicle held a setpoint at most 0.1 s old (the worst
vehicle and the mean), how fast the simulator kept up (simulated over wall seconds:
below 1 the machine is overloaded and simulated time runs slow), its frame lateness,
and CPU (share of a core) and peak memory per vehicle.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

import numpy as np  # noqa: E402

import bench_floor  # noqa: E402  (tools/bench_floor.py: the same pattern with no work in it)
from bpe_mav.scenario import grid_scenario_toml  # noqa: E402
from bpe_mav.config import load_scenario  # noqa: E402
from bpe_mav.launcher import PLAN_FILE, launch  # noqa: E402
from bpe_mav.plan import RunPlan  # noqa: E402
from bpe_mav.record.reader import read_last, read_metadata  # noqa: E402


def last_stats(path: Path) -> dict:
    rec = read_last(path, "/sim/stats")
    assert rec is not None, f"{path}: no /sim/stats"
    return rec.data


def controller_stats(out: Path, n: int) -> list[dict]:
    return [{k: float(v) for k, v in read_metadata(out / f"controller_{i + 1}.mcap").get("stats", {}).items()} for i in range(n)]


def lockstep(base: int) -> None:
    cfg = ROOT / "configs" / "paper_2d_square.toml"
    scenario = load_scenario(cfg)
    for hosting in ("a process per vehicle", "packed, one process", "in-process swarm"):
        out = Path(tempfile.mkdtemp()) / "run"
        if hosting == "in-process swarm":
            from bpe_mav.swarm import Swarm

            Swarm(scenario, 100.0, out=out.parent).run()
            out = out.parent
        else:
            plan = RunPlan(scenario_toml=scenario.to_toml(), scenario_source=str(cfg), duration_s=100.0, base_port=base,
                           swarm_base_port=base + 100, gcs_port=None, pack=1 if hosting.startswith("a process") else 4)
            out.mkdir(parents=True)
            plan.write(out / PLAN_FILE)
            launch(4, plan, out, epoch_unix_us=int(time.time()) * 1_000_000, progress=lambda _: None)
        timing = last_stats(out / "sim.mcap")["timing"]
        ctl = controller_stats(out, 4)
        print(f"paper 2-D, 100 s at 50 Hz, lockstep, {hosting}: {timing['wall_s']:.1f} s wall = {100.0 / timing['wall_s']:.1f}x real time "
              f"(simulator CPU {100 * timing['cpu_s'] / timing['wall_s']:.0f}% of a core)")
        print(f"  controller latency newest position -> command: p50 {np.median([c['latency_p50_ms'] for c in ctl]):.2f} ms, "
              f"p99 {max(c['latency_p99_ms'] for c in ctl):.2f} ms (worst controller); answer latency at the simulator "
              f"p50 {timing['answer_latency_p50_ms']:.2f} ms, p99 {timing['answer_latency_p99_ms']:.2f} ms", flush=True)


def swarm(n: int, seconds: float, base: int, pack: int, client=None) -> None:
    tmp = Path(tempfile.mkdtemp())
    cfg = tmp / f"grid_{n}.toml"
    cfg.write_text(grid_scenario_toml(n, rate_hz=20.0))
    out = tmp / "run"
    t0 = time.monotonic()
    plan = RunPlan(scenario_toml=load_scenario(cfg).to_toml(), scenario_source=str(cfg), duration_s=seconds, lockstep=False,
                   base_port=base, swarm_base_port=base + 2000, gcs_port=None, frame_rate_hz=50.0, telemetry_rate_hz=50.0, pack=pack)
    out.mkdir()
    plan.write(out / PLAN_FILE)
    if client is None:
        launch(n, plan, out, epoch_unix_us=int(time.time()) * 1_000_000, progress=lambda _: None)
    else:  # on a Dask cluster's workers (bpe_mav/cluster.py; tools/bench_cluster.py makes one over namespaces)
        from bpe_mav.cluster import launch_on_cluster

        launch_on_cluster(n, plan, out, client, epoch_unix_us=int(time.time()) * 1_000_000, progress=lambda _: None)
    st = last_stats(out / "sim.mcap")
    fresh = np.array([v["frames_fresh"] / max(1, v["frames_offboard"]) for v in st["vehicles"]])
    ctl = controller_stats(out, n)[::pack]  # cpu_s and max_rss_kb are of the process: its first vehicle's file says
    wall = time.monotonic() - t0
    cpu = np.array([c["cpu_s"] for c in ctl]) / wall / pack
    rss = np.array([c["max_rss_kb"] for c in ctl]) / 1024 / pack
    t = st["timing"]
    pace = t["frames"] / 50.0 / t["wall_s"]
    print(f"{n:4d} vehicles: setpoint on time (<= 0.1 s old) worst {100 * fresh.min():5.1f}% mean {100 * fresh.mean():5.1f}% of frames; "
          f"sim at {pace:.2f}x real time, lateness p99 {t['lateness_p99_ms']:.1f} ms; per vehicle ({pack} per process) CPU "
          f"{100 * cpu.mean():.2f}% of a core, peak RSS {rss.mean():.1f} MiB; answer latency p50 {t['answer_latency_p50_ms']:.1f} ms p99 {t['answer_latency_p99_ms']:.1f} ms", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("lockstep", "swarm"))
    ap.add_argument("--counts", default="20,50,100")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--base-port", type=int, default=40000)
    ap.add_argument("--pack", type=int, default=1, help="swarm: vehicles per controller process")
    args = ap.parse_args()
    # first the floor (tools/bench_floor.py) on this machine as it is now: the figures below
    # are worth reading only beside it
    if args.what == "lockstep":
        bench_floor.lockstep(5000, args.base_port + 900)
        lockstep(args.base_port)
    else:
        for n in (int(c) for c in args.counts.split(",")):
            bench_floor.swarm(n, args.seconds, args.base_port + 5000, batched=True)
            swarm(n, args.seconds, args.base_port, args.pack)


if __name__ == "__main__":
    from figures import figures  # --figures: what it prints also goes to docs/figures/ (tools/figures.py)

    with figures("bench_run"):
        main()
