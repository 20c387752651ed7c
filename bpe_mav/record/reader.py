"""MCAP reader: complete files through the index, truncated ones (a killed process) record by record.

JSON messages are returned as they were written, the project's CDR messages (record/cdr.py)
as the dicts their JSON records were; MAVLink records (CDR, record/mavlink.py) as
the dict every reader of this project takes (``mavlink_dict``: type, ids and pymavlink's
fields; the frames themselves through ``mavlink_frames``), and a MAVLink topic asked for by its direction (``/mavlink/in``)
gives every message type recorded under it (``/mavlink/in/HEARTBEAT``, ...). Files
written before MAVLink was recorded as CDR (one JSON topic ``/mavlink/in``) read the same.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Iterable, Iterator

import numpy as np
import orjson
import zstandard

from mcap.exceptions import McapError
from mcap.reader import SeekingReader, make_reader
from mcap.records import Channel, Chunk, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from bpe_mav.errors import BpeMavError
from bpe_mav.mavlink.codec import mavlink
from bpe_mav.record import mavlink as cdr
from bpe_mav.record.schemas import STRUCTS


class RecordingReadError(BpeMavError, OSError):
    """A recording cannot be read at all."""


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    topic: str
    log_time_ns: int
    data: dict[str, Any]


_TORN = (McapError, EOFError, ValueError, KeyError, OSError, RuntimeError, struct.error, zstandard.ZstdError)


def _stream_records(path: Path) -> Iterator[Any]:
    """Every record of a file read from its start (the non-seeking reader needs no summary):
    a chunk that does not decompress or fails its CRC is skipped (``damage`` counts them);
    reading ends where the file is torn (a record cut short, or damage outside a chunk)."""
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Chunk):
                    try:
                        inner = breakup_chunk(rec, validate_crc=True)
                    except _TORN:
                        continue
                    yield from inner
                elif not isinstance(rec, MessageIndex):
                    yield rec
        except _TORN:
            return


_TOP = struct.Struct("<BQ")  # a record's opcode and length


def damage(path: str | Path) -> tuple[int, int]:
    """(damaged chunks, the records they held) of a recording: chunks that do not decompress
    or fail their CRC, which every reader here skips. Only the chunks are opened (their
    records are not parsed): a 100 s run's five files in 0.1 s."""
    import mmap

    with open(path, "rb") as f:
        if f.seek(0, 2) == 0:
            return 0, 0
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            return _damage(data)


def _damage(data) -> tuple[int, int]:
    at, chunks, records, lost = 8, 0, 0, False
    unpack = zstandard.ZstdDecompressor()
    while at + 9 <= len(data):
        op, length = _TOP.unpack_from(data, at)
        body_at, at = at + 9, at + 9 + length
        if at > len(data):
            break  # torn: the rest was never written
        if op == 0x06:  # Chunk
            size, crc = struct.unpack_from("<QI", data, body_at + 16)
            (n,) = struct.unpack_from("<I", data, body_at + 28)
            compression = data[body_at + 32:body_at + 32 + n]
            (m,) = struct.unpack_from("<Q", data, body_at + 32 + n)
            packed = data[body_at + 40 + n:body_at + 40 + n + m]
            try:
                raw = unpack.decompress(packed, max_output_size=size) if compression == b"zstd" else packed
                lost = len(raw) != size or (crc != 0 and zlib.crc32(raw) != crc)
            except zstandard.ZstdError:
                lost = True
            chunks += lost
        elif op == 0x07 and lost:  # the message index of a damaged chunk: what it held
            (n,) = struct.unpack_from("<I", data, body_at + 2)
            records += n // 16
    return chunks, records


def _plain(v: Any) -> Any:
    if isinstance(v, (bytes, bytearray)):
        return v.decode("ascii", "replace").rstrip("\x00")
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, float) and v != v:
        return None  # (NaN, as the JSON records had it)
    return v


_PARSER = mavlink.MAVLink(None)
_PARSER.robust_parsing = True


