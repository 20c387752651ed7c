"""``bpe-mav run``: the simulator and one controller process per vehicle, end to end.

Starts the controllers (they wait for their vehicle's HEARTBEAT), then the simulator;
relays the simulator's progress; when the simulator ends, stops every controller
(SIGTERM, then SIGKILL after a grace period). A controller that dies early is
reported (exit code or signal); with ``restart`` it is started again after
RESTART_DELAY_S, recording to a new file (controller_I.rK.mcap), and otherwise the run stops. The simulator dying, or
Ctrl-C, stops everything; children also die with the launcher (PR_SET_PDEATHSIG), so no
process is orphaned. Leaves in the output directory every process's MCAP file and log,
``summary.json`` and the plots.

With real firmware (``launch_sitl``) the simulator's place is taken by one SITL
instance per vehicle and a recorder of their telemetry; the run ends when every
vehicle's own clock has reached the end of the mission.
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bpe_mav.controller.host import READY_TEXT
from bpe_mav.errors import BpeMavError, ConfigError
from bpe_mav.plan import RunPlan

log = logging.getLogger("bpe_mav.run")

PLAN_FILE = "plan.json"  # in the run directory: every process of the run starts from it (bpe_mav/plan.py)
RESTART_DELAY_S = 2.0  # wall seconds between a controller's death and its restart (no restart storm)


class RunError(BpeMavError, RuntimeError):
    """A process of the run failed."""


# what a run writes into its directory: nothing else there is touched
RUN_PATTERNS = ("controller_*.mcap", "controller_*.log", "sim.mcap", "sim.log", "swarm.log", "truth.mcap", "summary.json", "formation.png",
                "errors.png", "analysis", "csv", "signing.key", "sitl_*", "vehicles.tlog", "plan.json",
                "scene.mcap")


PLOTS = ("formation.png", "errors.png", "excitation.png", "observer.png", "link.png", "response.png")  # what analyze --plots writes


def earlier_run(out: Path) -> list[Path]:
    """The files in ``out`` that a run writes (empty when there are none), whoever wrote them."""
    if not out.is_dir():
        return []
    return sorted({p for pattern in RUN_PATTERNS for p in out.glob(pattern)})


def holds_a_run(out: Path) -> bool:
    """Whether ``out`` holds a run of this project, told by its files: a recording whose
    header names bpe-mav, or a plan.json of this format."""
    from bpe_mav.plan import PLAN_FORMAT
    from bpe_mav.record.writer import written_here

    if any(written_here(p) for p in out.glob("*.mcap")):
        return True
    try:
        return json.loads((out / PLAN_FILE).read_text()).get("format") == PLAN_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def _analysis_file(p: Path) -> bool:
    """A file that ``analyze`` wrote into a run's analysis/ or csv/: a plot of its own name,
    or a CSV of one of its channels (named RECORDING__topic.csv, first column log_time_ns)."""
    if p.suffix == ".png":
        return p.name in PLOTS
    if p.suffix == ".csv" and "__" in p.name:
        try:
            with open(p, "rb") as f:
                return f.read(12) == b"log_time_ns,"
        except OSError:
            return False
    return False


def _remove_run(files: list[Path]) -> None:
    """An earlier run's files, and of its analysis/ and csv/ only what analyze wrote (the
    folders themselves when nothing else is left in them)."""
    import shutil

    for p in files:
        if p.is_dir() and p.name in ("analysis", "csv"):
            for f in p.iterdir():
                if f.is_file() and _analysis_file(f):
                    f.unlink()
            if not any(p.iterdir()):
                p.rmdir()
        elif p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()


def prepare_out(out: Path, *, explicit: bool, overwrite: bool) -> Path:
    """The directory this run writes to, with no earlier run's files in it, so that nothing
    stale is read or left as this run's (a controller_2.r1.mcap from an earlier --restart
    run was counted in the next one's summary). The default directory (runs/NAME) moves on
    to NAME-2, NAME-3, ...; a directory given with --out is refused, or with ``overwrite``
    cleared of the earlier run's files (only those, and only when its recordings say
    bpe-mav wrote them: files of those names that it did not write are never replaced).
    A BpeMavError names what is wrong."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: not a directory")
    if earlier_run(out):
        found = earlier_run(out)
        if not explicit:
            k = 2
            while earlier_run(out.with_name(f"{out.name}-{k}")):
                k += 1
            out = out.with_name(f"{out.name}-{k}")
        elif not holds_a_run(out):
            raise ConfigError(f"--out {out}: holds {', '.join(p.name for p in found[:3])}{', ...' if len(found) > 3 else ''}, "
                              "which a run would write but bpe-mav did not: give another directory")
        elif not overwrite:
            raise ConfigError(f"--out {out}: holds an earlier run ({', '.join(p.name for p in found[:3])}"
                              f"{', ...' if len(found) > 3 else ''}); give a new directory, or --overwrite to replace it")
        else:
            _remove_run(found)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".bpe-mav-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write there: {exc.strerror or exc}") from None
    return out


