"""Mission time from autopilot time: SYSTEM_TIME maps each system's time_boot_ms to Unix time.

Every vehicle boots at its own moment, but GPS (or simulation) time is shared, so
mission time t = unix(time_boot_ms) - mission_start is the same on every vehicle. A
controller learns each system's offset unix_us - boot_ms * 1000 from SYSTEM_TIME (its
own vehicle's and its neighbours', relayed with their positions).
"""

from __future__ import annotations


class MissionClock:
    """Offsets per sysid and the shared mission start (Unix microseconds)."""

    def __init__(self, mission_start_unix_us: int) -> None:
        self.start_us = int(mission_start_unix_us)
        self._offset_us: dict[int, int] = {}

    def observe(self, sysid: int, time_unix_usec: int, time_boot_ms: int) -> None:
        """Record a SYSTEM_TIME of ``sysid``; a zero Unix time (no GPS yet) is ignored."""
        if time_unix_usec > 0:
            self._offset_us[sysid] = int(time_unix_usec) - int(time_boot_ms) * 1000

    def knows(self, sysid: int) -> bool:
        return sysid in self._offset_us

    def mission_time_s(self, sysid: int, time_boot_ms: int) -> float | None:
        """Seconds since mission start of a ``sysid`` timestamp, or None before its SYSTEM_TIME."""
        off = self._offset_us.get(sysid)
        if off is None:
            return None
        return (int(time_boot_ms) * 1000 + off - self.start_us) / 1e6
