"""The controller's small parts, each with plain inputs and outputs: pacing, the
separation monitor, the neighbours' clock offsets."""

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
    for ok in (True, False, False):
        young.add(1, ok)
    assert young.waited_in_lockstep(1, here=True)  # three steps say little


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
