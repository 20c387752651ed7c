"""Fitting a vehicle's response (``response.Response``) from the targets it was sent and the
positions and velocities it reported. Pure numpy, no I/O.

- ``fit_velocity``: delay d and first-order lag tau of v' = (u(t - d) - v) / tau, u the
  commanded horizontal velocity (zero-order hold), v(t0) the measured one; least squares
  of the velocity over every axis. On targets with a position this gives the *effective*
  figures (the commanded velocity is then only a feedforward).
- ``fit_position``: d, tau, K and gamma of the whole cascade (response.py), least squares
  of the position from the measured position and velocity at t0: the model the
  simulator flies for targets with a position.

Both search a coarse grid, then refine with Nelder-Mead inside bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bpe_mav.vehicle.response import Response, simulate

GRID_S = 0.005  # integration step of the model
COARSE_S = 0.02  # ... in the coarse grid search


@dataclass(frozen=True, slots=True)
class Fit:
    """A fitted response, its RMS residual (m/s for velocity fits, m for position fits) and
    the number of measurements it was fitted on."""

    response: Response
    residual: float
    samples: int


def _nelder_mead(f, x0: np.ndarray, scale: np.ndarray, lo: np.ndarray, hi: np.ndarray, iters: int = 160) -> tuple[np.ndarray, float]:
    clip = lambda x: np.clip(x, lo, hi)  # noqa: E731
    pts = [clip(x0)] + [clip(x0 + np.eye(len(x0))[i] * scale[i]) for i in range(len(x0))]
    vals = [f(p) for p in pts]
    for _ in range(iters):
        order = np.argsort(vals)
        pts, vals = [pts[i] for i in order], [vals[i] for i in order]
        centroid = np.mean(pts[:-1], axis=0)
        xr = clip(centroid + (centroid - pts[-1]))
        fr = f(xr)
        if fr < vals[0]:
            xe = clip(centroid + 2.0 * (centroid - pts[-1]))
            fe = f(xe)
            pts[-1], vals[-1] = (xe, fe) if fe < fr else (xr, fr)
        elif fr < vals[-2]:
            pts[-1], vals[-1] = xr, fr
        else:
            xc = clip(centroid + 0.5 * (pts[-1] - centroid))
            fc = f(xc)
            if fc < vals[-1]:
                pts[-1], vals[-1] = xc, fc
            else:
                pts = [pts[0]] + [clip(pts[0] + 0.5 * (p - pts[0])) for p in pts[1:]]
                vals = [vals[0]] + [f(p) for p in pts[1:]]
        if max(vals) - min(vals) < 1e-9 or max(float(np.max(np.abs(p - pts[0]) / scale)) for p in pts[1:]) < 2e-3:
            break  # the simplex has shrunk to 1/500 of its first size
    k = int(np.argmin(vals))
    return pts[k], float(vals[k])


def _window(t_meas: np.ndarray, t0: float, t1: float) -> np.ndarray:
    sel = (t_meas >= t0) & (t_meas <= t1)
    if sel.sum() < 20:
        raise ValueError(f"fewer than 20 measurements between {t0:.2f} s and {t1:.2f} s")
    return sel


def _state_at(t_meas: np.ndarray, x: np.ndarray, t: float) -> np.ndarray:
    return np.array([np.interp(t, t_meas, x[:, j]) for j in range(x.shape[1])])


def _at(grid: np.ndarray, x: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, grid, x[:, j]) for j in range(x.shape[1])], axis=1)


def fit_velocity(t_cmd: np.ndarray, velocity_cmd: np.ndarray, t_meas: np.ndarray, v_meas: np.ndarray,
                 t0: float, t1: float, *, max_delay_s: float = 1.0) -> Fit:
    """Delay and lag of the velocity response over [t0, t1].

    t_cmd: (M,) times the targets were sent, on the vehicle's clock (s). velocity_cmd:
    (M, c) commanded velocity. t_meas, v_meas: (N,), (N, c) measured velocity.
    """
    sel = _window(t_meas, t0, t1)
    tm, vm = t_meas[sel], v_meas[sel]
    targets = np.zeros((len(t_cmd), 3, velocity_cmd.shape[1]))
    targets[:, 1] = velocity_cmd
    v0 = vm[0]
    p0 = np.zeros_like(v0)

    def cost(x: np.ndarray, h: float = GRID_S) -> float:
        resp = Response(delay_s=float(x[0]), tau_s=float(np.exp(x[1])), position_gain_per_s=0.0)
        grid, _, v = simulate(resp, False, t_cmd, targets, tm[0], tm[-1], p0, v0, h)
        return float(np.sqrt(np.mean((_at(grid, v, tm) - vm) ** 2)))

    best = min((cost(np.array([d, lt]), COARSE_S), d, lt) for d in np.arange(0.0, max_delay_s + 1e-9, 0.04)
               for lt in np.log(np.geomspace(0.02, 3.0, 16)))
    x, val = _nelder_mead(cost, np.array(best[1:]), np.array([0.02, 0.1]),
                          np.array([0.0, np.log(0.005)]), np.array([max_delay_s, np.log(10.0)]))
    return Fit(Response(delay_s=float(x[0]), tau_s=float(np.exp(x[1])), position_gain_per_s=0.0), val, int(sel.sum()))


def _detrended_rms(err: np.ndarray, t: np.ndarray) -> float:
    """RMS of ``err`` (N, c) after removing its best straight line in time per axis."""
    basis = np.column_stack([np.ones_like(t), t - t.mean()])
    coef, *_ = np.linalg.lstsq(basis, err, rcond=None)
    return float(np.sqrt(np.mean((err - basis @ coef) ** 2)))


def _parts(t_meas: np.ndarray, p_meas: np.ndarray, v_meas: np.ndarray, windows: list[tuple[float, float]]) -> list[tuple]:
    """Each window's measured times, positions and starting velocity."""
    parts = []
    for t0, t1 in windows:
        sel = _window(t_meas, t0, t1)
        parts.append((t_meas[sel], p_meas[sel], v_meas[sel][0]))
    return parts


