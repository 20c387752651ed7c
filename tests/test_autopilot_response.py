"""The simulator as faithful as the firmware, and the controller that flies it: the
identified ArduCopter and PX4 responses, ArduCopter's takeoff that a target cancels, and
real processes in lockstep flying the paper's square through them."""

import json
import re

import numpy as np
import pytest
from conftest import bpe_mav, free_port_block, run_args

from bpe_mav.analysis import load_truth, truth_summary
from bpe_mav.config import load_scenario
from bpe_mav.formation.metrics import delta_series, norms
from bpe_mav.vehicle.response import ARDUCOPTER, PX4_SIH, Response, phase_lag_s
from bpe_mav.vehicle.simulate import simulate_sampled
from bpe_mav.mavlink.codec import Codec, mavlink as m
from bpe_mav.record.reader import read_messages
from bpe_mav.sim.server import SimConfig, Simulator

pytestmark = pytest.mark.integration  # starts process swarms (run, sim, controllers)

FLOWN_VELOCITY_LAW_M = 14.55  # abs(delta(100 s)) of today's controller on four ArduCopter SITL vehicles


def _handle(sim, msg, t):
    codec = Codec(1, 191)
    return sim.vehicles[0].handle(codec.decode(codec.encode(msg))[0], t, 0)


def test_a_target_cancels_ardupilot_takeoff_and_the_landed_vehicle_disarms(configs):
    """ArduCopter's GUIDED takeoff is a sub-mode that any position or velocity target
    switches off: a vehicle still on the ground stays there and disarms 10 s later."""
    sc = load_scenario(configs / "paper_2d_square.toml")
    sim = Simulator(sc, SimConfig(flavour="ardupilot", start="ground", gcs_port=None, base_port=free_port_block(),
                                  ready_s=0.0, response=ARDUCOPTER))
    try:
        v = sim.vehicles[0]
        dt = sim.dt
        assert _handle(sim, m.MAVLink_command_long_message(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0), 0.0)[0].result == 0  # GUIDED
        assert _handle(sim, m.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), 0.0)[0].result == 0  # arm
        assert _handle(sim, m.MAVLink_command_long_message(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, 5.0), 0.0)[0].result == 0  # takeoff 5 m
        zero = m.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0x0DC7, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        for k in range(int(12.0 / dt)):
            t = k * dt
            if k % 5 == 0:
                _handle(sim, zero, t)  # a controller streaming zero velocity while the takeoff runs
            sim.physics.step(dt, t)
        assert "takeoff cancelled by a position / velocity target" in v.events
        assert v.pos[2] - v.home[2] < 0.01 and not v.armed and "disarmed: no takeoff" in v.events
    finally:
        sim.close()


def _run(configs, tmp_path, name, *flags, duration=100):
    """``bpe-mav run``; in lockstep ``--in-process`` (the same frames as a process per
    vehicle, tests/test_hosting.py, on one core), in real time a process per vehicle."""
    cfg = configs / "paper_2d_square.toml"
    out = tmp_path / name
    hosting = run_args(free_port_block()) if "--speedup" in flags else ["--in-process"]
    bpe_mav("run", str(cfg), "--duration", str(duration), "--out", str(out), *hosting, *flags)
    return json.loads((out / "summary.json").read_text()), out


def test_the_simulator_with_arducopter_response_reproduces_the_real_failure(configs, tmp_path):
    """Today's velocity-only controller against the identified ArduCopter response ends
    where four real ArduCopter SITL vehicles did (14.55 m), and the offline law with the
    same plant predicts it."""
    summary, _ = _run(configs, tmp_path, "velocity", "--flavour", "ardupilot", "--response", "arducopter", "--command", "velocity")
    assert summary["command"] == "velocity" and summary["response"]["name"] == "arducopter"
    assert summary["final_delta_norm"] == pytest.approx(FLOWN_VELOCITY_LAW_M, rel=0.25)
    assert summary["offline_final_delta_norm"] == pytest.approx(summary["final_delta_norm"], rel=0.25)


