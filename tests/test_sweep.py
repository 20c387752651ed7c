"""Studies on Dask: study files checked before anything runs, points expanded and keyed,
a real cluster on loopback (``dask scheduler`` and two ``dask worker`` processes) giving
the table of each point run alone, through a worker killed mid-study and a study killed
and started again; the local cluster of ``bpe-mav sweep`` flying points through MAVLink."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bpe_mav.study import parse_study
from bpe_mav.sweeps import read_table, run_point, sweep

BIN = Path(sys.executable).parent
VOLATILE = ("wall_s", "host", "worker", "wall_s_mean", "wall_s_std", "wall_s_min", "wall_s_max")


def study_file(tmp_path: Path, text: str, name: str = "study") -> Path:
    f = tmp_path / f"{name}.toml"
    f.write_text(text)
    return f


def cli(*args: str, cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bpe_mav.cli", "sweep", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def same(row: dict, alone: dict) -> None:
    """A row of the table equal to the point run alone, field by field (floats exactly)."""
    for k, v in alone.items():
        if k in VOLATILE:
            continue
        got = row[k]
        if isinstance(v, float) and isinstance(got, float):
            assert got == v or (np.isnan(got) and np.isnan(v)), (k, got, v)
        else:
            assert got == v, (k, got, v)


OFFLINE = """
scenario = "paper_2d_square"
runs = "simulate"
seeds = 2
initial_spread_m = 0.3
[set]
duration_s = 15.0
[axes]
"control.kp" = [0.5, 2.0]
"desired.rotation_rate_rad_s" = {start = -0.6, stop = -0.2, num = 2}
"""


@pytest.mark.parametrize("text,message", [
    ("runs = 'simulate'\n", "scenario: give a shipped scenario's name"),
    ("scenario = 'paper_2d_square'\nrun = 'fly'\n", "run: unknown key"),
    ("scenario = 'paper_2d_square'\nruns = 'flown'\n", "runs: must be one of simulate, fly, run"),
    ("scenario = 'nowhere.toml'\n", "scenario: 'nowhere.toml' is neither a shipped scenario nor a file"),
    ("scenario = 'paper_2d_square'\n[axes]\n'control.kpp' = [1.0]\n", "axes.control.kpp: unknown setting"),
    ("scenario = 'paper_2d_square'\n[axes]\n'control.kp' = [1.0, -1.0]\n", "the point control.kp = -1.0, seed 0: control.kp: must be > 0, got -1.0"),
    ("scenario = 'paper_2d_square'\n[axes]\n'link.loss' = [0.1]\n", "axes.link.loss: the offline law has no link to impair"),
    ("scenario = 'paper_2d_square'\n[axes]\nstamp_bearings = [true, false]\n", "axes.stamp_bearings: stamp_bearings is a setting of a flight"),
    ("scenario = 'paper_2d_square'\nruns = 'fly'\n[axes]\nstamp_bearings = [1, 0]\n", "axes.stamp_bearings: true or false, got 1"),
    ("scenario = 'paper_2d_square'\n[axes]\n'control.kp' = {start = 1, stop = 2}\n", "axes.control.kp: a list of values"),
    ("scenario = 'paper_2d_square'\n[axes]\n'control.kp' = {uniform = [2, 1], draws = 3}\n", "axes.control.kp: uniform = [low, high] with low < high"),
    ("scenario = 'paper_2d_square'\n[axes]\n'control.kp' = []\n", "axes.control.kp: an empty list"),
    ("scenario = 'paper_2d_square'\nseeds = 0\n", "seeds: a count (1 or more)"),
    ("scenario = 'paper_2d_square'\n[set]\nagents = 9\n", "set.agents: agents sizes the grid generator's swarm"),
    ("scenario = 'grid'\n", "scenario: \"grid\" needs agents"),
    ("scenario = 'paper_2d_square'\n[set]\n'control.kp' = 1.0\n[axes]\n'control.kp' = [2.0]\n", "axes.control.kp: also fixed by set.control.kp"),
    ("scenario = 'paper_2d_square'\n[axes\n", "not valid TOML"),
])
def test_a_bad_study_is_one_line_naming_the_key_and_nothing_runs(tmp_path, monkeypatch, capsys, text, message):
    from bpe_mav.cli import main

    f = study_file(tmp_path, text)
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", str(f)]) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"bpe-mav sweep: error: {f}: ") and message in lines[0], err
    assert not (tmp_path / "studies").exists()


def test_flags_that_do_not_apply_are_one_line(tmp_path, monkeypatch, capsys):
    from bpe_mav.cli import main

    f = study_file(tmp_path, OFFLINE)
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", str(f), "--keep"]) == 2
    assert capsys.readouterr().err.strip() == (f"bpe-mav sweep: error: --keep: {f} runs the offline law, which records nothing "
                                               "(runs = \"fly\" or \"run\" do)")
    assert main(["sweep", str(f), "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"]) == 2
    assert capsys.readouterr().err.strip() == "bpe-mav sweep: error: --workers: only for the local cluster (an existing cluster has its own workers)"
    assert not (tmp_path / "studies").exists()


def test_points_are_every_combination_times_every_seed_keyed_by_what_decides_them(tmp_path):
    study = parse_study(OFFLINE + "\n'control.max_speed_m_s' = {uniform = [1.0, 3.0], draws = 3}\n", "s.toml")
    points = study.points()
    assert study.size() == len(points) == 2 * 2 * 3 * 2
    rates = [a.values for a in study.axes if a.name == "desired.rotation_rate_rad_s"][0]
    assert rates == (-0.6, -0.2)
    draws = [a.values for a in study.axes if a.name == "control.max_speed_m_s"][0]
    assert len(draws) == 3 and all(1.0 <= d <= 3.0 for d in draws)
    assert draws == [a.values for a in parse_study(OFFLINE + "\n'control.max_speed_m_s' = {uniform = [1.0, 3.0], draws = 3}\n").axes
                     if a.name == "control.max_speed_m_s"][0]  # draw_seed 0 both times
    assert len({p.key for p in points}) == len(points)
    assert [p.key for p in points] == [p.key for p in study.points()]  # stable
    from bpe_mav.scenario import parse_scenario

    p0, p1 = points[0], points[1]
    assert (p0.seed, p1.seed) == (0, 1) and p0.settings == p1.settings
    s0, s1 = parse_scenario(p0.scenario_toml), parse_scenario(p1.scenario_toml)
    base = np.array(parse_scenario(parse_study(OFFLINE).base_toml).initial_positions_m)
    for s, seed in ((s0, 0), (s1, 1)):  # each seed's initial spread, within 0.3 m per axis, and its link seed
        moved = np.array(s.initial_positions_m) - base
        assert 0 < np.abs(moved).max() <= 0.3 and s.link.seed == seed
        assert s.control.kp == 0.5 and s.desired.rotation_rate_rad_s == -0.6 and s.duration_s == 15.0
    grid = parse_study("scenario = 'grid'\nruns = 'fly'\n[axes]\nagents = [3, 6]\n").points()
    assert [parse_scenario(p.scenario_toml).n for p in grid] == [3, 6]
    from bpe_mav.study import load_study, shipped_studies

    assert sorted(shipped_studies()) == ["delay", "rate_vs_mu"]  # by name, as `bpe-mav sweep rate_vs_mu`
    assert (load_study("rate_vs_mu").size(), load_study("delay").size()) == (50, 40)
    geo = parse_study("scenario = 'paper_2d_square'\n[axes]\n'control.kp' = {start = 0.1, stop = 10.0, num = 3, log = true}\n")
    assert np.allclose(geo.axes[0].values, [0.1, 1.0, 10.0])


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """``dask scheduler`` and two ``dask worker`` processes on loopback, with an environment
    that sets no BLAS threads (Dask's nanny must)."""
    from distributed import Client

    where = tmp_path_factory.mktemp("cluster")
    file = where / "scheduler.json"
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(file)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                              start_new_session=True)]

    def worker(name: str) -> subprocess.Popen:
        p = subprocess.Popen([str(BIN / "dask"), "worker", "--scheduler-file", str(file), "--nthreads", "1", "--nworkers", "1",
                              "--no-dashboard", "--name", name, "--host", "127.0.0.1"], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, env=env, start_new_session=True)
        procs.append(p)
        return p

    deadline = time.monotonic() + 60
    while not file.exists():
        assert time.monotonic() < deadline and procs[0].poll() is None, "the scheduler did not start"
        time.sleep(0.05)
    for k in range(2):
        worker(f"w{k}")
    client = Client(scheduler_file=str(file), timeout="30s")
    client.wait_for_workers(2, timeout=60)
    client.worker = worker  # (for the test that adds and kills one)
    yield client
    client.close()
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)


