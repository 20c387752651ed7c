"""PNG figures like the paper's (section V, Figs. 2-5), drawn with matplotlib's Agg backend.

- ``formation.png``: snapshots of the actual and the desired formation, every agent's
  path and desired path in its colour, agents numbered; a 3-D view for d = 3.
- ``errors.png``: |p_tilde| and |delta| against time on a log axis, with the threshold.
- ``link.png`` (analyze): the age of the bearings each vehicle used, per second.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# Per-agent paths and numbers are drawn up to this many agents (beyond: snapshots only).
AGENTS_DRAWN = 40
# Series that differ by less than this (relative) everywhere are drawn as one line.
SAME_SERIES_RTOL = 1e-9


def plot_formation(path: Path, *args, **kwargs) -> Path:
    """``formation_figure`` saved as a PNG."""
    return _save(formation_figure(*args, **kwargs), path)


def formation_figure(
    t_s: np.ndarray,
    positions_m: np.ndarray,
    desired_m: np.ndarray,
    edges: Sequence[tuple[int, int]],
    *,
    title: str,
    snapshot_times_s: Sequence[float] | None = None,
):
    """Snapshots of the formation with every agent's path (Figs. 2 and 4), a Figure.

    Each agent has its colour: its path solid, its desired path dashed. At each snapshot
    the actual formation is drawn with solid edges (markers from open at the first
    snapshot to filled at the last; the legend gives the times) and the desired one with
    dotted edges and crosses; agents are numbered at the last snapshot.
    """
    plt = _pyplot()
    n, d = positions_m.shape[1], positions_m.shape[2]
    if snapshot_times_s is None:
        snapshot_times_s = (t_s[0], 0.5 * (t_s[0] + t_s[-1]), t_s[-1])
    idx = [int(np.argmin(np.abs(t_s - ts))) for ts in snapshot_times_s]
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d") if d == 3 else fig.add_subplot()
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    if n <= AGENTS_DRAWN:
        for a in range(n):
            c = colours[a % len(colours)]
            ax.plot(*positions_m[:, a].T, color=c, lw=1.0, alpha=0.8)
            ax.plot(*desired_m[:, a].T, color=c, lw=0.8, ls="--", alpha=0.5)
    fills = np.linspace(1.0, 0.0, len(idx)) if len(idx) > 1 else np.zeros(1)  # white -> black faces
    for s, k in enumerate(idx):
        p, q = positions_m[k], desired_m[k]
        for i, j in edges:
            ax.plot(*np.stack([q[i], q[j]]).T, color="0.5", lw=0.7, ls=":")
            ax.plot(*np.stack([p[i], p[j]]).T, color="k", lw=0.8)
        ax.scatter(*q.T, s=28, marker="x", color="0.45", zorder=3, label="desired formation" if s == 0 else None)
        ax.scatter(*p.T, s=42, facecolors=str(fills[s]), edgecolors="k", zorder=4, label=f"t = {t_s[k]:.3g} s")
    if n <= AGENTS_DRAWN:
        last = positions_m[idx[-1]]
        span = float(np.ptp(positions_m[idx], axis=(0, 1)).max()) or 1.0
        for a in range(n):
            ax.text(*(last[a] + 0.02 * span), str(a + 1), fontsize=8, color=colours[a % len(colours)], fontweight="bold")
    ax.plot([], [], color="0.3", lw=1.0, label="path (colour: agent)")
    ax.plot([], [], color="0.3", lw=0.8, ls="--", label="desired path")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if d == 3:
        ax.set_zlabel("z (m)")
    else:
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, lw=0.3)
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    return fig


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def plot_errors(
    path: Path,
    t_s: np.ndarray,
    p_tilde_norm: np.ndarray,
    delta_norm: np.ndarray,
    *,
    title: str,
    reference: tuple[np.ndarray, np.ndarray, str] | None = None,
) -> Path:
    """|p_tilde| and |delta| against time on a log axis (Figs. 3 and 5): ``error_series``,
    with the 1e-2 m threshold of the time-to figure."""
    return plot_series(path, error_series(t_s, p_tilde_norm, delta_norm, reference), title=title, ylabel="norm (m)", log=True,
                       threshold=(1e-2, "1e-2 m (time-to threshold)"))


def error_series(t_s: np.ndarray, p_tilde_norm: np.ndarray, delta_norm: np.ndarray,
                 reference: tuple[np.ndarray, np.ndarray, str] | None = None) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """The named series of errors.png: |p~| and |delta|, or one line when they coincide
    (a centroid that starts where it should), then the optional reference (offline law)."""
    if np.allclose(p_tilde_norm, delta_norm, rtol=SAME_SERIES_RTOL, atol=0.0):
        series = [(t_s, delta_norm, "|p~| = |delta| (the centroid starts where it should: p~ = delta)")]
    else:
        series = [(t_s, p_tilde_norm, "|p~| = |p - p*|"), (t_s, delta_norm, "|delta| (p~ less its centroid)")]
    return series + ([reference] if reference is not None else [])


def plot_series(path: Path, *args, **kwargs) -> Path:
    """``series_figure`` saved as a PNG."""
    return _save(series_figure(*args, **kwargs), path)


def series_figure(
    series: list[tuple[np.ndarray, np.ndarray, str]], *, title: str, ylabel: str, log: bool = False,
    threshold: tuple[float, str] | None = None,
):
    """Several named series against time (errors, mu(T) over time, observer error). Later
    series are drawn thinner and dashed over earlier ones, so coinciding lines stay visible."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    styles = ("-", "--", ":", "-.")
    for k, (t, y, label) in enumerate(series):
        (ax.semilogy if log else ax.plot)(t, np.maximum(y, 1e-16) if log else y, styles[k % 4], lw=max(2.2 - 0.6 * k, 0.8), label=label)
    if threshold is not None:
        ax.axhline(threshold[0], color="0.6", lw=0.8, ls="-.", label=threshold[1])
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=8)
    return fig


