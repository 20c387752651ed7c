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
from bpe_mav.formation.graph import Graph, is_acyclic, is_connected, laplacian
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


def smallest_eigenvalue(a: np.ndarray) -> np.ndarray:
    """lambda_min of symmetric 2 x 2 or 3 x 3 matrices (..., d, d) in closed form (the
    trigonometric solution of the characteristic cubic for d = 3); eigvalsh otherwise.
    Accurate to rounding of the largest entry, which is far below PE_TOLERANCE."""
    d = a.shape[-1]
    if d == 2:
        half_trace = 0.5 * (a[..., 0, 0] + a[..., 1, 1])
        half_gap = 0.5 * (a[..., 0, 0] - a[..., 1, 1])
        return half_trace - np.hypot(half_gap, a[..., 0, 1])
    if d != 3:
        return np.linalg.eigvalsh(a)[..., 0]
    q = np.trace(a, axis1=-2, axis2=-1) / 3.0
    off = a[..., 0, 1] ** 2 + a[..., 0, 2] ** 2 + a[..., 1, 2] ** 2
    diag = (a[..., 0, 0] - q) ** 2 + (a[..., 1, 1] - q) ** 2 + (a[..., 2, 2] - q) ** 2
    p = np.sqrt((diag + 2.0 * off) / 6.0)
    safe = np.where(p > 0, p, 1.0)
    b = (a - q[..., None, None] * np.eye(3)) / safe[..., None, None]
    det = (b[..., 0, 0] * (b[..., 1, 1] * b[..., 2, 2] - b[..., 1, 2] * b[..., 2, 1])
           - b[..., 0, 1] * (b[..., 1, 0] * b[..., 2, 2] - b[..., 1, 2] * b[..., 2, 0])
           + b[..., 0, 2] * (b[..., 1, 0] * b[..., 2, 1] - b[..., 1, 1] * b[..., 2, 0]))
    r = np.clip(det / 2.0, -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    return np.where(p > 0, q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0), q)


def edge_margins(integrals: np.ndarray) -> np.ndarray:
    """PE margin of each bearing, min over windows of lambda_min(int pi_gk), shape (m,) (Definition 2).

    The integrals are PSD, so rounding noise below zero is clipped to 0.
    """
    return np.maximum(smallest_eigenvalue(integrals).min(axis=0), 0.0)


def _scatter_laplacian(graph: Graph, w: np.ndarray) -> np.ndarray:
    """Hbar^T blkdiag(W_k) Hbar for a batch of per-edge matrices w (K, m, d, d): (K, nd, nd)."""
    k, _, d, _ = w.shape
    n = graph.n
    out = np.zeros((k, n, n, d, d))
    _add_laplacian(out, graph.tails, graph.heads, w)
    return out.transpose(0, 1, 3, 2, 4).reshape(k, n * d, n * d)


def _add_laplacian(out: np.ndarray, tails: np.ndarray, heads: np.ndarray, w: np.ndarray) -> None:
    """out (K, n, n, d, d) += the blocks of the edges (tails, heads) with matrices w (K, c, d, d)."""
    for a, b, sign in ((tails, tails, 1.0), (heads, heads, 1.0), (tails, heads, -1.0), (heads, tails, -1.0)):
        np.add.at(out, (slice(None), a, b), sign * w)  # type: ignore[arg-type]  # numpy's stubs miss tuple indices


def _range_map(graph: Graph, d: int) -> np.ndarray:
    """C = (V S^-1) (x) I_d, (nd, rd), with L = V S^2 V^T the graph Laplacian on its range.

    For x = C y: x^T L x = |y|^2, so lambda_min(C^T (int L_B) C) is the BPE margin of
    Definition 3 (the same as on w = Hbar x, without an m x r basis of range(Hbar)).
    """
    lap = laplacian(graph, 1)
    vals, vecs = np.linalg.eigh(lap)
    keep = vals > 1e-9 * max(1.0, vals[-1])
    c = vecs[:, keep] / np.sqrt(vals[keep])
    return np.kron(c, np.eye(d))


def _laplacian_margins(graph: Graph, lb: np.ndarray) -> np.ndarray:
    """lambda_min(C^T (int L_B) C) for each (nd, nd) matrix of a batch: the BPE margins."""
    d = lb.shape[-1] // graph.n
    c = _range_map(graph, d)
    return np.maximum(np.linalg.eigvalsh(c.T @ lb @ c)[:, 0], 0.0)


def bpe_margins(graph: Graph, integrals: np.ndarray) -> np.ndarray:
    """mu for each window: the smallest x^T (int L_B) x / x^T L x over x off the
    translations (Definition 3), shape (K,).

    On a forest range(Hbar) is all of R^m, so the margin is the smallest per-edge margin of
    the window; otherwise it is lambda_min of int L_B mapped onto the range of L.
    """
    if is_acyclic(graph):
        return np.maximum(smallest_eigenvalue(integrals).min(axis=1), 0.0)
    return _laplacian_margins(graph, _scatter_laplacian(graph, integrals))


# Budgets that keep ``check`` bounded for any swarm: the bytes of one chunk of per-edge
# window integrals, the bytes of the int L_B matrices held at once, and the work of the
# BPE-margin eigenproblems (about 3 (nd)^3 flops a window start).
CHUNK_BYTES = 64 * 2**20
LAPLACIAN_BYTES = 256 * 2**20
MARGIN_FLOPS = 2e11


