"""How far each neighbour's clock runs from ours, from when its positions arrive.

Each vehicle times its positions by its own GPS clock (SYSTEM_TIME). Real vehicles agree to
well under a millisecond; SITL instances started one after another were 0.7 s apart, more
than the neighbour timeout. A relayed position is a few milliseconds old when it arrives,
so its time less our own clock then is the disagreement (plus that latency); the median of
the last 50 is taken. Beyond 0.1 s the neighbour's positions are re-timed onto our clock
(never dropped for it), and the disagreement is reported. A clock that jumps (an
autopilot's time before and after its GPS fix) starts the samples afresh: they are only
compared on one basis.
"""

from __future__ import annotations

import statistics
from collections import deque

SAMPLES = 50  # arrivals per neighbour whose median is its clock offset
JUMP_US = 20_000  # a SYSTEM_TIME offset moving more than this is a clock jump: samples start afresh
DISAGREEMENT_S = 0.1  # a neighbour's clock further off than this is re-timed and reported
FIRST = 20  # samples before the first estimate; then one every TICK
TICK = 10
MOVE_S = 0.02  # an estimate that moved less than this is kept


class ClockOffsets:
    """``offset_s[j]``: how far neighbour j's clock runs ahead of ours (0 within 0.1 s)."""

    def __init__(self, neighbours: tuple[int, ...]) -> None:
        self.samples: dict[int, deque[float]] = {j: deque(maxlen=SAMPLES) for j in neighbours}
        self.basis: dict[int, tuple[int, int]] = {}  # neighbour -> (our, its) SYSTEM_TIME offsets of its samples
        self.offset_s: dict[int, float] = {}
        self.reported: dict[int, float] = {}
        self.count: dict[int, int] = {j: 0 for j in neighbours}  # samples on the current basis (the deque holds the last 50)

    def sample(self, j: int, t_j_s: float, now_s: float, basis: tuple[int, int]) -> float | None:
        """One arrival: j's position of mission time ``t_j_s`` (its clock) arrived at our
        mission time ``now_s``; ``basis``: our and its clock offsets (µs) now. Returns the
        disagreement when it is newly worth reporting (first beyond 0.1 s, or moved by 0.1 s
        since last reported), else None."""
        q = self.samples[j]
        old = self.basis.get(j)
        if old is None or abs(basis[0] - old[0]) > JUMP_US or abs(basis[1] - old[1]) > JUMP_US:
            q.clear()
            self.count[j] = 0
            self.basis[j] = basis
        q.append(t_j_s - now_s)
        n = self.count[j] = self.count[j] + 1
        if n < FIRST or n % TICK:  # (the count, not the deque's length: that stays at 50 once full)
            return None
        offset = statistics.median(q)
        if abs(offset) < DISAGREEMENT_S:
            offset = 0.0
        prev = self.offset_s.get(j, 0.0)
        if abs(offset - prev) >= MOVE_S or (offset == 0.0) != (prev == 0.0):
            self.offset_s[j] = offset
        reported = self.reported.get(j)
        if offset and (reported is None or abs(offset - reported) > DISAGREEMENT_S):
            self.reported[j] = offset
            return offset
        return None
