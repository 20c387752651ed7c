"""An MCAP file read while it is written: what a live view follows.

A ``Tail`` keeps its place in the file and, at each ``poll``, reads the records that have
been completed since: schemas, channels and metadata as they come, and every chunk the
writer has flushed (record/writer.py flushes one at least every ``flush_interval_s``).
A record not yet whole is left for the next poll; a chunk that fails its CRC or does not
decompress is skipped, as the other readers skip it (record/reader.py). A chunk whose
message indexes name none of the topics asked for is not unpacked at all (the writer
keeps the MAVLink frames, most of a run's records, in chunks of their own). Messages of
the topics asked for are decoded the same way as ``read_messages`` decodes them.

The layout is MCAP's (https://mcap.dev/spec): magic, then records of an opcode (1 byte),
a length (u64) and a body; a chunk's body is its time span, its uncompressed size and
CRC-32, its compression and its records.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import Any, Iterable

import zstandard
from mcap.records import Channel, Schema

from bpe_mav.record.reader import RecordedMessage, _lazy_decoder
from bpe_mav.record.writer import (MAGIC, OP_CHANNEL, OP_CHUNK, OP_DATA_END, OP_FOOTER, OP_MESSAGE, OP_MESSAGE_INDEX, OP_METADATA,
                                   OP_SCHEMA)

_HEAD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CID = struct.Struct("<H")
READ_AT_MOST = 16 << 20  # bytes taken in one poll (a live view catches up over several)


def _str(body: bytes, at: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", body, at)
    return body[at + 4:at + 4 + n].decode(), at + 4 + n


def _map(body: bytes, at: int) -> tuple[dict[str, str], int]:
    (n,) = struct.unpack_from("<I", body, at)
    end, at, out = at + 4 + n, at + 4, {}
    while at < end:
        k, at = _str(body, at)
        out[k], at = _str(body, at)
    return out, end


class Tail:
    """Follows one MCAP file as it grows; ``topics`` None: every topic."""

    def __init__(self, path: str | Path, topics: Iterable[str] | None = None, lazy: Iterable[str] = ()) -> None:
        """``lazy``: topics whose records are left unread, their data a function that reads
        them (record/reader.py: read_lazily)."""
        self.path = Path(path)
        self._decoder_for = _lazy_decoder(set(lazy))
        self.topics = None if topics is None else set(topics)
        self.metadata: dict[str, dict[str, str]] = {}
        self.ended = False  # the writer closed the file (data end or footer seen)
        self.damaged = 0  # chunks skipped
        self._started = False  # the magic read
        self._pending = b""
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, tuple[str, Any]] = {}  # id -> (topic, decoder), or None when not asked for
        self._skip: set[int] = set()
        self._wanted: set[int] = set()  # the channels of the topics asked for
        self.skipped = 0  # chunks left unpacked: none of their channels asked for
        self._unpack = zstandard.ZstdDecompressor()
        self._file: Any = None

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def poll(self) -> list[RecordedMessage]:
        """The messages of the asked-for topics completed since the last poll, in file order."""
        if self.ended:
            return []
        if self._file is None:
            try:
                self._file = open(self.path, "rb", buffering=0)  # (kept open: it goes on where it stopped)
            except FileNotFoundError:
                return []
        data = self._file.read(READ_AT_MOST) or b""
        buf = self._pending + data
        at = 0
        if not self._started:
            if len(buf) < len(MAGIC):
                self._pending = buf
                return []
            if not buf.startswith(MAGIC):
                self.ended = True  # not an MCAP file
                self.close()
                return []
            self._started, at = True, len(MAGIC)
        out: list[RecordedMessage] = []
        while at + 9 <= len(buf):
            op, length = _HEAD.unpack_from(buf, at)
            end = at + 9 + length
            if end > len(buf):
                break
            if op == OP_MESSAGE_INDEX:  # (a chunk's, looked at with it)
                at = end
                continue
            if op == OP_CHUNK:
                seen = _indexed(buf, end, self._wanted)
                if seen is None or (not seen[3] and not seen[1]):
                    break  # its message indexes not all written yet, and none so far of a topic asked for
                count, hits, after, _ = seen
                if hits or not count:
                    self._chunk(buf[at + 9:end], out)
                else:
                    self.skipped += 1
                at = after
                continue
            self._record(op, buf[at + 9:end], out)
            at = end
            if self.ended:
                break
        self._pending = buf[at:]
        if self.ended:
            self.close()
        return out

    def _record(self, op: int, body: bytes, out: list[RecordedMessage]) -> None:
        if op == OP_MESSAGE:
            cid, _, log_time, _ = _MESSAGE.unpack_from(body)
            if cid in self._skip:
                return
            ch = self._channels.get(cid)
            if ch is not None:
                value = ch[1](bytes(body[_MESSAGE.size:]))
                if value is not None:
                    out.append(RecordedMessage(ch[0], log_time, value))
        elif op == OP_SCHEMA:
            (sid,) = struct.unpack_from("<H", body)
            name, at = _str(body, 2)
            encoding, at = _str(body, at)
            (n,) = struct.unpack_from("<I", body, at)
            self._schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=bytes(body[at + 4:at + 4 + n]))
        elif op == OP_CHANNEL:
            cid, sid = struct.unpack_from("<HH", body)
            topic, at = _str(body, 4)
            encoding, at = _str(body, at)
            meta, _ = _map(body, at)
            if self.topics is not None and topic not in self.topics:
                self._skip.add(cid)
                return
            self._wanted.add(cid)
            channel = Channel(id=cid, schema_id=sid, topic=topic, message_encoding=encoding, metadata=meta)
            self._channels[cid] = (topic, self._decoder_for(channel, self._schemas.get(sid)))
        elif op == OP_METADATA:
            name, at = _str(body, 0)
            self.metadata[name], _ = _map(body, at)
        elif op in (OP_DATA_END, OP_FOOTER):
            self.ended = True

    def _chunk(self, body: bytes, out: list[RecordedMessage]) -> None:
        """The messages of one chunk (its records of other channels stepped over, not copied)."""
        _, _, size, crc = struct.unpack_from("<QQQI", body)
        compression, at = _str(body, 28)
        (n,) = struct.unpack_from("<Q", body, at)
        packed = body[at + 8:at + 8 + n]
        try:
            raw = self._unpack.decompress(packed, max_output_size=size) if compression == "zstd" else bytes(packed)
        except zstandard.ZstdError:
            self.damaged += 1
            return
        if len(raw) != size or (crc and zlib.crc32(raw) != crc):
            self.damaged += 1
            return
        at, end, head, cid_of, skip = 0, len(raw), _HEAD.unpack_from, _CID.unpack_from, self._skip
        while at + 9 <= end:
            op, length = head(raw, at)
            if op != OP_MESSAGE or cid_of(raw, at + 9)[0] not in skip:
                self._record(op, raw[at + 9:at + 9 + length], out)
            at += 9 + length


def _indexed(buf: bytes, at: int, wanted: set[int]) -> tuple[int, int, int, bool] | None:
    """The MessageIndex records from ``at`` on (those after a chunk: which channels it
    holds): how many, how many of them of the ``wanted`` channels, where they end, and
    whether another record follows them; None while one of them is only partly written."""
    end, head = len(buf), _HEAD.unpack_from
    count = hits = 0
    while at + 9 <= end:
        op, length = head(buf, at)
        if op != OP_MESSAGE_INDEX:
            return count, hits, at, True
        if at + 9 + length > end:
            return None
        count += 1
        hits += (buf[at + 9] | buf[at + 10] << 8) in wanted
        at += 9 + length
    return count, hits, at, False
