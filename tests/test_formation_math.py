"""The paper's structural propositions on seeded random formations (section II-B, III)."""

import numpy as np
import pytest

from bpe_mav.formation.bearing import bearing_laplacian, bearings, projectors
from bpe_mav.formation.generate import random_connected_graph, random_formation
from bpe_mav.formation.graph import (
    Graph,
    complete_graph,
    edges_to_agents,
    incidence_matrix,
    is_acyclic,
    is_connected,
    laplacian,
    path_graph,
)
from bpe_mav.formation.observer import apply_bearing_laplacian

SEEDS = range(12)


def _case(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 9))
    d = int(rng.integers(2, 4))
    graph, motion, p0 = random_formation(rng, n, d, extra_edges=int(rng.integers(0, n)))
    return graph, motion, p0, d


@pytest.mark.parametrize("seed", SEEDS)
def test_bearing_laplacian_is_psd_with_translation_and_scale_in_its_null_space(seed):
    graph, _, p, d = _case(seed)
    lb = bearing_laplacian(graph, bearings(p, graph.tails, graph.heads))
    n = graph.n
    assert np.allclose(lb, lb.T, atol=1e-12)
    assert np.linalg.eigvalsh(lb).min() > -1e-12
    u = np.kron(np.ones((n, 1)), np.eye(d))  # U = 1_n (x) I_d
    assert np.abs(lb @ u).max() < 1e-12
    assert np.abs(lb @ p.reshape(-1)).max() < 1e-12  # span{U, p} in Null(L_B)
    assert np.linalg.matrix_rank(lb, tol=1e-9) <= d * n - d - 1


@pytest.mark.parametrize("seed", SEEDS)
def test_laplacian_rank_is_dn_minus_d_for_connected_graphs(seed):
    graph, _, _, d = _case(seed)
    assert is_connected(graph)
    lap = laplacian(graph, d)
    assert np.linalg.matrix_rank(lap) == d * graph.n - d
    h = incidence_matrix(graph)
    assert np.abs(h @ np.ones(graph.n)).max() == 0.0  # H 1_n = 0
    assert np.linalg.matrix_rank(h) == graph.n - 1


def test_disconnected_graph_has_more_null_space_and_is_reported():
    g = Graph(4, ((0, 1), (2, 3)))
    assert not is_connected(g)
    assert np.linalg.matrix_rank(laplacian(g, 2)) == 2 * 4 - 2 * 2


def test_acyclicity():
    assert is_acyclic(path_graph(5))
    assert not is_acyclic(complete_graph(4))
    rng = np.random.default_rng(3)
    tree = random_connected_graph(rng, 20)
    assert tree.m == 19 and is_acyclic(tree)
    assert not is_acyclic(random_connected_graph(rng, 20, extra_edges=1))


@pytest.mark.parametrize("seed", SEEDS)
def test_matrix_free_bearing_laplacian_matches_the_dense_one(seed):
    graph, _, p, d = _case(seed)
    g = bearings(p, graph.tails, graph.heads)
    x = np.random.default_rng(seed + 100).normal(size=p.shape)
    dense = bearing_laplacian(graph, g) @ x.reshape(-1)
    assert np.allclose(apply_bearing_laplacian(graph.tails, graph.heads, g, x).reshape(-1), dense, atol=1e-12)
    # Hbar^T y against the Kronecker product
    y = np.random.default_rng(seed).normal(size=(graph.m, d))
    hbar = np.kron(incidence_matrix(graph), np.eye(d))
    assert np.allclose(edges_to_agents(graph.n, graph.tails, graph.heads, y).reshape(-1), hbar.T @ y.reshape(-1))


def test_projector_properties():
    rng = np.random.default_rng(0)
    g = rng.normal(size=(50, 3))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    p = projectors(g)
    assert np.allclose(p @ p, p, atol=1e-12)  # idempotent
    assert np.abs(np.einsum("kij,kj->ki", p, g)).max() < 1e-12  # kills its own direction
    assert np.allclose(np.trace(p, axis1=1, axis2=2), 2.0)  # rank d - 1


def test_delta_is_the_formations_translation_and_its_shape():
    """|delta|^2 = n |c - c(0)|^2 + shape^2 (metrics.summarize): a translation of the whole
    formation, which bearings cannot see, and the shape error, which they can."""
    from bpe_mav.formation.metrics import summarize

    rng = np.random.default_rng(5)
    desired = rng.normal(size=(50, 6, 2))
    flown = desired + rng.normal(scale=0.1, size=desired.shape)
    flown[-1] = desired[-1] + [0.3, -0.4]  # at the end: the right shape, moved by 0.5 m
    s = summarize(np.arange(50) * 0.1, flown, desired, np.zeros(0))
    c0 = (flown[0] - desired[0]).mean(axis=0)
    moved = np.linalg.norm((flown[-1] - desired[-1]).mean(axis=0) - c0)
    assert s.shape_error_m < 1e-12
    assert s.delta_norm[-1] == pytest.approx(np.sqrt(6) * moved)
    flown[-1, 0] += [0.2, 0.0]  # one agent out of shape as well
    s = summarize(np.arange(50) * 0.1, flown, desired, np.zeros(0))
    moved = np.linalg.norm((flown[-1] - desired[-1]).mean(axis=0) - c0)
    assert s.delta_norm[-1] ** 2 == pytest.approx(6 * moved ** 2 + s.shape_error_m ** 2)
    assert s.shape_error_m == pytest.approx(0.2 * np.sqrt(5 / 6))
