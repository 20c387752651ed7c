"""The control step of a host's vehicles, without I/O: the paper's law from their measured bearings.

    v_i = v*_i - k_p sum_j pi_{g_ij} p*_ij                                  (eq. ui)

evaluated as a sampled controller flies it:

- the feedforward v*_i is the exact increment (p*_i(t_a + dt) - p*_i(t_a)) / dt over the
  control period, taken at t_a = t + lead, when the command takes effect on the vehicle
  (lead: the measured lag from a position to its command's effect, TIMESYNC);
- each p*_ij is taken at the instants of its bearing's two ends (``stamp_bearings``): a
  bearing made from a late neighbour position paired with the current p*_ij is the
  largest error of a sampled swarm over a laggy link; unstamped, p*_ij(t_a);
- the command is saturated at the scenario's speed limit, keeping its direction.

It also gives what the position path (vehicle/command.py) needs of p*_i: now, and one
period before, at and after t_a + the response's lead. The caller makes the bearings
(controller/neighbours.py) and sends the result.

``step_laws`` steps several vehicles in one evaluation (a host's vehicles whose steps are
due together: every p* they need in one call, the law over all their bearings at once);
a vehicle alone is a batch of one. Each row's arithmetic is the same whatever the batch,
so a vehicle's command does not depend on who it was stepped with.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from bpe_mav.controller.neighbours import Bearing
from bpe_mav.formation.control import agent_velocities
from bpe_mav.formation.trajectory import SimilarityMotion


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
        """This vehicle alone: ``step_laws`` for a batch of one."""
        return step_laws([self], [LawInput(t_s, bearings, lead_s, response_lead_s)])[0]


@dataclass(frozen=True, slots=True)
class LawInput:
    """One vehicle's step for the law: mission time ``t_s``, its ``bearings`` (none: no fresh
    neighbour, zero velocity, a hold), ``lead_s`` the command's measured lag and
    ``response_lead_s`` the position path's lead (0 on the velocity path)."""

    t_s: float
    bearings: list[Bearing] = field(default_factory=list)
    lead_s: float = 0.0
    response_lead_s: float = 0.0


def step_laws(laws: Sequence[Law], inputs: Sequence[LawInput]) -> list[LawStep]:
    """Eq. ui for each vehicle ``laws[r]`` at ``inputs[r]``, in one evaluation per desired motion."""
    if len({law.motion.key for law in laws}) > 1:
        out: list[LawStep | None] = [None] * len(laws)
        groups: dict[tuple, list[int]] = {}
        for r, law in enumerate(laws):
            groups.setdefault(law.motion.key, []).append(r)
        for rows in groups.values():
            for r, one in zip(rows, _step_group([laws[r] for r in rows], [inputs[r] for r in rows])):
                out[r] = one
        return out  # type: ignore[return-value]
    return _step_group(laws, inputs)


def _step_group(laws: Sequence[Law], inputs: Sequence[LawInput]) -> list[LawStep]:
    """Eq. ui for vehicles of one motion. p* at every (time, agent) the steps need, in one
    call: per vehicle now, when the command applies and one period later, about the
    response's lead, then each bearing's two ends (stamped: their own instants; else both
    when the command applies); then the law over every bearing at once (formation/
    control.py: agent_velocities) and each command saturated."""
    k = len(laws)
    motion = laws[0].motion
    d = motion.d
    times: list[float] = []
    agents: list[int] = []
    dts: list[float] = []
    for law, x in zip(laws, inputs):
        t, dt = x.t_s, law.dt_s
        t_apply = t + x.lead_s  # when this command takes effect on the vehicle
        t_lead = t_apply + x.response_lead_s  # when the vehicle's position answers it (position path)
        times += (t, t_apply, t_apply + dt, t_lead - dt, t_lead, t_lead + dt)
        agents += (law.index,) * 6
        dts.append(dt)
    owners: list[int] = []
    g: list[np.ndarray] = []
    for r, (law, x) in enumerate(zip(laws, inputs)):
        t_apply = times[6 * r + 1]
        for b in x.bearings:
            times += (b.t_neighbour_s, b.t_self_s) if law.stamp_bearings else (t_apply, t_apply)
            agents += (b.index, law.index)
            owners.append(r)
            g.append(b.g)
    p_star = motion.positions_at(np.array(times), np.array(agents))
    own = p_star[:6 * k].reshape(k, 6, d)
    feedforward = (own[:, 2] - own[:, 1]) / np.array(dts)[:, None]
    ends = p_star[6 * k:].reshape(-1, 2, d)
    v = agent_velocities(np.array(g), ends[:, 0] - ends[:, 1], owners, feedforward, kp=[law.kp for law in laws])  # p*_ij
    out = []
    rows = v.tolist()
    for r, (law, x) in enumerate(zip(laws, inputs)):
        row, saturated = rows[r], False
        if not x.bearings:
            row = [0.0] * d  # no fresh neighbour: hold
        elif law.max_speed_m_s is not None:  # formation/control.saturate, for one row
            speed = math.sqrt(sum(c * c for c in row))
            if speed > law.max_speed_m_s:
                row, saturated = [c * (law.max_speed_m_s / speed) for c in row], True
        out.append(LawStep(np.array(row), saturated, feedforward[r], own[r, 0], own[r, 3:6]))
    return out
