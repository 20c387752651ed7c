"""The controller's small parts, each with plain inputs and outputs: pacing, the
separation monitor, the neighbours' clock offsets, the bring-up, the relay policy."""

import collections

import numpy as np
import pytest

from bpe_mav.controller.clocks import ClockOffsets
from bpe_mav.controller.pacing import PaceRecord
from bpe_mav.controller.separation import SeparationMonitor


def test_lockstep_waits_for_a_neighbour_in_pace_99_of_100_steps():
    pace = PaceRecord((4,))
    for _ in range(100):
        pace.add(4, True)
    assert pace.waited_in_lockstep(4, here=True) and not pace.waited_in_lockstep(4, here=False)
    pace.add(4, False)  # 99 of the last 100
    assert pace.waited_in_lockstep(4, here=True)
    pace.add(4, False)  # 98: over a lossy link it would only stall the swarm
    assert not pace.waited_in_lockstep(4, here=True)
    for _ in range(98):
        pace.add(4, True)
    assert not pace.waited_in_lockstep(4, here=True)  # both misses still in the record
    pace.add(4, True)  # one left: 99 of 100
    assert pace.waited_in_lockstep(4, here=True) and pace.count[4] == 99
    young = PaceRecord((1,))
    assert young.waited_in_lockstep(1, here=True)  # nothing known yet: wait
    young.add(1, True)
    young.add(1, False)  # a lost datagram: not waited for again until 99 of 100 steps are in pace
    assert not young.waited_in_lockstep(1, here=True)
    for _ in range(97):
        young.add(1, True)
    assert not young.waited_in_lockstep(1, here=True)  # 98 of 99
    young.add(1, True)
    assert young.waited_in_lockstep(1, here=True)  # 99 of 100


def test_real_time_waits_for_a_neighbour_in_pace_from_the_start_or_90_of_100_steps():
    pace = PaceRecord((2,))
    assert pace.waited_in_real_time(2)  # nothing known yet: wait
    for ok in (True, True, False):
        pace.add(2, ok)
    assert not pace.waited_in_real_time(2)  # late within its first steps (a SITL instance): not waited for
    for _ in range(6):
        pace.add(2, True)
    assert not pace.waited_in_real_time(2)  # 8 of 9
    pace.add(2, True)
    assert pace.waited_in_real_time(2)  # 9 of 10
    for k in range(90):
        pace.add(2, k % 10 != 0)  # a busy machine: late one step in ten
    assert pace.count[2] == 90 and pace.waited_in_real_time(2)
    pace.add(2, False)
    assert pace.count[2] == 89 and not pace.waited_in_real_time(2)


def test_separation_breach_is_reported_once_and_restored_once():
    mon = SeparationMonitor(1.0, timeout_s=0.5)
    p = np.zeros(2)
    assert mon.check(p, 10.0, [(1, 10.0, np.array([2.0, 0.0])), (2, 10.0, np.array([0.0, 0.6]))]) == ([(2, 0.6)], [])
    assert mon.check(p, 10.02, [(2, 10.02, np.array([0.0, 0.5]))]) == ([], [])  # still breached: not again
    assert mon.check(p, 10.04, [(2, 9.0, np.array([0.0, 3.0]))]) == ([], [])  # a position 1 s old is not judged
    assert mon.check(p, 10.06, [(2, 10.06, np.array([0.0, 1.0])), (3, None, None)]) == ([], [(2, 1.0)])
    assert mon.check(p, 10.08, [(2, 10.08, np.array([0.0, 0.9]))]) == ([(2, pytest.approx(0.9))], [])
    assert mon.breached == {2}


