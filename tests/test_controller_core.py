"""The controller core (controller/core.py) driven directly: real MAVLink bytes on in-memory
links, a clock the test sets, no process, no socket, no sleep. Each test takes milliseconds."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from bpe_mav.config import load_scenario
from bpe_mav.controller.core import Controller, ControllerConfig, LinkTimeout
from bpe_mav.controller.host import Hosted
from bpe_mav.mavlink.autopilot import ARDUPILOT_MODES, PX4_MODES, SIMULATOR_CUSTOM_VERSION
from bpe_mav.mavlink.codec import Codec, mavlink
from bpe_mav.mavlink.frames import GeodeticOrigin, enu_to_geodetic
from bpe_mav.mavlink.transport import MemoryNetwork
from bpe_mav.record.reader import read_messages
from bpe_mav.record.tlog import read_tlog

DATA = Path(__file__).parent / "data"

MISSION_START_US = 1_800_000_000_000_000
BOOT_AT_START_MS = 60_000  # each vehicle's boot time at mission time 0
ARMED, CUSTOM = 128, 1
SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, DO_SET_MODE, ARM_DISARM, NAV_TAKEOFF = 511, 512, 176, 400, 22


class Clock:
    def __init__(self) -> None:
        self.t = 500.0

    def __call__(self) -> float:
        return self.t


class Rig:
    """Vehicle 1's controller; the test plays its autopilot and its neighbours' controllers.
    ``firmware``: what the autopilot's AUTOPILOT_VERSION (sent with its first HEARTBEAT) says
    it is: the built-in simulator's mark, a real firmware's git hash, or None: no answer."""

    def __init__(self, configs, *, autopilot="px4", lockstep=True, clock_ahead_s=None, firmware=SIMULATOR_CUSTOM_VERSION,
                 **cfg) -> None:
        self.sc = load_scenario(configs / "paper_2d_square.toml")
        self.net, self.clock = MemoryNetwork(), Clock()
        self.addresses = [("swarm", j) for j in range(self.sc.n)]
        self.autopilot = self.net.link("autopilot of vehicle 1", peer=("controller", 0))
        self.peers = {j: self.net.link(f"controller {j + 1}", bind=self.addresses[j]) for j in range(1, self.sc.n)}
        config = ControllerConfig(vehicle=0, link="memory", mission_start_unix_us=MISSION_START_US, autopilot=autopilot,
                                  lockstep=lockstep, **cfg)
        self.ctl = Controller(self.sc, config, addresses=self.addresses, clock=self.clock)
        # what a host does with what the core gives back (controller/host.py), over in-memory links
        self.host = Hosted(self.ctl, self.net.link("memory", bind=("controller", 0)), self.net.link("swarm 1", bind=self.addresses[0]))
        self.codecs = [Codec(j + 1, 1) for j in range(self.sc.n)]
        self.rx = Codec(200, 0)
        s = self.sc.site
        self.origin = GeodeticOrigin(s.origin_lat_deg, s.origin_lon_deg, s.origin_alt_m)
        self.clock_ahead_s = clock_ahead_s or {}
        self.firmware = firmware

    # what the autopilot and the neighbours' controllers send
    def _from(self, j: int, *msgs) -> None:
        data = b"".join(self.codecs[j].encode(m) for m in msgs)
        if j == 0:
            self.autopilot.send(data)
        else:
            self.peers[j].send_to(data, self.addresses[0])

    def heartbeat(self, mode: int, armed: bool, autopilot: int = 12) -> None:
        self._from(0, mavlink.MAVLink_heartbeat_message(2, autopilot, CUSTOM | (ARMED if armed else 0), mode, 4, 3))
        if self.firmware is not None:
            self.version(self.firmware)
            self.firmware = None

    def version(self, flight_custom_version: bytes) -> None:
        self._from(0, mavlink.MAVLink_autopilot_version_message(0, 0, 0, 0, 0, list(flight_custom_version), [0] * 8, [0] * 8, 0, 0, 1))

    def position(self, j: int, t_s: float, enu, vel_enu=(0.0, 0.0, 0.0)) -> None:
        """Vehicle j's SYSTEM_TIME and GLOBAL_POSITION_INT at mission time t_s."""
        boot_ms = BOOT_AT_START_MS + round(t_s * 1000)
        unix_us = MISSION_START_US + round((t_s + self.clock_ahead_s.get(j, 0.0)) * 1e6)
        lat, lon, alt = (float(x[0]) for x in enu_to_geodetic(np.asarray(enu, float)[None], self.origin))
        e, n, u = vel_enu
        self._from(j, mavlink.MAVLink_system_time_message(unix_us, boot_ms),
                   mavlink.MAVLink_global_position_int_message(boot_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                                                               round(enu[2] * 1000), round(n * 100), round(e * 100), round(-u * 100), 0))

    def deliver(self) -> None:
        """What reached the controller, handed over as a host does; then a tick."""
        if self.host.link.inbox:
            self.host.on_vehicle()
        if self.host.swarm.inbox:
            self.host.on_swarm()
        self.host.tick()

    def sent(self) -> list:
        return [m for data, _ in self.autopilot.recv() for m in self.rx.decode(data)]

    def desired_enu(self, t_s: float) -> np.ndarray:
        return self.sc.to_enu(self.sc.motion().positions(t_s))


