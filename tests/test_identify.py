"""`bpe-mav identify` on the recordings of real ArduCopter and PX4 SITL flights
(tests/data, trimmed from the project's autopilot flights) and on a synthetic log of
known response, written as real MAVLink bytes."""

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from bpe_mav.vehicle.drift import DriftModel, DriftProcess
from bpe_mav.config import load_response
from bpe_mav.vehicle.response import ARDUCOPTER, PX4_SIH, Response, simulate
from bpe_mav.identify import identify, read_tracks, response_model, target_kind
from bpe_mav.mavlink.codec import mavlink
from conftest import bpe_mav

DATA = Path(__file__).parent / "data"

pytestmark = pytest.mark.xdist_group("identify")  # one worker: the module's fits (about 10 s each) are made once

# the identification flights' segments (vehicle boot seconds) and the figures their
# READMEs give for them: first-order velocity fits, delay d and lag tau (s)
ARDUCOPTER_SEGMENTS = {
    "vel_steps": ((58.04, 82.02), 0.279, 0.431),
    "vel_circle": ((82.04, 112.01), 0.178, 0.375),
    "posvel_circle": ((112.04, 142.01), 0.159, 0.027),
    "posvelacc_circle": ((142.04, 172.01), 0.000, 0.066),
}
PX4_SEGMENTS = {
    "vel_steps": ((41.30, 65.29), 0.000, 1.064),
    "vel_circle": ((65.31, 95.28), 0.000, 1.330),
    "posvel_circle": ((95.31, 125.29), 0.373, 0.052),
    "posvelacc_circle": ((125.31, 155.29), 0.104, 0.772),
}


@pytest.fixture(scope="module")
def flights():
    return {name: read_tracks([DATA / f"{name}.tlog.gz"]) for name in ("ardupilot-response", "px4-response")}


@pytest.mark.parametrize("flight,segments", [("ardupilot-response", ARDUCOPTER_SEGMENTS), ("px4-response", PX4_SEGMENTS)])
def test_each_kind_of_target_gives_the_figures_of_the_identification_flights(flights, flight, segments):
    tracks = flights[flight]
    for name, (window, d, tau) in segments.items():
        fits = identify(tracks, window=window)
        assert len(fits) == 1, name
        f = fits[0]
        assert f.kind == {"vel": "velocity", "posvel": "posvel", "posvelacc": "posvelacc"}[name.split("_")[0]]
        r = f.velocity.response
        assert r.delay_s == pytest.approx(d, abs=0.015), name
        assert r.tau_s == pytest.approx(tau, abs=0.015, rel=0.03), name
        if f.kind != "velocity":
            assert f.cascade is not None


@pytest.fixture(scope="module")
def formations():
    """(tracks, fits) of the two four-vehicle formation flights."""
    out = {}
    for name in ("ardupilot-airborne", "px4-sih"):
        tracks = read_tracks([DATA / f"{name}.tlog.gz"])
        out[name] = (tracks, identify(tracks))
    return out


def test_formation_flights_give_the_figures_of_the_failure(formations):
    """ArduCopter: delay 0.12-0.24 s, lag 0.35-0.45 s on every vehicle (GLOBAL_POSITION_INT
    velocities, commands of the project's controller); PX4 SIH: lag 1.05-1.45 s."""
    ac = formations["ardupilot-airborne"][1]
    assert sorted(f.sysid for f in ac) == [1, 2, 3, 4]
    for f in ac:
        assert f.kind == "velocity" and f.source == "GLOBAL_POSITION_INT"
        assert 0.12 <= f.velocity.response.delay_s <= 0.24 and 0.35 <= f.velocity.response.tau_s <= 0.45, f.to_dict()
    px4 = formations["px4-sih"][1]
    assert sorted(f.sysid for f in px4) == [1, 2, 3, 4]
    for f in px4:
        assert 1.05 <= f.velocity.response.tau_s <= 1.45 and f.velocity.response.delay_s < 0.05, f.to_dict()


