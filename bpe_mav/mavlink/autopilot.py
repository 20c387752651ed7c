"""Autopilot profiles: how PX4 and ArduPilot Copter encode modes and take offboard control.

Facts from docs/autopilots.md and docs/clients.md (observed on ArduCopter and PX4 SITL):

- ArduPilot (MAV_AUTOPILOT 3): custom_mode is the mode number; STABILIZE 0, GUIDED 4,
  LOITER 5, LAND 9, BRAKE 17. Set with MAV_CMD_DO_SET_MODE(1, mode). Streams are off
  until requested; arming needs a position estimate; velocity targets need a takeoff.
- PX4 (MAV_AUTOPILOT 12): custom_mode = main << 16 | sub << 24; OFFBOARD main 6,
  Hold (AUTO.LOITER) main 4 sub 3. Set with DO_SET_MODE(1 | 128 if armed, main, sub).
  Setpoints must flow before OFFBOARD is accepted.
"""

from __future__ import annotations

from dataclasses import dataclass

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128

# SET_POSITION_TARGET_LOCAL_NED type_mask: ignore position (1|2|4), acceleration
# (64|128|256), yaw (1024) and yaw rate (2048): 0x0DC7 = 3527, velocity only.
VELOCITY_ONLY_TYPE_MASK = 0x0DC7
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8

ARDUPILOT_MODES = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
    "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15, "POSHOLD": 16,
    "BRAKE": 17, "THROW": 18, "AVOID_ADSB": 19, "GUIDED_NOGPS": 20, "SMART_RTL": 21,
}


def px4_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode from main and sub mode."""
    return (main << 16) | (sub << 24)


PX4_MODES = {
    "MANUAL": px4_mode(1), "ALTCTL": px4_mode(2), "POSCTL": px4_mode(3),
    "AUTO.READY": px4_mode(4, 1), "AUTO.TAKEOFF": px4_mode(4, 2), "AUTO.LOITER": px4_mode(4, 3),
    "AUTO.MISSION": px4_mode(4, 4), "AUTO.RTL": px4_mode(4, 5), "AUTO.LAND": px4_mode(4, 6),
    "OFFBOARD": px4_mode(6), "STABILIZED": px4_mode(7),
}


@dataclass(frozen=True, slots=True)
class AutopilotProfile:
    """What differs between autopilots on the link.

    name: "px4" or "ardupilot". autopilot: HEARTBEAT.autopilot value. modes: name ->
    custom_mode. offboard / hold / land / boot: mode names. streams_by_default: whether
    position streams flow without being asked. needs_takeoff: whether velocity
    targets are ignored until a takeoff command. setpoint_timeout_s: how long the last
    velocity target is kept (PX4 COM_OF_LOSS_T 1 s; ArduPilot GUID_TIMEOUT 3 s).
    """

    name: str
    autopilot: int
    modes: dict[str, int]
    offboard: str
    hold: str
    land: str
    boot: str
    streams_by_default: bool
    needs_takeoff: bool
    setpoint_timeout_s: float

    def mode_name(self, custom_mode: int) -> str:
        for name, value in self.modes.items():
            if value == custom_mode:
                return name
        return f"UNKNOWN({custom_mode})"

    def is_offboard(self, custom_mode: int) -> bool:
        return custom_mode == self.modes[self.offboard]

    def set_mode_params(self, mode: str, *, armed: bool = False) -> tuple[float, float, float]:
        """MAV_CMD_DO_SET_MODE params 1-3 for a named mode."""
        base = float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0))
        value = self.modes[mode]
        if self.name == "px4":
            return base, float((value >> 16) & 0xFF), float((value >> 24) & 0xFF)
        return base, float(value), 0.0

    def decode_set_mode(self, p2: float, p3: float) -> int | None:
        """custom_mode requested by DO_SET_MODE params 2-3, or None if not a known mode."""
        try:
            main, sub = int(p2), int(p3 if p3 == p3 else 0)  # NaN -> 0
        except (ValueError, OverflowError):
            return None
        value = px4_mode(main, sub) if self.name == "px4" else main
        return value if value in self.modes.values() else None


PX4 = AutopilotProfile(
    name="px4", autopilot=MAV_AUTOPILOT_PX4, modes=PX4_MODES, offboard="OFFBOARD",
    hold="AUTO.LOITER", land="AUTO.LAND", boot="AUTO.LOITER", streams_by_default=True,
    needs_takeoff=False, setpoint_timeout_s=1.0,
)
ARDUPILOT = AutopilotProfile(
    name="ardupilot", autopilot=MAV_AUTOPILOT_ARDUPILOTMEGA, modes=ARDUPILOT_MODES, offboard="GUIDED",
    hold="BRAKE", land="LAND", boot="STABILIZE", streams_by_default=False,
    needs_takeoff=True, setpoint_timeout_s=3.0,
)
PROFILES = {"px4": PX4, "ardupilot": ARDUPILOT}


def profile_for(autopilot: int) -> AutopilotProfile | None:
    """The profile matching a HEARTBEAT.autopilot value, if any."""
    return {MAV_AUTOPILOT_PX4: PX4, MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUPILOT}.get(autopilot)


# The built-in simulator says what it is in AUTOPILOT_VERSION.flight_custom_version, where
# real firmware puts the first 8 bytes of its git hash (PX4, ArduPilot): a controller flies
# the scenario's [vehicle] response against it and the identified response of the
# autopilot on real firmware (controller/core.py).
SIMULATOR_CUSTOM_VERSION = b"bpe-sim\x00"


def is_simulator(autopilot_version) -> bool:
    """Whether an AUTOPILOT_VERSION message comes from the built-in simulator."""
    return bytes(autopilot_version.flight_custom_version) == SIMULATOR_CUSTOM_VERSION
