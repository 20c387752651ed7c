"""`bpe-mav live`: a run's recordings served to Foxglove as they are written (bpe_mav/live.py)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from bpe_mav.commands.args import live_address


def cmd_live(args: argparse.Namespace) -> int:
    from bpe_mav.live import parse_address, serve

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if args.until_stdin_closes:  # started by a run: it ends when the run closes the pipe, or goes away
        def orphaned() -> None:
            sys.stdin.read()
            stop.set()

        threading.Thread(target=orphaned, daemon=True).start()
    host, port = parse_address(args.listen, args.flag)
    serve(args.paths, host, port, stop=stop, n=args.vehicles, say=lambda line: print(line, flush=True), flag=args.flag)
    return 0


def add(sub) -> None:
    p = sub.add_parser("live", help="serve a run's recordings to Foxglove as they are written",
                       description="Follows the MCAP recordings of a run (a run directory, where sim.mcap and controller_*.mcap "
                                   "appear, or files) as they grow and serves their scene on a Foxglove WebSocket until stopped "
                                   "(Ctrl-C); it listens once a recording there names its scenario. run --live and sim --live "
                                   "start it themselves; this is for controllers started on their own (bpe-mav controller "
                                   "--record DIR/controller_I.mcap).")
    p.add_argument("paths", type=Path, nargs="+", metavar="RUN_DIR_OR_FILES", help="a run directory or MCAP files")
    p.add_argument("--listen", type=live_address, required=True, metavar="[HOST:]PORT",
                   help="where to serve: 127.0.0.1 unless a host is given; port 0: a free one (the address is printed)")
    p.add_argument("--flag", default="--listen", help=argparse.SUPPRESS)  # how the errors name the address (run: --live)
    p.add_argument("--until-stdin-closes", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--vehicles", type=int, help=argparse.SUPPRESS)  # a run's size: listen at once, before its recordings exist
    p.set_defaults(func=cmd_live)
