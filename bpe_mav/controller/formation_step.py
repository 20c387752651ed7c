"""One vehicle's formation step: from its position and bearings to the target it is sent.

The law (controller/law.py: eq. ui with p*_ij at the bearings' times and the exact desired
increment as feedforward), then the command path the vehicle's response calls for
(vehicle/command.py): velocity targets, or position + velocity + acceleration targets
about the reference rho = p*_i + sigma, led by the response's lag, with the bearing
feedback faded in, the tracking correction and the velocity estimate's drift
compensated; and the holds (before the mission, after a breach). No I/O: it is given
the vehicle's fixes and its local frame, and says what to send; what it has to report
goes to ``report`` (the controller's events).
"""

from __future__ import annotations

import dataclasses
import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from bpe_mav.controller.law import Law, LawInput, LawStep
from bpe_mav.vehicle import response as plant
from bpe_mav.vehicle.command import (FADE_IN_S, POSITION, PositionReference, TrackingCorrection, choose, feedback_weight,
                                      formation_gain, tracking_gain)
from bpe_mav.vehicle.drift import VelocityDrift, compensation
from bpe_mav.scenario import Scenario
from bpe_mav.mavlink.position import SharedPosition
from bpe_mav.mavlink.translate import full_target, velocity_target

TRACK_STEPS = 64  # own positions kept to pair with late neighbour fixes (over a second at 50 Hz)
ALTITUDE_GAIN = 1.0  # 1/s, vertical hold of 2-D formations
HOLD_REACH_M = 5.0  # before mission start, a vehicle this close to its initial position holds there


@dataclass(frozen=True, slots=True)
class Target:
    """What one SET_POSITION_TARGET_LOCAL_NED asks for, in the shared ENU frame: a velocity,
    and with the position command path a position and an acceleration."""

    velocity: np.ndarray
    position: np.ndarray | None = None
    acceleration: np.ndarray | None = None