def _die_with_parent() -> None:  # runs in the child before exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


# Our own children: isolated from the user's working directory (-P: no script or current
# directory first on sys.path, so a folder named sim/ or bpe_mav/ where the user stands is
# not imported in place of ours), and given the directory this package was imported from.
_PACKAGE_ROOT = str(Path(__file__).resolve().parent.parent)
PYTHON = [sys.executable, "-P", "-m", "bpe_mav.cli"]


# One BLAS thread per child unless the user says otherwise: with tens of processes on a few
# cores, OpenBLAS's thread pools spin against each other (a 200 x 200 eigvalsh at a
# controller's start took 40 ms instead of 2, and 100 packed vehicles missed PX4's 1 s
# setpoint timeout at the start: 12% of frames on time for 8 of them, 96-98% with one thread).
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _python_env() -> dict[str, str]:
    path = os.environ.get("PYTHONPATH")
    return {"PYTHONPATH": _PACKAGE_ROOT + (os.pathsep + path if path else ""),
            **{k: os.environ.get(k, "1") for k in BLAS_THREAD_VARS}}


def _spawn(args: list[str], log_path: Path, *, stdout_pipe: bool = False, cwd: Path | None = None,
           env: dict[str, str] | None = None) -> subprocess.Popen:
    logf = open(log_path, "wb")
    return subprocess.Popen(
        args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE if stdout_pipe else logf, stderr=logf,
        preexec_fn=_die_with_parent, env=dict(os.environ, PYTHONUNBUFFERED="1", **(_python_env() if args[:2] == PYTHON[:2] else {}), **(env or {})),
        cwd=cwd,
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


class _Controllers:
    """The controller processes, each flying ``plan.pack`` vehicles (one by default):
    started, watched (a death is reported, or, with ``restart``, answered by a new process
    whose vehicles record to controller_I.rK.mcap), stopped."""

    def __init__(self, n: int, plan: RunPlan, out: Path, *, mission_start_us: int, key_args: list[str],
                 links: list[str], progress) -> None:
        self.plan, self.out, self.links, self.progress = plan, out, links, progress
        self.py = PYTHON
        self.mission_start_us, self.key_args = mission_start_us, key_args
        self.packs = [list(range(a, min(n, a + plan.pack))) for a in range(0, n, plan.pack)]  # vehicles of each process
        self.restarts = [0] * n
        self.deaths: list[str] = []
        self._due: dict[int, float] = {}  # process index -> when to restart it
        self.procs = [self._start(p) for p in range(len(self.packs))]

    def _name(self, i: int) -> str:
        return f"controller_{i + 1}" + (f".r{self.restarts[i]}" if self.restarts[i] else "")

    def _what(self, p: int) -> str:
        vs = self.packs[p]
        return f"controller {vs[0] + 1}" if len(vs) == 1 else f"controller of vehicles {vs[0] + 1}-{vs[-1] + 1}"

    def _log(self, p: int) -> Path:
        return self.out / f"{self._name(self.packs[p][0])}.log"

    def _start(self, p: int) -> subprocess.Popen:
        args = self.py + ["controller", "--plan", str(self.out / PLAN_FILE), "--mission-start-us", str(self.mission_start_us),
                          *self.key_args]
        for i in self.packs[p]:
            args += ["--vehicle", str(i + 1), "--link", self.links[i], "--record", str(self.out / f"{self._name(i)}.mcap")]
        return _spawn(args, self._log(p))

    def await_ready(self) -> None:
        _await_ready(self.procs, [self._log(p) for p in range(len(self.procs))])

    def check(self) -> None:
        """Report or restart the controllers that died; RunError when a death ends the run."""
        for p, c in enumerate(self.procs):
            code = c.poll()
            if code is None:
                continue
            logp = self._log(p)
            what = f"{self._what(p)} {describe_exit(code)}"
            last = _last_line(logp)
            if not self.plan.restart:
                raise RunError(f"{what}: {last or 'no message'} (log: {logp})")
            if p not in self._due:
                self.deaths.append(what)
                kept = ", ".join(f"{self._name(i)}.mcap" for i in self.packs[p])
                self.progress(f"  {what}{': ' + last if last and code > 0 else ''}; restarting it in {RESTART_DELAY_S:g} s ({kept} kept)")
                self._due[p] = time.monotonic() + RESTART_DELAY_S
            elif time.monotonic() >= self._due[p]:
                del self._due[p]
                for i in self.packs[p]:
                    self.restarts[i] += 1
                self.procs[p] = self._start(p)

    def stop(self) -> None:
        _stop(self.procs)

    def facts(self) -> dict:
        return {"controller_exit_codes": [c.returncode for c in self.procs],
                "controller_restarts": self.restarts, "deaths": self.deaths, "controller_processes": len(self.procs)}


def _signing(plan: RunPlan, out: Path) -> list[str]:
    if not plan.sign:
        return []
    key = out / "signing.key"
    key.write_text(os.urandom(32).hex() + "\n")
    key.chmod(0o600)
    return ["--key-file", str(key)]


def busy_port(base: int, n: int) -> int | None:
    """The first of the UDP ports base..base+n-1 that another process holds, or None."""
    for port in range(base, base + n):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("0.0.0.0", port))
            except OSError:
                return port
    return None


