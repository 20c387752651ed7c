"""Convergence figures of a run (paper, Lemma 6 and Theorem 2) and the linearised rate.

- p_tilde = p - p*, whose centroid (1/n) U^T p_tilde is invariant (Lemma 6);
- delta = p_tilde - (1/n) U U^T p_tilde(0), which converges exponentially when the
  desired formation is BPE (Theorem 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bpe_mav.formation.bearing import bearing_laplacian, bearings
from bpe_mav.formation.graph import Graph
from bpe_mav.formation.trajectory import SimilarityMotion

DELTA_THRESHOLD = 1e-2


def norms(x: np.ndarray) -> np.ndarray:
    """Euclidean norm of each stacked configuration (N, n, d) -> (N,)."""
    return np.sqrt(np.einsum("tnd,tnd->t", x, x))


def delta_series(positions_m: np.ndarray, desired_m: np.ndarray) -> np.ndarray:
    """delta(t) = p_tilde(t) - centroid of p_tilde(0), shape (N, n, d) (proof of Theorem 2)."""
    p_tilde = positions_m - desired_m
    return p_tilde - p_tilde[0].mean(axis=0)


def time_below(t_s: np.ndarray, values: np.ndarray, threshold: float) -> float | None:
    """First time after which ``values`` stays below ``threshold``; None if it ends above."""
    above = np.flatnonzero(values >= threshold)
    if above.size == 0:
        return float(t_s[0])
    if above[-1] == values.size - 1:
        return None
    return float(t_s[above[-1] + 1])


def decay_rate(t_s: np.ndarray, values: np.ndarray, *, floor: float = 1e-9) -> float | None:
    """Fitted exponential rate sigma of values ~ exp(-sigma t), in 1/s.

    Least squares on log(values) from the first sample below 30% of the initial
    value to the first sample below max(floor, 3 x the final value), so neither the
    initial transient nor a steady-state error floor bends the fit. None if fewer
    than 10 samples qualify.
    """
    v0 = values[0]
    start = np.flatnonzero(values <= 0.3 * v0)
    if start.size == 0:
        return None
    a = int(start[0])
    stop_level = max(floor, 3.0 * float(values[-1]))
    stop = np.flatnonzero(values[a:] <= stop_level)
    b = a + int(stop[0]) if stop.size else values.size
    if b - a < 10:
        return None
    slope = np.polyfit(t_s[a:b], np.log(values[a:b]), 1)[0]
    return float(-slope)


def min_distance(positions_m: np.ndarray) -> tuple[float, int, tuple[int, int]]:
    """Smallest inter-agent distance over the run (Assumption 3): (metres, sample index, pair)."""
    n = positions_m.shape[1]
    iu, ju = np.triu_indices(n, k=1)
    best = (np.inf, 0, (0, 1))
    chunk = max(1, 2_000_000 // max(1, iu.size))
    for s in range(0, positions_m.shape[0], chunk):
        diff = positions_m[s : s + chunk, iu] - positions_m[s : s + chunk, ju]
        dist = np.sqrt(np.einsum("tpd,tpd->tp", diff, diff))
        flat = int(np.argmin(dist))
        k, pair = divmod(flat, iu.size)
        if dist.flat[flat] < best[0]:
            best = (float(dist.flat[flat]), s + k, (int(iu[pair]), int(ju[pair])))
    return best


def separation_breaches(t_s: np.ndarray, positions_m: np.ndarray, min_separation_m: float) -> list[dict]:
    """Every interval in which a pair of agents is closer than ``min_separation_m``.

    Returns one entry per breach, in time order: the pair (1-based), when it began and
    ended (the last sample below; None if it lasts to the end) and the closest distance.
    """
    n = positions_m.shape[1]
    iu, ju = np.triu_indices(n, k=1)
    out = []
    chunk = max(1, 2_000_000 // max(1, iu.size))
    below_prev = np.zeros(iu.size, dtype=bool)
    open_: dict[int, dict] = {}
    for s in range(0, positions_m.shape[0], chunk):
        diff = positions_m[s : s + chunk, iu] - positions_m[s : s + chunk, ju]
        dist = np.sqrt(np.einsum("tpd,tpd->tp", diff, diff))
        below = dist < min_separation_m
        if not below.any() and not below_prev.any():
            continue
        for k in range(dist.shape[0]):
            now = below[k]
            for p in np.flatnonzero(now & ~below_prev):
                open_[int(p)] = {"pair": [int(iu[p]) + 1, int(ju[p]) + 1], "start_s": float(t_s[s + k]), "end_s": None,
                                 "min_distance_m": float(dist[k, p])}
            for p in np.flatnonzero(now):
                e = open_[int(p)]
                e["min_distance_m"] = min(e["min_distance_m"], float(dist[k, p]))
                e["end_s"] = float(t_s[s + k])
            for p in np.flatnonzero(~now & below_prev):
                out.append(open_.pop(int(p)))
            below_prev = now
    for e in open_.values():
        e["end_s"] = None
        out.append(e)
    out.sort(key=lambda e: (e["start_s"], e["pair"]))
    return out


def linearised_rate(graph: Graph, motion: SimilarityMotion, kp: float) -> float:
    """Decay rate of delta predicted by linearising about the desired formation (1/s).

    Near convergence delta' = -k_p L_B(p*(t)) delta. For a similarity motion
    L_B(p*(t)) = (I (x) R) L_B0 (I (x) R)^T, so eta = (I (x) R)^T delta obeys the
    time-invariant eta' = -(k_p L_B0 + omega I (x) K) eta. The rate is the smallest
    real part of its eigenvalues on the complement of span(U) (the centroid).
    """
    n, d = motion.n, motion.d
    g0 = bearings(motion.shape_m, graph.tails, graph.heads)
    a = kp * bearing_laplacian(graph, g0) + motion.rotation_rate_rad_s * np.kron(np.eye(n), motion.generator)
    u = np.kron(np.ones((n, 1)), np.eye(d)) / np.sqrt(n)
    q, _ = np.linalg.qr(np.eye(n * d) - u @ u.T)
    basis = q[:, : n * d - d]
    return float(np.linalg.eigvals(basis.T @ a @ basis).real.min())


@dataclass(frozen=True, slots=True)
class Summary:
    """The figures ``bpe-mav simulate`` reports (``to_json`` gives its JSON keys).

    |delta|^2 = n |centroid - centroid(0)|^2 + shape_error^2: the ideal law keeps the
    centroid of p~ (it is in the null space of the bearings); a real swarm can move it (a
    drift the vehicles' estimates share, say), and no bearing-only law brings it back.

    Attributes
    ----------
    t_s, p_tilde_norm, delta_norm
        Series: time (s), |p~| and |delta| (m).
    centroid
        (d,) the centroid of p~ at the end (m).
    centroid_drift_m
        Its largest change from t = 0 (m).
    min_distance_m, min_distance_time_s, min_distance_pair
        The closest approach of two agents (Assumption 3), when, and which (0-based).
    time_to_delta
        The time after which |delta| stays below 1e-2 m (s), or None (JSON:
        ``time_to_delta_1e-2_s``).
    decay_rate_per_s
        Least squares on log|delta| between 30% of |delta(0)| and the error floor (1/s), or None.
    saturated_fraction
        The share of agent-steps whose command was saturated.
    shape_error_m
        |p~ - its centroid| at the end: the part of |delta| that bearings see (m).
    """

    t_s: np.ndarray
    p_tilde_norm: np.ndarray
    delta_norm: np.ndarray
    centroid: np.ndarray
    centroid_drift_m: float
    min_distance_m: float
    min_distance_time_s: float
    min_distance_pair: tuple[int, int]
    time_to_delta: float | None
    decay_rate_per_s: float | None
    saturated_fraction: float
    shape_error_m: float

    def to_json(self, every_s: float = 0.1) -> dict:
        """A JSON-ready dict; agents 1-based, as in scenario files. The series keep one
        sample every ``every_s`` at most, first and last included."""
        keep = sample_indices(self.t_s, every_s)
        return {
            "t_s": self.t_s[keep].tolist(),
            "p_tilde_norm": self.p_tilde_norm[keep].tolist(),
            "delta_norm": self.delta_norm[keep].tolist(),
            "final_p_tilde_norm": float(self.p_tilde_norm[-1]),
            "final_delta_norm": float(self.delta_norm[-1]),
            "centroid": self.centroid.tolist(),
            "centroid_drift_m": self.centroid_drift_m,
            "final_shape_error_m": self.shape_error_m,
            "min_distance_m": self.min_distance_m,
            "min_distance_time_s": self.min_distance_time_s,
            "min_distance_pair": [self.min_distance_pair[0] + 1, self.min_distance_pair[1] + 1],
            "time_to_delta_1e-2_s": self.time_to_delta,
            "decay_rate_per_s": self.decay_rate_per_s,
            "saturated_fraction": self.saturated_fraction,
        }


def sample_indices(t_s: np.ndarray, every_s: float) -> np.ndarray:
    """Indices keeping one sample every ``every_s`` (at most) of a uniform series, first and last included."""
    if t_s.size < 2:
        return np.arange(t_s.size)
    stride = max(1, int(round(every_s / float(t_s[1] - t_s[0]))))
    idx = np.arange(0, t_s.size, stride)
    return idx if idx[-1] == t_s.size - 1 else np.append(idx, t_s.size - 1)


def summarize(t_s: np.ndarray, positions_m: np.ndarray, desired_m: np.ndarray, saturated: np.ndarray) -> Summary:
    """Convergence figures of a sampled trajectory."""
    p_tilde = positions_m - desired_m
    centroids = p_tilde.mean(axis=1)  # (N, d)
    delta = norms(delta_series(positions_m, desired_m))
    dist, idx, pair = min_distance(positions_m)
    return Summary(
        t_s=t_s,
        p_tilde_norm=norms(p_tilde),
        delta_norm=delta,
        centroid=centroids[-1],
        centroid_drift_m=float(np.max(np.linalg.norm(centroids - centroids[0], axis=1))),
        min_distance_m=dist,
        min_distance_time_s=float(t_s[idx]),
        min_distance_pair=pair,
        time_to_delta=time_below(t_s, delta, DELTA_THRESHOLD),
        decay_rate_per_s=decay_rate(t_s, delta),
        saturated_fraction=float(saturated.mean()) if saturated.size else 0.0,
        shape_error_m=float(np.linalg.norm(p_tilde[-1] - centroids[-1])),
    )
