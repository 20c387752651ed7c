"""Protocol layer on real bytes: golden frames, parsing of split and joined datagrams,
links over real UDP, frames, mission clock, position fusion, autopilot encodings."""

import struct
import time
from pathlib import Path

import numpy as np
import pytest

from bpe_mav.mavlink.autopilot import ARDUPILOT, PX4, profile_for
from bpe_mav.mavlink.clock import MissionClock
from bpe_mav.mavlink.codec import Codec, mavlink as m, signing_timestamp
from bpe_mav.mavlink.frames import GeodeticOrigin, enu_to_geodetic, enu_to_ned, geodetic_to_enu, ned_floats, ned_to_enu
from bpe_mav.mavlink.position import SharedPosition
from bpe_mav.mavlink.transport import LinkError, open_link
from bpe_mav.mavlink.translate import velocity_target


def x25(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX, written out independently of pymavlink."""
    crc = 0xFFFF
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def test_velocity_setpoint_golden_bytes():
    """SET_POSITION_TARGET_LOCAL_NED (id 84, CRC extra 143) from sysid 3 / compid 191,
    velocity only (type_mask 0x0DC7), LOCAL_NED, ENU (1, 2, 0.5) -> NED (2, 1, -0.5)."""
    codec = Codec(3, 191)
    frame = codec.encode(velocity_target(np.array([1.0, 2.0, 0.5]), 123456, 3))
    payload = struct.pack("<I11fHBBB", 123456, 0, 0, 0, 2.0, 1.0, -0.5, 0, 0, 0, 0, 0, 0x0DC7, 3, 1, 1)
    payload = payload.rstrip(b"\x00")  # MAVLink 2 trims trailing zeros
    header = bytes([0xFD, len(payload), 0, 0, 0, 3, 191, 84, 0, 0])
    crc = x25(header[1:] + payload + bytes([143]))
    assert frame == header + payload + struct.pack("<H", crc)
    assert codec.encode(velocity_target(np.zeros(3), 0, 3))[4] == 1  # sequence advances


def test_split_concatenated_and_corrupted_datagrams():
    tx, rx = Codec(1, 1), Codec(245, 190)
    frames = [tx.encode(m.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3)) for _ in range(3)]
    joined = b"".join(frames)
    assert [x.get_type() for x in rx.decode(joined)] == ["HEARTBEAT"] * 3
    # a stream (TCP, serial) may split a frame anywhere
    got = rx.decode(joined[:7], stream=True) + rx.decode(joined[7:20], stream=True) + rx.decode(joined[20:], stream=True)
    assert len(got) == 3
    # a datagram cut short is counted and does not spoil the next one
    before = rx.stats.malformed
    assert rx.decode(frames[0][:-3]) == []
    assert len(rx.decode(frames[1])) == 1
    bad = bytearray(frames[2])
    bad[12] ^= 0xFF
    assert rx.decode(bytes(bad)) == []
    assert rx.stats.malformed == before + 2


def test_udpin_answers_only_whom_it_is_told():
    from conftest import free_port_block

    port = free_port_block(2)
    server = open_link(f"udpin:127.0.0.1:{port}")
    client = open_link(f"udpout:127.0.0.1:{port}")
    try:
        server.send(b"lost")  # no peer heard yet: dropped and counted, never raised
        assert server.stats.unanswered == 1
        client.send(b"hello")
        import select

        select.select([server], [], [], 2)
        [(data, sender)] = server.recv()
        assert data == b"hello" and sender == ("127.0.0.1", client.local_port)
        server.send(b"still lost")  # heard, but not answered: a stranger gets nothing
        assert server.stats.unanswered == 2
        server.answer(sender)
        server.send(b"back")
        select.select([client], [], [], 2)
        assert client.recv() == [(b"back", ("127.0.0.1", port))]
    finally:
        server.close()
        client.close()


@pytest.mark.parametrize("url,text", [("bogus:1", "unknown scheme"), ("udpin:host", "expected HOST:PORT"),
                                      ("udpin:0.0.0.0:notaport", "is not a number"), ("udpout:1.2.3.4:70000", "out of range")])
def test_bad_connection_strings_are_named(url, text):
    with pytest.raises(LinkError, match=text):
        open_link(url)


def test_geodetic_round_trip_and_axes():
    o = GeodeticOrigin(47.397742, 8.545594, 488.0)
    enu = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [-2500.0, 1800.0, 120.0]])
    lat, lon, alt = enu_to_geodetic(enu, o)
    assert np.abs(geodetic_to_enu(lat, lon, alt, o) - enu).max() < 1e-6
    assert lon[1] > o.lon_deg and lat[2] > o.lat_deg and alt[3] == pytest.approx(488.0 + 120.0 + 0.75, abs=0.1)
    # one 1e-7 degree step: about 1.11 cm north, 0.75 cm east at this latitude
    step_n = geodetic_to_enu(o.lat_deg + 1e-7, o.lon_deg, o.alt_m, o)[1]
    step_e = geodetic_to_enu(o.lat_deg, o.lon_deg + 1e-7, o.alt_m, o)[0]
    assert step_n == pytest.approx(0.0111, abs=2e-4) and step_e == pytest.approx(0.0075, abs=2e-4)
    v = np.array([1.0, 2.0, 3.0])
    assert np.allclose(enu_to_ned(v), [2.0, 1.0, -3.0]) and np.allclose(ned_to_enu(enu_to_ned(v)), v)
    # the plain-float form every setpoint uses gives the same bits, signed zeros included
    for w in (v, np.array([0.0, -0.0, 0.0]), np.array([-1e-300, 7.5e6, -2.25])):
        assert [np.float64(x).tobytes() for x in ned_floats(w)] == [x.tobytes() for x in enu_to_ned(w)]
        assert all(type(x) is float for x in ned_floats(w))


def test_mission_clock_puts_every_vehicle_on_one_timeline():
    clock = MissionClock(1_700_000_010_000_000)
    clock.observe(1, 1_700_000_000_000_000, 5_000)  # booted 5 s before unix 1.7e9
    clock.observe(2, 1_700_000_000_000_000, 900_000)  # booted 900 s before
    assert clock.mission_time_s(1, 15_000) == pytest.approx(0.0)
    assert clock.mission_time_s(2, 910_000) == pytest.approx(0.0)
    assert clock.mission_time_s(3, 1) is None
    assert clock.mission_time_s(2, 912_500) == pytest.approx(2.5)
    clock.observe(4, 0, 100)  # no GPS time yet: ignored
    assert not clock.knows(4)
    clock.observe(4, 2_622, 2_622)  # ArduPilot before its GPS fix: microseconds, not GPS time
    assert not clock.knows(4)
    clock.observe(4, 1_700_000_000_000_000, 10_000)  # then GPS time
    assert clock.mission_time_s(4, 20_000) == pytest.approx(0.0)


def test_position_fusion_averages_out_quantisation_and_ignores_hovering():
    o = GeodeticOrigin(47.397742, 8.545594, 488.0)
    home = np.array([3.0, -2.0, 0.0])
    fused = SharedPosition()
    rng = np.random.default_rng(0)
    errors_raw, errors_fused = [], []

    def fix(true_enu, t_ms, v):
        lat, lon, alt = enu_to_geodetic(true_enu, o)
        cell = (int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1e3)))
        quant = geodetic_to_enu(cell[0] * 1e-7, cell[1] * 1e-7, cell[2] * 1e-3, o)
        fused.on_local(t_ms, tuple(enu_to_ned(true_enu - home)), tuple(enu_to_ned(v)))
        return quant, fused.on_global(t_ms, quant, cell)

    for k in range(500):  # moving on a circle for 10 s at 50 Hz
        a = 0.3 * k * 0.02
        true = home + np.array([np.cos(a), np.sin(a), 10.0]) + rng.normal(scale=1e-4, size=3)
        q, f = fix(true, 20 * k, np.zeros(3))
        errors_raw.append(np.linalg.norm(q - true))
        errors_fused.append(np.linalg.norm(f - true))
    assert np.mean(errors_raw[-100:]) > 3e-3
    assert np.max(errors_fused[-100:]) < 1e-3  # a quarter of the raw error after 10 s
    assert np.mean(errors_fused[-100:]) < 0.25 * np.mean(errors_raw[-100:])
    hover = home + np.array([1.0, 1.0, 10.0])
    for k in range(500, 3000):  # then hovering in one quantisation cell for 50 s
        q, f = fix(hover, 20 * k, np.zeros(3))
    assert np.linalg.norm(f - hover) < 1e-3  # hovering does not pull the average onto one cell
    # an origin reset (the local frame jumps 30 m) restarts the average
    home = home + np.array([30.0, 0.0, 0.0])
    for k in range(3000, 3100):
        q, f = fix(hover, 20 * k, np.zeros(3))
    assert fused.resets == 1 and np.linalg.norm(f - hover) < 0.02


def test_autopilot_mode_encodings():
    assert PX4.modes["OFFBOARD"] == 393216 and PX4.modes["AUTO.LOITER"] == 50593792
    assert PX4.set_mode_params("OFFBOARD", armed=True) == (129.0, 6.0, 0.0)
    assert PX4.decode_set_mode(4.0, 3.0) == 50593792 and PX4.decode_set_mode(float("nan"), 0) is None
    assert ARDUPILOT.set_mode_params("GUIDED") == (1.0, 4.0, 0.0) and ARDUPILOT.modes["BRAKE"] == 17
    assert ARDUPILOT.decode_set_mode(17, float("nan")) == 17 and ARDUPILOT.decode_set_mode(99, 0) is None
    assert profile_for(3) is ARDUPILOT and profile_for(12) is PX4 and profile_for(0) is None


def test_fast_framing_equals_pymavlink_for_every_streamed_message():
    from bpe_mav.mavlink.codec import FAST_IDS

    rng = np.random.default_rng(3)
    for mid in FAST_IDS:
        cls = m.mavlink_map[mid]
        for trial in range(20):
            values = []
            for name, fmt in zip(cls.fieldnames, cls.fieldtypes):
                if fmt in ("float", "double"):
                    values.append(float(rng.normal()) if trial % 3 else 0.0)
                else:
                    bits = int(fmt.replace("uint", "").replace("int", "").replace("_t", ""))
                    lo, hi = (0, 2 ** bits - 1) if fmt.startswith("uint") else (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)
                    values.append(int(lo + (hi - lo) * float(rng.random())) if trial % 3 else 0)
            fast, ref = Codec(7, 1), Codec(7, 1)
            ref.mav.seq = fast.mav.seq = trial
            msg = cls(*values)
            expected = msg.pack(ref.mav)
            assert fast.encode(cls(*values)) == expected, (cls.__name__, trial)


def test_scalar_enu_frame_matches_the_array_conversion():
    from bpe_mav.mavlink.frames import EnuFrame

    o = GeodeticOrigin(-33.9, 151.2, 20.0)
    frame = EnuFrame(o)
    rng = np.random.default_rng(5)
    for _ in range(50):
        lat, lon, alt = o.lat_deg + rng.normal(scale=0.01), o.lon_deg + rng.normal(scale=0.01), o.alt_m + rng.normal(scale=50)
        assert np.allclose(frame.to_enu(lat, lon, alt), geodetic_to_enu(lat, lon, alt, o), atol=1e-6)


def test_a_small_fleet_converted_point_by_point_agrees_with_the_array_conversion():
    """enu_to_geodetic takes up to FLOAT_ROWS points one by one in floats (a small fleet's
    every frame), more as arrays: the two agree to a few nanometres up to 20 km off."""
    from bpe_mav.mavlink import frames

    o = GeodeticOrigin(47.397742, 8.545594, 488.0)
    rng = np.random.default_rng(9)
    few = rng.uniform(-20000.0, 20000.0, (frames.FLOAT_ROWS, 3))
    many = np.vstack([few, rng.uniform(-20000.0, 20000.0, (40, 3))])  # the first rows the same
    a, b = np.column_stack(enu_to_geodetic(few, o)), np.column_stack(enu_to_geodetic(many, o))[: len(few)]
    assert np.abs((a - b) * [111e3, 111e3, 1.0]).max() < 1e-8  # metres
    assert np.abs(geodetic_to_enu(*a.T, o) - few).max() < 1e-8
    assert [x.shape for x in enu_to_geodetic(np.zeros((0, 3)), o)] == [(0,), (0,), (0,)]


CORPUS = Path(__file__).parent / "corpus"


def test_packets_that_found_bugs_stay_harmless():
    """tests/corpus: every packet that once broke something. A forged signed packet must
    neither be accepted nor keep its (future) timestamp: the genuine stream it imitates
    goes on being accepted."""
    key = bytes(range(1, 33))
    genuine = Codec(2, 1, signing_key=key)
    genuine.set_signing_timestamp(signing_timestamp(time.time()))
    rx = Codec(1, 191, signing_key=key)
    frames = [bytes.fromhex(line) for line in (CORPUS / "signing_forged_future_timestamp.hex").read_text().splitlines()
              if line and not line.startswith("#")]
    assert frames
    position = m.MAVLink_global_position_int_message(1000, 473977420, 85455940, 498000, 10000, 0, 0, 0, 0)
    assert len(rx.decode(genuine.encode(position))) == 1
    for frame in frames:
        assert rx.decode(frame) == []
    for _ in range(3):
        got = rx.decode(genuine.encode(position))
        assert len(got) == 1 and got[0].lat == 473977420
    assert rx.stats.bad_signature == len(frames) and rx.stats.messages_in == 4


def _random_message(cls, rng, zeros: bool):
    values = []
    for fmt, length in zip(cls.fieldtypes, cls.array_lengths):
        if fmt == "char":
            values.append(b"text"[: max(1, length)])
            continue
        if fmt in ("float", "double"):
            draw = lambda: 0.0 if zeros else float(rng.normal() * 100)  # noqa: E731
        else:
            bits = int(fmt.replace("uint", "").replace("int", "").replace("_t", ""))
            lo, hi = (0, 2 ** bits - 1) if fmt.startswith("uint") else (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)
            draw = lambda: 0 if zeros else int(lo + (hi - lo) * float(rng.random()))  # noqa: E731
        values.append([draw() for _ in range(length)] if length else draw())
    return cls(*values)


def test_fast_decoding_equals_pymavlinks_parser():
    """Codec.decode parses unsigned streamed messages itself; whatever the datagram (fast and
    other messages mixed, trimmed payloads, cut short, bits flipped), it gives the messages,
    headers and raw frames pymavlink's own parser gives, and counts what pymavlink rejects."""
    from bpe_mav.mavlink.codec import FAST_IDS

    rng = np.random.default_rng(11)
    kinds = [m.mavlink_map[i] for i in FAST_IDS] + [m.MAVLink_statustext_message, m.MAVLink_command_long_message,
                                                   m.MAVLink_home_position_message]
    tx = Codec(9, 1)
    damaged = 0
    for trial in range(400):
        frames = [tx.encode(_random_message(kinds[int(rng.integers(len(kinds)))], rng, zeros=trial % 5 == 0))
                  for _ in range(int(rng.integers(1, 5)))]
        data = bytearray(b"".join(frames))
        if trial % 4 == 1:
            data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
        elif trial % 4 == 2:
            data = data[: int(rng.integers(1, len(data)))]
        data = bytes(data)
        ref = m.MAVLink(None)
        ref.robust_parsing = True
        parsed = ref.parse_buffer(data) or []
        expected = [x for x in parsed if not isinstance(x, m.MAVLink_bad_data)]
        rejected = len(parsed) - len(expected) + (ref.buf_len() > 0)
        rx = Codec(1, 191)
        got = rx.decode(data)
        assert [x.get_type() for x in got] == [x.get_type() for x in expected], trial
        for a, b in zip(got, expected):
            assert a.to_dict() == b.to_dict() and bytes(a.get_msgbuf()) == bytes(b.get_msgbuf())
            assert (a.get_seq(), a.get_srcSystem(), a.get_srcComponent()) == (b.get_seq(), b.get_srcSystem(), b.get_srcComponent())
        assert rx.stats.malformed == rejected, trial
        if trial % 4 in (0, 3):  # intact
            assert len(got) == len(frames) and rejected == 0
        else:
            damaged += len(got) < len(frames)
    assert damaged > 100


def test_bulk_framing_equals_pymavlink_for_every_streamed_message():
    """The simulator frames each streamed message for its whole fleet at once (mavlink/bulk.py):
    every row is the frame pymavlink packs for it, trailing zeros trimmed, CRC right."""
    from bpe_mav.mavlink.bulk import frame_rows, wire_dtype
    from bpe_mav.sim.telemetry import STREAMABLE

    rng = np.random.default_rng(4)
    for mid in STREAMABLE:
        cls = m.mavlink_map[mid]
        msgs = [_random_message(cls, rng, zeros=r % 7 == 0) for r in range(60)]
        ref = Codec(0, 1)
        packed = []
        for x in msgs:
            ref.mav.seq = len(packed) * 37 % 256
            ref.mav.srcSystem = len(packed) % 255 + 1
            packed.append(x.pack(ref.mav))
        payloads = np.frombuffer(b"".join(p[10:-2] + bytes(wire_dtype(mid).itemsize - (len(p) - 12)) for p in packed), dtype=wire_dtype(mid))
        seq = np.arange(60) * 37 % 256
        frames, sizes = frame_rows(mid, payloads, seq, np.arange(60) % 255 + 1, 1)
        assert [bytes(f[:s]) for f, s in zip(frames, sizes)] == packed, cls.__name__
