"""What a controller sends its autopilot for a law velocity: the command path.

- ``velocity``: the law's velocity alone (SET_POSITION_TARGET_LOCAL_NED velocity only),
  as the paper's single integrator takes it. A real autopilot follows it with a lag
  (ArduCopter 0.16 s + 0.41 s, PX4 1.1 s) that the law at k_p = 1 does not survive.
- ``position``: position + velocity + acceleration targets. The position is the
  vehicle's reference rho, the integral of the law's own velocity (rho = p*_i(t) +
  sigma, sigma the integral of the feedback), taken L = ``lead_s`` ahead, so that the autopilot's position loop, which
  follows a smooth path about L late, puts the vehicle on rho now. The law's velocity
  is v = v*_ff + fb, the feedforward plus the bearing feedback fb; over L the
  feedforward is known exactly (the desired motion) and the feedback is extrapolated
  with its measured rate fb' (the difference between steps):

      r = rho + p*_i(t + L) - p*_i(t) + c L fb + (c L)^2/2 fb'
      u = v*_ff(t + L) + fb + c L fb'
      a = a*_i(t + L) + fb'

  The feedback is extrapolated over c L, c = FEEDBACK_HORIZON = 0.8, not the whole L:
  its fast modes (rates up to k_p lambda_max(L_B), 2-3 /s on the paper's square) decay
  faster than the quadratic predicts, and over PX4's 0.44 s the overshoot feeds the loop.
  Offline on the paper's square (the models as first fitted), |delta(100 s)| with c = 0.7 / 0.8 / 0.9 / 1.0: PX4 SIH
  0.045 / 0.042 / 0.047 / 0.21 m; ArduCopter 0.019 / 0.018 / 0.018 / 0.018 m.

  The feedback is faded in over the first FADE_IN_S of the mission (``feedback_weight``),
  so that the reference starts as a path the autopilot can fly; after it, a correction
  for how far the vehicle sits from rho (``TrackingCorrection``) takes out the
  autopilot's tracking errors.

  The feedback's rate matters: left out of the acceleration, a feedback of 0.3 m/s
  turning with the formation leaves ArduCopter's cascade 8 cm behind rho. (It does not
  simply turn with the formation: the error's fast modes, up to k_p lambda_max(L_B),
  change it too, so carrying fb along by the motion's rotation was worse.)
  Bearings still come from measured positions only; rho carries no range information
  to the law, it only tells the autopilot where the law has taken the vehicle.
"""

from __future__ import annotations

import numpy as np

from bpe_mav.formation.bearing import bearings
from bpe_mav.formation.control import fastest_rate
from bpe_mav.vehicle.drift import clip_symmetric
from bpe_mav.formation.graph import Graph
from bpe_mav.formation.trajectory import SimilarityMotion, rotation


VELOCITY, POSITION, AUTO = "velocity", "position", "auto"
FADE_IN_S = 10.0  # the bearing feedback's fade-in from mission start (see feedback_weight)
TRACKING_GAIN = 1.5  # the tracking correction's proportional gain, for a drifting estimate (see TrackingCorrection)
TRACKING_TAU_S = 20.0  # time constant of its integrals
TRACKING_CLIP_M = 0.3  # the most any one part of the correction may move a target
FEEDBACK_HORIZON = 0.8  # the share of the lead over which the feedback is extrapolated (see above)
PHASE_BUDGET_RAD = 0.5  # the most phase the fastest mode may lose to the autopilot's lag (see position_gain)
PATHS = (VELOCITY, POSITION)


def choose(command: str, ideal: bool) -> str:
    """The path a scenario's "auto" means: velocity for the ideal response (the paper's law
    as it reads, nothing to compensate), position for an autopilot's."""
    if command != AUTO:
        return command
    return VELOCITY if ideal else POSITION


