"""MAVLink messages as recorded: the frame's bytes, readable as ROS 2 CDR.

MAVLink 2 orders a message's base fields by size (largest first), so its payload with
the trailing zeros that MAVLink 2 trims put back is, byte for byte, a little-endian CDR
stream (XCDR1, the encoding ROS 2 and Foxglove read) of a struct with the same fields in
wire order, wherever every field sits at a multiple of its size. A record is then the
4-byte CDR header ``00 01 00 00``, that payload, and what a telemetry log keeps of the
frame (who sent it, its sequence, flags, the payload length on the wire and the
signature) as trailing fields:

    uint8 mav_magic            0xFD (MAVLink 2) or 0xFE (MAVLink 1)
    uint8 mav_sysid, mav_compid, mav_seq, mav_incompat_flags, mav_compat_flags
    uint8 mav_len              payload length on the wire (MAVLink 2: trailing zeros trimmed)
    uint8[] mav_signature      13 bytes when signed, else empty

A message with a ``char[N]`` field (recorded as a CDR ``string``) or an extension field
out of alignment (SYS_STATUS's ``*_extended`` at offset 31, say) is encoded field by
field instead, with the wire payload kept whole in one more field ``uint8[] mav_payload``.
Either way the frame is rebuilt exactly (``frame``): its CRC is recomputed over the same
bytes, so a telemetry log written from a recording equals the datagrams flown.

Each message type has its own channel, ``/mavlink/<direction>/<NAME>``, with a ``ros2msg``
schema generated from pymavlink's definitions (``mavlink_msgs/msg/GlobalPositionInt``;
ros2msg wants lower-case field names: POWER_STATUS's ``Vcc`` is ``vcc``), so Foxglove and
mcap's ROS 2 decoder read it with no plug-in. ``records_of`` cuts a datagram into its frames
and makes each a record without decoding it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from bpe_mav.mavlink.codec import _crc16, mavlink

CDR_HEADER = b"\x00\x01\x00\x00"  # CDR, little endian
PACKAGE = "mavlink_msgs"
_SIZES = {"int8_t": 1, "uint8_t": 1, "char": 1, "uint8_t_mavlink_version": 1, "int16_t": 2, "uint16_t": 2,
          "int32_t": 4, "uint32_t": 4, "float": 4, "int64_t": 8, "uint64_t": 8, "double": 8}
_ROS = {"int8_t": "int8", "uint8_t": "uint8", "uint8_t_mavlink_version": "uint8", "char": "uint8", "int16_t": "int16",
        "uint16_t": "uint16", "int32_t": "int32", "uint32_t": "uint32", "float": "float32", "int64_t": "int64",
        "uint64_t": "uint64", "double": "float64"}
_NUMPY = {"int8_t": "i1", "uint8_t": "u1", "uint8_t_mavlink_version": "u1", "char": "u1", "int16_t": "<i2", "uint16_t": "<u2",
          "int32_t": "<i4", "uint32_t": "<u4", "float": "<f4", "int64_t": "<i8", "uint64_t": "<u8", "double": "<f8"}
TRAILER = ("mav_magic", "mav_sysid", "mav_compid", "mav_seq", "mav_incompat_flags", "mav_compat_flags", "mav_len")
_TRAILER = struct.Struct("<7B")


def _pad(offset: int, align: int) -> int:
    return -offset % align


@dataclass(frozen=True, slots=True)
class Field:
    """One field in wire order: its name (pymavlink's), MAVLink type, array length (0: a
    scalar) and offset in the payload."""

    name: str
    type: str
    length: int
    offset: int

    @property
    def size(self) -> int:
        return _SIZES[self.type] * max(1, self.length)

    @property
    def is_string(self) -> bool:
        return self.type == "char" and self.length > 0


@dataclass(frozen=True, slots=True)
class Layout:
    """How one message type is recorded. ``aligned``: the payload is the CDR body as it is
    (no string, every field at a multiple of its size); ``size``: the full payload length."""

    msgid: int
    name: str
    fields: tuple[Field, ...]
    size: int
    crc_extra: int
    aligned: bool

    @property
    def schema_name(self) -> str:
        return f"{PACKAGE}/msg/{''.join(w.capitalize() for w in self.name.split('_'))}"

    @property
    def schema(self) -> str:
        """The ros2msg definition: the fields in wire order, then the frame's."""
        lines = []
        for f in self.fields:
            if f.is_string:
                lines.append(f"string {f.name.lower()}")
            else:
                lines.append(f"{_ROS[f.type]}{f'[{f.length}]' if f.length else ''} {f.name.lower()}")
        lines += [f"uint8 {name}" for name in TRAILER] + ["uint8[] mav_signature"]
        if not self.aligned:
            lines.append("uint8[] mav_payload")
        return "\n".join(lines) + "\n"


