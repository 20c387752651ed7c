"""MCAP writer: JSON messages with JSON Schema, one channel per kind of data.

Timestamps are integer nanoseconds: ``log_time`` is autopilot (GPS or simulation)
Unix time, shared by every process of a run, so files merge by time; mission time is
``log_time - mission_start`` (mission_start is in the ``run`` metadata).
``publish_time`` is the wall clock of the writing process. The writer flushes a
chunk at least every ``flush_interval_s`` of wall time, so a process killed with
SIGKILL loses at most that much.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import orjson
from mcap.writer import CompressionType, Writer

from bpe_mav.errors import BpeMavError


_ORJSON = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS  # numpy values as numbers, NaN as null


class RecordingError(BpeMavError, OSError):
    """A recording could not be written."""


class Recorder:
    """Writes one MCAP file. Use ``channel`` once per topic, then ``write``."""

    def __init__(
        self,
        path: str | Path,
        *,
        profile: str = "bpe-mav",
        metadata: dict[str, dict[str, str]] | None = None,
        flush_interval_s: float = 1.0,
    ) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create recording: {exc.strerror or exc}") from None
        # 4 MiB chunks: the flush closes one every second anyway, and each chunk leaves an index
        # entry per channel in memory until the file is closed (about 5 KiB with 100 vehicles)
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=4 << 20)
        self._writer.start(profile=profile, library="bpe-mav")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._flush_interval = flush_interval_s
        self._last_flush = time.monotonic()
        self.messages = 0
        self.closed = False
        for name, data in (metadata or {}).items():
            self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> int:
        """Register (once) a JSON channel for ``topic`` with a JSON Schema; returns its id."""
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        sid = self._schemas.get(schema_name)
        if sid is None:
            sid = self._writer.register_schema(schema_name, "jsonschema", json.dumps(schema).encode())
            self._schemas[schema_name] = sid
        cid = self._writer.register_channel(topic, "json", sid)
        self._channels[topic] = cid
        self._seq[cid] = 0
        return cid

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any] | bytes) -> None:
        """Append one message (a dict, or JSON already encoded) to a registered topic."""
        cid = self._channels[topic]
        data = payload if isinstance(payload, bytes) else orjson.dumps(payload, option=_ORJSON)
        seq = self._seq[cid] = self._seq[cid] + 1
        self._writer.add_message(cid, log_time=int(log_time_ns), data=data, publish_time=time.time_ns(), sequence=seq)
        self.messages += 1
        now = time.monotonic()
        if now - self._last_flush >= self._flush_interval:
            self.flush()

    def flush(self) -> None:
        """Close the current chunk and push it to the OS (what a SIGKILL cannot take back)."""
        self._writer.flush()
        self._last_flush = time.monotonic()

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def close(self) -> None:
        """Write the summary and index: a complete, seekable file."""
        if self.closed:
            return
        self.closed = True
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
