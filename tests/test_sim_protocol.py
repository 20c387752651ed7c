"""The simulator as a MAVLink peer sees it: real UDP bytes on loopback, decoded by pymavlink."""

import collections
import math
import select
import struct
import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest
from conftest import free_port_block

from bpe_mav.config import load_scenario
from bpe_mav.mavlink.codec import Codec, mavlink as m
from bpe_mav.mavlink.frames import GeodeticOrigin, geodetic_to_enu
from bpe_mav.mavlink.transport import UdpLink
from bpe_mav.mavlink.translate import command_long, velocity_target
from bpe_mav.sim.server import SimConfig, Simulator

ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4


class Peer:
    """A ground station / offboard client on one vehicle's port (MAVSDK's identity by default)."""

    def __init__(self, port: int, sysid: int = 245, compid: int = 190) -> None:
        self.link = UdpLink("peer", bind=("127.0.0.1", port), peer=None)
        self.codec = Codec(sysid, compid)
        self.backlog = collections.deque()  # decoded but not yet consumed (a datagram batch may hold several)

    def send(self, msg) -> None:
        self.raw(self.codec.encode(msg))

    def raw(self, data: bytes) -> None:
        if self.link.peer is None:  # like any udpin client: answer once the vehicle was heard
            next(iter(self.messages(3.0)), None)
        self.link.send(data)

    def messages(self, seconds: float):
        end = time.monotonic() + seconds
        while True:
            while self.backlog:
                yield self.backlog.popleft()
            left = end - time.monotonic()
            if left <= 0:
                return
            select.select([self.link], [], [], left)
            for d, sender in self.link.recv():
                self.link.answer(sender)
                self.backlog.extend(self.codec.decode(d))

    def wait(self, kind: str, seconds: float = 3.0, pred=lambda msg: True):
        for msg in self.messages(seconds):
            if msg.get_type() == kind and pred(msg):
                return msg
        raise AssertionError(f"no {kind} within {seconds} s")

    def command(self, target: int, cmd: int, *params: float):
        self.send(command_long(target, cmd, *params))
        return self.wait("COMMAND_ACK", pred=lambda a: a.command == cmd)

    def close(self) -> None:
        self.link.close()


@contextmanager
def running_sim(configs, *, flavour="px4", start="ground", speedup=4.0, **kw):
    sc = load_scenario(configs / "paper_2d_square.toml")
    base = free_port_block()
    peers = [Peer(base + i) for i in range(sc.n)]
    sim = Simulator(sc, SimConfig(flavour=flavour, start=start, speedup=speedup, base_port=base, gcs_port=None,
                                  epoch_unix_us=1_700_000_000_000_000, **kw))
    th = threading.Thread(target=sim.run, daemon=True)
    th.start()
    try:
        yield sim, peers
    finally:
        sim.request_stop()
        th.join(5)
        for p in peers:
            p.close()


def test_px4_heartbeat_identity_and_default_streams(configs):
    with running_sim(configs, flavour="px4") as (sim, peers):
        hb = peers[1].wait("HEARTBEAT")
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (2, 1)
        assert hb.autopilot == 12 and hb.type == 2 and hb.base_mode & 1 and not hb.base_mode & 128
        assert hb.custom_mode == (4 << 16) | (3 << 24) and hb.system_status == 3  # AUTO.LOITER, standby
        counts: dict[str, int] = {}
        boot = []
        for msg in peers[0].messages(1.0):
            counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
            if msg.get_type() == "GLOBAL_POSITION_INT":
                boot.append(msg.time_boot_ms)
        sim_seconds = (boot[-1] - boot[0]) / 1000
        assert 45 <= (len(boot) - 1) / sim_seconds <= 55  # 50 Hz in simulation time
        for kind in ("LOCAL_POSITION_NED", "SYS_STATUS", "EXTENDED_SYS_STATE", "ATTITUDE", "SYSTEM_TIME"):
            assert counts.get(kind, 0) > 0, kind


