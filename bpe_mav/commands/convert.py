"""`bpe-mav convert`: a telemetry log as MCAP, and a recording's MAVLink as a tlog."""

from __future__ import annotations

import argparse
from pathlib import Path

from bpe_mav.commands.args import unix_s
from bpe_mav.config import load_scenario
from bpe_mav.errors import ConfigError


def cmd_convert(args: argparse.Namespace) -> int:
    from bpe_mav.analysis import convert_tlog, export_tlog

    import os

    from bpe_mav.record.writer import written_here

    if args.output.exists():
        if args.tlog.exists() and os.path.samefile(args.output, args.tlog):  # the same file, by any path or link
            raise ConfigError(f"-o {args.output}: that is the input log; give another file")
        if args.output.is_dir():
            raise ConfigError(f"-o {args.output}: is a directory; give a file")
        if not (args.output.suffix == ".mcap" and written_here(args.output)):
            raise ConfigError(f"-o {args.output}: exists and is not a recording bpe-mav wrote; give a new file (nothing else is replaced)")
    if args.tlog.suffix == ".mcap":
        if args.output.suffix == ".mcap":
            raise ConfigError(f"-o {args.output}: a recording exports to a telemetry log; give a .tlog file")
        if args.config or args.mission_start is not None:
            raise ConfigError("--config and --mission-start are for converting a tlog to MCAP, not for exporting one")
        frames = export_tlog([args.tlog], args.output)
        print(f"{args.tlog} -> {args.output}: {frames} MAVLink frames")
        return 0
    scenario = load_scenario(args.config) if args.config else None
    start = int(round(args.mission_start * 1e6)) if args.mission_start is not None else None
    counts = convert_tlog(args.tlog, args.output, scenario, start)
    print(f"{args.tlog} -> {args.output}: {counts['messages']} messages"
          + (f", {counts['swarm_states']} swarm states" if scenario else "") + f", {counts['malformed']} damaged bytes skipped")
    if scenario is not None and not counts["swarm_states"]:
        raise ConfigError(f"{args.tlog}: no swarm state for --config {args.config}: no GLOBAL_POSITION_INT of systems 1-{scenario.n} "
                          f"timed by a SYSTEM_TIME in GPS time (the messages are in {args.output}; analyze has no ground truth from it)")
    return 0


def add(sub) -> None:
    p = sub.add_parser("convert", help="a telemetry log (.tlog) as MCAP, for analyze; a recording's MAVLink as a tlog",
                       description="Every MAVLink message of a MAVProxy, QGroundControl or pymavlink tlog on /mavlink/in/<NAME>; with "
                                   "--config, the swarm's positions on /truth/swarm, timed by each vehicle's SYSTEM_TIME. Given a "
                                   "recording (.mcap), the other way: its MAVLink frames, byte for byte, as a tlog for MAVProxy, "
                                   "pymavlink or QGroundControl.")
    p.add_argument("tlog", type=Path, help="MAVProxy / QGroundControl / pymavlink telemetry log, or a bpe-mav recording (.mcap)")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="OUT", help="the MCAP file (or, from a recording, the tlog) to write (not the input)")
    p.add_argument("--config", type=Path, metavar="SCENARIO", help="the scenario flown: adds the swarm's positions for analyze")
    p.add_argument("--mission-start", type=unix_s, metavar="UNIX_S", help="mission t = 0 (default: the log's first record)")
    p.set_defaults(func=cmd_convert)