def test_a_study_on_a_cluster_equals_each_point_run_alone(cluster, tmp_path):
    assert set(cluster.run(lambda: os.environ.get("OPENBLAS_NUM_THREADS")).values()) == {"1"}  # one BLAS thread a worker
    f = study_file(tmp_path, OFFLINE, "offline")
    result = sweep(f, client=cluster, out=tmp_path / "out")
    study = parse_study(OFFLINE, str(f))
    points = study.points()
    assert (result.computed, result.reused, result.failed) == (8, 0, 0)
    rows = read_table(result.table)
    assert [r["key"] for r in rows] == [p.key for p in points]
    assert {r["worker"] for r in rows} == set(cluster.scheduler_info()["workers"])  # both workers took points
    for row, p in zip(rows, points):
        alone = run_point(p)
        same(row, alone)
        assert row["status"] == "ok" and row["final_delta_m"] > 0 and row["mu"] > 0 and row["time_to_1e-2_s"] is None
    # the summary: per setting, the seeds' mean and spread
    summary = read_table(tmp_path / "out" / "summary.csv")
    assert len(summary) == 4
    for s in summary:
        mine = [r["final_delta_m"] for r in rows if r["control.kp"] == s["control.kp"]
                and r["desired.rotation_rate_rad_s"] == s["desired.rotation_rate_rad_s"]]
        assert len(mine) == 2 and s["final_delta_m_mean"] == pytest.approx(np.mean(mine), rel=1e-12)
        assert s["final_delta_m_std"] == pytest.approx(np.std(mine, ddof=1), rel=1e-12)
    # a faster rotation, a larger margin mu(T) and a smaller error at 15 s (Theorem 1), at either gain
    for kp in (0.5, 2.0):
        fast, slow = ([r for r in rows if r["control.kp"] == kp and r["desired.rotation_rate_rad_s"] == w and r["seed"] == 0][0]
                      for w in (-0.6, -0.2))
        assert fast["mu"] > slow["mu"] and fast["final_delta_m"] < 0.7 * slow["final_delta_m"]
    assert sorted(p.name for p in (tmp_path / "out" / "plots").iterdir()) == [
        "decay_rate-vs-mu.png", "decay_rate_per_s-vs-control_kp.png", "decay_rate_per_s-vs-desired_rotation_rate_rad_s.png",
        "final_delta_m-vs-control_kp.png", "final_delta_m-vs-desired_rotation_rate_rad_s.png"]


