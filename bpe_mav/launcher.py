"""``bpe-mav run``: the simulator and one controller process per vehicle, end to end.

Starts the controllers (they wait for their vehicle's HEARTBEAT), then the simulator;
relays the simulator's progress; when the simulator ends, stops every controller
(SIGTERM, then SIGKILL after a grace period). A controller that dies early is
reported (exit code or signal); with ``restart`` it is started again after
RESTART_DELAY_S, recording to a new file (controller_I.rK.mcap), and otherwise the run stops. The simulator dying, or
Ctrl-C, stops everything; children also die with the launcher (PR_SET_PDEATHSIG), so no
process is orphaned. Leaves in the output directory every process's MCAP file and log,
``summary.json`` and the plots.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from bpe_mav.controller.loop import READY_TEXT
from bpe_mav.errors import BpeMavError

log = logging.getLogger("bpe_mav.run")

RESTART_DELAY_S = 2.0  # wall seconds between a controller's death and its restart (no restart storm)


class RunError(BpeMavError, RuntimeError):
    """A process of the run failed."""


@dataclass(frozen=True, slots=True, kw_only=True)
class RunOptions:
    config: Path
    out: Path
    lockstep: bool = True
    speedup: float = 1.0
    duration_s: float
    flavour: str = "px4"
    start: str = "paper"
    bringup_s: float = 0.0
    base_port: int = 14540
    swarm_base_port: int = 15540
    gcs_port: int | None = 14550
    sign: bool = False
    restart: bool = False  # start a controller again when it dies
    sim_args: tuple[str, ...] = ()
    controller_args: tuple[str, ...] = ()


def _die_with_parent() -> None:  # runs in the child before exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _spawn(args: list[str], log_path: Path, *, stdout_pipe: bool = False) -> subprocess.Popen:
    logf = open(log_path, "wb")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE if stdout_pipe else logf, stderr=logf,
        preexec_fn=_die_with_parent, env=env,
    )


def _await_ready(controllers: list[subprocess.Popen], logs: list[Path], timeout_s: float = 120.0) -> None:
    """Until every controller has opened its links (its log says so), so that the vehicles do
    not stream into closed ports, nor time out in real time while tens of processes start."""
    waiting = set(range(len(controllers)))
    deadline = time.monotonic() + timeout_s
    while waiting and time.monotonic() < deadline:
        for i in sorted(waiting):
            if controllers[i].poll() is not None:
                waiting.discard(i)  # the run loop reports it
            elif READY_TEXT.encode() in _read(logs[i]):
                waiting.discard(i)
        time.sleep(0.02)
    if waiting:
        raise RunError(f"controllers {', '.join(str(i + 1) for i in sorted(waiting))} not ready after {timeout_s:g} s (logs in {logs[0].parent})")


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError:
        return b""


def _last_line(path: Path) -> str:
    try:
        lines = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return lines[-1] if lines else ""


def _stop(procs: list[subprocess.Popen], grace_s: float = 5.0) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def describe_exit(code: int) -> str:
    """'exited with code 3' or 'was killed by SIGKILL'."""
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


def launch(n: int, opts: RunOptions, *, epoch_unix_us: int, progress=print) -> dict:
    """Run the swarm; returns process facts (exit codes, wall time). Raises RunError on failure."""
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    py = [sys.executable, "-m", "bpe_mav.cli"]
    mission_start = epoch_unix_us + int(round(opts.bringup_s * 1e6))
    key_args: list[str] = []
    if opts.sign:
        key = out / "signing.key"
        key.write_text(os.urandom(32).hex() + "\n")
        key.chmod(0o600)
        key_args = ["--key-file", str(key)]
    def start_controller(i: int, generation: int) -> subprocess.Popen:
        name = f"controller_{i + 1}" + (f".r{generation}" if generation else "")
        args = py + ["controller", str(opts.config), "--vehicle", str(i + 1),
                     "--link", f"udpin:127.0.0.1:{opts.base_port + i}", "--mission-start-us", str(mission_start),
                     "--swarm-base-port", str(opts.swarm_base_port), "--record", str(out / f"{name}.mcap"),
                     *key_args, *opts.controller_args]
        if opts.lockstep:
            args.append("--lockstep")
        return _spawn(args, out / f"{name}.log")

    controllers = [start_controller(i, 0) for i in range(n)]
    restarts = [0] * n
    deaths: list[str] = []
    due: dict[int, float] = {}  # controller index -> when to restart it
    sim_args = py + ["sim", str(opts.config), "--flavour", opts.flavour, "--start", opts.start,
                     "--duration", str(opts.duration_s + opts.bringup_s), "--base-port", str(opts.base_port),
                     "--epoch-us", str(epoch_unix_us), "--mission-start-us", str(mission_start), "--record", str(out / "sim.mcap"), "--progress", "10",
                     "--gcs-port", str(opts.gcs_port or 0), *key_args, *opts.sim_args]
    sim_args += ["--lockstep"] if opts.lockstep else ["--speedup", str(opts.speedup)]
    _await_ready(controllers, [out / f"controller_{i + 1}.log" for i in range(n)])
    wall0 = time.monotonic()
    sim = _spawn(sim_args, out / "sim.log", stdout_pipe=True)
    os.set_blocking(sim.stdout.fileno(), False)
    everything = [sim, *controllers]
    try:
        buffer = b""
        while sim.poll() is None:
            chunk = sim.stdout.read() or b""
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                text = line.decode(errors="replace").strip()
                if text.startswith("sim t="):
                    progress(f"  {text.removeprefix('sim ')}")
            for i, c in enumerate(controllers):
                code = c.poll()
                if code is not None:
                    name = f"controller_{i + 1}" + (f".r{restarts[i]}" if restarts[i] else "")
                    logp = out / f"{name}.log"
                    what = f"controller {i + 1} {describe_exit(code)}"
                    last = _last_line(logp)
                    if not opts.restart:
                        raise RunError(f"{what}: {last or 'no message'} (log: {logp})")
                    if i not in due:
                        deaths.append(what)
                        progress(f"  {what}{': ' + last if last and code > 0 else ''}; restarting it in {RESTART_DELAY_S:g} s ({name}.mcap kept)")
                        due[i] = time.monotonic() + RESTART_DELAY_S
                    elif time.monotonic() >= due[i]:
                        del due[i]
                        restarts[i] += 1
                        controllers[i] = start_controller(i, restarts[i])
                        everything[1 + i] = controllers[i]
            time.sleep(0.05)
        if sim.returncode != 0:
            raise RunError(f"the simulator exited with code {sim.returncode}: {_last_line(out / 'sim.log')} (log: {out / 'sim.log'})")
        wall = time.monotonic() - wall0
    except KeyboardInterrupt:
        _stop(everything)
        raise
    except BaseException:
        _stop(everything)
        raise
    _stop(controllers)
    return {"wall_s": wall, "controller_exit_codes": [c.returncode for c in controllers],
            "controller_restarts": restarts, "deaths": deaths}
