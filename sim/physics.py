"""The fleet's physics: every vehicle's truth in arrays, stepped at once.

Each vehicle's autopilot decides what it flies (sim/vehicle.py: ``Vehicle.demand``), except
that vehicles cruising on fresh setpoints (or none yet), the common case, are decided for
in one vectorised expression; the response (vehicle/response.py: ``step``) then moves
the whole fleet in one evaluation, and contact with the ground (``Vehicle.settle``) is
handled for the few vehicles near it or in the autopilot's own modes.

The velocity estimate's drift b (vehicle/drift.py) is a process of the fleet too: from
mission time 0 on, the autopilot reports v + b and its velocity loop flies a setpoint's
velocity less the push (gain x b of lag_s before, and the unseen part: ``DriftModel``), as
the offline law (vehicle/simulate.py) does with the same seed.
"""

from __future__ import annotations

import numpy as np

from bpe_mav.vehicle import response as plant
from bpe_mav.vehicle.drift import DriftProcess
from bpe_mav.vehicle.response import ResponseModel
from bpe_mav.sim.vehicle import FRESH_S, SETPOINT_WIDTH, Vehicle

GROUND_CLEARANCE_M = 0.1  # a vehicle this close to its home's height is settled one by one (landing, contact)


class FleetPhysics:
    """The state of every vehicle in (n, k) arrays; each Vehicle holds row views of them."""

    def __init__(self, vehicles: list[Vehicle], response: ResponseModel, *, setpoint_timeout_s: float,
                 drift_start_s: float = 0.0, drift_seed: int = 0, vectorise: bool = True) -> None:
        n = len(vehicles)
        self.vehicles = vehicles
        self.response = response
        self.timeout_s = setpoint_timeout_s
        self.pos, self.vel = np.zeros((n, 3)), np.zeros((n, 3))
        self.setpoint = np.zeros((n, SETPOINT_WIDTH))  # Vehicle.setpoint rows
        self.frames = np.zeros((n, 2), dtype=np.int64)  # Vehicle.frames rows
        self.drift = np.zeros((n, 3))  # Vehicle.drift rows: the push, taken off each vehicle's velocity demand
        self.shown = np.zeros((n, 3))  # what the velocity estimate is off by: b
        for i, v in enumerate(vehicles):
            v.bind(self.pos[i], self.vel[i], self.setpoint[i], self.frames[i], self.drift[i])
        self.homes = np.array([v.home for v in vehicles]).reshape(n, 3)
        self.drift_process = DriftProcess(response.drift, n, seed=drift_seed) if response.drift.moves else None
        self.drift_start_s = drift_start_s  # simulation time of mission time 0
        self.vectorise = vectorise  # False: every vehicle's autopilot decides for itself (the reference the tests hold it to)
        self._r, self._u, self._a = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        self._has_pos = np.empty(n, dtype=bool)

    def velocity_estimate(self) -> np.ndarray:
        """What the autopilots report as their velocity: v + b."""
        return self.vel if self.drift_process is None else self.vel + self.shown

    def step(self, dt: float, t: float) -> None:
        """Advance every vehicle by ``dt`` from time ``t``."""
        vs = self.vehicles
        n = len(vs)
        for v in vs:
            if v.pending:
                v.take_due(t)
        sp = self.setpoint
        age = t - sp[:, 6]
        fresh = age <= self.timeout_s + 1e-9  # NaN (no setpoint yet) compares False
        bulk = np.fromiter((v.cruising for v in vs), dtype=bool, count=n) & (fresh | np.isnan(age))  # no failsafe to run
        if not self.vectorise:
            bulk[:] = False
        flown = fresh & bulk
        r, u, a, has_pos = self._r, self._u, self._a, self._has_pos
        r[:] = sp[:, 3:6]
        np.copyto(u, sp[:, 0:3] - self.drift)  # the velocity loop drives the estimate v + b to the demand
        np.copyto(a, sp[:, 7:10])
        u[~flown] = 0.0
        a[~flown] = 0.0
        np.logical_and(flown, r[:, 0] == r[:, 0], out=has_pos)
        own = np.flatnonzero(~bulk).tolist()
        for i in own:
            r[i], u[i], a[i], has_pos[i] = vs[i].demand(t)
        new_p, new_v = plant.step(self.pos, self.vel, r, u, a, has_pos, self.response, dt)
        self.frames[bulk, 0] += 1
        self.frames[bulk & (age <= FRESH_S + 1e-9), 1] += 1
        self.pos[:] = new_p
        self.vel[:] = new_v
        near = ~bulk | (new_p[:, 2] <= self.homes[:, 2] + GROUND_CLEARANCE_M)
        for i in np.flatnonzero(near).tolist():
            vs[i].settle(t)
        if self.drift_process is not None and t >= self.drift_start_s - 1e-9:
            self.shown[:, :2], self.drift[:, :2] = self.drift_process.step(dt)
