"""Desired image trajectories x_d(τ) of Section IV and the trajectory clock of (22).

Each trajectory is a function of the trajectory clock ``τ`` (s), not of wall time: by (22) the desired velocity
is zero while the end effector is outside the Cartesian region (Δε_r != 0), so ``τ`` advances only while
Δε_r = 0 and starts at t_r, the first time the Cartesian region is reached. The paper's ``t - t_r`` is this
``τ`` (if the arm never leaves the region again after t_r they are equal).

All trajectories return ``(x_d, x_d_dot, x_d_ddot)`` (V, V/s, V/s^2), each of length 2m, analytically:
``evaluate`` as arrays, ``evaluate_lists`` as lists of floats (the control step's form; the same numbers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


Lists = tuple[list[float], list[float], list[float]]


class Trajectory(Protocol):
    """A desired image trajectory: ``evaluate(τ) -> (x_d, x_d_dot, x_d_ddot)``."""

    def evaluate(self, tau: float) -> tuple[Array, Array, Array]:
        """Desired position, velocity and acceleration at clock time ``tau`` (s)."""
        ...

    def evaluate_lists(self, tau: float) -> Lists:
        """:meth:`evaluate` as lists of floats."""
        ...


def _arrays(lists: Lists) -> tuple[Array, Array, Array]:
    return np.array(lists[0]), np.array(lists[1]), np.array(lists[2])


def _ramp(k: float, tau: float) -> tuple[float, float, float]:
    """``E = 1 - exp(-k τ)`` and its first two derivatives (the paper's smoothing factor)."""
    e = math.exp(-k * tau)
    return 1.0 - e, k * e, -k * k * e


@dataclass(frozen=True)
class ConstantPoint:
    """A constant set-point ``x_d = origin`` (regulation)."""

    origin: Array

    def evaluate(self, tau: float) -> tuple[Array, Array, Array]:
        """``x_d = origin``, zero velocity and acceleration."""
        return _arrays(self.evaluate_lists(tau))

    def evaluate_lists(self, tau: float) -> Lists:
        """:meth:`evaluate` as lists."""
        z = [0.0] * self.origin.shape[0]
        return self.origin.tolist(), z, z.copy()


@dataclass(frozen=True)
class LineTrajectory:
    """First experiment: ``x_d = origin + velocity τ (1 - e^(-k τ))``.

    The paper: ``x_dh = -0.55 - 0.002 (t - t_r)(1 - e^(-k (t - t_r)))``, same for x_dv from 0.71, i.e.
    origin = (-0.55, 0.71) V, velocity = (-0.002, -0.002) V/s. Its velocity at τ = 0 is zero, so x_d_dot is
    continuous when the clock starts. Example: k = 1, τ = 1 gives x_d = origin + velocity * 0.632...
    """

    origin: Array
    velocity: Array
    k: float
    _vel: tuple[float, ...] = field(init=False, repr=False, compare=False, default=())
    _pairs: tuple[tuple[float, float], ...] = field(init=False, repr=False, compare=False, default=())

    def evaluate(self, tau: float) -> tuple[Array, Array, Array]:
        """Position, velocity and acceleration of the ramped line."""
        return _arrays(self.evaluate_lists(tau))

    def evaluate_lists(self, tau: float) -> Lists:
        """:meth:`evaluate` as lists."""
        E, dE, ddE = _ramp(self.k, tau)
        # d/dτ [τ E] = E + τ E',  d²/dτ² [τ E] = 2 E' + τ E''
        a, b, c = tau * E, E + tau * dE, 2.0 * dE + tau * ddE
        vel = self._vel
        return [o + v * a for o, v in self._pairs], [v * b for v in vel], [v * c for v in vel]

    def __post_init__(self) -> None:
        object.__setattr__(self, '_vel', tuple(self.velocity.tolist()))
        object.__setattr__(self, '_pairs', tuple(zip(self.origin.tolist(), self.velocity.tolist(), strict=True)))


@dataclass(frozen=True)
class EllipseTrajectory:
    """Second experiment: ``x_dh = c_h + A_h cos(ω τ + φ) E(τ)``, ``x_dv = c_v + A_v sin(ω τ + φ) E(τ)``.

    The paper: c = (-0.57, 0.69) V, A = (0.026, 0.028) V, ω = 12 rad/s, φ = π, E = 1 - e^(-k τ). Its
    horizontal velocity at τ = 0 is ``A_h cos(φ) k = -0.026 k`` V/s, not zero: x_d_dot jumps when the clock
    starts at t_r (V then jumps too).
    """

    center: Array
    amplitude: Array
    omega: float
    phase: float
    k: float
    _points: tuple[tuple[tuple[float, float], tuple[float, float]], ...] = field(init=False, repr=False,
                                                                                  compare=False, default=())

    def evaluate(self, tau: float) -> tuple[Array, Array, Array]:
        """Position, velocity and acceleration of the ramped ellipse (h: cos, v: sin, for every point)."""
        return _arrays(self.evaluate_lists(tau))

    def evaluate_lists(self, tau: float) -> Lists:
        """:meth:`evaluate` as lists."""
        e = math.exp(-self.k * tau)          # the ramp E = 1 - e^(-k τ) and its rates (_ramp)
        E, dE, ddE = 1.0 - e, self.k * e, -self.k * self.k * e
        w = self.omega
        c, s = math.cos(w * tau + self.phase), math.sin(w * tau + self.phase)
        ww = -w * w
        # per point: g = A trig, g' and g'' = -ω² g of h (cos) and v (sin), on floats (2m values)
        pos: list[float] = []
        vel: list[float] = []
        acc: list[float] = []
        for (ch, ah), (cv, av) in self._points:
            g, g1 = ah * c, -ah * w * s
            gv, gv1 = av * s, av * w * c
            g2, gv2 = ww * g, ww * gv
            pos += (ch + g * E, cv + gv * E)
            vel += (g1 * E + g * dE, gv1 * E + gv * dE)
            acc += (g2 * E + 2.0 * g1 * dE + g * ddE, gv2 * E + 2.0 * gv1 * dE + gv * ddE)
        return pos, vel, acc

    def __post_init__(self) -> None:
        # (centre, amplitude) per coordinate as floats, once (the step evaluates this every period)
        pairs = tuple(zip(self.center.tolist(), self.amplitude.tolist(), strict=True))
        object.__setattr__(self, '_points', tuple(zip(pairs[0::2], pairs[1::2], strict=True)))


class TrajectoryClock(NamedTuple):
    """State of the clock of (22): ``tau`` (s) advances only while Δε_r = 0; ``t_r`` is the first such time.

    Immutable (a NamedTuple: built every control period, three times cheaper than a frozen dataclass).
    """

    tau: float = 0.0
    t_r: float | None = None

    def advance(self, t: float, dt: float, running: bool) -> TrajectoryClock:
        """The clock after one control period ``dt`` at time ``t`` with (22)'s condition ``running``."""
        if not running:
            return self
        return TrajectoryClock(self.tau + dt, self.t_r if self.t_r is not None else t)


def sample(traj: Trajectory, horizon: float, step: float = 0.005) -> Array:
    """``x_d`` at clock times 0, step, ..., horizon (for start-up checks), shape (K, 2m)."""
    n = max(1, math.ceil(horizon / step)) + 1
    evaluate = traj.evaluate_lists     # the same numbers as evaluate, without three arrays per sample
    return np.array([evaluate(i * horizon / (n - 1))[0] for i in range(n)])
