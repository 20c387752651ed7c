"""The drift between an autopilot's velocity estimate and its own position estimate.

An autopilot's velocity loop drives its *estimated* velocity v to the demand; the
position estimate p then moves at v - b, where b = v - dp/dt is how far the two
estimates disagree. With a position loop that is proportional only (PX4's
MPC_XY_P = 0.95 /s, ArduCopter's PSC_POSXY_P), the vehicle settles b / K behind
any target: e' = -K e + b.

Real PX4 SIH (main 02e73e3b, four vehicles flying the paper's square) had b of
0.28-0.31 m/s RMS in the horizontal, correlated over about 4 s; it explained
0.28 m of the 0.35-0.42 m RMS by which the vehicles sat off their (lag-corrected)
targets, and the law, which reads the positions, took that for formation error.
ArduCopter 4.7 SITL: 0.023 m/s.

Both estimates come in every LOCAL_POSITION_NED, so b is measured, not modelled:
over the last ``window_s``,

    b = (integral of v dt - (p(t) - p(t - W))) / W

(the velocity integrated by the trapezoid rule on the vehicle's own clock), and a
controller adds b to the velocity it sends, so that the position moves at the
velocity the law wants. On a vehicle whose estimates agree (the built-in simulator),
b is zero to within the trapezoid's error (about 1e-5 m/s on the paper's square).
Pure: samples in, the drift out.

``DriftProcess`` is the model of b that the simulator's PX4 flavour and the offline
law fly (``DriftModel`` in a response model): each horizontal axis white noise
through two first-order lags of time constant T, so that its autocorrelation is
(1 + h/T) exp(-h/T). Fitted to real PX4 SIH (``bpe-mav identify``), T = 1.6-2.1 s: with
T = 1.63 s and 0.32 m/s RMS, b moves 0.04 / 0.08 / 0.15 m/s in h = 0.25 / 0.5 / 1.0 s
(measured 0.05 / 0.09 / 0.15), and is correlated over 2.146 T = 3.5 s (measured 3-4 s).
The vehicle is moved by gain x b of ``lag_s`` before, through its velocity loop: on the
shipped PX4 SIH formation flight the position estimate is best explained with lag_s =
0.16 s (every vehicle: 0.1-0.2 s), where the cascade's position residual is 4.4-5.5 cm,
against 4.7-5.6 cm with the b of the same instant and 5.9-7.2 cm with b as late as the
targets (as ``identify`` took it before it fitted the lag).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# the averaging window W: the shorter, the sooner b is taken out through the autopilot's lag.
# Offline with the px4-sih drift, mean |delta| over 60-100 s of the paper's square: W = 0.5 /
# 0.2 / 0.1 s: 0.136 / 0.092 / 0.070 m; real PX4 SIH at 0.2 and 0.1 s: 0.165 and 0.148-0.156 m.
DRIFT_WINDOW_S = 0.1
MAX_GAP_S = 0.5  # samples further apart than this restart the estimate (a lost stream)
RESET_JUMP_M = 0.5  # a position step this far off the velocity's in one sample (an EKF reset) restarts it
MAX_DRIFT_M_S = 1.0  # the most that is ever compensated


class VelocityDrift:
    """b = v - dp/dt averaged over ``window_s`` from (time, position, velocity) samples.

    Plain floats inside: a vehicle's sample has two or three coordinates, for which numpy's
    per-call cost was most of the work (9.8 -> 5.0 us a sample, taken 50 times a second
    per vehicle), with results equal to the bit."""

    def __init__(self, window_s: float = DRIFT_WINDOW_S) -> None:
        self.window_s = window_s
        self.samples: deque[tuple[float, list[float]]] = deque()  # (t, integral of v dt - p)
        self.last: tuple[float, list[float], list[float]] | None = None
        self.restarts = 0
        self._drift: list[float] | None = None
        self._drift_array: np.ndarray | None = None  # _drift as an array, made when asked for
        self._shape: tuple[int, ...] | None = None  # of array samples (flattened inside)
        self.history: deque[tuple[float, list[float]]] = deque()  # (mid-time, b) over the last window, for the rate

    def update(self, t_s: float, position: np.ndarray | Sequence[float], velocity: np.ndarray | Sequence[float]) -> None:
        """One sample of the position and velocity estimates (same frame, any dimension) at
        the vehicle's time t_s."""
        if isinstance(position, np.ndarray):  # of any shape: a fleet's (n, d) at once (offline)
            self._shape = position.shape
            p, v = position.ravel().tolist(), np.asarray(velocity, dtype=float).ravel().tolist()
        else:
            p, v = [float(x) for x in position], [float(x) for x in velocity]
        last = self.last
        if last is not None:
            dt = t_s - last[0]
            if dt <= 0:
                return  # a repeat or a reordered sample
            half = 0.5 * dt
            step = [pk - lp - half * (vk + lv) for pk, lp, vk, lv in zip(p, last[1], v, last[2])]
            if dt > MAX_GAP_S or max(map(abs, step)) > RESET_JUMP_M:
                self.samples.clear()
                self.history.clear()
                self._drift = self._drift_array = None
                if dt <= MAX_GAP_S:
                    self.restarts += 1  # a reset; a gap is only a lost stream
                q = [-x for x in p]
            else:
                q = [a - b for a, b in zip(self.samples[-1][1], step)]
        else:
            q = [-x for x in p]
        self.last = (t_s, p, v)
        samples = self.samples
        samples.append((t_s, q))
        while len(samples) > 2 and t_s - samples[1][0] >= self.window_s:
            samples.popleft()
        t0, q0 = samples[0]
        span = t_s - t0
        self._drift_array = None
        if span >= 0.5 * self.window_s:
            lim = MAX_DRIFT_M_S
            drift = self._drift = [min(max((a - b) / span, -lim), lim) for a, b in zip(q, q0)]  # as clip_symmetric
            mid = 0.5 * (t0 + t_s)  # an average over [t0, t_s]: it stands for the middle of that span
            history = self.history
            history.append((mid, drift))
            while len(history) > 2 and mid - history[1][0] >= self.window_s:
                history.popleft()
        else:
            self._drift = None

    def drift(self) -> np.ndarray | None:
        """b (m/s) over the last window, or None until half a window has been seen."""
        if self._drift_array is None and self._drift is not None:
            self._drift_array = self._array(self._drift)
        return self._drift_array

    def rate(self) -> np.ndarray | None:
        """b' (m/s^2): the change of b over the last window, each average timed at the middle of
        its span (a jittered stream changes the spans, not the slope), or None until it
        spans half a window."""
        if len(self.history) < 2:
            return None
        (t0, b0), (t1, b1) = self.history[0], self.history[-1]
        span = t1 - t0
        return self._array([(a - b) / span for a, b in zip(b1, b0)]) if span >= 0.5 * self.window_s else None

    def _array(self, values: list[float]) -> np.ndarray:
        a = np.array(values)
        return a if self._shape is None else a.reshape(self._shape)


