"""Telemetry logs (MAVProxy, QGroundControl, pymavlink): each record is a big-endian uint64
of Unix microseconds followed by one MAVLink frame. Gzipped logs are read as they are."""

from __future__ import annotations

import gzip
import struct
from pathlib import Path
from typing import Iterator

from bpe_mav.errors import ConfigError
from bpe_mav.mavlink.codec import Codec

_TS = struct.Struct(">Q")


def read_tlog(path: Path, codec: Codec | None = None) -> Iterator[tuple[int, object]]:
    """(unix_us, message) for every valid frame; damaged records are counted in ``codec.stats``."""
    codec = codec or Codec(0, 0)
    try:
        data = Path(path).read_bytes()
        if data[:2] == b"\x1f\x8b":
            data = gzip.decompress(data)
    except (OSError, EOFError) as exc:
        raise ConfigError(f"{path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    i, n = 0, len(data)
    while i + 9 <= n:
        magic = data[i + 8]
        if magic == 0xFD and i + 10 <= n:
            size = 12 + data[i + 9] + (13 if data[i + 10] & 0x01 else 0)
        elif magic == 0xFE:
            size = 8 + data[i + 9]
        else:
            codec.stats.malformed += 1
            i += 1  # lost sync: slide on until a timestamp and a frame line up again
            continue
        frame = data[i + 8:i + 8 + size]
        (ts,) = _TS.unpack_from(data, i)
        msgs = codec.decode(frame)
        if not msgs:
            i += 1
            continue
        for msg in msgs:
            yield ts, msg
        i += 8 + size


class TlogWriter:
    """Writes a telemetry log as MAVProxy does: per frame, its arrival time (big-endian
    uint64 Unix microseconds) and the frame's bytes. Flushed on close."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise ConfigError(f"{path}: cannot write: {exc.strerror or exc}") from None
        self.frames = 0

    def write(self, unix_us: int, frame: bytes) -> None:
        self._file.write(_TS.pack(unix_us) + frame)
        self.frames += 1

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
