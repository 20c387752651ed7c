"""Decimating the vehicle's telemetry to the control rate (controller/cadence.py)."""

import numpy as np

from bpe_mav.controller.cadence import Cadence


def test_50_hz_positions_give_20_hz_steps():
    c = Cadence(50.0)
    passed = [t for t in range(0, 10_000, 20) if c.due(t)]
    assert len(passed) == 200  # 20 Hz over 10 s (a fixed 49 ms minimum gap gives 167)
    assert set(np.diff(passed).tolist()) == {40, 60}


def test_duplicates_and_late_positions_are_held_back_a_reboot_starts_afresh():
    c = Cadence(50.0)
    assert c.due(1000) and not c.due(1000) and not c.due(980) and not c.due(1020)
    assert c.due(1060)
    assert c.due(200)  # time went back by more than a period: the vehicle rebooted
    assert not c.due(220) and c.due(260)
    assert c.due(5000) and not c.due(5020)  # a gap (lost positions): from the next one on


def test_px4_jittered_positions_give_every_step_at_50_hz():
    """PX4 streams 50 Hz positions 16 and 24 ms apart; each one is a control step."""
    c = Cadence(20.0)
    times = np.cumsum([0] + [16, 24] * 250)
    passed = [t for t in times.tolist() if c.due(t)]
    assert len(passed) == len(times)
    # and 2-4 ms of jitter on a 20 ms stream at a 20 Hz control rate still gives 20 Hz
    rng = np.random.default_rng(2)
    c = Cadence(50.0)
    times = np.round(np.arange(0, 10_000, 20) + rng.uniform(-4, 4, 500)).astype(int)
    passed = [t for t in np.sort(times).tolist() if c.due(t)]
    assert 199 <= len(passed) <= 201