def test_a_clock_0_7_s_ahead_is_estimated_by_the_median_and_reported_once():
    clocks = ClockOffsets((1, 2))
    rng = np.random.default_rng(3)
    reports = []
    for k in range(200):
        now = 0.02 * k
        latency = rng.uniform(0.001, 0.009)
        for j, ahead in ((1, 0.7), (2, 0.03)):  # vehicle 2 agrees to within 0.1 s: left as it is
            r = clocks.sample(j, now + ahead - latency, now, (5_000_000, 5_000_000 + int(ahead * 1e6)))
            if r is not None:
                reports.append((k, j, r))
    assert clocks.offset_s[1] == pytest.approx(0.695, abs=0.003) and clocks.offset_s.get(2, 0.0) == 0.0
    assert [(k, j) for k, j, _ in reports] == [(19, 1)]  # after 20 samples, once
    # the neighbour's clock jumps by 2 s (its GPS fix): samples start afresh on the new basis
    for k in range(200, 219):
        assert clocks.sample(1, 0.02 * k + 2.7, 0.02 * k, (5_000_000, 7_700_000)) is None
    assert clocks.offset_s[1] == pytest.approx(0.695, abs=0.003)  # 19 new samples: no estimate yet
    assert clocks.sample(1, 0.02 * 219 + 2.7, 0.02 * 219, (5_000_000, 7_700_000)) == pytest.approx(2.7)
    assert clocks.offset_s[1] == pytest.approx(2.7)


def test_the_clock_offset_is_estimated_every_tenth_arrival_also_once_the_window_is_full():
    """After 100 arrivals 0.7 s ahead, the latency grows to 1.5 s: the median of the last 50
    turns at the 26th such arrival (the 126th), the estimate at the next tenth (the 130th)."""
    clocks = ClockOffsets((1,))
    reports = {}
    for k in range(200):
        ahead = 0.7 if k < 100 else 1.5
        r = clocks.sample(1, 0.02 * k + ahead, 0.02 * k, (5_000_000, 5_700_000))
        if r is not None:
            reports[k + 1] = round(r, 3)
    assert reports == {20: 0.7, 130: 1.5}


def _state(mode, armed, rel=0.0, z=0.0, vz=0.0):
    from bpe_mav.controller.bringup import VehicleState

    return VehicleState(mode, armed, rel, z, vz)


def test_ardupilot_bring_up_sends_guided_arm_takeoff_then_waits_for_the_takeoff_to_settle():
    from bpe_mav.controller.bringup import BringUp
    from bpe_mav.mavlink.autopilot import ARDUPILOT, ARDUPILOT_MODES

    up = BringUp(ARDUPILOT, altitude_m=10.0, arm_timeout_s=120.0, takeoff=True)
    stab, guided = ARDUPILOT_MODES["STABILIZE"], ARDUPILOT_MODES["GUIDED"]
    assert up.step(0.0, _state(stab, False), {}) == ([], "engage")
    up.entered("engage", 0.0)
    cmds, phase = up.step(0.0, _state(stab, False), {})
    assert [(c.command, c.params) for c in cmds] == [(176, (1.0, 4.0, 0.0))] and phase is None  # GUIDED
    assert up.step(0.5, _state(guided, False), {}) == ([], None)  # a request a second at most
    cmds, _ = up.step(1.0, _state(guided, False), {})
    assert [(c.command, c.params) for c in cmds] == [(400, (1.0,))]  # arm
    cmds, phase = up.step(2.0, _state(guided, True), {})
    assert [c.command for c in cmds] == [22] and cmds[0].params[6] == 10.0 and phase == "takeoff"
    up.entered("takeoff", 2.0)
    # climbing, then at the altitude: nothing, and fly only after a second settled there
    assert up.step(5.0, _state(guided, True, rel=5.0, z=5.0, vz=1.5), {}) == ([], None)
    assert up.step(8.7, _state(guided, True, rel=9.9, z=9.9, vz=0.0), {}) == ([], None)
    assert up.step(9.69, _state(guided, True, rel=9.9, z=9.9, vz=0.0), {}) == ([], None)
    assert up.step(9.7, _state(guided, True, rel=9.9, z=9.9, vz=0.0), {}) == ([], "fly")


def test_ardupilot_takeoff_that_did_not_start_is_asked_again_every_3_s():
    from bpe_mav.controller.bringup import BringUp
    from bpe_mav.mavlink.autopilot import ARDUPILOT, ARDUPILOT_MODES

    up = BringUp(ARDUPILOT, altitude_m=10.0, arm_timeout_s=120.0, takeoff=True)
    up.entered("takeoff", 10.0)
    up.last_request = 10.0
    guided = ARDUPILOT_MODES["GUIDED"]
    asked = [t for t in (11.0, 12.0, 13.0, 13.1, 15.0, 16.2, 16.3) if up.step(t, _state(guided, True), {})[0]]
    assert asked == [13.1, 16.2]
    assert up.step(17.0, _state(guided, False), {}) == ([], "engage")  # disarmed meanwhile: engage again


