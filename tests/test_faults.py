"""Faults with real processes on loopback: impaired links, stale bearings, the
separation monitor. Every run is `bpe-mav run` in lockstep, so the seeded impairment
makes it repeatable."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import bpe_mav, free_port_block, pid_of, run_args

from bpe_mav.analysis import load_truth, truth_summary
from bpe_mav.config import load_scenario
from bpe_mav.record.reader import is_complete, read_messages, read_metadata

pytestmark = pytest.mark.integration


def _run(cfg, out, *flags):
    """``bpe-mav run --in-process``: the simulator and controllers of the multi-process run
    over in-memory links, the same frames in lockstep (tests/test_hosting.py), on one core."""
    proc = bpe_mav("run", str(cfg), "--out", str(out), "--in-process", *flags)
    return proc, json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize("flags,duration", [
    (("--loss", "0.1"), 40),
    (("--loss", "0.3"), 40),
    (("--latency", "0.05", "--jitter", "0.02", "--duplicate", "0.05", "--reorder", "0.05"), 40),
    # a 0.44 s round trip slows the law itself down (offline: |delta(100 s)| = 0.59 m; 1.76 m at 0.48 s)
    (("--latency", "0.2", "--jitter", "0.02", "--duplicate", "0.05", "--reorder", "0.05"), 100),
], ids=["loss10", "loss30", "latency50ms", "latency200ms"])
def test_impaired_links_still_converge(configs, tmp_path, flags, duration):
    cfg = configs / "paper_2d_square.toml"
    proc, summary = _run(cfg, tmp_path / "run", "--duration", str(duration), *flags)
    delta = np.array(summary["delta_norm"])
    assert delta[0] == pytest.approx(3.742, abs=1e-3)
    # converging: the error keeps falling through the second half, to at most a few times
    # the offline law with the same round-trip delay (which knows no loss)
    half = len(delta) // 2
    assert delta[-1] < 0.75 * delta[half] and delta[-1] < 0.5 * delta[0]
    assert summary["final_delta_norm"] < 3.0 * summary["offline_final_delta_norm"] + 0.05
    for v in summary["vehicles"]:
        assert v["commands_sent"] > 0.5 * duration * 50
    if "--loss" in flags:
        assert summary["offline_delay_s"] == 0.0
    else:
        one_way = float(flags[1]) + float(flags[3]) / 2
        assert summary["offline_delay_s"] == pytest.approx(2 * one_way, abs=0.041)  # whole frames
    assert "Traceback" not in proc.stderr


def test_bearings_stamped_with_their_time_beat_the_naive_law(configs, tmp_path):
    """0.2 s round trip on the paper's 2-D case, 60 s: the naive law (p*_ij now, bearings
    0.2 s old) stands near |p~| = 1 m, its bias; p*_ij at each bearing's time converges
    as the offline law with the same delay does (0.17 m at 60 s, 0.06 m at 100 s)."""
    cfg = configs / "paper_2d_square.toml"
    _, naive = _run(cfg, tmp_path / "naive", "--latency", "0.1", "--naive-bearings", "--duration", "60")
    _, stamped = _run(cfg, tmp_path / "stamped", "--latency", "0.1", "--duration", "60")
    assert naive["offline_delay_s"] == stamped["offline_delay_s"] == pytest.approx(0.2)
    t = np.array(naive["t_s"])
    half = np.searchsorted(t, 30.0)
    naive_p, stamped_p = np.array(naive["p_tilde_norm"]), np.array(stamped["p_tilde_norm"])
    assert 0.8 < naive["final_p_tilde_norm"] < 1.2 and 0.8 < naive_p[half] < 1.2  # it stays: a bias, not a transient
    assert naive["final_p_tilde_norm"] == pytest.approx(naive["offline_final_p_tilde_norm"], rel=0.1)
    assert stamped["final_p_tilde_norm"] < naive["final_p_tilde_norm"] / 4 and stamped["final_p_tilde_norm"] < 0.5 * stamped_p[half]
    assert stamped["final_p_tilde_norm"] == pytest.approx(stamped["offline_final_p_tilde_norm"], rel=0.3)
    # the controllers measured the lag they compensate: 0.2 s (TIMESYNC), not assumed
    steps = [r.data for r in read_messages(tmp_path / "stamped" / "controller_2.mcap", ["/controller/step"])]
    assert steps[-1]["command_lead_s"] == pytest.approx(0.2, abs=0.021)


def _with_safety(configs, tmp_path, hold: bool):
    text = (configs / "paper_2d_square.toml").read_text()
    cfg = tmp_path / "sep.toml"
    cfg.write_text(text + f"\n[safety]\nmin_separation_m = 0.15\nhold = {'true' if hold else 'false'}\n")
    return cfg


def test_separation_monitor_records_every_breach(configs, tmp_path):
    """Agents 1 and 4 (not neighbours) pass 0.084 m apart at t = 6.6 s in the paper's run."""
    cfg = _with_safety(configs, tmp_path, hold=False)
    out = tmp_path / "run"
    _run(cfg, out, "--duration", "12")
    reports = [r.data for v in (1, 4) for r in read_messages(out / f"controller_{v}.mcap", ["/controller/separation"])]
    assert sorted((r["vehicle"], r["other"]) for r in reports) == [(1, 4), (4, 1)]
    assert all(r["distance_m"] < 0.15 and 6.0 < r["t_s"] < 7.0 for r in reports)
    report = json.loads(bpe_mav("analyze", str(out), "--json", str(tmp_path / "a.json")).stdout and (tmp_path / "a.json").read_text())
    breaches = report["separation"]["breaches"]
    assert [b["pair"] for b in breaches] == [[1, 4]]
    assert breaches[0]["min_distance_m"] == pytest.approx(0.084, abs=0.005)
    assert 6.0 < breaches[0]["start_s"] < breaches[0]["end_s"] < 7.5
    assert len(report["separation"]["controller_reports"]) == 2
    # the monitor only watches: the run is the same as without it
    sc = load_scenario(cfg)
    truth = load_truth(out / "sim.mcap", sc)
    assert truth_summary(truth, sc).min_distance_m == pytest.approx(0.084, abs=0.005)


