"""End to end: `bpe-mav run` starts the simulator and one controller process per vehicle,
which talk real MAVLink over real UDP on loopback, in lockstep. The 3-D mission and the
ArduPilot flavour (from the air and from the ground) fly ``--in-process`` (the same frames,
tests/test_hosting.py, on one core)."""

import json

import numpy as np
import pytest
from conftest import bpe_mav, free_port_block, run_args

from bpe_mav.analysis import load_truth, truth_summary
from bpe_mav.config import load_scenario
from bpe_mav.formation.metrics import delta_series, norms
from bpe_mav.vehicle.simulate import simulate_continuous, simulate_sampled
from bpe_mav.record.reader import read_messages

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("name,duration,hosting", [("paper_2d_square", 100, "processes"), ("paper_3d_pyramid", 50, "in-process")])
def test_lockstep_run_matches_the_offline_sampled_law(configs, tmp_path, name, duration, hosting):
    """The whole 2-D mission (the README's command); the 3-D one for its first 50 s."""
    cfg = configs / f"{name}.toml"
    sc = load_scenario(cfg)
    out = tmp_path / "run"
    flags = run_args(free_port_block()) if hosting == "processes" else ["--in-process"]
    proc = bpe_mav("run", str(cfg), "--out", str(out), "--duration", str(duration), *flags)
    assert "MAVLink run" in proc.stdout and "offline sampled law at 50 Hz" in proc.stdout
    progress = [line for line in proc.stdout.splitlines() if line.startswith("  t=")]
    assert [line.split()[0] for line in progress] == [f"t={t:.1f}s" for t in range(10, duration + 1, 10)]  # the last one too

    frames = 50 * duration + 1
    truth = load_truth(out / "sim.mcap", sc)
    assert truth.frames == frames and truth.t_s[-1] == pytest.approx(duration)
    delta_run = truth_summary(truth, sc).delta_norm
    off = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=sc.control.kp, rate_hz=50.0, duration_s=duration)
    delta_off = norms(delta_series(off.positions_m, off.desired_m))
    every_second = np.arange(0, frames, 50)
    assert np.abs(delta_run[every_second] - delta_off[every_second]).max() < 2e-3

    cont = simulate_continuous(sc.graph(), sc.motion(), sc.initial_positions(), kp=sc.control.kp, duration_s=duration, step_s=0.01)
    delta_cont = norms(delta_series(cont.positions_m, cont.desired_m))[-1]
    assert delta_run[-1] / delta_cont < 1.5

    summary = json.loads((out / "summary.json").read_text())
    for key in ("t_s", "p_tilde_norm", "delta_norm", "centroid", "min_distance_m", "time_to_delta_1e-2_s", "decay_rate_per_s"):
        assert key in summary
    assert summary["final_delta_norm"] == pytest.approx(delta_run[-1], rel=1e-9)
    for v in summary["vehicles"]:
        assert v["commands_sent"] >= frames  # one answer per frame
        assert v["sim_setpoints_applied"] >= frames - 1 and v["sim_setpoints_rejected"] == 0
    assert summary["lockstep_timeouts"] == 0
    # every process left its recording, and the controllers recorded bearings with ages
    steps = list(read_messages(out / "controller_1.mcap", ["/controller/step"]))
    assert len(steps) >= frames
    assert all(abs(np.linalg.norm(b["g"]) - 1) < 1e-9 and b["age_s"] == 0.0 for s in steps[-100:] for b in s.data["bearings"])
    for f in ("formation.png", "errors.png"):
        assert (out / f).stat().st_size > 10_000


def test_ardupilot_flavour_paper_start(configs, tmp_path):
    cfg = configs / "paper_2d_square.toml"
    sc = load_scenario(cfg)
    out = tmp_path / "run"
    bpe_mav("run", str(cfg), "--flavour", "ardupilot", "--duration", "30", "--out", str(out), "--in-process")
    truth = load_truth(out / "sim.mcap", sc)
    delta = truth_summary(truth, sc).delta_norm
    off = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=1.0, rate_hz=50.0, duration_s=30.0)
    assert np.abs(delta[::50] - norms(delta_series(off.positions_m, off.desired_m))[::50]).max() < 2e-3


