"""Studies as data: a base scenario, axes of settings and seeds, expanded into points.

A study file (TOML)::

    name = "delay"                      # default: the file's stem
    scenario = "paper_2d_square"        # shipped name, scenario file (relative to the study) or "grid"
    runs = "fly"                        # what a point runs: simulate | fly | run
    seeds = 5                           # seeds 0..4, or a list of them
    initial_spread_m = 0.0              # each seed moves every initial position by up to this, per axis
    draw_seed = 0                       # seeds the axes' random draws
    mu_window_s = 10.0                  # the PE window T of the table's mu(T) (Definition 3)

    [set]                               # settings every point shares
    duration_s = 30.0

    [axes]                              # every combination of these, times every seed
    "link.latency_s" = [0.0, 0.05, 0.1]
    stamp_bearings = [true, false]
    "control.kp" = {start = 0.5, stop = 2.0, num = 4}    # evenly spaced, ends included (12 digits); log = true: geometric
    "link.loss" = {uniform = [0.0, 0.3], draws = 4}       # random draws (draw_seed)

A setting is any scenario key as ``table.key`` (``control.kp``, ``control.rate_hz``,
``link.latency_s``, ``vehicle.response``, ``vehicle.command``, ``desired.rotation_rate_rad_s``,
...) or a run setting: ``duration_s``, ``agents`` (the size of the grid generator's swarm,
``scenario = "grid"``), and for flown points ``stamp_bearings``, ``flavour``, ``start``.
A point's seed is its scenario's ``link.seed`` (the impairment's draws) unless that is a
setting, and the seed of its initial spread. A point is deterministic: its key is a hash of
all that decides its result (what it runs, its resolved scenario, its run settings).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bpe_mav.errors import ConfigError
from bpe_mav.scenario import grid_scenario_toml, parse_scenario, scenario_toml

RUNS = ("simulate", "fly", "run")
FLOWN_ONLY = ("stamp_bearings", "flavour", "start")  # run settings of a flight through MAVLink
RUN_SETTINGS = ("duration_s", "agents") + FLOWN_ONLY
TOP_KEYS = {"name", "scenario", "runs", "seeds", "initial_spread_m", "draw_seed", "mu_window_s", "set", "axes"}
MAX_POINTS = 1_000_000
GRID = "grid"


@dataclass(frozen=True, slots=True)
class Axis:
    """One axis of a study: a setting and the values it takes."""

    name: str
    values: tuple[Any, ...]


@dataclass(frozen=True, slots=True)
class Point:
    """One flight or offline run of a study: the axes' values (``settings``, in axis order),
    a seed, the resolved scenario it flies (TOML) and the run settings."""

    runs: str
    settings: tuple[tuple[str, Any], ...]
    seed: int
    scenario_toml: str
    duration_s: float
    stamp_bearings: bool = True
    flavour: str = "px4"
    start: str = "paper"
    mu_window_s: float = 10.0

    @property
    def key(self) -> str:
        """16 hex digits of SHA-256 over everything that decides the point's result."""
        what = [self.runs, self.scenario_toml, self.duration_s, self.stamp_bearings, self.flavour, self.start, self.seed,
                self.mu_window_s]
        return hashlib.sha256(json.dumps(what).encode()).hexdigest()[:16]

    def describe(self) -> str:
        """``control.kp = 0.5, seed 3``: the point as a person names it."""
        return ", ".join([f"{k} = {_show(v)}" for k, v in self.settings] + [f"seed {self.seed}"])


@dataclass(frozen=True, slots=True)
class Study:
    """A study file, read and checked (``load_study``); ``points()`` expands it."""

    name: str
    source: str
    text: str
    runs: str
    scenario: str
    base_toml: str | None  # the base scenario's file text (None: the grid generator)
    seeds: tuple[int, ...]
    initial_spread_m: float
    mu_window_s: float
    fixed: tuple[tuple[str, Any], ...]
    axes: tuple[Axis, ...]

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)

    def size(self) -> int:
        return math.prod(len(a.values) for a in self.axes) * len(self.seeds)

    def points(self) -> list[Point]:
        """Every combination of the axes' values times every seed, each checked as a
        scenario: ConfigError naming the first point that is not one, and its key."""
        base = _Bases(self)
        out = []
        for combo in itertools.product(*(a.values for a in self.axes)):
            settings = tuple(zip(self.axis_names, combo))
            for seed in self.seeds:
                out.append(base.point(dict(self.fixed) | dict(settings), settings, seed))
        return out


