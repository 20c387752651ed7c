"""MAVLink 2 encoding and decoding through pymavlink's generated ardupilotmega dialect.

Only the generated codec is used (``MAVLink.pack`` / ``parse_buffer``), never mavutil's
connection object, so nothing depends on environment variables. Malformed input is
counted and dropped, never raised.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as dialect

try:  # pymavlink itself uses fastcrc when it is installed
    from fastcrc.crc16 import mcrf4xx as _crc16
except ImportError:  # pragma: no cover - fastcrc comes with pymavlink's dependencies
    def _crc16(data: bytes) -> int:
        return dialect.x25crc(data).crc

mavlink = dialect  # message classes and constants: mavlink.MAVLink_heartbeat_message, ...

# Messages sent at high rates, framed without pymavlink's per-message objects (no arrays, no strings).
FAST_IDS = (0, 1, 2, 24, 30, 32, 33, 74, 84, 245)
_HEADER = struct.Struct("<BBBBBBHB")
_CRC = struct.Struct("<H")
_FAST = {i: (dialect.mavlink_map[i].unpacker, tuple(dialect.mavlink_map[i].ordered_fieldnames), dialect.mavlink_map[i].crc_extra)
         for i in FAST_IDS}
_FAST_CRC_EXTRA = {i: bytes((dialect.mavlink_map[i].crc_extra,)) for i in FAST_IDS}
_ZEROS = [bytes(k) for k in range(256)]  # the zeros MAVLink 2 trimmed, by count
_PER_FRAME = ("_header", "_msgbuf", "_payload", "_crc")


def _fast_in(msg_id: int) -> tuple:
    """Decoding: class, payload unpacker, field names in wire order, CRC_EXTRA and the
    attributes every message of the class starts with (taken from one pymavlink makes, so
    that a message built from them is the one its constructor gives, in any version)."""
    cls = dialect.mavlink_map[msg_id]
    made = cls(*[0] * len(cls.fieldnames)).__dict__
    start = {k: v for k, v in made.items() if k not in cls.fieldnames and k not in _PER_FRAME}
    return cls, cls.unpacker, tuple(cls.ordered_fieldnames), _FAST_CRC_EXTRA[msg_id], start


_FAST_IN = {i: _fast_in(i) for i in FAST_IDS}

MAV_COMP_ID_AUTOPILOT1 = dialect.MAV_COMP_ID_AUTOPILOT1  # 1
MAV_COMP_ID_ONBOARD_COMPUTER = dialect.MAV_COMP_ID_ONBOARD_COMPUTER  # 191


@dataclass(slots=True)
class CodecStats:
    """Counters of what a codec has seen (all since start)."""

    packets_in: int = 0
    messages_in: int = 0
    malformed: int = 0  # bad CRC, bad prefix, truncated, undecodable
    bad_signature: int = 0
    unsigned_rejected: int = 0
    messages_out: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)

    def count(self, reason: str) -> None:
        self.by_reason[reason] = self.by_reason.get(reason, 0) + 1


class Codec:
    """One MAVLink 2 identity (sysid, compid): packs outgoing messages, parses incoming ones.

    signing_key: 32-byte secret; when set, outgoing messages are signed and incoming
    ones must carry a valid signature (unsigned and badly signed ones are counted and
    dropped, as is a replay with an old timestamp).
    """

    def __init__(self, sysid: int, compid: int, *, signing_key: bytes | None = None, link_id: int = 0) -> None:
        self.mav = dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.stats = CodecStats()
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError(f"a MAVLink 2 signing key has 32 bytes, got {len(signing_key)}")
            s = self.mav.signing
            s.secret_key = bytes(signing_key)
            s.link_id = link_id
            s.sign_outgoing = True
            s.allow_unsigned_callback = None
            s.timestamp = 1  # 10 us units since 2015-01-01; see set_signing_timestamp
            self.mav.check_signature = self._check_signature  # pymavlink's keeps forged timestamps

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """MAVLink 2 signature check: the hash first, then the timestamp.

        A packet is accepted when sha256(key + frame without the signature)[:6] matches
        and its 48-bit timestamp is newer than the last accepted one of its stream (link
        id, sysid, compid), or, for a new stream, at most a minute behind ours. Only an
        accepted packet moves the stream's timestamp. pymavlink 2.4.50 stores the timestamp
        before comparing the hash, so one forged packet with a far-future timestamp and a
        wrong signature locked every later genuine packet of that stream out (found by
        tests/test_security.py; the packet is kept in tests/corpus/).
        """
        sig = self.mav.signing
        digest = hashlib.sha256(sig.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if digest != bytes(msgbuf[-6:]):
            return False
        timestamp = int.from_bytes(msgbuf[-12:-6], "little")
        key = (msgbuf[-13], src_system, src_component)
        last = sig.stream_timestamps.get(key)
        if last is not None and timestamp <= last:
            return False  # a replay, or older than what the stream already sent
        if last is None and timestamp + 6000 * 1000 < sig.timestamp:
            return False  # a new stream more than a minute in the past
        sig.stream_timestamps[key] = timestamp
        sig.timestamp = max(sig.timestamp, timestamp)
        return True

    @property
    def sysid(self) -> int:
        return self.mav.srcSystem

    def set_signing_timestamp(self, timestamp_10us: int) -> None:
        """Start outgoing signature timestamps here (10 us since 2015-01-01 UTC)."""
        self.mav.signing.timestamp = max(self.mav.signing.timestamp, int(timestamp_10us))

    def encode(self, msg: dialect.MAVLink_message) -> bytes:
        """Pack one message as MAVLink 2 from this identity; advances the sequence number.

        The streamed messages (FAST_IDS) are framed here with struct and the CRC
        directly, byte for byte what pymavlink's pack gives (a test holds them equal)
        at a third of the cost; everything else, and everything signed, goes through
        pymavlink.
        """
        mav = self.mav
        mid = msg.get_msgId()
        layout = _FAST.get(mid) if not mav.signing.sign_outgoing else None
        if layout is None:
            buf = msg.pack(mav)
        else:
            packer, names, crc_extra = layout
            payload = packer.pack(*[getattr(msg, n) for n in names])
            end = len(payload)
            while end > 1 and payload[end - 1] == 0:  # MAVLink 2 trims trailing zeros
                end -= 1
            body = _HEADER.pack(end, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, mid & 0xFFFF, mid >> 16) + payload[:end]
            buf = b"\xfd" + body + _CRC.pack(_crc16(body + bytes((crc_extra,))))
        mav.seq = (mav.seq + 1) % 256
        self.stats.messages_out += 1
        return buf

    def frame(self, msg_id: int, payload: bytes) -> bytes | None:
        """Frame an already packed payload (wire order, full length) of message ``msg_id``
        (None when signing: use encode)."""
        mav = self.mav
        if mav.signing.sign_outgoing:
            return None
        end = len(payload.rstrip(b"\x00")) or 1  # MAVLink 2 trims trailing zeros, keeping one byte
        body = _HEADER.pack(end, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, msg_id & 0xFFFF, msg_id >> 16) + payload[:end]
        mav.seq = (mav.seq + 1) % 256
        self.stats.messages_out += 1
        return b"\xfd" + body + _CRC.pack(_crc16(body + bytes((dialect.mavlink_map[msg_id].crc_extra,))))

    def decode(self, data: bytes, *, stream: bool = False) -> list[dialect.MAVLink_message]:
        """Every valid message in ``data``.

        For datagrams (``stream=False``) a frame cut short at the end is counted as
        malformed and discarded, so one bad datagram cannot spoil the next. For byte
        streams (TCP, serial) a partial frame is kept for the next call.
        """
        self.stats.packets_in += 1
        out: list[dialect.MAVLink_message] = []
        mav = self.mav
        if not stream and mav.signing.secret_key is None:
            k = self._decode_fast(data, out)
            if k == len(data):
                self.stats.messages_in += len(out)
                return out
            data = data[k:]
        try:
            msgs = mav.parse_buffer(data) or []
        except (dialect.MAVError, struct.error, IndexError, ValueError, TypeError, KeyError) as exc:
            self.stats.malformed += 1
            self.stats.count(type(exc).__name__)
            msgs = []
            self._reset()
        for m in msgs:
            if isinstance(m, dialect.MAVLink_bad_data):
                reason = getattr(m, "reason", "bad data")
                if "signature" in reason.lower():
                    raw = bytes(m.data)
                    signed = len(raw) > 2 and raw[0] == 0xFD and raw[2] & 0x01
                    if signed:
                        self.stats.bad_signature += 1  # wrong key, or a replayed (old) timestamp
                    else:
                        self.stats.unsigned_rejected += 1
                else:
                    self.stats.malformed += 1
                self.stats.count(reason.split(":")[0][:40])
                continue
            out.append(m)
        if not stream and mav.buf_len() > 0:
            self.stats.malformed += 1
            self.stats.count("truncated")
            self._reset()
        self.stats.messages_in += len(out)
        return out

    @staticmethod
    def _decode_fast(data: bytes, out: list) -> int:
        """Unsigned MAVLink 2 frames of the streamed messages (FAST_IDS) at the start of a
        datagram, decoded with struct (the same messages pymavlink's parser gives, at a
        quarter of the cost); stops at the first other frame, bad CRC or cut-off frame and
        returns where, for pymavlink to parse (and count) the rest."""
        k, n, new, zero, header = 0, len(data), object.__new__, _ZEROS, dialect.MAVLink_header
        while k + 12 <= n and data[k] == 0xFD and data[k + 2] == 0:
            length = data[k + 1]
            end = k + 12 + length
            fast = _FAST_IN.get(data[k + 7] | data[k + 8] << 8 | data[k + 9] << 16)
            if fast is None or end > n:
                break
            cls, unpacker, names, extra, start = fast
            crc = data[end - 2] | data[end - 1] << 8
            if _crc16(data[k + 1:end - 2] + extra) != crc:
                break
            payload = data[k + 10:end - 2]
            size = unpacker.size
            msg = new(cls)  # what cls(*fields) makes, without its constructor's steps
            d = msg.__dict__
            d.update(start)
            d.update(zip(names, unpacker.unpack(payload + zero[size - length] if length < size else payload[:size])))
            d["_msgbuf"] = data[k:end]
            d["_payload"] = payload
            d["_crc"] = crc
            d["_header"] = header(cls.id, 0, 0, length, data[k + 4], data[k + 5], data[k + 6])
            out.append(msg)
            k = end
        return k

    def _reset(self) -> None:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = dialect.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False


SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signature timestamp (10 us units since 2015-01-01 UTC) of a Unix time."""
    return int((unix_s - SIGNING_EPOCH_UNIX_S) * 100_000)


def load_key(path) -> bytes:
    """A 32-byte signing key from a file holding 64 hex digits (or 32 raw bytes)."""
    from pathlib import Path

    from bpe_mav.errors import ConfigError

    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read signing key: {exc.strerror or exc}") from None
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    if len(data) == 32:
        return data
    raise ConfigError(f"{p}: a signing key is 64 hex digits (32 bytes), got {len(text)} characters")
