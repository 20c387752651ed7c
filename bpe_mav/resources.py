"""What a command needs of the machine, checked before it starts: memory and open files.

A command that would need more than the machine has says so in one line naming the
setting to change, instead of failing part-way with a MemoryError or EMFILE.
"""

from __future__ import annotations

import os

from bpe_mav.errors import ConfigError

# Keep this much of the memory free for everything else the command holds.
MEMORY_SHARE = 0.8
# Sockets, recordings, logs and pipes a process opens besides one socket per vehicle.
SPARE_FILES = 64


def available_memory_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (Linux); the physical memory elsewhere; None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def size_text(nbytes: float) -> str:
    """1536 -> '1.5 KiB': binary units, three significant figures."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(nbytes) < 1024 or unit == "PiB":
            return f"{nbytes:.3g} {unit}"
        nbytes /= 1024
    raise AssertionError("unreachable")


def require_memory(nbytes: float, what: str, fix: str) -> None:
    """ConfigError when ``what`` needs more than MEMORY_SHARE of the available memory."""
    free = available_memory_bytes()
    if free is not None and nbytes > MEMORY_SHARE * free:
        raise ConfigError(f"{what}: about {size_text(nbytes)} of memory needed, this machine has {size_text(free)} free: {fix}")


def require_open_files(count: int, what: str, fix: str) -> None:
    """Raise the soft limit on open files towards the hard one if ``count`` (+ SPARE_FILES)
    needs it; ConfigError when even the hard limit is too low."""
    try:
        import resource
    except ImportError:  # not on POSIX: nothing to check
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    needed = count + SPARE_FILES
    if soft == resource.RLIM_INFINITY or needed <= soft:
        return
    if hard == resource.RLIM_INFINITY or needed <= hard:
        resource.setrlimit(resource.RLIMIT_NOFILE, (needed, hard))
        return
    raise ConfigError(f"{what}: {needed} open files needed, this process may open {hard} at most (ulimit -n): {fix}")


def require_offline_memory(scenario, duration_s: float, rate_hz: float | None, command: str) -> None:
    """Refuse, before any work, an offline law whose series would not fit in memory."""
    from bpe_mav.vehicle.simulate import samples_of, series_bytes

    samples = samples_of(duration_s, rate_hz)
    what = f"the offline law of {command} ({duration_s:g} s" + (f" at {rate_hz:g} Hz" if rate_hz else ", continuous") + f", {scenario.n} agents)"
    require_memory(series_bytes(scenario.n, len(scenario.edges), scenario.dimension, samples), what,
                   "shorten duration_s (--duration)" + (" or lower control.rate_hz (--rate)" if rate_hz else ""))
