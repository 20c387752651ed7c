"""One vehicle's control step, without I/O: the paper's law from its measured bearings.

    v_i = v*_i - k_p sum_j pi_{g_ij} p*_ij                                  (eq. ui)

evaluated as a sampled controller flies it:

- the feedforward v*_i is the exact increment (p*_i(t_a + dt) - p*_i(t_a)) / dt over the
  control period, taken at t_a = t + lead, when the command takes effect on the vehicle
  (lead: the measured lag from a position to its command's effect, TIMESYNC);
- each p*_ij is taken at the instants of its bearing's two ends (``stamp_bearings``): a
  bearing made from a late neighbour position paired with the current p*_ij is the
  largest error of a sampled swarm over a laggy link; unstamped, p*_ij(t_a);
- the command is saturated at the scenario's speed limit, keeping its direction.

It also gives what the position path (formation/command.py) needs of p*_i: now, and one
period before, at and after t_a + the response's lead. The caller makes the bearings
(controller/neighbours.py) and sends the result.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bpe_mav.controller.neighbours import Bearing
from bpe_mav.formation.control import agent_velocity
from bpe_mav.formation.trajectory import SimilarityMotion


ALL_AGENTS_UP_TO = 8  # p* of every agent up to this many (picking rows costs more than it saves)


@dataclass(frozen=True, slots=True)
class LawStep:
    """The law's output at one step: ``velocity`` (d,) saturated (``saturated``), the
    ``feedforward`` v*_i (d,) in it, ``desired`` p*_i(t) (d,), and ``desired_lead`` (3, d):
    p*_i one period before, at and one period after t_a + the response's lead."""

    velocity: np.ndarray
    saturated: bool
    feedforward: np.ndarray
    desired: np.ndarray
    desired_lead: np.ndarray


@dataclass(frozen=True, slots=True)
class Law:
    """Eq. ui for agent ``index`` of ``motion`` at gain ``kp`` (1/s), control period ``dt_s``."""

    motion: SimilarityMotion
    index: int
    kp: float
    dt_s: float
    max_speed_m_s: float | None = None
    stamp_bearings: bool = True

    def step(self, t_s: float, bearings: list[Bearing], *, lead_s: float = 0.0, response_lead_s: float = 0.0) -> LawStep:
        """The command for mission time ``t_s`` from ``bearings``; with none (no fresh
        neighbour) zero velocity, a hold. ``lead_s``: the command's measured lag;
        ``response_lead_s``: the position path's lead (0 on the velocity path)."""
        i, dt = self.index, self.dt_s
        t_apply = t_s + lead_s  # when this command takes effect on the vehicle
        t_lead = t_apply + response_lead_s  # when the vehicle's position answers it (position path)
        # p* at every instant this step needs, in one evaluation: now, when the command applies
        # and one period later, about the response's lead, and each bearing's two ends; of every
        # agent in a small formation, else of the agents the step needs (row 0 this one, row
        # 1 + m bearing m's neighbour)
        times = [t_s, t_apply, t_apply + dt, t_lead - dt, t_lead, t_lead + dt]
        if self.stamp_bearings:
            for b in bearings:
                times += (b.t_neighbour_s, b.t_self_s)
        rows: Sequence[int]
        if self.motion.n > ALL_AGENTS_UP_TO:
            p_star = self.motion.positions(np.array(times), [i, *(b.index for b in bearings)])
            own, rows = p_star[:, 0], range(1, len(bearings) + 1)
        else:
            p_star = self.motion.positions(np.array(times))
            own, rows = p_star[:, i], [b.index for b in bearings]
        feedforward = (own[2] - own[1]) / dt
        if bearings:
            if self.stamp_bearings:  # p*_ij at the instants of the bearing's two ends
                rel = [p_star[6 + 2 * m, j] - own[7 + 2 * m] for m, j in enumerate(rows)]
            else:
                rel = [p_star[1, j] - own[1] for j in rows]
            v = agent_velocity([b.g for b in bearings], rel, feedforward, kp=self.kp)
        else:
            v = np.zeros(self.motion.d)  # no fresh neighbour: hold
        limit, saturated = self.max_speed_m_s, False
        if limit is not None:  # formation/control.saturate, for one row
            speed = float(np.sqrt(v @ v))
            if speed > limit:
                v, saturated = v * (limit / speed), True
        return LawStep(v, saturated, feedforward, own[0], own[3:6])