def _position_error(resp: Response, t_cmd: np.ndarray, targets: np.ndarray, parts: list[tuple], h: float) -> float:
    """Mean square of the position error of ``resp`` flown with ``targets`` over the windows
    (``_parts``), each from its measured state and less its best straight line in time."""
    total, count = 0.0, 0
    for tm, pm, v0 in parts:
        grid, p, _ = simulate(resp, True, t_cmd, targets, tm[0], tm[-1], pm[0], v0, h)
        total += _detrended_rms(_at(grid, p, tm) - pm, tm) ** 2 * len(tm)
        count += len(tm)
    return total / count


def fit_position(t_cmd: np.ndarray, targets: np.ndarray, t_meas: np.ndarray, p_meas: np.ndarray, v_meas: np.ndarray,
                 windows: list[tuple[float, float]], *, max_delay_s: float = 1.0) -> Fit:
    """The cascade's d, tau, K and gamma for targets with a position, jointly over ``windows``.

    targets: (M, 3, c) [position, velocity, acceleration] per axis (0 where not given).
    p_meas, v_meas: (N, c) measured position and velocity in the targets' frame. Each
    window starts from the measured state; its position error is taken less its best
    straight line in time, so that a slowly drifting estimate (PX4's EKF wanders by
    0.3 m/s) is not fitted as a response.
    """
    parts = _parts(t_meas, p_meas, v_meas, windows)

    def cost(x: np.ndarray, h: float = GRID_S) -> float:
        resp = Response(delay_s=float(x[0]), tau_s=float(np.exp(x[1])), position_gain_per_s=float(x[2]), accel_gain=float(x[3]))
        return float(np.sqrt(_position_error(resp, t_cmd, targets, parts, h)))

    best = min((cost(np.array([d, lt, k, 1.0]), COARSE_S), d, lt, k) for d in np.arange(0.0, max_delay_s + 1e-9, 0.1)
               for lt in np.log([0.1, 0.3, 0.6, 1.2]) for k in (0.5, 1.0, 2.0))
    x, val = _nelder_mead(cost, np.array([*best[1:], 1.0]), np.array([0.05, 0.2, 0.2, 0.1]),
                          np.array([0.0, np.log(0.01), 0.0, 0.0]), np.array([max_delay_s, np.log(5.0), 10.0, 3.0]), iters=300)
    resp = Response(delay_s=float(x[0]), tau_s=float(np.exp(x[1])), position_gain_per_s=float(x[2]), accel_gain=float(x[3]))
    return Fit(resp, val, sum(len(p[0]) for p in parts))


