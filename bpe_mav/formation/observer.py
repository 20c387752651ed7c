"""The configuration observer of Theorem 1.

    p_hat' = v - L_B(t) p_hat

recovers the configuration p up to a translation from bearings and velocities alone
when the formation is BPE: zeta = p_hat - p - (1/n) U U^T (p_hat(0) - p(0)) obeys
zeta' = -L_B(t) zeta (eq. observer_dynamics) and converges exponentially.
"""

from __future__ import annotations

import numpy as np

from bpe_mav.formation.bearing import project
from bpe_mav.formation.graph import edges_to_agents


def apply_bearing_laplacian(tails: np.ndarray, heads: np.ndarray, g: np.ndarray, x: np.ndarray) -> np.ndarray:
    """L_B x = Hbar^T Pi Hbar x without forming L_B; x (n, d), g (m, d) -> (n, d)."""
    return edges_to_agents(x.shape[0], tails, heads, project(g, x[heads] - x[tails]))


def run_observer(
    tails: np.ndarray,
    heads: np.ndarray,
    bearing_series: np.ndarray,
    velocity_series: np.ndarray,
    dt_s: float,
    initial_estimate_m: np.ndarray,
    *,
    gain: float = 1.0,
) -> np.ndarray:
    """Integrate the observer over sampled data (velocities held over each step).

    bearing_series: (N, m, d) bearings at the sample times.
    velocity_series: (N, n, d) velocities applied over [t_k, t_k + dt) (m/s).
    initial_estimate_m: (n, d) p_hat(0), arbitrary.
    gain: observer gain multiplying L_B (1 in the paper).
    Returns (N, n, d) estimates p_hat(t_k) (m).
    """
    n_samples = bearing_series.shape[0]
    out = np.empty((n_samples,) + initial_estimate_m.shape)
    p_hat = np.array(initial_estimate_m, dtype=float)
    for k in range(n_samples):
        out[k] = p_hat
        p_hat = p_hat + dt_s * (velocity_series[k] - gain * apply_bearing_laplacian(tails, heads, bearing_series[k], p_hat))
    return out


def observer_error(estimates_m: np.ndarray, positions_m: np.ndarray) -> np.ndarray:
    """|zeta(t)|: estimate error after removing the initial translation offset, shape (N,)."""
    offset = (estimates_m[0] - positions_m[0]).mean(axis=0)
    zeta = estimates_m - positions_m - offset
    return np.sqrt(np.einsum("tnd,tnd->t", zeta, zeta))