def test_ardupilot_sends_only_heartbeat_until_asked(configs):
    with running_sim(configs, flavour="ardupilot") as (sim, peers):
        kinds = {msg.get_type() for msg in peers[0].messages(1.0)}
        assert kinds == {"HEARTBEAT"}
        ack = peers[0].command(1, 511, 33, 100_000)  # GLOBAL_POSITION_INT every 100 ms
        assert ack.result == ACCEPTED
        assert (ack.target_system, ack.target_component) == (245, 190)  # addressed to the sender
        boot = [msg.time_boot_ms for msg in peers[0].messages(1.5) if msg.get_type() == "GLOBAL_POSITION_INT"]
        rate = (len(boot) - 1) / ((boot[-1] - boot[0]) / 1000)
        assert 9 <= rate <= 11
        assert peers[0].command(1, 511, 33, -1).result == ACCEPTED  # -1 disables
        time.sleep(0.2)
        assert not [1 for msg in peers[0].messages(0.6) if msg.get_type() == "GLOBAL_POSITION_INT"]


def test_every_command_is_acknowledged_unknown_ones_unsupported(configs):
    with running_sim(configs) as (sim, peers):
        assert peers[0].command(1, 31000).result == UNSUPPORTED
        # NaN parameters (MAVSDK's habit with PX4) never crash it
        assert peers[0].command(1, 400, 1, float("nan")).result in (ACCEPTED, FAILED)
        ack = peers[0].command(1, 512, 148)  # REQUEST_MESSAGE AUTOPILOT_VERSION
        assert ack.result == ACCEPTED
        ver = peers[0].wait("AUTOPILOT_VERSION")
        assert ver.capabilities & 8192 and ver.capabilities & 128  # MAVLINK2, SET_POSITION_TARGET_LOCAL_NED
        assert peers[0].command(1, 512, 242).result == ACCEPTED
        home = peers[0].wait("HOME_POSITION")
        assert home.latitude != 0 and home.q[0] == 1.0
        assert peers[0].command(1, 512, 9999).result == DENIED
        # commands for another system on this bus are not ours to answer
        peers[0].send(command_long(3, 31000))
        assert not [a for a in peers[0].messages(0.5) if a.get_type() == "COMMAND_ACK"]


def test_arming_waits_for_the_position_estimate(configs):
    with running_sim(configs, flavour="ardupilot", ready_s=2.0, speedup=2.0) as (sim, peers):
        ack = peers[0].command(1, 400, 1)
        assert ack.result == FAILED
        assert peers[0].wait("STATUSTEXT").text.startswith("PreArm: Need Position Estimate")
        time.sleep(1.2)  # 2.4 s of simulated time
        assert peers[0].command(1, 400, 1).result == ACCEPTED
        assert peers[0].wait("HEARTBEAT", pred=lambda h: h.base_mode & 128).system_status == 4


def test_px4_offboard_needs_a_recent_setpoint(configs):
    with running_sim(configs, flavour="px4") as (sim, peers):
        p = peers[0]
        assert p.command(1, 176, 1, 6, 0).result == TEMPORARILY_REJECTED
        p.send(velocity_target(np.zeros(3), 0, 1))
        assert p.command(1, 176, 1, 6, 0).result == ACCEPTED
        assert p.wait("HEARTBEAT", pred=lambda h: h.custom_mode == 6 << 16)


