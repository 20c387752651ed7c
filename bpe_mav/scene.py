"""The swarm as a Foxglove scene, made from a run's records: the same scene live (bpe_mav/
live.py) and in every recording (``scene.mcap``, ``write_scene``).

``SceneState`` takes the records of a run in time order, as they are written or read back:
the simulator's ground truth (``/truth/swarm``) or, on real firmware, each controller's own
position in its steps (``/controller/step``), the bearings each step used and how old they
were, the simulator's counters (``/sim/stats``) and the events. ``messages`` turns the
newest state into Foxglove's well-known messages (protobuf bytes, from templates that
foxglove-sdk encoded once: bpe_mav/wire.py) and two JSON tables; ``Replay`` gives a scene
at each 1/RATE_HZ of flight:

- ``/scene/tf`` (FrameTransforms): ``world`` (ENU about the site origin: x east, y north,
  z up, metres) to ``vehicle_I`` at each vehicle; the 3-D panel follows ``world``;
- ``/scene/swarm`` (SceneUpdate): each vehicle numbered, in its own frame, which the
  entity follows (``frame_locked``); its velocity command as an arrow (1 s of it); where
  the formation wants it (p*_i about the vehicles' centroid, so the shape is seen
  wherever the swarm is) with the desired shape's edges, and the sensing graph's
  edges coloured by the age of the bearing they carry (green fresh, red 1 s or more, grey
  none);
- ``/scene/vehicle_I/fix`` (LocationFix; beyond 16 vehicles, one LocationFixes of them all
  on ``/scene/fixes``): the map;
- ``/scene/metrics``: |p~|, |delta| (paper, proof of Theorem 2: delta = p~ less the
  centroid of p~(0)), the shape error |p~ - mean(p~)| (what bearings can see: translation
  removed) and the closest approach;
- ``/scene/vehicles``: per vehicle its mode, the age of its newest command, setpoints
  rejected and link loss;
- ``/scene/log`` (Log): mode changes, failsafes, faults, separation warnings.

No I/O here: the sinks (a WebSocket server, an MCAP file) are the callers'.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, Iterable

import numpy as np
import orjson
from foxglove.messages import (ArrowPrimitive, Color, FrameTransform, FrameTransforms, LinePrimitive, LinePrimitiveLineType,
                               LocationFix, LocationFixes, Log, LogLevel, Point3, Pose, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive,
                               TextPrimitive, Timestamp, Vector3)

from bpe_mav.mavlink.frames import GeodeticOrigin, enu_to_geodetic
from bpe_mav.scenario import Scenario
from bpe_mav.wire import Template

RATE_HZ = 20.0  # scenes a second of flight in a recording; live, at most this many a second of wall time
TOPICS = ("/truth/swarm", "/controller/step", "/sim/stats", "/sim/events", "/controller/events", "/controller/separation")
LAZY = ("/truth/swarm", "/controller/step")  # every frame and step: read only when a scene shows it
PER_VEHICLE_TOPICS = 16  # up to this many vehicles, each has its own LocationFix topic
FRESH_S, OLD_S = 0.1, 1.0  # a bearing this old is green, this old or older red
WORLD = "world"

METRICS_SCHEMA = {
    "title": "bpe_mav.SceneMetrics", "type": "object",
    "properties": {"t_s": {"type": "number", "description": "mission time (s)"},
                   "p_tilde_norm": {"type": "number"}, "delta_norm": {"type": "number"},
                   "shape_error_m": {"type": "number"}, "min_distance_m": {"type": ["number", "null"]}},
}
VEHICLES_SCHEMA = {
    "title": "bpe_mav.SceneVehicles", "type": "object",
    "properties": {"t_s": {"type": "number"}, "vehicles": {"type": "array", "items": {"type": "object", "properties": {
        "vehicle": {"type": "integer"}, "mode": {"type": "string"}, "armed": {"type": ["boolean", "null"]},
        "command_age_s": {"type": ["number", "null"]}, "setpoints_rejected": {"type": ["integer", "null"]},
        "link_loss": {"type": ["number", "null"]}}}}},
}
JSON_SCHEMAS = {"/scene/metrics": METRICS_SCHEMA, "/scene/vehicles": VEHICLES_SCHEMA}

_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_ORIGIN = Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=_IDENTITY)
_VEHICLE = Color(r=0.12, g=0.47, b=0.71, a=1.0)
_DESIRED = Color(r=0.6, g=0.6, b=0.6, a=0.5)
_COMMAND = Color(r=1.0, g=0.5, b=0.05, a=1.0)
_NO_BEARING = (0.5, 0.5, 0.5, 0.6)
_TEXT = Color(r=1.0, g=1.0, b=1.0, a=1.0)
_BEARINGS = ("bearing_vehicle", "bearing_age_s")  # what a scene reads of a step (record/schemas.py: STEP)
_OWN = ("position_m", "command_enu_m_s")  # and, with no ground truth, these
_TRUTH = ("positions_m", "commands_m_s", "armed", "modes")  # what a scene reads of the ground truth (SWARM_STATE)
_DESIRED_SIZE = Vector3(x=0.2, y=0.2, z=0.2)
_SHADES = 20  # an edge's colour: one of this many steps from FRESH_S to OLD_S


def _body(i: int) -> SceneEntity:
    """Vehicle i's sphere and number in its own frame, which the entity follows (frame_locked)."""
    return SceneEntity(
        frame_id=f"vehicle_{i + 1}", id=f"vehicle_{i + 1}", frame_locked=True,
        spheres=[SpherePrimitive(pose=_ORIGIN, size=Vector3(x=0.3, y=0.3, z=0.3), color=_VEHICLE)],
        texts=[TextPrimitive(pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.4), orientation=_IDENTITY), billboard=True,
                             font_size=14.0, scale_invariant=True, color=_TEXT, text=str(i + 1))])


