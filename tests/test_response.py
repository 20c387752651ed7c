"""The vehicle response model (vehicle/response.py) and the command path (command.py):
closed forms, exactness of the blocked recurrence, and the offline loop flying them."""

from dataclasses import replace

import numpy as np
import pytest

from bpe_mav.config import load_scenario
from bpe_mav.vehicle import response as plant
from bpe_mav.vehicle.command import POSITION, VELOCITY, choose
from bpe_mav.formation.metrics import delta_series, norms
from bpe_mav.vehicle.drift import DriftModel
from bpe_mav.vehicle.response import ARDUCOPTER, IDEAL, PX4_SIH, Response, ResponseModel, discretize, phase_lag_s, simulate
from bpe_mav.vehicle.simulate import simulate_sampled


def _naive(resp, has_position, t_cmd, targets, t0, t1, p0, v0, h):
    """The same recurrence stepped one sample at a time."""
    g = np.arange(t0, t1 + 1e-9, h)
    a, b = discretize(resp, h, has_position)
    k = np.searchsorted(t_cmd, g - resp.delay_s, side="right") - 1
    x = np.stack([p0, v0]).astype(float)
    out = []
    for i in range(len(g)):
        out.append(x[0].copy())
        w = targets[k[i]].copy() if k[i] >= 0 else np.zeros_like(targets[0])
        if not has_position:
            w[0] = 0.0
        x = a @ x + b @ w
    return np.array(out)


@pytest.mark.parametrize("has_position", [False, True])
@pytest.mark.parametrize("end_s", [7.0, 61.0])  # 1,300 steps: one block of blocks; 12,100: three in sequence
def test_blocked_recurrence_equals_stepping_one_sample_at_a_time(has_position, end_s):
    rng = np.random.default_rng(3)
    resp = Response(delay_s=0.137, tau_s=0.41, position_gain_per_s=0.9, accel_gain=0.85)
    m = int(40 * end_s)
    t_cmd = np.sort(rng.uniform(0, end_s, m))
    targets = rng.normal(size=(m, 3, 2))
    _, p, _ = simulate(resp, has_position, t_cmd, targets, 0.5, end_s, np.array([0.2, -0.1]), np.array([0.0, 0.3]), 0.005)
    ref = _naive(resp, has_position, t_cmd, targets, 0.5, end_s, np.array([0.2, -0.1]), np.array([0.0, 0.3]), 0.005)
    assert p.shape == ref.shape
    assert np.abs(p - ref).max() < 1e-10 * max(1.0, np.abs(ref).max())


def test_velocity_step_follows_the_first_order_lag_after_the_delay():
    """v(t) = u (1 - exp(-(t - d) / tau)) for t > d, exactly (zero-order hold of a constant)."""
    resp = Response(delay_s=0.25, tau_s=0.4, position_gain_per_s=0.0)
    targets = np.zeros((1, 3, 1))
    targets[0, 1, 0] = 1.0
    g, _, v = simulate(resp, False, np.array([0.0]), targets, 0.0, 3.0, np.zeros(1), np.zeros(1), 0.005)
    expected = np.where(g > 0.25, 1.0 - np.exp(-(g - 0.25) / 0.4), 0.0)
    assert np.abs(v[:, 0] - expected).max() < 1e-9


def _circle(w: float, t: np.ndarray) -> np.ndarray:
    """(N, 3, 2): position, velocity, acceleration of a unit circle at w rad/s."""
    out = np.zeros((len(t), 3, 2))
    c, s = np.cos(w * t), np.sin(w * t)
    out[:, 0] = np.column_stack([c, s])
    out[:, 1] = w * np.column_stack([-s, c])
    out[:, 2] = -w * w * np.column_stack([c, s])
    return out


def test_full_targets_of_a_smooth_path_are_flown_exactly_after_the_delay():
    """gamma = 1: position + velocity + acceleration of a circle are followed with the
    delay alone, whatever the loop's tau and K (ArduCopter's 0.07 s of phase lag)."""
    resp = Response(delay_s=0.08, tau_s=0.5, position_gain_per_s=0.9, accel_gain=1.0)
    t = np.arange(0, 40, 0.02)
    targets = _circle(0.5236, t)
    g, p, _ = simulate(resp, True, t, targets, 0.08, 40.0, targets[0, 0], targets[0, 1], 0.005)
    ref = _circle(0.5236, g - 0.08)[:, 0]
    late = g > 10
    # the residue is the 20 ms zero-order hold of the targets: at most w^2 r dt^2 tau-ish
    assert np.abs(p[late] - ref[late]).max() < 0.006