@pytest.mark.parametrize("flavour,response,limit", [("ardupilot", "arducopter", 0.05), ("px4", "px4-sih", 0.1)])
def test_the_controller_flies_the_identified_responses(configs, tmp_path, flavour, response, limit):
    """Position + velocity + acceleration targets led by the response's lag: the formation
    converges through either autopilot's response (PX4's with its velocity estimate
    drifting 0.3 m/s, measured and taken out by each controller), no closer than the
    paper's law came, and the offline prediction for the same plant says so beforehand."""
    summary, out = _run(configs, tmp_path, response, "--flavour", flavour, "--response", response)
    assert summary["command"] == "position" and summary["lead_s"] > 0.05
    delta = np.array(summary["delta_norm"])
    t = np.array(summary["t_s"])
    d10 = delta[np.searchsorted(t, 10.0)]
    assert summary["final_delta_norm"] < limit and summary["final_delta_norm"] <= 0.2 * d10
    assert summary["offline_final_delta_norm"] == pytest.approx(summary["final_delta_norm"], rel=0.25)
    sc = load_scenario(configs / "paper_2d_square.toml")
    paper = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=1.0, rate_hz=50.0, duration_s=100.0)
    paper_closest = float(np.min(np.linalg.norm(paper.positions_m[:, :, None] - paper.positions_m[:, None], axis=-1)
                                 + np.eye(4) * 1e9))
    assert summary["min_distance_m"] >= paper_closest - 0.02
    # what went out: full targets, positions in each vehicle's own local frame
    out_msgs = [r.data for r in read_messages(out / "controller_1.mcap", ["/mavlink/out"])
                if r.data["type"] == "SET_POSITION_TARGET_LOCAL_NED"]
    assert out_msgs and {r["fields"]["type_mask"] for r in out_msgs[-100:]} == {0x0C00}
    if response == "px4-sih":
        # analyze shows why a flight lags the law: commanded against achieved velocity, and
        # the response fitted from the controllers' own recordings is the one flown
        proc = bpe_mav("analyze", str(out), "--json", str(out / "report.json"), "--plots", str(out / "plots"))
        assert "response to position + velocity + acceleration targets" in proc.stdout
        assert proc.stdout.count("velocity estimate drifts 0.") == 4
        report = json.loads((out / "report.json").read_text())
        # how far the vehicles sat off their references, split as the formation's translation
        # (common to all four) and each vehicle's own: the simulated drift is independent per
        # vehicle, so its common part is small (real PX4 SIH, whose instances draw the same
        # noise: 0.046 m common, 0.041-0.051 m each)
        tracking = report["tracking"]
        assert "off their references after 10 s" in proc.stdout
        assert tracking["common_rms_m"] < 0.03 and sorted(v["vehicle"] for v in tracking["vehicles"]) == [1, 2, 3, 4]
        assert all(0.01 < v["own_rms_m"] < 0.06 and v["own_rms_m"] <= v["rms_m"] + 0.01 for v in tracking["vehicles"])
        fits = report["response"]
        assert sorted(f["sysid"] for f in fits) == [1, 2, 3, 4]
        for f in fits:
            # (the unseen push moves the fitted delay by up to 0.03 s; real vehicles' fits spread 0.44-0.56 s)
            assert f["kind"] == "posvelacc" and f["cascade"]["delay_s"] == pytest.approx(PX4_SIH.position.delay_s, abs=0.05)
            fitted = Response(**{k: f["cascade"][k] for k in ("delay_s", "tau_s", "position_gain_per_s", "accel_gain")})
            assert phase_lag_s(fitted, 0.5236, 0.02) == pytest.approx(phase_lag_s(PX4_SIH.position, 0.5236, 0.02), abs=0.05)
        assert (out / "plots" / "response.png").stat().st_size > 20_000
        # the simulated velocity estimate drifts as PX4 SIH's does (0.317 m/s RMS over a fleet;
        # one vehicle's 100 s are a short sample of it), and the fit above sees through it
        drifts = sorted(f["velocity_drift_rms_m_s"] for f in fits)
        assert 0.5 * (drifts[1] + drifts[2]) == pytest.approx(PX4_SIH.drift.rms_m_s, rel=0.2)
        assert all(0.15 < d < 0.5 for d in drifts), drifts


@pytest.mark.parametrize("flavour,response", [("ardupilot", "arducopter"), ("px4", "px4-sih")])
def test_ground_start_takes_every_vehicle_up_through_the_identified_response(configs, tmp_path, flavour, response):
    """Nothing is sent while ArduCopter's takeoff runs (a target would cancel it); PX4 gets
    its setpoints first and climbs in OFFBOARD; then each holds a position until t = 0."""
    summary, out = _run(configs, tmp_path, "ground", "--start", "ground", "--flavour", flavour, "--response", response,
                        duration=20)
    sc = load_scenario(configs / "paper_2d_square.toml")
    events = [r.data for r in read_messages(out / "sim.mcap", ["/sim/events"])]
    assert not [e for e in events if "cancelled" in e["text"]]
    if flavour == "ardupilot":
        assert sorted(e["vehicle"] for e in events if e["text"] == "takeoff complete") == [1, 2, 3, 4]
    for i in range(4):
        phases = [r.data["text"] for r in read_messages(out / f"controller_{i + 1}.mcap", ["/controller/events"])
                  if r.data["text"].startswith("phase")]
        assert phases[-1] == "phase fly"
        steps = [r.data for r in read_messages(out / f"controller_{i + 1}.mcap", ["/controller/step"])]
        assert steps and steps[-1]["t_s"] > 19.0  # commanded to the end
    truth = load_truth(out / "sim.mcap", sc)
    assert truth.t_s[0] < -10  # bring-up before mission time 0
    delta = truth_summary(truth, sc).delta_norm
    assert delta[-1] < 0.5 * delta[0]
    off = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=1.0, rate_hz=50.0, duration_s=20.0)
    assert delta[-1] == pytest.approx(norms(delta_series(off.positions_m, off.desired_m))[-1], rel=0.5)