def _show(v: Any) -> str:
    return json.dumps(v) if isinstance(v, (str, bool)) else repr(v)


class _Bases:
    """The base scenario's data (per swarm size, for the grid), parsed once."""

    def __init__(self, study: Study) -> None:
        self.study = study
        self._data: dict[int | None, dict] = {}

    def data(self, agents: int | None) -> dict:
        if agents not in self._data:
            base = self.study.base_toml
            text = base if base is not None else grid_scenario_toml(agents or 0)  # (the grid's agents checked in parse_study)
            data = parse_scenario(text, self.study.scenario).to_dict()
            data.pop("source")
            self._data[agents] = data
        return json.loads(json.dumps(self._data[agents]))  # a deep copy

    def point(self, values: dict[str, Any], settings: tuple, seed: int) -> Point:
        s = self.study
        where = f"{s.source}: the point {', '.join(f'{k} = {_show(v)}' for k, v in settings) or 'of no axes'}, seed {seed}"
        data = self.data(values.get("agents") if s.base_toml is None else None)
        for key, value in values.items():
            if "." in key:
                table, name = key.split(".", 1)
                data[table][name] = value
        if "link.seed" not in values:
            data["link"]["seed"] = seed
        if s.initial_spread_m > 0:
            init = np.array(data["initial"]["positions_m"], dtype=float)
            init += np.random.default_rng(seed).uniform(-s.initial_spread_m, s.initial_spread_m, init.shape)
            data["initial"]["positions_m"] = init.tolist()
        if "duration_s" in values:
            data["duration_s"] = values["duration_s"]
        text = scenario_toml(data)
        sc = parse_scenario(text, where)  # ConfigError names the point and the key
        return Point(runs=s.runs, settings=settings, seed=seed, scenario_toml=text, duration_s=sc.duration_s,
                     stamp_bearings=values.get("stamp_bearings", True), flavour=values.get("flavour", "px4"),
                     start=values.get("start", "paper"), mu_window_s=s.mu_window_s)


def shipped_studies() -> dict[str, Path]:
    """Name -> file of every study shipped with the package (configs/studies/)."""
    from bpe_mav.config import shipped_scenarios

    scenarios = shipped_scenarios()
    if not scenarios:
        return {}
    return {f.stem: f for f in sorted((next(iter(scenarios.values())).parent / "studies").glob("*.toml"))}


def load_study(path: str | Path) -> Study:
    """Read and check a study file, or a shipped study by name (``rate_vs_mu``, ``delay``):
    ConfigError in one line naming the file and the key."""
    path = Path(path)
    if not path.exists() and path.suffix == "" and path.name == str(path) and path.name in shipped_studies():
        path = shipped_studies()[path.name]
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the study: {getattr(exc, 'strerror', None) or exc}") from None
    return parse_study(text, str(path), path.parent)