@lru_cache(maxsize=None)
def layout(msgid: int) -> Layout | None:
    """The recording layout of a message id of the dialect (None: not in it)."""
    cls = mavlink.mavlink_map.get(msgid)
    if cls is None:
        return None
    types = dict(zip(cls.fieldnames, cls.fieldtypes))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))  # (array_lengths are in wire order)
    fields, offset, aligned = [], 0, True
    for name in cls.ordered_fieldnames:
        f = Field(name, types[name], lengths[name], offset)
        aligned = aligned and not f.is_string and offset % _SIZES[f.type] == 0
        fields.append(f)
        offset += f.size
    return Layout(msgid, cls.msgname, tuple(fields), offset, cls.crc_extra, aligned)


_ZERO = [bytes(k) for k in range(256)]  # the zeros MAVLink 2 trimmed, by count


def _signature(end: int, sig: bytes) -> bytes:
    """``uint8[] mav_signature`` at CDR body offset ``end``: padding to 4, length, bytes."""
    return bytes(_pad(end, 4)) + struct.pack("<I", len(sig)) + sig


def _encode_fields(lay: Layout, payload: bytes) -> bytearray:
    """The CDR body of a message that is not aligned: field by field, char[N] as strings."""
    out = bytearray()
    for f in lay.fields:
        raw = payload[f.offset:f.offset + f.size]
        if f.is_string:
            text = raw.split(b"\x00", 1)[0]
            out += bytes(_pad(len(out), 4)) + struct.pack("<I", len(text) + 1) + text + b"\x00"
        else:
            out += bytes(_pad(len(out), _SIZES[f.type])) + raw
    return out


_HOT: dict[int, tuple[Layout, int, bytes]] = {}  # aligned msgid -> (layout, payload size, an unsigned record's tail)


def record(frame: bytes) -> tuple[Layout, bytes] | None:
    """One whole MAVLink frame (v1 or v2, signed or not) as its recording layout and CDR
    record; None for a message id outside the dialect or a payload longer than its definition
    (the usual frame is made in fewer steps by ``records_of``, to the same bytes)."""
    magic = frame[0]
    if magic == 0xFD:
        length, incompat, compat, seq, sysid, compid = frame[1], frame[2], frame[3], frame[4], frame[5], frame[6]
        msgid = frame[7] | frame[8] << 8 | frame[9] << 16
        start = 10
    else:
        length, incompat, compat, seq, sysid, compid, msgid = frame[1], 0, 0, frame[2], frame[3], frame[4], frame[5]
        start = 6
    lay = layout(msgid)
    if lay is None:
        return None
    if length > lay.size:
        return None  # longer than the dialect's definition: not this dialect's message
    payload = frame[start:start + length]
    sig = frame[start + length + 2:] if incompat & 1 else b""
    trailer = _TRAILER.pack(magic, sysid, compid, seq, incompat, compat, length)
    if lay.aligned:
        if msgid not in _HOT:
            _HOT[msgid] = (lay, lay.size, _signature(lay.size + 7, b""))
        return lay, b"".join((CDR_HEADER, payload, _ZERO[lay.size - length], trailer, _signature(lay.size + 7, sig)))
    full = payload + bytes(max(0, lay.size - length))
    body = _encode_fields(lay, full)
    body += trailer
    body += _signature(len(body), sig)
    body += bytes(_pad(len(body), 4)) + struct.pack("<I", length) + payload
    return lay, CDR_HEADER + bytes(body)


def frames_of(data: bytes) -> list[bytes]:
    """The whole MAVLink frames in a datagram (as this project and the autopilots pack
    them back to back); a truncated tail is left out."""
    out, k, n = [], 0, len(data)
    while k + 8 <= n:
        magic = data[k]
        if magic == 0xFD and k + 12 <= n:
            end = k + 12 + data[k + 1] + (13 if data[k + 2] & 1 else 0)
        elif magic == 0xFE:
            end = k + 8 + data[k + 1]
        else:
            break
        if end > n:
            break
        out.append(data[k:end])
        k = end
    return out


def records_of(data: bytes) -> list[tuple[Layout, bytes]]:
    """Every frame of a datagram as (layout, CDR record); ids outside the dialect left out.

    The usual frame (MAVLink 2, unsigned, an aligned message seen before) is cut and made
    into its record here in one pass; any other goes through ``record``."""
    out, k, n, hot_of, zero, join = [], 0, len(data), _HOT.get, _ZERO, b"".join
    while k + 12 <= n and data[k] == 0xFD and not data[k + 2] & 1:
        length = data[k + 1]
        end = k + 12 + length
        if end > n:
            return out
        hot = hot_of(data[k + 7] | data[k + 8] << 8 | data[k + 9] << 16)
        if hot is not None and length <= hot[1]:
            lay, size, tail = hot
            out.append((lay, join((CDR_HEADER, data[k + 10:k + 10 + length], zero[size - length],
                                   bytes((0xFD, data[k + 5], data[k + 6], data[k + 4], data[k + 2], data[k + 3], length)), tail))))
        else:
            r = record(data[k:end])
            if r is not None:
                out.append(r)
        k = end
    if k < n:
        out += [r for r in map(record, frames_of(data[k:])) if r is not None]
    return out