def _commands(msgs) -> list[int]:
    return [m.command for m in msgs if m.get_type() == "COMMAND_LONG"]


def _setpoints(msgs) -> list:
    return [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


def _flying_px4(configs, **kw) -> Rig:
    """A PX4 vehicle already flying OFFBOARD at its initial position: the controller takes it over."""
    rig = Rig(configs, **kw)
    rig.heartbeat(PX4_MODES["OFFBOARD"], armed=True)
    rig.position(0, -1.0, rig.desired_enu(0.0)[0])
    rig.deliver()  # the streams flow ...
    rig.host.tick()  # ... and it is flying offboard: taken over as it is
    assert rig.ctl.phase == "fly"
    rig.sent()
    return rig


def test_a_lockstep_step_answers_once_every_neighbour_of_its_instant_is_in(configs):
    rig = _flying_px4(configs)
    assert rig.ctl.neighbours == (1,)  # the paper's square flies a path graph: vehicle 1 hears 2
    p = rig.desired_enu(0.0)
    rig.position(0, 0.0, p[0])
    rig.deliver()
    assert _setpoints(rig.sent()) == []  # the first step waits for every neighbour
    rig.position(2, 0.0, p[2])  # not a neighbour: not waited for
    rig.deliver()
    assert _setpoints(rig.sent()) == []
    rig.position(1, 0.0, p[1])
    rig.deliver()
    (sp,) = _setpoints(rig.sent())
    assert sp.time_boot_ms == BOOT_AT_START_MS  # echoes the position it answers (the simulator's lockstep)
    # at the desired formation the bearings agree and the command is the desired velocity
    dt = 1.0 / rig.sc.control.rate_hz
    want = (rig.desired_enu(dt)[0] - p[0]) / dt
    assert np.hypot(sp.vy - want[0], sp.vx - want[1]) < 0.02 and abs(sp.vz) < 1e-6
    assert np.hypot(*want[:2]) > 0.3

    # a neighbour that does not come: the step goes on after lockstep_wait_s, counted
    rig.position(0, dt, rig.desired_enu(dt)[0])
    rig.deliver()
    assert _setpoints(rig.sent()) == []
    rig.clock.t += rig.ctl.cfg.lockstep_wait_s - 0.01
    rig.deliver()
    assert _setpoints(rig.sent()) == [] and rig.ctl.wait_timeouts == 0
    rig.clock.t += 0.02
    rig.deliver()
    assert [s.time_boot_ms for s in _setpoints(rig.sent())] == [BOOT_AT_START_MS + 20] and rig.ctl.wait_timeouts == 1

    # its position of that instant never came (lost): a newer one does not stand for it, and
    # it is not waited for again until it keeps pace (over a lossy link every wait for it
    # would end in a timeout at its next loss)
    rig.position(1, 2 * dt, rig.desired_enu(2 * dt)[1])
    rig.deliver()
    rig.position(0, 2 * dt, rig.desired_enu(2 * dt)[0])
    rig.deliver()
    assert [s.time_boot_ms for s in _setpoints(rig.sent())] == [BOOT_AT_START_MS + 40]
    rig.position(0, 3 * dt, rig.desired_enu(3 * dt)[0])  # and its next one is lost too
    rig.deliver()
    assert [s.time_boot_ms for s in _setpoints(rig.sent())] == [BOOT_AT_START_MS + 60] and rig.ctl.wait_timeouts == 1


def test_a_host_that_knows_nothing_more_can_come_ends_the_wait_with_the_same_step(configs):
    """end_wait (the in-process swarm in lockstep, once every datagram is handled): the step
    its deadline would have given, with no wall time passing; without a step, nothing."""
    rig = _flying_px4(configs)
    p, dt = rig.desired_enu(0.0), 1.0 / rig.sc.control.rate_hz
    rig.host.end_wait()
    assert _setpoints(rig.sent()) == []  # nothing pending: nothing to end
    rig.position(0, 0.0, p[0])
    rig.position(1, 0.0, p[1])
    rig.deliver()
    assert [s.time_boot_ms for s in _setpoints(rig.sent())] == [BOOT_AT_START_MS]
    rig.position(0, dt, rig.desired_enu(dt)[0])  # neighbour 2's position of this instant does not come
    rig.deliver()
    assert _setpoints(rig.sent()) == [] and rig.ctl.pending is not None
    rig.host.end_wait()
    (sp,) = _setpoints(rig.sent())
    assert sp.time_boot_ms == BOOT_AT_START_MS + 20 and rig.ctl.wait_timeouts == 1 and rig.ctl.pending is None
    # the same step as after the deadline: the neighbour's position of the previous instant, stamped
    twin = _flying_px4(configs)
    twin.position(0, 0.0, p[0])
    twin.position(1, 0.0, p[1])
    twin.deliver()
    twin.sent()
    twin.position(0, dt, twin.desired_enu(dt)[0])
    twin.deliver()
    twin.clock.t += twin.ctl.cfg.lockstep_wait_s + 0.01
    twin.deliver()
    (late,) = _setpoints(twin.sent())
    assert (late.vx, late.vy, late.vz) == (sp.vx, sp.vy, sp.vz)


def test_an_own_position_overtaken_on_the_link_is_not_acted_on_and_is_counted(configs):
    """A GLOBAL_POSITION_INT older than one already had (reordered by the link) would send a
    command for a state the vehicle has left: it is dropped, counted, and the newer fix kept."""
    rig = _flying_px4(configs)
    dt = 1.0 / rig.sc.control.rate_hz
    for t in (0.0, 2 * dt):
        p = rig.desired_enu(t)
        rig.position(0, t, p[0])
        rig.position(1, t, p[1])
        rig.deliver()
    assert [sp.time_boot_ms for sp in _setpoints(rig.sent())] == [BOOT_AT_START_MS, BOOT_AT_START_MS + 40]
    rig.position(0, dt, rig.desired_enu(dt)[0])  # the one between, overtaken
    rig.deliver()
    assert _setpoints(rig.sent()) == []
    assert rig.ctl.stats()["reordered_positions"] == 1 and rig.ctl.own_fix.time_boot_ms == BOOT_AT_START_MS + 40
    p = rig.desired_enu(3 * dt)
    rig.position(0, 3 * dt, p[0])
    rig.position(1, 3 * dt, p[1])
    rig.deliver()
    assert [sp.time_boot_ms for sp in _setpoints(rig.sent())] == [BOOT_AT_START_MS + 60]


@pytest.mark.parametrize("mode,armed", [("POSCTL", True), ("OFFBOARD", False)], ids=["pilot-takes-over", "disarmed"])
def test_a_vehicle_taken_out_of_offboard_or_disarmed_by_someone_else_gets_no_more_commands(configs, mode, armed):
    """A pilot or ground station switching the vehicle to another mode (or disarming it) has
    it: the controller goes passive and sends nothing more however many positions come,
    not even the takeover's mode or arm commands."""
    rig = _flying_px4(configs)
    dt = 1.0 / rig.sc.control.rate_hz
    p = rig.desired_enu(0.0)
    rig.position(0, 0.0, p[0])
    rig.position(1, 0.0, p[1])
    rig.deliver()
    assert len(_setpoints(rig.sent())) == 1
    rig.heartbeat(PX4_MODES[mode], armed=armed)
    rig.deliver()
    assert rig.ctl.phase == "passive"
    for k in range(1, 40):
        p = rig.desired_enu(k * dt)
        rig.position(0, k * dt, p[0])
        rig.position(1, k * dt, p[1])
        rig.heartbeat(PX4_MODES[mode], armed=armed)
        rig.clock.t += dt
        rig.deliver()
    sent = rig.sent()
    assert _setpoints(sent) == [] and _commands(sent) == []
    assert rig.ctl.phase == "passive"


def test_a_neighbours_older_or_repeated_position_is_not_taken_but_a_reboot_is(configs):
    """Over a link that reorders or repeats, a neighbour's bearing is made from the newest of
    its positions; its time_boot_ms going back more than 2 s is a rebooted vehicle, taken."""
    rig = _flying_px4(configs)
    dt = 1.0 / rig.sc.control.rate_hz
    latest = rig.ctl.table.latest
    for t in (2 * dt, dt, 2 * dt):  # the newest, one overtaken by it, the newest again
        rig.position(1, t, rig.desired_enu(t)[1])
        rig.deliver()
        assert latest[1].time_boot_ms == BOOT_AT_START_MS + 40 and rig.ctl.stats()["neighbour_fixes"] == 1
    rig.position(1, -59.0, rig.desired_enu(0.0)[1])  # booted again: 1 s since its boot
    rig.deliver()
    assert latest[1].time_boot_ms == 1000 and rig.ctl.stats()["neighbour_fixes"] == 2


def test_a_relayed_position_from_the_wrong_controller_is_dropped_and_counted(configs):
    rig = _flying_px4(configs)
    p = rig.desired_enu(0.0)
    data = rig.codecs[1].encode(mavlink.MAVLink_system_time_message(MISSION_START_US, BOOT_AT_START_MS))
    rig.peers[3].send_to(data, rig.addresses[0])  # system 2's message from vehicle 4's controller
    gpi = mavlink.MAVLink_global_position_int_message(BOOT_AT_START_MS, 0, 0, 0, 0, 0, 0, 0, 0)
    rig.peers[3].send_to(rig.codecs[1].encode(gpi), rig.addresses[0])
    rig.deliver()
    assert rig.ctl.spoofed == 2 and 1 not in rig.ctl.table.latest
    rig.position(1, 0.0, p[1])  # vehicle 2's own, from its controller: taken
    rig.deliver()
    assert rig.ctl.spoofed == 2 and rig.ctl.table.latest[1].time_boot_ms == BOOT_AT_START_MS
    assert rig.ctl.stats()["spoofed"] == 2


def test_a_second_source_speaking_as_our_vehicle_is_dropped_until_ours_falls_silent(configs):
    """Another simulator on our port, with our sysid (a stranger on the link): its messages are
    dropped and counted while our vehicle speaks, so neither our clock nor our position nor
    where we answer changes; once our vehicle has been silent for the link-lost time (3 s),
    the new source is taken (a restarted simulator, a rebooted vehicle on another port)."""
    rig = _flying_px4(configs)
    stranger = rig.net.link("stranger", peer=("controller", 0))
    impostor = Codec(1, 1)
    far_future = MISSION_START_US + 9_062_993_740 * 1_000_000  # a clock as wrong as the one seen on real PX4 SIH
    p = rig.desired_enu(0.0)

    def stranger_speaks(boot_ms):
        stranger.send(b"".join(impostor.encode(m) for m in (
            mavlink.MAVLink_heartbeat_message(2, 12, CUSTOM | ARMED, PX4_MODES["OFFBOARD"], 4, 3),
            mavlink.MAVLink_system_time_message(far_future, boot_ms),
            mavlink.MAVLink_global_position_int_message(boot_ms, 0, 0, 0, 0, 0, 0, 0, 0))))

    own_address, own_time = rig.ctl.vehicle_address, rig.ctl.own_time_s
    offset = rig.ctl.clock.offset_us(1)
    stranger_speaks(5)
    rig.deliver()
    assert rig.ctl.strangers == 1 and rig.ctl.vehicle_address == own_address
    assert rig.ctl.clock.offset_us(1) == offset and rig.ctl.own_time_s == own_time
    rig.clock.t += 1.0
    rig.position(0, 1.0, p[0])  # our vehicle goes on
    rig.deliver()
    assert rig.ctl.own_time_s == pytest.approx(1.0) and rig.ctl.stats()["strangers"] == 1
    rig.clock.t += 3.5  # our vehicle silent longer than the link-lost time
    stranger_speaks(6)
    rig.deliver()
    assert rig.ctl.vehicle_address != own_address and rig.ctl.strangers == 1  # taken: the new source is our vehicle now


def test_a_neighbours_position_that_cannot_be_true_is_dropped_and_counted(configs):
    """A neighbour's position timed a minute or more off our clock (its SYSTEM_TIME a
    stranger's), or reached faster than 1 km/s, is dropped and counted, never used; its next
    true one is taken again."""
    rig = _flying_px4(configs)
    p = rig.desired_enu(0.0)
    rig.position(1, 0.0, p[1])
    rig.deliver()
    assert rig.ctl.table.fixes_in == 1
    rig.clock_ahead_s[1] = 9_062_993_740.0  # its clock, as a stranger's SYSTEM_TIME set it
    rig.position(1, 0.02, p[1])
    rig.deliver()
    assert rig.ctl.implausible == 1 and rig.ctl.table.fixes_in == 1
    rig.clock_ahead_s[1] = 0.0
    rig.position(1, 0.04, p[1] + np.array([100.0, 0.0, 0.0]))  # 100 m in 40 ms
    rig.deliver()
    assert rig.ctl.implausible == 2 and rig.ctl.table.fixes_in == 1
    rig.position(1, 0.06, p[1])  # true again: taken
    rig.deliver()
    assert rig.ctl.table.fixes_in == 2 and rig.ctl.stats()["implausible"] == 2


def test_ardupilot_is_taken_up_and_sent_nothing_while_its_takeoff_runs(configs):
    rig = Rig(configs, autopilot="ardupilot", lockstep=False)
    alt = rig.sc.site.altitude_m
    home = rig.desired_enu(0.0)[0] * [1, 1, 0]
    rig.heartbeat(ARDUPILOT_MODES["STABILIZE"], armed=False, autopilot=3)
    rig.deliver()
    asked = rig.sent()
    assert sorted(m.param1 for m in asked if m.get_type() == "COMMAND_LONG" and m.command == SET_MESSAGE_INTERVAL) == [2, 32, 33]
    t, dt = -30.0, 0.02
    mode, armed, z, log = ARDUPILOT_MODES["STABILIZE"], False, 0.0, []
    for _ in range(int(25.0 / dt)):  # 25 s of the vehicle's time, the autopilot played by the test
        rig.heartbeat(mode, armed, autopilot=3)
        climbing = any(c == NAV_TAKEOFF for _, c in log) and z < alt
        z = min(alt, z + 1.5 * dt) if climbing else z
        rig.position(0, t, home + [0, 0, z], (0, 0, 1.5 if climbing else 0.0))
        rig.clock.t += dt
        rig.deliver()
        for m in rig.sent():
            if m.get_type() == "COMMAND_LONG":
                log.append((t, m.command))
                if m.command == DO_SET_MODE and int(m.param2) == ARDUPILOT_MODES["GUIDED"]:
                    mode = ARDUPILOT_MODES["GUIDED"]
                elif m.command == ARM_DISARM and m.param1 == 1:
                    armed = True
                elif m.command == NAV_TAKEOFF:
                    assert m.param7 == pytest.approx(alt)
            elif m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                log.append((t, "setpoint"))
        t += dt
    commands = [c for _, c in log if c not in (SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, "setpoint")]
    assert commands == [DO_SET_MODE, ARM_DISARM, NAV_TAKEOFF]  # GUIDED, arm, take off, each once
    t_takeoff = next(t for t, c in log if c == NAV_TAKEOFF)
    t_first = next(t for t, c in log if c == "setpoint" and t > t_takeoff)
    t_up = t_takeoff + alt / 1.5
    # no target while it climbs (one would cancel the takeoff), the first a second after it settled
    assert t_up + 1.0 <= t_first <= t_up + 1.1
    assert rig.ctl.phase == "fly"


def test_no_heartbeat_within_the_connect_timeout_is_one_typed_error(configs):
    rig = Rig(configs, connect_timeout_s=5.0)
    rig.deliver()
    rig.clock.t += 5.01
    with pytest.raises(LinkTimeout, match="no HEARTBEAT from system 1 on memory within 5 s"):
        rig.deliver()


def test_a_neighbour_clock_0_7_s_ahead_is_measured_reported_and_its_positions_re_timed(configs):
    rig = _flying_px4(configs, lockstep=False, clock_ahead_s={1: 0.7})
    dt = 0.02
    for k in range(60):
        t = k * dt
        p = rig.desired_enu(t)
        for j in (1, 3, 0):  # the neighbours' relays come just before our own position
            rig.position(j, t, p[j])
        rig.deliver()
        rig.clock.t += dt
    assert rig.ctl.table.clock_offset_s[1] == pytest.approx(0.7, abs=0.01)
    assert rig.ctl.table.clock_offset_s.get(3, 0.0) == 0.0
    assert 1 in rig.ctl.clocks.reported and not rig.ctl.stale_reported  # reported, never dropped as stale
    sps = _setpoints(rig.sent())
    assert len(sps) >= 55
    last = sps[-1]
    t = (last.time_boot_ms - BOOT_AT_START_MS) / 1000
    want = (rig.desired_enu(t + dt)[0] - rig.desired_enu(t)[0]) / dt
    assert np.hypot(last.vy - want[0], last.vx - want[1]) < 0.02  # its bearing paired with the right p*_ij


def _recorded_heartbeat(name: str) -> bytes:
    """Vehicle 1's first HEARTBEAT in a recording of real SITL firmware (tests/data), the autopilot's own bytes."""
    for _, msg in read_tlog(DATA / name):
        if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1 and msg.get_srcComponent() == 1:
            return bytes(msg.get_msgbuf())
    raise AssertionError(f"no HEARTBEAT of vehicle 1 in {name}")


@pytest.mark.parametrize("recording,autopilot,model", [("px4-sih.tlog.gz", "px4", "px4-sih"),
                                                       ("ardupilot-airborne.tlog.gz", "ardupilot", "arducopter")])
@pytest.mark.parametrize("answer", ["none", "refused", "git-hash"])
def test_on_real_firmware_the_controller_flies_its_autopilots_identified_response_by_itself(configs, recording, autopilot,
                                                                                           model, answer):
    """Drop-in: no --response, the scenario saying ideal, and the autopilot's HEARTBEAT the real
    firmware's bytes. Whether the firmware says nothing to AUTOPILOT_VERSION (as in the
    recordings), refuses it, or answers with its git hash, the controller flies the response
    identified on that autopilot with position targets, and takes nothing up before it knows."""
    rig = Rig(configs, autopilot=None, lockstep=False, firmware=None)
    assert rig.sc.vehicle.response == "ideal"
    heartbeat = _recorded_heartbeat(recording)
    asked = []
    for k in range(12):
        rig.autopilot.send(heartbeat)
        rig.position(0, -30.0 + k, rig.desired_enu(0.0)[0] * [1, 1, 0])
        rig.deliver()
        sent = rig.sent()
        asked += [m for m in sent if m.get_type() == "COMMAND_LONG" and m.command == REQUEST_MESSAGE]
        if asked and answer == "refused":
            rig._from(0, mavlink.MAVLink_command_ack_message(REQUEST_MESSAGE, 3))  # MAV_RESULT_UNSUPPORTED
        elif asked and answer == "git-hash":
            rig.version(bytes.fromhex("02e73e3b5f1c9a40"))  # where PX4 and ArduPilot put their git hash
        if rig.ctl.formation.response is None:
            assert [c for c in _commands(sent) if c not in (SET_MESSAGE_INTERVAL, REQUEST_MESSAGE)] == [] and not _setpoints(sent)
        rig.clock.t += 1.0
    assert asked[0].param1 == 148  # MAV_CMD_REQUEST_MESSAGE(AUTOPILOT_VERSION)
    assert len(asked) == {"none": 10, "refused": 1, "git-hash": 1}[answer]
    assert rig.ctl.profile.name == autopilot and rig.ctl.firmware == "real firmware"
    assert rig.ctl.formation.response.name == model and rig.ctl.formation.command_path == "position"


def test_on_the_built_in_simulator_the_controller_flies_the_scenarios_response(configs, tmp_path):
    """The other way, through the real simulator in lockstep: its AUTOPILOT_VERSION says what it
    is, so with no --response the controllers fly the scenario's [vehicle] response: ideal in
    the paper's square (the flight equal to the offline law within 2e-3 m), px4-sih where the
    scenario says "autopilot", as the simulator does (within 25% of the offline prediction for it)."""
    import bpe_mav

    sc = bpe_mav.load("paper_2d_square")
    for response, want in (("ideal", "ideal"), ("autopilot", "px4-sih")):
        s = dataclasses.replace(sc, vehicle=dataclasses.replace(sc.vehicle, response=response))
        flown = bpe_mav.fly(s, duration_s=2, out=tmp_path / response)
        events = [e.data["text"] for e in read_messages(tmp_path / response / "controller_3.mcap", ["/controller/events"])]
        assert f"the built-in simulator: flying the {want} response (the scenario's [vehicle] response)" in events
        predicted = bpe_mav.simulate(s, duration_s=2).delta_norm[-1]
        assert abs(flown.summary.delta_norm[-1] - predicted) < (2e-3 if want == "ideal" else 0.25 * predicted)


def test_in_real_time_a_step_waits_up_to_5_ms_for_a_neighbour_in_pace_then_goes_on(configs, tmp_path):
    """Real time, the clock the test's: vehicle 2's position of our instant coming 3 ms after
    our own is waited for (the command goes when it comes, its bearing of the same instant);
    one coming 8 ms after is not: the command goes at 5 ms, with vehicle 2's position of the
    frame before (a bearing 20 ms old). So both ends of an edge use one instant whenever the
    neighbour is on time, whatever the machine is doing between."""
    from bpe_mav.controller.host import open_recording

    rig = _flying_px4(configs, lockstep=False)
    rig.ctl.recording = True
    rig.host.recorder = open_recording(tmp_path / "c.mcap", rig.sc, rig.ctl.cfg)
    dt = 1.0 / rig.sc.control.rate_hz
    log = []
    for k in range(40):
        t = k * dt
        p = rig.desired_enu(t)
        rig.position(0, t, p[0])
        rig.deliver()
        waited = len(_setpoints(rig.sent())) == 0
        late = 0.008 if k in (20, 30) else 0.003
        rig.clock.t += 0.005 if late > 0.005 else late
        rig.deliver()  # the wait ends here for the late one
        sent_before = len(_setpoints(rig.sent()))
        rig.clock.t += late - 0.005 if late > 0.005 else 0.0
        rig.position(1, t, p[1])
        rig.deliver()
        sent_after = len(_setpoints(rig.sent()))
        log.append((k, waited, sent_before, sent_after))
        rig.clock.t += dt - late
    rig.host.recorder.close()
    ages = {round(r.data["t_s"] / dt): max((b["age_s"] for b in r.data["bearings"]), default=None)
            for r in read_messages(tmp_path / "c.mcap", ["/controller/step"])}
    for k, waited, before, after in log[1:]:
        if k in (20, 30):
            assert (waited, before, after) == (True, 1, 0), k  # went at the end of the wait, without it
            assert ages[k] == pytest.approx(dt), k  # its position of the frame before
        else:
            assert (waited, before, after) == (True, 0, 1), k  # went when it came
            assert ages[k] == 0.0, k
