"""What every vehicle streams, for the whole fleet at once: schedules and payloads.

``Streams`` holds the message intervals of one link of every vehicle (MAV_CMD_SET_-
MESSAGE_INTERVAL semantics) as (vehicles x messages) arrays, and tells which messages
are due in a frame with a handful of array operations. ``payloads`` packs the due
message for many vehicles at once into the wire layout of bpe_mav.mavlink.bulk; the
same function, for one row, answers MAV_CMD_REQUEST_MESSAGE, so a message's content is
defined in one place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bpe_mav.mavlink.autopilot import MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAV_MODE_FLAG_SAFETY_ARMED
from bpe_mav.mavlink.bulk import wire_dtype
from bpe_mav.mavlink.codec import mavlink

# MAVLink ids of the streams a vehicle can send, in the order they go out in a frame:
# HEARTBEAT and SYSTEM_TIME first, so a fresh client can time the positions at once; the
# local position before the global one (a controller steps on GLOBAL_POSITION_INT).
HEARTBEAT, SYS_STATUS, SYSTEM_TIME = 0, 1, 2
GPS_RAW_INT, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT = 24, 30, 32, 33
VFR_HUD, HOME_POSITION, EXTENDED_SYS_STATE = 74, 242, 245
STREAMABLE = (HEARTBEAT, SYSTEM_TIME, SYS_STATUS, EXTENDED_SYS_STATE, ATTITUDE, GPS_RAW_INT, VFR_HUD,
              HOME_POSITION, LOCAL_POSITION_NED, GLOBAL_POSITION_INT)
COLUMN = {mid: k for k, mid in enumerate(STREAMABLE)}

# SYS_STATUS sensor bits (docs/clients.md): gyro, accel, mag, baro, GPS, RC, pre-arm check; geofence in health
SENSORS = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x10000 | 0x10000000
PREARM_BIT, GEOFENCE_BIT = 0x10000000, 0x100000
MAV_LANDED_STATE_ON_GROUND, MAV_LANDED_STATE_IN_AIR, MAV_LANDED_STATE_TAKEOFF, MAV_LANDED_STATE_LANDING = 1, 2, 3, 4


class Streams:
    """Message intervals of one link of every vehicle, quantised to the simulator's frames.

    rates_hz: the default rate of each stream (absent: off). phases: (n,) in [0, 1): every
    stream slower than 25 Hz (HEARTBEAT and SYSTEM_TIME aside) starts that share of its
    interval late, so that many vehicles do not all send their 1 Hz and 5 Hz messages in
    the same frame (real autopilot instances are not in phase either).
    """

    def __init__(self, rates_hz: dict[int, float], phases: np.ndarray) -> None:
        n, k = len(phases), len(STREAMABLE)
        self.default_s = np.full(k, np.inf)
        for mid, hz in rates_hz.items():
            self.default_s[COLUMN[mid]] = 1.0 / hz
        self.interval_s = np.tile(self.default_s, (n, 1))  # inf: off
        slow = np.isfinite(self.default_s) & (self.default_s > 0.04)
        slow[[COLUMN[HEARTBEAT], COLUMN[SYSTEM_TIME]]] = False  # a client needs both before it can act
        self.next_s = np.where(slow, np.asarray(phases, float)[:, None] * np.where(slow, self.default_s, 0.0), 0.0)
        self.next_s[~np.isfinite(self.interval_s)] = np.inf

    def due(self, now_s: float) -> np.ndarray:
        """(n, messages) bool: what each vehicle sends now; advances the schedule."""
        due = self.next_s <= now_s + 1e-9
        nxt = np.where(due, self.next_s + self.interval_s, self.next_s)
        late = due & (nxt <= now_s + 1e-9)  # an interval shorter than a frame: once per frame
        nxt[late] = now_s + self.interval_s[late]
        self.next_s = nxt
        return due

    def set_interval(self, index: int, msg_id: int, interval_us: float, now_s: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for vehicle ``index``: -1 disables, 0 restores the default."""
        k = COLUMN[msg_id]
        if interval_us < 0:
            interval = np.inf
        elif interval_us == 0:
            interval = self.default_s[k]
        else:
            interval = interval_us * 1e-6
        self.interval_s[index, k] = interval
        self.next_s[index, k] = now_s if math.isfinite(interval) else np.inf

    def enabled(self, index: int, msg_id: int) -> bool:
        return bool(np.isfinite(self.interval_s[index, COLUMN[msg_id]]))


@dataclass(frozen=True, slots=True)
class Fleet:
    """The state the messages describe, at one instant (ENU metres about the scenario origin)."""

    t_s: float
    epoch_unix_us: int
    pos: np.ndarray  # (n, 3)
    vel: np.ndarray  # (n, 3)
    homes: np.ndarray  # (n, 3)
    geo: np.ndarray  # (n, 3) lat_deg, lon_deg, alt_m of pos
    home_geo: np.ndarray  # (n, 3) of homes
    ready_s: np.ndarray  # (n,) when each may arm
    vehicles: list  # sim.vehicle.Vehicle: mode, armed, landed state
    clock_offset_us: np.ndarray | None = None  # (n,) added to each vehicle's Unix time (SYSTEM_TIME), or None


