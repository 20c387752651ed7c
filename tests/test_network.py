"""A real network: the simulator and the controllers on separate test hosts.

The test makes three network namespaces (one for the simulator, two for the controllers,
vehicles 1-2 and 3-4), joined by veth links to a bridge in a fourth, and shapes every
host's outgoing traffic with the kernel's own traffic control. This kernel has no netem,
so the impairment is tbf, the token-bucket shaper: a rate below the swarm's traffic
makes its queue delay packets and its overflow drop them, as a congested radio link does.
Needs root (CI runs as root) and iproute2.
"""

import os
from pathlib import Path
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from bpe_mav.analysis import load_truth, truth_summary
from bpe_mav.config import load_scenario
from bpe_mav.vehicle.simulate import simulate_sampled
from bpe_mav.record.reader import read_messages, read_metadata

pytestmark = pytest.mark.integration


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


class Hosts:
    """Namespaces sim, a, b on subnet 10.88.<k>.0/24 behind a bridge namespace."""

    def __init__(self, tag: str, k: int) -> None:
        self.names = {h: f"bpe{tag}{h}" for h in ("sw", "sim", "a", "b")}
        self.addr = {"sim": f"10.88.{k}.1", "a": f"10.88.{k}.2", "b": f"10.88.{k}.3"}
        for ns in self.names.values():
            _ip("netns", "add", ns)
        sw = self.names["sw"]
        _ip("-n", sw, "link", "add", "br0", "type", "bridge")
        _ip("-n", sw, "link", "set", "br0", "up")
        for h, addr in self.addr.items():
            ns = self.names[h]
            _ip("link", "add", f"v{tag}{h}", "type", "veth", "peer", "name", f"p{tag}{h}")
            _ip("link", "set", f"v{tag}{h}", "netns", ns)
            _ip("link", "set", f"p{tag}{h}", "netns", sw)
            _ip("-n", sw, "link", "set", f"p{tag}{h}", "master", "br0")
            _ip("-n", sw, "link", "set", f"p{tag}{h}", "up")
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", f"v{tag}{h}")
            _ip("-n", ns, "link", "set", f"v{tag}{h}", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        self.tag, self.k = tag, k

    def join_root(self) -> str:
        """This (the root) namespace on the bridge too, at 10.88.<k>.254: its address."""
        tag, sw = self.tag, self.names["sw"]
        _ip("link", "add", f"r{tag}", "type", "veth", "peer", "name", f"q{tag}")
        _ip("link", "set", f"q{tag}", "netns", sw)
        _ip("-n", sw, "link", "set", f"q{tag}", "master", "br0")
        _ip("-n", sw, "link", "set", f"q{tag}", "up")
        _ip("addr", "add", f"10.88.{self.k}.254/24", "dev", f"r{tag}")
        _ip("link", "set", f"r{tag}", "up")
        return f"10.88.{self.k}.254"

    def shape(self, host: str, rate: str, latency_ms: int) -> None:
        ns = self.names[host]
        subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", f"v{self.tag}{host}", "root", "tbf",
                        "rate", rate, "burst", "1600", "latency", f"{latency_ms}ms"], check=True, capture_output=True)

    def popen(self, host: str, args: list[str], log) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", self.names[host], *args], stdout=subprocess.DEVNULL, stderr=log)

    def close(self) -> None:
        for ns in self.names.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


@pytest.fixture
def hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("tc") is None:
        pytest.fail("this test makes network namespaces: it needs root and iproute2 (ip, tc)")
    h = Hosts(f"{os.getpid() % 10000}", os.getpid() % 250)
    try:
        yield h
    finally:
        h.close()


def _fly(hosts: Hosts, cfg, out, duration_s: float, *, lockstep: bool) -> tuple[np.ndarray, dict]:
    py = [sys.executable, "-m", "bpe_mav.cli"]
    a, b = hosts.addr["a"], hosts.addr["b"]
    where = ["a", "a", "b", "b"]
    swarm_hosts = ",".join(hosts.addr[h] for h in where)
    out.mkdir()
    mission_start = int(time.time() * 1e6) + 3_000_000
    ctls = [hosts.popen(where[i], py + ["controller", str(cfg), "--vehicle", str(i + 1), "--link", f"udpin:0.0.0.0:{14540 + i}",
                                        "--mission-start-us", str(mission_start), "--swarm-hosts", swarm_hosts,
                                        "--record", str(out / f"controller_{i + 1}.mcap"), *(["--lockstep"] if lockstep else [])],
                         open(out / f"controller_{i + 1}.log", "w"))
            for i in range(4)]
    try:
        time.sleep(0.5)
        clock = ["--lockstep"] if lockstep else ["--speedup", "1"]
        sim = hosts.popen("sim", py + ["sim", str(cfg), *clock, "--duration", str(duration_s + 3), "--controller-host",
                                       ",".join([a, a, b, b]), "--gcs-port", "0", "--epoch-us", str(mission_start - 3_000_000),
                                       "--mission-start-us", str(mission_start), "--record", str(out / "sim.mcap")],
                          open(out / "sim.log", "w"))
        assert sim.wait(duration_s + 60) == 0, (out / "sim.log").read_text()
    finally:
        for c in ctls:
            c.terminate()
        codes = [c.wait(20) for c in ctls]
    assert codes == [0, 0, 0, 0], [(out / f"controller_{i + 1}.log").read_text()[-500:] for i in range(4)]
    sc = load_scenario(cfg)
    summary = truth_summary(load_truth(out / "sim.mcap", sc), sc)
    stats = {i: read_metadata(out / f"controller_{i + 1}.mcap")["stats"] for i in range(4)}
    sim_stats = [r.data for r in read_messages(out / "sim.mcap", ["/sim/stats"])][-1]
    return summary.delta_norm, {"controllers": stats, "vehicles": sim_stats["vehicles"], "timing": sim_stats["timing"]}


