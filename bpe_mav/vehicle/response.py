"""How a multicopter's autopilot makes its position follow SET_POSITION_TARGET_LOCAL_NED.

PX4 and ArduPilot both run a cascade: a position loop turns the position target into
a velocity demand, a velocity loop turns the demand into an acceleration. Per axis,
with the target (r, u, a) taking effect ``delay_s`` after it was sent,

    v_dem = u + K (r - p)                (K = 0 when the target carries no position)
    p''   = gamma a + (v_dem - p') / tau

A velocity-only target is followed with the first-order lag tau after the delay; a
position + velocity + acceleration target of a smooth path with gamma = 1 is followed
exactly, after the delay; position + velocity alone (the acceleration taken as zero)
overshoots a circle, as ArduCopter does (+14% radius on a 1 m circle at 0.52 rad/s).
tau = 0 is the paper's single integrator, p' = v_dem, stepped as the sampled law does
(p += dt v_dem), so a lockstep run equals the offline law.

One ``Response`` per kind of target (velocity only, or with a position), because the
autopilots shape the two differently (ArduCopter 4.7: velocity 0.28 s + 0.43 s lag;
position + velocity + acceleration 0.07 s of phase lag). ``bpe_mav.vehicle.identification``
fits them from a flight log. Pure numpy, no I/O.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from bpe_mav.vehicle.drift import DriftModel


@dataclass(frozen=True, slots=True)
class Response:
    """One kind of target's response (see the module docstring).

    delay_s: d, from sending a target to its taking effect (s). tau_s: velocity-loop
    time constant (s; 0: the velocity is the demand at once). position_gain_per_s: K
    (1/s), used when the target carries a position. accel_gain: gamma, the share of the
    acceleration target fed forward.
    """

    delay_s: float = 0.0
    tau_s: float = 0.0
    position_gain_per_s: float = 1.0
    accel_gain: float = 1.0

    def to_dict(self) -> dict:
        return {"delay_s": self.delay_s, "tau_s": self.tau_s, "position_gain_per_s": self.position_gain_per_s,
                "accel_gain": self.accel_gain}


@dataclass(frozen=True, slots=True)
class ResponseModel:
    """A vehicle's response to velocity-only targets and to targets with a position, and
    the drift of its velocity estimate from its position's rate (vehicle/drift.py),
    which its velocity loop flies: the position moves at the demand less the drift times
    its gain."""

    name: str = "ideal"
    velocity: Response = field(default_factory=Response)
    position: Response = field(default_factory=Response)
    drift: DriftModel = field(default_factory=DriftModel)

    @property
    def ideal(self) -> bool:
        return self.velocity.tau_s == 0 and self.velocity.delay_s == 0 and self.position.tau_s == 0 and self.position.delay_s == 0

    def for_kind(self, has_position: bool) -> Response:
        return self.position if has_position else self.velocity

    def to_dict(self) -> dict:
        return {"name": self.name, "velocity": self.velocity.to_dict(), "position": self.position.to_dict(),
                "drift": self.drift.to_dict()}

    @staticmethod
    def from_dict(data: dict, name: str | None = None) -> "ResponseModel":
        return ResponseModel(name or str(data.get("name", "custom")),
                             Response(**{k: float(v) for k, v in data["velocity"].items()}),
                             Response(**{k: float(v) for k, v in data["position"].items()}),
                             DriftModel(**{k: float(v) for k, v in data.get("drift", {}).items()}))


IDEAL = ResponseModel()
# Identified by `bpe-mav identify` on the project's recordings of real SITL firmware
# (docs/autopilots.md): ArduCopter 4.7.0-dev (commit 90700977) and PX4 main 02e73e3b with SIH.
# Velocity-only figures: the median over the four vehicles of a formation flight;
# targets with a position: one cascade fitted over an identification flight's segments
# (ArduCopter) or over a formation flight's (PX4: its identification flight is too short
# to tell the cascade apart); the drift: the median over a formation flight's vehicles, its
# gain and lag fitted with that cascade (which is then fitted again, flown with it; three rounds).
ARDUCOPTER = ResponseModel(
    "arducopter",
    velocity=Response(delay_s=0.161, tau_s=0.407, position_gain_per_s=0.0),
    position=Response(delay_s=0.031, tau_s=0.537, position_gain_per_s=0.865, accel_gain=0.874),
)
PX4_SIH = ResponseModel(
    "px4-sih",
    velocity=Response(delay_s=0.0, tau_s=1.144, position_gain_per_s=0.0),
    position=Response(delay_s=0.524, tau_s=0.467, position_gain_per_s=0.768, accel_gain=1.032),
    drift=DriftModel(rms_m_s=0.317, time_constant_s=1.626, gain=1.095, lag_s=0.163, unseen_rms_m_s=0.078),
)
MODELS = {m.name: m for m in (IDEAL, ARDUCOPTER, PX4_SIH)}


def phase_lag_s(resp: Response, omega_rad_s: float, dt: float = 0.0) -> float:
    """How late a smooth path at angular rate omega is flown under position + velocity +
    acceleration targets: -arg H(i omega) / omega, with
    H(s) = exp(-s d) (K + s + gamma tau s^2) / (K + s + tau s^2) and d rounded to whole
    steps of ``dt`` as it is applied (dt = 0: as it is). At omega -> 0, the group delay.
    This is the lead a controller takes for the position command path."""
    d = delay_steps(resp, dt) * dt if dt > 0 else resp.delay_s
    w = max(abs(omega_rad_s), 1e-3)
    s = 1j * w
    k, tau, g = resp.position_gain_per_s, resp.tau_s, resp.accel_gain
    h = np.exp(-s * d) * (k + s + g * tau * s * s) / (k + s + tau * s * s) if tau > 0 else np.exp(-s * d)
    return float(-np.angle(h) / w)


def command_lead_s(model: ResponseModel, omega_rad_s: float, dt: float) -> float:
    """The lead of the position command path: the position response's phase lag at the
    formation's rotation rate, plus half a control period (targets are held for one)."""
    return phase_lag_s(model.position, omega_rad_s, dt) + 0.5 * dt