def mavlink_dict(lay: cdr.Layout, data: bytes) -> dict[str, Any] | None:
    """A MAVLink record as this project's readers take it: type, msgid, sysid, compid and the
    fields as pymavlink decodes them (NaN as None); an aligned one straight from the record,
    any other through pymavlink's decoding of its frame. (The frame itself: ``mavlink_frames``.)"""
    got = cdr.fields(lay, data)
    if got is not None:
        at = 4 + lay.size
        return {"type": lay.name, "msgid": lay.msgid, "sysid": data[at + 1], "compid": data[at + 2], "fields": got}
    try:
        msg = _PARSER.decode(bytearray(cdr.frame(lay, data)))
    except Exception:  # pymavlink raises its own and struct's errors on a bad frame
        return None
    return {"type": msg.get_type(), "msgid": msg.get_msgId(), "sysid": msg.get_srcSystem(), "compid": msg.get_srcComponent(),
            "fields": {name: _plain(getattr(msg, name)) for name in msg.get_fieldnames()}}


def _json(data: bytes) -> Any:
    try:
        return orjson.loads(data)
    except ValueError:
        return None


def _decoder(channel: Channel, schema: Schema | None):
    """How a channel's messages are read: JSON, one of the project's CDR messages, or a
    MAVLink CDR record as ``mavlink_dict``."""
    if schema is None or channel.message_encoding != "cdr":
        return _json
    own = STRUCTS.get(schema.name)
    if own is not None:
        return own.decode
    lay = cdr.layout_by_schema(schema.name)
    if lay is None:
        return lambda data: None  # another writer's CDR: not ours to read
    return lambda data: mavlink_dict(lay, data)


def _matches(topic: str, wanted: set[str] | None) -> bool:
    """Asked for: the topic itself, or a MAVLink topic's direction (/mavlink/in for /mavlink/in/NAME)."""
    return wanted is None or topic in wanted or (topic.startswith("/mavlink/") and topic.rsplit("/", 1)[0] in wanted)


def _summary_reader(f: BinaryIO) -> SeekingReader | None:
    """A seeking reader on a cleanly closed file (one with its summary and chunk indexes), or
    None for a file cut short, which only the stream reader reads."""
    try:
        reader = SeekingReader(f)
        summary = reader.get_summary()
    except (McapError, EOFError, ValueError, KeyError, OSError, RuntimeError, struct.error):
        return None
    return reader if summary is not None and summary.chunk_indexes else None