def free_block(n: int, taken: list[tuple[int, int]]) -> int:
    """A base port of n free UDP ports from 20000 up that overlaps none of ``taken``
    ((first, last) ranges). BpeMavError when there is none."""
    step = 100 * (1 + (n - 1) // 100)
    for base in range(20000, 65536 - n, step):
        if all(base + n - 1 < a or base > b for a, b in taken) and busy_port(base, n) is None:
            return base
    raise BpeMavError(f"no block of {n} free UDP ports between 20000 and 65535")


def port_lock():
    """Take the machine's lock on choosing run ports (a file in the temporary directory;
    waits while another run holds it); returns its release, which a run calls once its
    processes hold their ports (or when it ends)."""
    import fcntl
    import tempfile

    fh = open(Path(tempfile.gettempdir()) / "bpe-mav-ports.lock", "a")
    fcntl.flock(fh, fcntl.LOCK_EX)

    def release() -> None:
        if not fh.closed:
            fcntl.flock(fh, fcntl.LOCK_UN)
            fh.close()

    return release


FLOWN_SHARE = 0.1  # a vehicle with a fresh setpoint in fewer of a run's frames than this did not fly it


def not_flown(data: dict, frames: int) -> str | None:
    """Why a run's vehicles did not fly its mission, from its report (summary.json's data)
    and its ``frames``, or None. A vehicle of the simulator that held a fresh setpoint of its
    controller (at most 0.1 s old) in under a tenth of the frames did not: nothing got
    through its link (--loss 1, a latency of hours), or its controller never commanded."""
    idle = [v for v in data.get("vehicles", []) if "sim_frames_fresh" in v and v["sim_frames_fresh"] < FLOWN_SHARE * frames]
    if not idle:
        return None
    worst = max(v["sim_frames_fresh"] for v in idle)
    rejected = sum(int(v.get("sim_setpoints_rejected", 0)) for v in idle)
    why = (f"they rejected {rejected} setpoints (non-finite, or over the autopilot's limits)" if rejected else
           "nothing their controllers sent got through")
    return (f"the vehicles did not fly the mission: vehicle(s) {', '.join(str(v['vehicle']) for v in idle)} held a fresh setpoint "
            f"in at most {worst} of {frames} frames ({sum(int(v.get('sim_failsafes', 0)) for v in idle)} failsafe(s)); "
            f"{why} (see summary.json and the logs)")


def run_ports(flag: str, given: int | None, default: int, n: int, taken: list[tuple[int, int]], *, say=print) -> int:
    """The base of n UDP ports for a run: the one given, which must be free (ConfigError
    naming ``flag`` otherwise); else the default, or a free block when another swarm holds
    it (``say`` is told which, in one line). Appends the block to ``taken``."""
    base = default if given is None else given
    busy = busy_port(base, n)
    if busy is not None and given is not None:
        raise ConfigError(f"{flag} {given}: UDP port {busy} is in use (another swarm or autopilot?): give another {flag}, "
                          "or leave it out to use free ports")
    if busy is not None:
        base = free_block(n, taken)
        say(f"UDP port {busy} is in use (another swarm?): {flag} {base} instead of {default}")
    taken.append((base, base + n - 1))
    return base


def launch(n: int, plan: RunPlan, out: Path, *, epoch_unix_us: int, progress=print, ports_held=None) -> dict:
    """Run the swarm on the built-in simulator, a process each (the plan in ``out``); returns
    process facts (exit codes, wall time). Raises RunError on failure."""
    mission_start = epoch_unix_us + int(round(plan.bringup_s * 1e6))
    key_args = _signing(plan, out)
    controllers = _Controllers(n, plan, out, mission_start_us=mission_start, key_args=key_args, progress=progress,
                               links=[f"udpin:127.0.0.1:{plan.base_port + i}" for i in range(n)])
    sim_args = [*PYTHON, "sim", "--plan", str(out / PLAN_FILE), "--epoch-us", str(epoch_unix_us), "--mission-start-us", str(mission_start),
                "--record", str(out / "sim.mcap"), *key_args]
    sim = None
    try:
        controllers.await_ready()
        if ports_held is not None:
            ports_held()  # every controller has bound its ports
        wall0 = time.monotonic()
        sim = _spawn(sim_args, out / "sim.log", stdout_pipe=True)
        os.set_blocking(sim.stdout.fileno(), False)
        buffer = b""

        def relay() -> None:
            nonlocal buffer
            buffer += sim.stdout.read() or b""
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                text = line.decode(errors="replace").strip()
                if text.startswith("sim t="):
                    progress(f"  {text.removeprefix('sim ')}")

        while sim.poll() is None:
            relay()
            controllers.check()
            time.sleep(0.05)
        relay()  # what it wrote just before it ended (the last progress line)
        if sim.returncode != 0:
            raise RunError(f"the simulator exited with code {sim.returncode}: {_last_line(out / 'sim.log')} (log: {out / 'sim.log'})")
        wall = time.monotonic() - wall0
    except BaseException:
        _stop([p for p in (sim, *controllers.procs) if p is not None])
        raise
    controllers.stop()
    return {"wall_s": wall, **controllers.facts()}


def launch_sitl(n: int, plan: RunPlan, out: Path, firmware, homes: list[tuple[float, float, float]], *,
                start_unix_s: int, progress=print, ports_held=None) -> dict:
    """Run the swarm on real firmware: one SITL instance per vehicle (``bpe_mav.sitl``), a
    recorder of every vehicle's telemetry (``vehicles.tlog``) and the controllers, until
    every vehicle's clock has reached the end of the mission. Raises RunError on failure."""
    from bpe_mav.sitl import TelemetryRecorder

    firmware.check_count(n)
    mission_start = int(round((start_unix_s + plan.bringup_s) * 1e6))
    instances: list[subprocess.Popen] = []
    recorder = None
    controllers = None
    try:
        # The controllers first, then every instance in one quick loop: an ArduPilot instance
        # starts its clock when its first link connects, and the controllers, already
        # trying, connect at once. (Started after the instances, the controllers' own
        # start-up left the vehicles' GPS clocks 0.09-0.17 s apart, and each vehicle
        # flew the formation that far out of phase: |delta| stayed at 0.1 m.)
        controllers = _Controllers(n, plan, out, mission_start_us=mission_start, key_args=_signing(plan, out), progress=progress,
                                   links=[firmware.controller_link(i) for i in range(n)])
        controllers.await_ready()
        if ports_held is not None:
            ports_held()  # the controllers hold the firmware's offboard ports (PX4) or its swarm ports
        for i in range(n):
            work = out / f"sitl_{i + 1}"
            work.mkdir(exist_ok=True)
            argv, env = firmware.command(i, home=homes[i], start_unix_s=start_unix_s, speedup=plan.speedup)
            instances.append(_spawn(argv, out / f"sitl_{i + 1}.log", cwd=work, env=env))
        recorder = TelemetryRecorder(firmware.telemetry_links(n), n, out / "vehicles.tlog", mission_start)
        recorder.start()
        wall0 = time.monotonic()
        # the vehicles keep their own time (autopilot time runs at about the speed-up);
        # a generous wall-clock bound stops a run whose clocks never get there
        bound = (plan.bringup_s + plan.duration_s) / plan.speedup * 1.5 + 60.0
        next_report, heard_deadline = 0.0, wall0 + 60.0
        while not recorder.reached(plan.duration_s):
            for i, p in enumerate(instances):
                if p.poll() is not None:
                    raise RunError(f"firmware instance {i + 1} {describe_exit(p.returncode)}: {_last_line(out / f'sitl_{i + 1}.log') or 'no message'} (log: {out / f'sitl_{i + 1}.log'})")
            controllers.check()
            if recorder.error:
                raise RunError(recorder.error)
            now = time.monotonic()
            if now > heard_deadline and len(recorder.heard) < n:
                silent = sorted(set(range(1, n + 1)) - recorder.heard)
                raise RunError(f"no telemetry from vehicle(s) {', '.join(map(str, silent))} after 60 s (logs: {out}/sitl_*.log)")
            if now - wall0 > bound:
                raise RunError(f"the vehicles' clocks did not reach mission time {plan.duration_s:g} s within {bound:.0f} s of wall time "
                               f"(newest: {', '.join(f'{k}: {t:.1f} s' for k, t in sorted(recorder.mission_t_s.items())) or 'no position'})")
            times = recorder.mission_t_s
            if len(times) == n and min(times.values()) >= next_report:
                progress(f"  t={min(times.values()):.1f} s (the vehicles' mission time), {now - wall0:.0f} s wall")
                next_report += 10.0
            time.sleep(0.05)
        wall = time.monotonic() - wall0
    except BaseException:
        _stop([*(controllers.procs if controllers else []), *instances])
        if recorder is not None:
            recorder.stop()
        raise
    controllers.stop()  # the controllers hold their vehicles' positions as they leave
    _stop(instances)
    recorder.stop()
    return {"wall_s": wall, "mission_start_unix_us": mission_start, "telemetry_frames": recorder.writer.frames, **controllers.facts()}


def homes(scenario) -> list[tuple[float, float, float]]:
    """Each vehicle's home on real firmware: the ground point below its initial position."""
    from bpe_mav.mavlink.frames import GeodeticOrigin, enu_to_geodetic

    site = scenario.site
    p0 = scenario.to_enu(scenario.initial_positions())
    p0[:, 2] = 0.0
    lat, lon, alt = enu_to_geodetic(p0, GeodeticOrigin(site.origin_lat_deg, site.origin_lon_deg, site.origin_alt_m))
    return [(float(lat[i]), float(lon[i]), float(alt[i])) for i in range(scenario.n)]


def fly_in_process(plan: RunPlan, scenario, out: Path, *, progress=print) -> dict:
    """The plan's swarm in this process (bpe_mav/swarm.py), logs to swarm.log; the facts a
    launch gives, with the frames and each controller's commands. SIGINT and SIGTERM stop
    it as they stop a run (in the main thread; the handlers are put back after)."""
    import threading
    from dataclasses import replace

    from bpe_mav.swarm import Swarm

    opts = plan.swarm_options()
    if progress is None:
        opts = replace(opts, progress_every_s=None)
    swarm = Swarm(scenario, plan.duration_s, opts, out=out)
    if progress is not None:
        swarm.sim.progress = lambda line: progress(f"  {line.removeprefix('sim ')}")  # as a launch relays it
    handler = logging.FileHandler(out / "swarm.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    loggers = [logging.getLogger(name) for name in ("bpe_mav.sim", "bpe_mav.controller")]
    for lg in loggers:
        lg.addHandler(handler)
        lg.propagate = False
    main = threading.current_thread() is threading.main_thread()
    before = [(sig, signal.signal(sig, swarm.request_stop)) for sig in (signal.SIGTERM, signal.SIGINT)] if main else []
    try:
        frames = swarm.run()
    finally:
        for sig, old in before:
            signal.signal(sig, old)
        for lg in loggers:
            lg.removeHandler(handler)
            lg.propagate = True
        handler.close()
    n = scenario.n
    return {"wall_s": swarm.wall_s, "controller_exit_codes": [0] * n, "controller_restarts": [0] * n, "deaths": [],
            "controller_processes": 0, "frames": frames}


LIVE_START_S = 20.0  # the live view's process listens within this, or the run does not start


def start_live(where: list[Path], address: str, n: int, *, flag: str = "--live", progress=print) -> subprocess.Popen:
    """The live view (bpe_mav/live.py) of ``n`` vehicles in a process of its own, following
    ``where``, once it listens; ConfigError with its one line when it cannot (port in use, an address not
    this machine's). It ends when ``stop_live`` closes its standard input."""
    import select

    proc = subprocess.Popen([*PYTHON, "live", f"--listen={address}", f"--flag={flag}", f"--vehicles={n}", "--until-stdin-closes",
                             *map(str, where)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_die_with_parent, env=dict(os.environ, **_python_env()))
    ready, _, _ = select.select([proc.stdout], [], [], LIVE_START_S)
    line = proc.stdout.readline() if ready else ""
    if not line.startswith("live: "):
        _stop([proc])
        said = [x for x in (proc.stderr.read() or "").splitlines() if x.strip()]
        raise ConfigError(said[-1].removeprefix("bpe-mav live: error: ") if said
                          else f"{flag} {address}: the live view did not start within {LIVE_START_S:g} s")
    address = line.split(" ", 1)[1].strip()
    progress(f"live view: {address} (Foxglove: Open connection, Foxglove WebSocket; the layout: bpe-mav layout)")
    return proc


def stop_live(proc: subprocess.Popen | None) -> None:
    """End the live view after its last look at the recordings."""
    if proc is None:
        return
    try:
        proc.stdin.close()
        proc.wait(timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        _stop([proc])


@dataclass(frozen=True, slots=True)
class Flown:
    """A run flown and reported: the ground truth, the formation's errors, the offline
    prediction for the same plant, the report (summary.json's ``data``), the frames."""

    truth: Any
    summary: Any
    predicted: Any
    delay_s: float
    data: dict
    frames: int
    commands_sent: tuple[int, ...]


def _fly(plan: RunPlan, scenario, out: Path, progress, held, client) -> tuple[dict, Path, Any]:
    """The flight itself, in the plan's hosting (on the workers of ``client``'s cluster when
    given): its facts, its ground truth and the firmware flown (None: the simulator)."""
    from bpe_mav.analysis import convert_tlog

    firmware = None
    if client is not None:
        from bpe_mav.cluster import launch_on_cluster

        held()  # (the ports are the workers' machines')
        facts = launch_on_cluster(scenario.n, plan, out, client, epoch_unix_us=int(time.time()) * 1_000_000,
                                  progress=progress or (lambda _: None))
        truth_path = out / "sim.mcap"
    elif plan.hosting == "in-process":
        held()  # in memory: no ports
        facts = fly_in_process(plan, scenario, out, progress=progress)
        truth_path = out / "sim.mcap"
    elif plan.sitl is None:
        try:
            facts = launch(scenario.n, plan, out, epoch_unix_us=int(time.time()) * 1_000_000, progress=progress or (lambda _: None),
                           ports_held=held)
        finally:
            held()
        truth_path = out / "sim.mcap"
    else:
        from bpe_mav.sitl import Firmware

        firmware = Firmware.locate(plan.sitl.autopilot, Path(plan.sitl.binary), Path(plan.sitl.data) if plan.sitl.data else None)
        try:
            facts = launch_sitl(scenario.n, plan, out, firmware, homes(scenario), start_unix_s=int(time.time()) + 1,
                                progress=progress or (lambda _: None), ports_held=held)
        finally:
            held()
        truth_path = out / "truth.mcap"
        counts = convert_tlog(out / "vehicles.tlog", truth_path, scenario, facts["mission_start_unix_us"])
        if progress is not None:
            progress(f"recorded {counts['messages']} telemetry messages of the vehicles -> vehicles.tlog, truth.mcap")
    return facts, truth_path, firmware


def fly_plan(plan: RunPlan, out: Path, *, progress=print, ports_held=None, client=None) -> Flown:
    """Fly ``plan`` into the directory ``out`` (written there first as plan.json): in this
    process, a process each on the built-in simulator, or on real firmware; then read
    the run back from its recordings (bpe_mav/report.py). ``ports_held`` is called once the
    run's processes hold their ports (at the latest when it ends). RunError when a process
    of it failed, ConfigError when the recordings say it was cut short. ``client``: a Dask
    client whose cluster's workers host the processes (bpe_mav/cluster.py)."""
    from bpe_mav.replay import write_scene
    from bpe_mav.report import report_run

    scenario = plan.scenario()
    out.mkdir(parents=True, exist_ok=True)
    plan.write(out / PLAN_FILE)
    held = ports_held or (lambda: None)
    live = start_live([out], plan.live, scenario.n, progress=progress or print) if plan.live else None
    try:
        facts, truth_path, firmware = _fly(plan, scenario, out, progress, held, client)
    finally:
        stop_live(live)
    write_scene([out])  # the same scene as the live view's, in every run (scene.mcap)
    extra = {"flavour": plan.flavour, "start": plan.start, "wall_s": facts["wall_s"],
             "controller_restarts": facts["controller_restarts"], "deaths": facts["deaths"],
             "controller_processes": facts.get("controller_processes")}
    if "placement" in facts:
        extra["placement"] = facts["placement"]
    if firmware is not None:
        extra["sitl"] = {"autopilot": plan.flavour, "binary": str(firmware.binary), "data": str(firmware.data),
                         "mission_start_unix_us": facts["mission_start_unix_us"], "telemetry_frames": facts["telemetry_frames"]}
    where = " in process" if plan.hosting == "in-process" else (f" sitl {plan.flavour}" if firmware else "")
    rep = report_run(scenario, out, truth_path, duration_s=plan.duration_s, flown=plan.flight(scenario), link=plan.impairment,
                     stamp_bearings=plan.stamp_bearings, mode=f"mavlink {plan.mode}{where}", extra=extra,
                     source="the simulator" if firmware is None else "the vehicles' telemetry",
                     log_hint=("swarm.log" if plan.hosting == "in-process" else "sim.log") if firmware is None else "sitl_*.log")
    commands = tuple(int(v.get("commands_sent", 0)) for v in rep.data.get("vehicles", []))
    return Flown(rep.truth, rep.summary, rep.predicted, rep.delay_s, rep.data, facts.get("frames", rep.truth.frames), commands)
