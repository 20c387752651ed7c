"""MAVLink messages <-> the small types the rest of bpe-mav uses (MAVSDK's translate pattern).

Only this module and the simulator's vehicle model read or build message fields.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bpe_mav.mavlink.autopilot import MAV_FRAME_LOCAL_NED, VELOCITY_ONLY_TYPE_MASK
from bpe_mav.mavlink.codec import MAV_COMP_ID_AUTOPILOT1, mavlink
from bpe_mav.mavlink.frames import EnuFrame, ned_floats
from bpe_mav.mavlink.position import SharedPosition


@dataclass(frozen=True, slots=True)
class PositionFix:
    """One GLOBAL_POSITION_INT in the shared frame.

    sysid: the vehicle. time_boot_ms: its autopilot time. enu_m: (3,) position about the
    shared origin. velocity_enu_m_s: (3,). relative_alt_m: height above its home.
    """

    sysid: int
    time_boot_ms: int
    enu_m: np.ndarray
    velocity_enu_m_s: np.ndarray
    relative_alt_m: float


def position_fix(msg: mavlink.MAVLink_global_position_int_message, frame: EnuFrame, fusion: SharedPosition) -> PositionFix:
    """GLOBAL_POSITION_INT (lat/lon 1e-7 deg, alt mm AMSL, v cm/s NED) -> PositionFix in
    ``frame``, its position fused by ``fusion`` with the vehicle's local one (mavlink/position.py)."""
    enu = frame.to_enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
    boot_ms = int(msg.time_boot_ms)
    p = fusion.on_global(boot_ms, enu, (msg.lat, msg.lon, msg.alt))
    vel = np.array((msg.vy * 0.01, msg.vx * 0.01, -msg.vz * 0.01))  # NED -> ENU
    return PositionFix(msg.get_srcSystem(), boot_ms, p, vel, msg.relative_alt * 1e-3)


def velocity_target(
    velocity_enu_m_s: np.ndarray, time_boot_ms: int, target_system: int
) -> mavlink.MAVLink_set_position_target_local_ned_message:
    """SET_POSITION_TARGET_LOCAL_NED, frame LOCAL_NED, velocity only (type_mask 0x0DC7).

    time_boot_ms carries the vehicle time of the state this command answers, which is
    what the simulator's lockstep waits for.
    """
    n, e, d = ned_floats(velocity_enu_m_s)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, MAV_COMP_ID_AUTOPILOT1, MAV_FRAME_LOCAL_NED,
        VELOCITY_ONLY_TYPE_MASK, 0.0, 0.0, 0.0, n, e, d, 0.0, 0.0, 0.0, 0.0, 0.0,
    )


POSITION_VELOCITY_ACCEL_TYPE_MASK = 0x0C00  # yaw and yaw rate ignored


def full_target(
    position_enu_m: np.ndarray, velocity_enu_m_s: np.ndarray, accel_enu_m_s2: np.ndarray, time_boot_ms: int,
    target_system: int,
) -> mavlink.MAVLink_set_position_target_local_ned_message:
    """SET_POSITION_TARGET_LOCAL_NED, frame LOCAL_NED, position + velocity + acceleration
    (type_mask 0x0C00, yaw and yaw rate ignored). The position is about the vehicle's own
    local origin (its EKF origin: home), given here in ENU; time_boot_ms as in velocity_target."""
    n, e, d = ned_floats(position_enu_m)
    vn, ve, vd = ned_floats(velocity_enu_m_s)
    an, ae, ad = ned_floats(accel_enu_m_s2)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, MAV_COMP_ID_AUTOPILOT1, MAV_FRAME_LOCAL_NED,
        POSITION_VELOCITY_ACCEL_TYPE_MASK, n, e, d, vn, ve, vd, an, ae, ad, 0.0, 0.0,
    )


def command_long(target_system: int, command: int, *params: float, confirmation: int = 0) -> mavlink.MAVLink_command_long_message:
    """COMMAND_LONG to the autopilot (compid 1); missing params are 0."""
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target_system, MAV_COMP_ID_AUTOPILOT1, command, confirmation, *p)


def is_finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)