def read_columns(path: str | Path, topic: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """One CDR topic of a file as numpy columns, decoded in one pass: (log times in ns,
    field -> array). The project's topics (``/truth/swarm``; record/cdr.py: Struct.columns),
    and a MAVLink message type (``/mavlink/in/LOCAL_POSITION_NED``: pymavlink's field names
    and the frame's ``mav_sysid``, ``mav_seq``, ...; record/mavlink.py: dtype). Records that
    do not share one layout (a swarm that changed size, signed frames, a message with a
    string) are decoded one by one and stacked; JSON records of files written before are
    read through ``read_messages``."""
    schema_of: dict[str, str] = {}

    def raw(channel: Channel, schema: Schema | None):
        if schema is not None and channel.message_encoding == "cdr":
            schema_of[channel.topic] = schema.name
            return bytes
        return _json

    times, records = [], []
    for m in _read(path, [topic], raw):
        times.append(m.log_time_ns)
        records.append(m.data)
    struct_ = STRUCTS.get(schema_of.get(topic, ""))
    if not records:
        return np.zeros(0, dtype=np.int64), {}
    lay = cdr.layout_by_schema(schema_of.get(topic, ""))
    if lay is not None:
        return np.array(times), _mavlink_columns(lay, records)
    if struct_ is None:  # the JSON records of an older file
        keys = records[0].keys()
        return np.array(times), {k: np.array([r[k] for r in records]) for k in keys if not isinstance(records[0][k], (str, dict))}
    try:
        return np.array(times), struct_.columns(records)
    except ValueError:
        rows = [struct_.decode(r) for r in records]
        return np.array(times), {k: np.array([r[k] for r in rows], dtype=object) for k in rows[0]}


def _mavlink_columns(lay: cdr.Layout, records: list[bytes]) -> dict[str, np.ndarray]:
    dt = cdr.dtype(lay)
    if dt is not None and all(len(r) == dt.itemsize for r in records):
        table = np.frombuffer(b"".join(records), dtype=dt)
        return {name: table[name].copy() for name in dt.names or ()}
    rows = [mavlink_dict(lay, r) for r in records]
    fields = {name: np.array([np.nan if (v := r["fields"][name]) is None else v for r in rows if r is not None])
              for name in rows[0]["fields"]} if rows and rows[0] is not None else {}
    fields["mav_sysid"] = np.array([r["sysid"] for r in rows if r is not None])
    fields["mav_compid"] = np.array([r["compid"] for r in rows if r is not None])
    return fields


def read_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
    """Decoded messages of one file in file order (``log_time`` order within a process).

    A complete file asked for some topics is read through its indexes: only the chunks that
    hold them are decompressed, and in them only the records their message indexes point
    to are unpacked. Works on files cut short by a crash: everything before the damage is
    returned.
    """
    return _read(path, topics, _decoder)


def read_lazily(path: str | Path, topics: Iterable[str] | None, lazy: Iterable[str]) -> Iterator[RecordedMessage]:
    """``read_messages``, with the records of the ``lazy`` topics left unread: their data a
    function that reads them (for a reader that needs few of many: the scene)."""
    return _read(path, topics, _lazy_decoder(set(lazy)))


def _lazy_decoder(lazy: set[str]):
    """Decoders that leave a lazy topic's records unread: each becomes ``read(fields=None)``,
    which decodes the whole record, or (one of the project's CDR messages) only ``fields``."""
    def decoder_for(channel: Channel, schema: Schema | None):
        decode = _decoder(channel, schema)
        if channel.topic not in lazy:
            return decode
        own = STRUCTS.get(schema.name) if schema is not None and channel.message_encoding == "cdr" else None

        def lazily(data: bytes):
            def read(fields: tuple[str, ...] | None = None):
                return decode(data) if fields is None or own is None else own.pick(fields)(data)
            return read
        return lazily
    return decoder_for


def _read(path: str | Path, topics: Iterable[str] | None, decoder_for) -> Iterator[RecordedMessage]:
    """read_messages with the decoder of each channel chosen by ``decoder_for(channel, schema)``."""
    p = Path(path)
    if not p.exists():
        raise RecordingReadError(f"{p}: no such recording")
    wanted = set(topics) if topics is not None else None
    if wanted is not None:
        with open(p, "rb") as f:
            reader = _summary_reader(f)
            if reader is not None:
                summary = reader.get_summary()
                assert summary is not None  # (a summary reader has one)
                channels = {c.id: (c.topic, decoder_for(c, summary.schemas.get(c.schema_id)))
                            for c in summary.channels.values() if _matches(c.topic, wanted)}
                if _indexed(summary):
                    yield from _by_message_index(f, summary, channels)
                    return
                topics = [c[0] for c in channels.values()]
                for _, channel, message in reader.iter_messages(topics=topics, log_time_order=False):
                    data = channels[channel.id][1](message.data)
                    if data is not None:
                        yield RecordedMessage(channel.topic, message.log_time, data)
                return
    schemas: dict[int, Schema] = {}
    streamed: dict[int, tuple[str, Any]] = {}
    for rec in _stream_records(p):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            if _matches(rec.topic, wanted):
                streamed[rec.id] = (rec.topic, decoder_for(rec, schemas.get(rec.schema_id)))
        elif isinstance(rec, Message):
            got = streamed.get(rec.channel_id)
            if got is None:
                continue
            data = got[1](rec.data)
            if data is not None:
                yield RecordedMessage(got[0], rec.log_time, data)


_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, length of the (log time, offset) pairs
_CHUNK_FIXED = 1 + 8 + 8 + 8 + 8 + 4  # opcode, record length, start and end time, uncompressed size, crc


def _indexed(summary: Any) -> bool:
    """Whether every chunk is one ``_by_message_index`` reads: zstd or uncompressed, with
    its message indexes (this project's writer's; other writers' files go through the library)."""
    return all(ci.compression in ("zstd", "") and ci.message_index_length > 0 for ci in summary.chunk_indexes)


def _by_message_index(f: BinaryIO, summary: Any, channels: dict[int, tuple[str, Any]]) -> Iterator[RecordedMessage]:
    """The messages of ``channels`` (id -> topic, decoder) in file order, found through each chunk's
    message indexes (MCAP's MessageIndex records after the chunk): only those records are
    unpacked, where the library parses every record of every chunk that holds one (a run's
    /truth/swarm is one record in 17 of the simulator's file)."""
    decompressor = zstandard.ZstdDecompressor()
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        ids = [c for c in channels if c in ci.message_index_offsets]
        if not ids:
            continue
        f.seek(ci.chunk_start_offset)
        chunk = f.read(ci.chunk_length + ci.message_index_length)
        pos = _CHUNK_FIXED
        (n,) = struct.unpack_from("<I", chunk, pos)
        pos += 4 + n
        (size,) = struct.unpack_from("<Q", chunk, pos)
        body = chunk[pos + 8:pos + 8 + size]
        (crc,) = struct.unpack_from("<I", chunk, _CHUNK_FIXED - 4)
        try:
            records = decompressor.decompress(body, max_output_size=ci.uncompressed_size) if ci.compression else body
        except zstandard.ZstdError:
            continue  # a damaged chunk: skipped (damage() counts it)
        if crc and zlib.crc32(records) != crc:
            continue
        found: list[tuple[int, int]] = []
        for c in ids:
            at = ci.message_index_offsets[c] - ci.chunk_start_offset
            _, _, _, pairs = _INDEX_HEAD.unpack_from(chunk, at)
            entries = struct.unpack_from(f"<{pairs // 8}Q", chunk, at + _INDEX_HEAD.size)
            found += [(offset, c) for offset in entries[1::2]]
        found.sort()
        for offset, c in found:
            _, length, _, _, log_time, _ = _MESSAGE.unpack_from(records, offset)
            topic, decode = channels[c]
            data = decode(records[offset + _MESSAGE.size:offset + 9 + length])
            if data is not None:
                yield RecordedMessage(topic, log_time, data)


def mavlink_frames(path: str | Path) -> Iterator[tuple[int, str, bytes]]:
    """Every MAVLink frame recorded in a file, in the order it was written (as it was received
    or sent): (the writer's wall clock in Unix ns, topic, the frame byte for byte). Read
    record by record, so a file cut short gives what it holds."""
    p = Path(path)
    if not p.exists():
        raise RecordingReadError(f"{p}: no such recording")
    schemas: dict[int, Schema] = {}
    layouts: dict[int, tuple[str, Any]] = {}
    for rec in _stream_records(p):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            schema = schemas.get(rec.schema_id)
            lay = cdr.layout_by_schema(schema.name) if schema is not None and rec.message_encoding == "cdr" else None
            if lay is not None:
                layouts[rec.id] = (rec.topic, lay)
        elif isinstance(rec, Message):
            got = layouts.get(rec.channel_id)
            if got is not None:
                yield rec.publish_time, got[0], cdr.frame(got[1], rec.data)


def read_last(path: str | Path, topic: str) -> RecordedMessage | None:
    """The newest message on ``topic`` (a run's final /sim/stats): in a complete file, read
    backwards from its last chunk (400 -> 8 ms for a 100 s run's simulator file); in a file
    cut short, the last one before the damage. None if there is none."""
    p = Path(path)
    if not p.exists():
        raise RecordingReadError(f"{p}: no such recording")
    with open(p, "rb") as f:
        reader = _summary_reader(f)
        if reader is not None:
            for _, channel, message in reader.iter_messages(topics=[topic], reverse=True):
                try:
                    return RecordedMessage(channel.topic, message.log_time, orjson.loads(message.data))
                except ValueError:
                    continue
            return None
    last = None
    for last in read_messages(p, [topic]):
        pass
    return last


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """All metadata records of a file (name -> key/value): through the summary's metadata
    index when the file is complete, else by reading it through."""
    out = {}
    p = Path(path)
    with open(p, "rb") as f:
        reader = _summary_reader(f)
        if reader is not None:
            try:
                for rec in reader.iter_metadata():
                    out[rec.name] = dict(rec.metadata)
                return out
            except (McapError, EOFError, ValueError, KeyError, OSError, RuntimeError, struct.error):
                out = {}
    for rec in _stream_records(p):
        if isinstance(rec, Metadata):
            out[rec.name] = dict(rec.metadata)
    return out


def is_complete(path: str | Path) -> bool:
    """True when the file has its summary (cleanly closed)."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except (McapError, EOFError, ValueError, OSError, RuntimeError):
        return False


