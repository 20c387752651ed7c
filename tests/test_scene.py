"""The scene made of a run's records (bpe_mav/scene.py), tested on its own: the geometry of
its primitives, the colours of the bearings' ages, the metrics against their definitions,
and the scene of real firmware made from the controllers' steps alone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from foxglove_client import decoder

from bpe_mav.config import load_scenario
from bpe_mav.scene import FRESH_S, OLD_S, PALETTE, SceneState, age_rgba, arrow_orientations, replay, schema_of, topics


def read(topic: str, data: bytes):
    """A scene message's bytes decoded with its topic's schema, as a Foxglove client decodes them."""
    import base64

    (name, encoding, schema), _ = schema_of(topic)
    return decoder(name, encoding, base64.b64encode(schema).decode(), encoding)(data)


def rotate(w: float, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v rotated by the unit quaternion (u, w)."""
    return v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))


@pytest.mark.parametrize("u", [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, 0, -1), (0.3, -0.4, 0.866), (-0.999999, 0.001, 0)])
def test_a_command_arrow_points_along_the_command(u):
    u = np.asarray(u, float) / np.linalg.norm(u)
    (x, y, z, w), = arrow_orientations(u[None, :])
    assert math.isclose(x ** 2 + y ** 2 + z ** 2 + w ** 2, 1.0, rel_tol=1e-12)
    np.testing.assert_allclose(rotate(w, np.array([x, y, z]), np.array([1.0, 0, 0])), u, atol=1e-6)


def test_a_bearings_age_runs_from_green_to_red_and_none_is_grey():
    assert age_rgba(0.0)[:2] == age_rgba(FRESH_S)[:2] == (0.0, 1.0)
    mid = age_rgba((FRESH_S + OLD_S) / 2)
    assert mid[0] == pytest.approx(1.0) and mid[1] == pytest.approx(1.0)  # yellow half way
    assert age_rgba(OLD_S)[:2] == age_rgba(30.0)[:2] == (1.0, 0.0)
    grey = age_rgba(None)
    assert grey[0] == grey[1] == grey[2] and age_rgba(float("nan")) == grey
    np.testing.assert_allclose(PALETTE[0], age_rgba(FRESH_S))  # the edges' shades: from fresh to old, then none
    np.testing.assert_allclose(PALETTE[-2], age_rgba(OLD_S))
    np.testing.assert_allclose(PALETTE[-1], grey)


def _step(p, cmd, bearings):
    return {"position_m": list(p), "command_enu_m_s": list(cmd), "bearings": [{"vehicle": j, "age_s": a} for j, a in bearings]}


def test_the_scene_of_real_firmware_comes_from_the_controllers_steps():
    """No ground truth (--sitl before its telemetry is converted): each vehicle where its own
    controller last had it, its command, and each edge as old as the freshest bearing
    either end carries, aged by the time since that step."""
    sc = load_scenario("paper_2d_square")
    start = 1_000_000_000_000
    st = SceneState(sc, start)
    p0 = sc.initial_positions()
    t0 = start + 2_000_000_000
    for i in range(4):
        st.feed("/controller/step", t0 + i * 1_000_000, _step(p0[i], (0.1 * i, 0, 0), [(j + 1, 0.02) for j in range(4) if j != i][:1]), i + 1)
    assert st.ready() and st.time_ns == t0 + 3_000_000
    msgs = dict(st.messages())
    np.testing.assert_allclose(st.pos, sc.to_enu(p0))
    assert st.cmd[2].tolist() == [0.2, 0, 0]
    first_other = [next(j for j in range(4) if j != i) for i in range(4)]  # the one neighbour each step carries
    expected = []
    for i, j in sc.edges:
        ages = [0.02 + (st.time_ns - st.step_ns[a]) / 1e9 for a, b in ((i, j), (j, i)) if first_other[a] == b]
        expected.append(min(ages) if ages else np.inf)
    np.testing.assert_allclose(st.edge_ages(st.time_ns), expected)
    assert np.isinf(expected).any() and np.isfinite(expected).any()
    st.feed("/controller/step", t0 - 1, _step(p0[0] + 5, (0, 0, 0), []), 1)  # an older step, seen late: ignored
    st.messages()
    np.testing.assert_allclose(st.pos[0], sc.to_enu(p0[0]))
    assert set(msgs) == set(topics(4)) - {"/scene/log"}
    rows = msgs["/scene/vehicles"]["vehicles"]
    assert [r["command_age_s"] for r in rows] == pytest.approx([0.003, 0.002, 0.001, 0.0])


