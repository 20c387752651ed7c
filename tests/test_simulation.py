"""Closed-loop behaviour: Lemma 6 (centroid), Theorem 2 (convergence, rate), sampling and delay."""

import numpy as np
import pytest

from bpe_mav.config import load_scenario
from bpe_mav.formation.generate import random_formation
from bpe_mav.formation.metrics import delta_series, linearised_rate, norms, summarize
from bpe_mav.formation.observer import observer_error, run_observer
from bpe_mav.vehicle.simulate import simulate_continuous, simulate_sampled


def load(configs, name):
    sc = load_scenario(configs / f"{name}.toml")
    return sc, sc.graph(), sc.motion(), sc.initial_positions()


@pytest.mark.parametrize("seed", range(6))
def test_centroid_is_invariant_and_delta_never_increases(seed):
    rng = np.random.default_rng(seed)
    graph, motion, p0 = random_formation(rng, 6, 2 + seed % 2, extra_edges=2, spread_m=6.0)
    run = simulate_continuous(graph, motion, p0, kp=1.0, duration_s=20.0, step_s=0.005)
    centroid = (run.positions_m - run.desired_m).mean(axis=1)
    assert np.abs(centroid - centroid[0]).max() < 1e-9  # Lemma 6
    delta = norms(delta_series(run.positions_m, run.desired_m))
    assert np.diff(delta).max() < 1e-10  # L = |delta|^2 / 2 is non-increasing (Theorem 2 proof)
    assert delta[-1] < delta[0]


def test_rk4_agrees_with_a_four_times_finer_reference(configs):
    _, graph, motion, p0 = load(configs, "paper_2d_square")
    coarse = simulate_continuous(graph, motion, p0, kp=1.0, duration_s=20.0, step_s=0.01, sample_s=0.02)
    fine = simulate_continuous(graph, motion, p0, kp=1.0, duration_s=20.0, step_s=0.0025, sample_s=0.02)
    assert np.abs(coarse.positions_m - fine.positions_m).max() < 1e-7


@pytest.mark.parametrize("name,kp", [("paper_2d_square", 1.0), ("paper_3d_pyramid", 0.5)])
def test_paper_scenarios_converge_at_the_linearised_rate(configs, name, kp):
    sc, graph, motion, p0 = load(configs, name)
    assert sc.control.kp == kp
    run = simulate_continuous(graph, motion, p0, kp=kp, duration_s=100.0, step_s=0.01)
    s = summarize(run.t_s, run.positions_m, run.desired_m, run.saturated)
    predicted = linearised_rate(graph, motion, kp)
    assert predicted > 0.05
    assert s.decay_rate_per_s == pytest.approx(predicted, rel=0.03)
    assert s.delta_norm[-1] < 1e-2 and s.time_to_delta is not None
    if name == "paper_2d_square":
        # the paper's initial centroid equals the desired one, so p_tilde -> 0 too
        assert s.p_tilde_norm[-1] < 1e-2 and np.abs(s.centroid).max() < 1e-12