@pytest.mark.parametrize("flavour,hosting", [("px4", "processes"), ("ardupilot", "in-process")])
def test_ground_start_arms_takes_off_and_flies_the_formation(configs, tmp_path, flavour, hosting):
    """The real sequence: streams requested, mode set, arming refused until the position
    estimate is ready (then retried), takeoff, and the formation from mission start on."""
    cfg = configs / "paper_2d_square.toml"
    sc = load_scenario(cfg)
    out = tmp_path / "run"
    flags = run_args(free_port_block()) if hosting == "processes" else ["--in-process"]
    bpe_mav("run", str(cfg), "--start", "ground", "--flavour", flavour, "--duration", "20", "--out", str(out), *flags)
    truth = load_truth(out / "sim.mcap", sc)
    assert truth.t_s[0] < -10  # bring-up before mission time 0
    events = [r.data["text"] for r in read_messages(out / "controller_2.mcap", ["/controller/events"])]
    assert any("position estimate" in e.lower() for e in events)  # arming was refused at first
    phases = [e for e in events if e.startswith("phase")]
    expected = ["phase engage", "phase takeoff" if flavour == "ardupilot" else "phase climb", "phase fly"]
    assert phases == expected
    delta = truth_summary(truth, sc).delta_norm
    off = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=1.0, rate_hz=50.0, duration_s=20.0)
    off_delta = norms(delta_series(off.positions_m, off.desired_m))
    # the vehicles start the mission within 0.3 m of their initial altitude, so the
    # run tracks the paper-start prediction closely from then on
    assert abs(delta[-1] - off_delta[-1]) < 0.01 and delta[-1] < 0.5 * delta[0]


def test_controller_waits_for_a_late_vehicle_and_stops_cleanly_on_sigterm(configs, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    cfg = configs / "paper_2d_square.toml"
    base = free_port_block()
    ctl = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "controller", str(cfg), "--vehicle", "1",
                            "--link", f"udpin:127.0.0.1:{base}", "--mission-start", "0", "--swarm-base-port", str(base + 20),
                            "--record", str(tmp_path / "c1.mcap")], stderr=subprocess.PIPE, text=True)
    time.sleep(2.0)
    assert ctl.poll() is None  # still waiting for its vehicle
    sim = bpe_mav("sim", str(cfg), "--speedup", "1", "--duration", "2", "--base-port", str(base), "--gcs-port", "0",
                  "--record", str(tmp_path / "sim.mcap"), timeout=60)
    assert sim.returncode == 0
    ctl.send_signal(signal.SIGTERM)
    _, err = ctl.communicate(timeout=20)
    assert ctl.returncode == 0, err
    assert "autopilot detected: px4" in err and "Traceback" not in err
    from bpe_mav.record.reader import is_complete

    assert is_complete(tmp_path / "c1.mcap")
    steps = list(read_messages(tmp_path / "c1.mcap", ["/controller/step"]))
    assert len(steps) > 20  # it flew (alone: no neighbour, so it held)
    assert all(s.data["stale"] == [2] for s in steps)


def test_controller_pointed_at_nothing_fails_with_one_line(configs):
    base = free_port_block()
    proc = bpe_mav("controller", str(configs / "paper_2d_square.toml"), "--vehicle", "1", "--link", f"udpin:127.0.0.1:{base}",
                   "--mission-start", "0", "--swarm-base-port", str(base + 20), "--connect-timeout", "1.5", check=False, timeout=30)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == f"bpe-mav controller: error: no HEARTBEAT from system 1 on udpin:127.0.0.1:{base} within 1.5 s"
    assert "Traceback" not in proc.stderr


def test_signed_run_flies_the_same_and_rejects_nothing(configs, tmp_path):
    cfg = configs / "paper_2d_square.toml"
    sc = load_scenario(cfg)
    out = tmp_path / "run"
    bpe_mav("run", str(cfg), "--sign", "--duration", "10", "--out", str(out), *run_args(free_port_block()))
    key = (out / "signing.key").read_text().strip()
    assert len(bytes.fromhex(key)) == 32 and (out / "signing.key").stat().st_mode & 0o077 == 0
    summary = json.loads((out / "summary.json").read_text())
    for v in summary["vehicles"]:
        assert v["sim_setpoints_applied"] >= 500
        assert v["sim_bad_signature"] == 0 and v["sim_unsigned_rejected"] == 0
    off = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=1.0, rate_hz=50.0, duration_s=10.0)
    assert summary["final_delta_norm"] == pytest.approx(norms(delta_series(off.positions_m, off.desired_m))[-1], abs=2e-3)