def test_velocity_setpoints_move_the_vehicle_as_commanded(configs):
    """Paper start (armed, flying, OFFBOARD): 2 m/s east for 2 s of simulated time moves 4 m east."""
    with running_sim(configs, flavour="px4", start="paper", speedup=2.0) as (sim, peers):
        p = peers[0]
        origin = GeodeticOrigin(47.397742, 8.545594, 488.0)
        first = p.wait("GLOBAL_POSITION_INT")
        start = geodetic_to_enu(first.lat * 1e-7, first.lon * 1e-7, first.alt * 1e-3, origin)
        t0 = first.time_boot_ms
        last = first
        for msg in p.messages(1.6):
            if msg.get_type() == "GLOBAL_POSITION_INT":
                last = msg
                if msg.time_boot_ms - t0 < 2000:
                    p.send(velocity_target(np.array([2.0, 0.0, 0.0]), msg.time_boot_ms, 1))
                elif msg.time_boot_ms - t0 < 2200:
                    p.send(velocity_target(np.zeros(3), msg.time_boot_ms, 1))
        end_t = last.time_boot_ms
        moved = geodetic_to_enu(last.lat * 1e-7, last.lon * 1e-7, last.alt * 1e-3, origin) - start
        assert end_t - t0 >= 2500
        assert moved[0] == pytest.approx(4.0, abs=0.05)  # 2 m/s x 2 s
        assert abs(moved[1]) < 0.02 and abs(moved[2]) < 0.02
        # setpoints stopped: after COM_OF_LOSS_T (1 s) PX4 falls back to Hold
        assert p.wait("HEARTBEAT", seconds=3.0, pred=lambda h: h.custom_mode == (4 << 16) | (3 << 24))
        assert sim.vehicles[0].counters.failsafes == 1


def test_ardupilot_brakes_after_guid_timeout_and_stays_guided(configs):
    with running_sim(configs, flavour="ardupilot", start="paper", speedup=4.0) as (sim, peers):
        p = peers[0]
        assert p.command(1, 511, 33, 20_000).result == ACCEPTED
        p.send(velocity_target(np.array([0.0, 1.0, 0.0]), 0, 1))
        speeds = []
        for msg in p.messages(1.5):  # 6 s of simulated time
            if msg.get_type() == "GLOBAL_POSITION_INT":
                speeds.append((msg.time_boot_ms, msg.vx))
        # timed from the first position that shows the setpoint (a busy machine delivers it a
        # frame or more after the positions already under way)
        t0 = next((t for t, vx in speeds if vx != 0), None)
        assert t0 is not None and t0 < 1000, speeds[:5]
        moving = [vx for t, vx in speeds if t0 <= t < t0 + 2900]
        stopped = [vx for t, vx in speeds if t > t0 + 3100]
        assert moving and all(v == 100 for v in moving)  # 1 m/s north kept for GUID_TIMEOUT
        assert stopped and all(v == 0 for v in stopped)
        assert sim.vehicles[0].mode_name == "GUIDED" and sim.vehicles[0].armed


def test_vehicles_have_their_own_homes(configs):
    with running_sim(configs) as (sim, peers):
        local = [p.wait("LOCAL_POSITION_NED") for p in peers[:2]]
        glob = [p.wait("GLOBAL_POSITION_INT") for p in peers[:2]]
        assert all(abs(lp.x) < 1e-6 and abs(lp.y) < 1e-6 for lp in local)  # both at their own origin
        origin = GeodeticOrigin(47.397742, 8.545594, 488.0)
        a, b = (geodetic_to_enu(g.lat * 1e-7, g.lon * 1e-7, g.alt * 1e-3, origin) for g in glob)
        assert np.allclose(b[:2] - a[:2], [-2.0, 1.0], atol=0.02)  # homes below (1, 1) and (-1, 2)


def test_bad_input_is_counted_and_dropped(configs):
    with running_sim(configs, start="paper") as (sim, peers):
        p = peers[0]
        good = p.codec.encode(velocity_target(np.array([0.1, 0.0, 0.0]), 0, 1))
        p.raw(good[:-5])  # truncated
        flipped = bytearray(good)
        flipped[15] ^= 0x40
        p.raw(bytes(flipped))  # bad CRC
        p.raw(b"\x00garbage\xff" * 5)
        p.send(velocity_target(np.array([math.nan, 0.0, 0.0]), 0, 1))
        p.send(velocity_target(np.array([5000.0, 0.0, 0.0]), 0, 1))
        p.send(velocity_target(np.array([0.1, 0.0, 0.0]), 0, 7))  # someone else's
        p.send(m.MAVLink_param_request_list_message(1, 1))
        values = [v for v in p.messages(1.0) if v.get_type() == "PARAM_VALUE"]
        assert values and {v.param_count for v in values} == {len(values)}
        v = sim.vehicles[0]
        assert sim.codecs[0][0].stats.malformed >= 3
        assert v.counters.setpoints_rejected == 2 and v.counters.wrong_target == 1
        assert peers[0].wait("HEARTBEAT")  # still alive


