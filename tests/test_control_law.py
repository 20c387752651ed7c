"""The control law (eq. ui): closed-form cases, stacked form, and no distance reaching it."""

import numpy as np
import pytest

from bpe_mav.formation.bearing import bearing_laplacian, bearings, edge_vectors
from bpe_mav.formation.control import PLAIN_UP_TO, agent_velocities, formation_velocity, saturate
from bpe_mav.formation.generate import random_formation
from bpe_mav.formation.graph import Graph


def test_two_agents_by_hand():
    # p1 = (0, 0), p2 = (2, 0); desired p*_12 = (0, 1); k_p = 1, v* = 0.
    # g_12 = (1, 0), pi = diag(0, 1), pi p*_12 = (0, 1)  ->  v1 = (0, -1), v2 = (0, 1).
    g = Graph(2, ((0, 1),))
    p = np.array([[0.0, 0.0], [2.0, 0.0]])
    v = formation_velocity(2, g.tails, g.heads, bearings(p, g.tails, g.heads), np.array([[0.0, 1.0]]), np.zeros((2, 2)), kp=1.0)
    assert np.allclose(v, [[0.0, -1.0], [0.0, 1.0]])


def test_three_agents_by_hand():
    # Path 1-2-3 at (0,0), (1,0), (1,1); p*_12 = p*_23 = (1, 1); k_p = 2.
    # v1 = -2 pi_(1,0) (1,1) = (0,-2); v3 = -2 pi_(0,-1) (-1,-1) = (2, 0);
    # v2 = -2 [pi_(-1,0) (-1,-1) + pi_(0,1) (1,1)] = -2 [(0,-1) + (1,0)] = (-2, 2).
    g = Graph(3, ((0, 1), (1, 2)))
    p = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    e_star = np.array([[1.0, 1.0], [1.0, 1.0]])
    v = formation_velocity(3, g.tails, g.heads, bearings(p, g.tails, g.heads), e_star, np.zeros((3, 2)), kp=2.0)
    assert np.allclose(v, [[0.0, -2.0], [-2.0, 2.0], [2.0, 0.0]])
    # the per-agent form gives the same for agent 2 (neighbours 1 and 3)
    g21 = np.array([[-1.0, 0.0], [0.0, 1.0]])
    v2 = agent_velocities(g21, np.array([[-1.0, -1.0], [1.0, 1.0]]), [0, 0], np.zeros((1, 2)), kp=[2.0])
    assert np.allclose(v2, [[-2.0, 2.0]])


@pytest.mark.parametrize("seed", range(8))
def test_stacked_law_is_minus_kp_lb_p_tilde_plus_v_star(seed):
    """v - v* = -k_p L_B(t) p_tilde (eq. tildep), and it matches the per-agent law, every
    agent at once (padded to the largest degree) and each alone."""
    rng = np.random.default_rng(seed)
    graph, motion, p = random_formation(rng, 6, 3, extra_edges=3)
    t, kp = 1.7, 0.8
    p_star, v_star = motion.positions(t), motion.velocities(t)
    g = bearings(p, graph.tails, graph.heads)
    v = formation_velocity(graph.n, graph.tails, graph.heads, g, edge_vectors(p_star, graph.tails, graph.heads), v_star, kp=kp)
    expected = -kp * bearing_laplacian(graph, g) @ (p - p_star).reshape(-1) + v_star.reshape(-1)
    assert np.allclose(v.reshape(-1), expected, atol=1e-12)
    owners, g_all, rel_all = [], [], []
    for i in range(graph.n):
        nbrs = graph.neighbours(i)
        gi = np.array([(p[j] - p[i]) / np.linalg.norm(p[j] - p[i]) for j in nbrs])
        rel = np.array([motion.relative(i, j, t) for j in nbrs])
        alone = agent_velocities(gi, rel, [0] * len(nbrs), v_star[i][None], kp=[kp])[0]
        assert np.allclose(alone, v[i], atol=1e-12)
        owners += [i] * len(nbrs)
        g_all.append(gi)
        rel_all.append(rel)
    g_all, rel_all = np.concatenate(g_all), np.concatenate(rel_all)
    together = agent_velocities(g_all, rel_all, owners, v_star, kp=[kp] * graph.n)
    assert np.allclose(together, v, atol=1e-12)
    # the same bits agent by agent, and in numpy's hands (many bearings) as in plain floats
    many = agent_velocities(np.tile(g_all, (4, 1)), np.tile(rel_all, (4, 1)), [r + graph.n * c for c in range(4) for r in owners],
                            np.tile(v_star, (4, 1)), kp=[kp] * 4 * graph.n)
    assert len(owners) * 4 > PLAIN_UP_TO >= len(owners)
    for i in range(graph.n):
        e = [k for k, r in enumerate(owners) if r == i]
        one = agent_velocities(g_all[e], rel_all[e], [0] * len(e), v_star[i][None], kp=[kp])[0]
        assert np.array_equal(together[i], one) and all(np.array_equal(many[i + graph.n * c], one) for c in range(4))


def test_scaling_every_neighbour_distance_leaves_the_command_unchanged():
    rng = np.random.default_rng(7)
    p_i = rng.normal(size=3)
    nbrs = rng.normal(size=(4, 3)) * 5
    rel_star = rng.normal(size=(4, 3))
    v_star = rng.normal(size=3)

    def command(neighbours):
        rel = neighbours - p_i
        return agent_velocities(rel / np.linalg.norm(rel, axis=1, keepdims=True), rel_star, [0] * 4, v_star[None], kp=[1.3])[0]

    base = command(nbrs)
    for factors in ([0.01, 1, 1, 1], [3, 0.5, 100, 7], rng.uniform(0.1, 10, size=4)):
        moved = p_i + np.asarray(factors)[:, None] * (nbrs - p_i)
        assert np.allclose(command(moved), base, atol=1e-12)


def test_the_law_refuses_anything_but_unit_vectors():
    with pytest.raises(ValueError, match="unit bearings"):
        agent_velocities(np.array([[2.0, 0.0]]), np.array([[0.0, 1.0]]), [0], np.zeros((1, 2)), kp=[1.0])
    with pytest.raises(ValueError, match="unit bearings"):  # among many, made by numpy
        agent_velocities(np.array([[1.0, 0.0]] * 30 + [[0.5, 0.0]]), np.ones((31, 2)), [0] * 31, np.zeros((1, 2)), kp=[1.0])
    g = Graph(2, ((0, 1),))
    with pytest.raises(ValueError, match="unit bearings"):
        formation_velocity(2, g.tails, g.heads, np.array([[0.5, 0.0]]), np.array([[0.0, 1.0]]), np.zeros((2, 2)), kp=1.0)


def test_saturation_keeps_direction_and_caps_speed():
    v = np.array([[3.0, 4.0], [0.3, 0.4]])
    out, mask = saturate(v, 2.0)
    assert np.allclose(out, [[1.2, 1.6], [0.3, 0.4]])
    assert mask.tolist() == [True, False]
    same, none = saturate(v, None)
    assert same is v and not none.any()
