"""`bpe-mav scenarios`: the scenarios shipped with the package."""

from __future__ import annotations

import argparse

from bpe_mav.config import load_scenario


def cmd_scenarios(args: argparse.Namespace) -> int:
    from bpe_mav.config import shipped_scenarios

    for name, path in shipped_scenarios().items():
        sc = load_scenario(path)
        print(f"{name:22} {sc.n} agents, {sc.dimension}-D, {sc.duration_s:g} s: {sc.description}")
    return 0


def add(sub) -> None:
    p = sub.add_parser("scenarios", help="list the scenarios shipped with bpe-mav (give their names instead of a file)",
                       description="The scenarios shipped with the package; every command that takes a scenario file takes their name too "
                                   "(bpe-mav run paper_2d_square).")
    p.set_defaults(func=cmd_scenarios)