@pytest.mark.parametrize("clock", [
    ("--lockstep",),
    # at 4x the 0.5 s neighbour timeout is 0.125 s of wall time: it times the machine too, so it runs
    # while no other process swarm does
    pytest.param(("--speedup", "4"), marks=pytest.mark.alone),
], ids=["lockstep", "realtime4x"])
def test_clocks_0_7_s_apart_are_reported_and_no_vehicle_is_dropped(configs, tmp_path, clock):
    """Four SITL instances started one after another had GPS clocks up to 0.7 s apart, more
    than the 0.5 s neighbour timeout: a vehicle whose neighbours all looked that late never
    moved. Here every pair of neighbours is 0.7 s apart. Each controller measures its
    neighbours' clocks (a first estimate after 20 arrivals), reports the disagreement and
    re-times their positions: a neighbour is left out only until then, and every step after
    2 s holds every bearing (unre-timed, vehicles 2 and 4 hold one bearing in none).

    In real time a machine that stalls a process for more than 0.125 s of wall time (the
    timeout at 4x) also leaves a neighbour out for a step or two, as it should: the 2-core
    VM did, with the simulator's frames up to 119 ms late in the same run. There 98% of the
    steps after 2 s must hold every bearing."""
    offsets = (0.0, 0.7, 0.0, 0.7)
    lockstep = clock == ("--lockstep",)
    summary, out = _run(configs, tmp_path, "clocks", *clock, "--clock-offsets", ",".join(map(str, offsets)), duration=20)
    assert summary["lockstep_timeouts"] in (0, None) or summary["lockstep_timeouts"] <= 2
    sc = load_scenario(configs / "paper_2d_square.toml")
    for i in range(4):
        events = [(r.data["t_s"], r.data["text"]) for r in read_messages(out / f"controller_{i + 1}.mcap", ["/controller/events"])]
        left = [(t, e.split()[1]) for t, e in events if "stale" in e]
        back = [(t, e.split()[1]) for t, e in events if e.startswith("neighbour") and e.endswith(" back")]
        assert sorted(j for _, j in left) == sorted(j for _, j in back), events
        if lockstep:  # left out only until the clocks were measured, in the vehicle's first second
            first = min(t for t, _ in events if t is not None)
            assert all(t < first + 1.0 for t, _ in left + back), events
        for j in sc.graph().neighbours(i):
            words = [re.search(r"vehicle \d+'s GPS clock runs ([\d.]+) s (ahead of|behind) ours", e) for _, e in events
                     if e.startswith(f"clock disagreement: vehicle {j + 1}'s")]
            assert words, (i, j, events)
            ahead = offsets[j] - offsets[i]
            assert float(words[0][1]) == pytest.approx(abs(ahead), abs=0.05) and (words[0][2] == "ahead of") == (ahead > 0)
        steps = [r.data for r in read_messages(out / f"controller_{i + 1}.mcap", ["/controller/step"])]
        assert len(steps) > (0.8 if lockstep else 0.6) * 20 * 50
        whole = np.mean([len(s["bearings"]) == len(sc.graph().neighbours(i)) for s in steps[100:]])
        assert whole == 1.0 if lockstep else whole >= 0.98, (i, whole)


def test_response_autopilot_means_the_identified_model_of_the_autopilot_flown(configs):
    """On real firmware the paper's scenario files (response = "ideal") need
    --response autopilot: the flavour's (simulator) or the detected autopilot's model."""
    cfg = str(configs / "paper_2d_square.toml")
    for flavour, name in (("ardupilot", "arducopter"), ("px4", "px4-sih")):
        proc = bpe_mav("simulate", cfg, "--response", "autopilot", "--flavour", flavour, "--duration", "5")
        assert f"{name} response, position targets" in proc.stdout
    proc = bpe_mav("simulate", cfg, "--response", "nonesuch", check=False)
    assert proc.returncode == 2 and "unknown response model" in proc.stderr and "Traceback" not in proc.stderr
