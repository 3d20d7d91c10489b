"""The controller's step types: its state between steps, what one step computed, the constants it reads.

Shared by the general step (:mod:`.controller`) and the fused step of the default world (:mod:`.planar_step`),
so both build the same objects. :class:`ControllerState` and :class:`EncoderHistory` are immutable;
:class:`StepOutput` is the layout of the published controller state (:mod:`.state_vector`).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.core.config import ControllerConfig
from dual_space_controller.core.trajectory import TrajectoryClock

Array = NDArray[np.float64]

__all__ = ['ControllerState', 'EncoderHistory', 'Phase', 'StepConstants', 'StepOutput']


class Phase(IntEnum):
    """Diagnostic phase of the dual-space law."""

    REACHING = 0     #: feature outside the image region (Cartesian term only)
    TRANSITION = 1   #: inside the image region, outside the Cartesian region (both terms)
    TRACKING = 2     #: inside both: Δε_r = 0, the trajectory clock runs, vision-only tracking


class EncoderHistory(NamedTuple):
    """Recent end-effector positions from the controller's kinematics, for latency compensation (immutable).

    ``t`` (s) increasing, ``r`` the positions h(q(t)) (m).
    """

    t: tuple[float, ...] = ()
    r: tuple[tuple[float, ...], ...] = ()

    def record(self, t: float, r: list[float], length: float) -> EncoderHistory:
        """This history with (t, r) appended and entries older than ``t - length`` dropped."""
        i = bisect.bisect_left(self.t, t - length)
        return EncoderHistory((*self.t[i:], t), (*self.r[i:], tuple(r)))

    def at(self, t: float) -> tuple[float, ...] | None:
        """R at time ``t`` by linear interpolation; None outside the history (or with fewer than 2 entries)."""
        ts = self.t
        if len(ts) < 2 or not ts[0] <= t <= ts[-1]:
            return None
        i = bisect.bisect_left(ts, t)
        if i == 0:
            return self.r[0]
        t0, t1 = ts[i - 1], ts[i]
        a = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        r0, r1 = self.r[i - 1], self.r[i]
        return tuple(p + a * (q - p) for p, q in zip(r0, r1, strict=True))


class ControllerState(NamedTuple):
    """Everything the controller carries from one step to the next (immutable).

    A NamedTuple: one is built every control period, and a frozen dataclass costs three times as much.
    """

    theta_hat: Array
    clock: TrajectoryClock
    t_v: float | None = None     #: first time the feature was inside the image region (s)
    steps: int = 0
    history: EncoderHistory = EncoderHistory()   #: only recorded with latency_compensation


@dataclass(slots=True)
class StepOutput:
    """Everything one step computed (for the command, diagnostics and tests); treat as read-only.

    Not frozen: a frozen dataclass of 27 fields costs ~4 us to build, a tenth of a control step. The fields
    and their order are the layout of the published controller state: do not reorder.
    """

    tau: Array          #: commanded torque (N m), after the optional limit
    tau_raw: Array      #: torque of (24) before the limit (N m)
    phase: Phase
    visible: bool       #: every feature point measured
    in_image_region: bool
    running: bool       #: the trajectory clock advances after this step (22)
    r: Array            #: end-effector position from the controller's kinematics (m)
    x_d: Array
    x_d_dot: Array
    x_a_dot: Array
    dxi_h: Array
    dxi_l: Array
    deps_r: Array
    f_h: Array
    s: Array
    q_dot_r: Array
    q_ddot_r: Array
    Y_d: Array
    theta_dot: Array
    P_c: float          #: image potential (13), including k_p α_x
    P_r: float          #: Cartesian potential (19), including k_p α_r
    V_hat: float        #: 1/2 s^T M(θ_hat) s + P_c + P_r (28 without the unknown Δθ term)
    image_error: float  #: ||x - x_d|| (V); NaN when not visible
    damping: float = 0.0      #: λ of the singularity guard (m); 0 away from singular configurations
    theta_held: bool = False  #: the update was refused: it would have made M(θ_hat) indefinite
    x_used: Array | None = None  #: the measurement after the timeout and latency handling


def _read_only(a: Array) -> Array:
    a.flags.writeable = False
    return a


class StepConstants:
    """The floats of one configuration that the step reads (rebuilt by set_config)."""

    def __init__(self, cfg: ControllerConfig) -> None:
        ir, cr, ad = cfg.image_region, cfg.cartesian_region, cfg.adaptation
        self.m2 = 2 * cfg.m
        self.x_d_of = cfg.desired_trajectory.evaluate_lists     #: x_d(τ) and its rates, lists
        self.lower: tuple[float, ...] = tuple(ir.lower.tolist())
        self.upper: tuple[float, ...] = tuple(ir.upper.tolist())
        self.N_h, self.N_l, self.a_h, self.a_l = ir.N_h, ir.N_l, ir.a_h, ir.a_l
        self.r_c: tuple[float, ...] = tuple(cr.center.tolist())
        self.r_w: tuple[float, ...] = tuple(cr.half_width.tolist())
        self.k_pa_x = cfg.gains.k_p * cfg.gains.alpha_x
        self.k_pa_r = cfg.gains.k_p * cfg.gains.alpha_r
        self.P_c_plateau = self.k_pa_x * 0.5 * cfg.m * (ir.a_h + ir.a_l)   # P_c with every f_h, f_l >= 0
        self.K_v: list[float] = cfg.gains.K_v.tolist()
        L_d = ad.L_d.tolist()
        self.L_d: list[float] = L_d * cfg.n_theta if len(L_d) == 1 else L_d
        self.adapt = ad.enabled
        self.tau_max: list[float] | None = None if cfg.torque_limit is None else cfg.torque_limit.tolist()
        self.theta_min: list[float] | None = None if ad.theta_min is None else ad.theta_min.tolist()
        self.theta_max: list[float] | None = None if ad.theta_max is None else ad.theta_max.tolist()
        self.hold = ad.keep_inertia_positive and ad.parameterization == 'planar_2link'
        self.sigma0 = cfg.singularity.sigma_threshold
        self.lambda_max = cfg.singularity.damping_max
        self.dt = cfg.control_period
        self.image_timeout = cfg.image_timeout
        self.latency_comp = cfg.latency_compensation
        self.history = cfg.encoder_history
        self.nan_x: list[float] = [math.nan] * self.m2
        self.nan_x_arr = _read_only(np.full(self.m2, math.nan))
        self.zero_x: list[float] = [0.0] * self.m2
        self.zero_p: list[float] = [0.0] * cfg.p
        self.inf_m: list[float] = [math.inf] * cfg.m
        self.zero_theta: list[float] = [0.0] * cfg.n_theta
        # the output's vectors in one flat array (see step): slices in the order of the fields
        sizes = (cfg.n, cfg.n, cfg.p, self.m2, self.m2, self.m2, self.m2, self.m2, cfg.p, cfg.m, cfg.n, cfg.n,
                 cfg.n, cfg.n_theta, cfg.n_theta)
        ends = np.cumsum(sizes).tolist()
        self.field_slices: tuple[slice, ...] = tuple(slice(e - k, e) for e, k in zip(ends, sizes, strict=True))