def test_separation_monitor_holds_the_vehicles_when_asked(configs, tmp_path):
    cfg = _with_safety(configs, tmp_path, hold=True)
    out = tmp_path / "run"
    _run(cfg, out, "--duration", "12")
    sc = load_scenario(cfg)
    truth = load_truth(out / "sim.mcap", sc)
    t, p = truth.t_s, truth.positions_m
    breach = min(r.data["t_s"] for v in (1, 4) for r in read_messages(out / f"controller_{v}.mcap", ["/controller/separation"]))
    after = (t > breach + 0.1)
    for v in (0, 3):  # agents 1 and 4 stop where they were
        assert np.ptp(p[after, v], axis=0).max() < 1e-3
    for v in (1, 2):  # the others fly on
        assert np.ptp(p[after, v], axis=0).max() > 0.1
    assert truth_summary(truth, sc).min_distance_m > 0.1


# ---------------------------------------------------------------- dead processes


def _wait_for(path: Path, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists() or path.stat().st_size < 1000:
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.1)


def _wait_for_frames(path: Path, sc, timeout_s: float = 20.0) -> int:
    """Truth frames in the recording once its first chunk is on disk (the file's header,
    schemas and metadata are written at open, before the first frame)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if path.exists():
            frames = load_truth(path, sc).frames
            if frames:
                return frames
        assert time.monotonic() < deadline, f"{path} holds no frame after {timeout_s:.0f} s"
        time.sleep(0.1)


def _run_killing_a_controller(cfg, out: Path, base: int, flags: list[str], after_s: float, *links: str) -> str:
    """``run CONFIG --speedup 1 --restart FLAGS`` with the controller process on ``links``
    killed by SIGKILL ``after_s`` wall seconds after the simulator's recording appears;
    the run's stdout, once it has exited 0."""
    launcher = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "run", str(cfg), "--speedup", "1", *flags,
                                 "--restart", "--out", str(out), *run_args(base)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(out / "sim.mcap")
        time.sleep(after_s)
        os.kill(pid_of("controller", *links), signal.SIGKILL)
        stdout, stderr = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert launcher.returncode == 0, stderr
    return stdout


