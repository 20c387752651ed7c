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


def mavlink_record(msg, raw: bytes | None = None) -> dict:
    """The JSON form of a pymavlink message (``raw``: the frame, default the message's own buffer)."""
    buf = raw if raw is not None else msg.get_msgbuf()
    return {
        "type": msg.get_type(), "msgid": msg.get_msgId(), "sysid": msg.get_srcSystem(), "compid": msg.get_srcComponent(),
        "fields": {name: _plain(getattr(msg, name)) for name in msg.get_fieldnames()},
        "raw": bytes(buf).hex() if buf is not None else "",
    }
