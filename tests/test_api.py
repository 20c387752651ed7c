"""The Python API (bpe_mav/api.py): what a researcher scripts a parameter study with."""

import dataclasses

import numpy as np
import pytest

import bpe_mav
from bpe_mav.record.reader import read_messages


def test_load_check_simulate_and_fly_a_shipped_scenario(tmp_path):
    sc = bpe_mav.load("paper_2d_square")
    assert sc.n == 4 and sc.name == "paper_2d_square"
    report = bpe_mav.check(sc)
    assert report.bpe and report.connected and report.mu > 0
    predicted = bpe_mav.simulate(sc, duration_s=20)
    flown = bpe_mav.fly(sc, duration_s=20, out=tmp_path / "flight")
    assert flown.frames == 1000 and flown.commands_sent == (1001,) * 4
    every_second = np.arange(0, 1001, 50)
    assert np.abs(flown.summary.delta_norm[every_second] - predicted.delta_norm[every_second]).max() < 2e-3
    assert flown.summary.delta_norm[-1] < 0.6 * flown.summary.delta_norm[500]  # converging (1.14 m at 10 s, 0.62 m at 20 s)
    assert np.abs(flown.predicted.delta_norm - predicted.delta_norm).max() < 1e-12  # the same offline law, for the same plant
    rep = flown.report  # summary.json's keys, as run writes them
    assert rep["final_delta_norm"] == pytest.approx(flown.summary.delta_norm[-1]) and rep["controller_processes"] == 0
    assert [v["commands_sent"] for v in rep["vehicles"]] == [1001] * 4 and rep["lockstep_timeouts"] == 0
    kept = sorted(p.name for p in (tmp_path / "flight").iterdir())
    assert kept == ["controller_1.mcap", "controller_2.mcap", "controller_3.mcap", "controller_4.mcap", "plan.json", "scene.mcap", "sim.mcap",
                    "swarm.log"]
    steps = list(read_messages(tmp_path / "flight" / "controller_2.mcap", ["/controller/step"]))
    assert len(steps) == 1001


def test_a_gain_study_in_a_few_lines():
    """The study the module docstring shows: for each gain the flown error is the predicted one."""
    sc = bpe_mav.load("paper_2d_square")
    finals = []
    for kp in (0.5, 2.0):
        s = dataclasses.replace(sc, control=dataclasses.replace(sc.control, kp=kp))
        predicted = bpe_mav.simulate(s, duration_s=10).delta_norm[-1]
        flown = bpe_mav.fly(s, duration_s=10)
        assert flown.out is None
        finals.append((predicted, flown.summary.delta_norm[-1]))
    for predicted, flown in finals:
        assert flown == pytest.approx(predicted, abs=2e-3)
    assert abs(finals[0][1] - finals[1][1]) > 0.1  # and the gain matters (1.00 m against 1.28 m at 10 s)


