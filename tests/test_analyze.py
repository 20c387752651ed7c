"""Recording and analysis: Foxglove channels, crash-safe files, `bpe-mav analyze` against
the offline law, persistence of excitation from the recording, the observer of Theorem 1."""

import gzip
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import bpe_mav, free_port_block

from bpe_mav.analysis import load_truth
from bpe_mav.config import load_scenario
from bpe_mav.formation.metrics import delta_series, norms
from bpe_mav.vehicle.simulate import simulate_sampled
from bpe_mav.record.reader import is_complete, read_messages

pytestmark = pytest.mark.integration


ON_RUN_DIR = pytest.mark.xdist_group("run_dir")  # the tests of one recorded run, on one worker: the run is flown once


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, configs):
    out = tmp_path_factory.mktemp("run") / "paper2d"
    # in-process: the recordings of a process per vehicle, frame for frame (tests/test_hosting.py), on one core
    bpe_mav("run", str(configs / "paper_2d_square.toml"), "--duration", "30", "--out", str(out), "--in-process")
    return out


@ON_RUN_DIR
def test_recordings_describe_themselves(run_dir):
    metrics = [m.data for m in read_messages(run_dir / "sim.mcap", ["/truth/metrics"])]
    summary_js = json.loads((run_dir / "summary.json").read_text())
    assert len(metrics) == 1501 and metrics[-1]["delta_norm"] == pytest.approx(summary_js["final_delta_norm"], rel=1e-6)
    topics = {m.topic for m in read_messages(run_dir / "sim.mcap", ["/mavlink/in", "/mavlink/out"])}
    assert {"/mavlink/in/SET_POSITION_TARGET_LOCAL_NED", "/mavlink/out/GLOBAL_POSITION_INT"} <= topics
    assert {t.split("/")[2] for t in topics} == {"in", "out"}
    step_in = next(read_messages(run_dir / "controller_2.mcap", ["/mavlink/in/GLOBAL_POSITION_INT"])).data
    assert step_in["sysid"] == 2 and step_in["compid"] == 1 and "time_boot_ms" in step_in["fields"]
    for f in run_dir.glob("*.mcap"):
        assert is_complete(f)


@ON_RUN_DIR
def test_analyze_reports_the_run_as_the_offline_law_predicts(run_dir, configs, tmp_path):
    js, plots, csv = tmp_path / "a.json", tmp_path / "plots", tmp_path / "csv"
    proc = bpe_mav("analyze", str(run_dir), "--json", str(js), "--plots", str(plots), "--csv", str(csv))
    assert "excitation of the measured bearings" in proc.stdout
    rep = json.loads(js.read_text())
    sc = load_scenario(configs / "paper_2d_square.toml")
    off = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=1.0, rate_hz=50.0, duration_s=30.0)
    assert rep["final_delta_norm"] == pytest.approx(norms(delta_series(off.positions_m, off.desired_m))[-1], abs=2e-3)
    assert rep["notes"] == []
    for v in rep["vehicles"]:
        assert v["command_rate_hz"] == pytest.approx(50.0, rel=0.01) and v["bearing_age_max_s"] == 0.0  # lockstep: fresh
    des, meas = rep["excitation_desired"], rep["excitation_measured"]
    assert des["bpe"] and meas["bpe"] and des["mu_min"] == pytest.approx(4.173, abs=1e-3)
    assert 3.0 < meas["mu_min"] < des["mu_min"] + 0.05  # the measured bearings excite like the desired ones once converging
    obs = rep["observer"]
    assert obs["final_error_m"] < 0.2 * obs["initial_error_m"]  # Theorem 1 from bearings and commands alone
    assert all((plots / f).stat().st_size > 10_000 for f in ("formation.png", "errors.png", "excitation.png", "observer.png", "link.png"))
    step_csv = next(csv.glob("controller_1__controller__step.csv")).read_text().splitlines()
    assert step_csv[0].startswith("log_time_ns,t_s,") and len(step_csv) > 1500


def test_analyze_names_the_edges_that_are_not_exciting(configs, tmp_path):
    out = tmp_path / "static"
    bpe_mav("run", str(configs / "static_square_tree.toml"), "--duration", "20", "--out", str(out), "--in-process")
    js = tmp_path / "a.json"
    bpe_mav("analyze", str(out), "--json", str(js))
    rep = json.loads(js.read_text())
    assert not rep["excitation_desired"]["bpe"] and rep["excitation_desired"]["not_exciting"] == ["1-2", "2-3", "3-4"]