# ------------------------------------------------------------------ reading


@dataclass(frozen=True, slots=True)
class Wire:
    """What a record keeps of its frame."""

    magic: int
    sysid: int
    compid: int
    seq: int
    incompat_flags: int
    compat_flags: int
    length: int
    payload: bytes  # as on the wire (trimmed)
    signature: bytes


def _string_end(data: bytes, pos: int) -> int:
    pos += _pad(pos - 4, 4)
    (n,) = struct.unpack_from("<I", data, pos)
    return pos + 4 + n


def wire(lay: Layout, data: bytes) -> Wire:
    """The frame's parts from a CDR record of layout ``lay``."""
    if lay.aligned:
        end = 4 + lay.size
    else:
        end = 4
        for f in lay.fields:
            if f.is_string:
                end = _string_end(data, end)
            else:
                end += _pad(end - 4, _SIZES[f.type]) + f.size
    magic, sysid, compid, seq, incompat, compat, length = _TRAILER.unpack_from(data, end)
    pos = end + 7
    pos += _pad(pos - 4, 4)
    (n,) = struct.unpack_from("<I", data, pos)
    sig = bytes(data[pos + 4:pos + 4 + n])
    if lay.aligned:
        payload = bytes(data[4:4 + length])
    else:
        pos += 4 + n
        pos += _pad(pos - 4, 4)
        (m,) = struct.unpack_from("<I", data, pos)
        payload = bytes(data[pos + 4:pos + 4 + m])
    return Wire(magic, sysid, compid, seq, incompat, compat, length, payload, sig)


def frame(lay: Layout, data: bytes) -> bytes:
    """The MAVLink frame a record was made of, byte for byte."""
    w = wire(lay, data)
    if w.magic == 0xFD:
        head = bytes((w.length, w.incompat_flags, w.compat_flags, w.seq, w.sysid, w.compid,
                      lay.msgid & 0xFF, lay.msgid >> 8 & 0xFF, lay.msgid >> 16))
    else:
        head = bytes((w.length, w.seq, w.sysid, w.compid, lay.msgid))
    crc = _crc16(head + w.payload + bytes((lay.crc_extra,)))
    return bytes((w.magic,)) + head + w.payload + struct.pack("<H", crc) + w.signature


_FMT = {"int8_t": "b", "uint8_t": "B", "uint8_t_mavlink_version": "B", "char": "B", "int16_t": "h", "uint16_t": "H",
        "int32_t": "i", "uint32_t": "I", "float": "f", "int64_t": "q", "uint64_t": "Q", "double": "d"}


@lru_cache(maxsize=None)
def _unpacker(lay: Layout) -> tuple[struct.Struct, tuple[tuple[str, int, bool], ...]]:
    """An aligned layout's fields as one struct over the payload, and (name, count, float) per field."""
    fmt = "<" + "".join(f"{f.length or ''}{_FMT[f.type]}" for f in lay.fields)
    return struct.Struct(fmt), tuple((f.name, f.length, f.type in ("float", "double")) for f in lay.fields)


def fields(lay: Layout, data: bytes) -> dict | None:
    """An aligned record's fields as pymavlink decodes them (NaN as None), straight from the
    record; None for a layout that is not aligned (decode its frame instead)."""
    if not lay.aligned:
        return None
    unpacker, names = _unpacker(lay)
    values = unpacker.unpack_from(data, 4)
    out, k = {}, 0
    for name, count, is_float in names:
        if count:
            v = list(values[k:k + count])
            if is_float:
                v = [None if x != x else x for x in v]
            k += count
        else:
            v = values[k]
            if is_float and v != v:
                v = None
            k += 1
        out[name] = v
    return out


def dtype(lay: Layout) -> np.dtype | None:
    """A numpy record type of an aligned layout's records without a signature (every
    record of a topic of unsigned traffic has the same length), or None."""
    if not lay.aligned:
        return None
    names, formats, offsets = [], [], []
    for f in lay.fields:
        names.append(f.name)
        formats.append((_NUMPY[f.type], (f.length,)) if f.length else _NUMPY[f.type])
        offsets.append(4 + f.offset)
    for k, name in enumerate(TRAILER):
        names.append(name)
        formats.append("u1")
        offsets.append(4 + lay.size + k)
    end = 4 + lay.size + 7
    size = end + _pad(end - 4, 4) + 4
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": size})


def layout_by_schema(schema_name: str) -> Layout | None:
    """The layout of a recorded channel's schema name (``mavlink_msgs/msg/Heartbeat``)."""
    return _BY_SCHEMA.get(schema_name)


_BY_SCHEMA = {lay.schema_name: lay for lay in (layout(i) for i in mavlink.mavlink_map) if lay is not None}
