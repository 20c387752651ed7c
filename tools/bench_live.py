"""Benchmark: what the live view (bpe_mav/live.py) costs, and that a stalled viewer costs the flight nothing.

    python tools/bench_live.py cost [--count 50] [--seconds 20]
    python tools/bench_live.py stalled [--seconds 40] [--repeat 3]
    python tools/bench_live.py replay [--count 50] [--seconds 20] [--run DIR]

cost: N vehicles on a grid in real time (as ``tools/bench_run.py swarm``: PX4 flavour,
telemetry at 50 Hz, controllers at 20 Hz, packed as ``run`` packs them), flown three ways:
without a live view; with one and a Foxglove client reading everything; with one and a
client that subscribed to everything and then stopped reading. Prints the share of frames
in which each vehicle held a setpoint at most 0.1 s old (worst, mean), how fast the
simulator kept up, the live view's CPU (its share of a core while the swarm flew, from
the simulator's first ground truth to its last as written; and its CPU time from its
start to its end over the seconds flown), its peak memory, and how many scenes a second
of flight the reading client received.

replay: the live view's own work, apart from the machine's load: a run flown as ``cost``
flies it (its recordings flushed as for a view; or the run in ``--run``) is copied into
a new folder growing at 20 steps a second of wall time (at each step every file grows by
an equal share of its bytes) and followed by the live view's Follower, which makes its
scenes and logs them to a Foxglove server with no client; prints the view's CPU time a
step (a step is a 1/20 s cycle of the view) and the share of a core that makes at 20 a
second.

stalled: the paper's 2-D run in lockstep in one process (``run --in-process``), timed
without a live view, with one and a reading client, and with one and a stalled client,
each ``--repeat`` times, interleaved: the median of each.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402
import websockets.sync.client  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from foxglove_client import SUBPROTOCOL, collect  # noqa: E402  (tests/foxglove_client.py: a real client)
from bpe_mav.config import load_scenario  # noqa: E402
from bpe_mav.launcher import PLAN_FILE, launch, start_live, stop_live  # noqa: E402
from bpe_mav.plan import RunPlan, pack_size  # noqa: E402
from bpe_mav.record.reader import read_last  # noqa: E402
from bpe_mav.scenario import grid_scenario_toml  # noqa: E402
from bpe_mav.scene import topics  # noqa: E402

TICKS = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS  # utime, stime


def rss_kb(pid: int) -> int:
    return int(next(x for x in Path(f"/proc/{pid}/status").read_text().splitlines() if x.startswith("VmHWM")).split()[1])


def stall(address: str, n: int):
    """A client that subscribes to every channel, then never reads again (4 kB receive buffer)."""
    host, port = address.rsplit(":", 1)
    sock = socket.create_connection((host, int(port)))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    ws = websockets.sync.client.connect(f"ws://{address}", sock=sock, subprotocols=[SUBPROTOCOL], max_queue=1, max_size=None, legacy=True)
    channels: list = []
    while len(channels) < len(topics(n)):
        msg = json.loads(ws.recv(timeout=60))
        if msg["op"] == "advertise":
            channels += msg["channels"]
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in enumerate(channels)]}))
    return ws


class Viewer:
    """The live view of a run directory, with a reading or a stalled client; its CPU and memory sampled."""

    def __init__(self, out: Path, n: int, client: str) -> None:
        said: list[str] = []
        self.proc = start_live([out], "0", n, progress=said.append)
        self.address = said[0].split("ws://", 1)[1].split()[0]
        self.n, self.client = n, client
        self.got = None
        self.stalled = None
        self.samples: list[tuple[float, float, int]] = []
        self._reader = None
        if client == "reading":
            self._reader = threading.Thread(target=lambda: setattr(self, "got", collect(f"ws://{self.address}", 600)), daemon=True)
            self._reader.start()
        elif client == "stalled":
            self.stalled = stall(self.address, n)
        self._sampling = True
        self._sampler = threading.Thread(target=self._sample, daemon=True)
        self._sampler.start()

    def _sample(self) -> None:
        while self._sampling:
            try:
                self.samples.append((time.time(), cpu_s(self.proc.pid), rss_kb(self.proc.pid)))
            except OSError:
                return
            time.sleep(0.2)

    def cpu_between(self, t0: float, t1: float) -> float:
        """The view's CPU seconds between wall times t0 and t1 (from the samples, interpolated)."""
        t, c = np.array([x[0] for x in self.samples]), np.array([x[1] for x in self.samples])
        return float(np.interp(t1, t, c) - np.interp(t0, t, c))

    def stop(self) -> dict:
        self._sampling = False
        self._sampler.join(2)
        stop_live(self.proc)
        if self._reader is not None:
            self._reader.join(30)
        if self.stalled is not None:
            self.stalled.close_socket()
        (t0, c0, _), (t1, c1, _) = self.samples[0], self.samples[-1]
        out = {"cpu_s": c1 - c0, "wall_s": t1 - t0, "rss_mb": max(s[2] for s in self.samples) / 1024}
        if self.got is not None:
            tfs = [ns for t, ns, _ in self.got.messages if t == "/scene/tf"]
            span = (tfs[-1] - tfs[0]) / 1e9 if len(tfs) > 1 else 0.0
            out["scenes_s"] = (len(tfs) - 1) / span if span else 0.0  # a second of flight
        return out


