"""Minimum-separation monitor (Assumption 3): the distance to every vehicle heard recently.

Distances are used here only, never by the law. A vehicle closer than the minimum is a
breach once, until it is back beyond the minimum (restored).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np


class SeparationMonitor:
    def __init__(self, min_separation_m: float, timeout_s: float) -> None:
        self.limit = min_separation_m
        self.timeout_s = timeout_s  # a position older than this (mission time) is not judged
        self.breached: set[int] = set()

    def check(self, p_i: np.ndarray, t_s: float, heard: Iterable[tuple[int, float | None, np.ndarray | None]]
              ) -> tuple[list[tuple[int, float]], list[tuple[int, float]]]:
        """Our position ``p_i`` at mission time ``t_s`` against each (vehicle, its position's
        mission time, position) heard: (new breaches, restored), each as (vehicle, distance)."""
        new, restored = [], []
        for j, t_j, p_j in heard:
            if t_j is None or p_j is None or t_s - t_j > self.timeout_s:
                continue
            dist = float(np.linalg.norm(p_j - p_i))
            if dist < self.limit and j not in self.breached:
                self.breached.add(j)
                new.append((j, dist))
            elif dist >= self.limit and j in self.breached:
                self.breached.discard(j)
                restored.append((j, dist))
        return new, restored
