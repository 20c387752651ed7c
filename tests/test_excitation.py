"""PE and BPE margins (Definitions 2-4, Lemmas 1, 3, 4) against closed forms."""

import numpy as np
import pytest

from bpe_mav.formation.bearing import bearings
from bpe_mav.formation.excitation import (
    bpe_margins,
    desired_excitation,
    edge_margins,
    excitation_report,
    smallest_eigenvalue,
    window_integrals,
)
from bpe_mav.formation.generate import random_formation
from bpe_mav.formation.graph import Graph, complete_graph, incidence_matrix, is_acyclic, path_graph
from bpe_mav.formation.trajectory import SimilarityMotion


def rotating_bearing(omega, t):
    return np.stack([np.cos(omega * t), np.sin(omega * t)], axis=-1)


@pytest.mark.parametrize("omega,window", [(np.pi / 6, 10.0), (0.2, 3.0), (1.0, 2.0)])
def test_pe_margin_of_a_rotating_bearing_matches_closed_form(omega, window):
    """int pi_g over [t, t+T] for g = (cos wt, sin wt) has lambda_min = T/2 - |sin(wT)| / (2w)."""
    dt = 0.001
    t = np.arange(0, 3 * window, dt)
    g = rotating_bearing(omega, t)[:, None, :]
    margin = edge_margins(window_integrals(g, dt, window))[0]
    expected = window / 2 - abs(np.sin(omega * window)) / (2 * omega)
    assert margin == pytest.approx(expected, rel=1e-5)


def test_constant_bearing_is_not_pe():
    g = np.tile(np.array([0.6, 0.8]), (500, 1, 1))
    assert edge_margins(window_integrals(g, 0.01, 2.0))[0] < 1e-12


def square(rate):
    return SimilarityMotion(
        shape_m=np.array([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]]),
        center_m=np.zeros(2),
        velocity_m_s=np.array([0.1, 0.0]),
        rotation_rate_rad_s=rate,
    )


def test_tree_bpe_margin_equals_the_smallest_edge_margin_lemma_4():
    rep = desired_excitation(path_graph(4), square(-np.pi / 6), horizon_s=40.0, window_s=10.0)
    assert rep.bpe and rep.acyclic and "Lemma 4" in rep.lemma
    assert rep.mu == pytest.approx(rep.edge_margins.min(), rel=1e-9)
    assert rep.mu == pytest.approx(5 - abs(np.sin(5 * np.pi / 3)) / (np.pi / 3), rel=1e-3)


def test_static_square_is_not_bpe():
    rep = desired_excitation(path_graph(4), square(0.0), horizon_s=40.0, window_s=10.0)
    assert not rep.bpe
    assert rep.mu < 1e-9 and (rep.edge_margins < 1e-9).all()


def test_rigid_formation_needs_one_pe_bearing_lemma_3():
    """A generic quadrilateral on the complete graph is bearing rigid (rank L_B = dn-d-1):
    rotating, its bearings are PE and it is BPE; only translating, no bearing is PE and
    it is not BPE, rigid as it is."""
    motion = SimilarityMotion(
        shape_m=np.array([[0.0, 0.0], [2.0, 0.1], [1.7, 1.9], [-0.2, 1.1]]),
        center_m=np.zeros(2), velocity_m_s=np.zeros(2), rotation_rate_rad_s=0.3,
    )
    rep = desired_excitation(complete_graph(4), motion, horizon_s=30.0, window_s=5.0)
    assert rep.bearing_laplacian_rank == rep.rigid_rank == 5
    assert "Lemma 3" in rep.lemma and rep.bpe
    still = SimilarityMotion(shape_m=motion.shape_m, center_m=motion.center_m, velocity_m_s=np.array([0.5, 0.0]))
    assert not desired_excitation(complete_graph(4), still, horizon_s=30.0, window_s=5.0).bpe


def test_bpe_margin_is_minimised_over_window_starts():
    """A bearing that rotates only during [0, 10] s: windows that start later see nothing."""
    dt = 0.01
    t = np.arange(0, 30, dt)
    theta = np.minimum(t, 10.0) * 0.5
    g = np.stack([np.cos(theta), np.sin(theta)], axis=-1)[:, None, :]
    graph = Graph(2, ((0, 1),))
    mu = bpe_margins(graph, window_integrals(g, dt, 5.0))
    assert mu[0] > 0.5 and mu[-1] < 1e-9
    assert not excitation_report(graph, g, dt, 5.0).bpe


@pytest.mark.parametrize("d", [2, 3])
def test_closed_form_smallest_eigenvalue_matches_eigvalsh(d):
    """Random PSD matrices, rank-deficient ones (integrals of one fixed bearing), 0 and c I."""
    rng = np.random.default_rng(7)
    a = rng.normal(size=(2000, d, d))
    psd = a @ np.swapaxes(a, -1, -2)
    g = rng.normal(size=(500, d))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    fixed = 3.0 * (np.eye(d) - g[:, :, None] * g[:, None, :])  # lambda_min = 0 exactly
    batch = np.concatenate([psd, fixed, np.zeros((1, d, d)), 2.5 * np.eye(d)[None]])
    assert np.abs(smallest_eigenvalue(batch) - np.linalg.eigvalsh(batch)[:, 0]).max() < 1e-9


def test_bpe_margin_on_a_graph_with_cycles_matches_the_edge_basis_form():
    """Definition 3 on w = Hbar x with an orthonormal basis B of range(Hbar): lambda_min(B^T W B)."""
    rng = np.random.default_rng(3)
    graph, motion, _ = random_formation(rng, 7, 3, extra_edges=6)
    t = np.arange(0, 20.0, 0.05)
    g = bearings(motion.positions(t), graph.tails, graph.heads)
    integrals = window_integrals(g, 0.05, 5.0)
    h = incidence_matrix(graph)
    u, sv, _ = np.linalg.svd(h, full_matrices=False)
    basis = u[:, sv > 1e-9]
    k, m, d, _ = integrals.shape
    r = basis.shape[1]
    block = np.einsum("ka,kb,wkij->waibj", basis, basis, integrals).reshape(k, r * d, r * d)
    reference = np.maximum(np.linalg.eigvalsh(block)[:, 0], 0.0)
    assert not is_acyclic(graph)
    np.testing.assert_allclose(bpe_margins(graph, integrals), reference, atol=1e-9)
    assert reference.min() > 0.01


def test_a_large_graph_with_cycles_searches_fewer_window_starts_within_budget(monkeypatch):
    """Past its work budget, check evaluates mu at evenly spread window starts and says how far apart."""
    import bpe_mav.formation.excitation as excitation

    motion = SimilarityMotion(shape_m=np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]]), center_m=np.array([2.0, 1.5]),
                              velocity_m_s=np.zeros(2), rotation_rate_rad_s=0.2)
    full = desired_excitation(complete_graph(4), motion, horizon_s=40.0, window_s=5.0)
    monkeypatch.setattr(excitation, "MARGIN_FLOPS", 3.0 * 8**3 * 50)  # room for 50 eigenproblems of size nd = 8
    coarse = desired_excitation(complete_graph(4), motion, horizon_s=40.0, window_s=5.0)
    assert full.mu_stride_s == pytest.approx(0.05) and coarse.mu_stride_s == pytest.approx(35.0 / 49)
    assert full.mu <= coarse.mu <= full.mu * 1.01  # a uniformly rotating formation: mu(t) is nearly flat
    np.testing.assert_array_equal(full.edge_margins, coarse.edge_margins)  # edges always see every window