def cost(n: int, seconds: float, base: int) -> None:
    tmp = Path(tempfile.mkdtemp())
    cfg = tmp / f"grid_{n}.toml"
    cfg.write_text(grid_scenario_toml(n, rate_hz=20.0))
    for how in ("none", "reading", "stalled"):
        out = tmp / how
        out.mkdir()
        plan = RunPlan(scenario_toml=load_scenario(cfg).to_toml(), scenario_source=str(cfg), duration_s=seconds, lockstep=False,
                       base_port=base, swarm_base_port=base + 2000, gcs_port=None, frame_rate_hz=50.0, telemetry_rate_hz=50.0,
                       pack=pack_size("auto", n), live=None if how == "none" else "0")
        plan.write(out / PLAN_FILE)
        viewer = Viewer(out, n, how) if how != "none" else None
        launch(n, plan, out, epoch_unix_us=int(time.time()) * 1_000_000, progress=lambda _: None)
        seen = viewer.stop() if viewer else None
        st = read_last(out / "sim.mcap", "/sim/stats").data
        if viewer is not None:  # the flight's wall span: its first and last ground truth as written
            with open(out / "sim.mcap", "rb") as fh:
                written = [m.publish_time for _, _, m in make_reader(fh).iter_messages(topics=["/truth/swarm"])]
            w0, w1 = written[0] / 1e9, written[-1] / 1e9
            seen["flight_share"] = viewer.cpu_between(w0, w1) / (w1 - w0)
        fresh = np.array([v["frames_fresh"] / max(1, v["frames_offboard"]) for v in st["vehicles"]])
        pace = st["timing"]["frames"] / 50.0 / st["timing"]["wall_s"]
        line = (f"{n} vehicles, {seconds:g} s real time, live view {'off' if how == 'none' else 'on, a ' + how + ' client'}: "
                f"setpoint on time worst {100 * fresh.min():5.1f}% mean {100 * fresh.mean():5.1f}% of frames, sim at {pace:.2f}x")
        if seen is not None:  # (a simulator slower than real time gives the view more wall time for the same flight)
            flown = st["timing"]["frames"] / 50.0
            line += (f"; the view {100 * seen['flight_share']:.1f}% of a core while the swarm flew "
                     f"({100 * seen['cpu_s'] / flown:.1f}% a second of flight counting its start and the bring-up), "
                     f"peak RSS {seen['rss_mb']:.0f} MiB")
            if "scenes_s" in seen:
                line += f", {seen['scenes_s']:.1f} scenes a second to the client"
        print(line, flush=True)