@ON_RUN_DIR
def test_analyze_says_what_is_missing(run_dir, tmp_path):
    part = tmp_path / "partial"
    part.mkdir()
    for name in ("sim.mcap", "controller_1.mcap", "controller_2.mcap"):
        shutil.copy(run_dir / name, part / name)
    js = tmp_path / "a.json"
    bpe_mav("analyze", str(part), "--json", str(js))
    rep = json.loads(js.read_text())
    assert any("no controller recording for vehicles [3, 4]" in n for n in rep["notes"])
    assert rep["excitation_measured"]["edges_never_measured"] == ["3-4"]  # only vehicles 3 and 4 measure it
    assert "observer" not in rep  # Theorem 1 needs every bearing
    proc = bpe_mav("analyze", str(tmp_path / "nothing_here"), check=False)
    assert proc.returncode == 2 and "no such file or directory" in proc.stderr


def test_a_simulator_killed_with_sigkill_leaves_a_readable_recording(configs, tmp_path):
    rec = tmp_path / "sim.mcap"
    base = free_port_block()
    sim = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "sim", str(configs / "paper_2d_square.toml"), "--speedup", "1",
                            "--base-port", str(base), "--gcs-port", "0", "--record", str(rec)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.5)  # start-up
    while not rec.exists() or rec.stat().st_size < 1000:
        time.sleep(0.1)
    t_started = time.monotonic()
    time.sleep(3.0)
    alive_s = time.monotonic() - t_started
    sim.send_signal(signal.SIGKILL)
    sim.wait(10)
    assert not is_complete(rec)
    sc = load_scenario(configs / "paper_2d_square.toml")
    truth = load_truth(rec, sc)
    assert truth.frames > 50 * (alive_s - 1.0)  # everything older than a second was on disk
    assert np.all(np.diff(truth.t_s) > 0)


def test_a_pymavlink_telemetry_log_is_converted_and_analysed(configs, tmp_path):
    """pymavlink records the ground-station stream of a real-time run; `convert` turns the
    tlog into MCAP with the swarm's positions, and `analyze` finds the run's |delta|."""
    import os

    from bpe_mav.record.reader import read_metadata

    base = free_port_block()
    gcs = base + 35
    tlog = tmp_path / "gcs.tlog"
    env = dict(os.environ, MAVLINK20="1")  # pymavlink's own switch, for its recorder only
    logger = subprocess.Popen([sys.executable, str(configs.parent / "tests" / "clients" / "pymavlink_tlog.py"), str(gcs), str(tlog), "14"],
                              env=env, stdout=subprocess.PIPE, text=True)
    time.sleep(0.5)
    out = tmp_path / "run"
    bpe_mav("run", str(configs / "paper_2d_square.toml"), "--speedup", "1", "--duration", "10", "--out", str(out),
            "--base-port", str(base), "--swarm-base-port", str(base + 20), "--gcs-port", str(gcs))
    logger.wait(30)
    assert int(logger.stdout.read().strip()) > 500
    # real time: every controller flew the whole run on fresh bearings, at most a frame old in
    # most steps whatever else the machine does (how a step waits 5 ms for a neighbour's
    # position of its own instant is held by the core's test, on a clock the test sets:
    # tests/test_controller_core.py)
    for v in range(1, 5):
        ages = [max(b["age_s"] for b in r.data["bearings"]) for r in read_messages(out / f"controller_{v}.mcap", ["/controller/step"])
                if r.data["bearings"]]
        assert len(ages) > 400 and np.median(ages) <= 0.02 + 1e-6
    dump = subprocess.run([sys.executable, str(Path(sys.executable).parent / "mavlogdump.py"), "--types", "GLOBAL_POSITION_INT", str(tlog)],
                          capture_output=True, text=True, timeout=60)
    assert dump.stdout.count("GLOBAL_POSITION_INT {") > 300  # pymavlink's own reader agrees it is a telemetry log
    start_us = int(read_metadata(out / "sim.mcap")["run"]["mission_start_unix_us"])
    mcap = tmp_path / "gcs.mcap"
    conv = bpe_mav("convert", str(tlog), "-o", str(mcap), "--config", str(configs / "paper_2d_square.toml"),
                   "--mission-start", f"{start_us / 1e6:.6f}")
    assert " 0 damaged" in conv.stdout
    js = tmp_path / "a.json"
    bpe_mav("analyze", str(mcap), "--json", str(js))
    rep = json.loads(js.read_text())
    sim_rep = json.loads((out / "summary.json").read_text())
    # GCS positions come at 10 Hz per vehicle, at staggered instants: a few cm of skew
    t_log, d_log = np.array(rep["t_s"]), np.array(rep["delta_norm"])
    d_sim = np.interp(t_log, sim_rep["t_s"], sim_rep["delta_norm"])
    ok = t_log > 1.0
    assert ok.sum() > 50 and np.abs(d_log[ok] - d_sim[ok]).max() < 0.15
    assert rep["final_delta_norm"] < 0.7 * rep["delta_norm"][0]


