"""PNG figures like the paper's (section V, Figs. 2-5), drawn with matplotlib's Agg backend.

- ``formation.png``: snapshots of the formation (void circles at t = 0), the edges,
  agent 1's actual path (grey) and desired path (dashed red); a 3-D view for d = 3.
- ``errors.png``: |p_tilde| and |delta| against time on a log axis.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_formation(
    path: Path,
    t_s: np.ndarray,
    positions_m: np.ndarray,
    desired_m: np.ndarray,
    edges: Sequence[tuple[int, int]],
    *,
    title: str,
    snapshot_times_s: Sequence[float] | None = None,
) -> Path:
    """Snapshots of the formation and agent 1's path (Figs. 2 and 4)."""
    plt = _pyplot()
    d = positions_m.shape[2]
    if snapshot_times_s is None:
        snapshot_times_s = (t_s[0], 0.5 * (t_s[0] + t_s[-1]), t_s[-1])
    idx = [int(np.argmin(np.abs(t_s - ts))) for ts in snapshot_times_s]
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d") if d == 3 else fig.add_subplot()
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    if d == 3:
        for a in range(positions_m.shape[1]):
            ax.plot(*positions_m[:, a].T, color=colours[a % len(colours)], lw=1.0, label=f"agent {a + 1}")
    else:
        ax.plot(*positions_m[:, 0].T, color="0.55", lw=1.2, label="agent 1")
    ax.plot(*desired_m[:, 0].T, "r--", lw=1.0, label="agent 1 desired")
    for s, k in enumerate(idx):
        p = positions_m[k]
        for i, j in edges:
            ax.plot(*np.stack([p[i], p[j]]).T, color="k", lw=0.8)
        face = "none" if s == 0 else "C0"
        ax.scatter(*p.T, s=40, facecolors=face, edgecolors="C0", zorder=3)
        ax.text(*p[0], f" t={t_s[k]:.0f} s", fontsize=8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if d == 3:
        ax.set_zlabel("z (m)")
    else:
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, lw=0.3)
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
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
    """|p_tilde| and |delta| against time on a log axis (Figs. 3 and 5); optional reference series."""
    series = [(t_s, p_tilde_norm, "|p~| = |p - p*|"), (t_s, delta_norm, "|delta|")]
    if reference is not None:
        series.append(reference)
    return plot_series(path, series, title=title, ylabel="norm (m)", log=True, threshold=1e-2)


def plot_series(
    path: Path, series: list[tuple[np.ndarray, np.ndarray, str]], *, title: str, ylabel: str, log: bool = False,
    threshold: float | None = None,
) -> Path:
    """Several named series against time (errors, mu(T) over time, observer error, bearing ages)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    styles = ("-", "--", ":", "-.")
    for k, (t, y, label) in enumerate(series):
        (ax.semilogy if log else ax.plot)(t, np.maximum(y, 1e-16) if log else y, styles[k % 4] if log else "-", label=label)
    if threshold is not None:
        ax.axhline(threshold, color="0.7", lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
