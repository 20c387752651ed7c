"""The figures as a researcher reads them: what each one draws, counted on the Figure."""

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from bpe_mav.config import load_scenario
from bpe_mav.formation.metrics import delta_series, norms
from bpe_mav.vehicle.simulate import simulate_sampled
from bpe_mav.plots import error_series, formation_figure, link_figure


@pytest.fixture(scope="module")
def square(configs):
    sc = load_scenario(configs / "paper_2d_square.toml")
    run = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=1.0, rate_hz=50.0, duration_s=20.0)
    return sc, run


def test_formation_draws_every_agent_numbered_and_the_desired_shape_at_each_snapshot(square):
    """It drew agent 1's path only, no numbers, no desired shape, and times on the markers."""
    import matplotlib.pyplot as plt

    sc, run = square
    fig = formation_figure(run.t_s, run.positions_m, run.desired_m, sc.edges, title="t", snapshot_times_s=(0.0, 10.0, 20.0))
    ax = fig.axes[0]
    n, m = sc.n, len(sc.edges)
    lines = [ln for ln in ax.get_lines() if len(ln.get_xdata()) > 2]  # paths, not edges
    assert len(lines) == 2 * n  # every agent's path and desired path
    for a in range(n):  # each pair traces that agent
        np.testing.assert_allclose(lines[2 * a].get_xydata(), run.positions_m[:, a])
        np.testing.assert_allclose(lines[2 * a + 1].get_xydata(), run.desired_m[:, a])
    edges = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == 2]
    assert len(edges) == 2 * m * 3  # actual and desired edges at each of 3 snapshots
    desired_at_10 = run.desired_m[500]
    assert any(np.allclose(c.get_offsets(), desired_at_10) for c in ax.collections)  # the desired shape at t = 10 s
    assert sorted(t.get_text() for t in ax.texts) == [str(a + 1) for a in range(n)]  # numbered, no time on a marker
    labels = ax.get_legend_handles_labels()[1]
    assert {"t = 0 s", "t = 10 s", "t = 20 s", "desired formation"} <= set(labels)
    plt.close(fig)


def test_errors_draw_one_line_when_p_tilde_and_delta_coincide_and_name_the_threshold(square):
    sc, run = square
    d = norms(delta_series(run.positions_m, run.desired_m))
    p = norms(run.positions_m - run.desired_m)
    one = error_series(run.t_s, p, d, reference=(run.t_s, d, "offline"))
    assert [label for _, _, label in one] == ["|p~| = |delta| (the centroid starts where it should: p~ = delta)", "offline"]
    two = error_series(run.t_s, p + 0.1, d)
    assert [label for _, _, label in two] == ["|p~| = |p - p*|", "|delta| (p~ less its centroid)"]


def test_link_quality_is_a_row_per_vehicle_of_per_second_figures_in_ms():
    """It was one solid block: four vehicles' ages alternating 0/20 ms, overprinted, in 's'."""
    import matplotlib.pyplot as plt

    t = np.arange(0, 10, 0.02)
    ages = {v: (t, np.where(np.arange(t.size) % 2, 0.02, 0.0)) for v in (1, 2, 3, 4)}
    fig = link_figure(ages, title="link")
    assert len(fig.axes) == 4 and all(ax.get_ylabel() == "age (ms)" for ax in fig.axes)
    mean = fig.axes[0].get_lines()[0]
    assert len(mean.get_xdata()) == 10 and np.allclose(mean.get_ydata(), 10.0)  # 1 s bins, mean of 0 and 20 ms
    plt.close(fig)
    many = link_figure({v: ages[1] for v in range(1, 21)}, title="link")
    assert len(many.axes) == 1  # 20 vehicles together
    plt.close(many)