def model_from_data(data: dict, name: str) -> ResponseModel:
    """A response model from what ``bpe-mav identify --model`` writes (its ``model`` table,
    or the table itself), its values checked in range; ValueError saying what is wrong.
    Reading the file is the caller's (bpe_mav/config.py: load_response)."""
    try:
        model = ResponseModel.from_dict(data.get("model", data), name=name)
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"not a response model ({type(exc).__name__}: {exc})") from None
    for kind in (model.velocity, model.position):
        for k, v in kind.to_dict().items():
            if not (np.isfinite(v) and v >= 0) or (k == "delay_s" and v > 5) or (k == "tau_s" and v > 20):
                raise ValueError(f"{k} = {v!r} is out of range")
    drift = model.drift
    if not (np.isfinite(drift.rms_m_s) and 0 <= drift.rms_m_s <= 5):
        raise ValueError(f"drift rms_m_s = {drift.rms_m_s!r} is out of range (0 to 5 m/s)")
    if not (np.isfinite(drift.time_constant_s) and 0.05 <= drift.time_constant_s <= 1000):
        raise ValueError(f"drift time_constant_s = {drift.time_constant_s!r} is out of range (0.05 to 1000 s)")
    if not (np.isfinite(drift.gain) and 0 <= drift.gain <= 3):
        raise ValueError(f"drift gain = {drift.gain!r} is out of range (0 to 3)")
    if not (np.isfinite(drift.lag_s) and 0 <= drift.lag_s <= 2):
        raise ValueError(f"drift lag_s = {drift.lag_s!r} is out of range (0 to 2 s)")
    if not (np.isfinite(drift.unseen_rms_m_s) and 0 <= drift.unseen_rms_m_s <= 5):
        raise ValueError(f"drift unseen_rms_m_s = {drift.unseen_rms_m_s!r} is out of range (0 to 5 m/s)")
    return model


def is_model_file(name: str) -> bool:
    """A response named by a file (what ``identify --model`` wrote), not by a model's name."""
    return name.endswith(".json")


BY_AUTOPILOT = {"px4": PX4_SIH, "ardupilot": ARDUCOPTER}


def for_vehicle(response: str, autopilot: str, files: Mapping[str, ResponseModel] | None = None) -> ResponseModel:
    """The model ``response`` names: ideal, arducopter or px4-sih; "autopilot": the
    identified model of ``autopilot`` ("px4" or "ardupilot"); a model file: its model as
    read beforehand into ``files`` (file name -> model). ValueError for anything else."""
    if response == "autopilot":
        return BY_AUTOPILOT[autopilot]
    if response in MODELS:
        return MODELS[response]
    if files is not None and response in files:
        return files[response]
    if is_model_file(response):
        raise ValueError(f"response model {response!r}: the file was not read (bpe_mav/config.py: load_response)")
    raise ValueError(f"unknown response model {response!r} (one of {', '.join(MODELS)}, or a .json file from identify --model)")


