"""Mission time from autopilot time: SYSTEM_TIME maps each system's time_boot_ms to Unix time.

Every vehicle boots at its own moment, but GPS (or simulation) time is shared, so
mission time t = unix(time_boot_ms) - mission_start is the same on every vehicle. A
controller learns each system's offset unix_us - boot_ms * 1000 from SYSTEM_TIME (its
own vehicle's and its neighbours', relayed with their positions).
"""

from __future__ import annotations


EARLIEST_GPS_TIME_US = 1_420_070_400_000_000  # 2015-01-01 UTC (the MAVLink signing epoch)


class MissionClock:
    """Offsets per sysid and the shared mission start (Unix microseconds)."""

    def __init__(self, mission_start_unix_us: int) -> None:
        self.start_us = int(mission_start_unix_us)
        self._offset_us: dict[int, int] = {}

    def observe(self, sysid: int, time_unix_usec: int, time_boot_ms: int) -> None:
        """Record a SYSTEM_TIME of ``sysid``. A Unix time before 2015 is no GPS time yet
        and is ignored: PX4 sends 0, ArduPilot a few microseconds, until its GPS fix."""
        if time_unix_usec >= EARLIEST_GPS_TIME_US:
            self._offset_us[sysid] = int(time_unix_usec) - int(time_boot_ms) * 1000

    def offset_us(self, sysid: int) -> int | None:
        """Unix time less boot time of ``sysid`` (None before its SYSTEM_TIME)."""
        return self._offset_us.get(sysid)

    def knows(self, sysid: int) -> bool:
        return sysid in self._offset_us

    def mission_time_s(self, sysid: int, time_boot_ms: int) -> float | None:
        """Seconds since mission start of a ``sysid`` timestamp, or None before its SYSTEM_TIME."""
        off = self._offset_us.get(sysid)
        if off is None:
            return None
        return (int(time_boot_ms) * 1000 + off - self.start_us) / 1e6
