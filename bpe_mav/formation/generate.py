"""Seeded random formations, for property tests and benchmarks (randomness is an input)."""

from __future__ import annotations

import numpy as np

from bpe_mav.formation.graph import Graph
from bpe_mav.formation.trajectory import SimilarityMotion


def random_connected_graph(rng: np.random.Generator, n: int, extra_edges: int = 0) -> Graph:
    """A random spanning tree (each agent joins an earlier one) plus ``extra_edges`` random chords."""
    order = rng.permutation(n)
    edges = {(int(order[rng.integers(0, k)]), int(order[k])) for k in range(1, n)}
    pairs = {frozenset(e) for e in edges}
    target = min(len(edges) + extra_edges, n * (n - 1) // 2)
    while len(edges) < target:
        i, j = (int(a) for a in rng.choice(n, size=2, replace=False))
        if frozenset((i, j)) not in pairs:
            pairs.add(frozenset((i, j)))
            edges.add((i, j))
    return Graph(n, tuple(sorted(edges)))


def random_formation(
    rng: np.random.Generator,
    n: int,
    d: int,
    *,
    extra_edges: int = 0,
    spread_m: float = 10.0,
    rotation_rate_rad_s: float = 0.3,
    offset_m: float = 1.0,
) -> tuple[Graph, SimilarityMotion, np.ndarray]:
    """A rotating (hence BPE) desired formation on a random connected graph, and initial positions.

    Desired shape uniform in a cube of side ``spread_m``; initial positions perturbed by
    ``offset_m`` per coordinate; rotation about a random axis (3-D) at the given rate.
    Returns (graph, motion, initial positions (n, d)).
    """
    graph = random_connected_graph(rng, n, extra_edges)
    shape = rng.uniform(-0.5 * spread_m, 0.5 * spread_m, size=(n, d))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    motion = SimilarityMotion(
        shape_m=shape,
        center_m=shape.mean(axis=0),
        velocity_m_s=rng.normal(scale=0.2, size=d),
        rotation_rate_rad_s=rotation_rate_rad_s,
        axis=axis,
    )
    initial = shape + rng.uniform(-offset_m, offset_m, size=(n, d))
    return graph, motion, initial
