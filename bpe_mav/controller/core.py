"""One vehicle's controller, without I/O: bring-up, neighbour relay and the control step.

The controller is given datagrams and a clock and gives back datagrams and records: it
never touches a socket, a file or the wall clock of its own. A host (controller/host.py)
hands each controller what its links delivered (``on_vehicle``, ``on_swarm``), calls
``tick`` and sleeps as ``wake_plan`` says; after each call it sends what the controller
put in ``outbox`` (to its vehicle, or to a neighbour's controller) and writes what it put
in ``records`` and ``mavlink_records`` to the recording. So the same controller flies
one vehicle per process, many in one process, or a whole swarm over in-memory links.

It speaks as the onboard computer (compid 191) of the vehicle's system with its own 1 Hz
HEARTBEAT, and

1. waits for the autopilot's HEARTBEAT (bounded), detects PX4 or ArduPilot;
2. asks for GLOBAL_POSITION_INT at the control rate and SYSTEM_TIME at 1 Hz
   (ArduPilot sends nothing until asked), and for AUTOPILOT_VERSION, which tells the
   built-in simulator from real firmware: unless told otherwise (``response``), the
   controller flies the scenario's [vehicle] response against the simulator and the
   identified response of the autopilot (vehicle/response.py) against real firmware;
3. unless the vehicle already flies in GUIDED / OFFBOARD, takes it up: ArduPilot:
   GUIDED, arm (retried until the position estimate is ready), NAV_TAKEOFF; PX4:
   setpoints first, then OFFBOARD, arm, climb;
4. on every own GLOBAL_POSITION_INT: relays it (and SYSTEM_TIME) to the controllers of
   its neighbours, makes bearings from the latest neighbour positions and hands them to
   the formation step (controller/formation_step.py: the law, eq. ui, and the command
   path), and sends one SET_POSITION_TARGET_LOCAL_NED whose time_boot_ms echoes the
   position it answers (the simulator's lockstep);
5. once a second, just before a command, sends TIMESYNC with ts1 = the boot time of the
   position that command answers; the autopilot's reply carries in tc1 its boot time
   when the message arrived, so tc1 - ts1 is the lag from a position to the moment its
   command takes effect (both PX4 and ArduPilot answer in boot-time nanoseconds). The
   desired velocity (feedforward) is taken at that moment, not at the position's time:
   over a laggy link a stale feedforward is a standing disturbance that the slow
   bearing feedback cannot remove.

A pilot who takes the vehicle out of GUIDED / OFFBOARD ends the commanding: the
controller keeps listening and recording but sends no more setpoints.
"""

from __future__ import annotations

import logging
import math
import statistics
import time
from collections.abc import Callable, Iterable, Mapping
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bpe_mav.controller.bringup import BringUp, BringUpError, Phase, VehicleState
from bpe_mav.controller.cadence import Cadence
from bpe_mav.controller.clocks import ClockOffsets
from bpe_mav.controller.formation_step import FormationStep, Target
from bpe_mav.controller.law import LawInput, LawStep, step_laws
from bpe_mav.controller.neighbours import REBOOT_STEP_MS, NeighbourTable
from bpe_mav.controller.pacing import PaceRecord
from bpe_mav.controller.relay import RelayPolicy
from bpe_mav.controller.separation import SeparationMonitor
from bpe_mav.controller.sleep import SleepPlan
from bpe_mav.errors import BpeMavError
from bpe_mav.vehicle import response as plant
from bpe_mav.scenario import Scenario
from bpe_mav.mavlink.autopilot import PROFILES, AutopilotProfile, is_simulator, profile_for
from bpe_mav.mavlink.clock import MissionClock
from bpe_mav.mavlink.codec import MAV_COMP_ID_AUTOPILOT1, MAV_COMP_ID_ONBOARD_COMPUTER, Codec, mavlink, signing_timestamp
from bpe_mav.mavlink.frames import EnuFrame, GeodeticOrigin
from bpe_mav.mavlink.position import SharedPosition
from bpe_mav.mavlink.transport import Address, resolve_hosts
from bpe_mav.mavlink.translate import PositionFix, command_long, position_fix
from bpe_mav.record.schemas import STEP

log = logging.getLogger("bpe_mav.controller")

MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE = 511, 512
GLOBAL_POSITION_INT_ID, LOCAL_POSITION_NED_ID, SYSTEM_TIME_ID, AUTOPILOT_VERSION_ID = 33, 32, 2, 148
# AUTOPILOT_VERSION requests (one a second) left unanswered before the autopilot is taken as
# real firmware: PX4 and ArduPilot answer the first (as MAVSDK expects), the simulator always does
VERSION_TRIES = 10
SIMULATOR, FIRMWARE = "the built-in simulator", "real firmware"
# Real time: the longest wait for a neighbour's position of our instant (its controller
# relays it as soon as it has it): 5 ms, at most a quarter of a control step.
REALTIME_WAIT_S, REALTIME_WAIT_SHARE = 0.005, 0.25
LEAD_SAMPLES = 5  # command lags kept; the median is used
# A neighbour's position timed further than this from our own clock, or reached faster than
# this, cannot be true (SITL instances started one after another disagree by 0.7 s; a
# stranger with its sysid, 9e9 s): dropped and counted, never used or learnt from.
MAX_CLOCK_OFFSET_S = 60.0
MAX_SPEED_M_S = 1000.0
MAX_LEAD_S = 2.0  # a longer lag is a stale reply, not a link


class LinkTimeout(BpeMavError, TimeoutError):
    """The vehicle did not answer in time."""


def resolve_response_name(given: str | None, scenario: str, firmware: str | None) -> str:
    """The response model a controller flies: the one given (``--response``); else, against
    the built-in simulator, the scenario's [vehicle] response (what the simulator flies);
    else, against real firmware, "autopilot": the identified response of the autopilot
    detected, whatever the scenario says (no real autopilot follows the paper's p' = v)."""
    if given is not None:
        return given
    return scenario if firmware == SIMULATOR else "autopilot"


@dataclass(frozen=True, slots=True)
class StepPlan:
    """A control step made up to the law: own position ``p_i`` (scenario frame) at mission
    time ``t`` from ``fix``, its bearings, the neighbours left out (``stale``) and what the
    law is given (controller/law.py)."""

    t: float
    p_i: np.ndarray
    fix: PositionFix
    bearings: list
    stale: list[int]
    law_input: LawInput


