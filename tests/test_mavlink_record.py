"""MAVLink recorded as the bytes it went on the wire, readable as ROS 2 CDR (record/mavlink.py):
real frames, real MCAP files, mcap's own ROS 2 decoder and pymavlink's parser as the judges."""

import math
import random
import struct

import pytest
from conftest import bpe_mav as bpe_mav_cli
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

import bpe_mav
from bpe_mav.mavlink.codec import Codec, mavlink
from bpe_mav.record import mavlink as cdr
from bpe_mav.record.reader import mavlink_dict, mavlink_frames, read_messages
from bpe_mav.record.tlog import read_tlog
from bpe_mav.record.writer import Recorder

_BITS = {"int8_t": 8, "uint8_t": 8, "uint8_t_mavlink_version": 8, "int16_t": 16, "uint16_t": 16, "int32_t": 32,
         "uint32_t": 32, "int64_t": 64, "uint64_t": 64}


def _value(rng: random.Random, kind: str, length: int):
    def one():
        if kind == "float":
            return struct.unpack("<f", struct.pack("<f", rng.uniform(-1e4, 1e4)))[0]
        if kind == "double":
            return rng.uniform(-1e9, 1e9)
        if kind == "char":
            return rng.randrange(32, 127)
        bits = _BITS[kind]
        return rng.randrange(-(1 << bits - 1), 1 << bits - 1) if kind.startswith("int") else rng.randrange(0, 1 << bits)
    if kind == "char" and length:
        return bytes(rng.randrange(32, 127) for _ in range(rng.randrange(0, length + 1)))
    return [one() for _ in range(length)] if length else one()


def _random_message(cls, rng: random.Random):
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    return cls(*[_value(rng, kind, lengths[name]) for name, kind in zip(cls.fieldnames, cls.fieldtypes)])


def _same(want, got) -> bool:
    if isinstance(want, bytes):
        want = want.decode("ascii")
    if isinstance(want, str):
        return want.split("\x00")[0] == got
    if isinstance(want, (list, tuple)) or isinstance(got, (list, tuple, bytes)):
        return list(want) == list(got)
    if isinstance(want, float):
        return want == got or (math.isnan(want) and math.isnan(got))
    return want == got


def _read_back(path):
    """(layout, channel topic, CDR record, mcap_ros2's decoding) of every message of a file."""
    factory = DecoderFactory()
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if not channel.topic.startswith("/mavlink/"):
                continue
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            yield (cdr.layout_by_schema(schema.name), channel.topic, message.data,
                   factory.decoder_for(channel.message_encoding, schema)(message.data))


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_every_message_of_the_dialect_reads_back_through_mcaps_ros2_decoder_and_as_its_frame(tmp_path, signed):
    """Each of the dialect's messages (301 in pymavlink 2.4.50) from random field values (strings of any length,
    so MAVLink 2 trims trailing zeros): mcap's ROS 2 decoder gives pymavlink's values for
    every field, and the frame is rebuilt byte for byte (sequence, ids, signature)."""
    rng = random.Random(7)
    key = bytes(range(32)) if signed else None
    tx = Codec(7, 191, signing_key=key)
    if key is not None:
        tx.set_signing_timestamp(1_000_000)
    sent = {}
    rec = Recorder(tmp_path / "all.mcap")
    for mid, cls in sorted(mavlink.mavlink_map.items()):
        frame = tx.encode(_random_message(cls, rng))
        assert (frame[2] & 1) == signed
        sent[mid] = frame
        rec.write_mavlink("in", 1_700_000_000_000_000_000 + mid, frame)
    rec.close()
    # each message type a second time, trimmed to its first byte or not (the writer's path for
    # a type it has seen, which the first pass only prepared), rebuilt byte for byte too
    again = Recorder(tmp_path / "again.mcap")
    for mid, frame in sent.items():
        again.write_mavlink("in", 1, frame)
        again.write_mavlink("in", 2, frame)
    again.close()
    rebuilt = [f for _, _, f in mavlink_frames(tmp_path / "again.mcap")]
    assert rebuilt == [f for frame in sent.values() for f in (frame, frame)]
    rx = mavlink.MAVLink(None)
    checked = mismatched = 0
    for lay, topic, data, decoded in _read_back(tmp_path / "all.mcap"):
        assert topic == f"/mavlink/in/{lay.name}"
        assert cdr.frame(lay, data) == sent[lay.msgid]
        msg = rx.decode(bytearray(sent[lay.msgid]))
        ours = mavlink_dict(lay, data)  # what the project's readers get: straight from the record where aligned
        assert (ours["type"], ours["sysid"], ours["compid"]) == (lay.name, 7, 191)
        for name in msg.get_fieldnames():
            checked += 1
            mismatched += not _same(getattr(msg, name), getattr(decoded, name.lower()))
            want = getattr(msg, name)
            mismatched += not (_same(want, ours["fields"][name]) or (isinstance(want, float) and want != want and ours["fields"][name] is None))
        assert decoded.mav_sysid == 7 and decoded.mav_compid == 191 and len(bytes(decoded.mav_signature)) == (13 if signed else 0)
    assert len(sent) == len(mavlink.mavlink_map) >= 290 and checked > 1800 and mismatched == 0
    aligned = sum(cdr.layout(mid).aligned for mid in sent)
    assert 200 <= aligned < len(sent)  # (234 of 301 with pymavlink 2.4.50) copied as they are; the rest (strings, misaligned extensions) field by field


