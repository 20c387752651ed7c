"""Decimation of a telemetry stream to a slower rate, on the vehicle's own clock."""

from __future__ import annotations


class Cadence:
    """Pass the first sample at or after each multiple of ``period_ms`` since the first one.

    With 50 Hz positions and a 20 Hz period this passes every 2nd or 3rd position, 20 Hz
    on average (a fixed "at least 49 ms since the last one" passes every 3rd: 16.7 Hz). A
    sample of the current period or of the one before (a duplicate, a reordered one) is
    held back; a clock that jumps back further (a reboot) or ahead starts it afresh.
    """

    def __init__(self, period_ms: float) -> None:
        self.period_ms = period_ms
        self.next_ms: float | None = None

    def due(self, time_boot_ms: int) -> bool:
        nxt, period, t = self.next_ms, self.period_ms, time_boot_ms
        if nxt is not None and nxt - 2 * period - 0.5 <= t < nxt - 0.5:
            return False  # within the current period, or at most one before it
        self.next_ms = nxt + period if nxt is not None and 0 <= t - nxt < period else t + period
        return True