def parse_study(text: str, source: str = "<study>", folder: Path = Path(".")) -> Study:
    """A study from TOML text; ``folder`` resolves a scenario file named relative to it."""
    from bpe_mav.config import load_scenario, scenario_path, shipped_scenarios

    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None

    def fail(key: str, problem: str) -> ConfigError:
        return ConfigError(f"{source}: {key}: {problem}")

    for key in raw:
        if key not in TOP_KEYS:
            raise fail(key, f"unknown key (a study has {', '.join(sorted(TOP_KEYS))})")
    name = raw.get("name", Path(source).stem)
    if not isinstance(name, str) or not name or any(c in name for c in "/\\") or name.startswith("."):
        raise fail("name", f"must be a file name, got {name!r}")
    runs = raw.get("runs", "simulate")
    if runs not in RUNS:
        raise fail("runs", f"must be one of {', '.join(RUNS)}, got {runs!r}")
    scenario = raw.get("scenario")
    if not isinstance(scenario, str) or not scenario:
        raise fail("scenario", "give a shipped scenario's name, a scenario file or \"grid\"")
    base_toml = None
    if scenario != GRID:
        if scenario in shipped_scenarios():
            file = scenario_path(scenario)
        else:
            file = Path(scenario) if Path(scenario).is_absolute() else folder / scenario
            if not file.is_file():
                raise fail("scenario", f"{scenario!r} is neither a shipped scenario nor a file")
        base_toml = load_scenario(file).text
    seeds = raw.get("seeds", 1)
    if isinstance(seeds, bool) or not (isinstance(seeds, int) and 1 <= seeds <= MAX_POINTS
                                       or isinstance(seeds, list) and seeds and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in seeds)):
        raise fail("seeds", f"a count (1 or more) or a list of seeds (integers, 0 or more), got {seeds!r}")
    seed_list = tuple(range(seeds)) if isinstance(seeds, int) else tuple(seeds)
    if len(set(seed_list)) != len(seed_list):
        raise fail("seeds", "lists a seed twice")
    spread = raw.get("initial_spread_m", 0.0)
    if isinstance(spread, bool) or not isinstance(spread, (int, float)) or not 0 <= spread < 1e6:
        raise fail("initial_spread_m", f"metres, 0 or more, got {spread!r}")
    window = raw.get("mu_window_s", 10.0)
    if isinstance(window, bool) or not isinstance(window, (int, float)) or not 0 < window < 1e6:
        raise fail("mu_window_s", f"seconds above 0, got {window!r}")
    draw_seed = raw.get("draw_seed", 0)
    if isinstance(draw_seed, bool) or not isinstance(draw_seed, int) or draw_seed < 0:
        raise fail("draw_seed", f"an integer, 0 or more, got {draw_seed!r}")

    base = parse_scenario(base_toml if base_toml is not None else grid_scenario_toml(4), scenario).to_dict()
    keys = {f"{t}.{k}" for t, v in base.items() if isinstance(v, dict) for k in v} - {"graph.edges"}

    def setting(where: str, key: str) -> None:
        if key in FLOWN_ONLY and runs == "simulate":
            raise fail(where, f"{key} is a setting of a flight through MAVLink: runs = \"fly\" or \"run\"")
        if key.startswith("link.") and key in keys and runs == "simulate":
            raise fail(where, "the offline law has no link to impair: runs = \"fly\" or \"run\"")
        if key == "agents" and base_toml is not None:
            raise fail(where, "agents sizes the grid generator's swarm: scenario = \"grid\"")
        if key not in keys and key not in RUN_SETTINGS:
            raise fail(where, f"unknown setting (a scenario key as table.key, such as control.kp, or one of {', '.join(RUN_SETTINGS)})")

    fixed_raw = raw.get("set", {})
    if not isinstance(fixed_raw, dict):
        raise fail("set", "must be a table of settings")
    fixed = _flatten(fixed_raw, "set", fail)
    for key, value in fixed.items():
        setting(f"set.{key}", key)
        _check_run_setting(f"set.{key}", key, value, fail)
    axes_raw = raw.get("axes", {})
    if not isinstance(axes_raw, dict):
        raise fail("axes", "must be a table of axes")
    rng = np.random.default_rng(draw_seed)
    axes = []
    for key, spec in _flatten(axes_raw, "axes", fail, ranges=True).items():
        where = f"axes.{key}"
        setting(where, key)
        if key in fixed:
            raise fail(where, f"also fixed by set.{key}")
        values = _axis_values(where, spec, rng, fail)
        for v in values:
            _check_run_setting(where, key, v, fail)
        axes.append(Axis(key, values))
    if base_toml is None and "agents" not in fixed and "agents" not in {a.name for a in axes}:
        raise fail("scenario", "\"grid\" needs agents, in set or axes")
    study = Study(name=name, source=source, text=text, runs=runs, scenario=scenario, base_toml=base_toml, seeds=seed_list,
                  initial_spread_m=float(spread), mu_window_s=float(window), fixed=tuple(fixed.items()), axes=tuple(axes))
    if study.size() > MAX_POINTS:
        raise fail("axes", f"{study.size():,} points; a study has at most {MAX_POINTS:,}")
    return study