def test_a_killed_controller_is_reported_restarted_and_rejoins(configs, tmp_path):
    """Real time, PX4 flavour: SIGKILL controller 2 at about t = 8 s; its vehicle goes to
    Hold when the setpoints stop (1 s), its neighbours leave it out once its position is
    stale, `run --restart` starts it again and the formation converges again."""
    cfg = configs / "paper_2d_square.toml"
    sc = load_scenario(cfg)
    out = tmp_path / "run"
    base = free_port_block()
    stdout = _run_killing_a_controller(cfg, out, base, ["--duration", "30"], 8.0, f"udpin:127.0.0.1:{base + 1}")
    assert "controller 2 was killed by SIGKILL; restarting it in 2 s" in stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controller_restarts"] == [0, 1, 0, 0] and summary["deaths"] == ["controller 2 was killed by SIGKILL"]

    # the killed controller's recording reads back (no summary section) up to its last second
    assert not is_complete(out / "controller_2.mcap")
    before = [r.data for r in read_messages(out / "controller_2.mcap", ["/controller/step"])]
    after = [r.data for r in read_messages(out / "controller_2.r1.mcap", ["/controller/step"])]
    t_kill, t_back = before[-1]["t_s"], after[0]["t_s"]
    answered = np.sort([r.data["fields"]["time_boot_ms"] / 1000 for r in read_messages(out / "sim.mcap", ["/mavlink/in/SET_POSITION_TARGET_LOCAL_NED"])
                        if r.data["sysid"] == 2])
    gap = int(np.argmax(np.diff(answered)))  # the simulator's boot time is mission time here
    last_answer, first_new = answered[gap], answered[gap + 1]
    # killed about 8 s after the simulator's recording appeared (a loaded machine starts the
    # mission a little later), and recorded up to its last second: the recorder flushes at
    # the first write 1 s of wall time after the last flush (a run beside the other xdist
    # worker lost exactly 1.00 s of mission time: 0.1 s is left for the write that flushes)
    assert 6.0 < last_answer < 9.5 and t_kill <= last_answer < t_kill + 1.1
    assert first_new > last_answer + 2.0 and t_back >= first_new

    # the vehicle held still from 1 s after its last setpoint until the restart
    truth = load_truth(out / "sim.mcap", sc)
    held = (truth.t_s > last_answer + 1.1) & (truth.t_s < first_new)
    assert held.sum() > 20 and np.ptp(truth.positions_m[held, 1], axis=0).max() < 0.01
    events = [r.data["text"] for r in read_messages(out / "sim.mcap", ["/sim/events"]) if r.data["vehicle"] == 2]
    assert any("setpoints lost: Hold" in e for e in events)

    # its neighbours (1 and 3) flew on without it once its position was stale
    for v in (1, 3):
        steps = [r.data for r in read_messages(out / f"controller_{v}.mcap", ["/controller/step"])]
        left_out = [s["t_s"] for s in steps if 2 in s["stale"]]
        # stale 0.5 s after its last relay, which went out with its last answer; timed from that
        # answer (the simulator's record) rather than from the last step its recording kept,
        # which may lose up to a second to SIGKILL (a run under load measured 1.12 s from it)
        assert left_out and last_answer + 0.4 < min(left_out) < last_answer + 1.0 and max(left_out) < t_back + 1.0
    # and the formation converges again. Bearings cannot see a translation, so the law keeps
    # the centroid of p~ where the outage left it: the shape error is measured about it.
    keep = truth.t_s >= -1e-9
    t, p_tilde = truth.t_s[keep], truth.positions_m[keep] - sc.motion().positions(truth.t_s[keep])
    shape = np.linalg.norm(p_tilde - p_tilde.mean(axis=1, keepdims=True), axis=(1, 2))
    k = np.searchsorted(t, t_back + 2.0)
    assert shape[-1] < 0.6 * shape[k]
    assert np.all(np.diff(shape[k::50]) < 0)  # falling, second by second