def test_a_worker_killed_mid_study_has_its_point_run_again_elsewhere(cluster, tmp_path):
    victim = cluster.worker("victim")
    cluster.wait_for_workers(3, timeout=60)
    victim_addr = [a for a, w in cluster.scheduler_info()["workers"].items() if w["name"] == "victim"][0]
    text = """
scenario = "paper_2d_square"
runs = "simulate"
seeds = 3
[set]
duration_s = 60.0
[axes]
"control.kp" = [0.5, 1.0, 2.0]
"""
    f = study_file(tmp_path, text, "kill")
    result: dict = {}
    t = threading.Thread(target=lambda: result.update(r=sweep(f, client=cluster, out=tmp_path / "out")))
    t.start()
    deadline = time.monotonic() + 60
    while not (held := cluster.processing().get(victim_addr)):
        assert time.monotonic() < deadline and t.is_alive(), "the victim never took a point"
        time.sleep(0.01)
    os.killpg(victim.pid, signal.SIGKILL)
    victim.wait(10)
    t.join(180)
    assert not t.is_alive()
    done = result["r"]
    assert (done.computed, done.failed) == (9, 0)
    rows = read_table(done.table)
    lost = {k.split("-")[3] for k in held}  # (tasks of one point each: bpe-mav-points-KEY-1)
    assert lost and all(r["worker"] != victim_addr for r in rows if r["key"] in lost)  # its points computed by other workers
    for row, p in zip(rows, parse_study(text, str(f)).points()):
        same(row, run_point(p))


