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


PLAIN_UP_TO = 24  # bearings: up to this many the terms are made in plain floats, not numpy


def agent_velocities(
    bearings: ArrayLike,
    desired_relative: ArrayLike,
    owners: list[int],
    desired_velocities: ArrayLike,
    *,
    kp: list[float],
) -> np.ndarray:
    """Velocity commands of k agents, each from its own bearings (eq. ui, agent by agent).

    bearings: (m, d) unit vectors g_ij, the bearings every agent uses this step.
    desired_relative: (m, d) p*_ij = p*_j - p*_i for the same bearings (m), each evaluated
        at the time its bearing was measured.
    owners: (m,) the row (0..k-1) of the agent each bearing belongs to.
    desired_velocities: (k, d) feedforward v*_i (m/s).
    kp: (k,) gain k_p > 0 of each agent (1/s).
    Returns (k, d) velocity commands (m/s).

    Each bearing's term k_p pi_g p*_ij = k_p (y - g (g . y)) is subtracted from its agent's
    v*_i, one after the other in the order given: an agent's command is the same
    arithmetic whatever other agents it is computed with. The terms of many bearings are
    made by numpy at once; of a few, in plain floats (numpy's cost per call would be most
    of the work: 16 -> 3 us for two neighbours in 2-D), to the same bits.
    """
    rows = np.asarray(desired_velocities, dtype=float).tolist()
    if len(owners) > PLAIN_UP_TO:
        g = np.asarray(bearings, dtype=float)
        y = np.asarray(desired_relative, dtype=float)
        _require_unit(g)
        gain = np.array([kp[r] for r in owners])
        terms = (gain[:, None] * (y - g * (g * y).sum(axis=1)[:, None])).tolist()
        for r, term in zip(owners, terms):
            row = rows[r]
            for c, x in enumerate(term):
                row[c] -= x
        return np.array(rows)
    for r, g_e, y_e in zip(owners, np.asarray(bearings, dtype=float).tolist(), np.asarray(desired_relative, dtype=float).tolist()):
        sq = dot = 0.0
        for a, b in zip(g_e, y_e):
            sq += a * a
            dot += a * b
        if not 1.0 - 2 * UNIT_TOLERANCE < sq < 1.0 + 2 * UNIT_TOLERANCE:
            _not_unit(sq ** 0.5)
        row, gain_r = rows[r], kp[r]
        for c, (a, b) in enumerate(zip(g_e, y_e)):
            row[c] -= gain_r * (b - a * dot)
    return np.array(rows)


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
