"""Foxglove's well-known JSON schemas, so a recording opens in Foxglove with a 3-D view.

Only the fields used here are listed (Foxglove ignores no required field of these).
Frame "enu" is the shared scenario frame (x east, y north, z up, metres).
"""

from __future__ import annotations

from typing import Sequence

_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}}}
_VEC3 = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}

POSES_IN_FRAME = {
    "title": "foxglove.PosesInFrame", "type": "object",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "poses": {"type": "array", "items": _POSE}},
}
SCENE_UPDATE = {
    "title": "foxglove.SceneUpdate", "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _TIME,
            "frame_locked": {"type": "boolean"}, "metadata": {"type": "array", "items": {"type": "object"}},
            "lines": {"type": "array", "items": {"type": "object", "properties": {
                "type": {"type": "integer"}, "pose": _POSE, "thickness": {"type": "number"},
                "scale_invariant": {"type": "boolean"}, "points": {"type": "array", "items": _VEC3},
                "color": _COLOR, "colors": {"type": "array"}, "indices": {"type": "array"}}}},
        }}},
    },
}
LOCATION_FIX = {
    "title": "foxglove.LocationFix", "type": "object",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "latitude": {"type": "number"},
                   "longitude": {"type": "number"}, "altitude": {"type": "number"},
                   "position_covariance": {"type": "array", "items": {"type": "number"}},
                   "position_covariance_type": {"type": "integer"}},
}

_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
LINE_LIST = 2


def stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def poses(ns: int, positions: Sequence[Sequence[float]], frame_id: str = "enu") -> dict:
    """foxglove.PosesInFrame of points (orientation: identity; the vehicles are point masses)."""
    return {"timestamp": stamp(ns), "frame_id": frame_id,
            "poses": [{"position": {"x": p[0], "y": p[1], "z": p[2]}, "orientation": _IDENTITY} for p in positions]}


def graph_lines(ns: int, positions: Sequence[Sequence[float]], edges: Sequence[tuple[int, int]], frame_id: str = "enu") -> dict:
    """foxglove.SceneUpdate with one line list: the graph's edges between the vehicles."""
    pts = []
    for i, j in edges:
        for k in (i, j):
            p = positions[k]
            pts.append({"x": p[0], "y": p[1], "z": p[2]})
    entity = {"timestamp": stamp(ns), "frame_id": frame_id, "id": "graph", "lifetime": {"sec": 0, "nsec": 0},
              "frame_locked": False, "metadata": [],
              "lines": [{"type": LINE_LIST, "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _IDENTITY},
                         "thickness": 0.03, "scale_invariant": False, "points": pts,
                         "color": {"r": 0.1, "g": 0.1, "b": 0.1, "a": 1.0}, "colors": [], "indices": []}]}
    return {"deletions": [], "entities": [entity]}


def location(ns: int, lat_deg: float, lon_deg: float, alt_m: float, frame_id: str) -> dict:
    return {"timestamp": stamp(ns), "frame_id": frame_id, "latitude": lat_deg, "longitude": lon_deg, "altitude": alt_m,
            "position_covariance": [0.0] * 9, "position_covariance_type": 0}