def test_tlog_reader_resynchronises_after_damage(tmp_path):
    import struct as st

    from bpe_mav.mavlink.codec import Codec, mavlink as m
    from bpe_mav.record.tlog import read_tlog

    tx = Codec(1, 1)
    recs = [st.pack(">Q", 1_700_000_000_000_000 + k) + tx.encode(m.MAVLink_system_time_message(k, k)) for k in range(10)]
    blob = b"".join(recs[:4]) + b"\x13\x37garbage" + b"".join(recs[4:])
    path = tmp_path / "x.tlog"
    path.write_bytes(blob)
    rx = Codec(0, 0)
    got = list(read_tlog(path, rx))
    assert [msg.time_boot_ms for _, msg in got] == list(range(10)) and got[5][0] == 1_700_000_000_000_005
    assert rx.stats.malformed > 0


def test_random_bytes_are_not_a_telemetry_log(tmp_path):
    """4 MB of random bytes held 90 'frames' that passed their CRC by chance, and their
    random timestamps overflowed the MCAP writer (struct.error). Junk among real records is
    counted and dropped; junk alone is one line."""
    from bpe_mav.mavlink.codec import Codec

    rng = np.random.default_rng(11)
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(rng.bytes(4_000_000))
    proc = bpe_mav("convert", str(junk), "-o", str(tmp_path / "junk.mcap"), check=False)
    assert proc.returncode == 2 and proc.stderr.strip() == f"bpe-mav convert: error: {junk}: no MAVLink message found (not a telemetry log?)"
    real = gzip.decompress((Path(__file__).parent / "data" / "ardupilot-response.tlog.gz").read_bytes())
    clean = [(ts, msg.get_type()) for ts, msg in read_tlog_bytes(tmp_path / "clean.tlog", real)]
    half = len(real) // 2
    cut = half + real[half:].index(real[:4])  # at a record start: its timestamp's leading bytes
    rx = Codec(0, 0)
    mixed = [(ts, msg.get_type()) for ts, msg in read_tlog_bytes(tmp_path / "mixed.tlog", real[:cut] + rng.bytes(500_000) + real[cut:], rx)]
    assert mixed == clean and len(clean) > 1000 and rx.stats.malformed > 100_000


def read_tlog_bytes(path, data, codec=None):
    from bpe_mav.record.tlog import read_tlog

    path.write_bytes(data)
    return list(read_tlog(path, codec))


@ON_RUN_DIR
def test_analyze_refuses_files_of_two_runs(run_dir, configs, tmp_path):
    """Two truth files, or recordings of different scenarios, are not one run: one line
    naming both files, instead of silently picking one or a traceback."""
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(run_dir / "sim.mcap", mixed / "sim.mcap")
    shutil.copy(run_dir / "sim.mcap", mixed / "sim_old.mcap")
    proc = bpe_mav("analyze", str(mixed), check=False)
    assert proc.returncode == 2 and "two ground-truth recordings" in proc.stderr and "sim_old.mcap" in proc.stderr
    other = tmp_path / "static.mcap"
    proc = bpe_mav("convert", str(Path(__file__).parent / "data" / "px4-sih.tlog.gz"), "-o", str(other),
                   "--config", str(configs / "static_square_tree.toml"), check=False)
    assert proc.returncode == 2 and "no swarm state" in proc.stderr  # one PX4 vehicle's flight: none of the four; its MCAP kept
    proc = bpe_mav("analyze", str(run_dir / "controller_1.mcap"), str(other), check=False)
    assert proc.returncode == 2 and "record different scenarios" in proc.stderr and "Traceback" not in proc.stderr