def test_px4_bring_up_lets_setpoints_flow_first_then_offboard_arm_and_climb():
    from bpe_mav.controller.bringup import BringUp, BringUpError
    from bpe_mav.mavlink.autopilot import PX4, PX4_MODES

    up = BringUp(PX4, altitude_m=10.0, arm_timeout_s=30.0, takeoff=True)
    loiter, offboard = PX4_MODES["AUTO.LOITER"], PX4_MODES["OFFBOARD"]
    up.entered("engage", 100.0)
    assert up.step(100.59, _state(loiter, False), {}) == ([], None)  # 0.6 s of setpoints before OFFBOARD
    cmds, _ = up.step(100.61, _state(loiter, False), {})
    assert [(c.command, c.params) for c in cmds] == [(176, (1.0, 6.0, 0.0))]
    cmds, _ = up.step(101.61, _state(offboard, False), {})
    assert [c.command for c in cmds] == [400]
    assert up.step(102.61, _state(offboard, True), {}) == ([], "climb")
    up.entered("climb", 102.6)
    assert up.step(105.0, _state(offboard, True, rel=9.6, z=9.6), {}) == ([], None)
    assert up.step(105.1, _state(offboard, True, rel=9.7, z=9.7), {}) == ([], "fly")
    late = BringUp(PX4, altitude_m=10.0, arm_timeout_s=30.0, takeoff=True)
    late.entered("engage", 0.0)
    with pytest.raises(BringUpError, match="could not switch to OFFBOARD and arm within 30 s .last ACK results {400: 1}"):
        late.step(30.01, _state(offboard, False), {400: 1})


def test_a_vehicle_flying_offboard_is_flown_as_it_is_and_no_takeoff_leaves_the_others_alone():
    from bpe_mav.controller.bringup import BringUp
    from bpe_mav.mavlink.autopilot import PX4, PX4_MODES

    up = BringUp(PX4, altitude_m=10.0, arm_timeout_s=30.0, takeoff=False)
    assert up.step(0.0, _state(PX4_MODES["OFFBOARD"], True, rel=10.0, z=10.0), {}) == ([], "fly")
    assert up.step(0.0, _state(PX4_MODES["AUTO.LOITER"], True, rel=10.0, z=10.0), {}) == ([], "passive")


def test_relay_policy_passes_its_own_vehicle_at_the_control_rate_in_real_time_and_all_in_lockstep():
    from bpe_mav.controller.relay import RelayPolicy
    from bpe_mav.mavlink.codec import Codec, mavlink

    own, other = Codec(3, 1), Codec(4, 1)
    rx = Codec(200, 0)

    def frame(boot_ms):
        msgs = [mavlink.MAVLink_global_position_int_message(boot_ms, 0, 0, 0, 0, 0, 0, 0, 0),
                mavlink.MAVLink_local_position_ned_message(boot_ms, 0, 0, 0, 0, 0, 0),
                mavlink.MAVLink_attitude_message(boot_ms, 0, 0, 0, 0, 0, 0)]
        data = b"".join(own.encode(m) for m in msgs) + other.encode(msgs[0])  # another vehicle's position too
        if boot_ms % 1000 == 0:
            data += own.encode(mavlink.MAVLink_system_time_message(1_800_000_000_000_000 + boot_ms * 1000, boot_ms))
        return rx.decode(data)

    real_time = RelayPolicy(3, 50.0, lockstep=False)  # 20 Hz control, 50 Hz positions
    lockstep = RelayPolicy(3, 50.0, lockstep=True)
    sent_rt, sent_ls = [], []
    for k in range(100):  # 2 s
        msgs = frame(1000 + 20 * k)
        sent_rt += real_time.select(msgs)
        sent_ls += lockstep.select(msgs)
    kinds = lambda sent: collections.Counter(m.get_type() for m in sent)  # noqa: E731
    assert kinds(sent_rt) == {"GLOBAL_POSITION_INT": 40, "LOCAL_POSITION_NED": 40, "SYSTEM_TIME": 2}  # 20 Hz; the time always
    assert kinds(sent_ls) == {"GLOBAL_POSITION_INT": 100, "LOCAL_POSITION_NED": 100, "SYSTEM_TIME": 2}
    assert {m.get_srcSystem() for m in sent_rt + sent_ls} == {3}  # never another vehicle's, never its attitude


