"""Oriented undirected graphs: incidence matrix, Laplacian, connectivity (paper, section II-B).

Agents are numbered ``0 .. n-1`` inside the core (scenario files and reports use
1-based numbers). Edge ``k = (i, j)`` is oriented from its tail ``i`` to its head
``j``, so its edge vector is ``e_k = p_j - p_i`` and its bearing ``g_k = g_ij``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Graph:
    """An oriented graph on ``n`` agents.

    n: number of agents.
    edges: ``(tail, head)`` pairs, 0-based, no self loops, no repeated pair.
    """

    n: int
    edges: tuple[tuple[int, int], ...]

    def __post_init__(self) -> None:
        if self.n < 2:
            raise ValueError(f"a formation needs at least 2 agents, got n={self.n}")
        seen: set[frozenset[int]] = set()
        for k, (i, j) in enumerate(self.edges):
            if not (0 <= i < self.n and 0 <= j < self.n):
                raise ValueError(f"edge {k} = ({i}, {j}) names an agent outside 0..{self.n - 1}")
            if i == j:
                raise ValueError(f"edge {k} = ({i}, {j}) is a self loop")
            pair = frozenset((i, j))
            if pair in seen:
                raise ValueError(f"edge {k} = ({i}, {j}) repeats an earlier edge")
            seen.add(pair)

    @property
    def m(self) -> int:
        """Number of edges."""
        return len(self.edges)

    @property
    def tails(self) -> np.ndarray:
        """Tail agent of every edge, shape (m,)."""
        return np.array([e[0] for e in self.edges], dtype=np.intp)

    @property
    def heads(self) -> np.ndarray:
        """Head agent of every edge, shape (m,)."""
        return np.array([e[1] for e in self.edges], dtype=np.intp)

    def neighbours(self, i: int) -> tuple[int, ...]:
        """N_i: the agents sharing an edge with agent ``i``, in edge order."""
        return tuple(b if a == i else a for a, b in self.edges if i in (a, b))


def edges_to_agents(n: int, tails: np.ndarray, heads: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Hbar^T y: sum each edge quantity y_k (m, d) into its head (+) and tail (-), shape (n, d)."""
    out = np.empty((n, y.shape[1]))
    for c in range(y.shape[1]):
        out[:, c] = np.bincount(heads, y[:, c], minlength=n) - np.bincount(tails, y[:, c], minlength=n)
    return out


def complete_graph(n: int) -> Graph:
    """Every pair ``i < j`` joined, oriented ``i -> j``."""
    return Graph(n, tuple((i, j) for i in range(n) for j in range(i + 1, n)))


def path_graph(n: int) -> Graph:
    """``0 - 1 - ... - n-1``, oriented along the path."""
    return Graph(n, tuple((i, i + 1) for i in range(n - 1)))


def incidence_matrix(graph: Graph) -> np.ndarray:
    """H (m, n): ``H[k, head] = 1``, ``H[k, tail] = -1``, so ``H p`` stacks the edge vectors."""
    h = np.zeros((graph.m, graph.n))
    k = np.arange(graph.m)
    h[k, graph.heads] = 1.0
    h[k, graph.tails] = -1.0
    return h


def laplacian(graph: Graph, d: int) -> np.ndarray:
    """L = Hbar^T Hbar with Hbar = H (x) I_d, shape (dn, dn) (eq. Laplacian): degrees on the
    diagonal, -1 for each edge (built without the m x n incidence matrix)."""
    t, h = graph.tails, graph.heads
    lap = np.diag(np.bincount(t, minlength=graph.n) + np.bincount(h, minlength=graph.n)).astype(float)
    np.add.at(lap, (t, h), -1.0)
    np.add.at(lap, (h, t), -1.0)
    return np.kron(lap, np.eye(d))


def components(graph: Graph) -> int:
    """Number of connected components (union-find)."""
    parent = list(range(graph.n))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, j in graph.edges:
        ri, rj = root(i), root(j)
        if ri != rj:
            parent[ri] = rj
    return len({root(a) for a in range(graph.n)})


def is_connected(graph: Graph) -> bool:
    """True when the graph has a spanning tree (Assumption 1)."""
    return components(graph) == 1


def is_acyclic(graph: Graph) -> bool:
    """True when the graph has no circuit: a forest has ``m = n - components`` edges."""
    return graph.m == graph.n - components(graph)