def test_position_and_velocity_without_acceleration_overshoot_as_the_transfer_function_says():
    """ArduCopter flew a 1 m circle 14% too large with position + velocity targets: the
    cascade's closed form |H(i w)| with the acceleration taken as zero."""
    resp = ARDUCOPTER.position
    w = 0.5236
    t = np.arange(0, 60, 0.005)
    targets = _circle(w, t)
    targets[:, 2] = 0.0  # acceleration left out
    g, p, _ = simulate(resp, True, t, targets, 0.0, 60.0, targets[0, 0], targets[0, 1], 0.005)
    late = g > 30
    radius = np.hypot(p[late, 0], p[late, 1]).mean()
    s = 1j * w
    k, tau = resp.position_gain_per_s, resp.tau_s
    expected = abs((k + s) / (k + s + tau * s * s))
    assert radius == pytest.approx(expected, rel=2e-3)
    assert 1.10 < radius < 1.20  # and the identified model says what the firmware did (+14%)


def test_ideal_response_is_the_sampled_single_integrator():
    a, b = discretize(IDEAL.velocity, 0.02, False)
    p, v, u = 1.5, 0.0, 0.7
    new = a @ np.array([p, v]) + b @ np.array([0.0, u, 0.0])
    assert new == pytest.approx([p + 0.02 * u, u])
    assert IDEAL.ideal and not ARDUCOPTER.ideal and not PX4_SIH.ideal


def test_fleet_step_equals_each_row_alone():
    rng = np.random.default_rng(5)
    n = 9
    pos, vel = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    r, u, acc = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    has = rng.random(n) < 0.5
    p_all, v_all = plant.step(pos, vel, r, u, acc, has, ARDUCOPTER, 0.02)
    for i in range(n):
        p_i, v_i = plant.step(pos[i:i + 1], vel[i:i + 1], r[i:i + 1], u[i:i + 1], acc[i:i + 1], has[i:i + 1], ARDUCOPTER, 0.02)
        assert np.allclose(p_all[i], p_i[0]) and np.allclose(v_all[i], v_i[0])


def test_phase_lag_of_a_pure_delay_and_of_the_identified_models():
    assert phase_lag_s(Response(delay_s=0.3, tau_s=0.0), 0.5) == pytest.approx(0.3)
    assert phase_lag_s(ARDUCOPTER.position, 0.5236, 0.02) == pytest.approx(0.062, abs=0.005)  # flown: 0.07 s
    # flown: 0.46-0.56 s, the lag at which each vehicle's position best matches its targets
    assert phase_lag_s(PX4_SIH.position, 0.5236, 0.02) == pytest.approx(0.49, abs=0.04)


def test_models_by_name_and_from_files_read_at_the_edge(tmp_path):
    """The core names its models and takes model files as read by bpe_mav/config.py (it
    reads none itself); a bad file is one error naming the file and the value."""
    from bpe_mav.config import load_response, response_model
    from bpe_mav.errors import ConfigError

    assert plant.for_vehicle("arducopter", "px4") is ARDUCOPTER and plant.for_vehicle("autopilot", "px4") is PX4_SIH
    f = tmp_path / "mine.json"
    f.write_text('{"model": ' + __import__("json").dumps(ARDUCOPTER.to_dict()) + "}")
    assert response_model(str(f), "px4").velocity == ARDUCOPTER.velocity
    assert plant.for_vehicle(str(f), "px4", {str(f): load_response(f)}).velocity == ARDUCOPTER.velocity
    with pytest.raises(ValueError, match="the file was not read"):
        plant.for_vehicle(str(f), "px4")
    f.write_text('{"model": {"velocity": {"delay_s": -1, "tau_s": 0.4}, "position": {}}}')
    with pytest.raises(ConfigError, match="mine.json: delay_s"):
        load_response(f)
    with pytest.raises(ValueError, match="unknown response model"):
        plant.for_vehicle("px5", "px4")


# ---------------------------------------------------------------- the offline loop


