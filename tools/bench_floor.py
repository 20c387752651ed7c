"""Benchmark: what the processes-and-UDP pattern alone costs here, with no work in it.

    python tools/bench_floor.py lockstep              # the paper's 2-D run's message pattern
    python tools/bench_floor.py swarm [--counts 40,100] [--seconds 10]

The product's speed goals are bounded by the pattern they run on before any MAVLink,
law or recording: Python processes woken by UDP datagrams. This runs that pattern with
bare sockets and 100-byte payloads, so the figures are a ceiling for the real thing.

lockstep: a simulator process and 4 controller processes on the path 1-2-3-4. Per frame
the simulator sends each controller one datagram; each controller relays one to each
neighbour, waits for its neighbours' relays of that frame and answers; the simulator
waits for the 4 answers. Prints frames per second as multiples of real time at 50 Hz.

swarm: N controller processes on a ring and a simulator sending each one datagram at
50 Hz in real time; at 20 Hz each controller relays one datagram to its 2 neighbours and
answers. Controllers either wake on every datagram ("event") or sleep between control
steps and read what queued up ("batched", as the real controllers do in real time).
Prints each process's CPU share and the share of answers back within 0.1 s.
"""

from __future__ import annotations

import argparse
import os
import resource
import select
import socket
import time

PAYLOAD = bytes(100)
STOP = b"stop"