def test_with_a_simulator_recording_the_scene_waits_for_its_ground_truth():
    """A live view may read the controllers' steps before the simulator's first chunk: with
    the simulator's file among the run's, the steps make no scene, and the first scene
    puts every vehicle at the ground truth of its frame."""
    sc = load_scenario("paper_2d_square")
    start = 1_000_000_000_000
    st = SceneState(sc, start)
    st.truth_coming = True
    p0 = sc.initial_positions()
    for i in range(4):
        st.feed("/controller/step", start + 10 * i, _step(p0[i] + 0.3, (0, 0, 0), []), i + 1)
    assert not st.ready() and [t for t, _ in st.messages()] == []
    truth = sc.to_enu(p0)
    st.feed("/truth/swarm", start + 20, {"positions_m": truth.ravel().tolist(), "commands_m_s": [None] * 4})
    msgs = dict(st.messages())
    assert st.ready() and st.time_ns == start + 20
    np.testing.assert_allclose([[t.translation.x, t.translation.y, t.translation.z] for t in read("/scene/tf", msgs["/scene/tf"]).transforms], truth)


def test_the_metrics_are_the_papers_definitions():
    """|p~| and |delta| (delta = p~ less the centroid of p~ at mission time 0) and the shape
    error (p~ less its own centroid) from positions set by hand; a rigid translation
    later moves |delta| and not the shape error."""
    sc = load_scenario("paper_2d_square")
    start = 5_000_000_000
    st = SceneState(sc, start)
    desired = sc.motion().positions(0.0)
    off = np.array([[0.1, 0.0], [0.0, -0.2], [0.05, 0.05], [0.0, 0.0]])
    st.feed("/truth/swarm", start, {"positions_m": sc.to_enu(desired + off).ravel().tolist(), "commands_m_s": [None] * 4,
                                    "modes": ["OFFBOARD"] * 4, "armed": [True] * 4})
    m0 = dict(st.messages())["/scene/metrics"]
    assert m0["p_tilde_norm"] == pytest.approx(np.linalg.norm(off), abs=1e-9)
    assert m0["delta_norm"] == pytest.approx(np.linalg.norm(off - off.mean(axis=0)), abs=1e-9)
    assert m0["shape_error_m"] == pytest.approx(np.linalg.norm(off - off.mean(axis=0)), abs=1e-9)
    t = 1.0
    shift = np.array([2.0, -1.0])
    st.feed("/truth/swarm", start + 1_000_000_000, {"positions_m": sc.to_enu(sc.motion().positions(t) + off + shift).ravel().tolist()})
    m1 = dict(st.messages())["/scene/metrics"]
    assert m1["shape_error_m"] == pytest.approx(m0["shape_error_m"], abs=1e-9)
    assert m1["delta_norm"] == pytest.approx(np.linalg.norm(off - off.mean(axis=0) + shift), abs=1e-9)
    p = sc.to_enu(sc.motion().positions(t) + off + shift)
    assert m1["min_distance_m"] == pytest.approx(min(np.linalg.norm(p[a] - p[b]) for a in range(4) for b in range(a + 1, 4)), abs=1e-9)


