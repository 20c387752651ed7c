"""The autopilot's velocity-estimate drift (vehicle/drift.py), measured from its own samples."""

import numpy as np
import pytest

from bpe_mav.vehicle.drift import (DRIFT_WINDOW_S, MAX_DRIFT_M_S, DriftModel, DriftProcess, VelocityDrift, compensation,
                                     correlation_time_constant)

W = np.pi / 6  # the paper's rotation rate


def circle(t):
    """A 1.5 m circle at the paper's rate: position and its exact velocity."""
    p = np.stack([1.5 * np.cos(W * t), 1.5 * np.sin(W * t), np.full_like(t, 10.0)], axis=-1)
    v = np.stack([-1.5 * W * np.sin(W * t), 1.5 * W * np.cos(W * t), np.zeros_like(t)], axis=-1)
    return p, v


def feed(est, t, p, v):
    out = []
    for k in range(len(t)):
        est.update(float(t[k]), p[k], v[k])
        out.append(est.drift())
    return out


def test_consistent_estimates_have_no_drift_even_on_a_jittered_stream():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.012, 0.028, 3000))  # PX4 streams 16 and 24 ms apart
    p, v = circle(t)
    out = feed(VelocityDrift(), t, p, v)
    assert out[0] is None  # nothing before half a window
    worst = max(float(np.max(np.abs(b))) for b in out[100:])
    assert worst < 2e-5


def test_a_velocity_bias_is_measured_and_follows_a_slow_change():
    t = np.arange(0, 60, 0.02)
    bias = np.stack([0.3 * np.sin(0.25 * t), 0.2 * np.cos(0.2 * t), np.zeros_like(t)], axis=-1)  # PX4: 0.29 m/s RMS, ~4 s
    p, v = circle(t)
    out = feed(VelocityDrift(), t, p, v + bias)
    got = np.array(out[100:])
    # a moving average of W lags the bias by W / 2
    expected = np.stack([0.3 * np.sin(0.25 * (t[100:] - DRIFT_WINDOW_S / 2)), 0.2 * np.cos(0.2 * (t[100:] - DRIFT_WINDOW_S / 2)),
                         np.zeros(len(t) - 100)], axis=-1)
    assert float(np.max(np.abs(got - expected))) < 2e-3
    # the compensation's residual, against the 0.29 m/s it takes out
    assert float(np.sqrt(np.mean(np.sum((got - bias[100:]) ** 2, axis=1)))) < 0.03
    # and its rate, for the acceleration target (the lag of PX4's velocity loop left out)
    est = VelocityDrift()
    rates = []
    for k in range(len(t)):
        est.update(float(t[k]), p[k], v[k] + bias[k])
        rates.append(est.rate())
    assert rates[5] is None
    lag = DRIFT_WINDOW_S  # a window's slope of averages over a window: b' a window ago
    want = np.stack([0.3 * 0.25 * np.cos(0.25 * (t - lag)), -0.2 * 0.2 * np.sin(0.2 * (t - lag))], axis=-1)
    assert float(np.max(np.abs(np.array(rates[100:])[:, :2] - want[100:]))) < 1e-3  # of up to 0.075 m/s^2


def test_a_reset_or_a_gap_restarts_the_estimate_and_a_wild_one_is_clipped():
    t = np.arange(0, 10, 0.02)
    p, v = circle(t)
    p[250:, 0] += 3.0  # an EKF position reset
    est = VelocityDrift()
    out = feed(est, t, p, v)
    assert est.restarts == 1
    assert out[251] is None and out[300] is not None
    assert float(np.max(np.abs(out[-1]))) < 2e-5  # the step is not taken for drift
    est.update(10.0 + 2.0, p[-1], v[-1])  # two seconds of silence
    assert est.drift() is None
    wild = VelocityDrift()
    feed(wild, t, p * 0, v * 0 + 5.0)  # velocity says 5 m/s, the position never moves
    assert np.allclose(wild.drift(), [MAX_DRIFT_M_S, MAX_DRIFT_M_S, MAX_DRIFT_M_S])