@pytest.fixture(scope="module")
def square():
    sc = load_scenario(__import__("pathlib").Path(__file__).parent.parent / "configs" / "paper_2d_square.toml")
    return sc.graph(), sc.motion(), sc.initial_positions()


def _delta(run) -> np.ndarray:
    return norms(delta_series(run.positions_m, run.desired_m))


def test_position_path_on_the_ideal_response_is_the_paper_law(square):
    """rho = p* + sigma stays on the vehicle exactly when the vehicle is the sampled integrator."""
    g, mo, p0 = square
    law = simulate_sampled(g, mo, p0, kp=1.0, rate_hz=50.0, duration_s=30.0)
    pos = simulate_sampled(g, mo, p0, kp=1.0, rate_hz=50.0, duration_s=30.0, response=IDEAL, command=POSITION)
    assert np.abs(law.positions_m - pos.positions_m).max() < 1e-9


def test_an_autopilot_response_breaks_the_velocity_law_and_the_position_path_restores_it(square):
    """The real failure offline: ArduCopter's 0.16 s + 0.41 s response takes the velocity law
    to 14.4 m (flown on four SITL vehicles: 14.55 m); position + velocity + acceleration
    targets led by the response's lag converge."""
    g, mo, p0 = square
    lag = simulate_sampled(g, mo, p0, kp=1.0, rate_hz=50.0, duration_s=100.0, response=ARDUCOPTER, command=VELOCITY)
    assert _delta(lag)[-1] == pytest.approx(14.55, rel=0.25)
    for model, limit in ((ARDUCOPTER, 0.05), (PX4_SIH, 0.1), (replace(PX4_SIH, drift=DriftModel()), 0.03)):
        lead = plant.command_lead_s(model, mo.rotation_rate_rad_s, 0.02)
        run = simulate_sampled(g, mo, p0, kp=1.0, rate_hz=50.0, duration_s=100.0, response=model, command=POSITION, lead_s=lead)
        d = _delta(run)
        assert d[-1] < limit and d[-1] < 0.2 * d[500], model.name


def test_px4_drift_is_what_holds_the_formation_off_and_its_compensation_takes_most_of_it_out(square, monkeypatch):
    """PX4 SIH's velocity estimate drifts 0.32 m/s from its position's rate; the velocity loop
    flies the estimate, so each vehicle sits b / K off its target. Offline, over the last
    40 s: uncompensated, |delta| averages 0.45 m with the tracking correction's k = 1.5 (four
    real PX4 SIH vehicles, without it: 0.72 m); with the drift measured from the estimates
    and added to the targets (drift.py), under 0.12 m (the unseen push is still there)."""
    import bpe_mav.vehicle.simulate as simulate_module
    from bpe_mav.vehicle import drift

    g, mo, p0 = square
    lead = plant.command_lead_s(PX4_SIH, mo.rotation_rate_rad_s, 0.02)

    def late_mean(seed):
        run = simulate_sampled(g, mo, p0, kp=1.0, rate_hz=50.0, duration_s=100.0, response=PX4_SIH, command=POSITION,
                               lead_s=lead, drift_seed=seed)
        return float(_delta(run)[run.t_s > 60].mean())

    compensated = [late_mean(seed) for seed in (0, 1)]  # two drifts; blind to the drift, one is enough

    class Blind(drift.VelocityDrift):
        def drift(self):
            return None

        def rate(self):
            return None

    monkeypatch.setattr(simulate_module, "VelocityDrift", Blind)
    blind = [late_mean(1)]
    assert all(0.35 < b < 0.9 for b in blind), blind
    assert all(c < 0.12 for c in compensated) and max(compensated) < 0.3 * min(blind), (compensated, blind)


def test_auto_command_path():
    assert choose("auto", True) == VELOCITY and choose("auto", False) == POSITION and choose("velocity", False) == VELOCITY


def test_model_json_round_trip():
    m = ResponseModel.from_dict(PX4_SIH.to_dict())
    assert m == PX4_SIH


