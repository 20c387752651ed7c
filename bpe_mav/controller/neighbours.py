"""Neighbour positions as they arrive over MAVLink, and the bearings made from them.

A controller hears its neighbours' GLOBAL_POSITION_INT (relayed by their controllers,
sysid kept) and their SYSTEM_TIME (to put each position on the mission clock). The
bearing to a neighbour is the unit vector between the two latest positions; its
distance is dropped here, before the control law sees anything.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bpe_mav.mavlink.clock import MissionClock
from bpe_mav.mavlink.translate import PositionFix

REBOOT_STEP_MS = 2000  # time_boot_ms going back further than this is a reboot, not a late packet


@dataclass(frozen=True, slots=True)
class Bearing:
    """A measured bearing to neighbour ``index`` (0-based agent).

    g: (d,) unit vector, from our position at t_self_s to the neighbour's at
    t_neighbour_s. t_own_s: the step's own fix time. age_s: t_own_s - t_neighbour_s.
    """

    index: int
    g: np.ndarray
    t_neighbour_s: float
    t_own_s: float
    t_self_s: float  # the instant of our own end of the bearing (t_neighbour_s, or t_own_s if that is older)

    @property
    def age_s(self) -> float:
        return self.t_own_s - self.t_neighbour_s


class NeighbourTable:
    """Latest fix of each neighbour (by agent index), with staleness in mission time."""

    def __init__(self, neighbours: tuple[int, ...], clock: MissionClock) -> None:
        self.neighbours = neighbours
        self.clock = clock
        self.latest: dict[int, PositionFix] = {}
        self.previous: dict[int, PositionFix] = {}  # the fix ``latest`` replaced
        self.fixes_in = 0
        self.clock_offset_s: dict[int, float] = {}  # how far a neighbour's clock runs ahead of ours (re-timed by it)

    def update(self, index: int, fix: PositionFix) -> bool:
        """Keep ``fix`` if it is newer than what we have; True when kept."""
        old = self.latest.get(index)
        if old is not None and fix.time_boot_ms <= old.time_boot_ms and fix.time_boot_ms + REBOOT_STEP_MS > old.time_boot_ms:
            return False  # older or duplicate (a large step back means the vehicle rebooted)
        if old is not None:
            self.previous[index] = old
        self.latest[index] = fix
        self.fixes_in += 1
        return True

    def mission_time_s(self, index: int, fix: PositionFix | None = None) -> float | None:
        """The latest fix's (or ``fix``'s) time on our own mission clock (its own clock less
        the offset measured)."""
        fix = fix or self.latest.get(index)
        if fix is None:
            return None
        t = self.clock.mission_time_s(fix.sysid, fix.time_boot_ms)
        return None if t is None else t - self.clock_offset_s.get(index, 0.0)

    def bearings(
        self, own_at: Callable[[float], np.ndarray], t_own_s: float, positions_of: dict[int, np.ndarray], timeout_s: float,
        held: dict[int, tuple[PositionFix, np.ndarray] | None] | None = None,
    ) -> tuple[list[Bearing], list[int]]:
        """Bearings to every neighbour fresher than ``timeout_s``; returns (bearings, stale indices).

        Each bearing is the direction between the two vehicles at the neighbour's fix time
        t_j: own_at(t_j) gives our own position then (the caller keeps its recent track),
        so both ends of the bearing belong to one instant, as a synchronised sensor would
        see it, however late the neighbour's position came. positions_of: neighbour
        index -> its position in scenario coordinates (d,). ``held``: neighbours whose
        bearing is made from another (fix, position) than the latest, None for none at all.
        """
        out, stale = [], []
        held = held or {}
        for j in self.neighbours:
            fix: PositionFix | None
            p_j: np.ndarray | None
            if j in held:
                pair = held[j]
                fix, p_j = pair if pair is not None else (None, None)
            else:
                fix, p_j = self.latest.get(j), positions_of.get(j)
            t_j = None if fix is None else self.mission_time_s(j, fix)
            if t_j is None or p_j is None or t_own_s - t_j > timeout_s:
                stale.append(j)
                continue
            t_self = min(t_j, t_own_s)  # a fix newer than our own is paired with our latest
            rel = p_j - own_at(t_self)
            dist = float(np.sqrt(rel @ rel))
            if dist < 1e-6:
                stale.append(j)
                continue
            out.append(Bearing(j, rel / dist, t_j, t_own_s, t_self))
        return out, stale