def _expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a Taylor series (small matrices)."""
    norm = float(np.abs(a).sum(axis=1).max())
    s = max(0, int(np.ceil(np.log2(norm))) + 1) if norm > 0.5 else 0
    x = a / (2.0 ** s)
    out, term = np.eye(len(a)), np.eye(len(a))
    for k in range(1, 18):
        term = term @ x / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


@lru_cache(maxsize=64)
def discretize(resp: Response, dt: float, has_position: bool) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold step of one axis: [p, v]+ = A [p, v] + B [r, u, a].

    tau = 0: p+ = p + dt v_dem, v+ = v_dem (the sampled single integrator).
    """
    k = resp.position_gain_per_s if has_position else 0.0
    if resp.tau_s <= 0.0:
        a = np.array([[1.0 - k * dt, 0.0], [-k, 0.0]])
        b = np.array([[k * dt, dt, 0.0], [k, 1.0, 0.0]])
        return a, b
    tau = resp.tau_s
    f = np.zeros((5, 5))
    f[0, 1] = 1.0
    f[1, 0], f[1, 1] = -k / tau, -1.0 / tau
    f[1, 2], f[1, 3], f[1, 4] = k / tau, 1.0 / tau, resp.accel_gain
    e = _expm(f * dt)
    return e[:2, :2].copy(), e[:2, 2:].copy()