def test_feedback_fade_in_is_smooth_and_keeps_the_reference_flyable(configs):
    """The position path fades the bearing feedback in (command.feedback_weight): w rises from
    0 to 1 over FADE_IN_S with zero slope at both ends, the law's velocity then turns at
    under 1 m/s^2 (over 4 without), the vehicles keep 0.5 m apart (under 0.2 m without), and
    the final error stays within 0.01 m of the unfaded path's; the ideal vehicle is not faded."""
    from bpe_mav.config import load_scenario
    from bpe_mav.vehicle.command import FADE_IN_S, feedback_weight
    from bpe_mav.formation.metrics import summarize
    from bpe_mav.vehicle.response import ARDUCOPTER, command_lead_s

    w = np.array([feedback_weight(t, FADE_IN_S) for t in np.linspace(-1, FADE_IN_S + 1, 241)])
    assert w[0] == 0.0 and w[-1] == 1.0 and np.all(np.diff(w) >= 0)
    eps = 1e-4
    assert feedback_weight(eps, FADE_IN_S) < 1e-6 and 1 - feedback_weight(FADE_IN_S - eps, FADE_IN_S) < 1e-6
    assert feedback_weight(0.0, 0.0) == 1.0
    sc = load_scenario(configs / "paper_2d_square.toml")
    lead = command_lead_s(ARDUCOPTER, sc.desired.rotation_rate_rad_s, 0.02)
    out = {}
    for fade in (None, 0.0):
        run = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=1.0, rate_hz=50.0, duration_s=100.0,
                               response=ARDUCOPTER, command=POSITION, lead_s=lead, fade_in_s=fade)
        s = summarize(run.t_s, run.positions_m, run.desired_m, run.saturated)
        accel = np.linalg.norm(np.diff(run.commands_m_s[:501], axis=0), axis=-1).max() * 50.0
        out[fade] = (accel, s.min_distance_m, s.delta_norm[-1])
    assert out[None][0] < 1.0 < 4.0 < out[0.0][0]
    assert out[None][1] > 0.5 > 0.2 > out[0.0][1]
    assert abs(out[None][2] - out[0.0][2]) < 0.01 and out[None][2] < 0.03


def test_tracking_correction_takes_out_fixed_and_turning_offsets(configs):
    """command.TrackingCorrection on a vehicle that sits off its target by b + R(t) b_r (a
    fixed offset and one turning with the formation, as real ArduCopter did): the
    correction converges to -(b + R(t) b_r) at the rate 1/tau, waits for its start, answers
    a fresh error at once with -k e, and each part is clipped."""
    from bpe_mav.config import load_scenario
    from bpe_mav.vehicle.command import TRACKING_CLIP_M, TRACKING_GAIN, TRACKING_TAU_S, TrackingCorrection, tracking_gain
    from bpe_mav.formation.trajectory import rotation

    motion = load_scenario(configs / "paper_2d_square.toml").motion()
    b, b_r = np.array([0.027, -0.017]), np.array([0.012, 0.004])
    tracking = TrackingCorrection(motion, start_s=10.0, gain=0.0)  # the integrals (a vehicle answering at once: k < 1)
    dt, corr = 0.02, np.zeros(2)
    for k in range(int(round(10 * TRACKING_TAU_S / dt))):
        t = k * dt
        offset = b + rotation(motion.generator, motion.rotation_rate_rad_s * t) @ b_r
        corr = tracking.update(t, corr + offset, dt)  # the vehicle sits at target + offset: e = corr + offset
        if t < 10.0:
            assert np.all(corr == 0.0)
    assert np.abs(corr + offset).max() < 2e-4  # 10 tau after (less the start): e^-9.5 of 3 cm
    fresh = TrackingCorrection(motion, start_s=0.0)
    e = np.array([0.08, -0.05])
    # one step in: -k e, and each integral has taken dt / tau of e (the turning one through R and back)
    assert np.allclose(fresh.update(0.02, e, dt), -(TRACKING_GAIN + 2 * dt / TRACKING_TAU_S) * e)
    # the proportional part is for a drifting velocity estimate: PX4 SIH's model has one, ArduCopter's not
    assert tracking_gain(PX4_SIH.drift.rms_m_s) == TRACKING_GAIN and tracking_gain(ARDUCOPTER.drift.rms_m_s) == 0.0
    big = TrackingCorrection(motion, start_s=0.0)
    for k in range(5000):
        c = big.update(k * dt, np.array([5.0, 0.0]), dt)
    clip = TRACKING_CLIP_M + 1e-12
    assert np.abs(big.fixed).max() <= clip and np.abs(big.turning).max() <= clip and np.abs(c).max() <= 3 * clip
