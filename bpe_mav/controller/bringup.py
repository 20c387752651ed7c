"""Taking a vehicle up, per autopilot profile: a state machine with the vehicle's state and
the autopilot's clock in, and the commands to send and the phase to enter out.

Phases: connect -> engage -> takeoff (ArduPilot) or climb (PX4) -> fly; a vehicle already
flying in GUIDED / OFFBOARD goes from connect straight to fly, and with --no-takeoff one
that is not goes to passive (never commanded).

- engage: PX4 only accepts OFFBOARD once setpoints flow, so it waits 0.6 s (the
  controller answers every position with a zero velocity meanwhile); then, a request a
  second at most: the offboard mode, arming (retried: ArduPilot refuses until its
  position estimate is ready), and ArduPilot's NAV_TAKEOFF.
- takeoff (ArduCopter): any target would cancel a takeoff still running, so nothing is
  sent until it is over: at the altitude and no longer climbing, for a second. A takeoff
  that did not start (still on the ground) is asked again every 3 s.
- climb (PX4): the controller climbs with velocity targets until 0.3 m below the altitude.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from bpe_mav.errors import BpeMavError
from bpe_mav.mavlink.autopilot import AutopilotProfile

MAV_CMD_NAV_TAKEOFF, MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM = 22, 176, 400
PX4_SETPOINTS_FIRST_S = 0.6
REQUEST_EVERY_S = 1.0
TAKEOFF_AGAIN_S = 3.0
TAKEOFF_DONE_M = 0.2  # ArduCopter's takeoff is taken as over this close to the altitude, settled
SETTLED_S = 1.0
CLIMB_DONE_M = 0.3
AIRBORNE_M = 0.5  # above home: flying


class Phase(StrEnum):
    """Where a controller is with its vehicle (the module docstring; hold: after a separation
    breach; passive: not commanding, the vehicle someone else's). Recorded and logged by name."""

    CONNECT = "connect"
    ENGAGE = "engage"
    TAKEOFF = "takeoff"
    CLIMB = "climb"
    FLY = "fly"
    HOLD = "hold"
    PASSIVE = "passive"


class BringUpError(BpeMavError, RuntimeError):
    """The autopilot refused to be taken up (arming, mode, takeoff)."""


@dataclass(frozen=True, slots=True)
class VehicleState:
    """What the bring-up reads of the vehicle: its mode and arming (HEARTBEAT), its height
    above home and its altitude and climb rate in the shared frame (GLOBAL_POSITION_INT)."""

    custom_mode: int
    armed: bool
    relative_alt_m: float
    z_m: float
    vz_m_s: float


@dataclass(frozen=True, slots=True)
class Command:
    """A COMMAND_LONG to send: the MAV_CMD and its parameters."""

    command: int
    params: tuple[float, ...]


_UNDER_WAY = frozenset((Phase.CONNECT, Phase.ENGAGE, Phase.TAKEOFF, Phase.CLIMB))  # the phases BringUp.step acts in


class BringUp:
    """The phase and its timers; ``altitude_m``: the formation's altitude (shared frame);
    ``profile``: the autopilot's, set once its HEARTBEAT said which (None until then)."""

    def __init__(self, profile: AutopilotProfile | None, *, altitude_m: float, arm_timeout_s: float, takeoff: bool) -> None:
        self.profile, self.altitude_m, self.arm_timeout_s, self.takeoff = profile, altitude_m, arm_timeout_s, takeoff
        self.phase: Phase = Phase.CONNECT
        self.since = 0.0  # autopilot seconds when the phase began
        self.last_request = -1e9  # autopilot seconds of the last request
        self.settled_since: float | None = None

    @property
    def under_way(self) -> bool:
        """Whether ``step`` has anything to do: in any other phase it gives no command and no new phase."""
        return self.phase in _UNDER_WAY

    def entered(self, phase: Phase, now: float) -> None:
        """The controller entered ``phase`` at ``now`` (this machine's choice, or its own:
        passive when a pilot takes over, hold on a separation breach)."""
        self.phase, self.since = phase, now

    def step(self, now: float, v: VehicleState, acks: dict[int, int]) -> tuple[list[Command], Phase | None]:
        """The commands due at ``now`` (autopilot seconds) and the phase to enter (None:
        stay). Raises BringUpError when the vehicle was not in offboard mode and armed
        within the arm timeout (``acks``: the last COMMAND_ACK result per command)."""
        prof, phase = self.profile, self.phase
        assert prof is not None, "the autopilot is known before its bring-up"
        offboard = prof.is_offboard(v.custom_mode)
        airborne = v.relative_alt_m > AIRBORNE_M
        if phase == Phase.CONNECT:
            if v.armed and offboard and airborne:
                return [], Phase.FLY
            return [], Phase.ENGAGE if self.takeoff else Phase.PASSIVE
        if phase == Phase.ENGAGE:
            if now - self.since > self.arm_timeout_s:
                raise BringUpError(f"could not switch to {prof.offboard} and arm within {self.arm_timeout_s:.0f} s "
                                   f"(last ACK results {acks})")
            if prof.name == "px4" and now - self.since < PX4_SETPOINTS_FIRST_S:
                return [], None
            if now - self.last_request < REQUEST_EVERY_S:
                return [], None
            self.last_request = now
            if not offboard:
                return [Command(MAV_CMD_DO_SET_MODE, prof.set_mode_params(prof.offboard, armed=v.armed))], None
            if not v.armed:
                return [Command(MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))], None
            if airborne:
                return [], Phase.FLY
            if prof.needs_takeoff:
                return [self._takeoff()], Phase.TAKEOFF
            return [], Phase.CLIMB
        if phase not in (Phase.TAKEOFF, Phase.CLIMB):
            return [], None
        if not v.armed:
            return [], Phase.ENGAGE
        if phase == Phase.CLIMB:
            return [], Phase.FLY if v.z_m >= self.altitude_m - CLIMB_DONE_M else None
        out: list[Command] = []
        nxt: Phase | None = None
        if not (v.z_m >= self.altitude_m - TAKEOFF_DONE_M and abs(v.vz_m_s) < 0.1):
            self.settled_since = None
        elif self.settled_since is None:
            self.settled_since = now
        elif now - self.settled_since >= SETTLED_S:
            nxt = Phase.FLY
        if now - self.last_request > TAKEOFF_AGAIN_S and v.relative_alt_m < 0.2:
            self.last_request = now
            out.append(self._takeoff())
        return out, nxt

    def _takeoff(self) -> Command:
        return Command(MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, float("nan"), 0.0, 0.0, self.altitude_m))