@pytest.fixture(scope="module")
def px4_formation():
    """(tracks, fits) of PX4's formation flight with position targets."""
    tracks = read_tracks([DATA / "px4-formation.tlog.gz"])
    return tracks, identify(tracks)


@pytest.fixture(scope="module")
def ardupilot_flight(flights):
    """(tracks, fits) of ArduCopter's identification flight."""
    return flights["ardupilot-response"], identify(flights["ardupilot-response"])


def test_the_shipped_models_are_what_identify_gives_on_the_recordings(formations, ardupilot_flight, px4_formation):
    """ARDUCOPTER and PX4_SIH (vehicle/response.py): velocity targets from the velocity-only
    formation flights (median over the vehicles); targets with a position from ArduCopter's
    identification flight and from PX4's formation flight with position targets (its 30 s
    identification segment leaves the cascade ill-determined: delay 0.17 s, gamma 0.41)."""
    for formation, flight, model in (("ardupilot-airborne", ardupilot_flight, ARDUCOPTER), ("px4-sih", px4_formation, PX4_SIH)):
        vel = response_model(*formations[formation]).velocity
        fitted = response_model(*flight)
        for got, shipped in ((vel, model.velocity), (fitted.position, model.position)):
            for k, v in shipped.to_dict().items():
                assert got.to_dict()[k] == pytest.approx(v, abs=2e-3), (model.name, k)
    drift = response_model(*px4_formation).drift
    assert drift.rms_m_s == pytest.approx(PX4_SIH.drift.rms_m_s, abs=2e-3)
    assert drift.time_constant_s == pytest.approx(PX4_SIH.drift.time_constant_s, abs=2e-3)
    assert drift.gain == pytest.approx(PX4_SIH.drift.gain, abs=2e-3)
    assert drift.lag_s == pytest.approx(PX4_SIH.drift.lag_s, abs=2e-3)
    assert drift.unseen_rms_m_s == pytest.approx(PX4_SIH.drift.unseen_rms_m_s, abs=2e-3)
    assert response_model(*ardupilot_flight).drift.rms_m_s == 0.0


def test_the_velocity_estimate_drift_of_each_autopilot(ardupilot_flight, px4_formation):
    """PX4 SIH's velocity estimate drifts 0.3 m/s RMS from its position's rate, on every one of
    four vehicles; ArduCopter's, under 0.03 m/s (vehicle/drift.py). With the drift taken out,
    PX4's cascade has the position gain of its parameters (MPC_XY_P = 0.95) and leaves 8-9 cm
    unexplained; before, the fit put K at 0.07 /s and left 24 cm."""
    fits = px4_formation[1]
    assert sorted(f.sysid for f in fits) == [1, 2, 3, 4]
    for f in fits:
        assert 0.28 <= f.drift_rms_m_s <= 0.35 and 1.3 <= f.drift_time_constant_s <= 2.0, f.to_dict()
        assert 0.6 <= f.cascade.response.position_gain_per_s <= 1.0 and f.cascade.residual < 0.1, f.to_dict()
    for f in ardupilot_flight[1]:
        assert f.drift_rms_m_s < 0.03, f.to_dict()


def test_target_kinds_by_type_mask():
    assert target_kind(0x0DC7) == "velocity" and target_kind(0x0DC0) == "posvel"
    assert target_kind(0x0C00) == "posvelacc" and target_kind(0x0DF8) == "position"


