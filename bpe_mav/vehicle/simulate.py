"""Offline closed-loop simulation of the bearing-only law (paper, eq. ui with p_i' = v_i).

Two loops, both vectorized over edges:

- ``simulate_continuous``: the continuous law, integrated with fixed-step RK4.
- ``simulate_sampled``: the law sampled at a control rate with a zero-order hold, as a
  controller flies it. The feedforward is the exact desired increment
  ``(p*_i(t+dt) - p*_i(t)) / dt`` (README, "Design": sampling and delay). An optional
  bearing delay is modelled exactly: under a zero-order hold positions are piecewise
  linear in time, so the delayed position is a linear interpolation of the stored
  samples. With ``stamp_bearings`` (the default) each bearing is paired with p*_ij
  evaluated at its measurement time; without it, with the current p*_ij (the naive
  use of stale bearings).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bpe_mav.vehicle import response as plant
from bpe_mav.formation.bearing import bearings, edge_vectors
from bpe_mav.vehicle.command import (POSITION, VELOCITY, FADE_IN_S, PositionReference, TrackingCorrection, feedback_weight,
                                      formation_gain, tracking_gain)
from bpe_mav.formation.control import formation_velocity, saturate
from bpe_mav.vehicle.drift import DriftProcess, VelocityDrift, compensation
from bpe_mav.formation.graph import Graph
from bpe_mav.vehicle.response import IDEAL, ResponseModel
from bpe_mav.formation.trajectory import SimilarityMotion


@dataclass(frozen=True, slots=True, eq=False)
class Run:
    """A closed-loop trajectory.

    t_s: (N,) sample times (s). positions_m: (N, n, d) actual p. desired_m: (N, n, d) p*.
    commands_m_s: (N, n, d) velocity applied from each sample on. saturated: (N, n) mask.
    bearing_series: (N, m, d) bearings used from each sample on (for the observer).
    """

    t_s: np.ndarray
    positions_m: np.ndarray
    desired_m: np.ndarray
    commands_m_s: np.ndarray
    saturated: np.ndarray
    bearing_series: np.ndarray


def series_bytes(n: int, m: int, d: int, samples: int) -> int:
    """Memory a simulation of ``samples`` time samples holds at its peak, in bytes: the
    Run's (N, n, d) positions, desired, commands and feedforward, (N, m, d) bearings and
    desired edge vectors, and the summary's errors (a few bytes per agent more)."""
    return 8 * samples * (4 * n * d + 2 * m * d + 2 * n)


def samples_of(duration_s: float, rate_hz: float | None = None, step_s: float = 0.005) -> int:
    """The time samples ``simulate_sampled`` (at ``rate_hz``) or ``simulate_continuous``
    (RK4 at ``step_s``, desired motion at half steps) holds for a mission of ``duration_s``."""
    return int(duration_s * rate_hz) + 1 if rate_hz is not None else 2 * int(duration_s / step_s) + 1