def test_the_drift_model_has_the_statistics_of_real_px4_sih():
    """Two lags of T = 1.63 s, 0.32 m/s RMS: b moves 0.04 / 0.08 / 0.15 m/s in 0.25 / 0.5 / 1 s
    (real PX4 SIH: 0.05 / 0.09 / 0.15), and the fit of T finds T again."""
    model = DriftModel(0.317, 1.626)
    proc = DriftProcess(model, 40, seed=3)
    b = np.array([proc.step(0.02)[0].copy() for _ in range(15000)])  # 300 s of 40 vehicles
    assert float(np.sqrt(np.mean(np.sum(b ** 2, axis=2)))) == pytest.approx(0.317, rel=0.1)
    for h, moved in ((0.25, 0.04), (0.5, 0.08), (1.0, 0.15)):
        k = int(round(h / 0.02))
        got = float(np.sqrt(np.mean(np.sum((b[k:] - b[:-k]) ** 2, axis=2))))
        assert got == pytest.approx(moved, rel=0.2), h
    t_fit = np.median([correlation_time_constant(b[:, i], 0.02) for i in range(40)])
    assert t_fit == pytest.approx(1.626, rel=0.15)
    again = DriftProcess(model, 40, seed=3)
    assert np.array_equal(again.step(0.02)[0], b[0])  # seeded: the simulator and the offline law fly the same drift
    assert not np.any(DriftProcess(DriftModel(), 3).step(0.02))


def test_the_drift_moves_the_vehicle_its_lag_after_the_estimates_show_it():
    """DriftModel.lag_s (PX4 SIH 0.163 s): what moves the vehicle is what the estimates
    showed lag_s before; without a lag, the same; and the lag leaves the sequence alone."""
    shown, pushed = [], []
    proc = DriftProcess(DriftModel(0.317, 1.626, lag_s=0.16), 3, seed=5)
    for _ in range(200):
        s, p = proc.step(0.02)
        shown.append(s.copy())
        pushed.append(p.copy())
    shown, pushed = np.array(shown), np.array(pushed)
    assert np.array_equal(pushed[8:], shown[:-8])  # 0.16 s = 8 steps of 0.02 s
    assert float(np.abs(shown[8:] - shown[:-8]).max()) > 0.01  # (so the check above can fail)
    plain = DriftProcess(DriftModel(0.317, 1.626), 3, seed=5)
    s0, p0 = zip(*[plain.step(0.02) for _ in range(200)])
    assert np.array_equal(np.array(s0), shown) and np.array_equal(np.array(p0), np.array(s0))


def test_the_unseen_push_moves_the_vehicle_without_showing_in_the_estimates():
    """DriftModel.unseen_rms_m_s (PX4 SIH 0.078 m/s): the push is gain x b plus a process of
    that RMS, independent of b; b itself, what the estimates show, is the same with or
    without it."""
    with_unseen = DriftProcess(DriftModel(0.317, 1.626, gain=1.1, unseen_rms_m_s=0.078), 40, seed=2)
    without = DriftProcess(DriftModel(0.317, 1.626, gain=1.1), 40, seed=2)
    rest, shown = [], []
    for _ in range(10000):  # 200 s of 40 vehicles
        b, push = with_unseen.step(0.02)
        b0, push0 = without.step(0.02)
        assert np.array_equal(b, b0) and np.array_equal(push0, 1.1 * b0)
        rest.append(push - 1.1 * b)
        shown.append(b)
    rest, shown = np.array(rest), np.array(shown)
    assert float(np.sqrt(np.mean(np.sum(rest ** 2, axis=2)))) == pytest.approx(0.078, rel=0.1)
    assert abs(np.corrcoef(rest[:, :, 0].ravel(), shown[:, :, 0].ravel())[0, 1]) < 0.05


def test_the_compensation_is_the_drift_times_the_gain_that_moves_the_vehicle():
    """A vehicle pushed by g b (DriftModel.gain; PX4 SIH 1.057) gets g b added to its velocity
    target and g b' to its acceleration target; nothing before b is measured."""
    b, rate = np.array([0.2, -0.1, 0.0]), np.array([0.05, 0.0, 0.0])
    dv, da = compensation(b, rate, 1.057)
    assert np.allclose(dv, 1.057 * b) and np.allclose(da, 1.057 * rate)
    assert compensation(None, None, 1.057) == (0.0, 0.0)
    dv, da = compensation(b, None, 1.0)
    assert np.array_equal(dv, b) and da == 0.0
