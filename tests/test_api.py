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
    predicted = bpe_mav.simulate(sc, duration_s=30)
    flown = bpe_mav.fly(sc, duration_s=30, out=tmp_path / "flight")
    assert flown.frames == 1500 and flown.commands_sent == (1501,) * 4
    every_second = np.arange(0, 1501, 50)
    assert np.abs(flown.summary.delta_norm[every_second] - predicted.delta_norm[every_second]).max() < 2e-3
    assert flown.summary.delta_norm[-1] < 0.5 * flown.summary.delta_norm[500]  # converging (1.14 m at 10 s, 0.34 m at 30 s)
    kept = sorted(p.name for p in (tmp_path / "flight").iterdir())
    assert kept == ["controller_1.mcap", "controller_2.mcap", "controller_3.mcap", "controller_4.mcap", "sim.mcap"]
    steps = list(read_messages(tmp_path / "flight" / "controller_2.mcap", ["/controller/step"]))
    assert len(steps) == 1501


def test_a_gain_study_in_a_few_lines():
    """The study the module docstring shows: for each gain the flown error is the predicted one."""
    sc = bpe_mav.load("paper_2d_square")
    finals = []
    for kp in (0.5, 2.0):
        s = dataclasses.replace(sc, control=dataclasses.replace(sc.control, kp=kp))
        predicted = bpe_mav.simulate(s, duration_s=20).delta_norm[-1]
        flown = bpe_mav.fly(s, duration_s=20)
        assert flown.out is None
        finals.append((predicted, flown.summary.delta_norm[-1]))
    for predicted, flown in finals:
        assert flown == pytest.approx(predicted, abs=2e-3)
    assert abs(finals[0][1] - finals[1][1]) > 0.1  # and the gain matters (0.41 m against 0.93 m at 20 s)


def test_a_bad_scenario_is_one_error_naming_it(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n")
    with pytest.raises(bpe_mav.ConfigError, match="bad.toml"):
        bpe_mav.load(bad)
    with pytest.raises(bpe_mav.ConfigError, match="no such scenario"):
        bpe_mav.check("no_such_scenario")
