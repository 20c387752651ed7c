"""`bpe-mav layout`: the Foxglove layout for the live view and the recorded scene."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bpe_mav.errors import ConfigError


def cmd_layout(args: argparse.Namespace) -> int:
    from bpe_mav.layout import LAYOUT_FILE, layout

    out: Path = args.out or Path(LAYOUT_FILE)
    if out.exists() and not args.overwrite:
        raise ConfigError(f"--out {out}: exists; give --overwrite to replace it")
    out.write_text(json.dumps(layout(), indent=1) + "\n")
    print(f"wrote {out}: in Foxglove, Layouts > Import from file; then open a connection to the address run --live prints, "
          "or a run's scene.mcap")
    return 0


def add(sub) -> None:
    p = sub.add_parser("layout", help="write the Foxglove layout for the live view and a run's scene.mcap",
                       description="The panels of a swarm in Foxglove: the 3-D scene, the map, the formation's errors, a table of "
                                   "the vehicles and the events; the same live (run --live) and on a recording (scene.mcap).")
    p.add_argument("--out", type=Path, metavar="FILE", help="where to write it (default bpe-mav-layout.json)")
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    p.set_defaults(func=cmd_layout)
