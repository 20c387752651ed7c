"""Which neighbours a step waits for: each one's pace over the last steps.

A neighbour is in pace at a step when its position of our previous instant came at all
(lockstep: it is late only when lost; if it came, it has been read, see
Controller._start_step) or its position of our current instant came within the wait (real
time). Waiting for one that is not in pace would only stall the swarm: over a lossy or
jittery link, or from a SITL instance whose boot times say nothing about ours, the latest
position there is, stamped with its time, is used instead (lockstep: the latest older than
our instant, Controller._held).
"""

from __future__ import annotations

from collections import deque

PACE_STEPS = 100  # the record kept per neighbour
LOCKSTEP_SHARE = 0.99  # lockstep: waited for when in pace this often
# real time: a busy machine makes a neighbour late now and then (two late steps dropped it
# from the wait for up to 2 s at 0.99); a SITL instance is late nearly always
REALTIME_SHARE = 0.9
YOUNG = 20  # real time: a record this short says little, the first steps are judged by themselves


class PaceRecord:
    """Per neighbour, whether it kept pace in each of the last ``steps`` steps."""

    def __init__(self, neighbours: tuple[int, ...], steps: int = PACE_STEPS) -> None:
        self.record: dict[int, deque[bool]] = {j: deque(maxlen=steps) for j in neighbours}
        self.count = {j: 0 for j in neighbours}  # of True in the record

    def add(self, j: int, ok: bool) -> None:
        q = self.record[j]
        if len(q) == q.maxlen:
            self.count[j] -= q[0]
        q.append(ok)
        self.count[j] += ok

    def waited_in_lockstep(self, j: int, here: bool) -> bool:
        """Lockstep: j's position of our previous instant is ``here``; wait for its next one
        when it is and j was in pace in 99% of the record: from the start until it is late
        once, then again once 99 of its last 100 steps were in pace.

        In lockstep a neighbour's position of an instant always comes on a clean link (it
        relays it before it answers, and the simulator waits for the answers), however
        loaded the machine: a miss is a lost datagram, and waiting for that neighbour again
        would wait 0.25 s at its next loss. The paper's square, 30 s at 10% loss: with
        misses forgiven in the first 20 steps, and a newer position taken for the one
        missed, 16 such waits and 9.0-9.2 s of wall time; now 6, one per neighbour pair,
        and 6.1-7.2 s (5.2-6.4 s without loss)."""
        q = self.record[j]
        return here and self.count[j] >= LOCKSTEP_SHARE * len(q)

    def waited_in_real_time(self, j: int) -> bool:
        """Real time: wait for j when it was in pace in 90% of the record, or, while the
        record is young, in every step so far (in pace from the start until late once)."""
        q, c = self.record[j], self.count[j]
        return (len(q) < YOUNG and c == len(q)) or c >= REALTIME_SHARE * len(q)
