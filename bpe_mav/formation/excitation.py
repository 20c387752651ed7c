"""Persistence of excitation: PE margins of bearings and the BPE margin of a formation.

- A bearing g(t) is PE when int_t^{t+T} pi_g(tau) dtau >= mu I for all t
  (Definition 2; Lemma 1: equivalently |g'| >= eps).
- The bearing Laplacian is PE when int_t^{t+T} L_B(tau) dtau >= mu L for all t
  (Definition 3); with a spanning tree the formation is then BPE (Definition 4).

On w = Hbar x, x^T int L_B x = w^T int Pi w and x^T L x = |w|^2, so the BPE margin is
the smallest eigenvalue of B^T (int Pi) B, with B an orthonormal basis of range(Hbar).
Margins are returned as defined (in seconds: they grow with the window T);
``margin / T`` lies in [0, 1].

Structural lemmas used as diagnostics:
- Lemma 4: an acyclic graph with a spanning tree is BPE iff every bearing is PE.
- Lemma 3: if rank L_B(t) = dn - d - 1 (infinitesimally bearing rigid), the formation
  is BPE iff at least one bearing is PE.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bpe_mav.formation.bearing import bearing_laplacian, bearings, projectors
from bpe_mav.formation.graph import Graph, edge_range_basis, is_acyclic, is_connected
from bpe_mav.formation.trajectory import SimilarityMotion

# A window margin below this fraction of the window length counts as zero.
PE_TOLERANCE = 1e-6


def window_integrals(bearing_series: np.ndarray, dt_s: float, window_s: float) -> np.ndarray:
    """int_t^{t+T} pi_{g_k} for every window start t on the sample grid (trapezoid rule).

    bearing_series: (N, m, d) bearings sampled every ``dt_s`` seconds.
    Returns (K, m, d, d) with K = N - window_steps, window_steps = round(T / dt).
    """
    steps = int(round(window_s / dt_s))
    n_samples = bearing_series.shape[0]
    if steps < 1 or steps >= n_samples:
        raise ValueError(
            f"window {window_s} s needs between 1 and {n_samples - 1} samples of {dt_s} s; got {steps}"
        )
    p = projectors(bearing_series)  # (N, m, d, d)
    cum = np.zeros_like(p)
    np.cumsum(0.5 * (p[1:] + p[:-1]) * dt_s, axis=0, out=cum[1:])
    return cum[steps:] - cum[:-steps]


def edge_margins(integrals: np.ndarray) -> np.ndarray:
    """PE margin of each bearing, min over windows of lambda_min(int pi_gk), shape (m,) (Definition 2).

    The integrals are PSD, so rounding noise below zero is clipped to 0.
    """
    return np.maximum(np.linalg.eigvalsh(integrals)[..., 0].min(axis=0), 0.0)


def bpe_margins(graph: Graph, integrals: np.ndarray) -> np.ndarray:
    """mu for each window: lambda_min of B^T (int Pi) B on range(Hbar) (Definition 3), shape (K,)."""
    basis = edge_range_basis(graph)  # (m, r)
    k, m, d, _ = integrals.shape
    r = basis.shape[1]
    # (B_H (x) I_d)^T blkdiag(W_k) (B_H (x) I_d) = sum_k (b_k b_k^T) (x) W_k
    block = np.einsum("ka,kb,wkij->waibj", basis, basis, integrals).reshape(k, r * d, r * d)
    return np.maximum(np.linalg.eigvalsh(block)[:, 0], 0.0)


@dataclass(frozen=True, slots=True)
class ExcitationReport:
    """Everything ``bpe-mav check`` states about a formation trajectory.

    window_s: T (s). mu: BPE margin (s), min over window starts. edge_margins: (m,)
    per-bearing PE margins (s). bearing_laplacian_rank: min over samples of rank L_B.
    rigid_rank: dn - d - 1. acyclic, connected: graph facts. lemma: which structural
    result applies, in words.
    """

    window_s: float
    mu: float
    edge_margins: np.ndarray
    bearing_laplacian_rank: int
    rigid_rank: int
    connected: bool
    acyclic: bool
    lemma: str

    @property
    def bpe(self) -> bool:
        """Definition 4: a spanning tree and a positive BPE margin."""
        return self.connected and self.mu > PE_TOLERANCE * self.window_s

    @property
    def edge_is_pe(self) -> np.ndarray:
        return self.edge_margins > PE_TOLERANCE * self.window_s


def bearing_laplacian_rank(graph: Graph, g: np.ndarray) -> int:
    """rank L_B for one set of bearings g (m, d)."""
    return int(np.linalg.matrix_rank(bearing_laplacian(graph, g), tol=1e-8))


def which_lemma(graph: Graph, rank: int, d: int) -> str:
    """Name the structural result that decides BPE for this graph and rank."""
    if not is_connected(graph):
        return "no spanning tree: cannot be BPE (Definition 4)"
    if is_acyclic(graph):
        return "acyclic graph: BPE iff every bearing is PE (Lemma 4)"
    if rank == d * graph.n - d - 1:
        return "infinitesimally bearing rigid (rank L_B = dn-d-1): BPE iff at least one bearing is PE (Lemma 3)"
    return "neither acyclic nor bearing rigid: decided by the margin of Definition 3"


def excitation_report(graph: Graph, bearing_series: np.ndarray, dt_s: float, window_s: float) -> ExcitationReport:
    """PE and BPE margins of a sampled bearing trajectory (N, m, d), minimised over window starts."""
    integrals = window_integrals(bearing_series, dt_s, window_s)
    d = bearing_series.shape[2]
    # The rank can only drop at isolated instants; sample a few spread over the series.
    picks = np.linspace(0, bearing_series.shape[0] - 1, num=min(8, bearing_series.shape[0])).astype(int)
    rank = min(bearing_laplacian_rank(graph, bearing_series[i]) for i in picks)
    return ExcitationReport(
        window_s=window_s,
        mu=float(bpe_margins(graph, integrals).min()),
        edge_margins=edge_margins(integrals),
        bearing_laplacian_rank=rank,
        rigid_rank=d * graph.n - d - 1,
        connected=is_connected(graph),
        acyclic=is_acyclic(graph),
        lemma=which_lemma(graph, rank, d),
    )


def desired_excitation(
    graph: Graph, motion: SimilarityMotion, *, horizon_s: float, window_s: float, dt_s: float = 0.05
) -> ExcitationReport:
    """Excitation of the desired formation p*(t), windows starting anywhere in [0, horizon - T]."""
    t = np.arange(int(round(horizon_s / dt_s)) + 1) * dt_s
    return excitation_report(graph, bearings(motion.positions(t), graph.tails, graph.heads), dt_s, window_s)