def _synthetic_tlog(path: Path, velocity: Response, position: Response, drift: DriftModel | None = None,
                    circle_s: float = 30.0) -> None:
    """A vehicle of known response: velocity steps then a circle of full targets, 50 Hz
    commands and LOCAL_POSITION_NED at 50 Hz, as a tlog of real frames. ``drift``: over the
    circle, the velocity estimate reads b more than the velocity, and the position moves
    at the demand less the push: gain x b of lag_s before and the unseen part (vehicle/drift.py)."""
    dt = 0.02
    t = np.arange(0.0, 30.0 + circle_s, dt)
    targets = np.zeros((len(t), 3, 2))
    steps = t < 30
    targets[steps, 1, 0] = np.where((t[steps] // 4) % 2 == 0, 1.0, 0.0)
    targets[steps, 1, 1] = np.where((t[steps] // 6) % 2 == 0, -0.5, 0.5)
    w, tc = 0.5236, t[~steps] - 30
    targets[~steps, 0] = np.column_stack([np.cos(w * tc), np.sin(w * tc)]) + [5.0, 0.0]
    targets[~steps, 1] = w * np.column_stack([-np.sin(w * tc), np.cos(w * tc)])
    targets[~steps, 2] = -w * w * np.column_stack([np.cos(w * tc), np.sin(w * tc)])
    b, push = np.zeros((len(t), 2)), np.zeros((len(t), 2))
    if drift is not None:
        process = DriftProcess(drift, 1, seed=3)
        for k in np.flatnonzero(~steps):
            shown, pushed = process.step(dt)
            b[k], push[k] = shown[0], pushed[0]
    flown = targets.copy()  # a target sent at t acts from t + delay, pushed by what pushes then
    flown[:, 1] -= np.stack([np.interp(t + position.delay_s, t, push[:, k]) for k in range(2)], axis=1)
    g1, p1, v1 = simulate(velocity, False, t[steps], targets[steps], 0.0, 30.0 - dt, np.zeros(2), np.zeros(2), 0.005)
    g2, p2, v2 = simulate(position, True, t, flown, 30.0, t[-1] + dt, p1[-1], v1[-1], 0.005)
    g, p, v = np.concatenate([g1, g2]), np.concatenate([p1, p2]), np.concatenate([v1, v2])
    v = v + np.stack([np.interp(g, t, b[:, k]) for k in range(2)], axis=1)  # what the estimate reads
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    records = []
    for k, tk in enumerate(t):
        mask = 0x0DC7 if tk < 30 else 0x0C00
        r, u, a = targets[k]
        msg = mavlink.MAVLink_set_position_target_local_ned_message(int(round(tk * 1000)), 1, 1, 1, mask, r[0], r[1], -10.0,
                                                                     u[0], u[1], 0.0, a[0], a[1], 0.0, 0.0, 0.0)
        records.append((tk, msg.pack(gcs)))
        i = min(int(round(tk / 0.005)), len(g) - 1)
        pos = mavlink.MAVLink_local_position_ned_message(int(round(g[i] * 1000)), p[i, 0], p[i, 1], -10.0, v[i, 0], v[i, 1], 0.0)
        records.append((tk + 0.001, pos.pack(ap)))
    with open(path, "wb") as f:
        for tk, frame in records:
            f.write(struct.pack(">Q", int(1.7e15 + tk * 1e6)) + bytes(frame))


def test_identify_recovers_a_known_response_from_real_bytes(tmp_path):
    velocity = Response(delay_s=0.2, tau_s=0.45, position_gain_per_s=0.0)
    position = Response(delay_s=0.06, tau_s=0.5, position_gain_per_s=0.9, accel_gain=0.85)
    log = tmp_path / "known.tlog"
    _synthetic_tlog(log, velocity, position)
    proc = bpe_mav("identify", str(log), "--json", str(tmp_path / "fits.json"), "--model", str(tmp_path / "model.json"))
    assert "velocity only" in proc.stdout and "position + velocity + acceleration" in proc.stdout
    fits = json.loads((tmp_path / "fits.json").read_text())["segments"]
    assert [f["kind"] for f in fits] == ["velocity", "posvelacc"]
    assert fits[0]["velocity"]["delay_s"] == pytest.approx(0.2, abs=0.01)
    assert fits[0]["velocity"]["tau_s"] == pytest.approx(0.45, rel=0.03)
    model = load_response(tmp_path / "model.json")
    assert model.velocity.delay_s == pytest.approx(0.2, abs=0.01)
    got = model.position
    assert got.delay_s == pytest.approx(0.06, abs=0.01) and got.accel_gain == pytest.approx(0.85, abs=0.05)
    assert got.tau_s == pytest.approx(0.5, rel=0.1) and got.position_gain_per_s == pytest.approx(0.9, rel=0.1)


def _identified(tmp_path, drift: DriftModel):
    """The model identify fits on a synthetic flight with ``drift``: velocity steps, then 90 s
    of a circle of full targets (shorter, the drift's lag and the cascade's delay trade)."""
    velocity = Response(delay_s=0.2, tau_s=0.45, position_gain_per_s=0.0)
    position = Response(delay_s=0.06, tau_s=0.5, position_gain_per_s=0.9, accel_gain=0.85)
    log = tmp_path / "drifting.tlog"
    _synthetic_tlog(log, velocity, position, drift, circle_s=90.0)
    bpe_mav("identify", str(log), "--model", str(tmp_path / "model.json"))
    return load_response(tmp_path / "model.json")


def test_identify_recovers_how_much_of_the_drift_moves_the_vehicle_and_when(tmp_path):
    """A vehicle whose position follows the demand less 1.3 b of 0.3 s before while its
    estimates disagree by b (PX4 SIH: gain 1.1-1.2, lag 0.16-0.2 s): the model gets the gain,
    the lag and the drift's size, no unseen push to speak of, and the cascade its delay and
    feedforward as without a drift."""
    model = _identified(tmp_path, DriftModel(rms_m_s=0.3, time_constant_s=1.6, gain=1.3, lag_s=0.3))
    assert model.drift.gain == pytest.approx(1.3, abs=0.05)
    assert model.drift.lag_s == pytest.approx(0.3, abs=0.05)
    assert model.drift.unseen_rms_m_s < 0.02
    assert 0.1 <= model.drift.rms_m_s <= 0.35  # the median of the two segments', the first without
    got = model.position
    assert got.delay_s == pytest.approx(0.06, abs=0.02) and got.accel_gain == pytest.approx(0.85, abs=0.1)


def test_identify_measures_the_push_that_no_estimate_shows(tmp_path):
    """The same vehicle pushed besides by 0.08 m/s RMS that its estimates do not show (PX4
    SIH: 0.078-0.081 m/s): identify measures it, and still finds the drift's gain and lag."""
    model = _identified(tmp_path, DriftModel(rms_m_s=0.3, time_constant_s=1.6, gain=1.3, lag_s=0.3, unseen_rms_m_s=0.08))
    assert model.drift.unseen_rms_m_s == pytest.approx(0.08, rel=0.2)
    assert model.drift.gain == pytest.approx(1.3, abs=0.1) and model.drift.lag_s == pytest.approx(0.3, abs=0.1)


def test_a_hold_is_not_fitted():
    """A stretch of constant commands (a vehicle held before mission start) says nothing of
    the response; fitting it gave a 10 s lag at the search's bound."""
    from bpe_mav.identify import Track

    tr = Track()
    for k in range(1000):
        tr.cmd_t.append(k * 0.02)
        tr.cmd_mask.append(0x0DC7)
        tr.cmd.append((0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        tr.local_t.append(k * 0.02 + 0.01)
        tr.local.append((0.0, 0.0, 0.001 * (k % 3), 0.0))
    assert identify({1: tr}) == []


def test_identify_says_what_is_missing_in_one_line(tmp_path):
    log = tmp_path / "telemetry_only.tlog"
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    with open(log, "wb") as f:
        for k in range(100):
            f.write(struct.pack(">Q", 10**15 + k * 20000) + bytes(mavlink.MAVLink_local_position_ned_message(k * 20, 0, 0, 0, 0, 0, 0).pack(ap)))
    proc = bpe_mav("identify", str(log), check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1 and "no SET_POSITION_TARGET_LOCAL_NED" in proc.stderr
    proc = bpe_mav("identify", str(tmp_path / "absent.tlog"), check=False)
    assert proc.returncode == 2 and "no such log" in proc.stderr
    proc = bpe_mav("identify", str(DATA / "ardupilot-response.tlog.gz"), "--window", "a:b", check=False)
    assert proc.returncode == 2 and "--window" in proc.stderr
