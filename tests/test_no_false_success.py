"""No failure reported as success: a run whose vehicles flew nothing, a ground-station port
inside the vehicles' ports, recordings of several runs, a log with no swarm in it, SIGTERM,
and two runs choosing ports at once. Each on the real command line."""

import json
import shutil
import signal
import subprocess
import sys
import time

import pytest
from conftest import bpe_mav, free_port_block, run_args

from bpe_mav.record.reader import read_messages

pytestmark = pytest.mark.integration
DATA = __import__("pathlib").Path(__file__).parent / "data"


def test_a_run_in_which_nothing_got_through_fails_and_says_why(tmp_path):
    out = tmp_path / "run"
    proc = bpe_mav("run", "paper_2d_square", "--in-process", "--duration", "3", "--loss", "1", "--out", str(out), check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "the vehicles did not fly the mission: vehicle(s) 1, 2, 3, 4 held a fresh setpoint in at most" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    summary = json.loads((out / "summary.json").read_text())  # what was recorded is kept
    assert all(v["sim_frames_fresh"] < 15 and v["sim_failsafes"] >= 1 for v in summary["vehicles"])


def test_a_ground_station_port_among_the_vehicles_ports_is_refused(tmp_path):
    base = free_port_block()
    proc = bpe_mav("run", "paper_2d_square", "--out", str(tmp_path / "run"), "--base-port", str(base), "--swarm-base-port",
                   str(base + 20), "--gcs-port", str(base + 2), check=False)
    assert proc.returncode == 2 and f"--gcs-port {base + 2}: inside the vehicles' ports {base}-{base + 3}" in proc.stderr
    proc = bpe_mav("sim", "--count", "20", "--base-port", str(base), "--gcs-port", str(base + 12), "--duration", "0.1", check=False)
    assert proc.returncode == 2 and f"--gcs-port {base + 12}: inside the vehicles' ports {base}-{base + 19}" in proc.stderr
    # left to its default (14550), the stream is turned off when the vehicles' ports reach it, and said so
    proc = bpe_mav("sim", "--count", "20", "--base-port", "14540", "--duration", "0.2", "--speedup", "1e9", check=False)
    assert proc.returncode == 0 and "no ground-station stream: its default port 14550 is one of the ports 14540-14559" in proc.stdout


def test_analyze_refuses_the_recordings_of_several_runs(tmp_path):
    for name in ("a", "b"):
        bpe_mav("run", "paper_2d_square", "--in-process", "--duration", "1", "--out", str(tmp_path / name))
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(tmp_path / "a" / "sim.mcap", mixed)
    for i in (1, 2, 3, 4):
        shutil.copy(tmp_path / ("a" if i < 3 else "b") / f"controller_{i}.mcap", mixed)
    proc = bpe_mav("analyze", str(mixed), check=False)
    assert proc.returncode == 2 and "are of different runs (mission starts" in proc.stderr and "give the files of one run" in proc.stderr


def test_convert_with_a_scenario_fails_when_the_log_holds_no_swarm(tmp_path):
    """The shipped ArduCopter log is of one airborne vehicle whose SYSTEM_TIME never gives GPS
    time: no swarm state for the scenario, said in one line; the MCAP of its messages is kept."""
    log = tmp_path / "airborne.tlog"
    log.write_bytes(__import__("gzip").decompress((DATA / "ardupilot-airborne.tlog.gz").read_bytes()))
    proc = bpe_mav("convert", str(log), "-o", str(tmp_path / "a.mcap"), "--config", "paper_2d_square", check=False)
    assert proc.returncode == 2 and "no swarm state for --config paper_2d_square" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and (tmp_path / "a.mcap").stat().st_size > 1000


@pytest.mark.parametrize("pack", ["1", "2"])
def test_sigterm_stops_a_run_says_so_and_keeps_its_recordings(tmp_path, pack):
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "run", "paper_2d_square", "--speedup", "1", "--duration", "60",
                            "--pack", pack, "--out", str(out), *run_args(free_port_block())],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while len(_steps(out / "controller_1.mcap")) < 20:  # flying: a controller's steps on disk
            assert time.monotonic() < deadline and run.poll() is None, "the run never got going"
            time.sleep(0.2)
        run.send_signal(signal.SIGTERM)
        _, stderr = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 143 and f"stopped by SIGTERM: its processes stopped, the recordings so far kept in {out}/" in stderr
    assert "Traceback" not in stderr
    assert list(read_messages(out / "sim.mcap", ["/truth/swarm"])) and list(read_messages(out / "controller_1.mcap", ["/controller/step"]))


def _steps(path):
    try:
        return list(read_messages(path, ["/controller/step"]))
    except Exception:  # not there yet, or its first chunk not yet written
        return []


def test_two_runs_started_at_once_on_the_default_ports_both_fly(tmp_path):
    """Ports are chosen under a lock held until a run's processes hold theirs, so two runs
    started together never pick the same free block (one took the defaults or a block, the
    other the next)."""
    runs = [subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "run", "paper_2d_square", "--duration", "3", "--gcs-port", "0",
                              "--out", str(tmp_path / name)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for name in ("one", "two")]
    results = [r.communicate(timeout=180) for r in runs]
    assert [r.returncode for r in runs] == [0, 0], [e for _, e in results]
    plans = [json.loads((tmp_path / name / "plan.json").read_text()) for name in ("one", "two")]
    blocks = [set(range(p[k], p[k] + 4)) for p in plans for k in ("base_port", "swarm_base_port")]
    assert not (blocks[0] | blocks[1]) & (blocks[2] | blocks[3])
