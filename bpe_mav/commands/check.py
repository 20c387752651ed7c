"""`bpe-mav check`: is the desired formation bearing persistently exciting?"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from bpe_mav.commands.args import positive, write_json
from bpe_mav.config import load_scenario
from bpe_mav.errors import ConfigError
from bpe_mav.formation.excitation import ExcitationReport, desired_excitation
from bpe_mav.scenario import Scenario


EDGES_LISTED = 20


def _edge_label(scenario: Scenario, k: int) -> str:
    i, j = scenario.edges[k]
    return f"{i + 1}-{j + 1}"


def excitation_json(scenario: Scenario, report: ExcitationReport) -> dict:
    return {
        "scenario": scenario.name,
        "bpe": report.bpe,
        "window_s": report.window_s,
        "mu": report.mu,
        "mu_per_window": report.mu / report.window_s,
        "mu_stride_s": report.mu_stride_s,
        "edges": [
            {"edge": [i + 1, j + 1], "pe_margin": float(mk), "pe": bool(pe)}
            for (i, j), mk, pe in zip(scenario.edges, report.edge_margins, report.edge_is_pe)
        ],
        "bearing_laplacian_rank": report.bearing_laplacian_rank,
        "rigid_rank": report.rigid_rank,
        "connected": report.connected,
        "acyclic": report.acyclic,
        "lemma": report.lemma,
    }


def cmd_check(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.config)
    horizon = args.horizon if args.horizon is not None else scenario.duration_s
    if args.window >= horizon:
        raise ConfigError(f"--window {args.window:g} s must be shorter than the horizon {horizon:g} s")
    report = desired_excitation(scenario.graph(), scenario.motion(), horizon_s=horizon, window_s=args.window)
    t = report.window_s
    out = sys.stdout
    print(f"{scenario.name}: {scenario.n} agents, {len(scenario.edges)} edges, d = {scenario.dimension} ({scenario.source})", file=out)
    shape = ("connected" if report.connected else "NOT connected") + (", acyclic" if report.acyclic else ", with cycles")
    print(f"graph: {shape}; rank L_B = {report.bearing_laplacian_rank} (bearing rigid: {report.rigid_rank})", file=out)
    print(f"  {report.lemma}", file=out)
    print(f"window T = {t:g} s, starts over [0, {horizon - t:g}] s", file=out)
    margins, pe = report.edge_margins, report.edge_is_pe
    shown = range(len(margins)) if len(margins) <= EDGES_LISTED else (
        [int(k) for k in np.argsort(margins, kind="stable")[:EDGES_LISTED]])
    if len(margins) > EDGES_LISTED:
        print(f"  {len(margins)} edges, {int(pe.sum())} PE; the {EDGES_LISTED} smallest margins (all edges: --json):", file=out)
    for k in shown:
        print(f"  edge {_edge_label(scenario, k):>7}  PE margin {margins[k]:9.4g} s ({margins[k] / t:6.4f} T)  {'PE' if pe[k] else 'not PE'}", file=out)
    verdict = "yes" if report.bpe else "NO"
    searched = "" if report.mu_stride_s <= 1.5 * report.sample_s else f", over window starts {report.mu_stride_s:.3g} s apart (a graph this large)"
    print(f"BPE: {verdict}, mu(T) = {report.mu:.4g} s ({report.mu / t:.4f} T){searched}", file=out)
    if args.json:
        write_json(args.json, excitation_json(scenario, report))
    return 0 if report.bpe else 1


def add(sub) -> None:
    p = sub.add_parser("check", help="is the desired formation bearing persistently exciting?",
                       description="Reports the graph, the lemma that applies and each bearing's PE margin over every window of T seconds. "
                                   "Exit status: 0 when the desired formation is BPE, 1 when it is not, 2 for a bad scenario or flag.")
    p.add_argument("config", type=Path, help="scenario TOML file, or a shipped scenario's name (bpe-mav scenarios)")
    p.add_argument("--window", type=positive, default=10.0, metavar="S", help="PE window T in seconds (default 10)")
    p.add_argument("--horizon", type=positive, default=None, metavar="S", help="window starts cover [0, S - T] (default: the scenario's duration)")
    p.add_argument("--json", type=Path, metavar="PATH", help="also write the report as JSON")
    p.set_defaults(func=cmd_check)