def complete_steps(controllers: Iterable["Controller"]) -> None:
    """Finish every step that awaits its law among ``controllers``, with the law evaluated
    for all of them at once (controller/law.py: step_laws): a host calls it once it has
    handed its controllers what arrived; a controller alone is a batch of one."""
    due = [c for c in controllers if c.awaiting is not None]
    if due:
        laws = step_laws([c.formation.law for c in due], [c.awaiting[2].law_input for c in due])  # type: ignore[index]
        for c, law in zip(due, laws):
            c.complete_step(law)


@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerConfig:
    """One controller's settings.

    vehicle: 0-based agent index (sysid = vehicle + 1). link: connection string.
    autopilot: "px4", "ardupilot" or None (detect from HEARTBEAT).
    mission_start_unix_us: Unix time of mission t = 0, the same on every vehicle.
    lockstep: wait (bounded) for the neighbours' positions of the same instant.
    swarm_hosts: host of each agent's controller; swarm_base_port: agent j listens for
    neighbour positions on swarm_base_port + j.
    """

    vehicle: int
    link: str
    mission_start_unix_us: int
    autopilot: str | None = None
    lockstep: bool = False
    swarm_hosts: tuple[str, ...] = ()
    swarm_base_port: int = 15540
    connect_timeout_s: float = 30.0
    link_lost_s: float = 3.0
    neighbour_timeout_s: float = 0.5
    lockstep_wait_s: float = 0.25  # this VM stalls processes for up to ~100 ms under load
    arm_timeout_s: float = 120.0
    takeoff: bool = True
    signing_key: bytes | None = None
    telemetry_rate_hz: float | None = None  # position streams asked for (default: the control rate)
    record_flush_s: float = 1.0  # the recording's chunk interval (bpe_mav/live.py: FLUSH_S)
    stamp_bearings: bool = True  # p*_ij at each bearing's measurement time; False: at the command's time (naive)
    response: str | None = None  # the vehicle's response model (default: see resolve_response_name)
    command: str | None = None  # "position" or "velocity" (default: the scenario's [vehicle] command)
    lead_s: float | None = None  # command lead (default: the scenario's, else the response's phase lag)
    # the model files among response and the scenario's [vehicle] response, read by the host
    # (bpe_mav/config.py: response_files): the core reads no file
    response_files: Mapping[str, plant.ResponseModel] = field(default_factory=dict)


def check_vehicle(scenario: Scenario, config: ControllerConfig) -> None:
    """BpeMavError naming the flag when the configuration does not fit the scenario."""
    if not 0 <= config.vehicle < scenario.n:
        raise BpeMavError(f"--vehicle {config.vehicle + 1}: the scenario has vehicles 1..{scenario.n}")
    if config.swarm_hosts and len(config.swarm_hosts) != scenario.n:
        raise BpeMavError(f"--swarm-hosts: {len(config.swarm_hosts)} hosts for {scenario.n} vehicles (give one per vehicle, in order)")


def swarm_addresses(scenario: Scenario, config: ControllerConfig) -> list[Address]:
    """Where each vehicle's controller listens for, and sends, relayed positions."""
    ips = resolve_hosts("--swarm-hosts", config.swarm_hosts or ("127.0.0.1",) * scenario.n)
    return [(ips[j], config.swarm_base_port + j) for j in range(scenario.n)]