def _square():
    from bpe_mav.config import load_scenario
    from conftest import CONFIGS

    return load_scenario(CONFIGS / "paper_2d_square.toml")


def _bearing(index, p_i, p_j, t_neighbour, t_own):
    from bpe_mav.controller.neighbours import Bearing

    rel = np.asarray(p_j, float) - np.asarray(p_i, float)
    return Bearing(index, rel / np.linalg.norm(rel), t_neighbour, t_own, min(t_neighbour, t_own))


def test_the_law_step_is_the_stacked_law_of_the_same_instant_plus_the_exact_increment():
    """Agent 2 of the paper's square at t = 7.3 s, its neighbours' positions of the same
    instant: the velocity is row 2 of the stacked law (eq. ui) with p*_ij(t), its
    feedforward the exact increment of p*_2 over the period; at the desired formation
    itself the feedback vanishes and the velocity is the feedforward."""
    from bpe_mav.controller.law import Law
    from bpe_mav.formation.bearing import bearings, edge_vectors
    from bpe_mav.formation.control import formation_velocity

    sc = _square()
    graph, motion, dt, t = sc.graph(), sc.motion(), 0.02, 7.3
    law = Law(motion, 1, kp=1.0, dt_s=dt)
    rng = np.random.default_rng(3)
    p = motion.positions(t) + rng.normal(0.0, 0.4, (4, 2))
    step = law.step(t, [_bearing(j, p[1], p[j], t, t) for j in graph.neighbours(1)])
    ff = (motion.positions(t + dt)[1] - motion.positions(t)[1]) / dt
    stacked = formation_velocity(4, graph.tails, graph.heads, bearings(p, graph.tails, graph.heads),
                                 edge_vectors(motion.positions(t), graph.tails, graph.heads), np.tile(ff, (4, 1)), kp=1.0)
    assert np.allclose(step.feedforward, ff, atol=1e-12) and np.allclose(step.velocity, stacked[1], atol=1e-12)
    assert not step.saturated and np.allclose(step.desired, motion.positions(t)[1], atol=1e-12)
    at_rest = law.step(t, [_bearing(j, motion.positions(t)[1], motion.positions(t)[j], t, t) for j in graph.neighbours(1)])
    assert np.allclose(at_rest.velocity, ff, atol=1e-9)
    # no fresh neighbour: a hold
    assert np.array_equal(law.step(t, []).velocity, np.zeros(2))


@pytest.mark.parametrize("n", [4, 12])
def test_the_law_step_pairs_each_bearing_with_p_star_at_its_two_ends_in_small_and_large_formations(n):
    """Eq. ui with every bearing stamped at its own instants, in formations of 4 and 12
    (3-D, scaling and rotating): v = v*_i - k_p sum_j pi_g (p*_j(t_j) - p*_i(t_self)),
    against p* evaluated for the whole formation at each instant."""
    from bpe_mav.controller.law import Law
    from bpe_mav.formation.trajectory import SimilarityMotion

    rng = np.random.default_rng(n)
    motion = SimilarityMotion(shape_m=rng.normal(0.0, 3.0, (n, 3)), center_m=np.array([0.5, -1.0, 0.2]),
                              velocity_m_s=np.array([0.3, 0.1, -0.05]), rotation_rate_rad_s=0.2,
                              axis=np.array([0.0, 0.6, 0.8]), scale_rate_per_s=0.01)
    i, t, dt, kp, lead = n - 2, 12.0, 0.02, 1.3, 0.05
    neighbours, ages = [0, 1, n - 1], [0.0, 0.13, 0.31]
    p_i = lambda s: motion.positions(s)[i] + 0.1  # noqa: E731  (off p*: a feedback to check)
    bs = [_bearing(j, p_i(t - a), motion.positions(t - a)[j] + rng.normal(0.0, 0.2, 3), t - a, t) for j, a in zip(neighbours, ages)]
    step = Law(motion, i, kp=kp, dt_s=dt).step(t, bs, lead_s=lead)
    ff = (motion.positions(t + lead + dt)[i] - motion.positions(t + lead)[i]) / dt
    v = ff.copy()
    for b in bs:
        y = motion.positions(b.t_neighbour_s)[b.index] - motion.positions(b.t_self_s)[i]
        v -= kp * (y - b.g * (b.g @ y))
    assert np.allclose(step.feedforward, ff, atol=1e-12) and np.allclose(step.velocity, v, atol=1e-12)
    assert np.allclose(step.desired, motion.positions(t)[i], atol=1e-12)
    assert np.allclose(step.desired_lead, motion.positions(t + lead + np.array([-dt, 0.0, dt]))[:, i], atol=1e-12)
    assert np.abs(step.velocity - ff).max() > 0.05  # the feedback is there to check