def test_static_square_stalls(configs):
    _, graph, motion, p0 = load(configs, "static_square_tree")
    run = simulate_sampled(graph, motion, p0, kp=1.0, rate_hz=50.0, duration_s=100.0)
    delta = norms(delta_series(run.positions_m, run.desired_m))
    assert delta[-1] > 0.5 * delta[0]  # 3.74 m -> 2.42 m: no convergence
    assert delta[-1] > 0.99 * delta[len(delta) // 2]  # and no progress in the second half
    assert linearised_rate(graph, motion, 1.0) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("name", ["paper_2d_square", "paper_3d_pyramid"])
def test_sampled_law_with_exact_increment_stays_within_1_5_of_continuous(configs, name):
    sc, graph, motion, p0 = load(configs, name)
    kp = sc.control.kp
    cont = simulate_continuous(graph, motion, p0, kp=kp, duration_s=100.0, step_s=0.01)
    samp = simulate_sampled(graph, motion, p0, kp=kp, rate_hz=50.0, duration_s=100.0)
    d_cont = norms(delta_series(cont.positions_m, cont.desired_m))[-1]
    d_samp = norms(delta_series(samp.positions_m, samp.desired_m))[-1]
    assert d_samp / d_cont < 1.5


def test_sampled_law_tracks_the_desired_formation_exactly_when_started_on_it(configs):
    """Bearings then equal the desired ones, the feedback term is zero, and the exact
    increment moves every agent onto p*(t + dt): no drift at all."""
    _, graph, motion, _ = load(configs, "paper_2d_square")
    run = simulate_sampled(graph, motion, motion.positions(0.0), kp=1.0, rate_hz=10.0, duration_s=60.0)
    assert np.abs(run.positions_m - run.desired_m).max() < 1e-11


def test_stamping_bearings_cuts_the_delay_error_tenfold(configs):
    _, graph, motion, p0 = load(configs, "paper_2d_square")
    naive = simulate_sampled(graph, motion, p0, kp=1.0, rate_hz=50.0, duration_s=100.0, delay_s=0.2, stamp_bearings=False)
    stamped = simulate_sampled(graph, motion, p0, kp=1.0, rate_hz=50.0, duration_s=100.0, delay_s=0.2)
    e_naive = norms(naive.positions_m - naive.desired_m)[-1]
    e_stamped = norms(stamped.positions_m - stamped.desired_m)[-1]
    assert 0.7 < e_naive < 1.3  # the independent reference measured about 1.0
    assert e_stamped < e_naive / 10


def test_fractional_delay_interpolates_between_samples(configs):
    _, graph, motion, p0 = load(configs, "paper_2d_square")
    a = simulate_sampled(graph, motion, p0, kp=1.0, rate_hz=50.0, duration_s=20.0, delay_s=0.1)
    b = simulate_sampled(graph, motion, p0, kp=1.0, rate_hz=50.0, duration_s=20.0, delay_s=0.11)
    c = simulate_sampled(graph, motion, p0, kp=1.0, rate_hz=50.0, duration_s=20.0, delay_s=0.12)
    err = [norms(r.positions_m - r.desired_m)[-1] for r in (a, b, c)]
    assert min(err[0], err[2]) - 1e-6 <= err[1] <= max(err[0], err[2]) + 1e-6


def test_speed_limit_is_respected(configs):
    _, graph, motion, p0 = load(configs, "paper_2d_square")
    run = simulate_sampled(graph, motion, p0, kp=1.0, rate_hz=50.0, duration_s=30.0, max_speed_m_s=0.8)
    speed = np.linalg.norm(run.commands_m_s, axis=2)
    assert speed.max() <= 0.8 + 1e-12
    assert run.saturated[:50].any()


def test_observer_recovers_the_configuration_up_to_translation_theorem_1(configs):
    _, graph, motion, p0 = load(configs, "paper_2d_square")
    run = simulate_sampled(graph, motion, p0, kp=1.0, rate_hz=50.0, duration_s=100.0)
    guess = np.random.default_rng(1).normal(scale=3.0, size=p0.shape)
    est = run_observer(graph.tails, graph.heads, run.bearing_series, run.commands_m_s, 0.02, guess)
    err = observer_error(est, run.positions_m)
    assert err[-1] < 1e-2 * err[0]


def test_observer_does_not_converge_without_bpe(configs):
    _, graph, motion, p0 = load(configs, "static_square_tree")
    run = simulate_sampled(graph, motion, p0, kp=1.0, rate_hz=50.0, duration_s=100.0)
    guess = np.random.default_rng(1).normal(scale=3.0, size=p0.shape)
    est = run_observer(graph.tails, graph.heads, run.bearing_series, run.commands_m_s, 0.02, guess)
    err = observer_error(est, run.positions_m)
    assert err[-1] > 0.1 * err[0]
