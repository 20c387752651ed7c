"""Benchmark: what a frame of the swarm is made of, against the lockstep speed goals.

    python tools/bench_work.py [--seconds 20]

Flies the paper's 2-D square in one process (``bpe_mav.swarm``: lockstep, recording on),
once as it is, then once with the primitives that every hosting runs counted and timed
where they run: MAVLink decoding and framing (mavlink/codec.py), messages made into
records (record/mavlink.py), records written (record/writer.py), the law (controller/
law.py: step_laws, the steps due together in one call), the fleet's physics and its
telemetry (sim/physics.py, sim/telemetry.py). Then times each primitive again on inputs kept from the flight,
warm, in a tight loop.

Prints, per frame: each primitive's calls, its cost in the flight and warm; the rest of
the frame (everything around them: dispatch, bring-up and pacing checks, clocks,
fusion, the records' contents, stats); and the multiple of real time that the
primitives alone, at their warm cost, would leave room for, beside the goals (a
process per vehicle 20x, packed 50x, in one process 100x; frames of 20 ms). A process
per vehicle or a packed host does the same work per frame, plus its sockets.
"""

from __future__ import annotations

import argparse
import functools
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import bpe_mav.sim.telemetry as telemetry  # noqa: E402
from bpe_mav.api import load  # noqa: E402
import bpe_mav.controller.core as core  # noqa: E402
from bpe_mav.mavlink.codec import Codec  # noqa: E402
import bpe_mav.record.writer as writer  # noqa: E402
from bpe_mav.record.writer import Recorder  # noqa: E402
from bpe_mav.swarm import Swarm, SwarmOptions  # noqa: E402
from bpe_mav.sim.physics import FleetPhysics  # noqa: E402

KEEP = 400  # inputs kept per primitive for the warm replay
GOALS = (("a process per vehicle", 20), ("packed", 50), ("in one process", 100))
_depth = 0  # primitives under way (only the outermost is timed)


class Probe:
    """Counts and times one function where it runs, keeping some of its inputs."""

    def __init__(self, name: str, fn) -> None:
        self.name, self.fn = name, fn
        self.calls, self.seconds, self.inputs = 0, 0.0, []

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            global _depth
            if _depth:  # inside another primitive (a record's decode): its time is that one's
                return fn(*args, **kwargs)
            _depth += 1
            t0 = time.perf_counter()
            try:
                out = fn(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t0
                _depth -= 1
            self.calls += 1
            if len(self.inputs) < KEEP and self.calls % 7 == 0:
                self.inputs.append((args, kwargs))
            return out

        self.timed = timed

    def warm_s(self, replay=None) -> float:
        """Seconds per call on the kept inputs, best of five passes."""
        if not self.inputs:
            return 0.0
        run = replay or self.fn
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            for args, kwargs in self.inputs:
                run(*args, **kwargs)
            best = min(best, (time.perf_counter() - t0) / len(self.inputs))
        return best


def fly(seconds: float, out: Path) -> tuple[int, float]:
    sw = Swarm(load("paper_2d_square"), seconds, SwarmOptions(), out=out)
    t0 = time.perf_counter()
    frames = sw.run()
    return frames, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    plain = []
    for _ in range(3):
        with tempfile.TemporaryDirectory() as tmp:
            frames, wall = fly(args.seconds, Path(tmp))
            plain.append(wall / frames)
    frame_s = min(plain)

    probes = {
        "decode (per datagram)": (Codec, "decode"), "encode (a message)": (Codec, "encode"),
        "frame (a packed payload)": (Codec, "frame"), "write a record": (Recorder, "write"),
        "physics step": (FleetPhysics, "step"),
    }
    functions = {"law (the steps due, at once)": [(core, "step_laws")],
                 "datagram -> CDR records": [(writer, "records_of")], "telemetry payloads": [(telemetry, "payloads")]}
    made: dict[str, Probe] = {}
    saved = []
    for name, (owner, attr) in probes.items():
        saved.append((owner, attr, getattr(owner, attr)))
        made[name] = Probe(name, getattr(owner, attr))
        setattr(owner, attr, made[name].timed)
    for name, places in functions.items():
        made[name] = Probe(name, getattr(*places[0]))
        for owner, attr in places:
            saved.append((owner, attr, getattr(owner, attr)))
            setattr(owner, attr, made[name].timed)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            frames, _ = fly(args.seconds, Path(tmp))
            # writes replay into a recorder of their own, with the same topics
            scratch = Recorder(Path(tmp) / "replay.mcap")
            for (_, topic, *_), _kw in made["write a record"].inputs:
                scratch.channel(topic, "replay", {})
            write = made["write a record"].fn
            warm = {name: p.warm_s((lambda _rec, *a, **k: write(scratch, *a, **k)) if name == "write a record" else None)
                    for name, p in made.items()}
            scratch.close()
    finally:
        for owner, attr, fn in saved:
            setattr(owner, attr, fn)

    print(f"paper 2-D square, {args.seconds:.0f} s in one process, lockstep, recording on: {frame_s * 1e6:.0f} us a frame "
          f"({0.02 / frame_s:.1f}x real time), best of 3")
    print(f"  {'primitive':26s} {'calls/frame':>11s} {'in the flight':>14s} {'warm':>10s}")
    placed = warm_total = 0.0
    for name, p in made.items():
        per = p.calls / frames
        placed += p.seconds / frames
        warm_total += per * warm[name]
        print(f"  {name:26s} {per:11.1f} {p.seconds / frames * 1e6:11.0f} us {per * warm[name] * 1e6:7.0f} us"
              f"   ({warm[name] * 1e6:.2f} us a call warm, {p.seconds / max(p.calls, 1) * 1e6:.2f} in the flight)")
    rest = frame_s - placed
    print(f"  {'the primitives':26s} {'':11s} {placed * 1e6:11.0f} us {warm_total * 1e6:7.0f} us")
    print(f"  the rest of the frame (around the primitives): {rest * 1e6:.0f} us")
    print(f"  the primitives alone, warm, leave room for at most {0.02 / warm_total:.0f}x real time in one process; goals: "
          + ", ".join(f"{name} {goal}x ({20_000 / goal:.0f} us a frame)" for name, goal in GOALS))


if __name__ == "__main__":
    from figures import figures  # --figures: what it prints also goes to docs/figures/ (tools/figures.py)

    with figures("bench_work"):
        main()
