"""Decimation of a telemetry stream to a slower rate, on the vehicle's own clock."""

from __future__ import annotations

SLACK = 0.3  # a sample this share of a period early still counts for its instant


class Cadence:
    """Pass the first sample at or after each multiple of ``period_ms`` since the first one,
    allowing samples up to ``SLACK`` of a period early (jittered streams).

    With 50 Hz positions and a 20 Hz period this passes every 2nd or 3rd position, 20 Hz
    on average (a fixed "at least 49 ms since the last one" passes every 3rd: 16.7 Hz).
    PX4 streams its 50 Hz positions 16 and 24 ms apart: without the slack, a control
    rate of 50 Hz would drop the early ones and step at 34-49 Hz. A sample of the
    current period or of the one before (a duplicate, a reordered one) is held back; a
    clock that jumps back further (a reboot) or ahead starts it afresh.
    """

    def __init__(self, period_ms: float) -> None:
        self.period_ms = period_ms
        self.slack_ms = SLACK * period_ms
        self.next_ms: float | None = None

    def due(self, time_boot_ms: int) -> bool:
        nxt, period, t = self.next_ms, self.period_ms, time_boot_ms
        if nxt is not None:
            d = t - nxt
            if -2 * period - 0.5 <= d < -self.slack_ms:
                return False  # within the current period, or at most one before it
            if -self.slack_ms <= d < period:
                self.next_ms = nxt + period
                return True
        self.next_ms = t + period
        return True