class Controller:
    """One vehicle's controller. ``clock`` gives monotonic seconds (time.monotonic, or a
    test's), ``wall_ns`` Unix nanoseconds (records' times before the vehicle's are known,
    signing); ``addresses``: where each controller sends from (the spoof filter);
    ``stream``: the vehicle's link is a byte stream (TCP, serial), frames may split;
    ``recording``: fill ``records`` and ``mavlink_records`` for the host to write."""

    def __init__(self, scenario: Scenario, config: ControllerConfig, *, addresses: list[Address] | None = None,
                 recording: bool = False, stream: bool = False, clock: Callable[[], float] = time.monotonic,
                 wall_ns: Callable[[], int] = time.time_ns) -> None:
        check_vehicle(scenario, config)
        self.scenario = scenario
        self.cfg = config
        self.index = config.vehicle
        self.sysid = config.vehicle + 1
        self.dt = 1.0 / scenario.control.rate_hz
        self.frame = EnuFrame(GeodeticOrigin(scenario.site.origin_lat_deg, scenario.site.origin_lon_deg, scenario.site.origin_alt_m))
        self.graph = scenario.graph()
        self.neighbours = self.graph.neighbours(self.index)
        self.clock = MissionClock(config.mission_start_unix_us)
        self.table = NeighbourTable(self.neighbours, self.clock)
        self.positions: dict[int, np.ndarray] = {}  # neighbour index -> scenario coordinates
        self.previous_positions: dict[int, np.ndarray] = {}  # ... of the fix before (table.previous)
        self.fused = {j: SharedPosition() for j in range(scenario.n)}
        key = config.signing_key
        self.codec = Codec(self.sysid, MAV_COMP_ID_ONBOARD_COMPUTER, signing_key=key)
        self.swarm_codec = Codec(self.sysid, MAV_COMP_ID_ONBOARD_COMPUTER, signing_key=key)
        self.clock_s, self.wall_ns, self.stream = clock, wall_ns, stream
        if key is not None:
            self.codec.set_signing_timestamp(signing_timestamp(wall_ns() / 1e9))
        # what the host is to do after each call: send (None: to the vehicle, else to that
        # neighbour's controller), answer the vehicle where it now speaks from, record
        self.outbox: list[tuple[Address | None, bytes]] = []
        self.answer_to: Address | None = None
        self.vehicle_address: Address | None = None
        self.vehicle_heard = -math.inf  # when our vehicle last spoke from vehicle_address
        self.strangers = 0  # datagrams as our vehicle from another address while it spoke: dropped
        self.implausible = 0  # neighbours' positions that cannot be true (their time or their speed): dropped
        self.stranger_reported = False
        self.implausible_reported: set[int] = set()
        self.recording = recording
        self.records: list[tuple[str, int, Any]] = []  # (topic, log time ns, payload: bytes or a dict for JSON)
        self.mavlink_records: list[tuple[str, int, bytes]] = []  # (direction, log time ns, datagram)
        self.safety = scenario.safety
        # with the separation monitor on, every controller hears every vehicle (n^2 relays)
        heard = range(scenario.n) if self.safety.min_separation_m > 0 else self.neighbours
        self.swarm_addresses = addresses if addresses is not None else swarm_addresses(scenario, config)
        self.peers = [self.swarm_addresses[j] for j in heard if j != self.index]
        self.spoofed = 0  # swarm messages from the wrong address or for a system that is not a neighbour
        self.spoof_reported = False
        self.others: dict[int, tuple[float, np.ndarray]] = {}  # non-neighbour -> (mission time, position), for the monitor
        self.separation = SeparationMonitor(scenario.safety.min_separation_m, config.neighbour_timeout_s)
        self.profile: AutopilotProfile | None = PROFILES[config.autopilot] if config.autopilot else None
        # the law and the command path (controller/formation_step.py), configured once the response is known
        self.formation = FormationStep(scenario, self.index, command=config.command or scenario.vehicle.command,
                                       stamp_bearings=config.stamp_bearings, report=self.event)
        self.firmware: str | None = None  # SIMULATOR or FIRMWARE, from AUTOPILOT_VERSION
        self.version_requests = 0
        self.own_fix_wall = 0.0  # wall time our latest position arrived
        self.clocks = ClockOffsets(self.neighbours)
        self.table.clock_offset_s = self.clocks.offset_s  # the table re-times by them
        # vehicle state from its messages
        self.heartbeat_wall: float | None = None
        self.armed = False
        self.custom_mode: int | None = None
        self.own_fix: PositionFix | None = None
        self.own_time_s: float | None = None
        self.relative_alt_m = 0.0
        self.acks: dict[int, int] = {}
        # controller state
        self.bringup = BringUp(self.profile, altitude_m=self._target_altitude_enu(), arm_timeout_s=config.arm_timeout_s,
                               takeoff=config.takeoff)  # the phase and its timers (controller/bringup.py)
        self.commanding = False
        # a step waiting for neighbours: (time_boot_ms, wall deadline, wall received, neighbours awaited)
        self.pending: tuple[int, float, float, set[int]] | None = None
        # a step made up to its law, for the host to evaluate with others (complete_steps):
        # (time_boot_ms, wall received, plan); finished before anything else reaches the controller
        self.awaiting: tuple[int, float, StepPlan] | None = None
        self.step_t_s: float | None = None  # own mission time of the latest step started
        self.step_boot_ms: int | None = None  # ... and its time_boot_ms
        self.reordered = 0  # own positions older than one already had
        self.link_lost = False
        self.last_heartbeat_sent = 0.0
        self.last_stream_request = -1e9  # wall seconds
        self.streams_ok = False
        self.stale_reported: set[int] = set()
        self.last_statustext = ""
        self.commands_sent = 0
        self.latencies: list[float] = []  # newest input (own or neighbour position) -> command sent
        self.fix_wall: dict[int, float] = {}  # wall time each neighbour's latest position arrived
        self.last_step_ms: int | None = None
        self.step_cadence = Cadence(1000.0 * self.dt)  # real time: positions faster than the control rate
        self.relay = RelayPolicy(self.sysid, 1000.0 * self.dt, lockstep=config.lockstep)
        self.sleep = SleepPlan()  # real time: asleep until the next position is due (controller/sleep.py)
        self.wait_timeouts = 0  # steps that went on without a neighbour waited for (lockstep, and real time)
        self.pace = PaceRecord(self.neighbours)  # was j's position of our instant here in time? (controller/pacing.py)
        self.arrived: dict[int, deque[int]] = {j: deque(maxlen=8) for j in self.neighbours}  # boot ms of j's latest positions
        self.instant: tuple[int, float, float] | None = None  # real time: (boot ms, wall, wait) of our latest step
        self.instant_heard: dict[int, float | None] = {}  # neighbour -> how late its position of that instant came
        self.lead_s = 0.0  # measured lag from a position's time to its command taking effect
        self.lead_samples: deque[float] = deque(maxlen=LEAD_SAMPLES)
        self.timesync_sent: set[int] = set()
        self.last_timesync_ms: int | None = None
        self._log_fix: PositionFix | None = None  # the own fix _log_ns last timed, and its time
        self._log_fix_ns = 0
        self.started = clock()
        self._maybe_resolve_response()

    def _maybe_resolve_response(self) -> None:
        """Resolve the response once the autopilot is known and, unless one was given, what
        firmware it is (AUTOPILOT_VERSION)."""
        if self.formation.response is None and self.profile is not None and (self.cfg.response is not None or self.firmware is not None):
            self._resolve_response()

    def _resolve_response(self) -> None:
        """The vehicle's response model and the command lead, once its autopilot is known."""
        v = self.scenario.vehicle
        assert self.profile is not None
        name = resolve_response_name(self.cfg.response, v.response, self.firmware)
        model = plant.for_vehicle(name, self.profile.name, self.cfg.response_files)
        if self.cfg.response is None:
            self.event(f"{self.firmware}: flying the {model.name} response"
                       + (" (the scenario's [vehicle] response)" if self.firmware == SIMULATOR else
                          f" identified on {self.profile.name} (--response overrides)"))
        self.formation.configure(model, self.cfg.lead_s if self.cfg.lead_s is not None else v.lead_s)

    # ------------------------------------------------------------ recording

    def _log_ns(self) -> int:
        """Log time of a record: our vehicle's latest position time on the mission clock
        (Unix ns), or the wall clock before that is known."""
        fix = self.own_fix
        if fix is not None and fix is self._log_fix:
            return self._log_fix_ns
        t = None if fix is None else self.clock.mission_time_s(self.sysid, fix.time_boot_ms)
        if t is not None:
            self._log_fix, self._log_fix_ns = fix, int(self.cfg.mission_start_unix_us * 1000 + t * 1e9)
            return self._log_fix_ns
        return self.wall_ns()

    def _record(self, topic: str, payload: Any) -> None:
        if self.recording:
            self.records.append((topic, self._log_ns(), payload))

    def event(self, text: str, level: int = logging.INFO) -> None:
        log.log(level, "vehicle %d: %s", self.sysid, text)
        self._record("/controller/events", {"t_s": self.own_time_s, "vehicle": self.sysid, "phase": self.phase, "text": text})

    # ------------------------------------------------------------ sending

    def _send(self, msg) -> None:
        data = self.codec.encode(msg)
        self.outbox.append((None, data))
        if self.recording:
            self.mavlink_records.append(("out", self._log_ns(), data))

    def _log_mavlink(self, direction: str, msg) -> None:
        """Every MAVLink message in, as the bytes it came in (record/mavlink.py); messages one
        after another of one direction and log time go out in one entry (the same records)."""
        if self.recording:
            ns, recs = self._log_ns(), self.mavlink_records
            if recs and recs[-1][1] == ns and recs[-1][0] == direction:
                recs[-1] = (direction, ns, recs[-1][2] + msg.get_msgbuf())
            else:
                recs.append((direction, ns, msg.get_msgbuf()))

    def _heartbeat(self, now: float) -> None:
        if now - self.last_heartbeat_sent >= 1.0:
            self.last_heartbeat_sent = now
            self._send(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))  # onboard controller, no autopilot

    def _command(self, command: int, *params: float) -> None:
        self._send(command_long(self.sysid, command, *params))

    @property
    def phase(self) -> Phase:
        """Where the controller is with its vehicle (controller/bringup.py: Phase)."""
        return self.bringup.phase

    def _set_phase(self, phase: Phase) -> None:
        if phase != self.phase:
            self.bringup.entered(phase, self._autopilot_now())
            self.event(f"phase {phase}")

    # ------------------------------------------------------------ receiving

    def _on_vehicle(self, msg, *, step: bool = True) -> None:
        """One message from the link to our vehicle; a GLOBAL_POSITION_INT starts a control
        step unless ``step`` is False (a newer one came in the same read)."""
        self._settle()
        if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != MAV_COMP_ID_AUTOPILOT1:
            return
        kind = msg.get_type()
        if kind == "GLOBAL_POSITION_INT":
            if self.own_fix is not None and 0 < self.own_fix.time_boot_ms - msg.time_boot_ms < REBOOT_STEP_MS:
                self.reordered += 1  # overtaken by a newer one on the link: too late to act on
                return
            self.own_fix = self._fused_fix(self.index, msg)
            self.own_fix_wall = self.clock_s()
            self.relative_alt_m = self.own_fix.relative_alt_m
            self.own_time_s = self.clock.mission_time_s(self.sysid, msg.time_boot_ms)
            if step:
                self._start_step(msg.time_boot_ms)
        elif kind == "LOCAL_POSITION_NED":
            own = self.fused[self.index]
            own.on_local(msg.time_boot_ms, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz))
            self.formation.on_local(msg.time_boot_ms / 1000.0, own)
        elif kind == "SYSTEM_TIME":
            self.clock.observe(self.sysid, msg.time_unix_usec, msg.time_boot_ms)
        elif kind == "HEARTBEAT":
            self._on_heartbeat(msg)
        elif kind == "TIMESYNC":
            self._on_timesync(msg)
        elif kind == "AUTOPILOT_VERSION":
            self._identified(SIMULATOR if is_simulator(msg) else FIRMWARE)
        elif kind == "COMMAND_ACK":
            self.acks[msg.command] = msg.result
            if msg.result not in (0, 5):
                self.event(f"command {msg.command} refused (MAV_RESULT {msg.result})", logging.DEBUG)
                if msg.command == MAV_CMD_REQUEST_MESSAGE and msg.result in (2, 3, 4):  # denied, unsupported, failed
                    self._identified(FIRMWARE, "refuses to send AUTOPILOT_VERSION")
        elif kind == "STATUSTEXT":
            text = (msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")).rstrip("\x00")
            repeated = text == self.last_statustext
            self.last_statustext = text
            self.event(f"autopilot says: {text}", logging.DEBUG if repeated else logging.INFO)

    def _on_heartbeat(self, msg) -> None:
        if self.profile is None:
            self.profile = profile_for(msg.autopilot)
            if self.profile is None:
                raise BringUpError(f"system {self.sysid} reports autopilot {msg.autopilot}, neither PX4 (12) nor ArduPilot (3); pass --autopilot")
            self.event(f"autopilot detected: {self.profile.name}")
            self.bringup.profile = self.profile
            self._maybe_resolve_response()
        if self.link_lost:
            self.link_lost = False
            self.event("link back")
        self.heartbeat_wall = self.clock_s()
        armed = bool(msg.base_mode & 128)
        mode = msg.custom_mode
        if self.custom_mode is not None and mode != self.custom_mode:
            self.event(f"mode {self.profile.mode_name(self.custom_mode)} -> {self.profile.mode_name(mode)}")
            if self.commanding and not self.profile.is_offboard(mode):
                self.commanding = False
                self._set_phase(Phase.PASSIVE)
                self.event(f"taken out of {self.profile.offboard} by someone else: no more commands", logging.WARNING)
        if armed != self.armed and self.custom_mode is not None:
            self.event("armed" if armed else "disarmed")
            if self.commanding and not armed:
                self.commanding = False
                self._set_phase(Phase.PASSIVE)
        self.armed, self.custom_mode = armed, mode

    def _identified(self, firmware: str, why: str = "") -> None:
        """What the autopilot is (SIMULATOR or FIRMWARE), first told; ``why`` when not by its AUTOPILOT_VERSION."""
        if self.firmware is None:
            self.firmware = firmware
            self.event(f"autopilot firmware: {firmware}" + (f" ({why})" if why else ""))
            self._maybe_resolve_response()

    def _on_timesync(self, msg) -> None:
        """TIMESYNC reply (tc1 != 0) to one of our requests: one sample of the command lag."""
        if msg.tc1 == 0 or msg.ts1 not in self.timesync_sent:
            return  # the autopilot's own request, or not ours
        self.timesync_sent.discard(msg.ts1)
        lag = (msg.tc1 - msg.ts1) * 1e-9
        if 0.0 <= lag <= MAX_LEAD_S:
            self.lead_samples.append(lag)
            self.lead_s = statistics.median(self.lead_samples)

    def _timesync(self, boot_ms: int) -> None:
        """Once a second of vehicle time: TIMESYNC(tc1 = 0, ts1 = boot time of the position just answered)."""
        if self.last_timesync_ms is not None and 0 <= boot_ms - self.last_timesync_ms < 1000:
            return
        self.last_timesync_ms = boot_ms
        ts1 = boot_ms * 1_000_000
        if len(self.timesync_sent) > 10:
            self.timesync_sent.clear()  # replies lost: forget them
        self.timesync_sent.add(ts1)
        self._send(mavlink.MAVLink_timesync_message(0, ts1))

    def _fused_fix(self, index: int, msg) -> PositionFix:
        """Vehicle ``index``'s GLOBAL_POSITION_INT in the shared frame, fused with its local position."""
        return position_fix(msg, self.frame, self.fused[index])

    def _on_swarm(self, msg, addr: Address | None) -> None:
        """A vehicle's message relayed by its controller, which sends only from its own
        swarm port: anything claiming that sysid from another address is a spoof, dropped."""
        self._settle()
        src = msg.get_srcSystem() - 1
        if not 0 <= src < self.scenario.n or src == self.index or msg.get_srcComponent() != MAV_COMP_ID_AUTOPILOT1:
            self.spoofed += 1
            return
        if addr != self.swarm_addresses[src]:
            self.spoofed += 1
            if not self.spoof_reported:
                self.spoof_reported = True
                where = "an unknown sender" if addr is None else f"{addr[0]}:{addr[1]}"
                self.event(f"message claiming system {src + 1} from {where}, not its controller's "
                           f"{self.swarm_addresses[src][0]}:{self.swarm_addresses[src][1]}: dropped (counted in stats)", logging.WARNING)
            return
        if src not in self.neighbours and self.safety.min_separation_m <= 0:
            return
        kind = msg.get_type()
        if kind == "SYSTEM_TIME":
            self.clock.observe(src + 1, msg.time_unix_usec, msg.time_boot_ms)
        elif kind == "LOCAL_POSITION_NED":
            self.fused[src].on_local(msg.time_boot_ms, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz))
        elif kind == "GLOBAL_POSITION_INT":
            fix = self._fused_fix(src, msg)
            if src in self.arrived:
                self.arrived[src].append(fix.time_boot_ms)
            if src not in self.neighbours:
                t_src = self.clock.mission_time_s(src + 1, fix.time_boot_ms)
                if t_src is not None:
                    self.others[src] = (t_src, self.scenario.from_enu(fix.enu_m))
                return
            p_src = self.scenario.from_enu(fix.enu_m)
            if not self._plausible(src, fix, p_src):
                return
            if self.table.update(src, fix):
                self.fix_wall[src] = self.clock_s()
                if not self.cfg.lockstep:
                    self._heard_for_instant(src, fix)
                self._clock_sample(src, fix)
                if src in self.positions:
                    self.previous_positions[src] = self.positions[src]
                self.positions[src] = p_src
                if self.recording:
                    self._record("/controller/neighbour_fix", {
                        "vehicle": src + 1, "time_boot_ms": fix.time_boot_ms,
                        "t_s": self.table.mission_time_s(src), "position_m": self.positions[src].tolist()})

    def _plausible(self, j: int, fix, p_j: np.ndarray) -> bool:
        """A neighbour's position (``p_j``: ``fix`` in scenario coordinates) that can be true:
        timed within MAX_CLOCK_OFFSET_S of our own time, and reached from its previous one at
        under MAX_SPEED_M_S. Anything else (a stranger's messages under its sysid, or its
        clock mistaken) is dropped and counted."""
        t_j = self.clock.mission_time_s(fix.sysid, fix.time_boot_ms)
        if t_j is not None and self.own_time_s is not None and abs(t_j - self.own_time_s) > MAX_CLOCK_OFFSET_S:
            return self._implausible(j, f"timed {t_j - self.own_time_s:+.3g} s from our clock")
        prev, last = self.positions.get(j), self.table.latest.get(j)
        t_prev = None if last is None else self.clock.mission_time_s(last.sysid, last.time_boot_ms)  # on the same (its own) clock
        if prev is not None and t_prev is not None and t_j is not None and t_j > t_prev:
            speed = math.dist(p_j.tolist(), prev.tolist()) / (t_j - t_prev)
            if speed > MAX_SPEED_M_S:
                return self._implausible(j, f"{speed:.3g} m/s from its last")
        return True

    def _implausible(self, j: int, why: str) -> bool:
        self.implausible += 1
        if j not in self.implausible_reported:
            self.implausible_reported.add(j)
            self.event(f"vehicle {j + 1}'s position cannot be true ({why}): dropped (counted in stats as implausible)", logging.WARNING)
        return False

    def _clock_sample(self, j: int, fix) -> None:
        """One arrival of neighbour j's position for its clock's offset (controller/clocks.py)."""
        t_j = self.clock.mission_time_s(fix.sysid, fix.time_boot_ms)
        ours, theirs = self.clock.offset_us(self.sysid), self.clock.offset_us(fix.sysid)
        if t_j is None or self.own_time_s is None or ours is None or theirs is None:
            return
        now = self.own_time_s
        if not self.cfg.lockstep:  # in lockstep our vehicle waits at its latest position
            now += (self.clock_s() - self.own_fix_wall) * (self.sleep.clock_rate or 1.0)
        offset = self.clocks.sample(j, t_j, now, (ours, theirs))
        if offset is not None:
            self.event(f"clock disagreement: vehicle {j + 1}'s GPS clock runs {abs(offset):.2f} s "
                       f"{'ahead of' if offset > 0 else 'behind'} ours; its positions are re-timed onto our clock", logging.WARNING)

    # ------------------------------------------------------------ control

    def _start_step(self, time_boot_ms: int) -> None:
        now = self.clock_s()
        if not self.cfg.lockstep and not self.step_cadence.due(time_boot_ms):
            return  # telemetry faster than the control rate: step at the control rate
        if self.pending is not None:
            if self.pending[0] == time_boot_ms:
                return  # the same instant again (lockstep start-up): keep waiting for it
            self._finish_step()  # a newer own position: answer the old one now
        elif time_boot_ms == self.last_step_ms:
            return  # a duplicate of a position already answered
        t_prev, self.step_t_s = self.step_t_s, self.own_time_s
        ms_prev, self.step_boot_ms = self.step_boot_ms, time_boot_ms
        wait, expected = 0.0, set()
        if self.formation.steps and t_prev is not None and ms_prev is not None:
            # wait (bounded) for the neighbours that keep pace: whose position of our previous
            # instant is already here, as it was in nearly all recent steps. Over a lossy or
            # jittery link it is not, and waiting for them would only stall the swarm: then the
            # latest position there is, stamped with its time, is used.
            if self.cfg.lockstep:
                for j in self.neighbours:
                    # its position of that instant came (a newer one does not say so). It is
                    # here if it ever comes: relayed before its controller answered, so before
                    # the simulator published our instant, and a host reads its neighbours
                    # before its vehicle (controller/host.py)
                    ok = ms_prev in self.arrived[j]
                    self.pace.add(j, ok)
                    if self.pace.waited_in_lockstep(j, ok):
                        expected.add(j)
                wait = self.cfg.lockstep_wait_s
            else:
                # Real time: i's and j's bearings of one instant (a frame apart, they no longer
                # cancel in the centroid, which drifts). Waited for: the neighbours whose position
                # of our instant came within the wait in 90% of the last 100 steps (the
                # simulator's vehicles, on one frame clock). Never a SITL instance's (late within
                # its first steps, it is not waited for again): their boot
                # times say nothing about each other, and waiting there (5 ms at every step)
                # left four ArduCopter vehicles at 0.053 and 0.068 m; without it, 0.045-0.055 m.
                wait = min(REALTIME_WAIT_S, REALTIME_WAIT_SHARE * self.dt)
                for j, late in self.instant_heard.items():  # the previous instant: whoever never came was late
                    if late is None:
                        self.pace.add(j, False)
                self.instant = (time_boot_ms, now, wait)
                for j in self.neighbours:  # (the same dict every step: no allocation per step)
                    if self.pace.waited_in_real_time(j):
                        expected.add(j)
                    if self._heard_since(j, time_boot_ms):  # came before our own
                        self.instant_heard[j] = 0.0
                        self.pace.add(j, True)
                    else:
                        self.instant_heard[j] = None
        elif self.cfg.lockstep:
            # the first step waits for every neighbour, so that no vehicle starts on partial data
            expected = set(self.neighbours)
            wait = max(self.cfg.lockstep_wait_s, self.cfg.connect_timeout_s)
        self.pending = (time_boot_ms, now + wait, now, expected)
        self._maybe_finish()

    # Lockstep pacing compares boot times: the simulator's vehicles share a frame clock,
    # while their GPS clocks (and so mission times) may disagree by any amount.

    def _instant_window(self, now: float) -> float | None:
        """Real time: how long the wait for neighbours' positions of our latest instant stays
        open (awake, so that their arrival is timed when it happens), or None once closed."""
        if self.instant is None or all(late is not None for late in self.instant_heard.values()):
            return None
        left = self.instant[1] + self.instant[2] - now
        return left if left > 0 else None

    def _heard_for_instant(self, j: int, fix) -> None:
        """Real time: j's first position of our current instant or later; in pace if it came
        within the wait after our own."""
        if self.instant is None or self.instant_heard.get(j, True) is not None:
            return
        boot_ms, wall, wait = self.instant
        if fix.time_boot_ms >= boot_ms:
            late = self.clock_s() - wall
            self.instant_heard[j] = late
            self.pace.add(j, late <= wait)

    def _heard_since(self, j: int, boot_ms: int) -> bool:
        fix = self.table.latest.get(j)
        return fix is not None and fix.time_boot_ms >= boot_ms

    def _caught_up(self) -> set[int]:
        """Neighbours whose latest position is at least as recent as our own."""
        own = self.own_fix
        if own is None:
            return set()
        return {j for j in self.neighbours if self._heard_since(j, own.time_boot_ms)}

    def _maybe_finish(self) -> None:
        if self.pending is None:
            return
        if self.phase == Phase.FLY and self.own_time_s is not None:
            now = self.clock_s()
            expected = self.pending[3]
            if now < self.pending[1]:
                if not expected <= self._caught_up():
                    return
            elif expected - self._caught_up():
                self.wait_timeouts += 1
        self._finish_step()

    def finish_ready(self) -> None:
        """The pending step finished now if its neighbours have caught up, as ``tick`` would
        finish it, its law left to the host's ``complete_steps``: a host that calls this for
        each controller after its reads evaluates every step of the pass at once (the square
        in one process: one evaluation a frame instead of two)."""
        if self.awaiting is None:
            self._maybe_finish()

    def end_wait(self) -> None:
        """End a step's wait for neighbours now, as its deadline would: for a host that knows
        nothing more can arrive before it (the in-process swarm in lockstep, once every
        in-memory datagram has been handled and simulated time stands still)."""
        if self.pending is not None:
            boot_ms, _, received_wall, expected = self.pending
            self.pending = (boot_ms, -math.inf, received_wall, expected)
            self._maybe_finish()

    def _finish_step(self) -> None:
        self._settle()
        assert self.pending is not None
        boot_ms, _, received_wall, expected = self.pending
        self.pending = None
        plan = self._plan(self._held(boot_ms, expected) if self.cfg.lockstep else None)
        if isinstance(plan, StepPlan):
            self.awaiting = (boot_ms, received_wall, plan)  # the law is evaluated by complete_steps
        elif plan is not None:
            self._command_out(plan, boot_ms, received_wall)

    def complete_step(self, law: LawStep) -> None:
        """The step that awaits its law (``awaiting``), finished with the law's output for its
        ``law_input``: its target, its record and its command."""
        assert self.awaiting is not None
        boot_ms, received_wall, plan = self.awaiting
        self.awaiting = None
        step, fix = self.formation, plan.fix
        target = step.finish(plan.t, plan.p_i, fix, law, self.lead_s, self.fused[self.index])
        if self.recording:
            self._record("/controller/step", STEP.encode(step.record(plan.t, fix, plan.p_i, law, target, self.lead_s,
                                                                     plan.bearings, plan.stale)))
        self._command_out(target, boot_ms, received_wall)

    def _settle(self) -> None:
        """Finish the step that awaits its law, alone, before anything else changes the controller."""
        if self.awaiting is not None:
            complete_steps([self])

    def _command_out(self, target: Target, boot_ms: int, received_wall: float) -> None:
        self._timesync(boot_ms)  # first, so it arrives with the command, not a frame after it (lockstep)
        self._send(self.formation.setpoint(target, boot_ms, self.fused[self.index], self.own_fix))
        self.commands_sent += 1
        self.last_step_ms = boot_ms
        newest = max([received_wall, *(self.fix_wall.get(j, 0.0) for j in self.neighbours)])
        self.latencies.append(self.clock_s() - newest)
        if not self.cfg.lockstep and self.phase == Phase.FLY:
            self.sleep.stepped(boot_ms, received_wall, self.step_cadence.next_ms)

    def _held(self, boot_ms: int, expected: set[int]) -> dict[int, tuple[PositionFix, np.ndarray] | None]:
        """Lockstep: the neighbours not waited for whose position of our instant (or later) is
        here, each with the fix before it (None: none). Whether such a position came before
        the step ends depends on how the processes' reads fell, so it is not used: the step
        takes the one before, which surely came if it ever does (``_start_step``), and an
        impaired run is as repeatable as a clean one."""
        held: dict[int, tuple[PositionFix, np.ndarray] | None] = {}
        latest, previous = self.table.latest, self.table.previous
        for j in self.neighbours:
            fix = latest.get(j)
            if j in expected or fix is None or fix.time_boot_ms < boot_ms:
                continue
            old = previous.get(j)
            held[j] = (old, self.previous_positions[j]) if old is not None and old.time_boot_ms < boot_ms else None
        return held

    def _plan(self, held: dict[int, tuple[PositionFix, np.ndarray] | None] | None = None) -> "Target | StepPlan | None":
        """What to send for the latest own position: a Target, a StepPlan for the law, or None
        to send nothing; ``held``: neighbours' bearings made from an older fix (``_held``)."""
        fix, t = self.own_fix, self.own_time_s
        if self.phase == Phase.CONNECT and not self.cfg.lockstep and fix is not None and self.armed and self.profile is not None \
                and self.custom_mode is not None and self.profile.is_offboard(self.custom_mode):
            # already flying offboard in real time: hold it while we learn the time, before its
            # setpoint-loss failsafe fires (in lockstep the simulator waits for us instead)
            return self.formation.hold(fix)
        if self.phase in (Phase.CONNECT, Phase.PASSIVE, Phase.TAKEOFF) or fix is None:
            return None  # nothing while ArduCopter takes off: any target cancels the takeoff
        if t is None:
            return Target(np.zeros(3)) if self.phase != Phase.FLY else None
        if self.phase not in (Phase.FLY, Phase.HOLD):
            return Target(self._bring_up_velocity(fix))
        p_i = self.scenario.from_enu(fix.enu_m)
        if self.safety.min_separation_m > 0:
            self._monitor_separation(p_i, t)
        if t < 0.0 or self.phase == Phase.HOLD:
            return self.formation.hold(fix, before_start=t < 0.0 and self.phase == Phase.FLY)  # before the mission starts, or after a breach
        step = self.formation
        step.remember(t, p_i)
        bearings, stale = self.table.bearings(step.own_at, t, self.positions, self.cfg.neighbour_timeout_s, held)
        fresh = {b.index for b in bearings}
        for j in stale:
            if j not in self.stale_reported:
                self.stale_reported.add(j)
                self.event(f"neighbour {j + 1} stale or unheard: left out", logging.WARNING)
        for j in list(self.stale_reported):
            if j in fresh:
                self.stale_reported.discard(j)
                self.event(f"neighbour {j + 1} back")
        return StepPlan(t, p_i, fix, bearings, stale, step.law_input(t, bearings, self.lead_s))

    def _monitor_separation(self, p_i: np.ndarray, t: float) -> None:
        """The separation monitor (controller/separation.py) over every vehicle heard; a new
        breach is an event and a record on /controller/separation, and with [safety] hold
        the vehicle holds from then on."""
        heard = [(j, self.table.mission_time_s(j), self.positions.get(j)) for j in self.neighbours]
        heard += [(j, tj, pj) for j, (tj, pj) in self.others.items()]
        limit = self.safety.min_separation_m
        new, restored = self.separation.check(p_i, t, heard)
        for j, dist in new:
            self.event(f"separation breach: vehicle {j + 1} is {dist:.3g} m away (minimum {limit:g} m)"
                       + ("; holding" if self.safety.hold else ""), logging.WARNING)
            if self.recording:
                self._record("/controller/separation", {
                    "t_s": t, "vehicle": self.sysid, "other": j + 1, "distance_m": dist, "min_separation_m": limit})
            if self.safety.hold and self.phase == Phase.FLY:
                self._set_phase(Phase.HOLD)
        for j, dist in restored:
            self.event(f"separation restored: vehicle {j + 1} is {dist:.3g} m away")

    # ------------------------------------------------------------ bring-up

    def _target_altitude_enu(self) -> float:
        return float(self.scenario.to_enu(self.scenario.initial_positions())[self.index, 2])

    def _bring_up_velocity(self, fix) -> np.ndarray:
        if self.phase == Phase.CLIMB:
            return np.array([0.0, 0.0, float(np.clip(self._target_altitude_enu() - fix.enu_m[2], 0.3, 1.5))])
        return np.zeros(3)

    def _autopilot_now(self) -> float:
        """Seconds on the vehicle's own clock (time_boot_ms) once positions flow, else wall time.

        Bring-up waits are timed on it, so they last as long in simulated time at any
        speed-up or in lockstep as they do on a real vehicle.
        """
        if self.own_fix is not None:
            return self.own_fix.time_boot_ms / 1000.0
        return self.clock_s()

    def _bring_up(self, now: float) -> None:
        """Advance the bring-up state machine (called every loop iteration; ``now`` in autopilot seconds)."""
        prof = self.profile
        if prof is None or self.custom_mode is None:
            return
        if not self.streams_ok:
            if self.own_fix is not None and self.clock.knows(self.sysid) and self.formation.response is not None:
                self.streams_ok = True
                self.event("position and time streams flowing")
                self.bringup.entered(self.phase, self._autopilot_now())  # its timers now on the vehicle's clock
            elif self.clock_s() - self.last_stream_request >= 1.0:
                self.last_stream_request = self.clock_s()
                interval_us = 1e6 / (self.cfg.telemetry_rate_hz or 1.0 / self.dt)
                self._command(MAV_CMD_SET_MESSAGE_INTERVAL, GLOBAL_POSITION_INT_ID, interval_us)
                self._command(MAV_CMD_SET_MESSAGE_INTERVAL, LOCAL_POSITION_NED_ID, interval_us)
                self._command(MAV_CMD_SET_MESSAGE_INTERVAL, SYSTEM_TIME_ID, 1e6)
                if self.firmware is None:
                    if self.version_requests < VERSION_TRIES:
                        self.version_requests += 1
                        self._command(MAV_CMD_REQUEST_MESSAGE, AUTOPILOT_VERSION_ID)
                    else:
                        self._identified(FIRMWARE, f"no AUTOPILOT_VERSION after {VERSION_TRIES} requests")
            return
        fix = self.own_fix
        if fix is None or not self.bringup.under_way:
            return
        was = self.phase
        state = VehicleState(self.custom_mode, self.armed, self.relative_alt_m, float(fix.enu_m[2]), float(fix.velocity_enu_m_s[2]))
        try:
            commands, phase = self.bringup.step(now, state, self.acks)
        except BringUpError as exc:
            raise BringUpError(f"vehicle {self.sysid}: {exc}") from None
        for c in commands:
            self._command(c.command, *c.params)
        if phase == Phase.FLY:
            self._fly()
        elif phase is not None:
            self._set_phase(phase)
            if phase == Phase.PASSIVE and was == Phase.CONNECT:
                self.event("vehicle not flying in offboard mode and --no-takeoff given: not commanding", logging.WARNING)

    def _fly(self) -> None:
        self.commanding = True
        self._set_phase(Phase.FLY)

    # ------------------------------------------------------------ loop

    def tick(self) -> None:
        """What is due without input: the 1 Hz HEARTBEAT, the connect and link-lost timeouts,
        a step whose wait for neighbours ends, the bring-up. Raises LinkTimeout when no
        HEARTBEAT came within the connect timeout."""
        self._settle()
        now = self.clock_s()
        self._heartbeat(now)
        if self.heartbeat_wall is None and now - self.started > self.cfg.connect_timeout_s:
            raise LinkTimeout(f"no HEARTBEAT from system {self.sysid} on {self.cfg.link} within {self.cfg.connect_timeout_s:g} s")
        if self.heartbeat_wall is not None and not self.link_lost and now - self.heartbeat_wall > self.cfg.link_lost_s:
            self.link_lost = True
            self.event(f"link lost: no HEARTBEAT for {self.cfg.link_lost_s:.0f} s", logging.WARNING)
        self._maybe_finish()
        self._bring_up(self._autopilot_now())

    def wake_plan(self, now: float) -> tuple[float, float]:
        """(sleep until, then wait for input at most this long) for the host.

        Real time: asleep until shortly before the next position is due (controller/sleep.py), unless
        neighbours' positions of our instant are still due (their arrival is timed when it
        happens); then awake until a step's wait for neighbours ends, at most 0.2 s.
        """
        window = self._instant_window(now)
        timeout = 0.2
        if self.pending is not None:
            timeout = max(0.0, min(timeout, self.pending[1] - now))
        if window is not None:
            timeout = min(timeout, window)
        return (self.sleep.quiet_until if window is None else now), timeout

    def on_swarm(self, datagrams: list[tuple[bytes, Address | None]]) -> None:
        """Neighbours' messages, relayed by their controllers."""
        self._settle()
        for datagram, addr in datagrams:
            for msg in self.swarm_codec.decode(datagram):
                self._log_mavlink("neighbours", msg)
                self._on_swarm(msg, addr)

    def on_vehicle(self, datagrams: list[tuple[bytes, Address | None]]) -> None:
        """What our vehicle's link delivered: relayed at once, then handled in order; if
        positions queued up, a step is taken for the newest only (the older ones are fused
        and recorded, but a command for them would already be late)."""
        self._settle()
        batch = []
        now = self.clock_s()
        for data, addr in datagrams:
            msgs = self.codec.decode(data, stream=self.stream)
            ours = any(m.get_srcSystem() == self.sysid and m.get_srcComponent() == MAV_COMP_ID_AUTOPILOT1 for m in msgs)
            if addr is not None and ours:
                if addr != self.vehicle_address:
                    if self.vehicle_address is not None and now - self.vehicle_heard < self.cfg.link_lost_s:
                        self._stranger(addr)  # a second source speaking as our vehicle while it speaks: not ours
                        continue
                    self.vehicle_address = self.answer_to = addr  # answer where our vehicle speaks from, never a stranger
                self.vehicle_heard = now
            self._relay(msgs)  # first: neighbours may be waiting
            batch += msgs
        own = [(msg.time_boot_ms, k) for k, msg in enumerate(batch)
               if msg.get_msgId() == GLOBAL_POSITION_INT_ID and msg.get_srcSystem() == self.sysid]
        last = max(own)[1] if own else -1
        for k, msg in enumerate(batch):
            self._log_mavlink("in", msg)
            self._on_vehicle(msg, step=k == last)

    def _stranger(self, addr: Address) -> None:
        self.strangers += 1
        if not self.stranger_reported:
            self.stranger_reported = True
            where = "" if self.vehicle_address is None else f"{self.vehicle_address[0]}:{self.vehicle_address[1]}"
            self.event(f"messages as system {self.sysid} from {addr[0]}:{addr[1]} while our vehicle speaks from "
                       f"{where}: a second source on the link, dropped (counted in stats as strangers; "
                       f"taken only once our vehicle has been silent {self.cfg.link_lost_s:g} s)", logging.WARNING)

    def _relay(self, msgs: list) -> None:
        """What the relay policy chooses of our vehicle's messages (controller/relay.py), in
        one datagram to each neighbour's controller."""
        ours = self.relay.select(msgs)
        if ours:
            batch = b"".join(msg.get_msgbuf() for msg in ours)
            for peer in self.peers:
                self.outbox.append((peer, batch))

    def close(self) -> None:
        """Hold the vehicle (one last setpoint); the host sends it, then closes the links and the recording."""
        self._settle()
        if self.commanding and self.own_fix is not None:
            self._send(self.formation.stop(self.own_fix, self.fused[self.index]))
            self.event("stopping: hold")

    def stats(self) -> dict:
        import resource

        lat = np.array(self.latencies) if self.latencies else np.zeros(1)
        return {
            "cpu_s": time.process_time(), "max_rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,  # of the process
            "commands_sent": self.commands_sent, "steps": self.formation.steps, "saturated_steps": self.formation.saturated_steps,
            "neighbour_fixes": self.table.fixes_in, "lockstep_wait_timeouts": self.wait_timeouts, "spoofed": self.spoofed, "reordered_positions": self.reordered,
            "strangers": self.strangers, "implausible": self.implausible,
 "malformed": self.codec.stats.malformed + self.swarm_codec.stats.malformed,
            "bad_signature": self.codec.stats.bad_signature + self.swarm_codec.stats.bad_signature,
            "unsigned_rejected": self.codec.stats.unsigned_rejected + self.swarm_codec.stats.unsigned_rejected,
            "latency_p50_ms": float(np.percentile(lat, 50) * 1e3), "latency_p99_ms": float(np.percentile(lat, 99) * 1e3),
        }