def test_a_killed_packed_host_restarts_every_vehicle_it_flew(configs, tmp_path):
    """Real time, `run --pack 2 --restart`: SIGKILL the process flying vehicles 1 and 2 at
    about t = 5 s; the death is reported for both, one new process takes both up again
    with a recording each, and the simulator applies their setpoints again."""
    cfg = configs / "paper_2d_square.toml"
    out = tmp_path / "run"
    base = free_port_block()
    stdout = _run_killing_a_controller(cfg, out, base, ["--duration", "16", "--pack", "2"], 5.0,
                                       f"udpin:127.0.0.1:{base}", f"udpin:127.0.0.1:{base + 1}")
    assert "controller of vehicles 1-2 was killed by SIGKILL; restarting it in 2 s" in stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controller_restarts"] == [1, 1, 0, 0] and summary["controller_processes"] == 2
    answered = {v: np.sort([r.data["fields"]["time_boot_ms"] / 1000 for r in read_messages(out / "sim.mcap", ["/mavlink/in/SET_POSITION_TARGET_LOCAL_NED"])
                            if r.data["sysid"] == v]) for v in (1, 2, 3)}
    for v in (1, 2):
        assert not is_complete(out / f"controller_{v}.mcap")  # cut short by the kill, read up to it
        after = [r.data["t_s"] for r in read_messages(out / f"controller_{v}.r1.mcap", ["/controller/step"])]
        gap = int(np.argmax(np.diff(answered[v])))
        assert answered[v][gap + 1] - answered[v][gap] > 2.0  # the outage: the 2 s restart delay and more
        assert 3.0 < answered[v][gap] < 9.0 and after and after[-1] > 15.0  # back, and flying to the end
        assert len(answered[v][answered[v] > answered[v][gap + 1]]) > 50 * (15.0 - answered[v][gap + 1]) * 0.8
    assert np.max(np.diff(answered[3])) < 0.5  # the other process flew on throughout