def test_a_replay_gives_a_scene_every_twentieth_of_a_second_of_flight_once_its_instant_is_complete():
    sc = load_scenario("paper_2d_square")
    pos = sc.to_enu(sc.initial_positions()).ravel().tolist()
    frames = [("/truth/swarm", k * 20_000_000, {"positions_m": pos, "commands_m_s": [[1.0, 0.0, 0.0]] * 4}, None)
              for k in range(51)]  # 1 s at 50 Hz
    steps = [("/controller/step", k * 20_000_000, _step(sc.initial_positions()[0], (1, 0, 0), []), 1) for k in range(51)]
    records = sorted(frames + steps, key=lambda r: r[1])
    emitted = []
    replay(sc, 0, records, lambda ns, msgs: emitted.append((ns, dict(msgs))))
    # the first frame at or after each 50 ms: every frame's every record in, and 20 a second
    assert [ns for ns, _ in emitted] == sorted({min(f for f in range(0, 1_000_000_001, 20_000_000) if f >= k * 50_000_000) for k in range(21)})
    assert len(emitted) == 21
    swarm = read("/scene/swarm", emitted[3][1]["/scene/swarm"])
    ent = {e.id: e for e in swarm.entities}
    v1 = ent["vehicle_1"]  # drawn in its own frame, which it follows: at the frame's origin
    assert v1.frame_id == "vehicle_1" and v1.frame_locked and len(v1.spheres) == 1 and v1.texts[0].text == "1"
    arrows = ent["commands"].arrows  # 1 m/s east from each vehicle
    assert ent["commands"].frame_id == "world" and len(arrows) == 4
    assert all(a.shaft_length + a.head_length == pytest.approx(1.0) for a in arrows)
    np.testing.assert_allclose([[a.pose.position.x, a.pose.position.y, a.pose.position.z] for a in arrows], np.reshape(pos, (4, 3)))
    assert all((a.pose.orientation.x, a.pose.orientation.y, a.pose.orientation.z, a.pose.orientation.w) == (0, 0, 0, 1) for a in arrows)


@pytest.mark.parametrize("ns", [0, 5, 1_797_928_981_000_000_000, 1_797_928_981_100_000_000, 1_797_928_981_180_000_007, 999_999_999])
def test_a_template_gives_the_bytes_the_sdk_gives_for_the_same_values(ns):
    """Several messages of many doubles (zeros, negatives, a NaN among them) and a timestamp
    in each: every shape of the timestamp's encoding decodes to what foxglove-sdk's own
    encoding of the same values decodes to."""
    from foxglove.messages import FrameTransform, FrameTransforms, LocationFix, Quaternion, Timestamp, Vector3

    from bpe_mav.wire import Template

    def build(v, stamp):
        tf = FrameTransforms(transforms=[FrameTransform(timestamp=stamp, parent_frame_id="world", child_frame_id=f"vehicle_{i + 1}",
                                                        translation=Vector3(x=v[3 * i], y=v[3 * i + 1], z=v[3 * i + 2]),
                                                        rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)) for i in range(12)])
        return [tf] + [LocationFix(timestamp=stamp, frame_id=f"vehicle_{i + 1}", latitude=v[36 + i], longitude=1.5, altitude=v[48 + i])
                       for i in range(12)]

    values = np.random.default_rng(ns % 1000).normal(scale=100.0, size=60)
    values[[0, 7, 40]] = 0.0
    values[5] = -0.0
    t = Template(build, 60)
    got = t.fill(values, ns)
    want = [m.encode() for m in build(values.tolist(), Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000))]
    assert len(got) == len(want) == 13
    for topic, g, w in zip(["/scene/tf"] + ["/scene/fixes"] * 12, got, want):
        assert _numbers(read(topic, g)) == _numbers(read(topic, w))  # (-0.0 kept here, left out by the SDK: equal as numbers)