def simulate_sampled(
    graph: Graph,
    motion: SimilarityMotion,
    initial_positions_m: np.ndarray,
    *,
    kp: float,
    rate_hz: float,
    duration_s: float,
    delay_s: float = 0.0,
    stamp_bearings: bool = True,
    max_speed_m_s: float | None = None,
    response: ResponseModel = IDEAL,
    command: str = VELOCITY,
    lead_s: float = 0.0,
    fade_in_s: float | None = None,
    drift_seed: int = 0,
) -> Run:
    """The law at ``rate_hz`` with a zero-order hold; one sample per control step.

    ``response``: the vehicles' response to the targets (response.py; IDEAL: p' = v).
    ``command``: what is sent for the law's velocity (command.py), ``lead_s`` ahead.
    ``fade_in_s``: the position path's feedback fade-in (default: command.FADE_IN_S for
    an autopilot's response, none for the ideal vehicle, as the controllers fly it).
    A response with a velocity-estimate drift (``response.drift``) flies it, from
    ``drift_seed``, and the position path measures and adds it as the controllers do.
    """
    dt = 1.0 / rate_hz
    steps = int(round(duration_s * rate_hz))
    n, d = initial_positions_m.shape
    tails, heads = graph.tails, graph.heads
    t = np.arange(steps + 1) * dt
    desired = motion.positions(t)  # (N+1, n, d)
    feedforward = (desired[1:] - desired[:-1]) / dt  # exact increment over each step
    t_meas = np.maximum(t[:-1] - delay_s, 0.0)
    desired_edges = edge_vectors(motion.positions(t_meas if stamp_bearings else t[:-1]), tails, heads)

    positions = np.empty((steps + 1, n, d))
    positions[0] = initial_positions_m
    commands = np.zeros((steps + 1, n, d))
    saturated = np.zeros((steps + 1, n), dtype=bool)
    used = np.empty((steps + 1, graph.m, d))
    lag = delay_s * rate_hz  # delay in steps, possibly fractional
    flown = not (response.ideal and command == VELOCITY)
    if flown:
        vel = np.zeros((n, d))
        sent: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        has_pos = np.full(n, command == POSITION)
        delay_k = plant.delay_steps(response.for_kind(command == POSITION), dt)
        if command == POSITION:
            if not response.ideal:  # the gain against the autopilot's lag, as the controllers take it
                kp = formation_gain(kp, graph, motion, lead_s)
            t_lead = t + lead_s
            p_lead = motion.positions(t_lead)
            p_next = motion.positions(t_lead + dt)
            v_lead = (p_next - p_lead) / dt  # the exact increment, as the feedforward
            a_lead = (p_next - 2 * p_lead + motion.positions(t_lead - dt)) / (dt * dt)
            fade_s = fade_in_s if fade_in_s is not None else (0.0 if response.ideal else FADE_IN_S)
            reference = PositionReference(  # rho = p* + sigma, as the controllers fly it
                None if response.ideal else TrackingCorrection(motion, start_s=fade_s, gain=tracking_gain(response.drift.rms_m_s)))
            compensate = None if response.ideal else VelocityDrift()  # as the controllers measure b
        drift = DriftProcess(response.drift, n, seed=drift_seed) if response.drift.moves else None
        push, b = np.zeros((n, d)), np.zeros((n, d))  # what moves the vehicles; what the estimates show
        gain = response.drift.gain  # the position moves at the demand less gain x b (of lag_s before)
        nan = np.full((n, d), np.nan)
    for k in range(steps):
        if lag == 0.0:
            p_meas = positions[k]
        else:
            x = max(k - lag, 0.0)
            i0 = int(x)
            frac = x - i0
            p_meas = positions[i0] if frac == 0.0 else (1 - frac) * positions[i0] + frac * positions[i0 + 1]
        g = bearings(p_meas, tails, heads)
        u = formation_velocity(n, tails, heads, g, desired_edges[k], feedforward[k], kp=kp)
        u, saturated[k] = saturate(u, max_speed_m_s)
        if flown and command == POSITION:
            u = feedforward[k] + feedback_weight(t[k], fade_s) * (u - feedforward[k])
        commands[k] = u
        used[k] = g
        if not flown:
            positions[k + 1] = positions[k] + dt * u
            continue
        if command == POSITION:
            r, uu, aa = reference.targets(t[k], p_meas - desired[k], u - feedforward[k], dt if k else 0.0, p_lead[k], v_lead[k],
                                          a_lead[k], lead_s)
            if compensate is not None:  # the velocity estimate's drift, measured and added (drift.py)
                compensate.update(t[k], positions[k], vel + b)
                dv, da = compensation(compensate.drift(), compensate.rate(), gain)
                uu, aa = uu + dv, aa + da
            sent.append((r, uu, aa))
        else:
            sent.append((nan, u, nan))
        j = k - delay_k
        if j >= 0:
            r, uu, aa = sent[j]
            positions[k + 1], vel = plant.step(positions[k], vel, r, uu - push, aa, has_pos, response, dt)
        else:  # nothing has taken effect yet: the vehicle hovers
            positions[k + 1], vel = plant.step(positions[k], vel, nan, -push, nan, np.zeros(n, dtype=bool), response, dt)
        if drift is not None:  # the velocity loop flies the estimate, v + b: the position moves at the demand less the push
            b[:, :2], push[:, :2] = drift.step(dt)
    used[steps] = bearings(positions[steps], tails, heads)
    return Run(t, positions, desired, commands, saturated, used)


def simulate_continuous(
    graph: Graph,
    motion: SimilarityMotion,
    initial_positions_m: np.ndarray,
    *,
    kp: float,
    duration_s: float,
    step_s: float = 0.005,
    sample_s: float = 0.02,
    max_speed_m_s: float | None = None,
) -> Run:
    """The continuous law integrated with RK4 at ``step_s``; samples kept every ``sample_s``."""
    steps = int(round(duration_s / step_s))
    keep = max(1, int(round(sample_s / step_s)))
    n, d = initial_positions_m.shape
    tails, heads = graph.tails, graph.heads
    half = np.arange(2 * steps + 1) * (0.5 * step_s)
    desired_half = motion.positions(half)
    edges_half = edge_vectors(desired_half, tails, heads)
    velocity_half = motion.velocities(half)

    def field(p: np.ndarray, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        g = bearings(p, tails, heads)
        u = formation_velocity(n, tails, heads, g, edges_half[j], velocity_half[j], kp=kp)
        u, sat = saturate(u, max_speed_m_s)
        return u, sat, g

    n_keep = steps // keep + 1
    positions = np.empty((n_keep, n, d))
    commands = np.empty((n_keep, n, d))
    saturated = np.empty((n_keep, n), dtype=bool)
    used = np.empty((n_keep, graph.m, d))
    p = np.array(initial_positions_m, dtype=float)
    h = step_s
    for s in range(steps + 1):
        j = 2 * s
        k1, sat, g = field(p, j)
        if s % keep == 0:
            r = s // keep
            positions[r], commands[r], saturated[r], used[r] = p, k1, sat, g
        if s == steps:
            break
        k2 = field(p + 0.5 * h * k1, j + 1)[0]
        k3 = field(p + 0.5 * h * k2, j + 1)[0]
        k4 = field(p + h * k3, j + 2)[0]
        p = p + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    t = np.arange(n_keep) * (keep * step_s)
    return Run(t, positions, desired_half[:: 2 * keep][:n_keep], commands, saturated, used)