def test_controllers_ride_out_a_simulator_killed_and_restarted(configs, tmp_path):
    """Real time: the simulator dies (SIGKILL) 5 s in and a new one starts 4 s later. The
    controllers report the lost link, keep running and recording, and fly the new
    vehicles; the killed simulator's recording reads back up to its last second."""
    cfg = configs / "paper_2d_square.toml"
    sc = load_scenario(cfg)
    base = free_port_block()
    py = [sys.executable, "-m", "bpe_mav.cli"]
    mission_start = int(time.time() * 1e6) + 1_000_000
    ctls = [subprocess.Popen(py + ["controller", str(cfg), "--vehicle", str(i + 1), "--link", f"udpin:127.0.0.1:{base + i}",
                                   "--mission-start-us", str(mission_start), "--swarm-base-port", str(base + 20),
                                   "--record", str(tmp_path / f"controller_{i + 1}.mcap")],
                             stdout=subprocess.DEVNULL, stderr=open(tmp_path / f"controller_{i + 1}.log", "w")) for i in range(4)]

    def sim(name: str, duration_s: float) -> subprocess.Popen:
        epoch = int(time.time() * 1e6)
        return subprocess.Popen(py + ["sim", str(cfg), "--speedup", "1", "--duration", str(duration_s), "--base-port", str(base),
                                      "--gcs-port", "0", "--epoch-us", str(epoch), "--mission-start-us", str(mission_start),
                                      "--record", str(tmp_path / name)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        first = sim("sim1.mcap", 60)
        frames_before = _wait_for_frames(tmp_path / "sim1.mcap", sc)  # its first chunk: frames are flowing
        started = time.monotonic()
        time.sleep(4.0)
        first.send_signal(signal.SIGKILL)
        alive_s = time.monotonic() - started
        first.wait(10)
        time.sleep(4.0)  # the link is lost after 3 s without HEARTBEAT
        assert all(c.poll() is None for c in ctls), "a controller died with the simulator"
        second = sim("sim2.mcap", 12)
        assert second.wait(60) == 0
        assert all(c.poll() is None for c in ctls)
    finally:
        for c in ctls:
            c.send_signal(signal.SIGTERM)
        codes = [c.wait(20) for c in ctls]
    assert codes == [0, 0, 0, 0]

    first_truth = load_truth(tmp_path / "sim1.mcap", sc)
    # at most the last flush interval (1 s) of the 4 s it lived on is lost
    assert not is_complete(tmp_path / "sim1.mcap") and first_truth.frames - frames_before > 50 * (alive_s - 1.0)
    for i in range(1, 5):
        log = (tmp_path / f"controller_{i}.log").read_text()
        assert "link lost: no HEARTBEAT for 3 s" in log and "link back" in log and "Traceback" not in log
        assert is_complete(tmp_path / f"controller_{i}.mcap")
        steps = np.array([r.data["t_s"] for r in read_messages(tmp_path / f"controller_{i}.mcap", ["/controller/step"])])
        gap = int(np.argmax(np.diff(steps)))
        assert steps[gap + 1] - steps[gap] > 4.0  # commanding stopped with the simulator...
        assert steps.size - gap > 8 * 50  # ...and went on with the new one
    # the new vehicles (spawned at the initial positions) converge under the same controllers
    truth = load_truth(tmp_path / "sim2.mcap", sc)
    keep = truth.t_s > truth.t_s[0] + 1.0
    p_tilde = truth.positions_m[keep] - sc.motion().positions(truth.t_s[keep])
    shape = np.linalg.norm(p_tilde - p_tilde.mean(axis=1, keepdims=True), axis=(1, 2))
    assert shape[-1] < 0.6 * shape[0]


def test_a_stranger_on_the_controllers_ports_is_dropped_and_the_swarm_flies_on(configs, tmp_path):
    """Real time: a second simulator, its clock decades off, streams as the same systems to
    the controllers' ports for 3 s mid-mission (another swarm started on the default
    ports). Each controller drops it and counts it (it speaks while our vehicles do); no
    clock disagreement is learnt from it, and the formation converges as without it."""
    cfg = configs / "paper_2d_square.toml"
    sc = load_scenario(cfg)
    out = tmp_path / "run"
    base = free_port_block()
    run = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "run", str(cfg), "--speedup", "1", "--duration", "20",
                            "--out", str(out), *run_args(base)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_frames(out / "sim.mcap", sc)
        time.sleep(4.0)
        stranger = subprocess.run([sys.executable, "-m", "bpe_mav.cli", "sim", str(cfg), "--speedup", "1", "--duration", "3",
                                   "--base-port", str(base), "--gcs-port", "0", "--epoch-us", str(631152000 * 1_000_000)],
                                  capture_output=True, text=True, timeout=60)  # its clock at 1990
        assert stranger.returncode == 0, stranger.stderr
        stdout, stderr = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 0, stderr
    for i in range(1, 5):
        stats = read_metadata(out / f"controller_{i}.mcap")["stats"]
        assert int(stats["strangers"]) > 50, stats  # 3 s of a 50 Hz stream, all dropped
        log = (out / f"controller_{i}.log").read_text()
        assert "a second source on the link, dropped" in log and "clock disagreement" not in log
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_delta_norm"] < 0.4 * summary["delta_norm"][0]  # converging: 3.74 m at t = 0
