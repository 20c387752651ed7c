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
# A record's time must be a Unix time in microseconds between 2001 and 2100: any other
# value is junk that happened to look like a frame (a random frame passes its CRC once in
# 65,536 tries), and nanoseconds of it would not fit the recordings' uint64.
PLAUSIBLE_US = (1_000_000_000_000_000, 4_102_444_800_000_000)


def read_tlog(path: Path, codec: Codec | None = None) -> Iterator[tuple[int, object]]:
    """(unix_us, message) for every valid frame at a plausible time; damaged records, junk
    and messages outside the ardupilotmega dialect (whose CRC cannot be checked) are counted
    in ``codec.stats.malformed`` and dropped."""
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
        (ts,) = _TS.unpack_from(data, i)
        if not PLAUSIBLE_US[0] <= ts < PLAUSIBLE_US[1]:
            codec.stats.malformed += 1
            i += 1
            continue
        msgs = codec.decode(data[i + 8:i + 8 + size])
        if not msgs or msgs[0].get_type().startswith("UNKNOWN_"):
            if msgs:  # an id outside the dialect has no CRC seed to check it by: junk as often as not
                codec.stats.malformed += 1
                codec.stats.count("unknown message id")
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
