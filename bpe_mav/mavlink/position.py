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

import numpy as np

PAIR_WINDOW_MS = 100  # pair a global fix with a local one at most this far apart
RESET_JUMP_M = 1.0
MAX_SAMPLES = 5000  # beyond this the average becomes a slow moving average (follows drift)


class SharedPosition:
    """Fuses one vehicle's global and local positions; times are its time_boot_ms."""

    def __init__(self) -> None:
        self.offset = np.zeros(3)
        self.samples = 0
        self.local: tuple[int, np.ndarray, np.ndarray] | None = None  # (boot_ms, enu from home, enu velocity)
        self.resets = 0
        self.last_cell: tuple[int, int, int] | None = None

    def on_local(self, time_boot_ms: int, xyz_ned_m: tuple[float, float, float], v_ned_m_s: tuple[float, float, float]) -> None:
        """LOCAL_POSITION_NED: metres and m/s, NED, about the vehicle's own origin."""
        (n, e, d), (vn, ve, vd) = xyz_ned_m, v_ned_m_s
        self.local = (int(time_boot_ms), np.array((e, n, -d), dtype=float), np.array((ve, vn, -vd), dtype=float))  # NED -> ENU

    def on_global(self, time_boot_ms: int, enu_m: np.ndarray, cell: tuple[int, int, int]) -> np.ndarray:
        """GLOBAL_POSITION_INT already in the shared frame; returns the fused position (3,).

        cell: the message's integer (lat, lon, alt), which identifies its quantisation cell.
        """
        if self.local is None:
            return enu_m
        t_local, p_local, v_local = self.local
        gap_ms = int(time_boot_ms) - t_local
        if abs(gap_ms) > PAIR_WINDOW_MS:
            return enu_m
        local_now = p_local + v_local * (gap_ms / 1000.0)
        sample = enu_m - local_now
        jump = sample - self.offset
        if self.samples >= 10 and float(np.sqrt(jump @ jump)) > RESET_JUMP_M:
            self.samples = 0
            self.resets += 1
            self.last_cell = None
        if cell != self.last_cell:
            self.last_cell = cell
            self.samples = min(self.samples + 1, MAX_SAMPLES)
            self.offset += (sample - self.offset) / self.samples
        return local_now + self.offset
