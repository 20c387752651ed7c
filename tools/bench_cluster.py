"""Benchmark: a real-time swarm spread over hosts by ``run --scheduler``.

    sudo python tools/bench_cluster.py [--counts 50,100,200] [--seconds 20]

Makes three network namespaces on one bridge (tests/test_network.py: Hosts), a Dask
scheduler in this namespace and a worker in each (one named "simulator"), and flies N
vehicles on a ring in real time as ``tools/bench_run.py swarm`` does, with the simulator
on its own host and the controllers packed N/2 to a process on the two others. Prints,
per N, the share of frames in which each vehicle held a setpoint at most 0.1 s old (worst
and mean), the simulator's pace, and the CPU and memory per vehicle. Needs root and
iproute2. All three hosts share this machine's cores: the figure a machine can carry,
times the hosts, needs the hosts on machines of their own.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT / "tests"))

import bench_run  # noqa: E402
from test_network import Hosts  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="50,100,200")
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    from distributed import Client

    hosts = Hosts(f"{os.getpid() % 10000}", os.getpid() % 250)
    procs: list[subprocess.Popen] = []
    try:
        root = hosts.join_root()
        tmp = Path(tempfile.mkdtemp())
        file = tmp / "scheduler.json"
        dask = str(Path(sys.executable).parent / "dask")
        procs.append(subprocess.Popen([dask, "scheduler", "--host", root, "--port", "0", "--no-dashboard", "--scheduler-file", str(file)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        while not file.exists():
            time.sleep(0.05)
        for h, name in (("sim", "simulator"), ("a", "a"), ("b", "b")):
            procs.append(hosts.popen(h, [dask, "worker", "--scheduler-file", str(file), "--host", hosts.addr[h], "--nthreads", "1",
                                         "--name", name, "--no-dashboard"], subprocess.DEVNULL))
        with Client(scheduler_file=str(file), timeout="30s") as client:
            client.wait_for_workers(3, timeout=60)
            for n in (int(c) for c in args.counts.split(",")):
                print(f"over two controller hosts and a simulator host (namespaces on one {os.cpu_count()}-core machine):", end=" ")
                bench_run.swarm(n, args.seconds, 20000, (n + 1) // 2, client=client)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(20)
        hosts.close()


if __name__ == "__main__":
    from figures import figures  # --figures: what it prints also goes to docs/figures/ (tools/figures.py)

    with figures("bench_cluster"):
        main()
