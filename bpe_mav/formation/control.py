"""The bearing-only control law (paper, eq. ui) and speed saturation.

    v_i = -k_p * sum_{j in N_i} pi_{g_ij} p*_ij + v*_i

The law is given unit vectors g_ij, never positions or distances: both functions
reject bearings whose norm is not 1, so no range information can reach it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from bpe_mav.formation.bearing import project
from bpe_mav.formation.graph import edges_to_agents

UNIT_TOLERANCE = 1e-6


def _require_unit(g: np.ndarray) -> None:
    sq = np.einsum("...i,...i->...", g, g)
    if g.size and not ((sq > 1.0 - 2 * UNIT_TOLERANCE) & (sq < 1.0 + 2 * UNIT_TOLERANCE)).all():
        _not_unit(float(np.sqrt(sq.flat[np.argmax(np.abs(sq - 1.0))])))


def _not_unit(norm: float) -> None:
    raise ValueError(f"the control law takes unit bearings only; got a vector of norm {norm:.6g}")


def agent_velocity(
    bearings: ArrayLike,
    desired_relative: ArrayLike,
    desired_velocity: ArrayLike,
    *,
    kp: float,
) -> np.ndarray:
    """Velocity command of one agent (eq. ui).

    bearings: (k, d) unit vectors g_ij to the agent's k neighbours used this step.
    desired_relative: (k, d) p*_ij = p*_j - p*_i for the same neighbours (m), each
        evaluated at the time its bearing was measured.
    desired_velocity: (d,) feedforward v*_i (m/s).
    kp: gain k_p > 0 (1/s).
    Returns (d,) velocity command (m/s).

    Plain floats: one agent has a few neighbours in 2 or 3 dimensions, where numpy's cost
    per call was most of the work (16 -> 3 us for two neighbours in 2-D).
    """
    v = np.asarray(desired_velocity, dtype=float).tolist()
    d = len(v)
    for g, y in zip(np.asarray(bearings, dtype=float).tolist(), np.asarray(desired_relative, dtype=float).tolist()):
        sq = dot = 0.0
        for a, b in zip(g, y):
            sq += a * a
            dot += a * b
        if not 1.0 - 2 * UNIT_TOLERANCE < sq < 1.0 + 2 * UNIT_TOLERANCE:
            _not_unit(sq ** 0.5)
        for k in range(d):  # - k_p pi_g y = - k_p (y - g (g . y))
            v[k] -= kp * (y[k] - g[k] * dot)
    return np.array(v)


def formation_velocity(
    n: int,
    tails: np.ndarray,
    heads: np.ndarray,
    bearings: np.ndarray,
    desired_edges: np.ndarray,
    desired_velocities: np.ndarray,
    *,
    kp: float,
) -> np.ndarray:
    """Velocity commands of all agents at once (eq. ui stacked: v = k_p Hbar^T Pi e* + v*).

    bearings: (m, d) unit g_k of each edge tail -> head.
    desired_edges: (m, d) e*_k = p*_head - p*_tail (m).
    desired_velocities: (n, d) v*_i (m/s).
    Returns (n, d) commands (m/s).

    For edge k = (i, j): agent i adds -k_p pi_gk e*_k and agent j adds +k_p pi_gk e*_k
    (pi_{-g} = pi_g and p*_ji = -p*_ij): the edge term scattered with Hbar^T.
    """
    _require_unit(bearings)
    return desired_velocities + kp * edges_to_agents(n, tails, heads, project(bearings, desired_edges))


def saturate(velocities: np.ndarray, max_speed_m_s: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Scale each row down to at most ``max_speed_m_s`` keeping its direction.

    Returns (saturated velocities (n, d), mask (n,) of the rows that were scaled).
    """
    if max_speed_m_s is None:
        return velocities, np.zeros(velocities.shape[0], dtype=bool)
    speed = np.sqrt(np.einsum("ij,ij->i", velocities, velocities))
    over = speed > max_speed_m_s
    if not over.any():
        return velocities, over
    scale = np.where(over, max_speed_m_s / np.maximum(speed, 1e-300), 1.0)
    return velocities * scale[:, None], over


EXACT_UP_TO = 200  # agents: above this the Gershgorin bound stands in for the eigenvalue


def fastest_rate(graph, g: np.ndarray) -> float:
    """lambda_max(L_B) for the bearings g (m, d): the rate of the law's fastest mode per unit
    k_p. Exact for up to EXACT_UP_TO agents; beyond, the bound lambda_max(L_B) <=
    lambda_max(L) <= 2 max degree (P(g) <= I), so it may overstate."""
    from bpe_mav.formation.bearing import bearing_laplacian

    if graph.n <= EXACT_UP_TO:
        return float(np.linalg.eigvalsh(bearing_laplacian(graph, g))[-1])
    degree = np.bincount(np.concatenate([graph.tails, graph.heads]), minlength=graph.n)
    return 2.0 * float(degree.max())


def sampled_gain(graph, g: np.ndarray, kp: float, dt_s: float) -> float:
    """k_p dt lambda_max(L_B) for the bearings g (m, d): the sampled law's step on its fastest
    mode. Below 2 the zero-order-hold law contracts (Euler on p' = -k_p L_B p); at 2 and
    above it diverges."""
    return kp * dt_s * fastest_rate(graph, g)
