"""A run's processes placed on the workers of a Dask cluster (``run --scheduler``).

The simulator goes to the worker named "simulator" (``dask worker --name simulator``), or
else the first by address, the controller hosts (``--pack K``
vehicles a process) to the others in contiguous blocks (to the same worker when there is
only one). Each is a long-running task pinned to its worker (``workers=``, no other
allowed; ``secede``: it holds no thread slot) that starts the same ``bpe-mav sim`` or
``bpe-mav controller`` process as a local run, from the run's plan, in a temporary folder
of that machine; their MAVLink goes over UDP between the machines: vehicle i's link to
controller i's host on base_port + i, the controllers' relays to each other's hosts on
swarm_base_port + j. A controller task tells the client when its process listens (a Dask
``Event``); the simulator starts once every one does; when it ends the client sets the
stop event and every task sends back its recordings and log, which the client writes
into the run's folder. A process that dies, or a worker lost, ends the run in one line.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

from bpe_mav.errors import BpeMavError

READY_TIMEOUT_S = 120.0
CONNECT_TIMEOUT_S = 8.0  # an unreachable scheduler is reported within this


def connect(address: str) -> Any:
    """A client of the Dask scheduler at ``address`` (tcp://HOST:PORT); ConfigError in one
    line when none answers within CONNECT_TIMEOUT_S."""
    from distributed import Client

    from bpe_mav.errors import ConfigError

    try:
        return Client(address, timeout=f"{CONNECT_TIMEOUT_S}s")
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"--scheduler {address}: no scheduler answered within {CONNECT_TIMEOUT_S:g} s ({exc.__class__.__name__})") from None
    except (Exception, MemoryError) as exc:  # something answered that does not speak Dask's protocol
        raise ConfigError(f"--scheduler {address}: what answered there is not a Dask scheduler ({exc.__class__.__name__})") from None


def _task(run_id: str, name: str, plan_text: str, argv: list[str], files: list[str], ready: str | None) -> dict[str, Any]:
    """On a worker: ``bpe-mav ARGV`` (``{dir}`` its temporary folder, which holds plan.json)
    until it ends, or, for a controller host (``ready``: its event's name), until the run's
    stop event; then its exit code, the host, and the bytes of ``files`` and of its log."""
    from distributed import Event, secede

    from bpe_mav.controller.host import READY_TEXT

    secede()  # long-running: the worker's thread slot is free for the run's other tasks
    with tempfile.TemporaryDirectory(prefix="bpe-mav-host-") as tmp:
        (Path(tmp) / "plan.json").write_text(plan_text)
        log_path = Path(tmp) / f"{name}.log"
        with open(log_path, "wb") as log:
            proc = subprocess.Popen([sys.executable, "-P", "-m", "bpe_mav.cli", *[a.replace("{dir}", tmp) for a in argv]], cwd=tmp,
                                    stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            if ready is None:
                proc.wait()
            else:
                stop, said = Event(f"{run_id}-stop"), False
                while proc.poll() is None:
                    if not said and READY_TEXT.encode() in log_path.read_bytes():
                        Event(ready).set()
                        said = True
                    if stop.wait(0.1 if said else 0.02):
                        break
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)  # (the controller stops as at the end of a local run)
                    try:
                        proc.wait(20)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        out = {f: (Path(tmp) / f).read_bytes() for f in files if (Path(tmp) / f).exists()}
        out[log_path.name] = log_path.read_bytes()
        return {"code": proc.returncode, "host": socket.gethostname(), "files": out}


SIMULATOR_WORKER = "simulator"  # the name of the worker that hosts the simulator, if one has it


def placement(client: Any, n: int, pack: int) -> tuple[str, list[list[int]], list[str], dict[str, str]]:
    """(the simulator's worker: the one named SIMULATOR_WORKER, else the first by address;
    the vehicles of each controller process; each process's worker, the others in
    contiguous blocks; each worker's host address)."""
    workers = dict(sorted(client.scheduler_info()["workers"].items()))
    if not workers:
        raise BpeMavError("--scheduler: the cluster has no workers")
    hosts = {addr: info["host"] for addr, info in workers.items()}
    addrs = list(workers)
    sim = next((a for a, info in workers.items() if str(info.get("name")) == SIMULATOR_WORKER), addrs[0])
    others = [a for a in addrs if a != sim] or [sim]
    packs = [list(range(a, min(n, a + pack))) for a in range(0, n, pack)]
    where = [others[p * len(others) // len(packs)] for p in range(len(packs))]
    return sim, packs, where, hosts


def launch_on_cluster(n: int, plan: Any, out: Path, client: Any, *, epoch_unix_us: int, progress=print) -> dict:
    """The run on the cluster's workers (module docstring): its facts, as ``launcher.launch``
    gives them, with where each process ran. RunError when a process or a worker fails."""
    from distributed import Event

    from bpe_mav.launcher import PLAN_FILE, RunError

    run_id = f"bpe-mav-run-{uuid.uuid4().hex[:12]}"
    plan_text = (out / PLAN_FILE).read_text()
    mission_start = epoch_unix_us + int(round(plan.bringup_s * 1e6))
    sim_worker, packs, where, hosts = placement(client, n, plan.pack)
    vehicle_host = [""] * n
    for vs, w in zip(packs, where):
        for i in vs:
            vehicle_host[i] = hosts[w]
    swarm_hosts = ",".join(vehicle_host)
    progress(f"on the cluster: the simulator on {hosts[sim_worker]}, {len(packs)} controller process(es) on "
             f"{', '.join(sorted({hosts[w] for w in where}))}")
    ctl_futures = []
    for p, (vs, w) in enumerate(zip(packs, where)):
        argv = ["controller", "--plan", "{dir}/plan.json", "--mission-start-us", str(mission_start), "--swarm-hosts", swarm_hosts]
        for i in vs:
            argv += ["--vehicle", str(i + 1), "--link", f"udpin:0.0.0.0:{plan.base_port + i}", "--record", f"{{dir}}/controller_{i + 1}.mcap"]
        files = [f"controller_{i + 1}.mcap" for i in vs]
        ctl_futures.append(client.submit(_task, run_id, f"controller_{vs[0] + 1}", plan_text, argv, files, f"{run_id}-ready-{p}",
                                         workers=[w], allow_other_workers=False, pure=False, key=f"{run_id}-controllers-{p}"))
    sim_future = None
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        for p, fut in enumerate(ctl_futures):
            ready = Event(f"{run_id}-ready-{p}", client=client)
            while not ready.wait(0.2):
                if fut.done():
                    _failed(fut, packs[p], out)
                if time.monotonic() > deadline:
                    raise RunError(f"--scheduler: the controller of {_vehicles(packs[p])} not listening after "
                                   f"{READY_TIMEOUT_S:g} s on {hosts[where[p]]}")
        wall0 = time.monotonic()
        sim_argv = ["sim", "--plan", "{dir}/plan.json", "--epoch-us", str(epoch_unix_us), "--mission-start-us", str(mission_start),
                    "--record", "{dir}/sim.mcap", "--controller-host", swarm_hosts]
        sim_future = client.submit(_task, run_id, "sim", plan_text, sim_argv, ["sim.mcap"], None, workers=[sim_worker],
                                   allow_other_workers=False, pure=False, key=f"{run_id}-sim")
        while not sim_future.done():
            for p, fut in enumerate(ctl_futures):
                if fut.done():
                    _failed(fut, packs[p], out)
            time.sleep(0.05)
        sim = _result(sim_future, "the simulator")
        wall = time.monotonic() - wall0
        _write(out, sim["files"])
        if sim["code"] != 0:
            raise RunError(f"the simulator exited with code {sim['code']} on {hosts[sim_worker]}: "
                           f"{_last(sim['files'].get('sim.log', b''))} (log: {out / 'sim.log'})")
    finally:
        Event(f"{run_id}-stop", client=client).set()
        if sim_future is not None and not sim_future.done():
            sim_future.cancel()
    codes = []
    for p, fut in enumerate(ctl_futures):
        r = _result(fut, f"the controller of {_vehicles(packs[p])}")
        _write(out, r["files"])
        codes.append(r["code"])
    return {"wall_s": wall, "controller_exit_codes": codes, "controller_restarts": [0] * n, "deaths": [],
            "controller_processes": len(packs),
            "placement": {"simulator": hosts[sim_worker], "simulator_worker": sim_worker, "controllers": [hosts[w] for w in where],
                          "controller_workers": where, "vehicles": vehicle_host}}


def _result(fut: Any, what: str) -> dict:
    from bpe_mav.launcher import RunError

    try:
        return fut.result()
    except Exception as exc:  # the worker lost, the task cancelled: one line
        raise RunError(f"--scheduler: {what} did not come back ({type(exc).__name__}: {exc})") from None


def _vehicles(vs: list[int]) -> str:
    return f"vehicle {vs[0] + 1}" if len(vs) == 1 else f"vehicles {vs[0] + 1}-{vs[-1] + 1}"


def _failed(fut: Any, vehicles: list[int], out: Path) -> None:
    """A controller task that ended before the run did: RunError with its log's last line."""
    from bpe_mav.launcher import RunError

    r = _result(fut, f"the controller of {_vehicles(vehicles)}")
    _write(out, r["files"])
    log = next((k for k in r["files"] if k.endswith(".log")), "")
    raise RunError(f"the controller of {_vehicles(vehicles)} exited with code {r['code']} on {r['host']}: "
                   f"{_last(r['files'].get(log, b''))} (log: {out / log})")


def _last(log: bytes) -> str:
    lines = [x for x in log.decode(errors="replace").splitlines() if x.strip()]
    return lines[-1].strip() if lines else "no message"


def _write(out: Path, files: dict[str, bytes]) -> None:
    for name, data in files.items():
        (out / name).write_bytes(data)
