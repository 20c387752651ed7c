"""Benchmark: MCAP recording throughput and analysis time.

    python tools/bench_record.py [--messages 1000000] [--analyze-seconds 400]

Writes N small JSON messages (a control step's size) through bpe_mav.record.Recorder
and, for comparison, through the bare mcap Writer; then reads them back. Then flies the
paper's 2-D scenario for --analyze-seconds in lockstep (about a million recorded
messages for 400 s) and times ``bpe-mav analyze`` on it.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from mcap.writer import CompressionType, Writer  # noqa: E402

from bpe_mav.record.reader import read_messages  # noqa: E402
from bpe_mav.record.writer import Recorder  # noqa: E402

PAYLOAD = {"t_s": 12.34, "time_boot_ms": 12340, "position_m": [0.1, 0.2], "saturated": False}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=1_000_000)
    ap.add_argument("--analyze-seconds", type=float, default=400.0)
    args = ap.parse_args()
    n = args.messages
    tmp = Path(tempfile.mkdtemp())
    t0 = time.perf_counter()
    with Recorder(tmp / "rec.mcap") as rec:
        rec.channel("/x", "bpe_mav.Bench", {"type": "object"})
        for k in range(n):
            rec.write("/x", k, PAYLOAD)
    t_rec = time.perf_counter() - t0
    t0 = time.perf_counter()
    with open(tmp / "bare.mcap", "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("bpe_mav.Bench", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        for k in range(n):
            w.add_message(cid, log_time=k, data=json.dumps(PAYLOAD, separators=(",", ":")).encode(), publish_time=k)
        w.finish()
    t_bare = time.perf_counter() - t0
    t0 = time.perf_counter()
    count = sum(1 for _ in read_messages(tmp / "rec.mcap"))
    t_read = time.perf_counter() - t0
    print(f"Recorder.write: {n / t_rec:,.0f} messages/s; bare mcap Writer with json.dumps: {n / t_bare:,.0f}/s; "
          f"read back {count:,} in {t_read:.1f} s ({count / t_read:,.0f}/s)")
    if args.analyze_seconds:
        import subprocess

        from mcap.reader import make_reader

        out = tmp / "run"
        subprocess.run([sys.executable, "-m", "bpe_mav.cli", "run", str(ROOT / "configs" / "paper_2d_square.toml"), "--duration",
                        str(args.analyze_seconds), "--out", str(out), "--gcs-port", "0", "--base-port", "41000",
                        "--swarm-base-port", "41100"], check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
        total = 0
        for f in out.glob("*.mcap"):
            with open(f, "rb") as fh:
                total += make_reader(fh).get_summary().statistics.message_count
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "bpe_mav.cli", "analyze", str(out), "--json", str(tmp / "a.json")],
                       check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
        print(f"analyze: a run of {args.analyze_seconds:g} s with {total:,} recorded messages in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    from figures import figures  # --figures: what it prints also goes to docs/figures/ (tools/figures.py)

    with figures("bench_record"):
        main()