def step(pos: np.ndarray, vel: np.ndarray, r: np.ndarray, u: np.ndarray, acc: np.ndarray, has_position: np.ndarray,
         model: ResponseModel, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One step of ``dt`` for many vehicles at once, each axis alike.

    pos, vel: (n, c) now. r, u, acc: (n, c) the effective target's position, velocity and
    acceleration (NaN where not given: u and acc count as 0; r is used only where
    ``has_position`` (n,) is true). Returns the new (pos, vel).
    """
    u = np.where(u == u, u, 0.0)  # NaN: not given
    acc = np.where(acc == acc, acc, 0.0)
    if has_position.all() or not has_position.any():  # one kind for the whole fleet (the usual case)
        kind = bool(has_position.all()) and len(has_position) > 0
        a, b = discretize(model.for_kind(kind), dt, kind)
        rr = r if kind else pos
        return (a[0, 0] * pos + a[0, 1] * vel + b[0, 0] * rr + b[0, 1] * u + b[0, 2] * acc,
                a[1, 0] * pos + a[1, 1] * vel + b[1, 0] * rr + b[1, 1] * u + b[1, 2] * acc)
    new_p, new_v = np.empty_like(pos), np.empty_like(vel)
    for kind in (False, True):
        rows = has_position if kind else ~has_position
        if not rows.any():
            continue
        a, b = discretize(model.for_kind(kind), dt, kind)
        p0, v0, uu, aa = pos[rows], vel[rows], u[rows], acc[rows]
        rr = r[rows] if kind else p0  # unused when K = 0
        new_p[rows] = a[0, 0] * p0 + a[0, 1] * v0 + b[0, 0] * rr + b[0, 1] * uu + b[0, 2] * aa
        new_v[rows] = a[1, 0] * p0 + a[1, 1] * v0 + b[1, 0] * rr + b[1, 1] * uu + b[1, 2] * aa
    return new_p, new_v


def delay_steps(resp: Response, dt: float) -> int:
    """The delay in whole steps of ``dt`` (how the simulator and the offline loop apply it)."""
    return int(round(resp.delay_s / dt))


BLOCK = 64  # steps per block of the recurrence (see _recurrence)
LEVELS = 2  # blocks of blocks: only the top level's BLOCK^LEVELS-step strides run in sequence


class _Level(NamedTuple):
    """One level's operators, transposed for rows of inputs: ``forced`` (2L, 2L), a block's
    states from a zero start; ``carry`` (2L, 2), what it adds to the next start; ``free``
    (2, 2L), its states from its start; ``last`` (2, 2), the next start from this one."""

    forced: np.ndarray
    carry: np.ndarray
    free: np.ndarray
    last: np.ndarray


def _forced_index() -> np.ndarray:
    """Where each entry of the transposed block Toeplitz [[m^(i-1-j) for i > j, else 0]]
    (rows j, q; columns i, p) sits in the flattened powers m^0..m^BLOCK, zero (slot BLOCK + 1)."""
    i = np.arange(BLOCK)
    d = i[None, :] - 1 - i[:, None]  # rows j, columns i
    d = np.where(d >= 0, d, BLOCK + 1)
    pq = np.arange(2)
    return (4 * d[:, None, :, None] + 2 * pq[None, None, None, :] + pq[None, :, None, None]).reshape(2 * BLOCK, 2 * BLOCK)


_FORCED_INDEX = _forced_index()


@lru_cache(maxsize=64)
def _block_operators(resp: Response, h: float, has_position: bool) -> tuple[_Level, ...]:
    """The recurrence's operators for m = a^(BLOCK^l), l = 0..LEVELS-1 (a: one step's matrix)."""
    m = discretize(resp, h, has_position)[0]
    levels = []
    for _ in range(LEVELS):
        powers = np.zeros((BLOCK + 2, 2, 2))  # m^0 .. m^BLOCK by doubling, and a zero
        powers[0], powers[1] = np.eye(2), m
        k = 2
        while k <= BLOCK:
            take = min(k, BLOCK + 1 - k)
            powers[k:k + take] = powers[:take] @ (powers[k - 1] @ m)
            k += take
        levels.append(_Level(powers.ravel()[_FORCED_INDEX], powers[BLOCK - 1::-1].transpose(1, 0, 2).reshape(2, 2 * BLOCK).T,
                             powers[:BLOCK].reshape(2 * BLOCK, 2).T, powers[BLOCK].T))
        m = powers[BLOCK]
    return tuple(levels)


def _recurrence(levels: tuple[_Level, ...], y: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """x_{k+1} = a x_k + y_k, k = 0..N-1, for c independent sequences (y: (c, N, 2), x0:
    (c, 2)); returns x_0..x_{N-1}, (c, N, 2).

    Blocked: within a block every state is a sum over powers of ``a``, one matrix product
    for all the blocks at once; the blocks' starts follow the same recurrence with
    a^BLOCK, solved the same way a level up, so that only the top level runs in sequence
    (the paper's 100 s at 5 ms steps: 5 steps, not 20,000).
    """
    op, up = levels[0], levels[1:]
    c, n, s = y.shape
    nb = -(-n // BLOCK)
    padded = np.zeros((c, nb * BLOCK, s))
    padded[:, :n] = y
    rows = padded.reshape(c * nb, BLOCK * s)  # one block's inputs per row
    carry = (rows @ op.carry).reshape(c, nb, s)
    if up and nb > 1:
        starts = _recurrence(up, carry, x0)
    else:
        starts = np.empty((c, nb, s))
        x = x0
        for bi in range(nb):
            starts[:, bi] = x
            x = x @ op.last + carry[:, bi]
    out = rows @ op.forced
    out += starts.reshape(c * nb, s) @ op.free
    return out.reshape(c, nb * BLOCK, s)[:, :n]


def simulate(resp: Response, has_position: bool, t_cmd: np.ndarray, targets: np.ndarray, t0: float, t_end: float,
             p0: np.ndarray, v0: np.ndarray, h: float = 0.005) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The response to a stream of targets, on a grid of step ``h`` from ``t0`` to ``t_end``.

    t_cmd: (M,) sending times, increasing. targets: (M, 3, c) [r, u, a] of c axes
    (r ignored without a position; NaN counts as 0). p0, v0: (c,) state at t0. The
    target sent at t_cmd[k] acts from t_cmd[k] + delay until the next one does; before
    the first, zero velocity. Returns (grid times, positions (N, c), velocities (N, c)).
    """
    g = np.arange(t0, t_end + 1e-9, h)
    k = np.searchsorted(t_cmd, g - resp.delay_s, side="right") - 1
    b = discretize(resp, h, has_position)[1]
    w = np.nan_to_num(targets).transpose(2, 0, 1)  # (c, M, 3)
    per = w @ (b if has_position else b * [0.0, 1.0, 1.0]).T  # each target's input to one step, (c, M, 2)
    y = per[:, np.maximum(k, 0)]  # (c, N, 2)
    y[:, k < 0] = 0.0
    x = _recurrence(_block_operators(resp, h, has_position), y, np.stack([p0, v0], axis=-1).astype(float))
    return g, x[:, :, 0].T, x[:, :, 1].T