def _frames(out, sc):
    """The ground truth and every setpoint the simulator received (sender and payload bytes), of a run."""
    from bpe_mav.record.reader import mavlink_frames

    truth = load_truth(out / "sim.mcap", sc)
    setpoints = [f[5:7] + f[10:-2] for _, topic, f in mavlink_frames(out / "sim.mcap") if topic == "/mavlink/in/SET_POSITION_TARGET_LOCAL_NED"]
    return truth, setpoints


@pytest.mark.parametrize("hosting", ["processes", "in-process"])
def test_a_runs_plan_flies_the_same_run_again(configs, tmp_path, hosting):
    """`run` resolves its command line once into plan.json, which every process starts from;
    `run --plan` flies exactly that run again: the same frames (positions to 1e-9 m) and
    every setpoint the same bytes, in lockstep. A process per vehicle with PX4's identified
    response (its seeded drift, position targets led); in one process with an impaired link."""
    flags = ["--response", "px4-sih", *run_args(free_port_block())] if hosting == "processes" else \
        ["--in-process", "--loss", "0.1", "--latency", "0.04", "--jitter", "0.02", "--seed", "7"]
    first, again = tmp_path / "first", tmp_path / "again"
    bpe_mav("run", "paper_2d_square", "--duration", "6", "--out", str(first), *flags)
    plan = json.loads((first / "plan.json").read_text())
    assert plan["hosting"] == hosting and plan["duration_s"] == 6 and plan["lockstep"] is True
    if hosting == "processes":
        assert plan["response"] == "px4-sih" and plan["pack"] == 1
        log = (first / "sim.log").read_text() + (first / "controller_2.log").read_text()
        assert "px4-sih" in log  # the children flew the plan's response
    else:
        assert plan["impairment"] == {"loss": 0.1, "latency_s": 0.04, "jitter_s": 0.02, "duplicate": 0.0, "reorder": 0.0, "seed": 7}
    proc = bpe_mav("run", "--plan", str(first / "plan.json"), "--out", str(again))
    assert "wrote" in proc.stdout
    sc = load_scenario(configs / "paper_2d_square.toml")
    (t1, s1), (t2, s2) = _frames(first, sc), _frames(again, sc)
    assert t1.frames == t2.frames == 301 and np.abs(t1.positions_m - t2.positions_m).max() < 1e-9
    assert len(s1) > 4 * 250 and sorted(s1) == sorted(s2)  # every setpoint: its sender and its payload, byte for byte
    assert json.loads((again / "plan.json").read_text())["scenario_toml"] == plan["scenario_toml"]


def test_a_bad_plan_is_one_line(tmp_path):
    """A plan that cannot be read, or given with settings it already holds, is refused in
    one line naming the file and the key or flag."""
    missing = bpe_mav("run", "--plan", str(tmp_path / "nope.json"), check=False)
    assert missing.returncode == 2 and "nope.json: no such plan" in missing.stderr and "Traceback" not in missing.stderr
    good = tmp_path / "good"
    bpe_mav("run", "paper_2d_square", "--in-process", "--duration", "1", "--out", str(good))
    plan = json.loads((good / "plan.json").read_text())
    for key, value, says in (("duration_s", "long", "duration_s: must be int or float"), ("hosting", "cloud", "hosting: must be one of 'processes', 'in-process', got 'cloud'"),
                             ("colour", "red", "colour: unknown key")):
        bad = tmp_path / f"{key}.json"
        bad.write_text(json.dumps({**plan, key: value}))
        proc = bpe_mav("run", "--plan", str(bad), "--out", str(tmp_path / key), check=False)
        assert proc.returncode == 2 and says in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    both = bpe_mav("run", "--plan", str(good / "plan.json"), "--duration", "5", check=False)
    assert both.returncode == 2 and "give only --out, --overwrite, --live and --scheduler (got --duration)" in both.stderr