def test_a_study_killed_and_started_again_computes_only_what_was_missing(cluster, tmp_path):
    text = OFFLINE.replace("seeds = 2", "seeds = 4").replace("duration_s = 15.0", "duration_s = 40.0")
    f = study_file(tmp_path, text, "resume")
    address = cluster.scheduler.address
    proc = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "sweep", str(f), "--scheduler", address, "--out", "out"],
                            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    points = tmp_path / "out" / "points"
    deadline = time.monotonic() + 120
    while not (points.exists() and len(list(points.glob("*.json"))) >= 3):
        assert time.monotonic() < deadline and proc.poll() is None, "no points came"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    kept = {p.name: p.stat().st_mtime_ns for p in points.glob("*.json")}
    assert 3 <= len(kept) < 16
    again = cli(str(f), "--scheduler", address, "--out", "out", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert f"16 points ({16 - len(kept)} computed now, {len(kept)} before), 16 ok, 0 failed" in again.stdout
    assert all(p.stat().st_mtime_ns == kept[p.name] for p in points.glob("*.json") if p.name in kept)  # not computed again
    rows = read_table(tmp_path / "out" / "results.csv")
    study = parse_study(text, str(f))
    assert [r["key"] for r in rows] == [p.key for p in study.points()]
    for row, p in list(zip(rows, study.points()))[:: 5]:
        same(row, run_point(p))


def test_an_unreachable_scheduler_is_one_line_within_ten_seconds(tmp_path):
    import socket

    with socket.socket() as s:  # a port that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    f = study_file(tmp_path, OFFLINE)
    t0 = time.monotonic()
    proc = cli(str(f), "--scheduler", f"tcp://127.0.0.1:{port}", cwd=tmp_path, timeout=60)
    assert time.monotonic() - t0 < 10 + 5  # (the interpreter's start-up besides)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"bpe-mav sweep: error: --scheduler tcp://127.0.0.1:{port}: no scheduler answered within 8 s (OSError)"]


def test_sweep_flies_points_through_mavlink_on_a_local_cluster_and_keeps_their_recordings(tmp_path):
    text = """
scenario = "paper_2d_square"
runs = "fly"
[set]
duration_s = 3.0
[axes]
"link.loss" = [0.0, 0.2]
"""
    f = study_file(tmp_path, text, "flown")
    proc = cli(str(f), "--workers", "2", "--keep", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "flown: 2 points (2 computed now, 0 before), 2 ok, 0 failed" in proc.stdout
    assert "2 workers, dashboard http://" in proc.stderr and "points/s" in proc.stderr
    out = tmp_path / "studies" / "flown"
    rows = read_table(out / "results.csv")
    points = parse_study(text, str(f)).points()
    for row, p in zip(rows, points):
        same(row, run_point(p))
        assert row["rejected_setpoints"] == 0 and row["predicted_final_delta_m"] > 0
        assert sorted(x.name for x in (out / "flights" / p.key).glob("*.mcap")) == [
            "controller_1.mcap", "controller_2.mcap", "controller_3.mcap", "controller_4.mcap", "scene.mcap", "sim.mcap"]
    assert rows[0]["final_delta_m"] != rows[1]["final_delta_m"]  # a 20% loss flies otherwise
    assert json.loads((out / "study.json").read_text())["name"] == "flown"
    # another study in the same folder is refused in one line
    other = study_file(tmp_path, OFFLINE, "offline")
    refused = cli(str(other), "--out", str(out), cwd=tmp_path, timeout=60)
    assert refused.returncode == 2 and refused.stderr.strip() == f"bpe-mav sweep: error: {out}: holds the study 'flown', not 'offline': give another --out"


def test_a_point_run_by_bpe_mav_run_flies_as_the_swarm_in_one_process(cluster, tmp_path):
    """runs = "run": a real `bpe-mav run` (a process per vehicle, UDP, lockstep) on a worker,
    equal to the same point flown in one process (the hostings fly the same frames; with a
    lossy link they do not: the draws follow the datagrams' arrival across processes)."""
    import dataclasses

    text = "scenario = 'paper_2d_square'\nruns = 'run'\n[set]\nduration_s = 3.0\n"
    result = sweep(study_file(tmp_path, text, "real"), client=cluster, out=tmp_path / "out")
    (row,) = result.rows
    assert row["status"] == "ok", row["error"]
    flown = run_point(dataclasses.replace(parse_study(text).points()[0], runs="fly"))
    for k in ("final_delta_m", "shape_error_m", "min_distance_m", "predicted_final_delta_m"):
        assert row[k] == pytest.approx(flown[k], abs=1e-9), k
    assert row["rejected_setpoints"] == 0


def test_run_on_a_scheduler_refuses_what_cannot_go_there_in_one_line(tmp_path, monkeypatch, capsys):
    from bpe_mav.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["run", "paper_2d_square", "--scheduler", "tcp://127.0.0.1:1", "--in-process", "--live", "0"]) == 2
    assert capsys.readouterr().err.strip() == ("bpe-mav run: error: --scheduler: not with --in-process, --live "
                                               "(the run's processes go to the cluster's workers)")
    t0 = time.monotonic()
    assert main(["run", "paper_2d_square", "--scheduler", "tcp://127.0.0.1:1", "--duration", "2"]) == 2
    assert time.monotonic() - t0 < 10
    assert capsys.readouterr().err.strip().splitlines()[-1] == ("bpe-mav run: error: --scheduler tcp://127.0.0.1:1: no scheduler "
                                                                "answered within 8 s (OSError)")
    assert not (tmp_path / "runs").exists()  # nothing written
