"""A benchmark's figures as a page fragment of the manual (docs/figures/NAME.md).

Every benchmark script takes ``--figures``: what it prints is then also written, with the
command that printed it, the date and the machine it ran on (CPU, cores, memory, OS,
Python), to ``docs/figures/NAME.md``, which docs/benchmarks.md shows (tools/mkdocs_hooks.py).
So the figures in the manual are the scripts' own output, never copied by hand.
"""

from __future__ import annotations

import contextlib
import datetime
import io
import os
import platform
import sys
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIGURES = ROOT / "docs" / "figures"


def machine() -> str:
    """The machine in one line: CPU model, cores, memory, OS and Python (no host name)."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kib = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f", {kib / 2**20:.0f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    return f"{cpu}, {os.cpu_count()} cores{mem}; {platform.system()} {platform.release()}; Python {platform.python_version()}"


class _Tee(io.TextIOBase):
    def __init__(self, out) -> None:
        self.out, self.kept = out, io.StringIO()

    def write(self, text: str) -> int:
        self.kept.write(text)
        return self.out.write(text)

    def flush(self) -> None:
        self.out.flush()


@contextlib.contextmanager
def figures(stem: str) -> Iterator[None]:
    """Around a benchmark's ``main()``: with ``--figures`` on its command line (taken off
    before the script's own parser sees it), keep what it prints and at the end write it to
    docs/figures/STEM[-WHAT].md, WHAT its first argument when that is not a flag
    (``lockstep``, ``swarm``, ...); ``--figures=NAME`` writes docs/figures/NAME.md."""
    flag = next((a for a in sys.argv[1:] if a == "--figures" or a.startswith("--figures=")), None)
    if flag is None:
        yield
        return
    sys.argv.remove(flag)
    what = sys.argv[1] if len(sys.argv) > 1 and not sys.argv[1].startswith("-") else ""
    name = flag.partition("=")[2] or (f"{stem}-{what}" if what else stem)
    tee = _Tee(sys.stdout)
    started = datetime.datetime.now(datetime.timezone.utc)
    sys.stdout = tee
    try:
        yield
    finally:
        sys.stdout = tee.out
    script = Path(sys.argv[0]).resolve()
    shown = script.relative_to(ROOT).as_posix() if script.is_relative_to(ROOT) else script.name
    command = " ".join(["python", shown, *sys.argv[1:]])
    FIGURES.mkdir(parents=True, exist_ok=True)
    path = FIGURES / f"{name}.md"
    path.write_text(f"`{command}`, {started:%Y-%m-%d}, on {machine()}:\n\n```\n{tee.kept.getvalue().rstrip()}\n```\n")
    print(f"wrote {path}")