def _socket(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind(("127.0.0.1", port))
    return s


def _drain(sock: socket.socket):
    """Every datagram waiting on a non-blocking socket."""
    while True:
        try:
            yield sock.recv(2048)
        except BlockingIOError:
            return


def _frame(k: int) -> bytes:
    return k.to_bytes(4, "little") + PAYLOAD


# ------------------------------------------------------------------ lockstep


def _lockstep_controller(i: int, n: int, base: int) -> None:
    link, swarm = _socket(base + 10 + i), _socket(base + 100 + i)
    peers = [("127.0.0.1", base + 100 + j) for j in (i - 1, i + 1) if 0 <= j < n]
    sim = ("127.0.0.1", base)
    heard: dict[int, int] = {}
    own = None
    ep = select.epoll()
    ep.register(link.fileno(), select.EPOLLIN)
    ep.register(swarm.fileno(), select.EPOLLIN)
    link.setblocking(False)
    swarm.setblocking(False)
    while True:
        for fd, _ in ep.poll():
            sock = link if fd == link.fileno() else swarm
            for data in _drain(sock):
                if data == STOP:
                    return
                k = int.from_bytes(data[:4], "little")
                if sock is link:
                    own = k
                    for p in peers:
                        swarm.sendto(data, p)
                else:
                    heard[k] = heard.get(k, 0) + 1
        if own is not None and heard.get(own, 0) >= len(peers):
            link.sendto(_frame(own), sim)
            heard.pop(own)
            own = None


def lockstep(frames: int, base: int) -> None:
    n = 4
    sim = _socket(base)
    pids = []
    for i in range(n):
        pid = os.fork()
        if pid == 0:
            _lockstep_controller(i, n, base)
            os._exit(0)
        pids.append(pid)
    time.sleep(0.5)
    addrs = [("127.0.0.1", base + 10 + i) for i in range(n)]
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(frames):
        for a in addrs:
            sim.sendto(_frame(k), a)
        got = 0
        while got < n:
            if int.from_bytes(sim.recv(2048)[:4], "little") == k:
                got += 1
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    for a in addrs:
        sim.sendto(STOP, a)
    for pid in pids:
        os.waitpid(pid, 0)
    print(f"lockstep floor, 4 controllers on a path: {frames} frames in {wall:.2f} s = {frames / 50 / wall:.0f}x real time at 50 Hz "
          f"({1e6 * wall / frames:.0f} us a frame; simulator process {100 * cpu / wall:.0f}% of a core)")


# ------------------------------------------------------------------ swarm


def _swarm_controller(i: int, n: int, base: int, batched: bool, report: int) -> None:
    link, swarm = _socket(base + 10 + i), _socket(base + 5000 + i)
    link.setblocking(False)
    swarm.setblocking(False)
    peers = [("127.0.0.1", base + 5000 + (i + d) % n) for d in (-1, 1)]
    sim = ("127.0.0.1", base)
    next_ms, quiet_until = None, 0.0
    wakeups = 0
    while True:
        now = time.monotonic()
        if batched and now < quiet_until:
            time.sleep(quiet_until - now)
        select.select([swarm, link], [], [], 1.0)
        wakeups += 1
        for sock in (swarm, link):
            for data in _drain(sock):
                if data == STOP:
                    cpu = time.process_time()
                    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                    os.write(report, f"{i} {cpu:.4f} {wakeups} {rss}\n".encode())
                    return
                if sock is link:
                    ms = int.from_bytes(data[:4], "little")
                    if next_ms is None or ms >= next_ms:  # a control step: 20 Hz from 50 Hz
                        next_ms = ms + 50 if next_ms is None or ms - next_ms >= 50 else next_ms + 50
                        for p in peers:
                            swarm.sendto(data, p)
                        link.sendto(data[:4] + PAYLOAD, sim)
                        quiet_until = time.monotonic() + (next_ms - ms) / 1000.0 - 0.002


def swarm(n: int, seconds: float, base: int, batched: bool) -> None:
    r, w = os.pipe()
    pids = []
    for i in range(n):
        pid = os.fork()
        if pid == 0:
            os.close(r)
            _swarm_controller(i, n, base, batched, w)
            os._exit(0)
        pids.append(pid)
    os.close(w)
    sim = _socket(base)
    sim.setblocking(False)
    addrs = [("127.0.0.1", base + 10 + i) for i in range(n)]
    time.sleep(1.0)
    frames = int(seconds * 50)
    sent: dict[int, float] = {}
    on_time = answers = 0
    late_frames = 0
    t0, c0 = time.monotonic(), time.process_time()
    for k in range(frames):
        ms = 20 * k
        sent[ms] = time.monotonic()
        for a in addrs:
            sim.sendto(_frame(ms), a)
        deadline = t0 + (k + 1) * 0.02
        while True:
            try:
                data = sim.recv(2048)
            except BlockingIOError:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                select.select([sim], [], [], left)
                continue
            echo = int.from_bytes(data[:4], "little")
            answers += 1
            on_time += time.monotonic() - sent[echo] <= 0.1
        if time.monotonic() > deadline + 0.02:
            late_frames += 1
    wall, cpu = time.monotonic() - t0, time.process_time() - c0
    for a in addrs:
        sim.sendto(STOP, a)
    rows = []
    with os.fdopen(r) as f:
        for line in f:
            rows.append([float(x) for x in line.split()])
    for pid in pids:
        os.waitpid(pid, 0)
    share = [c / (wall + 1.0) for _, c, _, _ in rows]  # the second before frame 0 included
    wake = [k / (wall + 1.0) for _, _, k, _ in rows]
    expected = n * frames * 0.4  # 20 of 50 frames answered
    print(f"{n:4d} controllers, {'batched' if batched else 'event  '}: CPU per controller {100 * sum(share) / n:.2f}% of a core "
          f"({sum(wake) / n:.0f} wakeups/s), simulator {100 * cpu / wall:.0f}%; answers {answers / expected:.0%} of expected, "
          f"{on_time / max(1, answers):.1%} within 0.1 s; simulator frames over 20 ms late: {late_frames}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("lockstep", "swarm"))
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--counts", default="40,100")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--base-port", type=int, default=47000)
    args = ap.parse_args()
    if args.what == "lockstep":
        for _ in range(3):
            lockstep(args.frames, args.base_port)
    else:
        for n in (int(c) for c in args.counts.split(",")):
            for batched in (False, True):
                swarm(n, args.seconds, args.base_port, batched)


if __name__ == "__main__":
    from figures import figures  # --figures: what it prints also goes to docs/figures/ (tools/figures.py)

    with figures("bench_floor"):
        main()
