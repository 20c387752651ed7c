"""Soak: many vehicles in real time for a long time, recording everything.

    python tools/soak.py [--vehicles 100] [--minutes 10] [--out DIR]

Runs ``bpe-mav sim --count N`` in real time with full recording (ground truth and every
MAVLink message in and out) while this process, a load generator on N sockets, reads
everything and sends every vehicle a velocity setpoint at 20 Hz. Every 10 s it samples
the simulator's resident memory. At the end it reads the recording back with the mcap
library and compares, vehicle by vehicle, the messages recorded on /mavlink/out and
/mavlink/in with the simulator's own counters, and the datagrams this process received.

Prints memory at 1 minute and at the end (growth in per cent), and any vehicle whose
recording and counters disagree. (100 controller processes do not hold real time on two
cores, so the load generator stands in for them; see tools/bench_run.py for swarms.)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from bpe_mav.mavlink.codec import Codec  # noqa: E402
from bpe_mav.mavlink.translate import velocity_target  # noqa: E402
from bpe_mav.record.reader import is_complete, read_messages  # noqa: E402
from bpe_mav.sim.vehicle import sysid_of  # noqa: E402

sys.path.insert(0, str(ROOT / "tools"))
from bench_sim import bind_block, load_generator  # noqa: E402


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def soak(n: int, seconds: float, base: int, out: Path) -> dict:
    socks = bind_block(n, base)
    frames = [Codec(sysid_of(i), 191).encode(velocity_target(np.array([0.2, 0.0, 0.0]), 0, sysid_of(i))) for i in range(n)]
    record, stats_path = out / "soak.mcap", out / "stats.json"
    sim = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "sim", "--count", str(n), "--speedup", "1",
                            "--duration", str(seconds), "--base-port", str(base), "--gcs-port", "0",
                            "--record", str(record), "--stats", str(stats_path)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    memory: list[tuple[float, float]] = []

    def sample(elapsed_s: float) -> None:
        try:
            memory.append((elapsed_s, rss_mib(sim.pid)))
        except OSError:
            pass

    received, sent = load_generator(sim, socks, frames, every_s=10.0, on_every=sample)
    for s in socks:
        s.close()
    st = json.loads(stats_path.read_text())
    recorded_out, recorded_in = Counter(), Counter()
    for rec in read_messages(record, ["/mavlink/out", "/mavlink/in"]):
        (recorded_out if rec.topic.startswith("/mavlink/out/") else recorded_in)[rec.data["sysid"]] += 1
    mismatches = []
    for i, v in enumerate(st["vehicles"]):
        vid = i + 1
        if recorded_out[vid] != v["messages_out"] or recorded_in[vid] != v["messages_in"]:
            mismatches.append({"vehicle": vid, "counted_out": v["messages_out"], "recorded_out": recorded_out[vid],
                               "counted_in": v["messages_in"], "recorded_in": recorded_in[vid]})
    one_minute = next((m for t, m in memory if t >= 60.0), memory[0][1] if memory else float("nan"))
    return {"vehicles": n, "seconds": seconds, "complete": is_complete(record), "record_mib": record.stat().st_size / 2**20,
            "rss_at_1_min_mib": one_minute, "rss_end_mib": memory[-1][1] if memory else float("nan"),
            "memory_growth_pct": 100 * (memory[-1][1] / one_minute - 1) if memory else float("nan"),
            "messages_out": sum(v["messages_out"] for v in st["vehicles"]), "messages_in": sum(v["messages_in"] for v in st["vehicles"]),
            "datagrams_received": sum(received), "setpoints_sent": sum(sent),
            "setpoints_applied": sum(v["setpoints_applied"] for v in st["vehicles"]),
            "cpu_share": st["timing"]["cpu_s"] / st["timing"]["wall_s"], "lateness_p99_ms": st["timing"]["lateness_p99_ms"],
            "mismatches": mismatches, "memory": memory}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--base-port", type=int, default=31000)
    ap.add_argument("--out", type=Path, help="where the recording goes (default: a temporary directory)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bpe-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    r = soak(args.vehicles, args.minutes * 60, args.base_port, out)
    print(f"{r['vehicles']} vehicles, {r['seconds'] / 60:g} min real time: sim CPU {100 * r['cpu_share']:.0f}% of a core, "
          f"frame lateness p99 {r['lateness_p99_ms']:.1f} ms")
    print(f"memory (RSS): {r['rss_at_1_min_mib']:.1f} MiB at 1 min, {r['rss_end_mib']:.1f} MiB at the end: "
          f"{r['memory_growth_pct']:+.1f}%")
    print(f"recording {out / 'soak.mcap'}: {r['record_mib']:.0f} MiB, complete: {r['complete']}; "
          f"{r['messages_out']} messages out and {r['messages_in']} in counted by the simulator, "
          f"{len(r['mismatches'])} vehicles whose recording differs from the counters")
    for m in r["mismatches"][:10]:
        print(f"  {m}")
    print(f"load generator: {r['datagrams_received']} datagrams received, {r['setpoints_sent']} setpoints sent, "
          f"{r['setpoints_applied']} applied")


if __name__ == "__main__":
    from figures import figures  # --figures: what it prints also goes to docs/figures/ (tools/figures.py)

    with figures("soak"):
        main()
