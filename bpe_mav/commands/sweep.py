"""`bpe-mav sweep`: a study of many points on Dask (bpe_mav/study.py, bpe_mav/sweeps.py)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from bpe_mav.commands.args import positive_int
from bpe_mav.errors import ConfigError


def _scheduler(text: str) -> str:
    if not text.startswith(("tcp://", "tls://", "inproc://", "ws://", "wss://")) or "://" == text[-3:]:
        raise argparse.ArgumentTypeError(f"{text!r}: a scheduler address such as tcp://HOST:8786")
    return text


def cmd_sweep(args: argparse.Namespace) -> int:
    from bpe_mav.study import load_study
    from bpe_mav.cluster import connect
    from bpe_mav.sweeps import sweep

    study = load_study(args.study)
    points = study.points()  # every point checked before a cluster is started or reached
    if args.keep and study.runs == "simulate":
        raise ConfigError(f"--keep: {args.study} runs the offline law, which records nothing (runs = \"fly\" or \"run\" do)")
    if args.scheduler and args.workers:
        raise ConfigError("--workers: only for the local cluster (an existing cluster has its own workers)")
    if not args.verbose:  # Dask's own lines (workers, comms, a comm closed at shutdown) only with -v
        import distributed  # noqa: F401  (its logging configured first, then quietened)

        for name in list(logging.root.manager.loggerDict):
            if name.startswith("distributed"):
                logging.getLogger(name).setLevel(logging.ERROR)
        logging.getLogger("distributed.batched").setLevel(logging.CRITICAL)
    client = connect(args.scheduler) if args.scheduler else None
    try:
        result = sweep(study, client=client, out=args.out, keep=args.keep, workers=args.workers,
                       progress=lambda line: print(line, file=sys.stderr, flush=True))
    finally:
        if client is not None:
            client.close()
    ok = len(points) - result.failed
    print(f"{study.name}: {len(points)} points ({result.computed} computed now, {result.reused} before), {ok} ok, "
          f"{result.failed} failed, in {result.wall_s:.1f} s")
    print(f"table: {result.table}  summary: {result.out / 'summary.csv'}  plots: {result.out / 'plots'}")
    for r in result.rows:
        if r["status"] != "ok":
            print(f"  failed {r['key']}: {r['error']}")
            break
    return 0 if result.failed == 0 else 1


def add(sub) -> None:
    p = sub.add_parser("sweep", help="a study: many points (settings x seeds) on Dask, one table",
                       description="Computes every point of STUDY.toml (docs/studies.md: the file, its axes and seeds) on a Dask "
                                   "cluster: a local one on this machine's cores by default, or the one at --scheduler. Writes "
                                   "results.csv (a row per point), summary.csv (per setting, over the seeds) and plots/ to the "
                                   "study's folder; started again there, it computes only the points missing. "
                                   "Exit status: 0 when every point is ok, 1 when some failed, 2 for a bad study or flag.")
    p.add_argument("study", type=Path, help="the study file (TOML), or a shipped study's name (rate_vs_mu, delay)")
    p.add_argument("--out", type=Path, metavar="DIR", help="the study's folder (default studies/NAME)")
    p.add_argument("--scheduler", type=_scheduler, metavar="ADDRESS",
                   help="an existing Dask cluster's scheduler (tcp://HOST:PORT: dask scheduler / dask worker, dask-jobqueue, ...)")
    p.add_argument("--workers", type=positive_int, metavar="N", help="the local cluster's worker processes (default: the machine's cores)")
    p.add_argument("--keep", action="store_true", help="keep each flown point's recordings under DIR/flights/KEY")
    p.set_defaults(func=cmd_sweep)