def _predicted(cfg) -> np.ndarray:
    sc = load_scenario(cfg)
    off = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=sc.control.kp, rate_hz=50.0, duration_s=20.0)
    return truth_summary_of(off)


def test_swarm_on_separate_hosts_flies_in_lockstep_as_on_one(configs, tmp_path, hosts):
    """The swarm on three hosts flies as on one: in lockstep, the offline law at every second (as on loopback)."""
    cfg = configs / "paper_2d_square.toml"
    clean, _ = _fly(hosts, cfg, tmp_path / "clean", 20.0, lockstep=True)
    every_second = np.arange(0, 1001, 50)
    assert np.abs(clean[every_second] - _predicted(cfg)[every_second]).max() < 2e-3


@pytest.mark.alone  # real time through a shaper: the frames kept fresh depend on the CPU it gets
def test_swarm_flies_across_separate_hosts_through_a_shaped_network(configs, tmp_path, hosts):
    """Every host's egress through a token bucket just under the traffic it offers: packets
    delayed and dropped, as on a congested radio link; the formation still converges."""
    cfg = configs / "paper_2d_square.toml"
    predicted = _predicted(cfg)
    for h in ("sim", "a", "b"):
        hosts.shape(h, "160kbit", 60)
    shaped, st = _fly(hosts, cfg, tmp_path / "shaped", 20.0, lockstep=False)
    sent = sum(int(c["commands_sent"]) for c in st["controllers"].values())
    applied = sum(v["setpoints_applied"] for v in st["vehicles"])
    print(f"shaped network: {sent - applied} of {sent} setpoints lost; |delta(20 s)| {shaped[-1]:.3f} m (law {predicted[-1]:.3f})")
    assert applied < sent  # the shaper did drop packets
    fresh = [v["frames_fresh"] / max(v["frames_offboard"], 1) for v in st["vehicles"]]
    why = f"fresh setpoints per frame {fresh}, sim tick lateness {st['timing']}"
    assert shaped[-1] < 0.3 * shaped[0] and shaped[-1] < 2.0 * predicted[-1] + 0.05, why
    assert applied > 0.5 * 4 * 20 * 50


def truth_summary_of(run) -> np.ndarray:
    from bpe_mav.formation.metrics import delta_series, norms

    return norms(delta_series(run.positions_m, run.desired_m))


def test_run_on_a_dask_cluster_spreads_the_swarm_over_the_workers_hosts(configs, tmp_path, hosts):
    """run --scheduler: a Dask scheduler here, a worker in each of three namespaces (one
    named "simulator"); the simulator goes to that one, the two controller processes (--pack
    2) to the others, MAVLink between them over the bridge, and the run flies as on one
    machine (the offline law within 2e-3 at every second)."""
    from distributed import Client

    root = hosts.join_root()
    file = tmp_path / "scheduler.json"
    dask = str(Path(sys.executable).parent / "dask")
    procs = [subprocess.Popen([dask, "scheduler", "--host", root, "--port", "0", "--no-dashboard", "--scheduler-file", str(file)],
                              stdout=subprocess.DEVNULL, stderr=open(tmp_path / "scheduler.log", "w"))]
    try:
        deadline = time.monotonic() + 60
        while not file.exists():
            assert time.monotonic() < deadline and procs[0].poll() is None, (tmp_path / "scheduler.log").read_text()
            time.sleep(0.05)
        for h, name in (("a", "a"), ("sim", "simulator"), ("b", "b")):
            procs.append(hosts.popen(h, [dask, "worker", "--scheduler-file", str(file), "--host", hosts.addr[h], "--nthreads", "1",
                                         "--name", name, "--no-dashboard"], open(tmp_path / f"worker_{name}.log", "w")))
        with Client(scheduler_file=str(file), timeout="30s") as client:
            client.wait_for_workers(3, timeout=60)
            address = client.scheduler.address
        out = tmp_path / "run"
        cfg = configs / "paper_2d_square.toml"
        run = subprocess.run([sys.executable, "-m", "bpe_mav.cli", "run", str(cfg), "--duration", "20", "--pack", "2",
                              "--scheduler", address, "--out", str(out)], capture_output=True, text=True, timeout=240)
        assert run.returncode == 0, run.stdout + run.stderr
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
    import json

    placed = json.loads((out / "summary.json").read_text())["placement"]
    a, b, s = hosts.addr["a"], hosts.addr["b"], hosts.addr["sim"]
    assert placed["simulator"] == s and placed["controllers"] == [a, b] and placed["vehicles"] == [a, a, b, b]
    assert sorted(p.name for p in out.glob("*.mcap")) == ["controller_1.mcap", "controller_2.mcap", "controller_3.mcap",
                                                          "controller_4.mcap", "scene.mcap", "sim.mcap"]
    sc = load_scenario(cfg)
    flown = truth_summary(load_truth(out / "sim.mcap", sc), sc).delta_norm
    every_second = np.arange(0, 1001, 50)
    assert np.abs(flown[every_second] - _predicted(cfg)[every_second]).max() < 2e-3