def test_a_bad_scenario_is_one_error_naming_it(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n")
    with pytest.raises(bpe_mav.ConfigError, match="bad.toml"):
        bpe_mav.load(bad)
    with pytest.raises(bpe_mav.ConfigError, match="no such scenario"):
        bpe_mav.check("no_such_scenario")


def test_an_impaired_flight_in_lockstep_is_repeatable():
    """Latency, jitter, duplicates and reordering on every link, seeded: two flights give the
    same |delta| to the bit. (Each controller's 1 Hz HEARTBEAT goes out on its wall clock;
    drawing in turn with the setpoints it made them differ, 2.1214 against 2.1233 m at 40 s:
    each packet's fate is now drawn from its own key, sim/impairment.py.)"""
    from bpe_mav.scenario import LinkImpairment

    link = LinkImpairment(latency_s=0.1, jitter_s=0.02, duplicate=0.05, reorder=0.05, seed=3)
    a, b = (bpe_mav.fly("paper_2d_square", duration_s=8.0, impairment=link) for _ in range(2))
    assert a.summary.delta_norm.shape == b.summary.delta_norm.shape == (401,) and a.frames == b.frames == 400
    assert np.array_equal(a.summary.delta_norm, b.summary.delta_norm)
    assert a.commands_sent == b.commands_sent and min(a.commands_sent) > 300


@pytest.mark.parametrize("call,says", [
    (lambda sc: bpe_mav.simulate(sc, duration_s=-1), "duration_s: must be a finite number > 0, got -1"),
    (lambda sc: bpe_mav.simulate(sc, rate_hz=0), "rate_hz: must be a finite number > 0, got 0"),
    (lambda sc: bpe_mav.simulate(sc, command="teleport"), "command: must be one of 'velocity', 'position', 'auto', got 'teleport'"),
    (lambda sc: bpe_mav.simulate(sc, lead_s=-1), "lead_s: must be a finite number >= 0, got -1"),
    (lambda sc: bpe_mav.simulate(sc, response="px5"), "response: must be one of ideal, arducopter, px4-sih, autopilot"),
    (lambda sc: bpe_mav.fly(sc, flavour="inav"), "flavour: must be one of 'px4', 'ardupilot', got 'inav'"),
    (lambda sc: bpe_mav.fly(sc, start="moon"), "start: must be one of 'paper', 'ground', got 'moon'"),
    (lambda sc: bpe_mav.fly(sc, lockstep=False, speedup=0), "speedup: must be a finite number > 0, got 0"),
    (lambda sc: bpe_mav.fly(sc, speedup=-1), "speedup: must be a finite number > 0, got -1"),
    (lambda sc: bpe_mav.fly(sc, duration_s=float("nan")), "duration_s: must be a finite number > 0, got nan"),
    (lambda sc: bpe_mav.check(sc, window_s=0), "window_s: must be a finite number > 0, got 0"),
    (lambda sc: bpe_mav.check(sc, window_s=200), "window_s 200 s must be shorter than the horizon 100 s"),
    (lambda sc: bpe_mav.simulate(42), "scenario: must be a Scenario, a TOML file or a shipped scenario's name, got 42"),
    (lambda sc: dataclasses.replace(sc, control=dataclasses.replace(sc.control, kp=-1)), "control.kp: must be > 0, got -1"),
    (lambda sc: dataclasses.replace(sc, duration_s=float("inf")), "duration_s: must be finite, got inf"),
    (lambda sc: dataclasses.replace(sc.link, loss=1.5), "link.loss: must be a probability in [0, 1], got 1.5"),
    (lambda sc: dataclasses.replace(sc.vehicle, response="px5"), "vehicle.response: unknown response model 'px5'"),
    (lambda sc: dataclasses.replace(sc.site, origin_lat_deg=91), "site.origin_lat_deg: must be a latitude in [-90, 90] degrees"),
], ids=lambda x: x if isinstance(x, str) and len(x) < 40 else None)
def test_the_api_is_as_strict_as_the_command_line(call, says):
    """A bad value at an API entry, or made with dataclasses.replace, is one ConfigError
    naming it (the frozen dataclasses check themselves), before anything runs."""
    sc = bpe_mav.load("paper_2d_square")
    with pytest.raises(bpe_mav.ConfigError) as err:
        call(sc)
    assert says in str(err.value) and "\n" not in str(err.value)


def test_a_sim_folder_beside_the_users_script_is_theirs(tmp_path):
    """The simulator is installed as bpe_mav.sim: a user's own sim/ package next to their
    script is never imported in its place."""
    import subprocess
    import sys

    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "__init__.py").write_text("raise ImportError('the user\\'s own sim package was imported')\n")
    (tmp_path / "sim" / "server.py").write_text("raise ImportError('the user\\'s own sim.server was imported')\n")
    script = "import bpe_mav; f = bpe_mav.fly('paper_2d_square', duration_s=1.0); print(f.frames)"
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "50", proc.stderr