def test_vehicles_stepped_together_get_each_the_command_it_gets_alone_bit_for_bit():
    """A host's vehicles due together are stepped in one evaluation (law.step_laws): with
    0 to 3 bearings each, stamped and naive, different gains, leads and speed limits, two
    motions made apart but equal and one different, each vehicle's output equals, bit for
    bit, its step alone, in any order of the batch."""
    from bpe_mav.controller.law import Law, LawInput, step_laws
    from bpe_mav.formation.trajectory import SimilarityMotion

    rng = np.random.default_rng(11)
    shape = rng.normal(0.0, 3.0, (6, 3))

    def motion(rate):
        return SimilarityMotion(shape_m=shape.copy(), center_m=np.array([0.5, -1.0, 0.2]), velocity_m_s=np.array([0.3, 0.1, -0.05]),
                                rotation_rate_rad_s=rate, axis=np.array([0.0, 0.6, 0.8]), scale_rate_per_s=0.01)

    motions = [motion(0.2), motion(0.2), motion(-0.1)]
    laws, inputs = [], []
    for r in range(9):
        m, i = motions[r % 3], r % 6
        laws.append(Law(m, i, kp=0.5 + 0.3 * r, dt_s=0.02, max_speed_m_s=0.3 if r % 3 == 1 else None, stamp_bearings=r != 5))
        t = 10.0 + 0.37 * r
        nbrs = [j for j in range(6) if j != i][: r % 4]
        bs = []
        for j in nbrs:
            age = float(rng.uniform(0.0, 0.3))
            bs.append(_bearing(j, m.positions(t - age)[i] + rng.normal(0.0, 0.3, 3), m.positions(t - age)[j], t - age, t))
        inputs.append(LawInput(t, bs, lead_s=0.01 * r, response_lead_s=0.1 if r % 2 else 0.0))
    together = step_laws(laws, inputs)
    alone = [step_laws([law], [x])[0] for law, x in zip(laws, inputs)]
    order = rng.permutation(len(laws))
    shuffled = step_laws([laws[k] for k in order], [inputs[k] for k in order])
    fields = ("velocity", "feedforward", "desired", "desired_lead")
    for a, b in zip(together, alone):
        assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in fields) and a.saturated == b.saturated
    for k, c in zip(order, shuffled):
        assert all(np.array_equal(getattr(c, f), getattr(alone[k], f)) for f in fields)
    assert any(s.saturated for s in together) and not all(s.saturated for s in together)
    assert [np.array_equal(s.velocity, np.zeros(3)) for s in together] == [len(x.bearings) == 0 for x in inputs]  # holds


def test_a_late_bearing_is_paired_with_p_star_of_its_own_instant():
    """A neighbour position 0.2 s old, on a formation that sits exactly on p*: stamped, the
    bearing agrees with p*_ij of its instant and the feedback is zero; unstamped (the
    naive law), it is paired with p*_ij now and the command is off by k_p |pi p*_ij|."""
    from bpe_mav.controller.law import Law

    sc = _square()
    motion, t, late = sc.motion(), 30.0, 29.8
    own_then = motion.positions(late)[0]
    b = _bearing(1, own_then, motion.positions(late)[1], late, t)
    stamped = Law(motion, 0, kp=1.0, dt_s=0.02).step(t, [b])
    naive = Law(motion, 0, kp=1.0, dt_s=0.02, stamp_bearings=False).step(t, [b])
    assert np.allclose(stamped.velocity, stamped.feedforward, atol=1e-9)
    off = float(np.linalg.norm(naive.velocity - naive.feedforward))
    assert 0.05 < off < 1.0  # the square turns at 0.5236 rad/s: 0.2 s is 6 degrees of p*_12