def test_ftp_gets_a_nak_and_set_mode_an_ack(configs):
    with running_sim(configs, flavour="ardupilot") as (sim, peers):
        p = peers[0]
        payload = [0] * 251
        payload[0], payload[3] = 7, 4  # seq 7, OpenFileRO
        p.send(m.MAVLink_file_transfer_protocol_message(0, 1, 1, payload))
        nak = p.wait("FILE_TRANSFER_PROTOCOL")
        b = bytes(nak.payload)
        assert struct.unpack("<H", b[:2])[0] == 8 and b[3] == 129 and b[5] == 4 and b[12] == 10
        p.send(m.MAVLink_set_mode_message(1, 1, 4))
        ack = p.wait("COMMAND_ACK", pred=lambda a: a.command == 11)
        assert ack.result == ACCEPTED
        assert p.wait("HEARTBEAT", pred=lambda h: h.custom_mode == 4).base_mode & 8  # GUIDED flag


def test_lockstep_advances_exactly_one_frame_per_answer(configs):
    sc = load_scenario(configs / "paper_2d_square.toml")
    base = free_port_block()
    peers = [Peer(base + i) for i in range(sc.n)]
    sim = Simulator(sc, SimConfig(start="paper", lockstep=True, base_port=base, gcs_port=None, duration_s=1.0))
    th = threading.Thread(target=sim.run, daemon=True)
    th.start()
    seen = {i: [] for i in range(sc.n)}
    try:
        end = time.monotonic() + 20
        while th.is_alive() and time.monotonic() < end:
            for i, p in enumerate(peers):
                for msg in p.messages(0.01):
                    if msg.get_type() == "GLOBAL_POSITION_INT":
                        seen[i].append(msg.time_boot_ms)
                        p.send(velocity_target(np.zeros(3), msg.time_boot_ms, i + 1))
        th.join(5)
    finally:
        for p in peers:
            p.close()
    assert sim.frame == 50 and sim.gate.timeouts == 0
    for times in seen.values():
        uniq = sorted(set(times))
        assert uniq == list(range(0, 1001, 20))  # every frame, 20 ms apart, none skipped