def stalled(seconds: float, repeat: int) -> None:
    import re
    import statistics
    import subprocess

    tmp = Path(tempfile.mkdtemp())
    speeds: dict[str, list[float]] = {"none": [], "reading": [], "stalled": []}
    for k in range(repeat):  # (interleaved, so that the machine's drift falls on all three alike)
        for how in speeds:
            out = tmp / f"{how}_{k}"
            argv = [sys.executable, "-m", "bpe_mav.cli", "run", "paper_2d_square", "--in-process", "--duration", str(seconds),
                    "--out", str(out)]
            if how != "none":
                argv += ["--live", "0"]
            proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
            client = None
            for line in proc.stdout:
                if line.startswith("live view: "):
                    address = line.split("ws://", 1)[1].split()[0]
                    if how == "reading":
                        client = threading.Thread(target=collect, args=(f"ws://{address}", 600), daemon=True)
                        client.start()
                    else:
                        client = stall(address, 4)
                got = re.search(r"([0-9.]+)x real time", line) if line.startswith("MAVLink run (") else None
                if got:
                    speeds[how].append(float(got.group(1)))
            proc.wait()
            if hasattr(client, "close_socket"):
                client.close_socket()
    base = statistics.median(speeds["none"])
    for how, got in speeds.items():
        med = statistics.median(got)
        print(f"paper 2-D run, {seconds:g} s in lockstep in one process, live view "
              f"{'off' if how == 'none' else 'on, a ' + how + ' client'}: median {med:.2f}x real time of {repeat} "
              f"({', '.join(f'{x:.2f}' for x in got)}), {100 * (med / base - 1):+.1f}% against no view", flush=True)


def replay(n: int, seconds: float, base: int, run: Path | None) -> None:
    from bpe_mav.live import RATE_HZ, Follower, Server

    if run is None:
        tmp = Path(tempfile.mkdtemp())
        cfg = tmp / f"grid_{n}.toml"
        cfg.write_text(grid_scenario_toml(n, rate_hz=20.0))
        run = tmp / "run"
        run.mkdir()
        plan = RunPlan(scenario_toml=load_scenario(cfg).to_toml(), scenario_source=str(cfg), duration_s=seconds, lockstep=False,
                       base_port=base, swarm_base_port=base + 2000, gcs_port=None, frame_rate_hz=50.0, telemetry_rate_hz=50.0,
                       pack=pack_size("auto", n), live="0")
        plan.write(run / PLAN_FILE)
        launch(n, plan, run, epoch_unix_us=int(time.time()) * 1_000_000, progress=lambda _: None)
    data = {f.name: f.read_bytes() for f in sorted(run.glob("*.mcap")) if f.name != "scene.mcap"}
    grown = Path(tempfile.mkdtemp()) / "run"
    grown.mkdir()
    files = {name: open(grown / name, "wb") for name in data}
    steps = int(seconds * RATE_HZ * 1.25)  # the flight and its bring-up
    follower, server = Follower([grown]), Server("127.0.0.1", 0, n)
    cpu = 0.0
    for k in range(1, steps + 1):
        for name, b in data.items():
            files[name].write(b[len(b) * (k - 1) // steps:len(b) * k // steps])
            files[name].flush()
        t = time.process_time()
        follower.step(server, k / RATE_HZ)
        cpu += time.process_time() - t
    server.close()
    scenes = follower.replay.count if follower.replay is not None else 0
    print(f"{n} vehicles, the live view replaying a {seconds:g} s run's recordings in {steps} steps of 1/{RATE_HZ:g} s: "
          f"{1e3 * cpu / steps:.2f} ms of CPU a step, {100 * cpu / steps * RATE_HZ:.1f}% of a core at {RATE_HZ:g} a second; "
          f"{scenes} scenes", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("cost", "stalled", "replay"))
    ap.add_argument("--count", type=int, default=50)
    ap.add_argument("--seconds", type=float)
    ap.add_argument("--base-port", type=int, default=41000)
    ap.add_argument("--repeat", type=int, default=3, help="stalled: runs of each kind (the median is given)")
    ap.add_argument("--run", type=Path, help="replay: a run's folder to replay (default: fly one)")
    args = ap.parse_args()
    if args.what == "cost":
        cost(args.count, args.seconds or 20.0, args.base_port)
    elif args.what == "replay":
        replay(args.count, args.seconds or 20.0, args.base_port, args.run)
    else:
        stalled(args.seconds or 40.0, args.repeat)


if __name__ == "__main__":
    from figures import figures  # --figures: what it prints also goes to docs/figures/ (tools/figures.py)

    with figures("bench_live"):
        main()
