"""The dual task-space adaptive controller: sliding vector (23), torque (24), adaptation (25), V (28).

One control step takes the measured joint state (q, q_dot), the measured image features x (V; NaN for a point
the camera does not see) and the controller state (θ_hat, trajectory clock, encoder history), and returns the
torque, the new state and diagnostics. No middleware, no I/O: the same object runs in the offline loop and in
the ROS node, and ``step(state, ...)`` depends only on its arguments and the configuration.

With ``ξ = Δξ_h + Δξ_l`` (16)-(17), ``ε = Δε_r`` (21), ``x_a_dot`` the reference vector and the controller's
own models J_m(q) (kinematics) and J_I(r) (camera calibration):

    w        = J_I^+ x_a_dot + α_x J_I^T ξ - α_r ε                       (task-space reference rate, m/s)
    q_dot_r  = J_m^+ w,       s = q_dot - q_dot_r                          (23)
    q_ddot_r = (d/dt J_m^+) w + J_m^+ w_dot                                (analytic, contains ∂²f/∂Δx²)
    τ        = k_p α_x J_m^T J_I^T ξ - k_p α_r J_m^T ε - K_v s + Y_d θ_hat  (24)
    θ_hat'   = -L_d Y_d^T s                                                 (25)

The adaptation (25) is integrated with the explicit Euler rule over one control period.

Seams (chosen once per configuration, :meth:`DualSpaceController.set_config`): the controller's models
(:mod:`.models`: general pinocchio/numpy, or the planar arm with an affine camera on floats), the reference
law (:mod:`.laws`: the paper's law on arrays or on floats, or the cartesian_only baseline) and the regressor
(pinocchio's, or the planar_2link set in closed form). The step itself is written once.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.core.config import ControllerConfig, planar_inertia_positive
from dual_space_controller.core.errors import ConfigError, ConfigWarning, MeasurementError
from dual_space_controller.core.kinematics import ArmKinematics, damping, load_urdf_model, scale_link_lengths
from dual_space_controller.core.laws import (
    CartesianTrackingLaw,
    DualSpaceLaw,
    DualSpaceLaw2x2,
    Reference,
    ReferenceLaw,
    RegionTerms,
)
from dual_space_controller.core.models import (
    AdaptiveDynamics,
    Kin,
    Planar2LinkDynamics,
    PlanarAffineModel,
    TaskModel,
    select_models,
)
from dual_space_controller.core.params import resolve_config_path
from dual_space_controller.core.planar_step import PlanarAffineStep
from dual_space_controller.core.regions import cartesian_terms_floats, image_terms_floats
from dual_space_controller.core.regressor import Regressor
from dual_space_controller.core.step_types import (
    ControllerState,
    EncoderHistory,
    Phase,
    StepConstants,
    StepOutput,
)
from dual_space_controller.core.trajectory import TrajectoryClock

Array = NDArray[np.float64]

__all__ = ['ControllerState', 'DualSpaceController', 'EncoderHistory', 'Phase', 'StepOutput', 'lyapunov',
           'lyapunov_rows', 'planar_inertia_positive']


class DualSpaceController:
    """The paper's controller with its own kinematic model, camera calibration and dynamic estimates.

    ``fast=False`` forces the general models and law (the tests compare both paths); ``fused=False`` keeps
    the fast seams but not the fused step of the default world (:mod:`.planar_step`; the tests compare them).
    """

    def __init__(self, cfg: ControllerConfig, *, fast: bool = True, fused: bool = True) -> None:
        model = load_urdf_model(resolve_config_path(cfg.urdf_file), cfg.joint_names)
        if cfg.kinematic_scale != 1.0:
            scale_link_lengths(model, cfg.kinematic_scale)
        self.kin = ArmKinematics(model, cfg.end_effector_frame)
        self.reg = Regressor(model, cfg.adaptation.parameterization)
        self.n_theta = self.reg.size     #: size of θ_hat in the chosen parameterization
        self._allow_fast = fast
        self._allow_fused = fast and fused
        for text in cfg.warnings:
            warnings.warn(text, ConfigWarning, stacklevel=2)
        self.cfg = cfg
        self._configure(cfg)

    def _configure(self, cfg: ControllerConfig) -> None:
        """Choose the seams and cache the constants of one configuration."""
        g = cfg.gains
        if cfg.controller_type == 'cartesian_only':
            law: ReferenceLaw = CartesianTrackingLaw(cfg.cameras, cfg.cartesian_tracking.lambda_,
                                                     cfg.cartesian_tracking.stiffness)
        else:
            law = DualSpaceLaw(g.k_p, g.alpha_x, g.alpha_r, use_cartesian=cfg.controller_type == 'dual_space')
        model, dyn = select_models(self.kin, self.reg, cfg.cameras,
                                   general_law=cfg.controller_type == 'cartesian_only', fast=self._allow_fast)
        if model.floats:
            law = DualSpaceLaw2x2(g.k_p, g.alpha_x, g.alpha_r, use_cartesian=law.uses_cartesian_region)
        self.model: TaskModel = model
        self.law: ReferenceLaw = law
        self.dyn: AdaptiveDynamics = dyn
        self._c = StepConstants(cfg)
        self._fused: PlanarAffineStep | None = None
        if self._allow_fused and isinstance(model, PlanarAffineModel) and isinstance(law, DualSpaceLaw2x2) \
                and isinstance(dyn, Planar2LinkDynamics):
            self._fused = PlanarAffineStep(self._c, model.kin, model.J_I, model.J_I_pinv,
                                           (g.k_p, g.alpha_x, g.alpha_r), use_cartesian=law.uses_cartesian_region,
                                           compensate=self._compensate_floats)

    @property
    def fast_path(self) -> bool:
        """Whether the float models and law are in use (the default world's case)."""
        return self.model.floats

    @property
    def fused_path(self) -> bool:
        """Whether :meth:`step` runs the fused step of :mod:`.planar_step` (the default world's case)."""
        return self._fused is not None

    def set_config(self, cfg: ControllerConfig) -> None:
        """Apply a new configuration (gains); call between steps, at the top of a cycle."""
        if cfg.adaptation.parameterization != self.cfg.adaptation.parameterization:
            raise ConfigError('adaptation.parameterization', cfg.adaptation.parameterization,
                              'is structural and cannot change at run time')
        self.cfg = cfg
        self._configure(cfg)

    def initial_state(self) -> ControllerState:
        """θ_hat = θ_hat0, clock at zero, empty encoder history."""
        return ControllerState(theta_hat=np.array(self.cfg.initial_theta_hat), clock=TrajectoryClock())

    # -- the step -------------------------------------------------------------------------------------------

    def step(self, state: ControllerState, t: float, q: Array, q_dot: Array, x: Array,
             x_stamp: float | None = None) -> tuple[Array, ControllerState, StepOutput]:
        """One control step at time ``t`` (s). ``x`` (2m,) V, NaN where a point is not visible.

        ``x_stamp`` (s) is the capture time of ``x`` when known: a measurement older than ``image_timeout`` is
        treated as not visible (holding an old image point is dangerous), and with ``latency_compensation``
        it is moved to the present, ``x += J_I (h(q_now) - h(q_capture))``, from the encoder history.
        """
        if self._fused is not None:     # the default world's case: the same step, fused (planar_step)
            return self._fused.step(state, t, q, q_dot, x, x_stamp)
        c = self._c
        n = self.cfg.n
        if q.shape != (n,) or q_dot.shape != (n,):
            raise MeasurementError(f'q and q_dot must have shape ({n},), got {q.shape} and {q_dot.shape}')
        if x.shape != (c.m2,):
            raise MeasurementError(f'x must have shape ({c.m2},), got {x.shape}')
        ql, qdl, theta = q.tolist(), q_dot.tolist(), state.theta_hat.tolist()
        kin = self.model.evaluate(ql, qdl)                        # the controller's models (1)-(3)
        # singularity guard: λ = 0 away from singular configurations
        lam = 0.0 if kin.sigma >= c.sigma0 else damping(kin.sigma, c.sigma0, c.lambda_max)
        history = state.history.record(t, kin.r, c.history) if c.latency_comp else state.history
        x_used, xl = self._measurement(t, kin.r, kin.J_I, x, x_stamp, history)
        rt = self._regions(kin, xl, state.clock.tau)                              # (8)-(22)
        ref = self.law.reference(kin, lam, qdl, rt)                               # (23)
        Y, tau_raw, tau, T_hat = self._torque(ql, qdl, ref, theta)                # (24)
        theta_dot, theta_new, held = self._adapt(Y, ref.s, theta)                  # (25)

        # every vector of the output (and θ_hat of the new state) from one array: one allocation, views
        flat = np.array([*tau, *tau_raw, *kin.r, *rt.x_d, *rt.x_d_dot, *rt.x_a_dot, *rt.dxi_h, *rt.dxi_l,
                         *rt.eps, *rt.f_h, *ref.s, *ref.q_dot_r, *ref.q_ddot_r, *theta_dot, *theta_new])
        fs = c.field_slices
        tau_arr = flat[fs[0]]
        new_state = ControllerState(flat[fs[14]], state.clock.advance(t, c.dt, rt.running),
                                    state.t_v if state.t_v is not None or not rt.in_image else t,
                                    state.steps + 1, history)
        V_hat = T_hat + rt.P_c + rt.P_r
        phase = (Phase.TRACKING if rt.in_cartesian else Phase.TRANSITION) if rt.in_image else Phase.REACHING
        out = StepOutput(
            tau_arr, tau_arr if tau is tau_raw else flat[fs[1]], phase, rt.visible, rt.in_image, rt.running,
            flat[fs[2]], flat[fs[3]], flat[fs[4]], flat[fs[5]], flat[fs[6]], flat[fs[7]], flat[fs[8]], flat[fs[9]],
            flat[fs[10]], flat[fs[11]], flat[fs[12]], self.dyn.matrix(Y), flat[fs[13]], rt.P_c, rt.P_r, V_hat,
            rt.image_error, lam, held, x_used)
        return tau_arr, new_state, out

    def _regions(self, kin: Kin, xl: list[float], tau: float) -> RegionTerms:
        """Cartesian region (18)-(21), the desired trajectory and its clock (22), image region (8)-(17)."""
        c = self._c
        law = self.law
        if law.uses_cartesian_region:
            ct = cartesian_terms_floats(kin.r, kin.r_dot, c.r_c, c.r_w)
            eps, eps_dot, in_cartesian, P_r = ct.deps_r, ct.deps_r_dot, ct.inside, c.k_pa_r * ct.potential
        else:
            eps, eps_dot, in_cartesian, P_r = c.zero_p, c.zero_p, True, 0.0
        visible = all(map(math.isfinite, xl))
        running = (in_cartesian and visible) or law.clock_always_runs
        x_d, x_d_dot, x_d_ddot = c.x_d_of(tau)
        if not running:   # frozen outside the Cartesian region or without vision
            x_d_dot = x_d_ddot = c.zero_x
        if not visible:   # outside the image region: region errors zero, P_c at its plateau
            z = c.zero_x
            return RegionTerms(x_d, x_d_dot, x_d_ddot, z, z, z, z, eps, eps_dot, z, z, c.inf_m, c.P_c_plateau, P_r,
                               False, False, in_cartesian, running, math.nan)
        it = image_terms_floats(xl, x_d, x_d_dot, x_d_ddot, kin.x_dot, c.lower, c.upper, c.N_h, c.N_l, c.a_h,
                                c.a_l)
        return RegionTerms(x_d, x_d_dot, x_d_ddot, it.xi, it.xi_dot, it.x_a_dot, it.x_a_ddot, eps, eps_dot,
                           it.dxi_h, it.dxi_l, it.f_h, c.k_pa_x * it.potential, P_r, True, it.inside, in_cartesian,
                           running, math.dist(xl, x_d))

    def _measurement(self, t: float, r: list[float], J_I: Any, x: Array, x_stamp: float | None,
                     history: EncoderHistory) -> tuple[Array, list[float]]:
        """Stale measurements -> not visible; latency compensation from the encoder history (r = h(q_now))."""
        c = self._c
        if x_stamp is None:
            return x, x.tolist()
        age = t - x_stamp
        if c.image_timeout > 0.0 and age > c.image_timeout + 1e-12:
            return c.nan_x_arr, c.nan_x
        if not c.latency_comp or age <= 0.0:
            return x, x.tolist()
        r_cap = history.at(x_stamp)
        if r_cap is None:
            return x, x.tolist()
        dr = np.array([a - b for a, b in zip(r, r_cap, strict=True)])
        if self.model.floats:
            J_I = np.reshape(J_I, (c.m2, len(dr)))
        out: Array = x + J_I @ dr
        return out, out.tolist()

    def _compensate_floats(self, t: float, r: list[float], x: Array, x_stamp: float, history: EncoderHistory
                           ) -> tuple[Array, list[float]]:
        """:meth:`_measurement` for the fused step (float model: J_I row-major)."""
        return self._measurement(t, r, self.model.J_I, x, x_stamp, history)   # type: ignore[attr-defined]

    def _torque(self, q: list[float], q_dot: list[float], ref: Reference, theta: list[float]
                ) -> tuple[Any, list[float], list[float], float]:
        """(24): ``τ = force - K_v s + Y_d θ_hat``, then the optional limit; (Y_d, τ_raw, τ, 1/2 s^T M(θ_hat) s)."""
        c = self._c
        Y, tau_raw, T_hat = self.dyn.torque(q, q_dot, ref, theta, c.K_v)
        if c.tau_max is None:
            return Y, tau_raw, tau_raw, T_hat
        return Y, tau_raw, [min(max(v, -lim), lim) for v, lim in zip(tau_raw, c.tau_max, strict=True)], T_hat

    def _adapt(self, Y: Any, s: list[float], theta: list[float]) -> tuple[list[float], list[float], bool]:
        """(25) by explicit Euler, the box projection and the positive-inertia hold; (θ_dot, θ_new, held)."""
        c = self._c
        if not c.adapt:
            return c.zero_theta, theta, False
        theta_dot = self.dyn.theta_rate(Y, s, c.L_d)
        dt = c.dt
        new = [th + dt * td for th, td in zip(theta, theta_dot, strict=True)]
        if c.theta_min is not None:     # projection onto the box (coordinate clipping; L_d diagonal)
            new = [max(v, lo) for v, lo in zip(new, c.theta_min, strict=True)]
        if c.theta_max is not None:
            new = [min(v, hi) for v, hi in zip(new, c.theta_max, strict=True)]
        if c.hold and not planar_inertia_positive(new):
            return theta_dot, theta, True
        return theta_dot, new, False


def lyapunov(kinetic: float, P_c: float, P_r: float, dtheta: Array | list[float], L_d: Array | list[float]
             ) -> float:
    """Lyapunov-like function (28): ``1/2 s^T M s + P_c + P_r + 1/2 Δθ^T L_d^-1 Δθ`` (L_d diagonal).

    ``kinetic`` is ``1/2 s^T M(q) s`` (the kinetic energy of the arm at velocity s, J); ``L_d`` has one value
    or one per parameter. Arrays or lists of floats (the same arithmetic either way).
    """
    d = dtheta.tolist() if isinstance(dtheta, np.ndarray) else dtheta
    ls = L_d.tolist() if isinstance(L_d, np.ndarray) else L_d
    if len(ls) == 1:
        ls = ls * len(d)
    quad = 0.0
    for di, li in zip(d, ls, strict=True):
        quad += di * (di / li)
    return float(kinetic + P_c + P_r + 0.5 * quad)


def lyapunov_rows(kinetic: Array, P_c: Array, P_r: Array, dtheta: Array, L_d: Array | list[float]) -> Array:
    """:func:`lyapunov` of K steps at once: ``kinetic``, ``P_c``, ``P_r`` (K,), ``dtheta`` (K, n_theta).

    The same operations in the same order, element by element (numpy's elementwise arithmetic rounds as
    Python floats do), so each entry equals :func:`lyapunov` of its row bit for bit.
    """
    ls = L_d.tolist() if isinstance(L_d, np.ndarray) else list(L_d)
    if len(ls) == 1:
        ls = ls * dtheta.shape[1]
    if len(ls) != dtheta.shape[1]:
        raise ValueError(f'L_d has {len(ls)} values, dtheta {dtheta.shape[1]} columns')
    quad = np.zeros(dtheta.shape[0])
    for j, li in enumerate(ls):
        d = dtheta[:, j]
        quad = quad + d * (d / li)
    out: Array = kinetic + P_c + P_r + 0.5 * quad
    return out