_RANGE_WORDS = {"start", "stop", "num", "log", "uniform", "log_uniform", "draws"}


def _flatten(table: dict, where: str, fail, ranges: bool = False) -> dict[str, Any]:
    """``{"control": {"kp": ...}}`` and ``{"control.kp": ...}`` alike as ``control.kp``; with
    ``ranges``, a table under a setting (dotted, or holding a range's words) is its values."""
    def spec(key: str, value: Any) -> bool:
        return ranges and isinstance(value, dict) and ("." in key or bool(set(value) & _RANGE_WORDS))

    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict) and not spec(key, value):
            for sub, v in value.items():
                if isinstance(v, dict) and not spec(f"{key}.{sub}", v):
                    raise fail(f"{where}.{key}.{sub}", "a setting is table.key, one level deep")
                out[f"{key}.{sub}"] = v
        else:
            out[key] = value
    return out


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _axis_values(where: str, spec: Any, rng: np.random.Generator, fail) -> tuple[Any, ...]:
    """A list as given; {start, stop, num[, log]}: evenly (geometrically) spaced, ends
    included; {uniform | log_uniform = [low, high], draws}: random draws."""
    if isinstance(spec, list):
        if not spec:
            raise fail(where, "an empty list of values")
        if len({json.dumps(v) for v in spec}) != len(spec):
            raise fail(where, "lists a value twice")
        return tuple(spec)
    if isinstance(spec, dict) and set(spec) in ({"start", "stop", "num"}, {"start", "stop", "num", "log"}):
        a, b, n, log = spec["start"], spec["stop"], spec["num"], spec.get("log", False)
        if not (_number(a) and _number(b)) or not isinstance(n, int) or isinstance(n, bool) or n < 1 or not isinstance(log, bool):
            raise fail(where, f"start and stop numbers, num an integer 1 or more, log true or false; got {spec!r}")
        if log and (a <= 0 or b <= 0):
            raise fail(where, "log = true needs start and stop above 0")
        grid = np.geomspace(a, b, n) if log else np.linspace(a, b, n)
        return tuple(float(f"{x:.12g}") for x in grid)  # -0.4, not -0.3999999999999999
    if isinstance(spec, dict) and set(spec) in ({"uniform", "draws"}, {"log_uniform", "draws"}):
        kind = "uniform" if "uniform" in spec else "log_uniform"
        bounds, n = spec[kind], spec["draws"]
        if (not isinstance(bounds, list) or len(bounds) != 2 or not all(_number(x) for x in bounds) or bounds[0] >= bounds[1]
                or not isinstance(n, int) or isinstance(n, bool) or n < 1):
            raise fail(where, f"{kind} = [low, high] with low < high, draws an integer 1 or more; got {spec!r}")
        if kind == "log_uniform":
            if bounds[0] <= 0:
                raise fail(where, "log_uniform needs low above 0")
            return tuple(float(x) for x in np.exp(rng.uniform(math.log(bounds[0]), math.log(bounds[1]), n)))
        return tuple(float(x) for x in rng.uniform(bounds[0], bounds[1], n))
    raise fail(where, f"a list of values, {{start, stop, num}} or {{uniform = [low, high], draws}}; got {spec!r}")


def _check_run_setting(where: str, key: str, value: Any, fail) -> None:
    from bpe_mav.plan import FLAVOURS, STARTS

    if key == "stamp_bearings" and not isinstance(value, bool):
        raise fail(where, f"true or false, got {value!r}")
    if key == "flavour" and value not in FLAVOURS:
        raise fail(where, f"one of {', '.join(FLAVOURS)}, got {value!r}")
    if key == "start" and value not in STARTS:
        raise fail(where, f"one of {', '.join(STARTS)}, got {value!r}")
    if key == "duration_s" and not (_number(value) and value > 0):
        raise fail(where, f"seconds above 0, got {value!r}")
    if key == "agents" and not (isinstance(value, int) and not isinstance(value, bool) and 2 <= value <= 10_000):
        raise fail(where, f"an integer from 2 to 10000, got {value!r}")