def test_link_impairment_is_seeded_and_does_what_it_says(configs):
    """Lockstep with minimal responders, every vehicle link impaired: the positions that
    arrive show the loss, the latency plus jitter, duplicates and reordering asked for,
    and the same seed gives the same packets."""
    from bpe_mav.scenario import LinkImpairment

    def run(seed):
        sc = load_scenario(configs / "paper_2d_square.toml")
        base = free_port_block()
        peers = [Peer(base + i) for i in range(sc.n)]
        spec = LinkImpairment(loss=0.2, latency_s=0.1, jitter_s=0.04, duplicate=0.1, reorder=0.1, seed=seed)
        sim = Simulator(sc, SimConfig(start="paper", lockstep=True, base_port=base, gcs_port=None, duration_s=20.0, impairment=spec))
        th = threading.Thread(target=sim.run, daemon=True)
        th.start()
        got = {i: [] for i in range(sc.n)}  # (frame time when received (ms), GPI time_boot_ms)
        try:
            end = time.monotonic() + 60
            while th.is_alive() and time.monotonic() < end:
                for i, p in enumerate(peers):
                    for msg in p.messages(0.002):
                        if msg.get_type() == "GLOBAL_POSITION_INT":
                            got[i].append((int(round(sim.now_s * 1000)), msg.time_boot_ms))
                            p.send(velocity_target(np.zeros(3), msg.time_boot_ms, i + 1))
            th.join(5)
        finally:
            for p in peers:
                p.close()
        return sim, got

    sim, got = run(seed=7)
    assert sim.frame == 1000
    sent = 1001  # frames 0..1000 (the start-up gate's repeats bypass the impairment and are left out)
    for i, rx in got.items():
        rx = [(now, ms) for now, ms in rx if now > 0]
        times = [ms for _, ms in rx]
        unique = set(times)
        loss = 1 - len(unique) / sent
        assert 0.12 < loss < 0.28, loss
        delays = np.array([now - ms for now, ms in rx])
        assert delays.min() >= 100  # never earlier than the latency
        assert 115 < np.median(delays) < 160  # (observed by a reader thread: may lag a frame or two)
        mean_delay = sim.down[i].stats.delay_sum_s / (sim.down[i].stats.offered - sim.down[i].stats.dropped + sim.down[i].stats.duplicated)
        assert mean_delay == pytest.approx(0.1 + 0.04 / 2 + 0.1 * 0.05, abs=0.006)  # latency + mean jitter + hold-backs
        dups = len(times) - len(unique)
        assert 0.04 < dups / len(unique) < 0.18
        overtaken = sum(1 for a, b in zip(times, times[1:]) if b < a)
        assert overtaken > 20
    _, again = run(seed=7)
    assert [ms for _, ms in again[2]] == [ms for _, ms in got[2]]  # deterministic for a seed


