"""A vehicle's position in the shared frame from GLOBAL_POSITION_INT and LOCAL_POSITION_NED.

GLOBAL_POSITION_INT is what every vehicle agrees on, but it is quantised to 1e-7 deg
(about 1.1 cm north, 0.75 cm east at 47 deg latitude): at the paper's metre scale
that is a bearing error of a degree or more whenever two agents pass close. The
local position (float metres) is smooth but sits in each vehicle's own frame. So
the offset between the two frames, which is constant, is averaged over every pair
of messages, and the position is the local one plus the averaged offset: the
quantisation error averages out while the vehicle moves. Only a global fix that
falls in a new quantisation cell adds a sample: a hovering vehicle repeats one cell,
whose error would otherwise take over the average. Without LOCAL_POSITION_NED
the global position is used as it is. A jump of the offset (an EKF origin reset)
restarts the average.
"""

from __future__ import annotations

import math

import numpy as np

PAIR_WINDOW_MS = 100  # pair a global fix with a local one at most this far apart
RESET_JUMP_M = 1.0
MAX_SAMPLES = 5000  # beyond this the average becomes a slow moving average (follows drift)


class SharedPosition:
    """Fuses one vehicle's global and local positions; times are its time_boot_ms.

    Plain floats inside: each message touches three coordinates, for which numpy's
    per-call cost was most of the work (a GLOBAL_POSITION_INT in a new cell and a
    LOCAL_POSITION_NED took 7.0 and 2.4 us with arrays, 1.9 and 0.36 us so), with results
    equal to the bit. A controller fuses every position it hears, its own and its
    neighbours', at the telemetry rate."""

    def __init__(self) -> None:
        self._offset = (0.0, 0.0, 0.0)
        self.samples = 0
        # (boot_ms, enu from home, enu velocity)
        self.local: tuple[int, tuple[float, float, float], tuple[float, float, float]] | None = None
        self.resets = 0
        self.last_cell: tuple[int, int, int] | None = None

    @property
    def offset(self) -> np.ndarray:
        """The shared frame less the vehicle's local one (3,), averaged (m)."""
        return np.array(self._offset)

    def on_local(self, time_boot_ms: int, xyz_ned_m: tuple[float, float, float], v_ned_m_s: tuple[float, float, float]) -> None:
        """LOCAL_POSITION_NED: metres and m/s, NED, about the vehicle's own origin."""
        (n, e, d), (vn, ve, vd) = xyz_ned_m, v_ned_m_s
        self.local = (int(time_boot_ms), (float(e), float(n), -float(d)), (float(ve), float(vn), -float(vd)))  # NED -> ENU

    def on_global(self, time_boot_ms: int, enu_m: tuple[float, float, float], cell: tuple[int, int, int]) -> np.ndarray:
        """GLOBAL_POSITION_INT already in the shared frame (e, n, u floats); returns the fused
        position (3,).

        cell: the message's integer (lat, lon, alt), which identifies its quantisation cell.
        """
        if self.local is None:
            return np.array(enu_m, dtype=float)
        t_local, (px, py, pz), (vx, vy, vz) = self.local
        gap_ms = int(time_boot_ms) - t_local
        if abs(gap_ms) > PAIR_WINDOW_MS:
            return np.array(enu_m, dtype=float)
        h = gap_ms / 1000.0
        lx, ly, lz = px + vx * h, py + vy * h, pz + vz * h  # the local position at the global fix's time
        gx, gy, gz = enu_m
        sx, sy, sz = gx - lx, gy - ly, gz - lz  # one sample of the offset
        ox, oy, oz = self._offset
        if self.samples >= 10 and math.sqrt((sx - ox) ** 2 + (sy - oy) ** 2 + (sz - oz) ** 2) > RESET_JUMP_M:
            self.samples = 0
            self.resets += 1
            self.last_cell = None
        if cell != self.last_cell:
            self.last_cell = cell
            self.samples = k = min(self.samples + 1, MAX_SAMPLES)
            ox, oy, oz = ox + (sx - ox) / k, oy + (sy - oy) / k, oz + (sz - oz) / k
            self._offset = (ox, oy, oz)
        return np.array((lx + ox, ly + oy, lz + oz))
