"""Benchmark: MCAP recording throughput and analysis time.

    python tools/bench_record.py [--messages 1000000]

Writes N small JSON messages (a control step's size) through bpe_mav.record.Recorder
and, for comparison, through the bare mcap Writer; then reads them back.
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
    n = ap.parse_args().messages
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


if __name__ == "__main__":
    main()
