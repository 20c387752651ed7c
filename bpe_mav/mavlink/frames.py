"""Frames: WGS-84 geodetic <-> a local east-north-up (ENU) frame about a shared origin.

Real autopilots keep one local NED origin per vehicle (their own home), so geometry
across vehicles is built from GLOBAL_POSITION_INT (lat/lon in 1e-7 deg, alt in mm)
converted about the scenario's geodetic origin, common to every vehicle. Scenario
coordinates are ENU (x east, y north, z up); MAVLink local frames are NED.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


@dataclass(frozen=True, slots=True)
class GeodeticOrigin:
    """The shared frame origin: latitude, longitude (deg), altitude AMSL (m)."""

    lat_deg: float
    lon_deg: float
    alt_m: float


def _ecef(lat_rad: np.ndarray, lon_rad: np.ndarray, alt_m: np.ndarray) -> np.ndarray:
    s, c = np.sin(lat_rad), np.cos(lat_rad)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
    return np.stack([(n + alt_m) * c * np.cos(lon_rad), (n + alt_m) * c * np.sin(lon_rad), (n * (1 - WGS84_E2) + alt_m) * s], axis=-1)


def _enu_basis(origin: GeodeticOrigin) -> np.ndarray:
    lat, lon = np.radians(origin.lat_deg), np.radians(origin.lon_deg)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])  # rows: e, n, u


@functools.lru_cache(maxsize=16)
def _origin_frame(origin: GeodeticOrigin) -> tuple[np.ndarray, np.ndarray]:
    """The origin's ECEF position (3,) and ENU basis (rows e, n, u), computed once per origin."""
    o = _ecef(np.radians(origin.lat_deg), np.radians(origin.lon_deg), np.asarray(origin.alt_m, float))
    o.flags.writeable = False
    basis = _enu_basis(origin)
    basis.flags.writeable = False
    return o, basis


def geodetic_to_enu(lat_deg, lon_deg, alt_m, origin: GeodeticOrigin) -> np.ndarray:
    """ENU metres (..., 3) of geodetic points about ``origin`` (exact WGS-84)."""
    p = _ecef(np.radians(np.asarray(lat_deg, float)), np.radians(np.asarray(lon_deg, float)), np.asarray(alt_m, float))
    o, basis = _origin_frame(origin)
    return (p - o) @ basis.T


def enu_to_geodetic(enu_m: np.ndarray, origin: GeodeticOrigin) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lat_deg, lon_deg, alt_m) of ENU points about ``origin``; inverse of geodetic_to_enu.

    ECEF to geodetic by fixed-point iteration on latitude (converges to 1e-12 rad in
    a few steps at any altitude a drone flies).
    """
    enu = np.asarray(enu_m, float)
    if enu.ndim == 2 and len(enu) <= FLOAT_ROWS:
        frame = _enu_frame(origin)
        lat_deg, lon_deg, alt_m = zip(*(frame.to_geodetic(*p) for p in enu.tolist())) if len(enu) else ((), (), ())
        return np.array(lat_deg), np.array(lon_deg), np.array(alt_m)
    o, basis = _origin_frame(origin)
    x, y, z = np.moveaxis(o + enu @ basis, -1, 0)
    lat, lon, alt = _ecef_to_geodetic(x, y, z, np.sin, np.cos, np.sqrt, np.arctan2, np.hypot)
    return np.degrees(lat), np.degrees(lon), alt


def _ecef_to_geodetic(x, y, z, sin, cos, sqrt, atan2, hypot):
    """ECEF (m) -> (lat rad, lon rad, alt m) by fixed-point iteration on latitude: with
    numpy's functions for arrays, math's for one point (EnuFrame.to_geodetic)."""
    lon = atan2(y, x)
    r = hypot(x, y)
    lat = atan2(z, r * (1 - WGS84_E2))
    for _ in range(6):
        s = sin(lat)
        n = WGS84_A / sqrt(1 - WGS84_E2 * s * s)
        alt = r / cos(lat) - n
        lat = atan2(z, r * (1 - WGS84_E2 * n / (n + alt)))
    s = sin(lat)
    n = WGS84_A / sqrt(1 - WGS84_E2 * s * s)
    return lat, lon, r / cos(lat) - n


FLOAT_ROWS = 8  # enu_to_geodetic point by point in floats up to this many (a small fleet's every frame: 73 -> 16 us for 4)


@functools.lru_cache(maxsize=16)
def _enu_frame(origin: GeodeticOrigin) -> "EnuFrame":
    return EnuFrame(origin)


class EnuFrame:
    """geodetic_to_enu and enu_to_geodetic for one point at a time, in plain floats (what a
    controller does 50 times a second per vehicle heard; ten times cheaper than the array
    version)."""

    def __init__(self, origin: GeodeticOrigin) -> None:
        self.origin = origin
        o, basis = _origin_frame(origin)
        self._o = tuple(o.tolist())
        self._b = tuple(tuple(row) for row in basis.tolist())

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        s, c = math.sin(lat), math.cos(lat)
        n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * s * s)
        dx = (n + alt_m) * c * math.cos(lon) - self._o[0]
        dy = (n + alt_m) * c * math.sin(lon) - self._o[1]
        dz = (n * (1 - WGS84_E2) + alt_m) * s - self._o[2]
        (e0, e1, e2), (n0, n1, n2), (u0, u1, u2) = self._b
        return (e0 * dx + e1 * dy + e2 * dz, n0 * dx + n1 * dy + n2 * dz, u0 * dx + u1 * dy + u2 * dz)

    def to_geodetic(self, e: float, n: float, u: float) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m): enu_to_geodetic's iteration for one point."""
        (e0, e1, e2), (n0, n1, n2), (u0, u1, u2) = self._b
        x = self._o[0] + e * e0 + n * n0 + u * u0
        y = self._o[1] + e * e1 + n * n1 + u * u1
        z = self._o[2] + e * e2 + n * n2 + u * u2
        lat, lon, alt = _ecef_to_geodetic(x, y, z, math.sin, math.cos, math.sqrt, math.atan2, math.hypot)
        return math.degrees(lat), math.degrees(lon), alt


_SWAP, _FLIP = [1, 0, 2], np.array([1.0, 1.0, -1.0])  # the axis change is its own inverse


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """(e, n, u) -> (n, e, d) for vectors (..., 3)."""
    return np.asarray(v, float)[..., _SWAP] * _FLIP


def ned_floats(enu: ArrayLike) -> tuple[float, float, float]:
    """enu_to_ned for one vector, as plain floats (what every setpoint sent needs three
    times; 4.3 -> 0.35 us a vector)."""
    e, n, u = np.asarray(enu, dtype=float).tolist()
    return n, e, -u


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """(n, e, d) -> (e, n, u) for vectors (..., 3)."""
    return np.asarray(v, float)[..., _SWAP] * _FLIP