class FormationStep:
    """The formation step of vehicle ``index``: ``configure`` it once the vehicle's response
    is known, then at every own position of the mission give the law its ``law_input`` and
    ``finish`` with what it says (``hold`` before the mission)."""

    def __init__(self, scenario: Scenario, index: int, *, command: str, stamp_bearings: bool,
                 report: Callable[[str, int], None]) -> None:
        self.scenario, self.index, self.sysid = scenario, index, index + 1
        self.motion = scenario.motion()
        self.graph = scenario.graph()
        self.dt = 1.0 / scenario.control.rate_hz
        self.report = report
        self.command_path = command  # "auto" is resolved with the response
        self.response: plant.ResponseModel | None = None  # known once the autopilot is (configure)
        self.response_lead_s = 0.0
        self.fade_in_s = 0.0  # the bearing feedback's fade-in on the position path (command.py)
        # the position path's reference p*_i + sigma (command.py; None: it (re)starts at the
        # next step, where the vehicle is) and the mission time of its latest step
        self.reference: PositionReference | None = None
        self.reference_t: float | None = None
        self.law = Law(self.motion, index, kp=scenario.control.kp, dt_s=self.dt, max_speed_m_s=scenario.control.max_speed_m_s,
                       stamp_bearings=stamp_bearings)  # its gain capped once the response is known
        self.hold_enu: np.ndarray | None = None  # the point held before the mission and after a breach
        self.drift = VelocityDrift()  # the autopilot's velocity estimate against its position's (vehicle/drift.py)
        # shared -> local frame offset frozen when the reference (or the hold) starts: the fused
        # offset keeps converging, and following it would move the vehicle by its corrections
        self.ref_offset: np.ndarray | None = None
        self.no_local_reported = False
        self.track: deque[tuple[float, np.ndarray]] = deque(maxlen=TRACK_STEPS)  # own (mission time, position)
        self.saturated = False
        self.steps = 0
        self.saturated_steps = 0

    def configure(self, model: plant.ResponseModel, lead_s: float | None) -> None:
        """The vehicle's response model and the command lead (None: the response's phase lag):
        the command path, its lead, the fade-in and the gain capped against the lag."""
        self.response = model
        self.command_path = choose(self.command_path, model.ideal)
        lead = lead_s if lead_s is not None else plant.command_lead_s(model, self.scenario.desired.rotation_rate_rad_s, self.dt)
        self.response_lead_s = lead if self.command_path == POSITION else 0.0
        self.fade_in_s = 0.0 if model.ideal else FADE_IN_S
        kp = self.scenario.control.kp
        if self.command_path == POSITION and not model.ideal:
            self.law = dataclasses.replace(self.law, kp=formation_gain(kp, self.graph, self.motion, lead))
        self.report(f"flying {self.command_path} targets for the {model.name} response"
                    + (f", led {lead:.3f} s" if self.command_path == POSITION else "")
                    + (f", gain k_p {self.law.kp:.3g} (the scenario's {kp:g}, capped against the lag)" if self.law.kp < kp else ""),
                    logging.INFO)

    # ------------------------------------------------------------ the step

    def law_input(self, t: float, bearings: list, lead_s: float) -> LawInput:
        """What the law (controller/law.py: step_laws) is given for the step at mission time
        ``t`` with the bearings of this step; ``lead_s``: the measured lag of the link."""
        return LawInput(t, bearings, lead_s, self.response_lead_s)

    def finish(self, t: float, p_i: np.ndarray, fix: Any, law: LawStep, lead_s: float, local: SharedPosition) -> Target:
        """The target for own position ``p_i`` (scenario frame; ``fix`` its PositionFix) at
        mission time ``t``, from the law's output for ``law_input``; ``local``: the
        vehicle's local frame as fused (mavlink/position.py)."""
        self.hold_enu = None
        v, feedforward = law.velocity, law.feedforward
        self.steps += 1
        self.saturated_steps += int(law.saturated)
        if law.saturated != self.saturated:
            self.saturated = law.saturated
            self.report(f"speed limit {'reached: command saturated' if self.saturated else 'no longer reached'}", logging.DEBUG)
        if self.command_path == POSITION:
            v = feedforward + feedback_weight(t, self.fade_in_s) * (v - feedforward)  # faded in from mission start
            return self._position_target(t, p_i - law.desired, v, feedforward, law.desired_lead, fix, lead_s, local)
        return Target(self.to_enu_velocity(v, fix))

    def _position_target(self, t: float, p_tilde: np.ndarray, v: np.ndarray, feedforward: np.ndarray, p_lead: np.ndarray,
                         fix: Any, lead_s: float, local: SharedPosition) -> Target:
        """Position + velocity + acceleration targets (vehicle/command.py) for the law's velocity
        ``v``; p_tilde: p_i - p*_i now (where a new reference starts); p_lead: p*_i one period
        before, at and one period after t + lead."""
        dt = self.dt
        if local.samples == 0:
            self._no_local()
            self.reference = None  # started once the local frame is known, from a fused position
            return Target(self.to_enu_velocity(v, fix))
        ref, last = self.reference, self.reference_t
        if ref is None or last is None or not 0 < t - last <= 1.0:
            assert self.response is not None  # configured with the autopilot
            ref = self.reference = PositionReference(None if self.response.ideal else TrackingCorrection(
                self.motion, start_s=self.fade_in_s, gain=tracking_gain(self.response.drift.rms_m_s)))
            self.ref_offset = None  # (re)start the reference where the vehicle is
            step = 0.0
        else:
            step = t - last
        self.reference_t = t
        a_star = (p_lead[2] - 2 * p_lead[1] + p_lead[0]) / (dt * dt)
        ff_lead = (p_lead[2] - p_lead[1]) / dt
        r, u, a = ref.targets(t, p_tilde, v - feedforward, step, p_lead[1], ff_lead, a_star, lead_s + self.response_lead_s)
        return Target(self._pad(u), self.scenario.to_enu(r), self._pad(a))

    def record(self, t: float, fix: Any, p_i: np.ndarray, law: LawStep, target: Target, lead_s: float, bearings: list,
               stale: list[int]) -> dict[str, Any]:
        """The /controller/step record of a step (record/schemas.py: STEP)."""
        position = self.command_path == POSITION
        ref = self.reference
        return {
            "t_s": t, "time_boot_ms": fix.time_boot_ms, "position_m": p_i.tolist(),
            "desired_position_m": law.desired.tolist(), "feedforward_m_s": law.feedforward.tolist(),
            "command_enu_m_s": target.velocity.tolist(), "saturated": law.saturated, "command_lead_s": lead_s,
            "target_enu_m": None if target.position is None else target.position.tolist(),
            "response_lead_s": self.response_lead_s,
            "velocity_drift_enu_m_s": None if (d := self.drift.drift()) is None or not position else d.tolist(),
            "sigma_m": None if ref is None or ref.sigma is None or not position else ref.sigma.tolist(),
            "tracking_m": None if ref is None or ref.tracking_m is None or not position else ref.tracking_m.tolist(),
            "bearing_vehicle": [b.index + 1 for b in bearings], "bearing_g": [x for b in bearings for x in b.g.tolist()],
            "bearing_age_s": [b.age_s for b in bearings],
            "stale": [j + 1 for j in stale],
        }

    def on_local(self, boot_s: float, local: SharedPosition) -> None:
        """The vehicle's LOCAL_POSITION_NED, fused: its velocity estimate's drift (the position path adds it)."""
        if self.command_path == POSITION:
            est = local.local
            assert est is not None  # just fused
            self.drift.update(boot_s, est[1], est[2])

    # ------------------------------------------------------------ what goes out

    def setpoint(self, target: Target, boot_ms: int, local: SharedPosition, own_fix: Any):
        """The SET_POSITION_TARGET_LOCAL_NED for a target: positions go out in the vehicle's own
        LOCAL_NED frame (its EKF origin), placed from the shared frame with the offset that
        position fusion measured (mavlink/position.py); without a local position stream,
        the velocity alone."""
        if target.position is None:
            return velocity_target(target.velocity, boot_ms, self.sysid)
        if local.samples == 0:  # a hold before the local frame is known
            self._no_local()
            v = target.velocity.copy()
            if own_fix is not None:
                v[2] = ALTITUDE_GAIN * (target.position[2] - own_fix.enu_m[2])
            return velocity_target(v, boot_ms, self.sysid)
        if self.ref_offset is None:
            self.ref_offset = local.offset
        acc = target.acceleration if target.acceleration is not None else np.zeros(3)
        assert self.response is not None  # known before any position target
        dv, da = compensation(self.drift.drift(), self.drift.rate(), self.response.drift.gain)  # the position moves at v - gain x b
        return full_target(target.position - self.ref_offset, target.velocity + dv, acc + da, boot_ms, self.sysid)

    def hold(self, fix: Any, *, before_start: bool = False) -> Target:
        """Hold where the vehicle is (2-D: at the formation's altitude). With the position
        path as a position (PX4's velocity estimate wanders by 0.3-0.5 m/s: a vehicle held with
        zero velocity drifted metres), else with zero velocity. Before the mission starts
        the hold is the vehicle's initial position when that is within HOLD_REACH_M, so
        that the mission starts from the scenario's initial conditions: real PX4 SIH
        vehicles, climbing above their homes, came up 1.3 m off on average (the EKF's drift)
        and two came within 0.02 m of each other in the first seconds."""
        if self.command_path != POSITION:
            out = np.zeros(3)
            if self.scenario.dimension == 2:
                out[2] = ALTITUDE_GAIN * (self.scenario.site.altitude_m - fix.enu_m[2])
            return Target(out)
        if self.hold_enu is None:
            self.ref_offset = None
            self.hold_enu = np.array(fix.enu_m, dtype=float)
            if before_start:
                start = self.scenario.to_enu(self.scenario.initial_positions())[self.index]
                if float(np.linalg.norm(start[:2] - self.hold_enu[:2])) <= HOLD_REACH_M:
                    self.hold_enu = np.array(start, dtype=float)
            if self.scenario.dimension == 2:
                self.hold_enu[2] = self.scenario.site.altitude_m
        self.reference = None  # the reference restarts where the vehicle is when the mission (re)starts
        return Target(np.zeros(3), self.hold_enu.copy(), np.zeros(3))

    def stop(self, own_fix: Any, local: SharedPosition):
        """The last setpoint when the controller stops: hold at once rather than coast on the
        last velocity until the autopilot's timeout."""
        if self.response is not None and self.command_path == POSITION:
            self.hold_enu = None
            return self.setpoint(self.hold(own_fix), own_fix.time_boot_ms, local, own_fix)
        return velocity_target(np.zeros(3), own_fix.time_boot_ms, self.sysid)

    def to_enu_velocity(self, v: np.ndarray, fix: Any) -> np.ndarray:
        if self.scenario.dimension == 3:
            return np.asarray(v, dtype=float)
        return np.array([v[0], v[1], ALTITUDE_GAIN * (self.scenario.site.altitude_m - fix.enu_m[2])])

    def _pad(self, x: np.ndarray) -> np.ndarray:
        """A scenario-frame velocity or acceleration as ENU (3,): 2-D formations hold their altitude."""
        return np.asarray(x, dtype=float) if self.scenario.dimension == 3 else np.array([x[0], x[1], 0.0])

    def _no_local(self) -> None:
        if not self.no_local_reported:
            self.no_local_reported = True
            self.report("no LOCAL_POSITION_NED from the vehicle yet: velocity targets until its local frame is known", logging.WARNING)

    # ------------------------------------------------------------ own track

    def remember(self, t: float, p: np.ndarray) -> None:
        """Keep our own recent track (mission time, scenario position) for ``own_at``."""
        track = self.track
        if track and t <= track[-1][0]:
            if t == track[-1][0]:
                track.pop()  # the same instant again
            else:
                track.clear()  # time went back: a reboot
        track.append((t, p))

    def own_at(self, t: float) -> np.ndarray:
        """Our own position at mission time ``t``: interpolated on the recent track (under a
        zero-order hold the track is piecewise linear), the latest one if ``t`` is newer,
        the oldest kept if it is older."""
        track = self.track
        if t >= track[-1][0]:
            return track[-1][1]
        for k in range(len(track) - 1, 0, -1):
            t0, p0 = track[k - 1]
            if t0 <= t:
                t1, p1 = track[k]
                return p0 + (p1 - p0) * ((t - t0) / (t1 - t0))
        return track[0][1]