def payloads(msg_id: int, fleet: Fleet, rows: np.ndarray) -> np.ndarray:
    """Message ``msg_id`` of vehicles ``rows``, as an array of ``wire_dtype(msg_id)``.

    Positions and velocities follow the autopilots' conventions: GLOBAL_POSITION_INT in
    1e-7 degrees, mm and cm/s; LOCAL_POSITION_NED about the vehicle's own home in NED.
    """
    out = np.zeros(len(rows), dtype=wire_dtype(msg_id))
    t = fleet.t_s
    boot_ms = int(round(t * 1000)) & 0xFFFFFFFF
    unix_us = fleet.epoch_unix_us + int(round(t * 1e6))
    if msg_id in (GLOBAL_POSITION_INT, LOCAL_POSITION_NED, GPS_RAW_INT, VFR_HUD):
        ve, vn, vu = fleet.vel[rows].T
        geo = fleet.geo[rows]
    if msg_id == GLOBAL_POSITION_INT:
        out["time_boot_ms"] = boot_ms
        out["lat"] = np.round(geo[:, 0] * 1e7)
        out["lon"] = np.round(geo[:, 1] * 1e7)
        out["alt"] = np.round(geo[:, 2] * 1000)
        out["relative_alt"] = np.round((fleet.pos[rows, 2] - fleet.homes[rows, 2]) * 1000)
        for name, v in (("vx", vn), ("vy", ve), ("vz", -vu)):
            out[name] = np.clip(np.round(v * 100), -32768, 32767)
    elif msg_id == LOCAL_POSITION_NED:
        rel = fleet.pos[rows] - fleet.homes[rows]
        out["time_boot_ms"] = boot_ms
        out["x"], out["y"], out["z"] = rel[:, 1], rel[:, 0], -rel[:, 2]
        out["vx"], out["vy"], out["vz"] = vn, ve, -vu
    elif msg_id == HEARTBEAT:
        vs = [fleet.vehicles[r] for r in rows]
        armed = np.array([v.armed for v in vs], dtype=bool)
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | np.where(armed, MAV_MODE_FLAG_SAFETY_ARMED, 0)
        if vs and vs[0].profile.name == "ardupilot":
            base |= 80 | np.array([8 if v.offboard else 0 for v in vs])  # stabilize + manual input flags, guided
        out["custom_mode"] = [v.custom_mode for v in vs]
        out["type"] = 2  # quadrotor
        out["autopilot"] = vs[0].profile.autopilot if vs else 0
        out["base_mode"] = base
        out["system_status"] = np.where(armed, 4, 3)  # active, standby
        out["mavlink_version"] = 3
    elif msg_id == SYSTEM_TIME:
        out["time_unix_usec"] = unix_us if fleet.clock_offset_us is None else unix_us + fleet.clock_offset_us[rows]
        out["time_boot_ms"] = boot_ms
    elif msg_id == SYS_STATUS:
        ready = t >= fleet.ready_s[rows]
        out["onboard_control_sensors_present"] = SENSORS
        out["onboard_control_sensors_enabled"] = SENSORS
        out["onboard_control_sensors_health"] = np.where(ready, SENSORS | GEOFENCE_BIT, (SENSORS | GEOFENCE_BIT) & ~PREARM_BIT)
        out["load"] = 100
        out["voltage_battery"] = 12600
        out["current_battery"] = -1
        out["battery_remaining"] = 100
    elif msg_id == EXTENDED_SYS_STATE:
        out["landed_state"] = [_landed_state(fleet.vehicles[r]) for r in rows]
    elif msg_id == ATTITUDE:
        out["time_boot_ms"] = boot_ms  # the point mass keeps level, yaw 0
    elif msg_id == GPS_RAW_INT:
        out["time_usec"] = unix_us
        out["fix_type"] = 3
        out["lat"] = np.round(geo[:, 0] * 1e7)
        out["lon"] = np.round(geo[:, 1] * 1e7)
        out["alt"] = np.round(geo[:, 2] * 1000)
        out["eph"], out["epv"] = 80, 120
        out["vel"] = np.round(np.hypot(vn, ve) * 100)
        out["satellites_visible"] = 12
    elif msg_id == VFR_HUD:
        out["groundspeed"] = np.hypot(vn, ve)
        out["alt"] = geo[:, 2]
        out["climb"] = vu
        out["throttle"] = [50 if fleet.vehicles[r].armed else 0 for r in rows]
    elif msg_id == HOME_POSITION:
        home = fleet.home_geo[rows]
        out["latitude"] = np.round(home[:, 0] * 1e7)
        out["longitude"] = np.round(home[:, 1] * 1e7)
        out["altitude"] = np.round(home[:, 2] * 1000)
        out["q"] = (1.0, 0.0, 0.0, 0.0)
        out["time_usec"] = unix_us
    else:
        raise KeyError(msg_id)
    return out


def _landed_state(v) -> int:
    if v.takeoff_alt is not None:
        return MAV_LANDED_STATE_TAKEOFF
    if v.mode_name in ("LAND", "AUTO.LAND") and v.airborne:
        return MAV_LANDED_STATE_LANDING
    return MAV_LANDED_STATE_IN_AIR if v.airborne else MAV_LANDED_STATE_ON_GROUND


def message(msg_id: int, payload: np.ndarray) -> mavlink.MAVLink_message:
    """One payload row as a pymavlink message (for replies, signing and recording)."""
    cls = mavlink.mavlink_map[msg_id]
    values = payload.item()
    args = []
    for name in cls.fieldnames:
        v = values[cls.ordered_fieldnames.index(name)]
        args.append(v.tolist() if isinstance(v, np.ndarray) else v)
    return cls(*args)
