"""Benchmark: how many vehicles the simulator serves in real time, and lockstep speed.

    python tools/bench_sim.py scale [--counts 100,250,500,1000] [--seconds 20]
    python tools/bench_sim.py lockstep [--seconds 60]

scale: ``bpe-mav sim --count N`` in real time (PX4 flavour: GLOBAL_POSITION_INT and
LOCAL_POSITION_NED at 50 Hz and the other default streams) while this process, a load
generator on N sockets, reads everything and sends each vehicle a velocity setpoint at
20 Hz. Prints the simulator's CPU use (share of one core), how late its frames started
(p50 / p99 / max) and the setpoints it applied; first, the machine's own floor for
frame lateness: how late a bare 20 ms ``epoll`` wait returns, with nothing else to do.

lockstep: 4 vehicles in lockstep, each answered at once by a minimal responder (this
process): frames per second and multiples of real time at 50 Hz.
"""

from __future__ import annotations

import argparse
import json
import selectors
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bpe_mav.mavlink.codec import Codec  # noqa: E402
from bpe_mav.mavlink.translate import velocity_target  # noqa: E402
from bpe_mav.sim.vehicle import sysid_of  # noqa: E402

import numpy as np  # noqa: E402


def bind_block(n: int, base: int) -> list[socket.socket]:
    socks = []
    for i in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind(("127.0.0.1", base + i))
        s.setblocking(False)
        socks.append(s)
    return socks


def load_generator(sim: subprocess.Popen, socks: list[socket.socket], frames: list[bytes], *,
                   every_s: float | None = None, on_every=None) -> tuple[list[int], list[int]]:
    """Until ``sim`` exits: read everything each vehicle sends and answer each with its
    setpoint frame at 20 Hz; call ``on_every(elapsed_s)`` every ``every_s``. Returns the
    datagrams received and the setpoints sent, per vehicle."""
    sel = selectors.DefaultSelector()
    for i, s in enumerate(socks):
        sel.register(s, selectors.EVENT_READ, i)
    n = len(socks)
    peers: list[tuple | None] = [None] * n
    received, sent = [0] * n, [0] * n
    t0 = time.monotonic()
    next_send, next_call = t0, t0 + (every_s or 1e18)
    while sim.poll() is None:
        for key, _ in sel.select(0.005):
            s = key.fileobj
            while True:
                try:
                    _, addr = s.recvfrom(65535)
                except BlockingIOError:
                    break
                received[key.data] += 1
                peers[key.data] = addr
        now = time.monotonic()
        if now >= next_send:
            next_send += 0.05  # 20 Hz
            for i, addr in enumerate(peers):
                if addr is not None:
                    socks[i].sendto(frames[i], addr)
                    sent[i] += 1
        if now >= next_call:
            next_call += every_s
            on_every(now - t0)
    sel.close()
    return received, sent


def timer_floor(seconds: float = 10.0) -> dict:
    """How late this machine wakes a process from a 20 ms epoll wait (ms): the least frame
    lateness any real-time loop here can show."""
    ep = selectors.DefaultSelector()
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ep.register(s, selectors.EVENT_READ)
    late = []
    for _ in range(int(seconds / 0.02)):
        t0 = time.monotonic()
        ep.select(0.02)
        late.append(time.monotonic() - t0 - 0.02)
    ep.close()
    s.close()
    ms = np.array(late) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max())}


def scale(n: int, seconds: float, base: int) -> dict:
    socks = bind_block(n, base)
    codecs = [Codec(sysid_of(i), 191) for i in range(n)]
    frames = [codecs[i].encode(velocity_target(np.array([0.5, 0.0, 0.0]), 0, sysid_of(i))) for i in range(n)]
    stats_path = Path(tempfile.mkdtemp()) / "stats.json"
    sim = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "sim", "--count", str(n), "--speedup", "1",
                            "--duration", str(seconds), "--base-port", str(base), "--gcs-port", "0", "--stats", str(stats_path)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    received = sum(load_generator(sim, socks, frames)[0])
    for s in socks:
        s.close()
    st = json.loads(stats_path.read_text())
    t = st["timing"]
    applied = sum(v["setpoints_applied"] for v in st["vehicles"])
    return {"vehicles": n, "cpu_share": t["cpu_s"] / t["wall_s"], "lateness_p50_ms": t["lateness_p50_ms"],
            "lateness_p99_ms": t["lateness_p99_ms"], "lateness_max_ms": t["lateness_max_ms"],
            "setpoints_applied_per_s": applied / t["wall_s"], "datagrams_received_per_s": received / t["wall_s"]}


def lockstep(seconds: float, base: int) -> dict:
    n = 4
    socks = bind_block(n, base)
    sel = selectors.DefaultSelector()
    for i, s in enumerate(socks):
        sel.register(s, selectors.EVENT_READ, i)
    rx = [Codec(245, 190) for _ in range(n)]
    tx = [Codec(i + 1, 191) for i in range(n)]
    stats_path = Path(tempfile.mkdtemp()) / "stats.json"
    sim = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "sim", str(ROOT / "configs" / "paper_2d_square.toml"),
                            "--lockstep", "--duration", str(seconds), "--base-port", str(base), "--gcs-port", "0",
                            "--stats", str(stats_path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    while sim.poll() is None:
        for key, _ in sel.select(0.05):
            i, s = key.data, key.fileobj
            while True:
                try:
                    data, addr = s.recvfrom(65535)
                except BlockingIOError:
                    break
                for msg in rx[i].decode(data):
                    if msg.get_msgId() == 33:
                        s.sendto(tx[i].encode(velocity_target(np.zeros(3), msg.time_boot_ms, i + 1)), addr)
    for s in socks:
        s.close()
    t = json.loads(stats_path.read_text())["timing"]
    return {"frames": t["frames"], "frames_per_s": t["frames"] / t["wall_s"], "real_time_x": seconds / t["wall_s"],
            "sim_cpu_share": t["cpu_s"] / t["wall_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("scale", "lockstep"))
    ap.add_argument("--counts", default="100,250,500,1000")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--base-port", type=int, default=30000)
    args = ap.parse_args()
    if args.what == "scale":
        f = timer_floor()
        print(f"this machine: a bare 20 ms epoll wait returns late by p50 {f['p50_ms']:.2f} ms, p99 {f['p99_ms']:.2f} ms, "
              f"max {f['max_ms']:.1f} ms", flush=True)
        for n in (int(c) for c in args.counts.split(",")):
            r = scale(n, args.seconds, args.base_port)
            print(f"{n:5d} vehicles: sim CPU {100 * r['cpu_share']:5.1f}% of a core, frame lateness p50 {r['lateness_p50_ms']:6.2f} ms "
                  f"p99 {r['lateness_p99_ms']:7.2f} ms max {r['lateness_max_ms']:7.1f} ms, setpoints applied {r['setpoints_applied_per_s']:8.0f}/s, "
                  f"datagrams out {r['datagrams_received_per_s']:8.0f}/s", flush=True)
    else:
        r = lockstep(args.seconds, args.base_port)
        print(f"lockstep, 4 vehicles, minimal responders: {r['frames_per_s']:.0f} frames/s = {r['real_time_x']:.1f}x real time at 50 Hz "
              f"(sim CPU {100 * r['sim_cpu_share']:.0f}% of a core)")


if __name__ == "__main__":
    from figures import figures  # --figures: what it prints also goes to docs/figures/ (tools/figures.py)

    with figures("bench_sim"):
        main()
