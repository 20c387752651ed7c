"""One simulated vehicle: point-mass dynamics and an autopilot-like state machine.

Behaves like the autopilot of its profile (docs/autopilots.md, docs/clients.md): HEARTBEAT with
the profile's mode encoding, per-link message streams (on by default for PX4, off
for ArduPilot until requested), COMMAND_LONG / COMMAND_INT with exactly one
COMMAND_ACK each, arming refused until the position estimate is ready, velocity
targets honoured only in OFFBOARD / GUIDED (ArduPilot: only once airborne), and the
setpoint-loss failsafe (PX4: Hold after 1 s; ArduPilot: brake after 3 s, staying in
GUIDED). Everything is in simulation time; the vehicle does no I/O: ``handle`` returns
the replies for the server to send, and the server streams the telemetry of the whole
fleet at once (sim/telemetry.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from bpe_mav.vehicle import response as plant
from bpe_mav.vehicle.response import IDEAL, ResponseModel
from bpe_mav.mavlink.autopilot import MAV_FRAME_BODY_NED, MAV_FRAME_LOCAL_NED, SIMULATOR_CUSTOM_VERSION, AutopilotProfile
from bpe_mav.mavlink.codec import mavlink as m
from bpe_mav.sim.telemetry import (
    ATTITUDE,
    EXTENDED_SYS_STATE,
    GLOBAL_POSITION_INT,
    GPS_RAW_INT,
    HEARTBEAT,
    HOME_POSITION,
    LOCAL_POSITION_NED,
    STREAMABLE,
    SYS_STATUS,
    SYSTEM_TIME,
    VFR_HUD,
    Streams,
)

AUTOPILOT_VERSION = 148
SETPOINT_WIDTH = 10  # Vehicle.setpoint: velocity (3), position (3), time in effect, acceleration (3)
_NO_ACCEL = np.full(3, np.nan)
REQUESTABLE = STREAMABLE + (AUTOPILOT_VERSION,)

# Default stream rates (Hz) on an onboard/offboard link.
PX4_DEFAULT_HZ = {HEARTBEAT: 1.0, GLOBAL_POSITION_INT: 50.0, LOCAL_POSITION_NED: 50.0, SYSTEM_TIME: 1.0,
                  SYS_STATUS: 5.0, EXTENDED_SYS_STATE: 5.0, ATTITUDE: 10.0, HOME_POSITION: 0.5,
                  GPS_RAW_INT: 5.0, VFR_HUD: 4.0}
ARDUPILOT_DEFAULT_HZ = {HEARTBEAT: 1.0}
# What a ground-station link gets by default (PX4's normal mode; ArduPilot still waits to be asked).
GCS_DEFAULT_HZ = {HEARTBEAT: 1.0, GLOBAL_POSITION_INT: 10.0, LOCAL_POSITION_NED: 10.0, SYSTEM_TIME: 1.0,
                  SYS_STATUS: 1.0, EXTENDED_SYS_STATE: 1.0, ATTITUDE: 4.0, HOME_POSITION: 0.5,
                  GPS_RAW_INT: 1.0, VFR_HUD: 2.0}

# REQUEST_DATA_STREAM groups (ArduPilot-style), id -> messages
DATA_STREAMS = {0: (SYS_STATUS, GPS_RAW_INT, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE, VFR_HUD, SYSTEM_TIME, EXTENDED_SYS_STATE),
                1: (ATTITUDE,), 2: (SYS_STATUS, GPS_RAW_INT, EXTENDED_SYS_STATE), 6: (GLOBAL_POSITION_INT, LOCAL_POSITION_NED),
                10: (ATTITUDE,), 11: (VFR_HUD,), 12: (SYSTEM_TIME,)}

ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF, MAV_CMD_DO_SET_MODE = 21, 22, 176
MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_GET_HOME_POSITION = 400, 410
MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE, MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 511, 512, 520
FORCE_MAGIC = 21196
FRESH_S = 0.1  # a setpoint this recent counts as on time (two periods at 20 Hz)
MAX_ABS_SETPOINT = 1000.0  # ArduPilot rejects NaN or components over 1000 m/s


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleSpec:
    """How a vehicle starts and moves.

    home_enu_m: (3,) its home (local NED origin) in the shared frame.
    spawn_enu_m: (3,) where it starts. airborne: start armed, flying, in offboard mode.
    ready_s: simulation time after which it may arm (position estimate ready).
    response: how it follows targets (vehicle/response.py; IDEAL: the paper's single
    integrator). frame_s: the simulator's step, in which the response's delay is counted.
    takeoff_speed_m_s, land_speed_m_s: vertical speeds of takeoff and landing.
    disarm_on_ground_s: armed on the ground this long without a takeoff -> disarm.
    """

    home_enu_m: tuple[float, float, float]
    spawn_enu_m: tuple[float, float, float]
    airborne: bool
    ready_s: float = 0.0
    response: ResponseModel = IDEAL
    frame_s: float = 0.02
    takeoff_speed_m_s: float = 1.5
    land_speed_m_s: float = 1.0
    disarm_on_ground_s: float = 10.0


@dataclass(slots=True)
class VehicleCounters:
    setpoints_applied: int = 0
    setpoints_ignored: int = 0  # valid but not honoured now (wrong mode, on the ground)
    setpoints_rejected: int = 0  # NaN, absurd, unsupported frame
    wrong_target: int = 0
    commands: int = 0
    unsupported: int = 0
    failsafes: int = 0
    by_type: dict[str, int] = field(default_factory=dict)


def sysid_of(index: int) -> int:
    """MAVLink system id of vehicle ``index``: index + 1, wrapping after 255 (the protocol's
    limit; beyond 255 vehicles each one is told apart by its own link, not its sysid)."""
    return index % 255 + 1


class Vehicle:
    """Truth and autopilot state of one vehicle (sysid = index + 1, compid 1)."""

    def __init__(self, index: int, profile: AutopilotProfile, spec: VehicleSpec, *, streams: list[Streams],
                 describe: Callable[[int, int, float], m.MAVLink_message]) -> None:
        self.index = index
        self.sysid = sysid_of(index)
        self.profile = profile
        self.spec = spec
        self.home = np.array(spec.home_enu_m, dtype=float)
        self.pos = np.array(spec.spawn_enu_m, dtype=float)
        self.vel = np.zeros(3)
        self.drift = np.zeros(3)  # the push of the velocity estimate's drift (vehicle/drift.py), set by the server
        self.home_geo = (0.0, 0.0, 0.0)  # lat_deg, lon_deg, alt_m, set by the server
        self.armed = spec.airborne
        self.custom_mode = profile.modes[profile.offboard if spec.airborne else profile.boot]
        self._mode_name = profile.mode_name(self.custom_mode)
        self.airborne = spec.airborne
        self.takeoff_alt: float | None = None  # ENU z target
        self.armed_on_ground_since: float | None = None
        # the setpoint in effect: ENU velocity (3), ENU position (3), the time it took effect,
        # ENU acceleration (3); NaN where absent. A row of the fleet's array once the server
        # binds it (sim/physics.py). Setpoints take effect the response's delay
        # after they arrive: until then they wait in ``pending`` (time due, row).
        self.setpoint = np.full(SETPOINT_WIDTH, np.nan)
        if spec.airborne:
            self.setpoint[6] = 0.0
        self.pending: deque[tuple[float, np.ndarray]] = deque()
        self.last_setpoint_s: float | None = 0.0 if spec.airborne else None  # arrival of the newest one
        self.frames = np.zeros(2, dtype=np.int64)  # frames armed in OFFBOARD / GUIDED, of which with a fresh setpoint
        self.sp_stale = False
        # a vehicle spawned flying offboard announces itself at once: its setpoint-loss timer runs
        # from t = 0, and a controller learns its mode only from a HEARTBEAT (1 Hz, at the vehicle's
        # stream phase: up to a second later, too late in a process hosting many controllers)
        self.heartbeat_now = spec.airborne
        self.streams = streams  # one per link, shared by the fleet (sim/telemetry.py)
        self.describe = describe  # (index, msg_id, t_s) -> the streamed message of this vehicle now
        self.params = self._default_params()
        self.counters = VehicleCounters()
        self.events: list[str] = []

    # ------------------------------------------------------------ state

    def bind(self, pos: np.ndarray, vel: np.ndarray, setpoint: np.ndarray, frames: np.ndarray, drift: np.ndarray) -> None:
        """Keep the state in rows of the fleet's arrays (sim/physics.py steps them all at once)."""
        for name, row in (("pos", pos), ("vel", vel), ("setpoint", setpoint), ("frames", frames), ("drift", drift)):
            row[:] = getattr(self, name)
            setattr(self, name, row)

    @property
    def sp_velocity(self) -> np.ndarray | None:
        """ENU m/s of the last setpoint, if it set a velocity."""
        v = self.setpoint[0:3]
        return None if v[0] != v[0] else v

    @property
    def sp_position(self) -> np.ndarray | None:
        """ENU m of the last setpoint, if it set a position."""
        p = self.setpoint[3:6]
        return None if p[0] != p[0] else p

    @property
    def sp_time_s(self) -> float | None:
        t = self.setpoint[6]
        return None if t != t else float(t)

    @property
    def cruising(self) -> bool:
        """Armed and flying in OFFBOARD / GUIDED, neither taking off nor landing: the state in
        which the fleet (sim/physics.py) decides for it with the others at once."""
        return self.armed and self.airborne and self.takeoff_alt is None and self.profile.is_offboard(self.custom_mode)

    @property
    def offboard(self) -> bool:
        return self.profile.is_offboard(self.custom_mode)

    @property
    def mode_name(self) -> str:
        return self._mode_name

    def ready(self, t_s: float) -> bool:
        return t_s >= self.spec.ready_s

    def _event(self, text: str) -> None:
        self.events.append(text)

    def _set_mode(self, custom_mode: int) -> None:
        if custom_mode != self.custom_mode:
            self.custom_mode = custom_mode
            self._mode_name = self.profile.mode_name(custom_mode)
            self.heartbeat_now = True
            self._event(f"mode {self.mode_name}")

    def _default_params(self) -> dict[str, float]:
        if self.profile.name == "ardupilot":
            return {"SYSID_THISMAV": float(self.sysid), "MAV_SYSID": float(self.sysid), "ARMING_CHECK": 1.0,
                    "GUID_TIMEOUT": self.profile.setpoint_timeout_s, "WPNAV_SPEED": 500.0}
        return {"MAV_SYS_ID": float(self.sysid), "COM_OF_LOSS_T": self.profile.setpoint_timeout_s,
                "COM_DISARM_PRFLT": self.spec.disarm_on_ground_s, "MPC_XY_VEL_MAX": 12.0}

    # ------------------------------------------------------------ input

    def addressed(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.sysid) and target_component in (0, 1)

    def handle(self, msg: m.MAVLink_message, t_s: float, link: int) -> list[m.MAVLink_message]:
        """React to one message that arrived on ``link``; returns the replies for that link."""
        kind = msg.get_type()
        self.counters.by_type[kind] = self.counters.by_type.get(kind, 0) + 1
        handler = _HANDLERS.get(kind)
        if handler is None:
            return []
        return handler(self, msg, t_s, link)

    def _ack(self, msg: m.MAVLink_message, command: int, result: int) -> m.MAVLink_command_ack_message:
        # addressed to the sender (docs/clients.md: MAVSDK drops ACKs not targeted at 245/190)
        return m.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_command(self, msg, t_s: float, link: int) -> list:
        if not self.addressed(msg.target_system, msg.target_component):
            self.counters.wrong_target += 1
            return []
        self.counters.commands += 1
        cmd = msg.command
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        p5, p6, p7 = (msg.param5, msg.param6, msg.param7) if msg.get_type() == "COMMAND_LONG" else (msg.x, msg.y, msg.z)
        extra: list = []
        if cmd == MAV_CMD_COMPONENT_ARM_DISARM:
            result, extra = self._arm(p[0], p[1], t_s)
        elif cmd == MAV_CMD_DO_SET_MODE:
            result = self._request_mode(self.profile.decode_set_mode(p[1], p[2]), t_s)
        elif cmd == MAV_CMD_NAV_TAKEOFF:
            result = self._takeoff(p7)
        elif cmd == MAV_CMD_NAV_LAND:
            result = self._land()
        elif cmd == MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(p[0], p[1], t_s, link)
        elif cmd == MAV_CMD_REQUEST_MESSAGE:
            mid = _as_int(p[0])
            if mid in REQUESTABLE:
                result, extra = ACCEPTED, [self.build(mid, t_s)]
            else:
                result = DENIED
        elif cmd == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, extra = ACCEPTED, [self.build(AUTOPILOT_VERSION, t_s)]
        elif cmd == MAV_CMD_GET_HOME_POSITION:
            result, extra = ACCEPTED, [self.build(HOME_POSITION, t_s)]
        else:
            self.counters.unsupported += 1
            result = UNSUPPORTED
        return [self._ack(msg, cmd, result), *extra]

    def _arm(self, p1: float, p2: float, t_s: float) -> tuple[int, list]:
        force = _as_int(p2) in (FORCE_MAGIC, 2989)
        if p1 != p1:  # NaN
            return DENIED, []
        if p1 >= 0.5:
            if self.armed:
                return ACCEPTED, []
            if not self.ready(t_s) and not force:
                text = "PreArm: Need Position Estimate" if self.profile.name == "ardupilot" else "Preflight Fail: position estimate not ready"
                return FAILED, [m.MAVLink_statustext_message(4, text.encode(), 0, 0)]
            self.armed = True
            self.armed_on_ground_since = t_s if not self.airborne else None
            self.heartbeat_now = True
            self._event("armed")
            return ACCEPTED, []
        if not self.armed:
            return ACCEPTED, []
        if self.airborne and not force:
            return DENIED, []
        self._disarm("disarmed by command")
        return ACCEPTED, []

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.takeoff_alt = None
        self.armed_on_ground_since = None
        self.heartbeat_now = True
        self._event(why)

    def _request_mode(self, custom_mode: int | None, t_s: float) -> int:
        if custom_mode is None:
            return DENIED
        if self.profile.is_offboard(custom_mode) and self.profile.name == "px4":
            # PX4 needs a setpoint in the last ~0.5 s before it accepts OFFBOARD
            if self.last_setpoint_s is None or t_s - self.last_setpoint_s > 0.5:
                return TEMPORARILY_REJECTED
        if custom_mode == self.profile.modes[self.profile.land]:
            return self._land()
        self._set_mode(custom_mode)
        self.sp_stale = False
        return ACCEPTED

    def _takeoff(self, alt_param: float) -> int:
        if not self.armed:
            return DENIED
        if self.profile.name == "ardupilot":
            if not self.offboard:
                return FAILED
            if not math.isfinite(alt_param) or alt_param <= 0:
                return DENIED
            target = self.home[2] + alt_param  # relative to home
        else:
            target = self.home[2] + 2.5 if not math.isfinite(alt_param) else alt_param - self.home_geo[2] + self.home[2]
            if target <= self.home[2]:
                return DENIED
            self._set_mode(self.profile.modes["AUTO.TAKEOFF"])
        self.takeoff_alt = float(target)
        self.airborne = True
        self.armed_on_ground_since = None
        self._event(f"takeoff to {target - self.home[2]:.1f} m")
        return ACCEPTED

    def _land(self) -> int:
        self._set_mode(self.profile.modes[self.profile.land])
        self.takeoff_alt = None
        return ACCEPTED

    def _set_interval(self, p1: float, p2: float, t_s: float, link: int) -> int:
        mid = _as_int(p1)
        if mid not in STREAMABLE or p2 != p2:
            return DENIED
        self.streams[link].set_interval(self.index, mid, p2, t_s)
        return ACCEPTED

    def _on_set_mode(self, msg, t_s: float, link: int) -> list:
        if msg.target_system not in (0, self.sysid):
            self.counters.wrong_target += 1
            return []
        value = msg.custom_mode if msg.custom_mode in self.profile.modes.values() else None
        result = self._request_mode(value, t_s)
        return [self._ack(msg, 11, result)]

    def _on_setpoint(self, msg, t_s: float, link: int) -> list:
        if not self.addressed(msg.target_system, msg.target_component):
            self.counters.wrong_target += 1
            return []
        mask = msg.type_mask
        use_pos = (mask & 0x7) != 0x7
        use_vel = (mask & 0x38) != 0x38
        use_acc = (mask & 0x1C0) != 0x1C0 and not mask & 0x200  # 0x200: the acceleration fields are a force
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz)
        # every component finite (a NaN or an infinity makes the sum non-finite) and at most the limit
        if msg.coordinate_frame not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED) or not (use_pos or use_vel) \
                or not math.isfinite(sum(values)) or max(map(abs, values)) > MAX_ABS_SETPOINT:
            self.counters.setpoints_rejected += 1
            if self.counters.setpoints_rejected == 1:
                self.events.append(f"setpoint rejected (a NaN, a component over {MAX_ABS_SETPOINT:g}, or an unsupported frame); "
                                   "later ones are counted in the stats")
            return []
        self.sp_stale = False
        self.last_setpoint_s = t_s
        if self.takeoff_alt is not None and self.profile.name == "ardupilot":
            self._cancel_takeoff()
        # BODY_NED: this point mass keeps yaw 0, so body axes are the local NED axes; NED -> ENU
        nan = math.nan
        h = self.home
        row = np.full(SETPOINT_WIDTH, nan)
        if use_vel:
            row[0:3] = (msg.vy, msg.vx, -msg.vz)
        if use_pos:
            row[3:6] = (h[0] + msg.y, h[1] + msg.x, h[2] - msg.z)
        row[6] = t_s
        if use_acc:
            row[7:10] = (msg.afy, msg.afx, -msg.afz)
        delay = plant.delay_steps(self.spec.response.for_kind(use_pos), self.spec.frame_s) * self.spec.frame_s
        if delay > 0 or self.pending:
            row[6] = t_s + delay
            self.pending.append((t_s + delay, row))
        else:
            self.setpoint[:] = row
        if self.armed and self.offboard and (self.airborne or not self.profile.needs_takeoff):
            self.counters.setpoints_applied += 1
        else:
            self.counters.setpoints_ignored += 1
        return []

    def _cancel_takeoff(self) -> None:
        """ArduCopter: a position or velocity target switches GUIDED's takeoff to position /
        velocity control (ModeGuided::set_velaccel); a vehicle still on the ground stays
        there, and disarms 10 s later."""
        self.takeoff_alt = None
        self._event("takeoff cancelled by a position / velocity target")
        if self.pos[2] < self.home[2] + 0.1:
            self.airborne = False

    def take_due(self, t_s: float) -> None:
        """Put into effect the setpoints whose delay has passed by ``t_s``."""
        pending = self.pending
        while pending and pending[0][0] <= t_s + 1e-9:
            self.setpoint[:] = pending.popleft()[1]

    def _on_param_request_list(self, msg, t_s: float, link: int) -> list:
        if msg.target_system not in (0, self.sysid):
            return []
        return [self._param_value(k) for k in range(len(self.params))]

    def _on_param_request_read(self, msg, t_s: float, link: int) -> list:
        if msg.target_system not in (0, self.sysid):
            return []
        names = list(self.params)
        name = _param_name(msg.param_id)
        if msg.param_index >= 0:
            return [self._param_value(msg.param_index)] if msg.param_index < len(names) else []
        return [self._param_value(names.index(name))] if name in self.params else []

    def _on_param_set(self, msg, t_s: float, link: int) -> list:
        if msg.target_system not in (0, self.sysid):
            return []
        name = _param_name(msg.param_id)
        if name not in self.params or not math.isfinite(msg.param_value):
            return []
        self.params[name] = float(msg.param_value)
        return [self._param_value(list(self.params).index(name))]

    def _param_value(self, index: int) -> m.MAVLink_param_value_message:
        name = list(self.params)[index]
        return m.MAVLink_param_value_message(name.encode(), self.params[name], 9, len(self.params), index)

    def _on_ftp(self, msg, t_s: float, link: int) -> list:
        if msg.target_system not in (0, self.sysid):
            return []
        req = bytes(msg.payload)
        seq = int.from_bytes(req[0:2], "little")
        payload = bytearray(251)
        payload[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        payload[2] = req[2]  # session
        payload[3] = 129  # NAK
        payload[4] = 1  # size
        payload[5] = req[3]  # request opcode
        payload[12] = 10  # FileNotFound
        return [m.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(), list(payload))]

    def _on_mission_request_list(self, msg, t_s: float, link: int) -> list:
        if msg.target_system not in (0, self.sysid):
            return []
        return [m.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type)]

    def _on_request_data_stream(self, msg, t_s: float, link: int) -> list:
        if msg.target_system not in (0, self.sysid):
            return []
        for mid in DATA_STREAMS.get(msg.req_stream_id, ()):
            rate = msg.req_message_rate
            self.streams[link].set_interval(self.index, mid, 1e6 / rate if msg.start_stop and rate > 0 else -1, t_s)
        return []

    def _on_ping(self, msg, t_s: float, link: int) -> list:
        if msg.target_system != 0:
            return []  # a reply to someone
        return [m.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())]

    def _on_timesync(self, msg, t_s: float, link: int) -> list:
        if msg.tc1 != 0:
            return []
        return [m.MAVLink_timesync_message(int(round(t_s * 1e9)), msg.ts1)]  # boot time in ns, as PX4 and ArduPilot

    # ------------------------------------------------------------ physics

    def demand(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """What the autopilot flies from time ``t_s``: the setpoint in effect, or the climb,
        descent or stop it flies by itself; as (position, velocity, acceleration, whether
        the position counts) for the response (vehicle/response.py: step). Runs the
        setpoint-loss failsafe and ends a takeoff at its altitude. The fleet
        (sim/physics.py) asks this of every vehicle not cruising on fresh setpoints."""
        spec = self.spec
        target = np.zeros(3)
        setpoint = None  # the setpoint flown, if any
        timeout = self.profile.setpoint_timeout_s
        fresh = self.sp_time_s is not None and t_s - self.sp_time_s <= timeout + 1e-9
        if self.armed and self.offboard:
            self.frames[0] += 1
            if self.sp_time_s is not None and t_s - self.sp_time_s <= FRESH_S + 1e-9:
                self.frames[1] += 1
        if self.armed and self.offboard and self.sp_time_s is not None and not fresh and not self.sp_stale:
            self.sp_stale = True
            self.counters.failsafes += 1
            if self.profile.name == "px4":
                self._set_mode(self.profile.modes[self.profile.hold])
                self._event("offboard setpoints lost: Hold")
            else:
                self._event("guided setpoints lost: brake")
        if not self.armed:
            pass
        elif self.mode_name in ("LAND", "AUTO.LAND"):
            target[2] = -spec.land_speed_m_s
        elif self.takeoff_alt is not None:
            if self.pos[2] < self.takeoff_alt - 0.05:
                target[2] = min(spec.takeoff_speed_m_s, max(0.2, self.takeoff_alt - self.pos[2]))
            else:
                self.takeoff_alt = None
                self._event("takeoff complete")
                if self.mode_name == "AUTO.TAKEOFF":
                    self._set_mode(self.profile.modes["AUTO.LOITER"])
        elif self.offboard and fresh and (self.airborne or not self.profile.needs_takeoff):
            setpoint = self.setpoint
        if setpoint is None:
            return target, target, _NO_ACCEL, False
        # the velocity loop drives the estimate, v + b, to the demand: the vehicle flies the
        # demand less the drift's push (the autopilot's own modes hold exactly: no drift)
        r = setpoint[3:6]
        return r, setpoint[0:3] - self.drift, setpoint[7:10], bool(r[0] == r[0])

    def settle(self, t_s: float) -> None:
        """After the fleet moved: contact with the ground (landing, disarming after a
        landing or after 10 s armed there without a takeoff)."""
        ground = self.home[2]
        if self.pos[2] <= ground:
            self.pos[2] = ground
            self.vel[2] = max(self.vel[2], 0.0)
            if self.airborne and self.takeoff_alt is None and self.vel[2] <= 0.0:
                self.airborne = False
                self._event("landed")
                if self.mode_name in ("LAND", "AUTO.LAND"):
                    self._disarm("disarmed after landing")
        elif self.pos[2] > ground + 0.1:
            self.airborne = True
        if self.armed and not self.airborne and self.takeoff_alt is None:
            if self.armed_on_ground_since is None:
                self.armed_on_ground_since = t_s
            elif t_s - self.armed_on_ground_since >= self.spec.disarm_on_ground_s:
                self._disarm("disarmed: no takeoff")
        else:
            self.armed_on_ground_since = None

    # ------------------------------------------------------------ output

    def build(self, msg_id: int, t_s: float) -> m.MAVLink_message:
        """The message ``msg_id`` describing this vehicle at time ``t_s`` (a reply to a request)."""
        if msg_id == AUTOPILOT_VERSION:
            caps = 4 | 8 | 128 | 8192 | 2  # MISSION_INT, COMMAND_INT, SET_POSITION_TARGET_LOCAL_NED, MAVLINK2, PARAM_FLOAT
            version = (1 << 24) | (14 << 16) | 255 if self.profile.name == "px4" else (4 << 24) | (5 << 16) | 255
            return m.MAVLink_autopilot_version_message(caps, version, 0, 0, 0, list(SIMULATOR_CUSTOM_VERSION), [0] * 8, [0] * 8, 0, 0,
                                                       self.sysid)  # says it is the built-in simulator
        return self.describe(self.index, msg_id, t_s)


def _as_int(x: float) -> int | None:
    try:
        return int(x)
    except (ValueError, OverflowError, TypeError):
        return None


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00")[0]


_HANDLERS = {
    "COMMAND_LONG": Vehicle._on_command,
    "COMMAND_INT": Vehicle._on_command,
    "SET_MODE": Vehicle._on_set_mode,
    "SET_POSITION_TARGET_LOCAL_NED": Vehicle._on_setpoint,
    "PARAM_REQUEST_LIST": Vehicle._on_param_request_list,
    "PARAM_REQUEST_READ": Vehicle._on_param_request_read,
    "PARAM_SET": Vehicle._on_param_set,
    "FILE_TRANSFER_PROTOCOL": Vehicle._on_ftp,
    "MISSION_REQUEST_LIST": Vehicle._on_mission_request_list,
    "REQUEST_DATA_STREAM": Vehicle._on_request_data_stream,
    "PING": Vehicle._on_ping,
    "TIMESYNC": Vehicle._on_timesync,
}
