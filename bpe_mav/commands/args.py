"""Argument types, flag groups and helpers the subcommands share."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from bpe_mav.errors import ConfigError
from bpe_mav.scenario import Scenario


def positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not x > 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return x


def positive_int(text: str) -> int:
    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if k < 1:
        raise argparse.ArgumentTypeError(f"must be 1 or more, got {text!r}")
    return k


def live_address(text: str) -> str:
    """``[HOST:]PORT`` of a live view (bpe_mav/live.py)."""
    from bpe_mav.live import parse_address

    try:
        parse_address(text)
    except ConfigError:
        raise argparse.ArgumentTypeError(f"give [HOST:]PORT with a port in 0-65535, got {text!r}") from None
    return text


LATEST_UNIX_S = 4102444800  # 2100-01-01: a Unix time is taken from 1970 up to then


def unix_s(text: str) -> float:
    """A Unix time in seconds, from 1970 up to 2100."""
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0 <= x <= LATEST_UNIX_S:  # (NaN fails both)
        raise argparse.ArgumentTypeError(f"must be a Unix time in seconds between 1970 and 2100, got {text!r}")
    return x


def unix_us(text: str) -> int:
    """A Unix time in microseconds, from 1970 up to 2100."""
    try:
        x = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if not 0 <= x <= LATEST_UNIX_S * 1_000_000:
        raise argparse.ArgumentTypeError(f"must be a Unix time in microseconds between 1970 and 2100, got {text!r}")
    return x


def non_negative(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not x >= 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a non-negative number, got {text!r}")
    return x


def write_json(path: Path, data: dict) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write: {exc}") from None


def port(text: str) -> int:
    try:
        p = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range: {p}")
    return p


def base_port(text: str) -> int:
    """A base port: vehicle i uses base + i, so 0 (any port) makes no sense."""
    p = port(text)
    if p == 0:
        raise argparse.ArgumentTypeError("must be 1-65535 (vehicle i uses this port + i)")
    return p


def port_block(flag: str, base: int, n: int) -> None:
    """Vehicle i uses port base + i: all n of them must fit below 65536."""
    if base + n - 1 > 65535:
        raise ConfigError(f"{flag} {base}: {n} vehicles need ports {base}-{base + n - 1}, past 65535; give a lower {flag}")


def offsets(text: str) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of seconds: {text!r}") from None
    if not all(math.isfinite(x) and abs(x) <= 3600 for x in out):
        raise argparse.ArgumentTypeError(f"offsets must be finite and within an hour: {text!r}")
    return out


def probability(text: str) -> float:
    x = non_negative(text)
    if x > 1:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1], got {text!r}")
    return x


def pack(text: str) -> str | int:
    if text == "auto":
        return text
    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a whole number nor auto") from None
    if k < 1:
        raise argparse.ArgumentTypeError(f"{k}: at least one vehicle per process")
    return k


def response_model(text: str):
    from bpe_mav.config import response_model as model

    if text == "autopilot":
        return text  # the identified model of the autopilot flown (the flavour's; the one detected)
    try:
        model(text, "px4")
    except (ValueError, ConfigError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_vehicle_flags(p: argparse.ArgumentParser, *, lead: bool = True, default: str = "the scenario's [vehicle] response") -> None:
    g = p.add_argument_group("vehicle response and command path (override the scenario's [vehicle])")
    g.add_argument("--response", type=response_model, metavar="MODEL",
                   help="how the vehicles follow targets: ideal (the paper's p' = v), arducopter, px4-sih, "
                        "a .json from 'identify --model', or autopilot (the identified model of the autopilot flown); "
                        f"default: {default}")
    from bpe_mav.vehicle.command import PATHS

    g.add_argument("--command", dest="command_path", choices=PATHS, help="position: position + velocity + acceleration targets led by the "
                   "response's lag (default); velocity: velocity-only targets")
    if lead:
        g.add_argument("--lead", type=non_negative, metavar="S", help="command lead (default: the response's phase lag)")


def vehicle_flight(scenario: Scenario, args: argparse.Namespace, autopilot: str, rate_hz: float):
    """The response, command path and lead flown: the scenario's [vehicle] with the command
    line's overrides (bpe_mav/plan.py: vehicle_flight)."""
    from bpe_mav.plan import vehicle_flight as flight

    return flight(scenario, response=getattr(args, "response", None), command=getattr(args, "command_path", None),
                  lead_s=getattr(args, "lead", None), autopilot=autopilot, rate_hz=rate_hz)


def add_impairment_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("link impairment (overrides the scenario's [link])")
    g.add_argument("--loss", type=probability, metavar="P", help="packet loss probability")
    g.add_argument("--latency", type=non_negative, metavar="S", help="one-way delay (s)")
    g.add_argument("--jitter", type=non_negative, metavar="S", help="extra uniform delay up to S")
    g.add_argument("--duplicate", type=probability, metavar="P", help="duplication probability")
    g.add_argument("--reorder", type=probability, metavar="P", help="probability that a packet is held back 50 ms")
    g.add_argument("--seed", type=int, metavar="N", help="seed of the impairment")


def impairment_given(args: argparse.Namespace) -> bool:
    return any(getattr(args, flag) is not None for flag in ("loss", "latency", "jitter", "duplicate", "reorder", "seed"))


def link_spec(args: argparse.Namespace, scenario: Scenario):
    """The scenario's [link] with the impairment flags given on the command line applied."""
    from dataclasses import replace

    flags = {"loss": args.loss, "latency_s": args.latency, "jitter_s": args.jitter, "duplicate": args.duplicate,
             "reorder": args.reorder, "seed": args.seed}
    return replace(scenario.link, **{k: v for k, v in flags.items() if v is not None})


def plan_only(args: argparse.Namespace, command: str, allowed: set[str]):
    """The run plan of ``COMMAND --plan FILE`` (a process of ``run``, which writes it); any
    setting the plan holds given as well is refused."""
    from bpe_mav.cli import build_parser
    from bpe_mav.plan import RunPlan

    if getattr(args, "config", None) is not None:
        raise ConfigError(f"--plan {args.plan}: the plan holds its scenario; give no CONFIG")
    defaults = vars(build_parser().parse_args([command, "--plan", str(args.plan)] + (["--vehicle", "1"] if command == "controller" else [])))
    given = sorted(k for k, v in vars(args).items()
                   if k not in allowed | {"plan", "command", "func", "vehicle", "link"} and defaults.get(k) != v)
    if given:
        raise ConfigError(f"--plan {args.plan}: the plan holds the run's settings (got --{given[0].replace('_', '-')} as well)")
    return RunPlan.read(args.plan)


MAX_SYSID = 255  # MAVLink system ids are one byte; 0 is broadcast


GCS_PORT = 14550  # where QGroundControl and MAVProxy listen for a vehicle by default


def gcs_port(given: int | None, *blocks: range) -> int | None:
    """The ground-station port: the one given (0: none), else 14550 unless that falls in
    one of ``blocks`` (more than ten vehicles from 14540 reach it): then none, said in one
    line. A port given inside a block is refused where the blocks are known (RunPlan.check_ports)."""
    if given is not None:
        return given or None
    for block in blocks:
        if GCS_PORT in block:
            print(f"no ground-station stream: its default port {GCS_PORT} is one of the ports {block.start}-{block.stop - 1} "
                  "(give --gcs-port P outside them for one)")
            return None
    return GCS_PORT