def test_the_law_step_is_saturated_at_the_speed_limit_keeping_its_direction():
    from bpe_mav.controller.law import Law

    sc = _square()
    motion, t = sc.motion(), 0.0
    p = motion.positions(t).copy()
    p[1] += (3.0, -4.0)  # far off: a large feedback
    free = Law(motion, 0, kp=5.0, dt_s=0.02).step(t, [_bearing(1, p[0], p[1], t, t)])
    capped = Law(motion, 0, kp=5.0, dt_s=0.02, max_speed_m_s=0.2).step(t, [_bearing(1, p[0], p[1], t, t)])
    assert np.linalg.norm(free.velocity) > 0.4 and capped.saturated
    assert np.isclose(np.linalg.norm(capped.velocity), 0.2) and np.allclose(capped.velocity / 0.2, free.velocity / np.linalg.norm(free.velocity))


def test_the_position_reference_integrates_the_feedback_and_leads_it():
    """rho = p* + sigma: sigma starts at p~ and integrates the feedback step by step; the
    targets lead it by 0.8 L (vehicle/command.py): for a feedback rising at 0.5 m/s^2,
    r = p*_lead + sigma + 0.8 L fb + (0.8 L)^2 / 2 fb', u = v*_lead + fb + 0.8 L fb', a = a* + fb'."""
    from bpe_mav.vehicle.command import FEEDBACK_HORIZON, PositionReference

    ref = PositionReference()
    p0, lead, zero = np.array([0.3, -0.2]), 0.5, np.zeros(2)
    fbs = [np.array([0.1, 0.0]) + np.array([0.5, 0.0]) * 0.02 * k for k in range(4)]
    for k, fb in enumerate(fbs):
        r, u, a = ref.targets(0.02 * k, p0, fb, 0.02 if k else 0.0, zero, zero, zero, lead)
    sigma = p0 + 0.02 * sum(fbs[:3])
    c = FEEDBACK_HORIZON * lead
    assert np.allclose(ref.sigma, sigma, atol=1e-12)
    assert np.allclose(r, sigma + c * fbs[3] + 0.5 * c * c * np.array([0.5, 0.0]), atol=1e-12)
    assert np.allclose(u, fbs[3] + c * np.array([0.5, 0.0]), atol=1e-12) and np.allclose(a, [0.5, 0.0], atol=1e-12)
    assert ref.tracking_m is None


def test_real_time_sleep_is_planned_from_the_vehicle_clock_rate_measured_over_a_second():
    """50 Hz positions at --speedup 2 (vehicle time runs twice as fast as the wall clock),
    stepped at 20 Hz: no sleep until a second of vehicle time gives the rate, then each
    step sleeps until 2 ms before the next position due (25 ms of wall for 50 ms of
    vehicle time); a wakeup read 10 ms late does not push the plan later, a gap of 10 s
    (a lost stream) starts a new baseline."""
    from bpe_mav.controller.sleep import QUIET_MARGIN_S, SleepPlan

    plan = SleepPlan()
    for k in range(20):  # 0.95 s of vehicle time: not yet a baseline
        boot, wall = 1000 + 50 * k, 100.0 + 0.025 * k
        plan.stepped(boot, wall, boot + 50)
        assert plan.quiet_until == 0.0 and plan.clock_rate is None
    plan.stepped(2000, 100.5, 2050)  # a second of vehicle time in 0.5 s of wall
    assert plan.clock_rate == pytest.approx(2.0)
    assert plan.quiet_until == pytest.approx(100.5 + 0.025 - QUIET_MARGIN_S)
    planned = plan.quiet_until
    plan.stepped(2050, planned + QUIET_MARGIN_S + 0.010, 2100)  # the timer woke us 10 ms late
    assert plan.quiet_until == pytest.approx(planned + QUIET_MARGIN_S + 0.025 - QUIET_MARGIN_S)
    plan.stepped(12050, 200.0, 12100)  # 10 s later: a new baseline, the rate kept
    assert plan.clock_rate == pytest.approx(2.0) and plan.quiet_until == pytest.approx(200.0 + 0.025 - QUIET_MARGIN_S)
