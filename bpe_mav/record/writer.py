"""MCAP writer: one channel per kind of data, JSON with a JSON Schema or ROS 2 CDR with a
ros2msg schema (MAVLink, record/mavlink.py).

Timestamps are integer nanoseconds: ``log_time`` is autopilot (GPS or simulation)
Unix time, shared by every process of a run, so files merge by time; mission time is
``log_time - mission_start`` (mission_start is in the ``run`` metadata).
``publish_time`` is the wall clock of the writing process. The writer flushes the
project's own topics at least every ``flush_interval_s`` of wall time and the MAVLink
frames at least every MAVLINK_FLUSH_S (or ``flush_interval_s`` if longer), so a process
killed with SIGKILL loses at most that much; a live view, which reads only the own
topics, has them flushed often (bpe_mav/live.py) without the frames' chunks made as small.

The file layout is MCAP's (https://mcap.dev/spec): magic, header, then schemas,
channels and metadata in the data section, messages in zstd chunks each followed by
its message indexes (two chunks at each flush: the project's own topics, then the
MAVLink frames, so that a reader of the few own records, the live view, steps over
the many MAVLink ones without unpacking them); on close, the summary (schemas, channels, statistics, chunk and
metadata indexes, summary offsets) and the footer. The records are packed here with
``struct`` rather than through ``mcap.writer.Writer``: a message costs one pack and
one append (about 1 us) against the library writer's 3.8 us, which is most of what
recording costs a controller and the simulator. Files are read back with the ``mcap``
library (``bpe_mav.record.reader``), and the tests check them with it.
"""

from __future__ import annotations

import json
import struct
import time
import zlib
from pathlib import Path
from typing import Any

import orjson
import zstandard

from bpe_mav.errors import BpeMavError
from bpe_mav.record.mavlink import records_of

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX = 0x07, 0x08, 0x0B, 0x0C, 0x0D
OP_SUMMARY_OFFSET, OP_DATA_END = 0x0E, 0x0F
CHUNK_SIZE = 4 << 20  # bytes before a chunk is closed (the flush interval usually comes first)
# zstd level 1 rather than the library's default 3: on one-second chunks (about 250 kB) of
# this project's recordings it compresses in half the time (controller 1.85 against 3.6 ms
# per MB, simulator 1.54 against 2.61) and smaller (5.7x against 4.9x, 7.1x against 6.5x)
ZSTD_LEVEL = 1
MAVLINK_FLUSH_S = 1.0  # the MAVLink frames' chunk interval at the shortest

_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_HEAD = 22  # channel id .. publish time
_RECORD = struct.Struct("<BQ")
_ORJSON = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS  # numpy values as numbers, NaN as null


class RecordingError(BpeMavError, OSError):
    """A recording could not be written."""


