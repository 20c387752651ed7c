"""Real time: how long a controller sleeps between control steps, without I/O.

After answering a position it sleeps until shortly (QUIET_MARGIN_S) before the next one
due at the control rate. What arrives meanwhile (the positions in between, the
neighbours' relays) waits in the socket and is read in one go: one wakeup per control
step instead of one per datagram. Waking a process is what costs (cold caches: about
0.2 ms on a 2-core VM after a 15 ms sleep, against 10 us of work for a decode and a
record).

The next position's wall time comes from the vehicle's clock rate against the wall clock
(1 in real time, K under a simulator at --speedup K), measured over at least a second of
vehicle time (RATE_BASELINE_MS), where a late wakeup is a few percent of the baseline
rather than all of it. Plain numbers in (boot ms, wall seconds), a wall time out.
"""

from __future__ import annotations

QUIET_MARGIN_S = 0.002  # wake this long before the next position is due
MAX_QUIET_S = 0.2  # never sleep longer than this
RATE_BASELINE_MS = 1000  # vehicle time over which the clock rate is measured
MAX_BASELINE_MS = 5 * RATE_BASELINE_MS  # a longer gap (a lost stream, a reboot) starts a new baseline
LATE_READ_S = 0.05  # a position read up to this late after its planned wakeup is timed from the plan


class SleepPlan:
    """When to wake for the next position: ``quiet_until`` (wall seconds; 0 until the
    clock rate is known), planned at every step answered."""

    def __init__(self) -> None:
        self.quiet_until = 0.0
        self.clock_rate: float | None = None  # vehicle seconds per wall second
        self._baseline: tuple[float, int] | None = None  # (wall, boot ms) the rate is measured from

    def stepped(self, boot_ms: int, wall: float, next_due_ms: float | None) -> None:
        """The position of ``boot_ms``, which arrived at wall time ``wall``, was answered;
        the next one the control rate takes is due at vehicle time ``next_due_ms``."""
        planned = self.quiet_until + QUIET_MARGIN_S  # when this position was expected
        if 0.0 <= wall - planned <= LATE_READ_S:
            wall = planned  # read late (the timer woke us late): timed from its arrival, or lateness adds up
        base = self._baseline
        if base is None or not 0 < boot_ms - base[1] <= MAX_BASELINE_MS or wall <= base[0]:
            self._baseline = (wall, boot_ms)  # a new baseline (start, reboot, gap)
        elif boot_ms - base[1] >= RATE_BASELINE_MS:
            rate = (boot_ms - base[1]) / 1000.0 / (wall - base[0])
            self.clock_rate = rate if self.clock_rate is None else 0.5 * self.clock_rate + 0.5 * rate
            self._baseline = (wall, boot_ms)
        if self.clock_rate is not None and next_due_ms is not None:
            self.quiet_until = wall + min(MAX_QUIET_S, (next_due_ms - boot_ms) / 1000.0 / self.clock_rate - QUIET_MARGIN_S)
