"""The simulator's lockstep gate: which vehicles have answered the frame.

In lockstep, frame k+1 starts only once every participating vehicle has answered frame k:
sent a SET_POSITION_TARGET_LOCAL_NED whose time_boot_ms echoes the newest
GLOBAL_POSITION_INT delivered to it in frame k, or a newer one (a position that the
link reordered behind a newer one is not answered again). A vehicle takes part once it
has answered at all; one that misses a frame's wait is left out until it answers again;
a vehicle whose positions of a frame were all lost is not waited for in that frame.
In real time the frames are paced by the wall clock (sim/server.py); the gate only
counts.
"""

from __future__ import annotations

import numpy as np


class LockstepGate:
    def __init__(self, n: int) -> None:
        self.participating: set[int] = set()
        self.echo_ms: list[int | None] = [None] * n  # newest echo heard (before impairment)
        self.newest_ms = np.full(n, -1, dtype=np.int64)  # newest position time delivered to each vehicle
        self.delivered_ms: list[set[int]] = [set() for _ in range(n)]  # GPI times delivered this frame
        self.timeouts = 0

    def new_frame(self) -> None:
        for delivered in self.delivered_ms:
            delivered.clear()

    def delivered(self, i: int, gpi_ms: int) -> None:
        """Vehicle i was sent its position of ``gpi_ms`` (its boot time) this frame."""
        self.delivered_ms[i].add(gpi_ms)
        if gpi_ms > self.newest_ms[i]:
            self.newest_ms[i] = gpi_ms

    def delivered_all(self, rows: np.ndarray, gpi_ms: int) -> None:
        """The vehicles ``rows`` (a mask) were sent their position of ``gpi_ms``, past the
        accounting of this frame (real time, where nobody waits)."""
        self.newest_ms[rows] = np.maximum(self.newest_ms[rows], gpi_ms)

    def echoed(self, i: int, echo_ms: int, lockstep: bool) -> None:
        """Vehicle i's controller sent a setpoint echoing its position of ``echo_ms``
        (counted even if the network then loses it); only a position delivered counts."""
        if echo_ms <= self.newest_ms[i]:
            prev = self.echo_ms[i]
            self.echo_ms[i] = echo_ms if prev is None else max(prev, echo_ms)
        if lockstep:
            self.participating.add(i)

    def answered(self) -> set[int]:
        """Vehicles that answered the positions delivered to them this frame."""
        return {i for i, (echo, got) in enumerate(zip(self.echo_ms, self.delivered_ms)) if echo is not None and got and echo >= max(got)}

    def awaited(self) -> set[int]:
        """Participating vehicles that were delivered a position this frame (a lost one is not waited for)."""
        return {i for i in self.participating if self.delivered_ms[i]}

    def waiting(self) -> set[int]:
        return self.awaited() - self.answered()

    def leave_out(self, vehicles: set[int]) -> None:
        """The wait for ``vehicles`` timed out: they take part again once they answer."""
        self.timeouts += 1
        self.participating -= vehicles