def test_signing_rejects_unsigned_wrongly_signed_and_replayed_commands(configs):
    from bpe_mav.mavlink.codec import signing_timestamp

    key = bytes(range(32))
    with running_sim(configs, flavour="px4", start="paper", signing_key=key) as (sim, peers):
        p = peers[0]
        hb = p.wait("HEARTBEAT")  # unsigned receiver: what the vehicle signs still parses
        assert hb.get_srcSystem() == 1
        signed = Codec(245, 190, signing_key=key)
        signed.set_signing_timestamp(signing_timestamp(time.time()))
        wrong = Codec(245, 190, signing_key=bytes(32))
        frame = signed.encode(command_long(1, 31000))
        p.raw(frame)
        ack = p.wait("COMMAND_ACK", pred=lambda a: a.command == 31000)
        assert ack.result == UNSUPPORTED  # signed: accepted and answered
        p.raw(frame)  # replay of the very same signed frame
        p.send(command_long(1, 31001))  # unsigned
        p.raw(wrong.encode(command_long(1, 31002)))  # signed with another key
        p.send(velocity_target(np.array([5.0, 0.0, 0.0]), 0, 1))  # unsigned setpoint
        acks = [a.command for a in p.messages(1.0) if a.get_type() == "COMMAND_ACK"]
        assert acks == []
        st = sim.codecs[0][0].stats
        assert st.unsigned_rejected == 2 and st.bad_signature == 2  # the replay counts as a bad signature
        assert sim.vehicles[0].counters.setpoints_applied == 0 and sim.vehicles[0].counters.commands == 1


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_fleet_step_equals_each_vehicle_deciding_for_itself(flavour):
    """The fleet's physics (sim/physics.py) decides for cruising vehicles in one expression;
    the result is what each vehicle's own autopilot (Vehicle.demand) decides, through
    setpoints by position and velocity, an autopilot's response (delays, lag, position
    loop, the velocity estimate's drift), lost setpoints (failsafe), landing, taking off
    and the ground."""
    from bpe_mav.vehicle.response import ARDUCOPTER, PX4_SIH
    from bpe_mav.scenario import grid_scenario

    model = ARDUCOPTER if flavour == "ardupilot" else PX4_SIH
    sims = [Simulator(grid_scenario(36), SimConfig(flavour=flavour, start="paper", gcs_port=None, base_port=free_port_block(),
                                                  response=model)) for _ in range(2)]
    rng = np.random.default_rng(8)
    sims[1].physics.vectorise = False
    drift = rng.normal(scale=0.3, size=(36, 3)) * [1, 1, 0]
    for sim in sims:
        sim.physics.drift_start_s = np.inf  # the same drift on both: fixed, not a process
        sim.physics.drift[:] = drift
    codec = Codec(245, 190)
    dt = sims[0].dt
    for k in range(400):
        t = k * dt
        for sim in sims:
            sim.now_s = t
        if k % 5 == 0:  # setpoints for some vehicles (never for the last six: their failsafe fires)
            for i in rng.choice(30, size=12, replace=False).tolist():
                mask = (0x0DC7, 0x0DF8, 0x0C00)[i % 3]  # velocity only, position only, position + velocity + acceleration
                v = rng.normal(size=3) * 3
                msg = m.MAVLink_set_position_target_local_ned_message(0, i + 1, 1, 1, mask, v[0], v[1], v[2] + (3 if i < 4 else 0),
                                                                      v[0], v[1], v[2] + (3 if i < 4 else 0), 0, 0, 0, 0, 0)
                msg = codec.decode(codec.encode(msg))[0]
                for sim in sims:
                    sim.vehicles[i].handle(msg, t, 0)
        if k == 100:  # one lands, one is disarmed... on the ground, one takes off again
            for sim in sims:
                sim.vehicles[7]._land()
                sim.vehicles[8]._disarm("test")
        if k == 300:
            for sim in sims:
                sim.vehicles[7]._set_mode(sim.profile.modes[sim.profile.offboard])
        for sim in sims:
            sim.physics.step(dt, t)
    a, b = (sim.physics for sim in sims)
    assert np.allclose(a.pos, b.pos, rtol=0, atol=1e-9) and np.allclose(a.vel, b.vel, rtol=0, atol=1e-9)
    assert (a.frames == b.frames).all() and a.frames[:, 0].max() == 400
    assert [v.events for v in a.vehicles] == [v.events for v in b.vehicles]
    assert [(v.armed, v.custom_mode, v.airborne) for v in a.vehicles] == [(v.armed, v.custom_mode, v.airborne) for v in b.vehicles]
    assert sum(v.counters.failsafes for v in a.vehicles) >= 6
    moved = np.linalg.norm(a.pos - a.homes, axis=1)
    assert sum(1 for v in a.vehicles if not v.airborne) >= 2 and moved.max() > 5.0  # the cases happened
    for sim in sims:
        sim.close()


def test_a_late_frame_still_reads_its_input(configs):
    """Behind the wall clock (a busy machine), the simulator catches up frame by frame but
    still takes the setpoints that arrived at each; skipping them starved every vehicle
    into its failsafe at once (seen with 40 controller processes on two cores)."""
    sc = load_scenario(configs / "paper_2d_square.toml")
    base = free_port_block()
    peer = Peer(base)
    sim = Simulator(sc, SimConfig(start="paper", base_port=base, gcs_port=None))
    try:
        sim._publish(0.0)
        next(iter(peer.messages(2.0)))  # learn the vehicle's port
        peer.send(velocity_target(np.array([1.0, 0.0, 0.0]), 0, 1))
        time.sleep(0.2)
        sim._serve_until(time.monotonic() - 1.0, 0.02)  # the frame is already a second late
        assert sim.vehicles[0].counters.setpoints_applied == 1
    finally:
        sim.close()
        peer.close()


