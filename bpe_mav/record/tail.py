"""An MCAP file read while it is written: what a live view follows.

A ``Tail`` keeps its place in the file and, at each ``poll``, reads the records that have
been completed since: schemas, channels and metadata as they come, and every chunk the
writer has flushed (record/writer.py flushes one at least every ``flush_interval_s``).
A record not yet whole is left for the next poll; a chunk that fails its CRC or does not
decompress is skipped, as the other readers skip it (record/reader.py). In a file this
project wrote (whose chunks hold messages only), a chunk whose message indexes name none
of the topics asked for is not unpacked at all (the writer keeps the MAVLink frames, most
of a run's records, in chunks of their own), and in the others the messages of the topics
asked for are found by the indexes, the rest not looked at; another writer's chunks (which
may hold the schemas and channels they use) are read record by record. Messages of the
topics asked for are decoded the same way as ``read_messages`` decodes them.

The layout is MCAP's (https://mcap.dev/spec): magic, then records of an opcode (1 byte),
a length (u64) and a body; a chunk's body is its time span, its uncompressed size and
CRC-32, its compression and its records.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Any, Iterable

import zstandard
from mcap.records import Channel, Schema

from bpe_mav.record.reader import RecordedMessage, _lazy_decoder
from bpe_mav.record.writer import (LIBRARY, MAGIC, OP_CHANNEL, OP_CHUNK, OP_DATA_END, OP_FOOTER, OP_HEADER, OP_MESSAGE,
                                   OP_MESSAGE_INDEX, OP_METADATA, OP_SCHEMA)

_HEAD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CID = struct.Struct("<H")
_LENGTH = struct.Struct("<Q")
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

    def __init__(self, path: str | Path, topics: Iterable[str] | None = None, lazy: Iterable[str] = (),
                 newest: Iterable[str] = ()) -> None:
        """``lazy``: topics whose records are left unread, their data a function that reads
        them (record/reader.py: read_lazily). ``newest``: topics of which only the newest
        message of each chunk is given, in this project's files (a live view shows a
        controller's latest step, not the five a chunk holds)."""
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
        self._newest_topics = set(newest)
        self._newest: set[int] = set()  # the channels of which a chunk's newest message only
        self.skipped = 0  # chunks left unpacked: none of their channels asked for
        self._unpack = zstandard.ZstdDecompressor()
        self._file: Any = None
        self._read = 0  # bytes read from the file so far
        self._ours = False  # written by this project's Recorder: its chunks hold messages only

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
            self._read = 0
        # read what the file has grown by (a read of READ_AT_MOST would allocate that much each time)
        grown = min(os.fstat(self._file.fileno()).st_size - self._read, READ_AT_MOST)
        if grown <= 0:
            return []
        data = self._file.read(grown) or b""
        self._read += len(data)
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
                if hits or not count or not self._ours:  # (another writer's chunk may hold the channels it uses)
                    self._chunk(buf[at + 9:end], out, _offsets(buf, end, after, self._wanted, self._newest) if self._ours and count else None)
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
            if topic in self._newest_topics:
                self._newest.add(cid)
            channel = Channel(id=cid, schema_id=sid, topic=topic, message_encoding=encoding, metadata=meta)
            self._channels[cid] = (topic, self._decoder_for(channel, self._schemas.get(sid)))
        elif op == OP_METADATA:
            name, at = _str(body, 0)
            self.metadata[name], _ = _map(body, at)
        elif op == OP_HEADER:
            _, at = _str(body, 0)
            self._ours = _str(body, at)[0] == LIBRARY
        elif op in (OP_DATA_END, OP_FOOTER):
            self.ended = True

    def _chunk(self, body: bytes, out: list[RecordedMessage], offsets: list[int] | None = None) -> None:
        """The messages of one chunk (its records of other channels stepped over, not copied);
        ``offsets``: where in it the messages asked for start (from its message indexes), in
        file order, the only records then read."""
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
        if offsets is not None:  # (messages of wanted channels only: decoded here, in one step each)
            channels, message = self._channels, _MESSAGE.unpack_from
            for at in offsets:
                if at + 9 + _MESSAGE.size <= end and raw[at] == OP_MESSAGE:
                    (length,) = _LENGTH.unpack_from(raw, at + 1)
                    cid, _, log_time, _ = message(raw, at + 9)
                    ch = channels.get(cid)
                    if ch is not None:
                        value = ch[1](raw[at + 9 + _MESSAGE.size:at + 9 + length])
                        if value is not None:
                            out.append(RecordedMessage(ch[0], log_time, value))
            return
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


def _offsets(buf: bytes, at: int, end: int, wanted: set[int], newest: set[int]) -> list[int]:
    """Where in the chunk the messages of the ``wanted`` channels start, in file order (of a
    ``newest`` channel, its message of the latest log time only): from its MessageIndex
    records between ``at`` and ``end`` (each a channel id, then a u32 length and that many
    bytes of (log time, offset) pairs)."""
    out: list[int] = []
    head = _HEAD.unpack_from
    while at < end:
        _, length = head(buf, at)
        cid = buf[at + 9] | buf[at + 10] << 8
        if cid in wanted:
            (n,) = struct.unpack_from("<I", buf, at + 11)
            pairs = struct.unpack_from(f"<{n // 8}Q", buf, at + 15)
            if cid in newest and pairs:
                out.append(max(zip(pairs[::2], pairs[1::2]))[1])
            else:
                out += pairs[1::2]
        at += 9 + length
    out.sort()
    return out
