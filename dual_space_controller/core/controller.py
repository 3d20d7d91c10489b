"""The dual task-space adaptive controller: sliding vector (23), torque (24), adaptation (25), V (28).

One control step takes the measured joint state (q, q_dot), the measured image features x (V; NaN for a point
the camera does not see) and the controller state (θ_hat, trajectory clock), and returns the torque, the new
state and diagnostics. No middleware, no I/O: the same object runs in the offline loop and in the ROS node.

With ``ξ = Δξ_h + Δξ_l`` (16)-(17), ``ε = Δε_r`` (21), ``x_a_dot`` the reference vector and the controller's
own models J_m(q) (kinematics) and J_I(r) (camera calibration):

    w        = J_I^+ x_a_dot + α_x J_I^T ξ - α_r ε                       (task-space reference rate, m/s)
    q_dot_r  = J_m^+ w,       s = q_dot - q_dot_r                          (23)
    q_ddot_r = (d/dt J_m^+) w + J_m^+ w_dot                                (analytic, contains ∂²f/∂Δx²)
    τ        = k_p α_x J_m^T J_I^T ξ - k_p α_r J_m^T ε - K_v s + Y_d θ_hat  (24)
    θ_hat'   = -L_d Y_d^T s                                                 (25)

The adaptation (25) is integrated with the explicit Euler rule over one control period.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.core.camera_model import AffineCamera
from dual_space_controller.core.config import ControllerConfig
from dual_space_controller.core.errors import ConfigError, MeasurementError
from dual_space_controller.core.kinematics import (
    ArmKinematics,
    damped_right_pinv,
    damped_right_pinv_rate,
    damping,
    left_pinv,
    left_pinv_rate,
    load_urdf_model,
    right_pinv,
    right_pinv_rate,
    scale_link_lengths,
    smallest_singular_value,
)
from dual_space_controller.core.params import resolve_config_path
from dual_space_controller.core.regions import cartesian_terms, image_terms
from dual_space_controller.core.regressor import Regressor
from dual_space_controller.core.trajectory import TrajectoryClock

Array = NDArray[np.float64]


class Phase(IntEnum):
    """Diagnostic phase of the dual-space law."""

    REACHING = 0     #: feature outside the image region (Cartesian term only)
    TRANSITION = 1   #: inside the image region, outside the Cartesian region (both terms)
    TRACKING = 2     #: inside both: Δε_r = 0, the trajectory clock runs, vision-only tracking


@dataclass(frozen=True)
class ControllerState:
    """What the controller carries from one step to the next."""

    theta_hat: Array
    clock: TrajectoryClock
    t_v: float | None = None     #: first time the feature was inside the image region (s)
    steps: int = 0


@dataclass(slots=True)
class StepOutput:
    """Everything one step computed (for the command, diagnostics and tests); treat as read-only.

    Not frozen: a frozen dataclass of 27 fields costs ~4 us to build, a tenth of a control step.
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


