"""Reading scenario files and response model files from disk (the only file I/O under
the numpy cores: bpe_mav/formation/, bpe_mav/vehicle/ and the scenario's validation read
nothing themselves).

A scenario is a TOML file, or the bare name of one shipped with the package
(``paper_2d_square``: the repository's ``configs/``, installed as ``bpe_mav.configs``),
so ``bpe-mav run paper_2d_square`` works from any directory.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

from bpe_mav.errors import ConfigError
from bpe_mav.scenario import Scenario, parse_scenario
from bpe_mav.vehicle.response import ResponseModel, for_vehicle, is_model_file, model_from_data


MAX_SCENARIO_BYTES = 32 << 20  # 50,000 agents' positions and edges take a few MiB


def shipped_scenarios() -> dict[str, Path]:
    """Name -> file of every scenario shipped with the package."""
    try:
        root = resources.files("bpe_mav.configs")
    except ModuleNotFoundError:
        return {}
    return {Path(str(f)).stem: Path(str(f)) for f in sorted(root.iterdir(), key=lambda f: f.name) if f.name.endswith(".toml")}


def scenario_path(path: str | Path) -> Path:
    """The file a scenario argument means: the path itself, or a shipped scenario's name."""
    p = Path(path)
    if not p.exists() and p.suffix == "" and p.name == str(path):
        shipped = shipped_scenarios()
        if p.name in shipped:
            return shipped[p.name]
    return p


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file (or a shipped one by name); ConfigError names
    the file and key."""
    p = scenario_path(path)
    try:
        with open(p, "rb") as f:
            raw = f.read(MAX_SCENARIO_BYTES + 1)  # only what a scenario can be (a device or a huge file is not one)
        if len(raw) > MAX_SCENARIO_BYTES:
            raise ConfigError(f"{p}: not a scenario file: over {MAX_SCENARIO_BYTES >> 20} MiB")
        text = raw.decode("utf-8")
    except FileNotFoundError:
        names = ", ".join(shipped_scenarios())
        raise ConfigError(f"{p}: no such scenario file" + (f" (shipped scenarios: {names})" if names and p.suffix == "" else "")) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from None
    scenario = parse_scenario(text, str(p))
    if is_model_file(scenario.vehicle.response):
        try:
            load_response(scenario.vehicle.response)
        except ConfigError as exc:
            raise ConfigError(f"{p}: vehicle.response: {exc}") from None
    return scenario


def load_response(path: str | Path) -> ResponseModel:
    """A response model from a JSON file written by ``bpe-mav identify --model``; ConfigError
    naming the file and what is wrong."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{p}: not a response model (not JSON: {exc})") from None
    try:
        return model_from_data(data if isinstance(data, dict) else {}, name=p.stem)
    except ValueError as exc:
        raise ConfigError(f"{p}: {exc}") from None


def response_files(*names: str | None) -> dict[str, ResponseModel]:
    """Every response model file among ``names`` (model names and None are passed over),
    read: what the cores are handed, so that they read no file themselves."""
    return {n: load_response(n) for n in names if n is not None and is_model_file(n)}


def response_model(name: str, autopilot: str) -> ResponseModel:
    """The model a response name or model file means (vehicle/response.py: for_vehicle)."""
    return for_vehicle(name, autopilot, response_files(name))