@dataclass(frozen=True, slots=True)
class ExcitationReport:
    """Everything ``bpe-mav check`` states about a formation trajectory.

    Attributes
    ----------
    window_s
        The PE window T (s).
    sample_s
        The bearings' sample step (s).
    mu
        The BPE margin (Definition 3, s): the minimum over the window starts searched, which
        are ``mu_stride_s`` apart (the sample step unless the graph is too large for every start).
    mu_stride_s
        The spacing of the window starts searched (s).
    edge_margins
        (m,) each bearing's PE margin (Definition 2, s), over every window start.
    bearing_laplacian_rank
        The minimum over sampled instants of rank L_B.
    rigid_rank
        dn - d - 1, the rank of a bearing-rigid formation's L_B.
    connected, acyclic
        Facts of the graph.
    lemma
        Which structural result applies, in words.
    """

    window_s: float
    sample_s: float
    mu: float
    mu_stride_s: float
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
    """rank L_B for one set of bearings g (m, d): its eigenvalues above 1e-8 (L_B is PSD)."""
    return int(np.sum(np.linalg.eigvalsh(bearing_laplacian(graph, g)) > 1e-8))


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
    return _report(graph, lambda lo, hi, rows=slice(None): bearing_series[rows, lo:hi], bearing_series.shape[0], bearing_series.shape[2], dt_s, window_s)


def desired_excitation(
    graph: Graph, motion: SimilarityMotion, *, horizon_s: float, window_s: float, dt_s: float = 0.05
) -> ExcitationReport:
    """Excitation of the desired formation p*(t), windows starting anywhere in [0, horizon - T].

    Bearings are formed a chunk of edges at a time, so memory stays bounded for any graph.
    """
    t = np.arange(int(round(horizon_s / dt_s)) + 1) * dt_s
    p = motion.positions(t)
    tails, heads = graph.tails, graph.heads
    return _report(graph, lambda lo, hi, rows=slice(None): bearings(p[rows], tails[lo:hi], heads[lo:hi]), t.size, motion.d, dt_s, window_s)


def _report(graph: Graph, bearings_of, n_samples: int, d: int, dt_s: float, window_s: float) -> ExcitationReport:
    """One pass over the edges in chunks: each chunk's window integrals give its PE margins
    and, for a graph with cycles, add into int L_B at the window starts searched.

    bearings_of(lo, hi, rows) gives the bearings of edges lo..hi-1 at the sample rows.
    """
    steps = int(round(window_s / dt_s))
    n_windows = n_samples - steps
    acyclic, nd = is_acyclic(graph), graph.n * d
    picks = np.zeros(0, dtype=int)  # cyclic graphs: the windows whose Laplacian margin is computed
    if not acyclic:
        afford = min(MARGIN_FLOPS / (3.0 * nd**3), LAPLACIAN_BYTES / (8.0 * nd * nd))
        count = int(min(n_windows, max(2, afford)))
        picks = np.unique(np.linspace(0, n_windows - 1, count).round().astype(int))
        lb = np.zeros((picks.size, graph.n, graph.n, d, d))
    per_edge_bytes = 8 * d * d * n_samples * 3  # projectors, their cumulative sum, one temporary
    chunk = max(1, int(CHUNK_BYTES // per_edge_bytes))
    margins = np.empty(graph.m)
    window_min = np.full(max(n_windows, 0), np.inf)
    tails, heads = graph.tails, graph.heads
    for lo in range(0, graph.m, chunk):
        hi = min(graph.m, lo + chunk)
        integrals = window_integrals(bearings_of(lo, hi), dt_s, window_s)
        smallest = smallest_eigenvalue(integrals)  # (K, c)
        margins[lo:hi] = np.maximum(smallest.min(axis=0), 0.0)
        if acyclic:
            np.minimum(window_min, smallest.min(axis=1), out=window_min)
        else:
            _add_laplacian(lb, tails[lo:hi], heads[lo:hi], integrals[picks])
    if acyclic:
        mu, stride = float(max(window_min.min(), 0.0)), dt_s
    else:
        mu = float(_laplacian_margins(graph, lb.transpose(0, 1, 3, 2, 4).reshape(-1, nd, nd)).min())
        stride = dt_s * (n_windows - 1) / max(picks.size - 1, 1) if picks.size < n_windows else dt_s
    # The rank can only drop at isolated instants; sample a few spread over the series.
    instants = np.linspace(0, n_samples - 1, num=min(8 if nd <= 200 else 3, n_samples)).astype(int)
    rank = min(bearing_laplacian_rank(graph, _all_bearings(bearings_of, graph.m, i, chunk)) for i in instants)
    return ExcitationReport(
        window_s=window_s,
        sample_s=dt_s,
        mu=mu,
        mu_stride_s=stride,
        edge_margins=margins,
        bearing_laplacian_rank=rank,
        rigid_rank=d * graph.n - d - 1,
        connected=is_connected(graph),
        acyclic=acyclic,
        lemma=which_lemma(graph, rank, d),
    )


def _all_bearings(bearings_of, m: int, i: int, chunk: int) -> np.ndarray:
    """Every edge's bearing at sample i, (m, d), a chunk of edges at a time."""
    return np.concatenate([bearings_of(lo, min(m, lo + chunk), i) for lo in range(0, m, chunk)])