def clip_symmetric(x: np.ndarray, limit: float) -> np.ndarray:
    """x clipped to [-limit, limit], as np.clip, whose Python dispatch costs more than the
    arithmetic on a vehicle's few coordinates (the tracking correction's integrals,
    vehicle/command.py, at every step). VelocityDrift clips its floats the same way."""
    return np.minimum(np.maximum(x, -limit), limit)


def compensation(drift: np.ndarray | None, rate: np.ndarray | None, gain: float) -> tuple[np.ndarray | float, np.ndarray | float]:
    """What to add to the velocity and the acceleration targets for a measured drift b and
    its rate b' (None: not yet measured): gain x b and gain x b', ``gain`` the model's
    (``DriftModel.gain``): the velocity loop flies the estimate, so the position moves at
    the demand less gain x b, and this cancels it once the autopilot has answered."""
    return (0.0 if drift is None else gain * drift), (0.0 if rate is None else gain * rate)


@dataclass(frozen=True, slots=True)
class DriftModel:
    """b as a random process: rms_m_s, the RMS of the horizontal drift vector (0: none);
    time_constant_s, T of each of its two lags (see the module docstring); gain and lag_s,
    how b moves the vehicle: while its estimates disagree by b(t), its position moves at
    the demand less gain x b(t - lag_s) (``identify`` fits both with the position cascade);
    unseen_rms_m_s, a second process of the same T that moves the vehicle but shows in
    no estimate (what the cascade and b leave unexplained)."""

    rms_m_s: float = 0.0
    time_constant_s: float = 1.8
    gain: float = 1.0
    lag_s: float = 0.0
    unseen_rms_m_s: float = 0.0

    @property
    def moves(self) -> bool:
        """Whether anything of it moves the vehicles."""
        return self.rms_m_s > 0 or self.unseen_rms_m_s > 0

    def to_dict(self) -> dict:
        return {"rms_m_s": self.rms_m_s, "time_constant_s": self.time_constant_s, "gain": self.gain, "lag_s": self.lag_s,
                "unseen_rms_m_s": self.unseen_rms_m_s}


