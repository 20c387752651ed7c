"""Scenarios as data: the graph, the desired similarity motion, initial positions, gains.

A scenario is parsed from TOML text (``parse_scenario``) into frozen dataclasses;
every value is checked and a bad one raises ConfigError naming the file and key.
Agents are 1-based in files and 0-based in the core. Coordinates are metres in
the scenario frame (x east, y north, z up for 3-D; see the README).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from bpe_mav.errors import ConfigError
from bpe_mav.formation.graph import Graph, is_connected
from bpe_mav.formation.trajectory import SimilarityMotion

Vector = tuple[float, ...]

_REQUIRED = object()

# The local frame's reach: positions beyond 1,000 km of the origin are not a formation
# (and 1e300 would overflow every norm). Speeds beyond 1 km/s are not a drone's.
MAX_COORDINATE_M = 1e6
MAX_SPEED_M_S = 1e3
# Two agents closer than this coincide: their bearing is undefined.
COINCIDENT_M = 1e-6


@dataclass(frozen=True, slots=True, kw_only=True)
class DesiredMotion:
    """[desired]: p*_i(t) = c + u t + exp(lambda t) R(omega t) (q_i - c)."""

    positions_m: tuple[Vector, ...]
    center_m: Vector
    velocity_m_s: Vector
    rotation_rate_rad_s: float
    rotation_axis: Vector
    scale_rate_per_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class Control:
    """[control]: gain k_p (1/s), control rate (Hz), optional speed limit (m/s)."""

    kp: float
    rate_hz: float
    max_speed_m_s: float | None

    def __post_init__(self) -> None:
        _valid("control.kp", _positive, self.kp)
        _valid("control.rate_hz", _positive, self.rate_hz)
        if self.max_speed_m_s is not None:
            _valid("control.max_speed_m_s", _positive, self.max_speed_m_s)


@dataclass(frozen=True, slots=True, kw_only=True)
class Site:
    """[site]: where the scenario frame sits on Earth and how high 2-D formations fly.

    origin_lat_deg, origin_lon_deg, origin_alt_m: the shared frame origin (WGS-84, alt
    AMSL). altitude_m: height of the formation plane above the origin (2-D), or offset
    added to every z (3-D), so scenario z = 0 flies at altitude_m.
    """

    origin_lat_deg: float
    origin_lon_deg: float
    origin_alt_m: float
    altitude_m: float

    def __post_init__(self) -> None:
        _valid("site.origin_lat_deg", _latitude, self.origin_lat_deg)
        _valid("site.origin_lon_deg", _longitude, self.origin_lon_deg)
        _valid("site.origin_alt_m", _number, self.origin_alt_m)
        _valid("site.altitude_m", _positive, self.altitude_m)


@dataclass(frozen=True, slots=True, kw_only=True)
class LinkImpairment:
    """[link]: impairment of every vehicle link in the simulator (both directions), seeded.

    loss, duplicate, reorder: probabilities per packet. latency_s: fixed delay;
    jitter_s: extra uniform delay in [0, jitter_s]. seed: of the random draws.
    """

    loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for key in ("loss", "duplicate", "reorder"):
            _valid(f"link.{key}", _probability, getattr(self, key))
        for key in ("latency_s", "jitter_s"):
            _valid(f"link.{key}", _non_negative, getattr(self, key))
        _valid("link.seed", _integer, self.seed)


@dataclass(frozen=True, slots=True, kw_only=True)
class Safety:
    """[safety]: the minimum-separation monitor (Assumption 3: agents never meet).

    min_separation_m: a pair of vehicles closer than this is a breach (0: no monitor).
    hold: on a breach, each controller that sees it holds its vehicle (zero velocity)
    until the run ends; otherwise the breach is only recorded.
    """

    min_separation_m: float = 0.0
    hold: bool = False

    def __post_init__(self) -> None:
        _valid("safety.min_separation_m", _non_negative, self.min_separation_m)
        _valid("safety.hold", _boolean, self.hold)


@dataclass(frozen=True, slots=True, kw_only=True)
class Vehicles:
    """[vehicle]: how the vehicles respond to targets and what the controllers send them.

    response: a response model (vehicle/response.py) by name ("ideal": the paper's
    single integrator; "arducopter", "px4-sih": identified on real SITL firmware), a
    .json file from ``bpe-mav identify --model``, or "autopilot": the identified model of
    the autopilot flown (the simulator's flavour; the autopilot a controller detects).
    command: "position" (position + velocity + acceleration targets, led by the
    response's lag), "velocity" (velocity only, as the paper's law reads) or "auto":
    velocity for the ideal response (nothing to compensate: the paper's law as it is),
    position for any other.
    lead_s: the command lead (default: the response's phase lag at the formation's
    rotation rate).
    """

    response: str = "autopilot"
    command: str = "auto"
    lead_s: float | None = None

    def __post_init__(self) -> None:
        _valid("vehicle.response", _response_name, self.response)
        _valid("vehicle.command", _command_path, self.command)
        if self.lead_s is not None:
            _valid("vehicle.lead_s", _non_negative, self.lead_s)


@dataclass(frozen=True, slots=True, kw_only=True)
class Scenario:
    """A whole scenario file, validated."""

    name: str
    description: str
    dimension: int
    duration_s: float
    edges: tuple[tuple[int, int], ...]  # 0-based (tail, head)
    desired: DesiredMotion
    initial_positions_m: tuple[Vector, ...]
    control: Control
    site: Site
    link: LinkImpairment
    source: str
    safety: Safety = field(default_factory=Safety)
    vehicle: Vehicles = field(default_factory=Vehicles)
    text: str = ""  # the TOML it was parsed from, stored in recordings so they describe themselves

    def __post_init__(self) -> None:
        _valid("name", _run_name, self.name)
        _valid("duration_s", _positive, self.duration_s)
        for key, value, kind in (("control", self.control, Control), ("site", self.site, Site), ("link", self.link, LinkImpairment),
                                 ("safety", self.safety, Safety), ("vehicle", self.vehicle, Vehicles)):
            if not isinstance(value, kind):
                raise ConfigError(f"{key}: must be a {kind.__name__}, got {value!r}")

    @property
    def n(self) -> int:
        return len(self.initial_positions_m)

    def graph(self) -> Graph:
        return Graph(self.n, self.edges)

    def motion(self) -> SimilarityMotion:
        dm = self.desired
        return SimilarityMotion(
            shape_m=np.array(dm.positions_m, dtype=float),
            center_m=np.array(dm.center_m, dtype=float),
            velocity_m_s=np.array(dm.velocity_m_s, dtype=float),
            rotation_rate_rad_s=dm.rotation_rate_rad_s,
            axis=np.array(dm.rotation_axis, dtype=float),
            scale_rate_per_s=dm.scale_rate_per_s,
        )

    def initial_positions(self) -> np.ndarray:
        return np.array(self.initial_positions_m, dtype=float)

    def to_enu(self, p: np.ndarray) -> np.ndarray:
        """Scenario coordinates (..., d) -> ENU metres about the site origin (..., 3)."""
        p = np.asarray(p, dtype=float)
        out = np.zeros(p.shape[:-1] + (3,))
        out[..., : self.dimension] = p
        out[..., 2] += self.site.altitude_m
        return out

    def from_enu(self, enu: np.ndarray) -> np.ndarray:
        """ENU metres (..., 3) -> scenario coordinates (..., d) (drops altitude in 2-D)."""
        enu = np.asarray(enu, dtype=float)
        if self.dimension == 2:
            return enu[..., :2].copy()
        out = enu.copy()
        out[..., 2] -= self.site.altitude_m
        return out

    def to_dict(self) -> dict[str, Any]:
        """The resolved scenario as plain data (1-based edges), for recordings and reports."""
        dm, c = self.desired, self.control
        return {
            "name": self.name,
            "description": self.description,
            "dimension": self.dimension,
            "duration_s": self.duration_s,
            "graph": {"edges": [[i + 1, j + 1] for i, j in self.edges]},
            "desired": {
                "positions_m": [list(p) for p in dm.positions_m],
                "center_m": list(dm.center_m),
                "velocity_m_s": list(dm.velocity_m_s),
                "rotation_rate_rad_s": dm.rotation_rate_rad_s,
                "rotation_axis": list(dm.rotation_axis),
                "scale_rate_per_s": dm.scale_rate_per_s,
            },
            "initial": {"positions_m": [list(p) for p in self.initial_positions_m]},
            "control": {"kp": c.kp, "rate_hz": c.rate_hz, "max_speed_m_s": c.max_speed_m_s},
            "site": {
                "origin_lat_deg": self.site.origin_lat_deg,
                "origin_lon_deg": self.site.origin_lon_deg,
                "origin_alt_m": self.site.origin_alt_m,
                "altitude_m": self.site.altitude_m,
            },
            "link": {"loss": self.link.loss, "latency_s": self.link.latency_s, "jitter_s": self.link.jitter_s,
                     "duplicate": self.link.duplicate, "reorder": self.link.reorder, "seed": self.link.seed},
            "safety": {"min_separation_m": self.safety.min_separation_m, "hold": self.safety.hold},
            "vehicle": {"response": self.vehicle.response, "command": self.vehicle.command, "lead_s": self.vehicle.lead_s},
            "source": self.source,
        }

    def to_toml(self) -> str:
        """The resolved scenario as a scenario file that reads back to it exactly (floats
        written as Python's repr, which round-trips): what a run's plan holds, so that a
        scenario changed in Python (``dataclasses.replace``) flies as it is."""
        data = self.to_dict()
        data.pop("source")
        return scenario_toml(data)


def scenario_toml(data: dict[str, Any]) -> str:
    """A scenario file from plain data shaped as ``Scenario.to_dict`` gives it (without its
    source); keys whose value is None are left out, and a 2-D scenario's rotation axis."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    if data.get("dimension") == 2:
        data.get("desired", {}).pop("rotation_axis", None)
    lines = []
    for key in ("name", "description", "dimension", "duration_s"):
        lines.append(f"{key} = {_toml_value(data.pop(key))}")
    for table, values in data.items():
        lines.append(f"\n[{table}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items() if v is not None]
    return "\n".join(lines) + "\n"


class _Table:
    """One TOML table being read: every key taken is checked, leftovers are errors."""

    def __init__(self, data: Any, where: str, source: str) -> None:
        self.where, self.source = where, source
        if not isinstance(data, dict):
            self.fail(where or "top level", f"must be a table, got {type(data).__name__}")
        self.data = data
        self.taken: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

    def fail(self, key: str, problem: str) -> None:
        raise ConfigError(f"{self.source}: {key}: {problem}")

    def get(self, name: str, convert: Callable[[Any, str], Any], default: Any = _REQUIRED) -> Any:
        self.taken.add(name)
        if name not in self.data:
            if default is _REQUIRED:
                self.fail(self.key(name), "missing (required)")
            return default
        try:
            return convert(self.data[name], self.key(name))
        except _Bad as bad:
            self.fail(bad.key, bad.problem)

    def table(self, name: str, required: bool = True) -> _Table:
        self.taken.add(name)
        if name not in self.data and not required:
            return _Table({}, self.key(name), self.source)
        if name not in self.data:
            self.fail(self.key(name), "missing table (required)")
        return _Table(self.data[name], self.key(name), self.source)

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.taken)
        if unknown:
            self.fail(self.key(unknown[0]), f"unknown key (allowed here: {', '.join(sorted(self.taken))})")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string: JSON's escapes are TOML's
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def _valid(key: str, convert: Callable[[Any, str], Any], value: Any) -> None:
    """A value of the scenario's dataclasses checked as the file's reader checks it, where
    it is made (so that ``dataclasses.replace`` cannot bypass it): ConfigError naming the key."""
    try:
        convert(value, key)
    except _Bad as bad:
        raise ConfigError(f"{bad.key}: {bad.problem}") from None


class _Bad(Exception):
    def __init__(self, key: str, problem: str) -> None:
        super().__init__(problem)
        self.key, self.problem = key, problem


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _Bad(key, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        raise _Bad(key, f"must be finite, got {value!r}")
    return float(value)


def _positive(value: Any, key: str) -> float:
    x = _number(value, key)
    if x <= 0:
        raise _Bad(key, f"must be > 0, got {value!r}")
    return x


def _non_negative(value: Any, key: str) -> float:
    x = _number(value, key)
    if x < 0:
        raise _Bad(key, f"must be >= 0, got {value!r}")
    return x


def _probability(value: Any, key: str) -> float:
    x = _number(value, key)
    if not 0.0 <= x <= 1.0:
        raise _Bad(key, f"must be a probability in [0, 1], got {value!r}")
    return x


def _integer(value: Any, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _Bad(key, f"must be an integer, got {value!r}")
    return value


def _boolean(value: Any, key: str) -> bool:
    if not isinstance(value, bool):
        raise _Bad(key, f"must be true or false, got {value!r}")
    return value


def _latitude(value: Any, key: str) -> float:
    x = _number(value, key)
    if not -90.0 <= x <= 90.0:
        raise _Bad(key, f"must be a latitude in [-90, 90] degrees, got {value!r}")
    return x


def _longitude(value: Any, key: str) -> float:
    x = _number(value, key)
    if not -180.0 <= x <= 180.0:
        raise _Bad(key, f"must be a longitude in [-180, 180] degrees, got {value!r}")
    return x


def _text(value: Any, key: str) -> str:
    if not isinstance(value, str):
        raise _Bad(key, f"must be a string, got {value!r}")
    return value


_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


def _run_name(value: Any, key: str) -> str:
    """The scenario's name, which names its output directory (runs/NAME): letters, digits,
    '_', '-' and '.', not starting with '.', so that it cannot leave the output root."""
    name = _text(value, key)
    if not name or not set(name) <= _NAME_CHARS or name.startswith(".") or len(name) > 100:
        raise _Bad(key, f"must be 1-100 letters, digits, '_', '-' or '.' (not first), got {value!r}: it names the run's directory")
    return name


def _response_name(value: Any, key: str) -> str:
    """A model's name, "autopilot", or a model file (read and checked by bpe_mav/config.py)."""
    from bpe_mav.vehicle.response import MODELS, is_model_file

    name = _text(value, key)
    if name == "autopilot" or name in MODELS or is_model_file(name):
        return name
    raise _Bad(key, f"unknown response model {name!r} (one of {', '.join(MODELS)}, autopilot, or a .json file from identify --model)")


def _command_path(value: Any, key: str) -> str:
    from bpe_mav.vehicle.command import AUTO, PATHS

    if value not in (*PATHS, AUTO):
        raise _Bad(key, f"must be one of {', '.join(repr(p) for p in (*PATHS, AUTO))}, got {value!r}")
    return value


def _dimension(value: Any, key: str) -> int:
    if value not in (2, 3) or isinstance(value, bool):
        raise _Bad(key, f"must be 2 or 3, got {value!r}")
    return int(value)


def _vector(d: int, limit: float = MAX_COORDINATE_M, unit: str = "m") -> Callable[[Any, str], Vector]:
    def convert(value: Any, key: str) -> Vector:
        if not isinstance(value, list) or len(value) != d:
            raise _Bad(key, f"must be a list of {d} numbers (dimension = {d}), got {value!r}")
        out = tuple(_number(x, f"{key}[{i}]") for i, x in enumerate(value))
        for i, x in enumerate(out):
            if abs(x) > limit:
                raise _Bad(f"{key}[{i}]", f"must be within +-{limit:g} {unit}, got {value[i]!r}")
        return out

    return convert


def _points(d: int) -> Callable[[Any, str], tuple[Vector, ...]]:
    one = _vector(d)

    def convert(value: Any, key: str) -> tuple[Vector, ...]:
        if not isinstance(value, list) or len(value) < 2:
            raise _Bad(key, f"must be a list of at least 2 points, got {value!r}")
        return tuple(one(p, f"{key}[{i}]") for i, p in enumerate(value))

    return convert


def _edges(value: Any, key: str) -> tuple[tuple[int, int], ...]:
    if not isinstance(value, list) or not value:
        raise _Bad(key, f"must be a non-empty list of [tail, head] pairs, got {value!r}")
    out = []
    for k, e in enumerate(value):
        if not (isinstance(e, list) and len(e) == 2 and all(isinstance(a, int) and not isinstance(a, bool) for a in e)):
            raise _Bad(f"{key}[{k}]", f"must be a pair of agent numbers [i, j], got {e!r}")
        out.append((e[0], e[1]))
    return tuple(out)


def _check_distinct(points: tuple[Vector, ...], key: str, source: str) -> None:
    """No two agents within COINCIDENT_M of each other: O(n 3^d) with a grid of that cell size
    (two points that close share a cell or touch neighbouring ones)."""
    p = np.array(points)
    cells = np.floor(p / COINCIDENT_M).astype(np.int64)
    grid: dict[tuple[int, ...], list[int]] = {}
    for i, c in enumerate(map(tuple, cells.tolist())):
        grid.setdefault(c, []).append(i)
    d = p.shape[1]
    steps = np.array(np.meshgrid(*([[-1, 0, 1]] * d), indexing="ij")).reshape(d, -1).T.tolist()
    for c, members in grid.items():
        for step in steps:
            for j in grid.get(tuple(a + b for a, b in zip(c, step)), ()):
                for i in members:
                    if i < j and np.linalg.norm(p[i] - p[j]) < COINCIDENT_M:
                        raise ConfigError(f"{source}: {key}: agents {i + 1} and {j + 1} coincide at {list(points[i])}")


def _check_edges_apart(points: tuple[Vector, ...], edges: list[tuple[int, int]], key: str, source: str) -> None:
    """The two agents of every edge are apart (their bearing is defined)."""
    p = np.array(points)
    e = np.array(edges)
    short = np.flatnonzero(np.linalg.norm(p[e[:, 1]] - p[e[:, 0]], axis=1) < COINCIDENT_M)
    if short.size:
        i, j = edges[int(short[0])]
        raise ConfigError(f"{source}: {key}: agents {i + 1} and {j + 1} coincide at {list(points[i])}")


def _check_reach(desired: DesiredMotion, edges: list[tuple[int, int]], duration_s: float, source: str) -> None:
    """The desired formation stays in the local frame and its edges keep a length over the
    mission: |c + v t + e^(lambda t) R (q - c)| <= MAX_COORDINATE_M for t in [0, duration]."""
    q = np.array(desired.positions_m)
    c = np.array(desired.center_m)
    growth = math.exp(min(700.0, max(desired.scale_rate_per_s * duration_s, 0.0)))
    reach = float(np.abs(c).max() + np.abs(desired.velocity_m_s).max() * duration_s + growth * np.linalg.norm(q - c, axis=1).max())
    if reach > MAX_COORDINATE_M:
        raise ConfigError(f"{source}: desired: the formation reaches {reach:.3g} m from the origin by t = {duration_s:g} s "
                          f"(velocity_m_s, scale_rate_per_s over duration_s), past {MAX_COORDINATE_M:g} m")
    if desired.scale_rate_per_s < 0:
        e = np.array(edges)
        shortest = float(np.linalg.norm(q[e[:, 1]] - q[e[:, 0]], axis=1).min()) * math.exp(desired.scale_rate_per_s * duration_s)
        if shortest < COINCIDENT_M:
            raise ConfigError(f"{source}: desired.scale_rate_per_s: {desired.scale_rate_per_s:g} /s shrinks an edge to {shortest:.3g} m "
                              f"by t = {duration_s:g} s: its agents coincide")


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    """Parse and validate a scenario from TOML text; ``source`` names it in errors."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    top = _Table(raw, "", source)
    name = top.get("name", _run_name)
    description = top.get("description", _text, "")
    d = top.get("dimension", _dimension)
    duration = top.get("duration_s", _positive, 100.0)

    gt = top.table("graph")
    edges_1 = gt.get("edges", _edges)
    gt.done()

    it = top.table("initial")
    initial = it.get("positions_m", _points(d))
    it.done()
    n = len(initial)

    dt = top.table("desired")
    shape = dt.get("positions_m", _points(d))
    if len(shape) != n:
        dt.fail(dt.key("positions_m"), f"has {len(shape)} agents but initial.positions_m has {n}")
    center = dt.get("center_m", _vector(d), (0.0,) * d)
    velocity = dt.get("velocity_m_s", _vector(d, MAX_SPEED_M_S, "m/s"), (0.0,) * d)
    rate = dt.get("rotation_rate_rad_s", _number, 0.0)
    axis = dt.get("rotation_axis", _vector(3), (0.0, 0.0, 1.0))
    if d == 2 and "rotation_axis" in dt.data:
        dt.fail(dt.key("rotation_axis"), "only for dimension = 3 (2-D scenarios rotate in their plane)")
    norm = float(np.linalg.norm(axis))
    if norm < 1e-9:
        dt.fail(dt.key("rotation_axis"), f"must be a non-zero vector, got {list(axis)}")
    axis = tuple(float(a) / norm for a in axis)
    scale_rate = dt.get("scale_rate_per_s", _number, 0.0)
    dt.done()

    ct = top.table("control")
    control = Control(
        kp=ct.get("kp", _positive),
        rate_hz=ct.get("rate_hz", _positive, 50.0),
        max_speed_m_s=ct.get("max_speed_m_s", _positive, None),
    )
    ct.done()

    st = top.table("site", required=False)
    site = Site(
        origin_lat_deg=st.get("origin_lat_deg", _latitude, 47.397742),
        origin_lon_deg=st.get("origin_lon_deg", _longitude, 8.545594),
        origin_alt_m=st.get("origin_alt_m", _number, 488.0),
        altitude_m=st.get("altitude_m", _positive, 10.0),
    )
    st.done()

    lt = top.table("link", required=False)
    link = LinkImpairment(
        loss=lt.get("loss", _probability, 0.0),
        latency_s=lt.get("latency_s", _non_negative, 0.0),
        jitter_s=lt.get("jitter_s", _non_negative, 0.0),
        duplicate=lt.get("duplicate", _probability, 0.0),
        reorder=lt.get("reorder", _probability, 0.0),
        seed=lt.get("seed", _integer, 0),
    )
    lt.done()

    sf = top.table("safety", required=False)
    safety = Safety(min_separation_m=sf.get("min_separation_m", _non_negative, 0.0), hold=sf.get("hold", _boolean, False))
    sf.done()

    vt = top.table("vehicle", required=False)
    vehicle = Vehicles(response=vt.get("response", _response_name, "autopilot"), command=vt.get("command", _command_path, "auto"),
                       lead_s=vt.get("lead_s", _non_negative, None))
    vt.done()
    top.done()

    edges: list[tuple[int, int]] = []
    seen: set[tuple[int, int]] = set()
    for k, (i, j) in enumerate(edges_1):
        for a in (i, j):
            if not 1 <= a <= n:
                raise ConfigError(f"{source}: graph.edges[{k}]: agent {a} does not exist (agents are 1..{n})")
        if i == j:
            raise ConfigError(f"{source}: graph.edges[{k}]: [{i}, {j}] joins an agent to itself")
        if (min(i, j), max(i, j)) in seen:
            raise ConfigError(f"{source}: graph.edges[{k}]: [{i}, {j}] repeats an earlier edge")
        seen.add((min(i, j), max(i, j)))
        edges.append((i - 1, j - 1))
    graph = Graph(n, tuple(edges))
    if not is_connected(graph):
        raise ConfigError(f"{source}: graph.edges: the graph is not connected (it needs a spanning tree, Assumption 1)")
    _check_distinct(initial, "initial.positions_m", source)
    _check_edges_apart(shape, edges, "desired.positions_m", source)
    desired = DesiredMotion(
        positions_m=shape,
        center_m=center,
        velocity_m_s=velocity,
        rotation_rate_rad_s=rate,
        rotation_axis=axis,
        scale_rate_per_s=scale_rate,
    )
    _check_reach(desired, edges, duration, source)

    return Scenario(
        name=name,
        description=description,
        dimension=d,
        duration_s=duration,
        edges=tuple(edges),
        desired=desired,
        initial_positions_m=initial,
        control=control,
        site=site,
        link=link,
        safety=safety,
        vehicle=vehicle,
        source=source,
        text=text,
    )


def grid_scenario(n: int, *, spacing_m: float = 5.0, rate_hz: float = 50.0) -> Scenario:
    """A default layout of ``n`` vehicles: a square grid ``spacing_m`` apart on a ring graph,
    rotating slowly about its centre (so it is BPE). For ``bpe-mav sim --count N``."""
    return parse_scenario(grid_scenario_toml(n, spacing_m=spacing_m, rate_hz=rate_hz), f"<--count {n}>")


def grid_scenario_toml(n: int, *, spacing_m: float = 5.0, rate_hz: float = 50.0) -> str:
    """The TOML text of ``grid_scenario``."""
    if n < 2:
        raise ConfigError(f"--count {n}: a swarm needs at least 2 vehicles")
    side = int(np.ceil(np.sqrt(n)))
    pts = [[spacing_m * (k % side), spacing_m * (k // side)] for k in range(n)]
    edges = [[k + 1, k + 2] for k in range(n - 1)] + ([[n, 1]] if n > 2 else [])
    text = "\n".join([
        f'name = "grid_{n}"', 'description = "default layout"', "dimension = 2", "duration_s = 100.0",
        "[graph]", f"edges = {edges}",
        "[desired]", f"positions_m = {pts}", f"center_m = {[float(np.mean([p[0] for p in pts])), float(np.mean([p[1] for p in pts]))]}",
        "rotation_rate_rad_s = 0.05",
        "[initial]", f"positions_m = {pts}",
        "[control]", "kp = 1.0", f"rate_hz = {rate_hz}",
    ])
    return text + "\n"