def test_a_large_fleet_streams_the_same_messages_framed_as_arrays(configs):
    """From 32 vehicles on the simulator frames the fleet's telemetry as arrays: on the wire
    every vehicle still sends valid MAVLink 2 with consecutive sequence numbers, its own
    sysid, its position and the PX4 stream rates."""
    from bpe_mav.scenario import grid_scenario

    from bpe_mav.sim.server import BULK_MIN_SENDERS

    n = 40
    assert n >= BULK_MIN_SENDERS
    sc = grid_scenario(n)
    base = free_port_block()
    watched = (0, 17, 39)
    peers = {i: Peer(base + i) for i in watched}
    sim = Simulator(sc, SimConfig(start="paper", base_port=base, gcs_port=None, speedup=2.0, duration_s=6.0))
    th = threading.Thread(target=sim.run, daemon=True)
    th.start()
    try:
        got = {i: list(p.messages(2.5)) for i, p in peers.items()}
    finally:
        sim.request_stop()
        th.join(5)
    truth = sc.to_enu(sc.initial_positions())
    origin = GeodeticOrigin(sc.site.origin_lat_deg, sc.site.origin_lon_deg, sc.site.origin_alt_m)
    for i, msgs in got.items():
        assert peers[i].codec.stats.malformed == 0 and {m_.get_srcSystem() for m_ in msgs} == {i + 1}
        seqs = [m_.get_seq() for m_ in msgs]
        assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:])), i
        kinds = collections.Counter(m_.get_type() for m_ in msgs)
        gpi = [m_ for m_ in msgs if m_.get_type() == "GLOBAL_POSITION_INT"]
        span_s = (gpi[-1].time_boot_ms - gpi[0].time_boot_ms) / 1000
        assert len(gpi) == pytest.approx(50 * span_s + 1, abs=2) and kinds["LOCAL_POSITION_NED"] == pytest.approx(len(gpi), abs=1)
        assert kinds["SYS_STATUS"] == pytest.approx(5 * span_s, abs=2) and kinds["HEARTBEAT"] >= 2
        enu = geodetic_to_enu(gpi[0].lat * 1e-7, gpi[0].lon * 1e-7, gpi[0].alt * 1e-3, origin)
        assert np.allclose(enu, truth[i], atol=0.02)
    for p in peers.values():
        p.close()


def test_repeated_events_of_a_frame_are_one_line_each():
    """200 vehicles losing their setpoints at once were 400 log lines; now one per event text."""
    from bpe_mav.sim.server import group_events, vehicle_list

    assert vehicle_list([5, 1, 2, 3, 7, 8, 8]) == "1-3, 5, 7-8"
    events = [(i, "mode AUTO.LOITER") for i in range(1, 201)] + [(i, "offboard setpoints lost: Hold") for i in range(1, 201)] + [(9, "landed")]
    assert group_events(events) == ["vehicles 1-200 (200): mode AUTO.LOITER", "vehicles 1-200 (200): offboard setpoints lost: Hold",
                                    "vehicle 9: landed"]


def test_the_lockstep_gate_waits_for_the_newest_position_delivered_and_leaves_out_who_misses():
    from bpe_mav.sim.clock import LockstepGate

    gate = LockstepGate(3)
    for i in range(3):
        gate.delivered(i, 1000)
    assert gate.waiting() == set()  # nobody takes part before answering once
    for i in range(3):
        gate.echoed(i, 1000, lockstep=True)
    assert gate.answered() == {0, 1, 2} and gate.waiting() == set()
    gate.new_frame()
    gate.delivered(0, 1020)
    gate.delivered(1, 1020)  # vehicle 3's position of this frame was lost: not waited for
    gate.echoed(0, 1000, lockstep=True)  # a stale echo answers nothing
    assert gate.waiting() == {0, 1}
    gate.echoed(0, 1040, lockstep=True)  # an echo of a position never delivered does not count
    assert gate.waiting() == {0, 1}
    gate.echoed(0, 1020, lockstep=True)
    assert gate.waiting() == {1}
    gate.leave_out({1})
    assert gate.timeouts == 1 and gate.participating == {0, 2}
    gate.new_frame()
    gate.delivered(0, 1040)
    gate.delivered(1, 1040)
    assert gate.waiting() == {0}  # vehicle 2 is not waited for until it answers again
    gate.echoed(1, 1040, lockstep=True)
    assert 1 in gate.participating and gate.waiting() == {0}