def _numbers(message) -> list:
    """Every field of a decoded message, depth first, defaults included (proto3 leaves them out)."""
    out: list = []
    for f in message.DESCRIPTOR.fields:
        v = getattr(message, f.name)
        if f.type == f.TYPE_MESSAGE:
            out += [_numbers(x) for x in v] if f.is_repeated else [_numbers(v)]
        else:
            out.append((f.name, list(v) if f.is_repeated else v))
    return out


def test_a_picked_step_reads_the_same_fields_as_the_whole_decode():
    from bpe_mav.record.schemas import STEP, SWARM_STATE

    step = {"t_s": 1.5, "time_boot_ms": 7, "position_m": [1.0, 2.0, 3.0], "desired_position_m": [1.0, 2.0, 3.0],
            "feedforward_m_s": [0.0, 0.0, 0.0], "command_enu_m_s": [0.1, 0.2, 0.3], "saturated": True, "command_lead_s": 0.1,
            "target_enu_m": None, "response_lead_s": 0.2, "sigma_m": [1.0, 2.0, 3.0], "tracking_m": None,
            "velocity_drift_enu_m_s": [0.0, 1.0, 2.0], "bearing_vehicle": [2, 3], "bearing_g": [1.0, 0, 0, 0, 1.0, 0],
            "bearing_age_s": [0.01, 0.02], "stale": [4]}
    data = STEP.encode(step)
    whole = STEP.decode(data)
    for names in [("bearing_vehicle", "bearing_age_s"), ("position_m", "command_enu_m_s", "bearing_age_s"), ("stale",), ("t_s",),
                  ("saturated", "sigma_m"), ("bearings",)]:
        got = STEP.pick(names)(data)
        assert all(got[k] == whole[k] for k in names), names
    truth = {"t_s": 0.0, "time_boot_ms": 0, "positions_m": [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], "velocities_m_s": [[0.0] * 3] * 2,
             "commands_m_s": [None, [0.5, 0.0, 0.0]], "armed": [True, False], "modes": ["OFFBOARD", "HOLD"]}
    got = SWARM_STATE.pick(("positions_m", "commands_m_s", "armed", "modes"))(SWARM_STATE.encode(truth))
    np.testing.assert_array_equal(got["positions_m"], [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])  # rows as numpy, NaN rows kept
    assert np.isnan(got["commands_m_s"][0]).all() and got["commands_m_s"][1].tolist() == [0.5, 0.0, 0.0]
    assert list(got["armed"]) == [True, False] and got["modes"] == ["OFFBOARD", "HOLD"]


def test_beyond_sixteen_vehicles_the_map_is_one_location_fixes_of_them_all():
    from bpe_mav.mavlink.frames import GeodeticOrigin, enu_to_geodetic
    from bpe_mav.scenario import grid_scenario_toml, parse_scenario

    sc = parse_scenario(grid_scenario_toml(20, rate_hz=20.0), "grid_20")
    st = SceneState(sc, 0)
    pos = sc.to_enu(sc.initial_positions())
    st.feed("/truth/swarm", 3_000_000_000, {"positions_m": pos.ravel().tolist(), "commands_m_s": [None] * 20})
    msgs = st.messages()
    assert [t for t, _ in msgs if "fix" in t] == ["/scene/fixes"] and "/scene/fixes" in topics(20)
    fixes = read("/scene/fixes", dict(msgs)["/scene/fixes"]).fixes
    lat, lon, alt = enu_to_geodetic(pos, GeodeticOrigin(sc.site.origin_lat_deg, sc.site.origin_lon_deg, sc.site.origin_alt_m))
    assert [f.frame_id for f in fixes] == [f"vehicle_{i + 1}" for i in range(20)]
    np.testing.assert_allclose([[f.latitude, f.longitude, f.altitude] for f in fixes], np.column_stack([lat, lon, alt]), atol=1e-9)
    assert all(f.timestamp.seconds == 3 and f.timestamp.nanos == 0 for f in fixes)
