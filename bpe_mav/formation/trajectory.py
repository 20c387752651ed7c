"""Desired formations that move by a similarity motion (paper, section V and Remark 2).

    p*_i(t) = c + u t + s(t) R(t) (q_i - c),   s(t) = exp(lambda t),   R(t) = exp(omega t K)

with q_i the desired positions at t = 0, c the rotation centre at t = 0, u the
translation velocity, omega the rotation rate about the unit axis a (K = [a]x; in
2-D the axis is the plane's normal) and lambda the scale rate. The desired
velocity is exact:

    v*_i(t) = u + s(t) (lambda I + omega K) R(t) (q_i - c).

Bearings of such a motion are g*_ij(t) = R(t) g*_ij(0): they change only through
the rotation, which is what makes the formation bearing persistently exciting.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def skew(axis: np.ndarray) -> np.ndarray:
    """K = [a]x for a unit 3-vector, or the 2-D generator [[0, -1], [1, 0]] for d = 2."""
    if axis.shape == (2,) or axis.size == 0:
        return np.array([[0.0, -1.0], [1.0, 0.0]])
    x, y, z = axis
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation(generator: np.ndarray, angle_rad: np.ndarray | float) -> np.ndarray:
    """exp(angle K) for a unit generator K (Rodrigues); shape (..., d, d) for array angles."""
    a = np.asarray(angle_rad, dtype=float)[..., None, None]
    d = generator.shape[0]
    k2 = generator @ generator
    # For d = 2, K^2 = -I so this is the usual [[cos, -sin], [sin, cos]].
    return np.eye(d) + np.sin(a) * generator + (1.0 - np.cos(a)) * k2


@dataclass(frozen=True, slots=True, eq=False)
class SimilarityMotion:
    """A desired formation trajectory p*(t), v*(t).

    shape_m: (n, d) desired positions q_i at t = 0 (m).
    center_m: (d,) rotation centre c at t = 0 (m).
    velocity_m_s: (d,) translation velocity u (m/s).
    rotation_rate_rad_s: omega (rad/s), positive counter-clockwise about the axis.
    axis: (d,) unit rotation axis; ignored in 2-D.
    scale_rate_per_s: lambda (1/s).
    """

    shape_m: np.ndarray
    center_m: np.ndarray
    velocity_m_s: np.ndarray
    rotation_rate_rad_s: float = 0.0
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    scale_rate_per_s: float = 0.0
    # R(a) (q_i - c) = rel + sin(a) rel K^T + (1 - cos a) rel (K^2)^T (Rodrigues), the three
    # terms (3, n, d) fixed per motion: p*(t) is then broadcasting, with no matrix per instant
    _terms: np.ndarray = field(init=False, repr=False, compare=False)
    # the motion's parameters as bytes: equal motions, made apart, share a batch (controller/law.py)
    key: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        k = self.generator
        rel = self.shape_m - self.center_m
        object.__setattr__(self, "_terms", np.stack([rel, rel @ k.T, rel @ (k @ k).T]))
        object.__setattr__(self, "key", (self.shape_m.tobytes(), self.center_m.tobytes(), self.velocity_m_s.tobytes(),
                                         float(self.rotation_rate_rad_s), np.asarray(self.axis, dtype=float).tobytes(),
                                         float(self.scale_rate_per_s)))

    @property
    def n(self) -> int:
        return self.shape_m.shape[0]

    @property
    def d(self) -> int:
        return self.shape_m.shape[1]

    @property
    def generator(self) -> np.ndarray:
        """K, the unit rotation generator (d, d)."""
        return skew(self.axis if self.d == 3 else np.zeros(2))

    def positions(self, t_s: float | np.ndarray, agents: np.ndarray | list[int] | None = None) -> np.ndarray:
        """p*(t): (n, d) for a scalar time, (N, n, d) for an array of N times (m); with
        ``agents`` (k indices), those agents' rows only: (k, d) or (N, k, d)."""
        t = np.asarray(t_s, dtype=float)
        a = (self.rotation_rate_rad_s * t)[..., None, None]
        rel, rel_k, rel_k2 = self._terms if agents is None else self._terms[:, agents]
        rotated = rel + np.sin(a) * rel_k + (1.0 - np.cos(a)) * rel_k2  # row i is R (q_i - c)
        if self.scale_rate_per_s:
            rotated = np.exp(self.scale_rate_per_s * t)[..., None, None] * rotated
        return self.center_m + self.velocity_m_s * t[..., None, None] + rotated

    def positions_at(self, t_s: np.ndarray, agents: np.ndarray) -> np.ndarray:
        """p*_agents[k](t_s[k]) for N (time, agent) pairs: (N, d) (m); element for element the
        same arithmetic as positions(), so each pair equals its entry there."""
        t = np.asarray(t_s, dtype=float)
        a = (self.rotation_rate_rad_s * t)[:, None]
        rel, rel_k, rel_k2 = self._terms[:, agents]
        rotated = rel + np.sin(a) * rel_k + (1.0 - np.cos(a)) * rel_k2
        if self.scale_rate_per_s:
            rotated = np.exp(self.scale_rate_per_s * t)[:, None] * rotated
        return self.center_m + self.velocity_m_s * t[:, None] + rotated

    def velocities(self, t_s: float | np.ndarray) -> np.ndarray:
        """v*(t): (n, d) or (N, n, d) (m/s), the exact time derivative of positions()."""
        t = np.asarray(t_s, dtype=float)
        k = self.generator
        r = rotation(k, self.rotation_rate_rad_s * t)
        gen = self.scale_rate_per_s * np.eye(self.d) + self.rotation_rate_rad_s * k
        s = np.exp(self.scale_rate_per_s * t)[..., None, None]
        rel = self.shape_m - self.center_m
        moved = rel @ np.swapaxes(gen @ r, -1, -2)
        return self.velocity_m_s + s * moved

    def relative(self, i: int, j: int, t_s: float) -> np.ndarray:
        """p*_ij(t) = p*_j(t) - p*_i(t), shape (d,) (m)."""
        t = float(t_s)
        r = rotation(self.generator, self.rotation_rate_rad_s * t)
        return np.exp(self.scale_rate_per_s * t) * (r @ (self.shape_m[j] - self.shape_m[i]))