def _string(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def _string_map(m: dict[str, str]) -> bytes:
    body = b"".join(_string(k) + _string(v) for k, v in m.items())
    return struct.pack("<I", len(body)) + body


def _record(opcode: int, body: bytes) -> bytes:
    return _RECORD.pack(opcode, len(body)) + body


LIBRARY = "bpe-mav"  # the header's library: how a recording of this project is told from others


def written_here(path: Path) -> bool:
    """Whether ``path`` is an MCAP file this project's Recorder wrote (its header names
    LIBRARY); False for anything else, and for a file that cannot be read."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    if not head.startswith(MAGIC) or len(head) < len(MAGIC) + 13 or head[len(MAGIC)] != OP_HEADER:
        return False
    at = len(MAGIC) + 9
    (n,) = struct.unpack_from("<I", head, at)
    at += 4 + n
    if at + 4 > len(head):
        return False
    (m,) = struct.unpack_from("<I", head, at)
    return head[at + 4:at + 4 + m] == LIBRARY.encode()


class _Lane:
    """A chunk being filled: its records, each channel's index entries, the log times it spans."""

    __slots__ = ("chunk", "index", "start", "end")

    def __init__(self) -> None:
        self.chunk = bytearray()
        self.index: dict[int, list[int]] = {}  # channel id -> [log time, offset in the chunk, ...]
        self.start = self.end = 0


class Recorder:
    """Writes one MCAP file. Use ``channel`` once per topic, then ``write``."""

    def __init__(
        self,
        path: str | Path,
        *,
        profile: str = "bpe-mav",
        metadata: dict[str, dict[str, Any]] | None = None,
        flush_interval_s: float = 1.0,
        flush_phase: float = 0.0,
    ) -> None:
        """``flush_phase`` in [0, 1): the first flush comes that share of the interval early,
        so that the recorders of many vehicles in one process do not all compress at once."""
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create recording: {exc.strerror or exc}") from None
        self._offset = 0
        self._compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        self._channels: dict[str, int] = {}
        self._mavlink_channels: dict[str, dict[int, int]] = {}  # direction -> msgid -> its channel
        self._schemas: dict[str, int] = {}
        self._schema_records: list[bytes] = []
        self._channel_records: list[bytes] = []
        self._seq: dict[int, int] = {}  # channel id -> messages written to it
        self._metadata_index: list[bytes] = []
        self._chunk_index: list[bytes] = []  # one ChunkIndex record body per chunk written
        self._lanes = (_Lane(), _Lane())  # the chunks being filled: the own topics', the MAVLink frames'
        self._start = self._end = None  # log times spanned by the file
        self._flush_interval = flush_interval_s
        self._intervals = (flush_interval_s, max(flush_interval_s, MAVLINK_FLUSH_S))  # the lanes'
        self._last_flush = time.monotonic() - (flush_phase % 1.0) * flush_interval_s
        self._last_flushes = [self._last_flush, self._last_flush]
        self.messages = 0
        self.closed = False
        self._emit(MAGIC + _record(OP_HEADER, _string(profile) + _string(LIBRARY)))
        for name, data in (metadata or {}).items():
            self.metadata(name, data)

    def _emit(self, data: bytes) -> int:
        """Write bytes at the end of the file; returns where they start."""
        at = self._offset
        try:
            self._file.write(data)
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot write: {exc.strerror or exc}") from None
        self._offset += len(data)
        return at

    def channel(self, topic: str, schema_name: str, schema: dict[str, Any] | str | bytes, encoding: str = "protobuf") -> int:
        """Register (once) a channel for ``topic``: JSON with a JSON Schema (a dict), CDR with a
        ros2msg definition (a str), or ``encoding`` with its schema's bytes (protobuf: a
        FileDescriptorSet); returns its id."""
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        if isinstance(schema, bytes):
            schema_encoding, message_encoding, data = encoding, encoding, schema
        elif isinstance(schema, str):
            schema_encoding, message_encoding, data = "ros2msg", "cdr", schema.encode()
        else:
            schema_encoding, message_encoding, data = "jsonschema", "json", json.dumps(schema).encode()
        sid = self._schemas.get(schema_name)
        if sid is None:
            sid = self._schemas[schema_name] = len(self._schemas) + 1
            body = struct.pack("<H", sid) + _string(schema_name) + _string(schema_encoding) + struct.pack("<I", len(data)) + data
            self._schema_records.append(_record(OP_SCHEMA, body))
            self._emit(self._schema_records[-1])
        cid = self._channels[topic] = len(self._channels)
        body = struct.pack("<HH", cid, sid) + _string(topic) + _string(message_encoding) + _string_map({})
        self._channel_records.append(_record(OP_CHANNEL, body))
        self._emit(self._channel_records[-1])
        self._seq[cid] = 0
        return cid

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any] | bytes) -> None:
        """Append one message (a dict, or bytes already encoded) to a registered topic."""
        data = payload if isinstance(payload, bytes) else orjson.dumps(payload, option=_ORJSON)
        self._append(self._lanes[0], int(log_time_ns), ((self._channels[topic], data),))

    def write_mavlink(self, direction: str, log_time_ns: int, data: bytes) -> None:
        """Every MAVLink frame of a datagram, each on ``/mavlink/<direction>/<NAME>`` as a
        CDR record (record/mavlink.py); ids outside the dialect are left out."""
        ids = self._mavlink_channels.get(direction)
        if ids is None:
            ids = self._mavlink_channels[direction] = {}
        out = []
        for lay, rec in records_of(data):
            cid = ids.get(lay.msgid)
            if cid is None:
                cid = ids[lay.msgid] = self.channel(f"/mavlink/{direction}/{lay.name}", lay.schema_name, lay.schema)
            out.append((cid, rec))
        if out:
            self._append(self._lanes[1], int(log_time_ns), out)

    def _append(self, lane: _Lane, t: int, messages) -> None:
        """Messages (channel id, bytes) of one log time into the lane's chunk, with their
        index entries; the chunks are flushed when one is full or due."""
        chunk, index, seqs, now = lane.chunk, lane.index, self._seq, time.time_ns()
        if chunk:
            if t < lane.start:
                lane.start = t
            elif t > lane.end:
                lane.end = t
        else:
            lane.start = lane.end = t
        pack = _MESSAGE.pack
        for cid, data in messages:
            seq = seqs[cid] = seqs[cid] + 1
            entries = index.get(cid)
            if entries is None:
                entries = index[cid] = []
            entries += (t, len(chunk))
            chunk += pack(OP_MESSAGE, _MESSAGE_HEAD + len(data), cid, seq & 0xFFFFFFFF, t, now)
            chunk += data
        self.messages += len(messages)
        if len(chunk) >= CHUNK_SIZE or time.monotonic() - self._last_flush >= self._flush_interval:
            self._flush_due()

    def _flush_due(self) -> None:
        """Close the chunks that are full or due (the own topics' every flush interval, the
        MAVLink frames' every MAVLink interval) and push them to the OS."""
        now = self._last_flush = time.monotonic()
        for k, lane in enumerate(self._lanes):
            if len(lane.chunk) >= CHUNK_SIZE or now - self._last_flushes[k] >= self._intervals[k] - 1e-3:
                self._last_flushes[k] = now
                self._close_chunk(lane)
        self._push()

    def flush(self) -> None:
        """Close the current chunks and push them to the OS (what a SIGKILL cannot take back)."""
        self._last_flush = time.monotonic()
        self._last_flushes = [self._last_flush, self._last_flush]
        for lane in self._lanes:
            self._close_chunk(lane)
        self._push()

    def _push(self) -> None:
        try:
            self._file.flush()
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot write: {exc.strerror or exc}") from None

    def _close_chunk(self, lane: _Lane) -> None:
        """The lane's chunk and its message indexes into the file."""
        chunk = lane.chunk
        if chunk:
            raw = bytes(chunk)
            packed = self._compressor.compress(raw)
            start, end = lane.start, lane.end
            body = struct.pack("<QQQI", start, end, len(raw), zlib.crc32(raw)) + _string("zstd") + struct.pack("<Q", len(packed))
            chunk_at = self._emit(_RECORD.pack(OP_CHUNK, len(body) + len(packed)) + body)
            self._emit(packed)
            index_at = self._offset
            offsets = []
            for cid, entries in lane.index.items():
                offsets.append(struct.pack("<HQ", cid, self._offset))
                pairs = struct.pack(f"<{len(entries)}Q", *entries)
                self._emit(_record(OP_MESSAGE_INDEX, struct.pack("<HI", cid, len(pairs)) + pairs))
            self._chunk_index.append(
                struct.pack("<QQQQ", start, end, chunk_at, index_at - chunk_at)
                + struct.pack("<I", 10 * len(offsets)) + b"".join(offsets)
                + struct.pack("<Q", self._offset - index_at) + _string("zstd") + struct.pack("<QQ", len(packed), len(raw)))
            self._start = start if self._start is None else min(self._start, start)
            self._end = end if self._end is None else max(self._end, end)
            chunk.clear()
            lane.index.clear()

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        """A Metadata record (name, string -> string map) in the data section."""
        record = _record(OP_METADATA, _string(name) + _string_map({k: str(v) for k, v in data.items()}))
        at = self._emit(record)
        self._metadata_index.append(struct.pack("<QQ", at, len(record)) + _string(name))

    def close(self) -> None:
        """Write the summary and index: a complete, seekable file."""
        if self.closed:
            return
        self.closed = True
        self.flush()
        self._emit(_record(OP_DATA_END, struct.pack("<I", 0)))
        summary_at = self._offset
        groups = []

        def group(opcode: int, records: list[bytes]) -> None:
            if records:
                at = self._emit(b"".join(records))
                groups.append((opcode, at, self._offset - at))

        group(OP_SCHEMA, self._schema_records)
        group(OP_CHANNEL, self._channel_records)
        counts = b"".join(struct.pack("<HQ", cid, n) for cid, n in self._seq.items())  # a channel's last sequence = its count
        stats = struct.pack("<QHIIIIQQ", self.messages, len(self._schemas), len(self._channels), 0, len(self._metadata_index),
                            len(self._chunk_index), self._start or 0, self._end or 0) + struct.pack("<I", len(counts)) + counts
        group(OP_STATISTICS, [_record(OP_STATISTICS, stats)])
        group(OP_CHUNK_INDEX, [_record(OP_CHUNK_INDEX, body) for body in self._chunk_index])
        group(OP_METADATA_INDEX, [_record(OP_METADATA_INDEX, body) for body in self._metadata_index])
        offsets_at = self._offset
        self._emit(b"".join(_record(OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, at, length)) for op, at, length in groups))
        self._emit(_record(OP_FOOTER, struct.pack("<QQI", summary_at, offsets_at, 0)) + MAGIC)
        self._file.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
