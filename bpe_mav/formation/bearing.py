"""Bearings, projectors and the bearing Laplacian (paper, eqs. gij, pi, bearingL).

All functions work on every edge at once: positions are (n, d), bearings (m, d).
"""

from __future__ import annotations

import numpy as np

from bpe_mav.errors import GeometryError
from bpe_mav.formation.graph import Graph


def edge_vectors(positions: np.ndarray, tails: np.ndarray, heads: np.ndarray) -> np.ndarray:
    """e_k = p_head - p_tail for every edge: (n, d) -> (m, d), or (N, n, d) -> (N, m, d) (eq. pij)."""
    return np.take(positions, heads, axis=-2) - np.take(positions, tails, axis=-2)


def unit(vectors: np.ndarray, *, min_norm: float = 1e-9) -> np.ndarray:
    """Rows of ``vectors`` divided by their norms; raises GeometryError on a zero row."""
    norms = np.sqrt(np.einsum("...i,...i->...", vectors, vectors))
    if np.any(norms < min_norm):
        bad = np.argwhere(norms < min_norm)[0]
        raise GeometryError(f"zero-length vector at index {tuple(int(b) for b in bad)}: two agents coincide")
    return vectors / norms[..., None]


def bearings(positions: np.ndarray, tails: np.ndarray, heads: np.ndarray) -> np.ndarray:
    """g_k = e_k / |e_k| for every edge, shape (m, d) or (N, m, d) (eq. gij).

    positions: (n, d) or (N, n, d) in metres; tails, heads: (m,) agent indices.
    """
    return unit(edge_vectors(positions, tails, heads))


def project(g: np.ndarray, y: np.ndarray) -> np.ndarray:
    """pi_g y = y - g (g . y) row by row, without forming the d x d matrices (eq. pi)."""
    return y - g * np.einsum("...i,...i->...", g, y)[..., None]


def projectors(g: np.ndarray) -> np.ndarray:
    """pi_g = I_d - g g^T for each bearing, shape (..., d, d) (eq. pi)."""
    d = g.shape[-1]
    return np.eye(d) - g[..., :, None] * g[..., None, :]


def bearing_laplacian(graph: Graph, g: np.ndarray) -> np.ndarray:
    """L_B = Hbar^T diag(pi_gk) Hbar, shape (dn, dn) (eq. bearingL).

    g: (m, d) bearings in edge order.
    """
    n, d = graph.n, g.shape[1]
    p = projectors(g)
    lb = np.zeros((n, n, d, d))
    t, h = graph.tails, graph.heads
    np.add.at(lb, (t, t), p)
    np.add.at(lb, (h, h), p)
    np.add.at(lb, (t, h), -p)
    np.add.at(lb, (h, t), -p)
    return lb.transpose(0, 2, 1, 3).reshape(n * d, n * d)