def feedback_weight(t_s: float, fade_in_s: float) -> float:
    """w(t) = 3 x^2 - 2 x^3, x = t / fade_in_s clipped to [0, 1]: the share of the bearing
    feedback the position path flies at mission time t (fb -> w(t) fb, the gain k_p w(t)).
    fade_in_s: FADE_IN_S for an autopilot's response, 0 (w = 1) for the ideal vehicle,
    which flies the paper's law as it reads.

    At t = 0 the law at k_p = 1 jumps to the velocity of the whole initial error (2 m/s on
    the paper's square) and its fast modes turn it at up to 5 m/s^2 (PX4's lagged loop:
    17 m/s^2) in the first seconds. Real ArduCopter, which plans with 2.5 m/s^2
    (WPNAV_ACCEL), overshot such a reference by up to 4 m, and the transient's tail set
    the error at 100 s. Faded in, the law asks for at most 0.7 m/s^2 (PX4 0.8), the
    vehicles come no closer than 0.60 m (0.15 m and 0.11 m without), and |delta(100 s)|
    stays 0.023 m (ArduCopter; 0.020 without) and 0.046 m (PX4 SIH; 0.040) offline (both before the tracking integral below). One
    weight shared by every vehicle through mission time keeps the law's invariants: the
    feedback still sums to zero over the swarm, so the centroid is not moved (limiting
    each vehicle's acceleration instead moved it, and left 0.55 m)."""
    if fade_in_s <= 0:
        return 1.0
    x = min(max(t_s / fade_in_s, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def position_gain(kp: float, fastest_rate: float, lag_s: float) -> float:
    """The law's gain on the position path: k_p, capped so that k_p lambda_max(L_B) L <=
    PHASE_BUDGET_RAD, L the autopilot's lag (the command lead).

    The bearing feedback runs through the autopilot: its fastest mode, at the rate
    k_p lambda_max(L_B) of the desired formation (2 /s on the paper's square), loses
    k_p lambda_max L rad of phase to the lag. The lead's extrapolation wins part of it
    back, but the less the more L is off. On the paper's square, offline, with the PX4
    SIH model (L = 0.50 s; no drift) and four plants about it (delay 0.1 s shorter and
    longer, tau 0.25 s, the model of a second flight), |delta(100 s)| at the worst of the
    five: k_p = 1.5: 1.46 m; 1.0: 0.31 m (0.039 on the model itself); 0.8: 0.049; 0.6:
    0.028; 0.5: 0.024; 0.4: 0.021 m. The budget of 0.5 rad gives k_p = 0.50 there;
    ArduCopter (L = 0.07 s) keeps the scenario's k_p = 1 (3.4 allowed), and so does the
    ideal vehicle, which has no lag."""
    if lag_s <= 0 or fastest_rate <= 0:
        return kp
    return min(kp, PHASE_BUDGET_RAD / (fastest_rate * lag_s))


def formation_gain(kp: float, graph: Graph, motion: SimilarityMotion, lag_s: float) -> float:
    """``position_gain`` for a formation: at the fastest rate of its desired shape (at t = 0;
    a similarity motion keeps it), the one gain ``simulate`` and every controller fly on the
    position path."""
    return position_gain(kp, fastest_rate(graph, bearings(motion.positions(0.0), graph.tails, graph.heads)), lag_s)


class TrackingCorrection:
    """Proportional and integral action on how far the vehicle sits from its reference,
    e = p - rho, added to the position target: the autopilot's tracking errors taken out.

    A real autopilot does not put the vehicle exactly on a moving target. ArduCopter SITL
    flying the paper's square sat 2-3 cm off its targets, in the same direction on every
    vehicle, and flew the formation's circles 1.2-1.3% too large; the law cannot see
    either (a common offset and a scale leave the bearings alone), and together they held
    |delta| at 0.10-0.13 m. Offline, the arducopter model with those two errors added ends
    at 0.098 m, as flown. Two integrators, the internal model of both kinds of error:
    one of e itself (constant offsets), one of e in the frame turning with the desired
    formation, R(t)^T e (errors that turn with it: a wrong radius, a residual lag), each
    with time constant TRACKING_TAU_S; and a proportional part, for the errors that come
    and go faster than the integrals follow:

        c(t) = -k e - (1/tau) int e dt - R(t) (1/tau) int R^T e dt,    k = TRACKING_GAIN

    each part clipped to TRACKING_CLIP_M.

    The integrals, offline with the two errors: 0.0073 m at 100 s (0.098 without); with 20
    ms more delay as well, 0.0092 m (0.151); the models as identified: ArduCopter 0.0064
    m (0.023), PX4 SIH 0.053 m (0.045), PX4 with a 0.1 m offset and a 5% radius error
    0.025 m (0.28).

    The proportional part: on real PX4 SIH the vehicles sat off rho by up to 0.13 m, all
    four alike, moving with the velocity estimate's drift about 1.2 s earlier (the
    compensation of drift.py reaches the vehicle that late; correlation 0.7, 0.19 m per
    m/s), and the formation's translation, which bearings cannot see, was most of
    |delta(100 s)| = 0.25-0.29 m. With k = 0.5 the common part of e fell from 0.066 to
    0.041 m RMS and |delta| averaged 0.124-0.128 m over 60-100 s in three runs (0.149-0.154
    without). What it takes out is mostly the push that no estimate shows (the px4-sih
    model's unseen push, vehicle/drift.py), and against it the gain goes higher: mean
    |delta| over 60-100 s, real PX4 SIH (the model, six seeds): k = 0.5: 0.114-0.127 in
    five runs (0.136); k = 1.0: 0.097-0.113 in five runs with integrals of tau 3-8 s
    (0.110 at 8 s), 0.181 in one at 20 s; k = 1.5: 0.091-0.103 in five runs (0.101); at tau 8 s,
    k = 2.0: (0.115) and k = 3.0: (0.279, near instability through PX4's 0.9 s; the autopilot's own position gain is
    0.67-0.95 /s). It is for the drift: ``tracking_gain`` gives k only to a
    response whose model carries one (PX4 SIH). ArduCopter's estimate drifts 0.02 m/s and
    its error is the formation's shape; one real run with k = 0.5 ended at 0.047 m (mean
    0.052 m over 60-100 s, against 0.042-0.046 m in four runs without), so it keeps k = 0.

    It starts after ``start_s`` (the feedback's fade-in: the transient is no steady error).
    Pure: the caller feeds e per step, per vehicle (rows)."""

    def __init__(self, motion, start_s: float, tau_s: float = TRACKING_TAU_S, clip_m: float = TRACKING_CLIP_M,
                 gain: float = TRACKING_GAIN) -> None:
        self._generator = motion.generator
        self.rate = float(motion.rotation_rate_rad_s)
        self.start_s, self.tau_s, self.clip_m, self.gain = start_s, tau_s, clip_m, gain
        self.fixed: np.ndarray | None = None
        self.turning: np.ndarray | None = None

    def update(self, t_s: float, error: np.ndarray, dt: float) -> np.ndarray:
        """The correction to add to the position target at mission time t_s for the error
        e = p - rho now (rows: vehicles, or one vehicle's (d,))."""
        if self.fixed is None:
            self.fixed = np.zeros_like(error, dtype=float)
            self.turning = np.zeros_like(error, dtype=float)
        r = rotation(self._generator, self.rate * t_s)
        if t_s <= self.start_s:
            return self.fixed + self.turning @ r.T
        if dt > 0:
            k = dt / self.tau_s
            self.fixed = clip_symmetric(self.fixed - k * error, self.clip_m)
            if self.rate != 0.0:  # without a rotation the turning frame is the fixed one
                self.turning = clip_symmetric(self.turning - k * (error @ r), self.clip_m)
        return clip_symmetric(-self.gain * error, self.clip_m) + self.fixed + self.turning @ r.T



def tracking_gain(drift_rms_m_s: float) -> float:
    """The proportional gain of the tracking correction for a response whose velocity
    estimate drifts this much (its model's RMS): TRACKING_GAIN if it drifts at all, else 0."""
    return TRACKING_GAIN if drift_rms_m_s > 0 else 0.0


def position_target(sigma: np.ndarray, feedback: np.ndarray, feedback_rate: np.ndarray, p_star_lead: np.ndarray,
                    ff_lead: np.ndarray, a_star_lead: np.ndarray, lead_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration targets (rows of d).

    The reference is rho = p*_i(t) + sigma, sigma the integral of the feedback (so the
    feedforward part of rho is exact however the steps are spaced). feedback: fb = v -
    v*_ff; feedback_rate: fb'. p_star_lead, ff_lead, a_star_lead: p*_i, the feedforward
    (exact increment) and a*_i at t + L.
    """
    lead = FEEDBACK_HORIZON * lead_s
    return (p_star_lead + sigma + lead * feedback + (0.5 * lead * lead) * feedback_rate,
            ff_lead + feedback + lead * feedback_rate, a_star_lead + feedback_rate)


class PositionReference:
    """The position path's reference rho = p*_i + sigma and its targets, for one vehicle
    (d,) or rows of vehicles (n, d): sigma starts at the vehicle's p~ = p - p* and then
    integrates the law's feedback fb = v - v*_ff (the velocity each step asked for beyond
    the feedforward); fb' is its difference between steps; ``position_target`` gives the
    targets, ``tracking`` (None: none) adds its correction for how far the vehicle sits
    from rho, e = p~ - sigma. The controllers and the offline ``simulate`` fly this one
    reference."""

    def __init__(self, tracking: TrackingCorrection | None = None) -> None:
        self.tracking = tracking
        self.sigma: np.ndarray | None = None
        self.tracking_m: np.ndarray | None = None  # the latest correction
        self._feedback: np.ndarray | None = None
        self._rate = FeedbackRate()

    def targets(self, t_s: float, p_tilde: np.ndarray, feedback: np.ndarray, step_s: float, p_star_lead: np.ndarray,
                ff_lead: np.ndarray, a_star_lead: np.ndarray, lead_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) targets at mission time t_s, ``step_s`` after
        the previous call (the first starts sigma at ``p_tilde``), taken L = ``lead_s``
        ahead; p_star_lead, ff_lead, a_star_lead: p*_i, the feedforward and a*_i at t + L."""
        if self.sigma is None or self._feedback is None:
            self.sigma, step_s = p_tilde, 0.0
        else:
            self.sigma = self.sigma + step_s * self._feedback
        self._feedback = feedback
        rate = self._rate.update(feedback, step_s)
        r, u, a = position_target(self.sigma, feedback, rate, p_star_lead, ff_lead, a_star_lead, lead_s)
        self.tracking_m = None
        if self.tracking is not None:
            self.tracking_m = self.tracking.update(t_s, p_tilde - self.sigma, step_s)
            r = r + self.tracking_m
        return r, u, a


class FeedbackRate:
    """The rate of change of the law's bearing feedback: the difference between steps.
    (Smoothing it with a 0.1 s first-order filter left PX4's run at 0.66 m instead of 0.09 m.)"""

    def __init__(self) -> None:
        self.prev: np.ndarray | None = None

    def update(self, feedback: np.ndarray, dt: float) -> np.ndarray:
        if self.prev is None or dt <= 0:
            rate = np.zeros_like(feedback)
        else:
            rate = (feedback - self.prev) / dt
        self.prev = feedback.copy()
        return rate
