"""A study's summary.csv as a table for the manual: each setting's final |delta| and shape
error over the seeds (median, low-high), beside the offline law's prediction.

    python tools/study_summary.py studies/delay [--figures=study-delay]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from bpe_mav.sweeps import read_table  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    args = ap.parse_args()
    rows = read_table(args.folder / "results.csv")
    head = list(read_table(args.folder / "summary.csv")[0])
    axes = head[: head.index("points")]  # summary.csv: the axes, then its figures
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r[a] for a in axes), []).append(r)
    print(" | ".join([*axes, "points", "final |delta| (m): median, low-high", "shape error (m): median",
                      "offline law (m): median", "rejected setpoints"]))
    for values, rs in groups.items():
        ok = [r for r in rs if r["status"] == "ok"]
        d = np.array([r["final_delta_m"] for r in ok])
        shape = np.median([r["shape_error_m"] for r in ok])
        pred = np.median([r["predicted_final_delta_m"] for r in ok])
        rej = sum(int(r["rejected_setpoints"] or 0) for r in ok)
        print(" | ".join([*(str(v) for v in values), f"{len(ok)}/{len(rs)}", f"{np.median(d):.4g}, {d.min():.4g}-{d.max():.4g}",
                          f"{shape:.4g}", f"{pred:.4g}", str(rej)]))


if __name__ == "__main__":
    from figures import figures  # --figures: what it prints also goes to docs/figures/ (tools/figures.py)

    with figures("study_summary"):
        main()