def _stamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def age_rgba(age_s: float | None) -> tuple[float, float, float, float]:
    """Green at FRESH_S or younger, through yellow, to red at OLD_S or older; grey for none."""
    if age_s is None or not math.isfinite(age_s):
        return _NO_BEARING
    s = min(1.0, max(0.0, (age_s - FRESH_S) / (OLD_S - FRESH_S)))
    return (min(1.0, 2 * s), min(1.0, 2 * (1 - s)), 0.1, 1.0)


PALETTE = np.array([age_rgba(FRESH_S + (OLD_S - FRESH_S) * k / _SHADES) for k in range(_SHADES + 1)] + [age_rgba(None)])


def arrow_orientations(u: np.ndarray) -> np.ndarray:
    """The rotations (quaternions x, y, z, w, one row each) taking +x (a Foxglove arrow's
    direction) onto each unit vector row of ``u``: half way between +x and u, about x cross u."""
    q = np.zeros((len(u), 4))
    q[:, 1], q[:, 2], q[:, 3] = -u[:, 2], u[:, 1], 1.0 + u[:, 0]
    q[q[:, 3] < 1e-9] = (0.0, 0.0, 1.0, 0.0)  # u = -x: half a turn about z
    q /= np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
    return q


class SceneState:
    """The newest of each record of a run, fed in time order (``feed``), as a scene (``messages``)."""

    def __init__(self, scenario: Scenario, mission_start_ns: int) -> None:
        self.scenario = scenario
        self.n = scenario.n
        self.mission_start_ns = mission_start_ns
        self.motion = scenario.motion()
        self.origin = GeodeticOrigin(scenario.site.origin_lat_deg, scenario.site.origin_lon_deg, scenario.site.origin_alt_m)
        self.time_ns: int | None = None  # of the newest positions
        self.truth = False  # positions from the simulator's ground truth (else from the controllers' steps)
        self.truth_coming = False  # a simulator records this run: no scene from the steps before its ground truth
        self.lag_s = 0.0  # how late a step may be fed (live): an age is counted from then on, not from the step
        self.pos = np.full((self.n, 3), np.nan)
        self.cmd = np.full((self.n, 3), np.nan)
        self.modes: list[str] = [""] * self.n
        self.armed: list[bool | None] = [None] * self.n
        self.step_ns: list[int | None] = [None] * self.n  # each controller's newest step
        self._step_s = np.full(self.n, np.nan)  # each controller's newest step read, s of log time
        self.rejected: list[int | None] = [None] * self.n
        self.loss: list[float | None] = [None] * self.n
        self.events: list[tuple[int, LogLevel, str]] = []
        self.centroid0: np.ndarray | None = None  # of p~ at mission time 0 (delta's reference)
        self._truth: Any = None  # the newest ground truth not yet read into pos, cmd, modes
        self._bodies = [_body(i) for i in range(self.n)]  # each vehicle's entity: it moves with its frame
        self._edges = np.asarray(scenario.edges, np.int64).reshape(-1, 2)
        # [k, 0]: how old edge k's first vehicle's bearing of the second was at its newest step; [k, 1] the other way (inf: none)
        self.bearing_age = np.full((len(self._edges), 2), np.inf)
        self._slots: dict[tuple[int, int], tuple[int, int]] = {}  # (vehicle, neighbour) -> its place in bearing_age
        for k, (i, j) in enumerate(self._edges.tolist()):
            self._slots[(i, j)], self._slots[(j, i)] = (k, 0), (k, 1)
        self._own_slots = [[slot for (a, _), slot in self._slots.items() if a == i] for i in range(self.n)]
        self._templates: Any = None  # (tf, swarm, fixes): bpe_mav/wire.py, made on the first scene
        self._steps: list[Any] = [None] * self.n  # each controller's newest step not yet read
        self._fix_topics = [f"/scene/vehicle_{i + 1}/fix" for i in range(self.n)] if self.n <= PER_VEHICLE_TOPICS else ["/scene/fixes"]

    # ------------------------------------------------------------ records in

    def feed(self, topic: str, log_time_ns: int, data: Any, vehicle: int | None = None) -> None:
        """One record; ``vehicle`` (1-based): whose controller wrote it (a step carries no id
        of its own). ``data`` is the record as read, or, for the frequent topics (the ground
        truth, the steps), a function that reads it: only those a scene shows are read."""
        if topic == "/truth/swarm":
            if self.truth and self.time_ns is not None and log_time_ns < self.time_ns:
                return  # (a live view may see one file's records late)
            self.truth, self.time_ns, self._truth = True, log_time_ns, data
        elif topic == "/controller/step":
            if vehicle is None or not 1 <= vehicle <= self.n:
                return
            i = vehicle - 1
            last = self.step_ns[i]
            if last is not None and log_time_ns < last:
                return
            self.step_ns[i], self._steps[i] = log_time_ns, data
            if not self.truth:
                self.time_ns = log_time_ns if self.time_ns is None else max(self.time_ns, log_time_ns)
        elif topic == "/sim/stats":
            for k, v in enumerate(data.get("vehicles") or ()):
                if k < self.n:
                    self.rejected[k] = int(v.get("setpoints_rejected", 0))
            for k, v in enumerate(data.get("impairment") or ()):
                if k < self.n:
                    offered = v["down"]["offered"] + v["up"]["offered"]
                    self.loss[k] = (v["down"]["dropped"] + v["up"]["dropped"]) / offered if offered else 0.0
        elif topic in ("/sim/events", "/controller/events"):
            text = str(data.get("text", ""))
            who = data.get("vehicle")
            level = LogLevel.Warning if any(w in text.lower() for w in ("failsafe", "fault", "lost", "reject", "stale")) else LogLevel.Info
            self.events.append((log_time_ns, level, f"vehicle {who}: {text}" if who is not None else text))
        elif topic == "/controller/separation":
            self.events.append((log_time_ns, LogLevel.Warning, "separation: " + ", ".join(f"{k} {v}" for k, v in data.items())))

    # ------------------------------------------------------------ scene out

    def mission_s(self, ns: int) -> float:
        return (ns - self.mission_start_ns) / 1e9

    def ready(self) -> bool:
        """Whether every vehicle has a position (from the ground truth, or each its controller's step)."""
        if self.truth_coming and not self.truth:
            return False
        return self.time_ns is not None and (self.truth or all(ns is not None for ns in self.step_ns))

    def _settle(self) -> None:
        """Read the newest ground truth and steps fed since the last scene."""
        if self._truth is not None:
            data = self._truth(_TRUTH) if callable(self._truth) else self._truth
            self._truth = None
            pos = np.asarray(data["positions_m"] if data else (), float).reshape(-1, 3)
            if len(pos) == self.n:
                self.pos = pos
                cmds = data.get("commands_m_s")
                if isinstance(cmds, np.ndarray) and cmds.shape == (self.n, 3):
                    self.cmd = cmds
                elif cmds is not None and len(cmds) == self.n:  # (as JSON: a row None for none)
                    self.cmd = np.array([[math.nan] * 3 if c is None else c for c in cmds], float).reshape(-1, 3)
                modes, armed = data.get("modes"), data.get("armed")
                if modes is not None and len(modes):
                    self.modes = list(modes)
                if armed is not None and len(armed):
                    self.armed = [bool(a) for a in armed]
        fields = _BEARINGS if self.truth else _BEARINGS + _OWN
        for i, step in enumerate(self._steps):
            if step is None:
                continue
            data = step(fields) if callable(step) else step
            self._steps[i] = None
            if not data:
                continue
            if "bearing_vehicle" in data:
                who, ages = data["bearing_vehicle"], data["bearing_age_s"]
            else:  # (a JSON step, as read whole)
                who, ages = [b["vehicle"] for b in data.get("bearings") or ()], [b["age_s"] for b in data.get("bearings") or ()]
            table, slots = self.bearing_age, self._slots
            for own in self._own_slots[i]:
                table[own] = np.inf
            for j, a in zip(who, ages):
                slot = slots.get((i, int(j) - 1))
                if slot is not None:
                    table[slot] = a
            self._step_s[i] = (self.step_ns[i] or 0) / 1e9
            if not self.truth:
                self.pos[i] = self.scenario.to_enu(np.asarray(data["position_m"], float))
                self.cmd[i] = np.asarray(data["command_enu_m_s"], float)[:3]

    def logs(self) -> list[tuple[str, Any]]:
        """The events fed since the last call, as Log messages."""
        out: list[tuple[str, Any]] = [("/scene/log", Log(timestamp=_stamp(ns), level=level, message=text, name="bpe-mav"))
                                      for ns, level, text in self.events]
        self.events = []
        return out

    def messages(self) -> list[tuple[str, Any]]:
        """(topic, message) of the newest state: the Foxglove messages' protobuf bytes, dicts
        for the JSON tables, and the events fed since the last call as Log messages."""
        out = self.logs()
        if not self.ready():
            return out
        self._settle()
        if not np.isfinite(self.pos).all():
            return out
        ns = self.time_ns
        assert ns is not None
        sc, pos = self.scenario, self.pos
        t_m = self.mission_s(ns)
        p = sc.from_enu(pos)
        desired = self.motion.positions(max(0.0, t_m))
        p_tilde = p - desired
        if t_m >= 0 and self.centroid0 is None:
            self.centroid0 = p_tilde.mean(axis=0)
        # the desired shape about the vehicles' centroid, in the world frame
        desired_enu = sc.to_enu(desired - desired.mean(axis=0) + p.mean(axis=0))

        tf, swarm, fixes = self._templates or self._make_templates()
        out.append(("/scene/tf", tf.fill(pos, ns)[0]))
        out.append(("/scene/swarm", swarm.fill(self._swarm_values(ns, pos, desired_enu), ns)[0]))
        lat, lon, alt = enu_to_geodetic(pos, self.origin)
        out += zip(self._fix_topics, fixes.fill(np.column_stack([lat, lon, alt]), ns))
        diff = pos[:, None, :] - pos[None, :, :]
        dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        np.fill_diagonal(dist, np.inf)
        out.append(("/scene/metrics", {
            "t_s": t_m, "p_tilde_norm": float(np.linalg.norm(p_tilde)),
            "delta_norm": float(np.linalg.norm(p_tilde - (self.centroid0 if self.centroid0 is not None else p_tilde.mean(axis=0)))),
            "shape_error_m": float(np.linalg.norm(p_tilde - p_tilde.mean(axis=0))),
            "min_distance_m": float(dist.min()) if self.n > 1 else None}))
        n, lag, s_ns = self.n, self.lag_s, ns / 1e9
        modes = self.modes[:n] + [""] * (n - len(self.modes))
        armed = self.armed[:n] + [None] * (n - len(self.armed))
        ages = [None if step is None else max(0.0, s_ns - step / 1e9 - lag) for step in self.step_ns]
        out.append(("/scene/vehicles", {"t_s": t_m, "vehicles": [
            {"vehicle": i, "mode": m, "armed": a, "command_age_s": age, "setpoints_rejected": r, "link_loss": loss}
            for i, m, a, age, r, loss in zip(range(1, n + 1), modes, armed, ages, self.rejected, self.loss)]}))
        return out

    def _make_templates(self) -> tuple[Template, Template, Template]:
        """The scene's messages as templates (bpe_mav/wire.py): their doubles in the order
        ``_swarm_values`` gives them."""
        n, e = self.n, len(self._edges)

        def tf(v: list[float], stamp: Timestamp) -> list[Any]:
            return [FrameTransforms(transforms=[
                FrameTransform(timestamp=stamp, parent_frame_id=WORLD, child_frame_id=f"vehicle_{i + 1}",
                               translation=Vector3(x=v[3 * i], y=v[3 * i + 1], z=v[3 * i + 2]), rotation=_IDENTITY) for i in range(n)])]

        def swarm(v: list[float], stamp: Timestamp) -> list[Any]:
            it = iter(v)

            def vec() -> Vector3:
                return Vector3(x=next(it), y=next(it), z=next(it))

            def point() -> Point3:
                return Point3(x=next(it), y=next(it), z=next(it))

            arrows = [ArrowPrimitive(pose=Pose(position=vec(), orientation=Quaternion(x=next(it), y=next(it), z=next(it), w=next(it))),
                                     shaft_length=next(it), shaft_diameter=next(it), head_length=next(it), head_diameter=next(it),
                                     color=_COMMAND) for _ in range(n)]
            spheres = [SpherePrimitive(pose=Pose(position=vec(), orientation=_IDENTITY), size=_DESIRED_SIZE, color=_DESIRED)
                       for _ in range(n)]
            shape = [point() for _ in range(2 * e)]
            graph = [point() for _ in range(2 * e)]
            colours = [Color(r=next(it), g=next(it), b=next(it), a=next(it)) for _ in range(2 * e)]
            return [SceneUpdate(entities=self._bodies + [
                SceneEntity(timestamp=stamp, frame_id=WORLD, id="commands", arrows=arrows),
                SceneEntity(timestamp=stamp, frame_id=WORLD, id="desired", spheres=spheres, lines=[LinePrimitive(
                    type=LinePrimitiveLineType.LineList, pose=_ORIGIN, thickness=0.02, points=shape, color=_DESIRED)]),
                SceneEntity(timestamp=stamp, frame_id=WORLD, id="graph", lines=[LinePrimitive(
                    type=LinePrimitiveLineType.LineList, pose=_ORIGIN, thickness=0.04, points=graph, colors=colours)])])]

        def fixes(v: list[float], stamp: Timestamp) -> list[Any]:
            each = [LocationFix(timestamp=stamp, frame_id=f"vehicle_{i + 1}", latitude=v[3 * i], longitude=v[3 * i + 1],
                                altitude=v[3 * i + 2]) for i in range(n)]
            return each if n <= PER_VEHICLE_TOPICS else [LocationFixes(fixes=each)]

        self._templates = (Template(tf, 3 * n), Template(swarm, 11 * n + 3 * n + 6 * e + 6 * e + 8 * e), Template(fixes, 3 * n))
        return self._templates

    def _swarm_values(self, ns: int, pos: np.ndarray, desired_enu: np.ndarray) -> np.ndarray:
        """/scene/swarm's doubles: each vehicle's command as an arrow from it (1 s of it; none:
        of no length), where the formation wants it, the desired shape's edges, the sensing
        edges and their colours (each edge the age of its freshest bearing, in ``_SHADES`` steps)."""
        speed = np.sqrt(np.einsum("ij,ij->i", self.cmd, self.cmd))
        moving = np.isfinite(speed) & (speed >= 1e-6)
        arrows = np.zeros((self.n, 11))
        arrows[:, :3] = pos
        arrows[:, 6] = 1.0
        if moving.any():
            v = speed[moving]
            a = arrows[moving]
            a[:, 3:7] = arrow_orientations(self.cmd[moving] / v[:, None])
            a[:, 7], a[:, 8], a[:, 9], a[:, 10] = np.maximum(0.0, v - 0.15), 0.05, np.minimum(0.15, v), 0.15
            arrows[moving] = a
        ends = self._edges.ravel()
        age = self.edge_ages(ns)
        shades = np.where(np.isfinite(age), np.clip(np.ceil((age - FRESH_S) / (OLD_S - FRESH_S) * _SHADES), 0, _SHADES), _SHADES + 1)
        colours = np.repeat(PALETTE[shades.astype(np.int64)], 2, axis=0)
        return np.concatenate([arrows.ravel(), desired_enu.ravel(), desired_enu[ends].ravel(), pos[ends].ravel(), colours.ravel()])

    def edge_ages(self, ns: int) -> np.ndarray:
        """How old, at ``ns``, the freshest bearing of each sensing edge (i, j) is, of either
        end's newest step: its age then and the time since, less ``lag_s`` (inf: neither
        carries it)."""
        since = np.maximum(0.0, ns / 1e9 - self._step_s - self.lag_s)
        since = np.where(np.isnan(since), np.inf, since)
        return np.minimum(self.bearing_age[:, 0] + since[self._edges[:, 0]], self.bearing_age[:, 1] + since[self._edges[:, 1]])