def test_a_mavlink_1_frame_and_a_datagram_of_frames_are_recorded_as_they_came(tmp_path):
    """MAVLink 1 (as older links send) and several frames in one datagram, a torn one at its end."""
    v1 = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    hb = bytes(mavlink.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(v1, force_mavlink1=True))
    assert hb[0] == 0xFE
    tx = Codec(3, 1)
    gpi = tx.encode(mavlink.MAVLink_global_position_int_message(1234, 473977420, 85455940, 498000, 10000, 1, -2, 3, 9000))
    text = tx.encode(mavlink.MAVLink_statustext_message(6, b"EKF3 IMU0 is using GPS"))
    trimmed = tx.encode(mavlink.MAVLink_local_position_ned_message(1234, 1.5, -2.25, 0.0, 0.0, 0.0, 0.0))  # 3 zero floats trimmed
    assert trimmed[1] < 28
    datagram = hb + gpi + trimmed + trimmed + text + gpi[:7]
    rec = Recorder(tmp_path / "d.mcap")
    rec.write_mavlink("in", 1, datagram)
    rec.close()
    frames = [f for _, _, f in mavlink_frames(tmp_path / "d.mcap")]
    assert frames == [hb, gpi, trimmed, trimmed, text]
    decoded = {lay.name: d for lay, _, _, d in _read_back(tmp_path / "d.mcap")}
    assert decoded["STATUSTEXT"].text == "EKF3 IMU0 is using GPS" and decoded["GLOBAL_POSITION_INT"].lat == 473977420
    assert decoded["HEARTBEAT"].mav_magic == 0xFE and decoded["HEARTBEAT"].custom_mode == 4


def test_a_flight_recorded_reads_back_as_it_flew_and_exports_as_the_tlog_of_its_datagrams(tmp_path):
    """A lockstep flight in one process: every message type recorded (both ways, every
    process) decodes through mcap's ROS 2 decoder to pymavlink's values; each controller
    recorded, frame for frame, the bytes the simulator sent its vehicle; and ``convert``
    exports a tlog that pymavlink reads to those frames."""
    bpe_mav.fly("paper_2d_square", duration_s=3, out=tmp_path)
    rx = mavlink.MAVLink(None)
    kinds = set()
    for path in sorted(tmp_path.glob("*.mcap")):
        for lay, topic, data, decoded in _read_back(path):
            kinds.add((topic.split("/")[2], lay.name))
            msg = rx.decode(bytearray(cdr.frame(lay, data)))
            assert all(_same(getattr(msg, n), getattr(decoded, n.lower())) for n in msg.get_fieldnames()), lay.name
    assert {("out", "SET_POSITION_TARGET_LOCAL_NED"), ("in", "GLOBAL_POSITION_INT"), ("neighbours", "GLOBAL_POSITION_INT"),
            ("in", "AUTOPILOT_VERSION"), ("in", "SYS_STATUS"), ("out", "TIMESYNC"), ("in", "COMMAND_ACK")} <= kinds
    sim_out = [(f[5], f) for _, t, f in mavlink_frames(tmp_path / "sim.mcap") if t.startswith("/mavlink/out/")]
    for v in (1, 2, 3, 4):
        flown = [f for _, t, f in mavlink_frames(tmp_path / f"controller_{v}.mcap") if t.startswith("/mavlink/in/")]
        assert len(flown) > 300 and flown == [f for s, f in sim_out if s == v]
    tlog = tmp_path / "c2.tlog"
    proc = bpe_mav_cli("convert", str(tmp_path / "controller_2.mcap"), "-o", str(tlog))
    recorded = [f for _, _, f in mavlink_frames(tmp_path / "controller_2.mcap")]
    exported = [bytes(msg.get_msgbuf()) for _, msg in read_tlog(tlog)]
    assert exported == recorded and f"{len(recorded)} MAVLink frames" in proc.stdout
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog))  # and pymavlink's own tlog reader takes it
    parsed = 0
    while log.recv_match() is not None:
        parsed += 1
    assert parsed == len(recorded)