def correlation_time_constant(b: np.ndarray, dt_s: float) -> float | None:
    """T of the two-lag model from a series of b (N, c) sampled every dt_s: the lag at which
    its autocorrelation falls to 1/e is 2.146 T. None if it never falls that far."""
    x = np.asarray(b, dtype=float) - np.mean(b, axis=0)
    n = len(x)
    if n < 4:
        return None
    spec = np.fft.rfft(x, 2 * n, axis=0)
    acf = np.fft.irfft(np.abs(spec) ** 2, axis=0)[:n].sum(axis=1)
    if acf[0] <= 0:
        return None
    below = np.flatnonzero(acf / acf[0] < np.exp(-1.0))
    return None if len(below) == 0 else float(below[0] * dt_s / 2.146)


class DriftProcess:
    """b for n vehicles (``DriftModel``), stepped with the simulation: (n, 2) horizontal
    drift from a seeded generator, the same sequence however many axes the caller has,
    and what it and the unseen push (its own generator) do to the vehicles."""

    def __init__(self, model: DriftModel, n: int, seed: int = 0) -> None:
        self.model = model
        self.b = _TwoLags(model.rms_m_s, model.time_constant_s, n, np.random.default_rng(seed))
        self.unseen = _TwoLags(model.unseen_rms_m_s, model.time_constant_s, n, np.random.default_rng((seed, 1)))
        self.past: deque[np.ndarray] = deque([self.b.x2])  # b over the last lag_s, oldest first

    def step(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance by dt_s; (b, what the estimates show; the push, what to take off the
        vehicles' velocity demand) after it, each (n, 2): the push is gain x b of lag_s
        before (over the first lag_s, its starting value) plus the unseen process."""
        shown = self.b.step(dt_s)
        past = self.past
        past.append(shown)
        while len(past) > 1 + round(self.model.lag_s / dt_s):
            past.popleft()
        return shown, self.model.gain * past[0] + self.unseen.step(dt_s)


class _TwoLags:
    """White noise through two first-order lags of time constant T, RMS ``rms`` per vector
    of two axes (see the module docstring), for n vehicles."""

    def __init__(self, rms: float, t_s: float, n: int, rng: np.random.Generator) -> None:
        self.rms, self.t_s, self.rng = rms, t_s, rng
        # two lags of unit gain halve the variance: x2 ~ N(0, s^2 / 2) per axis
        self.x1 = rng.normal(0.0, rms, (n, 2)) if rms > 0 else np.zeros((n, 2))
        self.x2 = rng.normal(0.0, rms / np.sqrt(2.0), (n, 2)) if rms > 0 else np.zeros((n, 2))

    def step(self, dt_s: float) -> np.ndarray:
        if self.rms <= 0:
            return self.x2
        a = np.exp(-dt_s / self.t_s)
        self.x1 = a * self.x1 + np.sqrt(1.0 - a * a) * self.rms * self.rng.standard_normal(self.x1.shape)
        self.x2 = a * self.x2 + (1.0 - a) * self.x1
        return self.x2
