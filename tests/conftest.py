import os

# One BLAS thread per test worker, set before numpy loads, as the launcher gives every
# process it starts (bpe_mav/launcher.py): the suite runs two workers on two cores, and a
# worker fitting a response (identify's recurrence is one large matrix product) otherwise
# spins a second OpenBLAS thread for no gain in time (16.4 s either way on the shipped
# recordings, 35 s of CPU instead of 18), taking the core a real-time test on the other
# worker needs.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


@pytest.fixture(scope="session")
def configs() -> Path:
    return CONFIGS


import itertools
import socket
import subprocess
import sys

_next_block = itertools.count()


_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)  # the suite runs on both cores (pytest-xdist)


def free_port_block(size: int = 40) -> int:
    """A base port with ``size`` consecutive free UDP ports (tests never share ports): each
    xdist worker (up to four) draws from its own range of 3,300, so two never probe the same
    block, and all of them below the ports the project picks by itself (14540-15640 by
    default, free blocks from 20000 up when a run is given no --base-port) and below Linux's
    ephemeral ports (32768-60999): a process that takes a port there after the probe found
    it free would make the run refuse it."""
    for _ in range(200):
        base = 1100 + (_WORKER % 4) * 3300 + ((os.getpid() * 7 + next(_next_block) * 97) % 33) * 100
        socks = []
        try:
            for p in range(base, base + size):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", p))
                socks.append(s)
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port block")


def bpe_mav(*args: str, timeout: float = 300.0, check: bool = True) -> subprocess.CompletedProcess:
    """Run the real command line in a child process."""
    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", *args], capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"bpe-mav {' '.join(args)} exited {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}")
    return proc


def run_args(base: int) -> list[str]:
    return ["--base-port", str(base), "--swarm-base-port", str(base + 20), "--gcs-port", "0"]


def pid_of(*needles: str, wait_s: float = 20.0) -> int:
    """The pid of the one process whose command line holds every needle (from /proc),
    waiting up to ``wait_s`` for it to start."""
    import time
    from pathlib import Path

    deadline = time.monotonic() + wait_s
    while True:
        found = []
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    cmd = (d / "cmdline").read_bytes().split(b"\0")
                except OSError:
                    continue
                if all(n.encode() in cmd for n in needles):
                    found.append(int(d.name))
        if len(found) == 1 or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert len(found) == 1, f"{needles}: {found}"
    return found[0]


def _kind(item) -> int:
    """0: ``alone``; 1: in this process (at most a core); 2: ``integration`` (process swarms)."""
    if item.get_closest_marker("alone") is not None:
        return 0
    return 2 if item.get_closest_marker("integration") is not None else 1


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """The ``alone`` tests first, on one worker (one xdist group), while the other worker
    waits; then the tests that stay in their own process, the process swarms after them."""
    for item in items:
        if _kind(item) == 0:
            item.add_marker(pytest.mark.xdist_group("alone"))
    items.sort(key=_kind)


@pytest.fixture(autouse=True)
def _machine_share(request, tmp_path_factory):
    """Tests marked ``alone`` run while no other test runs: they assert how a real-time swarm
    keeps its 5 ms waits and 20 ms frames, which anything busy beside it takes from it on a
    2-core VM (a spin loop on the other core: one vehicle's steps on one instant 77-80%,
    once 27%, against 99.6-100% without it; on another day it made no difference). Every
    other test holds a shared lock, an ``alone`` one the exclusive lock; a turnstile taken
    first by both keeps the exclusive one from waiting behind a stream of shared ones."""
    import fcntl

    kind = _kind(request.node)
    root = tmp_path_factory.getbasetemp().parent if os.environ.get("PYTEST_XDIST_WORKER") else tmp_path_factory.getbasetemp()
    alone = kind == 0
    with open(root / "bpe-mav-turnstile.lock", "a") as gate, open(root / "bpe-mav-machine.lock", "a") as machine:
        fcntl.flock(gate, fcntl.LOCK_EX)
        fcntl.flock(machine, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        if not alone:
            fcntl.flock(gate, fcntl.LOCK_UN)
        yield