def test_a_recording_of_the_json_format_before_is_read_the_same(tmp_path):
    """Files written before MAVLink was recorded as CDR (one JSON topic per direction) give
    the same dicts as the new ones."""
    frame = Codec(2, 1).encode(mavlink.MAVLink_local_position_ned_message(1234, 1.5, -2.25, -10.0, 0.1, float("nan"), 0.0))
    old = Recorder(tmp_path / "old.mcap")
    old.channel("/mavlink/in", "bpe_mav.MavlinkMessage", {"type": "object"})
    old.write("/mavlink/in", 5, {"type": "LOCAL_POSITION_NED", "msgid": 32, "sysid": 2, "compid": 1, "raw": frame.hex(),
                                 "fields": {"time_boot_ms": 1234, "x": 1.5, "y": -2.25, "z": -10.0, "vx": 0.10000000149011612,
                                            "vy": None, "vz": 0.0}})
    old.close()
    new = Recorder(tmp_path / "new.mcap")
    new.write_mavlink("in", 5, frame)
    new.close()
    (a,), (b,) = (list(read_messages(tmp_path / p, ["/mavlink/in"])) for p in ("old.mcap", "new.mcap"))
    assert {k: v for k, v in a.data.items() if k != "raw"} == b.data and b.topic == "/mavlink/in/LOCAL_POSITION_NED"


def test_a_mavlink_topic_reads_into_numpy_columns_in_one_pass_as_its_records_decode(tmp_path):
    """read_columns of a flight's /mavlink/in/<NAME> (unsigned, aligned: one numpy view over
    the records) equals pymavlink's decoding record by record; a message with a string
    (STATUSTEXT, field by field) reads the same way through its frames."""
    import numpy as np

    from bpe_mav.record.reader import read_columns

    bpe_mav.fly("paper_2d_square", duration_s=2, out=tmp_path)
    for topic in ("/mavlink/in/LOCAL_POSITION_NED", "/mavlink/in/GLOBAL_POSITION_INT", "/mavlink/out/SET_POSITION_TARGET_LOCAL_NED"):
        times, cols = read_columns(tmp_path / "controller_2.mcap", topic)
        rows = [m.data for m in read_messages(tmp_path / "controller_2.mcap", [topic])]
        assert len(times) == len(rows) > 90
        for name in rows[0]["fields"]:
            want = np.array([np.nan if r["fields"][name] is None else r["fields"][name] for r in rows])
            assert np.array_equal(cols[name], want.astype(cols[name].dtype), equal_nan=True), (topic, name)
        assert (cols["mav_sysid"] == [r["sysid"] for r in rows]).all() and (cols["mav_compid"] == [r["compid"] for r in rows]).all()
    rec = Recorder(tmp_path / "text.mcap")
    tx = Codec(3, 1)
    for k in range(3):
        rec.write_mavlink("in", k, tx.encode(mavlink.MAVLink_statustext_message(6, f"line {k}".encode())))
    rec.close()
    _, cols = read_columns(tmp_path / "text.mcap", "/mavlink/in/STATUSTEXT")
    assert list(cols["text"]) == ["line 0", "line 1", "line 2"] and list(cols["mav_sysid"]) == [3, 3, 3]