class DualSpaceController:
    """The paper's controller with its own kinematic model, camera calibration and dynamic estimates."""

    def __init__(self, cfg: ControllerConfig) -> None:
        v = cfg.values
        model = load_urdf_model(resolve_config_path(v['urdf_file']), v['joint_names'])
        if v['kinematic_scale'] != 1.0:
            scale_link_lengths(model, float(v['kinematic_scale']))
        self.kin = ArmKinematics(model, v['end_effector_frame'])
        self.reg = Regressor(model, v['adaptation.parameterization'])
        if cfg.theta_hat0.shape[0] == 0:     # from the controller URDF's inertials (its nominal model)
            pi = np.concatenate([model.inertias[j].toDynamicParameters() for j in range(1, model.njoints)])
            self._theta0 = self.reg.base_from_inertial(pi) * float(v['adaptation.initial_scale'])
        elif self.reg.size != cfg.theta_hat0.shape[0]:
            raise ConfigError('adaptation.theta_hat0', v['adaptation.theta_hat0'],
                              f'must have {self.reg.size} values for parameterization '
                              f"{v['adaptation.parameterization']}")
        else:
            self._theta0 = cfg.theta_hat0.copy()
        self.n_theta = self.reg.size     #: size of θ_hat in the chosen parameterization
        for name, box in (('adaptation.theta_min', cfg.theta_min), ('adaptation.theta_max', cfg.theta_max)):
            if box is not None and box.shape[0] != self.n_theta:
                raise ConfigError(name, v[name], f'must be empty or have {self.n_theta} values')
        if cfg.theta_min is not None and cfg.theta_max is not None and np.any(cfg.theta_min > cfg.theta_max):
            raise ConfigError('adaptation.theta_min', v['adaptation.theta_min'], 'must not exceed adaptation.theta_max')
        if (cfg.theta_min is not None and np.any(self._theta0 < cfg.theta_min)) or \
                (cfg.theta_max is not None and np.any(self._theta0 > cfg.theta_max)):
            raise ConfigError('adaptation.theta_hat0', self._theta0.tolist(),
                              'must lie inside [adaptation.theta_min, adaptation.theta_max]')
        self._planar = v['adaptation.parameterization'] == 'planar_2link'
        if self._planar and not planar_inertia_positive(self._theta0):
            raise ConfigError('adaptation.theta_hat0', self._theta0.tolist(),
                              'gives an indefinite inertia M(theta) for some q: needs θ2 > 0 and θ2 (θ1 - θ2) > θ3²')
        self._hist_t: deque[float] = deque()
        self._hist_r: deque[Array] = deque()
        if cfg.L_d.shape[0] not in (1, self.reg.size):
            raise ConfigError('adaptation.L_d', v['adaptation.L_d'],
                              f'must have one value or {self.reg.size} (the size of theta_hat)')
        if self.kin.p > cfg.n:
            raise ConfigError('joint_names', v['joint_names'], f'need n >= p = {self.kin.p} joints')
        self.cfg = cfg
        self._square = self.kin.p == cfg.n
        self._cache(cfg)

    def _cache(self, cfg: ControllerConfig) -> None:
        """Constants of one configuration (recomputed when the configuration changes)."""
        self._lower = tuple(cfg.lower.tolist())
        self._upper = tuple(cfg.upper.tolist())
        self._r_c = tuple(cfg.r_c.tolist())
        self._r_w = tuple(cfg.r_w.tolist())
        self._zero_x = np.zeros(2 * cfg.m)
        self._nan_x = np.full(2 * cfg.m, np.nan)
        self._zero_p = np.zeros(self.kin.p)
        self._inf_m = np.full(cfg.m, np.inf)
        # (J_I, J_I^T, J_I^+) when every camera is affine (J_I constant, J_I_dot = 0), else None
        self._J_I_const: tuple[Array, Array, Array] | None = None
        if all(isinstance(c, AffineCamera) for c in cfg.camera.cameras):
            J_I = np.array(cfg.camera.jacobian(cfg.r_c))
            self._J_I_const = (J_I, J_I.T.copy(), left_pinv(J_I))
        # The default world's case (2 joints, planar r, one affine camera) runs the sliding-vector algebra on
        # Python floats: numpy's ~1 us per call on 2-vectors was a third of the step. Both paths are tested
        # to agree (test_core.py::test_float_path_equals_the_array_path).
        self._fast = self._J_I_const is not None and cfg.n == 2 and self.kin.p == 2 and cfg.m == 1
        if self._J_I_const is not None and cfg.m == 1:
            J_I, _, J_I_pinv = self._J_I_const
            self._J_I_floats = tuple(J_I.ravel().tolist())
            self._J_I_pinv_floats = tuple(J_I_pinv.ravel().tolist())
        self._gain_floats = (cfg.alpha_x, cfg.alpha_r, cfg.k_p, *cfg.K_v.tolist())

    def _cartesian_tracking(self, J_m: Array, J_m_dot: Array, q_dot: Array, r: Array, r_dot: Array, x_d: Array,
                            x_d_dot: Array, x_d_ddot: Array, lam: float) -> tuple[Array, Array, Array, Array]:
        """Baseline: Slotine-Li adaptive tracking in Cartesian space (Slotine & Li 1987, task-space form).

        The desired image trajectory is mapped into the plane through the controller's camera calibration,
        ``r_d = h_I^-1(x_d)``, ``r_d_dot = J_I^+ x_d_dot``, ``r_d_ddot = J_I^+ (x_d_ddot - J_I_dot r_d_dot)``;
        then ``q_dot_r = J_m^+ (r_d_dot - λ e)``, ``e = r - r_d``, and ``τ = -K_c J_m^T e - K_v s + Y_d θ_hat``.
        A calibration error moves r_d, so this law converges to the wrong image point.
        """
        cfg = self.cfg
        cam = cfg.camera
        r_d = cam.inverse(x_d)
        J_I = cam.jacobian(r_d)
        J_I_pinv = left_pinv(J_I)
        r_d_dot = J_I_pinv @ x_d_dot
        r_d_ddot = J_I_pinv @ (x_d_ddot - cam.jacobian_dot(r_d, r_d_dot) @ r_d_dot)
        e, e_dot = r - r_d, r_dot - r_d_dot
        w = r_d_dot - cfg.lam * e
        w_dot = r_d_ddot - cfg.lam * e_dot
        J_m_pinv, J_m_pinv_rate = self._task_inverse(J_m, J_m_dot, lam)
        q_dot_r = J_m_pinv @ w
        q_ddot_r = J_m_pinv_rate @ w + J_m_pinv @ w_dot
        return q_dot_r, q_ddot_r, q_dot - q_dot_r, -cfg.k_c * (J_m.T @ e)

    def _task_inverse(self, J_m: Array, J_m_dot: Array, lam: float) -> tuple[Array, Array]:
        """``J_m^+`` and ``d/dt J_m^+``: exact (right) pseudo-inverse, or damped by ``lam`` near a singularity.

        In the damped zone the rate is taken at constant λ (λ changes slowly with σ_min there); the
        paper's analysis assumes a non-singular J_m, so this zone is a safety net, not part of the proof.
        """
        if lam > 0.0:
            J_pinv, B_inv = damped_right_pinv(J_m, lam)
            return J_pinv, damped_right_pinv_rate(J_m, J_m_dot, B_inv)
        J_pinv = right_pinv(J_m)
        if self._square:   # d/dt J^-1 = -J^-1 J_dot J^-1
            return J_pinv, -J_pinv @ J_m_dot @ J_pinv
        return J_pinv, right_pinv_rate(J_m, J_m_dot, J_pinv)

    def _age_and_latency(self, t: float, r: Array, x: Array, x_stamp: float) -> Array:
        """Stale measurements -> not visible; latency compensation from the encoder history."""
        cfg = self.cfg
        age = t - x_stamp
        if cfg.image_timeout > 0.0 and age > cfg.image_timeout + 1e-12:
            stale: Array = self._nan_x
            return stale
        if not cfg.latency_comp:
            return x
        ht, hr = self._hist_t, self._hist_r
        ht.append(t)
        hr.append(r)
        while ht and ht[0] < t - cfg.history:
            ht.popleft()
            hr.popleft()
        if age <= 0.0 or len(ht) < 2 or x_stamp < ht[0]:
            return x
        # r at the capture time by linear interpolation in the history
        i = bisect.bisect_left(ht, x_stamp)
        if i == 0:
            r_cap = hr[0]
        else:
            t0, t1 = ht[i - 1], ht[i]
            a = 0.0 if t1 == t0 else (x_stamp - t0) / (t1 - t0)
            r_cap = hr[i - 1] + a * (hr[i] - hr[i - 1])
        J_I = self._J_I_const[0] if self._J_I_const is not None else cfg.camera.jacobian(r)
        out: Array = x + J_I @ (r - r_cap)
        return out

    def _sliding_2x2(self, J_m: Array, J_m_dot: Array, q_dot: Array, xi: Array, xi_dot: Array, x_a_dot: Array,
                     x_a_ddot: Array, eps: Array, eps_dot: Array) -> tuple[Array, Array, Array, Array]:
        """(23) and q_ddot_r for n = p = 2m = 2 on floats: returns q_dot_r, q_ddot_r, s and k_p J_m^T (...)."""
        ax, ar, kp = self._gain_floats[:3]
        j00, j01, j10, j11 = J_m.ravel().tolist()
        d00, d01, d10, d11 = J_m_dot.ravel().tolist()
        i00, i01, i10, i11 = self._J_I_floats
        p00, p01, p10, p11 = self._J_I_pinv_floats
        v0, v1 = q_dot.tolist()
        g0, g1 = xi.tolist()
        gd0, gd1 = xi_dot.tolist()
        a0, a1 = x_a_dot.tolist()
        aa0, aa1 = x_a_ddot.tolist()
        e0, e1 = eps.tolist()
        ed0, ed1 = eps_dot.tolist()
        f0 = ax * (i00 * g0 + i10 * g1) - ar * e0          # α_x J_I^T ξ - α_r ε
        f1 = ax * (i01 * g0 + i11 * g1) - ar * e1
        w0 = p00 * a0 + p01 * a1 + f0
        w1 = p10 * a0 + p11 * a1 + f1
        wd0 = p00 * aa0 + p01 * aa1 + ax * (i00 * gd0 + i10 * gd1) - ar * ed0
        wd1 = p10 * aa0 + p11 * aa1 + ax * (i01 * gd0 + i11 * gd1) - ar * ed1
        det = j00 * j11 - j01 * j10
        qr0 = (j11 * w0 - j01 * w1) / det
        qr1 = (j00 * w1 - j10 * w0) / det
        b0 = wd0 - (d00 * qr0 + d01 * qr1)                 # w_dot - J_m_dot q_dot_r
        b1 = wd1 - (d10 * qr0 + d11 * qr1)
        return (np.array((qr0, qr1)), np.array(((j11 * b0 - j01 * b1) / det, (j00 * b1 - j10 * b0) / det)),
                np.array((v0 - qr0, v1 - qr1)), np.array((kp * (j00 * f0 + j10 * f1), kp * (j01 * f0 + j11 * f1))))

    def set_config(self, cfg: ControllerConfig) -> None:
        """Apply a new configuration (gains); call between steps, at the top of a cycle."""
        if cfg.values['adaptation.parameterization'] != self.cfg.values['adaptation.parameterization']:
            raise ConfigError('adaptation.parameterization', cfg.values['adaptation.parameterization'],
                              'is structural and cannot change at run time')
        self.cfg = cfg
        self._cache(cfg)

    def initial_state(self) -> ControllerState:
        """θ_hat = θ_hat0, clock at zero."""
        self._hist_t.clear()
        self._hist_r.clear()
        return ControllerState(theta_hat=self._theta0.copy(), clock=TrajectoryClock())

    def step(self, state: ControllerState, t: float, q: Array, q_dot: Array, x: Array,
             x_stamp: float | None = None) -> tuple[Array, ControllerState, StepOutput]:
        """One control step at time ``t`` (s). ``x`` (2m,) V, NaN where a point is not visible.

        ``x_stamp`` (s) is the capture time of ``x`` when known: a measurement older than ``image_timeout`` is
        treated as not visible (holding an old image point is dangerous), and with ``latency_compensation``
        it is moved to the present, ``x += J_I (h(q_now) - h(q_capture))``, from the encoder history.
        """
        cfg = self.cfg
        if q.shape != (cfg.n,) or q_dot.shape != (cfg.n,):
            raise MeasurementError(f'q and q_dot must have shape ({cfg.n},), got {q.shape} and {q_dot.shape}')
        if x.shape != (2 * cfg.m,):
            raise MeasurementError(f'x must have shape ({2 * cfg.m},), got {x.shape}')
        r, J_m, J_m_dot = self.kin.update(q, q_dot)
        if x_stamp is not None:
            x = self._age_and_latency(t, r, x, x_stamp)
        fast = self._fast
        if fast:   # n = p = 2, one affine camera: the 2x2 algebra on floats (see _cache)
            j00, j01, j10, j11 = J_m.ravel().tolist()
            v0, v1 = q_dot.tolist()
            r_dot: Any = [j00 * v0 + j01 * v1, j10 * v0 + j11 * v1]
            tr = j00 * j00 + j01 * j01 + j10 * j10 + j11 * j11
            det = j00 * j11 - j01 * j10
            sigma = math.sqrt(max(0.0, 0.5 * (tr - math.sqrt(max(0.0, tr * tr - 4.0 * det * det)))))
        else:
            r_dot = J_m @ q_dot
            sigma = smallest_singular_value(J_m)
        lam = damping(sigma, cfg.sigma0, cfg.lambda_max)   # singularity guard: 0 away from singularities
        fast = fast and lam == 0.0

        # Cartesian region (18)-(21)
        if cfg.use_cartesian:
            ct = cartesian_terms(r, r_dot, self._r_c, self._r_w)
            eps, eps_dot, in_cartesian = ct.deps_r, ct.deps_r_dot, ct.inside
            P_r = cfg.k_p * cfg.alpha_r * ct.potential
        else:
            eps = eps_dot = self._zero_p
            P_r = 0.0
            in_cartesian = True

        # Desired trajectory and its clock (22): frozen outside the Cartesian region or without vision.
        xl = x.tolist()
        visible = all(map(math.isfinite, xl))
        # (the cartesian_only baseline has no reaching phase: its trajectory runs from t = 0)
        running = (in_cartesian and visible) or cfg.controller_type == 'cartesian_only'
        x_d, x_d_dot, x_d_ddot = cfg.trajectory.evaluate(state.clock.tau)
        if not running:
            x_d_dot = x_d_ddot = self._zero_x

        # The controller's camera model at its own r: constant for affine cameras (cached).
        J_I_dot: Array | None = None
        if self._J_I_const is not None:
            J_I, J_I_T, J_I_pinv = self._J_I_const
        else:
            J_I = cfg.camera.jacobian(r)
            J_I_T = J_I.T
            J_I_pinv = left_pinv(J_I)
            J_I_dot = cfg.camera.jacobian_dot(r, np.asarray(r_dot))
        if fast:
            i00, i01, i10, i11 = self._J_I_floats
            x_dot: Any = [i00 * r_dot[0] + i01 * r_dot[1], i10 * r_dot[0] + i11 * r_dot[1]]
        else:
            x_dot = J_I @ r_dot

        # Image region (8)-(17) and the reference vector
        if visible:
            it = image_terms(x, x_d, x_d_dot, x_d_ddot, x_dot, self._lower, self._upper,
                             cfg.N_h, cfg.N_l, cfg.a_h, cfg.a_l)
            dxi_h, dxi_l, xi, xi_dot, x_a_dot, x_a_ddot, f_h = it[:7]
            P_c = cfg.k_p * cfg.alpha_x * it.potential
            in_image = it.inside
            image_error = math.sqrt(sum((a - b) ** 2 for a, b in zip(xl, x_d.tolist(), strict=True)))
        else:
            # Not visible: treated as outside the image region (region errors zero; P at its plateau).
            f_h = self._inf_m
            dxi_h = dxi_l = xi = xi_dot = x_a_dot = x_a_ddot = self._zero_x
            P_c = cfg.k_p * cfg.alpha_x * 0.5 * cfg.m * (cfg.a_h + cfg.a_l)
            in_image = False
            image_error = float('nan')

        # Sliding vector (23) and its analytic derivative:
        #   w = J_I^+ x_a_dot + α_x J_I^T ξ - α_r ε,  q_dot_r = J_m^+ w,  q_ddot_r = d/dt(J_m^+) w + J_m^+ w_dot
        if cfg.controller_type == 'cartesian_only':
            q_dot_r, q_ddot_r, s, force = self._cartesian_tracking(J_m, J_m_dot, q_dot, r, np.asarray(r_dot),
                                                                   x_d, x_d_dot, x_d_ddot, lam)
        elif fast:
            q_dot_r, q_ddot_r, s, force = self._sliding_2x2(J_m, J_m_dot, q_dot, xi, xi_dot, x_a_dot, x_a_ddot,
                                                            eps, eps_dot)
        else:
            img_force = cfg.alpha_x * (J_I_T @ xi)         # α_x J_I^T ξ (m/s; also the torque's spring)
            task_force = img_force - cfg.alpha_r * eps     # α_x J_I^T ξ - α_r Δε_r
            w = J_I_pinv @ x_a_dot + task_force
            w_dot = J_I_pinv @ x_a_ddot + cfg.alpha_x * (J_I_T @ xi_dot) - cfg.alpha_r * eps_dot
            if J_I_dot is not None:
                w_dot = w_dot + left_pinv_rate(J_I, J_I_dot, J_I_pinv) @ x_a_dot + cfg.alpha_x * (J_I_dot.T @ xi)
            J_m_pinv, J_m_pinv_rate = self._task_inverse(J_m, J_m_dot, lam)
            q_dot_r = J_m_pinv @ w
            q_ddot_r = J_m_pinv_rate @ w + J_m_pinv @ w_dot
            s = q_dot - q_dot_r
            force = cfg.k_p * (J_m.T @ task_force)         # k_p J_m^T (α_x J_I^T ξ - α_r ε) of (24)

        # Torque (24) and adaptation (25)
        Y = self.reg.slotine_li(q, q_dot, q_dot_r, q_ddot_r)
        theta_hat = state.theta_hat
        tau_raw = force - cfg.K_v * s + Y @ theta_hat
        tau = tau_raw if cfg.torque_limit is None else np.clip(tau_raw, -cfg.torque_limit, cfg.torque_limit)
        theta_dot = -cfg.L_d * (Y.T @ s) if cfg.adapt else np.zeros_like(theta_hat)
        V_hat = float(self.reg.kinetic_energy_row(q, s) @ theta_hat) + P_c + P_r

        if in_image:
            phase = Phase.TRACKING if in_cartesian else Phase.TRANSITION
        else:
            phase = Phase.REACHING
        theta_new = theta_hat + cfg.dt * theta_dot
        if cfg.theta_min is not None or cfg.theta_max is not None:
            theta_new = np.clip(theta_new, cfg.theta_min, cfg.theta_max)   # projection onto the box
        theta_held = cfg.keep_pd and self._planar and not planar_inertia_positive(theta_new)
        if theta_held:
            theta_new = theta_hat
        new_state = ControllerState(
            theta_hat=theta_new,
            clock=state.clock.advance(t, cfg.dt, running),
            t_v=state.t_v if state.t_v is not None or not in_image else t,
            steps=state.steps + 1,
        )
        out = StepOutput(tau=tau, tau_raw=tau_raw, phase=phase, visible=visible, in_image_region=in_image,
                         running=running, r=r, x_d=x_d, x_d_dot=x_d_dot, x_a_dot=x_a_dot, dxi_h=dxi_h,
                         dxi_l=dxi_l, deps_r=eps, f_h=f_h, s=s, q_dot_r=q_dot_r, q_ddot_r=q_ddot_r, Y_d=Y,
                         theta_dot=theta_dot, P_c=P_c, P_r=P_r, V_hat=V_hat, image_error=image_error,
                         damping=lam, theta_held=theta_held, x_used=x)
        return tau, new_state, out


def planar_inertia_positive(theta: Array) -> bool:
    """Whether the planar 2-link ``M(θ, q)`` is positive definite for every q.

    ``M = [[θ1 + 2θ3 c, θ2 + θ3 c], [θ2 + θ3 c, θ2]]`` with c = cos q2; its determinant is
    ``θ2 (θ1 - θ2) - θ3² c²``, so: ``θ2 > 0`` and ``θ2 (θ1 - θ2) > θ3²``.
    """
    t1, t2, t3 = (float(x) for x in theta)
    return t2 > 0.0 and t2 * (t1 - t2) > t3 * t3


def lyapunov(kinetic: float, P_c: float, P_r: float, dtheta: Array, L_d: Array) -> float:
    """Lyapunov-like function (28): ``1/2 s^T M s + P_c + P_r + 1/2 Δθ^T L_d^-1 Δθ`` (L_d diagonal).

    ``kinetic`` is ``1/2 s^T M(q) s`` (the kinetic energy of the arm at velocity s, J).
    """
    return float(kinetic + P_c + P_r + 0.5 * float(dtheta @ (dtheta / L_d)))