Emit = Callable[[int, list[tuple[str, Any]]], None]


class Replay:
    """Records (topic, log time, data, vehicle; in time order, in as many batches as they
    come) into scenes: one at the first record at or after each ``every_ns`` of flight,
    given to ``emit(log_time_ns, messages)`` once every record of its instant is in (a
    later record has come, or ``finish``). The same for a recording (``replay``) and live."""

    def __init__(self, state: SceneState, every_ns: int) -> None:
        self.state = state
        self.every_ns = every_ns
        self.due: int | None = None
        self.pending: int | None = None
        self.last: int | None = None  # the instant of the last scene given
        self.count = 0

    def feed(self, records: Iterable[tuple[str, int, Any, int | None]], emit: Emit) -> None:
        state = self.state
        for topic, ns, data, vehicle in records:
            if self.pending is not None and ns > self.pending:
                self._emit(emit)
            state.feed(topic, ns, data, vehicle)
            if self.pending is None and state.ready() and state.time_ns is not None and (self.due is None or state.time_ns >= self.due):
                self.pending = state.time_ns
                self.due = (state.time_ns // self.every_ns + 1) * self.every_ns
        if state.events and self.pending is None:
            emit(state.events[-1][0], state.logs())  # (events before the first positions, or between scenes)

    def finish(self, emit: Emit) -> None:
        """The scene of the newest instant (the run's last, at its end), and the events not yet given."""
        state = self.state
        if self.pending is None and state.ready() and state.time_ns is not None and state.time_ns != self.last:
            self.pending = state.time_ns
        if self.pending is not None:
            self._emit(emit)
        if state.events:
            emit(state.events[-1][0], state.logs())

    def _emit(self, emit: Emit) -> None:
        assert self.pending is not None
        emit(self.pending, self.state.messages())
        self.count, self.last, self.pending = self.count + 1, self.pending, None


def replay(scenario: Scenario, mission_start_ns: int, records: Iterable[tuple[str, int, Any, int | None]],
           emit: Emit, rate_hz: float = RATE_HZ, truth: bool = False) -> int:
    """A run's records (in time order) into scenes ``rate_hz`` a second of flight (``Replay``);
    returns how many. ``truth``: the records hold the simulator's."""
    state = SceneState(scenario, mission_start_ns)
    state.truth_coming = truth
    r = Replay(state, int(round(1e9 / rate_hz)))
    r.feed(records, emit)
    r.finish(emit)
    return r.count


Schema = tuple[str, str, bytes]  # name, encoding, data


def _schema(kind: Any) -> tuple[Schema, str]:
    s = kind.get_schema()
    return (s.name, s.encoding, bytes(s.data)), s.encoding


@functools.lru_cache(maxsize=None)
def schema_of(topic: str) -> tuple[Schema, str]:
    """A scene topic's schema (name, encoding, data) and message encoding."""
    json_schema = JSON_SCHEMAS.get(topic)
    if json_schema is not None:
        return (str(json_schema["title"]), "jsonschema", orjson.dumps(json_schema)), "json"
    kind = {"/scene/log": Log, "/scene/tf": FrameTransforms, "/scene/swarm": SceneUpdate, "/scene/fixes": LocationFixes}.get(topic, LocationFix)
    return _schema(kind)


def topics(n: int) -> list[str]:
    """Every topic of the scene of ``n`` vehicles (a sink advertises them all at once)."""
    fixes = [f"/scene/vehicle_{i + 1}/fix" for i in range(n)] if n <= PER_VEHICLE_TOPICS else ["/scene/fixes"]
    return ["/scene/tf", "/scene/swarm", *fixes, "/scene/metrics", "/scene/vehicles", "/scene/log"]


def encode(message: Any) -> bytes:
    """A scene message's bytes: protobuf for Foxglove's messages (made as bytes already, or
    foxglove-sdk objects), JSON for the tables."""
    if isinstance(message, bytes):
        return message
    return orjson.dumps(message) if isinstance(message, dict) else message.encode()
