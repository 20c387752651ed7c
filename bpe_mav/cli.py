"""The ``bpe-mav`` command line: the top parser, and each subcommand from its own module
(bpe_mav/commands/: it parses, builds what the library needs and calls it), so this
file only wires them and turns errors into one line and an exit status."""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Sequence

from bpe_mav import __version__
from bpe_mav.commands import analyze, check, controller, convert, identify, layout, live, run, scenarios, sim, simulate, sweep
from bpe_mav.errors import BpeMavError

log = logging.getLogger("bpe_mav")

SUBCOMMANDS = (scenarios, check, simulate, sim, controller, run, sweep, analyze, identify, convert, live, layout)  # in the order --help lists them


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bpe-mav",
        description="Bearing-only formation control of drone swarms over MAVLink.",
    )
    parser.add_argument("--version", action="version", version=f"bpe-mav {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in SUBCOMMANDS:
        command.add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    log.setLevel(logging.DEBUG if args.verbose else logging.INFO)
    try:
        return args.func(args)
    except BpeMavError as exc:
        print(f"bpe-mav {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bpe-mav {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of our output went away (| head): stop quietly, as Unix tools do
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:  # a file that cannot be written or read, anywhere below: one line naming it
        where = exc.filename if exc.filename is not None else ""
        print(f"bpe-mav {args.command}: error: {where}{': ' if where else ''}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"bpe-mav {args.command}: error: out of memory (a duration, rate or swarm too large for this machine?)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