def plot_link(path: Path, *args, **kwargs) -> Path:
    """``link_figure`` saved as a PNG."""
    return _save(link_figure(*args, **kwargs), path)


def link_figure(ages: dict[int, tuple[np.ndarray, np.ndarray]], *, title: str, bin_s: float = 1.0):
    """Per vehicle (a row each, up to 6; all together beyond), the age of the oldest bearing
    used at each step, summarised per ``bin_s``: the mean as a line, the worst as a shaded
    band from it, in milliseconds. ages: sysid -> (step times (s), ages (s))."""
    plt = _pyplot()
    groups = {f"vehicle {v}": ages[v] for v in sorted(ages)} if len(ages) <= 6 else {
        f"all {len(ages)} vehicles": (np.concatenate([t for t, _ in ages.values()]), np.concatenate([a for _, a in ages.values()]))}
    fig, axes = plt.subplots(len(groups), 1, figsize=(7, 1.5 * len(groups) + 0.9), sharex=True, squeeze=False)
    for ax, (label, (t, age)) in zip(axes[:, 0], groups.items()):
        ok = np.isfinite(age)
        t, age = t[ok], 1e3 * age[ok]
        if t.size:
            edges = np.arange(np.floor(t.min() / bin_s) * bin_s, t.max() + bin_s, bin_s)
            which = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(edges) - 1)
            count = np.bincount(which, minlength=len(edges))
            mean = np.bincount(which, age, minlength=len(edges)) / np.maximum(count, 1)
            worst = np.full(len(edges), -np.inf)
            np.maximum.at(worst, which, age)
            has = count > 0
            centre = edges[has] + 0.5 * bin_s
            ax.fill_between(centre, mean[has], worst[has], color="C0", alpha=0.25, lw=0, label=f"worst in {bin_s:g} s")
            ax.plot(centre, mean[has], color="C0", lw=1.2, label=f"mean over {bin_s:g} s")
        ax.text(0.01, 0.9, label, transform=ax.transAxes, va="top", fontsize=8, bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8})
        ax.set_ylabel("age (ms)")
        ax.set_ylim(bottom=0)
        ax.grid(True, lw=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper right", ncol=2)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle(title, fontsize=10)
    return fig


def plot_response(path: Path, vehicles: dict, *, title: str, t0_s: float = 0.0) -> Path:
    """Per vehicle, commanded against achieved velocity (north) and the fitted response.

    vehicles: sysid -> {"t_cmd", "v_cmd" (M, 2: north, east), "t_meas", "v_meas", "model":
    [(t, v (N, 2))], "fits"}; times on the vehicle's clock (s), shown from ``t0_s`` on.
    """
    plt = _pyplot()
    rows = sorted(vehicles)[:6]
    fig, axes = plt.subplots(len(rows), 1, figsize=(8, 1.9 * len(rows) + 0.6), sharex=True, squeeze=False)
    for ax, v in zip(axes[:, 0], rows):
        d = vehicles[v]
        ax.step(d["t_cmd"] - t0_s, d["v_cmd"][:, 0], where="post", lw=0.8, color="0.55", label="commanded")
        ax.plot(d["t_meas"] - t0_s, d["v_meas"][:, 0], lw=1.2, color="C0", label="achieved")
        for k, (g, vm) in enumerate(d["model"]):
            ax.plot(g - t0_s, vm[:, 0], "--", lw=1.0, color="C3", label="fitted response" if k == 0 else None)
        fit = d["fits"][-1].velocity.response if d["fits"] else None
        text = f"vehicle {v}" + (f": delay {fit.delay_s:.2f} s, lag {fit.tau_s:.2f} s" if fit else "")
        ax.text(0.01, 0.92, text, transform=ax.transAxes, va="top", fontsize=8,
                bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8})
        ax.set_ylabel("v north (m/s)")
        ax.grid(True, lw=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper right", ncol=3)
    axes[-1, 0].set_xlabel("vehicle time (s)")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


# A study's metrics drawn against each axis (bpe_mav/sweeps.py): label and log scale.
STUDY_METRICS = {"final_delta_m": ("final |delta| (m)", True), "decay_rate_per_s": ("decay rate of |delta| (1/s)", False)}
STUDY_LINES = 6  # lines per plot (the other axes' combinations); beyond: pooled


def plot_study(folder: Path, study, rows: list[dict]) -> list[Path]:
    """``METRIC-vs-AXIS.png`` for each metric and axis: the seeds' median as a line, their
    low to high as a band, one line per combination of the other axes (pooled beyond
    STUDY_LINES), and a flown study's offline prediction dashed; ``decay_rate-vs-mu.png``
    when mu(T) differs between points (Theorem 1: the rate grows with the margin)."""
    ok = [r for r in rows if r.get("status") == "ok"]
    if not ok:
        return []
    folder.mkdir(parents=True, exist_ok=True)
    made = []
    names = study.axis_names
    for axis in names:
        others = [a for a in names if a != axis]
        combos = sorted({tuple(json.dumps(r.get(a)) for a in others) for r in ok})
        pooled = len(combos) > STUDY_LINES
        values = sorted({json.dumps(r.get(axis)) for r in ok}, key=lambda v: (isinstance(json.loads(v), str), json.loads(v)))
        numeric = all(isinstance(json.loads(v), (int, float)) and not isinstance(json.loads(v), bool) for v in values)
        xs = [json.loads(v) for v in values]
        for metric, (label, log) in STUDY_METRICS.items():
            plt = _pyplot()
            fig, ax = plt.subplots(figsize=(6.4, 4.2))
            for combo in ([None] if pooled else combos):
                mine = ok if combo is None else [r for r in ok if tuple(json.dumps(r.get(a)) for a in others) == combo]
                name = "all settings pooled" if combo is None else (", ".join(f"{a} = {json.loads(c)}" for a, c in zip(others, combo)) or metric)
                colour = None
                for series, style in ((metric, "-"), ("predicted_final_delta_m", "--")):
                    if series == "predicted_final_delta_m" and (metric != "final_delta_m" or study.runs == "simulate"):
                        continue
                    stats = []
                    for v in values:
                        ys = [r[series] for r in mine if json.dumps(r.get(axis)) == v and r.get(series) is not None]
                        stats.append((np.median(ys), min(ys), max(ys)) if ys else (np.nan, np.nan, np.nan))
                    med, lo, hi = (np.array(c, dtype=float) for c in zip(*stats))
                    x = np.array(xs, dtype=float) if numeric else np.arange(len(xs))
                    line, = ax.plot(x, med, style, marker="o", ms=3, color=colour,
                                    label=name if style == "-" else f"{name} (offline law)")
                    colour = line.get_color()
                    if style == "-" and len(study.seeds) > 1:
                        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
            if not numeric:
                ax.set_xticks(np.arange(len(xs)), [str(x) for x in xs])
            if log:
                ax.set_yscale("log")
            ax.set_xlabel(axis)
            ax.set_ylabel(label)
            ax.set_title(f"{study.name}: median over {len(study.seeds)} seed(s), band low-high", fontsize=9)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
            made.append(_save(fig, folder / f"{metric}-vs-{axis.replace('.', '_')}.png"))
    mus = [r for r in ok if r.get("mu") is not None]
    if len({r["mu"] for r in mus}) > 1:
        plt = _pyplot()
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        fitted = [r for r in mus if r.get("decay_rate_per_s") is not None]
        ax.plot([r["mu"] for r in fitted], [r["decay_rate_per_s"] for r in fitted], "o", ms=4,
                label=("flown" if study.runs != "simulate" else "offline law") + ", fitted to |delta|")
        ax.plot([r["mu"] for r in mus], [r["linearised_rate_per_s"] for r in mus], "x", ms=4, label="linearised about p*")
        ax.set_xlabel(f"mu(T) (s), T = {study.mu_window_s:g} s (Definition 3)")
        ax.set_ylabel("decay rate of |delta| (1/s)")
        ax.set_title(f"{study.name}: convergence rate against the BPE margin", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
        made.append(_save(fig, folder / "decay_rate-vs-mu.png"))
    return made
