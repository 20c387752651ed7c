"""MAVLink messages as recorded: decoded fields (pymavlink's names) plus the raw frame."""

from __future__ import annotations

from typing import Any

MAVLINK_RECORD_SCHEMA = {
    "type": "object",
    "description": "One MAVLink message: type, source ids, decoded fields and the frame's bytes in hex",
    "properties": {
        "type": {"type": "string"}, "msgid": {"type": "integer"}, "sysid": {"type": "integer"},
        "compid": {"type": "integer"}, "fields": {"type": "object"}, "raw": {"type": "string"},
    },
}


def _plain(v: Any) -> Any:
    if isinstance(v, (bytes, bytearray)):
        return v.decode("ascii", "replace").rstrip("\x00")
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, float) and v != v:
        return None  # NaN is not JSON
    return v


_NUMBERS = (int, float)


def mavlink_record(msg, raw: bytes | None = None) -> dict:
    """The JSON form of a pymavlink message (``raw``: the frame, default the message's own buffer)."""
    buf = raw if raw is not None else msg.get_msgbuf()
    fields = {}
    for name in msg.get_fieldnames():
        v = getattr(msg, name)
        fields[name] = (None if v != v else v) if type(v) in _NUMBERS else _plain(v)  # NaN is not JSON
    return {
        "type": msg.get_type(), "msgid": msg.get_msgId(), "sysid": msg.get_srcSystem(), "compid": msg.get_srcComponent(),
        "fields": fields, "raw": bytes(buf).hex() if buf is not None else "",
    }


def frame_records(data: bytes, decoder) -> list[dict]:
    """The JSON form of every MAVLink 2 frame in a datagram we built ourselves.

    Frames of the high-rate messages (``codec.FAST_IDS``: fixed-size, no arrays or
    strings) are unpacked straight from their payload, without pymavlink's message
    objects or a CRC check (we made them); any other frame goes through ``decoder``
    (a ``Codec``). Gives the same records as ``mavlink_record``.
    """
    out: list[dict] = []
    k, n = 0, len(data)
    while k + 12 <= n and data[k] == 0xFD:
        length, incompat = data[k + 1], data[k + 2]
        end = k + 12 + length + (13 if incompat & 1 else 0)
        msgid = data[k + 7] | data[k + 8] << 8 | data[k + 9] << 16
        fast = FAST_LAYOUT.get(msgid)
        frame = data[k:end]
        if fast is None:
            out += [mavlink_record(m, frame) for m in decoder.decode(frame)]
        else:
            name, unpacker, fieldnames = fast
            payload = data[k + 10:k + 10 + length]
            values = unpacker.unpack(payload + bytes(unpacker.size - length))
            out.append({"type": name, "msgid": msgid, "sysid": data[k + 5], "compid": data[k + 6],
                        "fields": {f: (None if v != v else v) for f, v in zip(fieldnames, values)}, "raw": frame.hex()})
        k = end
    return out


def _fast_layout() -> dict:
    from bpe_mav.mavlink.codec import FAST_IDS, mavlink

    out = {}
    for i in FAST_IDS:
        cls = mavlink.mavlink_map[i]
        out[i] = (cls.msgname, cls.unpacker, tuple(cls.ordered_fieldnames))
    return out


FAST_LAYOUT = _fast_layout()