DRIFT_GAINS = np.arange(0.7, 1.81, 0.1)  # the grid the drift's gain is refined from
DRIFT_LAGS = np.arange(0.0, 0.81, 0.1)  # ... and its lag (s)


def _parabola_min(xs: np.ndarray, costs: np.ndarray) -> float:
    """The grid point of least cost moved to the vertex of the parabola through it and its two
    neighbours (kept inside the grid)."""
    k = int(np.clip(np.argmin(costs), 1, len(costs) - 2))
    c0, c1, c2 = costs[k - 1:k + 2]
    h = float(xs[1] - xs[0])
    curv = c0 - 2 * c1 + c2
    shift = 0.5 * h * (c0 - c2) / curv if curv > 0 else 0.0
    return float(np.clip(xs[k] + shift, xs[0], xs[-1]))


def fit_drift(resp: Response, t_cmd: np.ndarray, targets: np.ndarray, velocity_given: np.ndarray, drift: np.ndarray,
              t_meas: np.ndarray, p_meas: np.ndarray, v_meas: np.ndarray, windows: list[tuple[float, float]]) -> tuple[float, float]:
    """How the velocity estimate's drift b moves the vehicle (``DriftModel``): (gain, lag_s)
    for which the cascade ``resp``, its velocity demand less gain x b(t - lag_s) at every
    instant t (b of a target sent at t_k taken at t_k + delay - lag_s), best explains the
    positions over ``windows`` (as ``fit_position`` scores them, from each window's
    measured state). targets: as sent (b not taken out); velocity_given: (M,) whether each
    carried a velocity; drift: (N, c) b measured with the positions, at t_meas. The lag is scanned over
    DRIFT_LAGS at gain 1, then the gain over DRIFT_GAINS at that lag, and both once more,
    each minimum refined by a parabola through the three best neighbours."""
    parts = _parts(t_meas, p_meas, v_meas, windows)

    def cost(g: float, lag: float) -> float:
        b = _at(t_meas, drift, t_cmd + resp.delay_s - lag)
        flown = targets.copy()
        flown[:, 1] -= g * b * velocity_given[:, None]
        return _position_error(resp, t_cmd, flown, parts, GRID_S)

    gain = 1.0
    for _ in range(2):
        lag = _parabola_min(DRIFT_LAGS, np.array([cost(gain, float(x)) for x in DRIFT_LAGS]))
        gain = _parabola_min(DRIFT_GAINS, np.array([cost(float(g), lag) for g in DRIFT_GAINS]))
    return gain, lag


UNSEEN_BAND_HZ = 0.3  # the unseen push is measured below this frequency (above it, the residual is the fit's noise)


def unseen_push(resp: Response, t_cmd: np.ndarray, targets: np.ndarray, t_meas: np.ndarray, p_meas: np.ndarray,
                v_meas: np.ndarray, windows: list[tuple[float, float]]) -> float:
    """The RMS (m/s, horizontal vector) of what moved the vehicle beyond the cascade ``resp``
    flown with ``targets`` (b already taken out): over each window, from its measured
    state, the position residual r = p_measured - p_model below UNSEEN_BAND_HZ, and the
    push that leaves it against the position loop, w = r' + K r (``DriftModel.unseen_rms_m_s``)."""
    total, count = 0.0, 0
    for tm, pm, v0 in _parts(t_meas, p_meas, v_meas, windows):
        grid, p, _ = simulate(resp, True, t_cmd, targets, tm[0], tm[-1], pm[0], v0, GRID_S)
        g = np.arange(tm[0], tm[-1], 0.02)
        r = _at(tm, pm, g) - _at(grid, p, g)
        spec = np.fft.rfft(r - r.mean(axis=0), axis=0)
        spec[np.fft.rfftfreq(len(r), 0.02) > UNSEEN_BAND_HZ] = 0.0
        r = np.fft.irfft(spec, len(r), axis=0) + r.mean(axis=0)
        w = np.gradient(r, 0.02, axis=0) + resp.position_gain_per_s * r
        total += float(np.sum(w ** 2))
        count += len(w)
    return float(np.sqrt(total / count))
