"""Rigid-body dynamics of the simulated arm (the SCARA of DESIGN.md section 3 by default), with pinocchio.

The plant integrates the manipulator dynamics, eq. (5) of the paper,

    M(q) q_ddot + C(q, q_dot) q_dot + g(q) = tau_sat - B q_dot,        tau_sat = clip(tau, -tau_max, tau_max)

with forward dynamics q_ddot = FD(q, q_dot, tau) by the articulated-body algorithm (``pinocchio.aba``;
Featherstone, Rigid Body Dynamics Algorithms, 2008, ch. 7) and the classical 4th-order Runge-Kutta scheme
(Hairer, Norsett, Wanner, Solving ODEs I, II.1) on the state (q, v), the torque held constant over the
control period (zero-order hold, as a real torque interface does).

It is the TRUE model; the controller never sees it (it estimates theta). The static ``model`` and the mutable
``data`` are kept apart; ``data`` is created once and reused by every call. Deterministic: the same inputs
give bit-identical states.

Fast path: for a planar arm of two revolute joints about parallel axes along gravity (the SCARA; decided by
:func:`dual_space_controller.core.planar.planar_geometry`) the forward dynamics and the marker position are
evaluated in closed form on Python floats (:class:`~dual_space_controller.core.planar.PlanarInertia`; ABA
costs ~1.8 us per call, four per RK4 step). ``test_plant.py`` holds it against ``pinocchio.aba`` and
pinocchio's kinematics to 1e-12 over states of real runs; ``fast=False`` forces the general path.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from dual_space_controller.core.errors import ConfigError, MeasurementError
from dual_space_controller.core.params import resolve_config_path
from dual_space_controller.core.planar import PlanarInertia, PlanarKinematics, planar_geometry

FloatArray = npt.NDArray[np.float64]

__all__ = ['ScaraPlant']


def _vector(name: str, value: Any, n: int) -> FloatArray:
    a = np.array(value, dtype=np.float64)
    if a.shape != (n,):
        raise ConfigError(name, value, f'must have {n} elements (one per joint), has shape {a.shape}')
    if not np.all(np.isfinite(a)):
        raise ConfigError(name, value, 'must be finite')
    return a


def _state(name: str, value: Any, n: int) -> FloatArray:
    a = np.array(value, dtype=np.float64)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise MeasurementError(f'{name} must be finite with shape ({n},), got {value!r}')
    return a


class ScaraPlant:
    """A serial arm from a URDF, integrated with RK4 over ``pinocchio.aba``; the default is the SCARA.

    State: ``q`` (rad), ``v`` (rad/s), time ``t`` (s). ``applied_effort`` (N m) is the saturated torque of
    the last step (friction not included), i.e. what the joint-state ``effort`` field reports.

    Every joint of the model must have one degree of freedom (revolute with limits, or prismatic), so that
    q lives in a vector space and the RK4 update q + h v is exact; a URDF ``continuous`` joint is rejected.
    Position limits are not enforced.
    """

    def __init__(self, model: Any, *, end_effector_frame: str = 'tool',
                 joint_names: Sequence[str] | None = None, torque_limit: npt.ArrayLike | None = None,
                 viscous_friction: npt.ArrayLike | None = None, initial_position: npt.ArrayLike | None = None,
                 initial_velocity: npt.ArrayLike | None = None, control_period: float = 0.001,
                 integrator_substeps: int = 1, fast: bool = True) -> None:
        """Wrap a pinocchio ``model``; errors raise ConfigError naming the parameter of ``from_params``."""
        self.model = model
        self.data = model.createData()
        self.n: int = int(model.nv)
        names = [str(x) for x in list(model.names)[1:]]
        for j in range(1, model.njoints):
            if model.joints[j].nq != 1 or model.joints[j].nv != 1:
                raise ConfigError('urdf_file', names[j - 1],
                                  f'joint {names[j - 1]!r} has nq={model.joints[j].nq}, '
                                  f'nv={model.joints[j].nv}: only 1-DoF joints are supported')
        if joint_names is not None:
            jn = list(joint_names)
            missing = [x for x in jn if x not in names]
            if missing:
                raise ConfigError('joint_names', jn, f'joints {missing} are not in the URDF (it has {names})')
            if jn != names:
                raise ConfigError('joint_names', jn,
                                  f"must list all of the URDF's moving joints in kinematic order: {names}")
        self.joint_names: tuple[str, ...] = tuple(names)
        if not model.existFrame(end_effector_frame):
            raise ConfigError('end_effector_frame', end_effector_frame, 'is not a frame of the URDF')
        self.end_effector_frame = end_effector_frame
        self._ee_id: int = int(model.getFrameId(end_effector_frame))

        n = self.n
        if torque_limit is None:
            tau_max = np.array(model.effortLimit, dtype=np.float64)
            if not np.all(tau_max > 0.0):
                raise ConfigError('torque_limit', tau_max.tolist(),
                                  'not given and the URDF effort limits are not all > 0')
        else:
            tau_max = _vector('torque_limit', torque_limit, n)
            if not np.all(tau_max > 0.0):
                raise ConfigError('torque_limit', torque_limit, 'must be > 0 (N m)')
        tau_max.flags.writeable = False
        self.torque_limit: FloatArray = tau_max  # N m
        self._neg_tau_max: FloatArray = -tau_max
        b = np.zeros(n) if viscous_friction is None else _vector('viscous_friction', viscous_friction, n)
        if np.any(b < 0.0):
            raise ConfigError('viscous_friction', viscous_friction, 'must be >= 0 (N m s/rad)')
        b.flags.writeable = False
        self.viscous_friction: FloatArray = b  # N m s/rad
        self._has_friction = bool(np.any(b > 0.0))
        if not (np.isfinite(control_period) and control_period > 0.0):
            raise ConfigError('control_period', control_period, 'must be > 0 (s)')
        self.control_period = float(control_period)  # s
        if isinstance(integrator_substeps, bool) or int(integrator_substeps) != integrator_substeps \
                or integrator_substeps < 1:
            raise ConfigError('integrator_substeps', integrator_substeps, 'must be an integer >= 1')
        self.integrator_substeps = int(integrator_substeps)
        self._q0 = (np.zeros(n) if initial_position is None
                    else _vector('initial_position', initial_position, n))
        self._v0 = (np.zeros(n) if initial_velocity is None
                    else _vector('initial_velocity', initial_velocity, n))
        self.q: FloatArray = self._q0.copy()  # rad
        self.v: FloatArray = self._v0.copy()  # rad/s
        self.t = 0.0  # s
        self.applied_effort: FloatArray = np.zeros(n)  # N m
        # closed forms of the planar 2R case (None: the general path)
        geometry = planar_geometry(model, self._ee_id) if fast else None
        self._planar: PlanarInertia | None = None
        self._planar_kin: PlanarKinematics | None = None
        if geometry is not None:
            self._planar = PlanarInertia.from_model(model, geometry)
            self._planar_kin = PlanarKinematics(geometry)
            t1z = float(model.jointPlacements[1].translation[2])
            t2z = float(model.jointPlacements[2].translation[2])
            self._marker_z = float(model.frames[self._ee_id].placement.translation[2]) + (t2z + t1z)
        self._tau_max_floats: tuple[float, ...] = tuple(tau_max.tolist())
        self._friction_floats: tuple[float, ...] = tuple(b.tolist())

    @property
    def fast_path(self) -> bool:
        """Whether the closed-form planar dynamics are in use."""
        return self._planar is not None

    # ----------------------------------------------------------------------------------------------------
    # construction

    @classmethod
    def from_urdf(cls, path: str | Path, **kwargs: Any) -> ScaraPlant:
        """Load ``path`` with ``pinocchio.buildModelFromUrdf`` (fixed base) and wrap it."""
        p = Path(path)
        if not p.is_file():
            raise ConfigError('urdf_file', str(path), f'no such file: {p}')
        try:
            model = pin.buildModelFromUrdf(str(p))
        except (RuntimeError, ValueError) as e:
            raise ConfigError('urdf_file', str(path), f'cannot be parsed by pinocchio: {e}') from e
        return cls(model, **kwargs)

    @classmethod
    def from_params(cls, flat: Mapping[str, Any], *, fast: bool = True) -> ScaraPlant:
        """Build from the validated flat parameters of ``sim_plant.params.PLANT_PARAMS``."""
        return cls.from_urdf(resolve_config_path(str(flat['urdf_file'])),
                             end_effector_frame=flat['end_effector_frame'],
                             joint_names=flat['joint_names'],
                             torque_limit=flat['torque_limit'],
                             viscous_friction=flat['viscous_friction'],
                             initial_position=flat['initial_position'],
                             initial_velocity=flat['initial_velocity'],
                             control_period=flat['control_period'],
                             integrator_substeps=flat['integrator_substeps'], fast=fast)

    def reset(self, q: npt.ArrayLike | None = None, v: npt.ArrayLike | None = None, t: float = 0.0) -> None:
        """Set the state (default: the initial q and v) and the time; zero the applied effort."""
        self.q = self._q0.copy() if q is None else _state('q', q, self.n)
        self.v = self._v0.copy() if v is None else _state('v', v, self.n)
        self.t = float(t)
        self.applied_effort = np.zeros(self.n)

    # ----------------------------------------------------------------------------------------------------
    # dynamics

    def saturate(self, tau: FloatArray) -> FloatArray:
        """tau_sat = min(max(tau, -tau_max), tau_max) (N m), elementwise."""
        return np.minimum(np.maximum(tau, self._neg_tau_max), self.torque_limit)

    def acceleration(self, q: FloatArray, v: FloatArray, tau: FloatArray) -> FloatArray:
        """Forward dynamics q_ddot = M^-1 (tau - B v - C v - g) by ABA (rad/s^2); ``tau`` is not saturated."""
        if self._has_friction:
            tau = tau - self.viscous_friction * v
        if self._planar is not None:
            v1, v2 = v.tolist()
            t1, t2 = tau.tolist()
            return np.array(self._planar.acceleration(float(q[1]), v1, v2, t1, t2))
        return np.array(pin.aba(self.model, self.data, q, v, tau), dtype=np.float64)

    def step(self, tau: FloatArray, dt: float | None = None, substeps: int | None = None) -> None:
        """Advance the state by ``dt`` (s; default ``control_period``) under the torque ``tau`` (N m, (n,)).

        ``tau`` is saturated to +-``torque_limit``, stored as ``applied_effort`` and held constant over
        ``dt`` (zero-order hold). ``substeps`` (default ``integrator_substeps``) RK4 steps of h = dt/substeps:

            k1 = f(x),  k2 = f(x + h/2 k1),  k3 = f(x + h/2 k2),  k4 = f(x + h k3),
            x <- x + h/6 (k1 + 2 k2 + 2 k3 + k4),       f(q, v) = (v, FD(q, v, tau_sat - B v))

        Raises MeasurementError if ``tau`` has the wrong shape or a non-finite value (the state is unchanged).
        """
        if tau.shape != (self.n,):
            raise MeasurementError(f'tau must have shape ({self.n},), got {tau.shape}')
        if dt is None:
            dt = self.control_period
        elif not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f'dt must be finite and > 0 (s), got {dt}')
        ns = self.integrator_substeps if substeps is None else substeps
        if ns < 1:
            raise ValueError(f'substeps must be >= 1, got {ns}')
        if self._planar is not None:
            self._step_planar(self._planar, tau, dt, ns)
            return
        tau_sat = np.minimum(np.maximum(tau, self._neg_tau_max), self.torque_limit)
        if not np.isfinite(tau_sat).all():  # NaN survives minimum/maximum
            raise MeasurementError(f'tau must be finite, got {tau.tolist()}')
        h = dt / ns
        h2 = 0.5 * h
        h6 = h / 6.0
        model, data, aba = self.model, self.data, pin.aba
        b = self.viscous_friction
        fr = self._has_friction
        q, v = self.q, self.v
        for _ in range(ns):
            a1 = aba(model, data, q, v, tau_sat - b * v if fr else tau_sat)
            v2 = v + h2 * a1
            a2 = aba(model, data, q + h2 * v, v2, tau_sat - b * v2 if fr else tau_sat)
            v3 = v + h2 * a2
            a3 = aba(model, data, q + h2 * v2, v3, tau_sat - b * v3 if fr else tau_sat)
            v4 = v + h * a3
            a4 = aba(model, data, q + h * v3, v4, tau_sat - b * v4 if fr else tau_sat)
            q = q + h6 * (v + 2.0 * (v2 + v3) + v4)
            v = v + h6 * (a1 + 2.0 * (a2 + a3) + a4)
        self.q, self.v = q, v
        self.t += dt
        self.applied_effort = tau_sat

    def _step_planar(self, pl: PlanarInertia, tau: FloatArray, dt: float, ns: int) -> None:
        """:meth:`step` for the planar 2R arm: the same RK4 stages on floats, closed-form dynamics.

        The four stages evaluate :meth:`PlanarInertia.acceleration <dual_space_controller.core.planar.
        PlanarInertia.acceleration>` written out in place (the same operations in the same order; four calls
        and their attribute reads were a third of the step): with a = ψ2 + q2, g = A cos a + B sin a,
        g' = B cos a - A sin a, ``M = [[K1 + 2 g, I2 + g], [I2 + g, I2]]``, ``h = τ - B v - C(q, v) v``,
        ``q_ddot = M^-1 h`` by Cramer's rule.
        """
        L1, L2 = self._tau_max_floats
        u1, u2 = tau.tolist()
        s1, s2 = min(max(u1, -L1), L1), min(max(u2, -L2), L2)
        if not (math.isfinite(s1) and math.isfinite(s2)):  # NaN survives min/max
            raise MeasurementError(f'tau must be finite, got {tau.tolist()}')
        h = dt / ns
        h2 = 0.5 * h
        h6 = h / 6.0
        K1, I2, A, B, psi2 = pl.K1, pl.I2, pl.A, pl.B, pl.psi2
        cos, sin = math.cos, math.sin
        b1, b2 = self._friction_floats
        fr = self._has_friction
        q1, q2 = self.q.tolist()
        v1, v2 = self.v.tolist()
        for _ in range(ns):
            # stage 1 at (q2, v1, v2)
            t1, t2 = (s1 - b1 * v1, s2 - b2 * v2) if fr else (s1, s2)
            a = psi2 + q2
            c, s = cos(a), sin(a)
            g, gp = A * c + B * s, B * c - A * s
            m11, m12 = K1 + 2.0 * g, I2 + g
            e1, e2 = t1 - gp * (2.0 * v1 * v2 + v2 * v2), t2 + gp * v1 * v1
            det = m11 * I2 - m12 * m12
            a11, a12 = (I2 * e1 - m12 * e2) / det, (m11 * e2 - m12 * e1) / det
            # stage 2 at (q2 + h/2 v2, w2)
            w21, w22 = v1 + h2 * a11, v2 + h2 * a12
            t1, t2 = (s1 - b1 * w21, s2 - b2 * w22) if fr else (s1, s2)
            a = psi2 + (q2 + h2 * v2)
            c, s = cos(a), sin(a)
            g, gp = A * c + B * s, B * c - A * s
            m11, m12 = K1 + 2.0 * g, I2 + g
            e1, e2 = t1 - gp * (2.0 * w21 * w22 + w22 * w22), t2 + gp * w21 * w21
            det = m11 * I2 - m12 * m12
            a21, a22 = (I2 * e1 - m12 * e2) / det, (m11 * e2 - m12 * e1) / det
            # stage 3 at (q2 + h/2 w22, w3)
            w31, w32 = v1 + h2 * a21, v2 + h2 * a22
            t1, t2 = (s1 - b1 * w31, s2 - b2 * w32) if fr else (s1, s2)
            a = psi2 + (q2 + h2 * w22)
            c, s = cos(a), sin(a)
            g, gp = A * c + B * s, B * c - A * s
            m11, m12 = K1 + 2.0 * g, I2 + g
            e1, e2 = t1 - gp * (2.0 * w31 * w32 + w32 * w32), t2 + gp * w31 * w31
            det = m11 * I2 - m12 * m12
            a31, a32 = (I2 * e1 - m12 * e2) / det, (m11 * e2 - m12 * e1) / det
            # stage 4 at (q2 + h w32, w4)
            w41, w42 = v1 + h * a31, v2 + h * a32
            t1, t2 = (s1 - b1 * w41, s2 - b2 * w42) if fr else (s1, s2)
            a = psi2 + (q2 + h * w32)
            c, s = cos(a), sin(a)
            g, gp = A * c + B * s, B * c - A * s
            m11, m12 = K1 + 2.0 * g, I2 + g
            e1, e2 = t1 - gp * (2.0 * w41 * w42 + w42 * w42), t2 + gp * w41 * w41
            det = m11 * I2 - m12 * m12
            a41, a42 = (I2 * e1 - m12 * e2) / det, (m11 * e2 - m12 * e1) / det
            q1 = q1 + h6 * (v1 + 2.0 * (w21 + w31) + w41)
            q2 = q2 + h6 * (v2 + 2.0 * (w22 + w32) + w42)
            v1 = v1 + h6 * (a11 + 2.0 * (a21 + a31) + a41)
            v2 = v2 + h6 * (a12 + 2.0 * (a22 + a32) + a42)
        self.q = np.array((q1, q2))
        self.v = np.array((v1, v2))
        self.t += dt
        self.applied_effort = np.array((s1, s2))

    # ----------------------------------------------------------------------------------------------------
    # kinematics and ground truth

    def marker_position_3d(self) -> FloatArray:
        """Position of the end-effector frame in the base frame at the current q (m), shape (3,)."""
        if self._planar_kin is not None:
            q1, q2 = self.q.tolist()
            return np.array((*self._planar_kin.position_floats(q1, q2), self._marker_z))
        pin.forwardKinematics(self.model, self.data, self.q)
        oMf = pin.updateFramePlacement(self.model, self.data, self._ee_id)
        return np.array(oMf.translation, dtype=np.float64)

    def marker_position(self) -> FloatArray:
        """Marker position r = h(q) of eq. (1): the x-y position of the end-effector frame (m), shape (2,)."""
        if self._planar_kin is not None:
            q1, q2 = self.q.tolist()
            return np.array(self._planar_kin.position_floats(q1, q2))
        return self.marker_position_3d()[:2]

    def true_inertial_parameters(self) -> FloatArray:
        """True theta (10 n,): per moving link [m, m c_x, m c_y, m c_z, Ixx, Ixy, Iyy, Ixz, Iyz, Izz].

        Pinocchio's dynamic-parameter order (``Inertia.toDynamicParameters``); c and the inertia are in the
        joint frame, the inertia about the joint frame origin (kg, kg m, kg m^2). This is the theta with
        Y(q, v, a) theta = rnea(q, v, a) for ``pinocchio.computeJointTorqueRegressor``.
        """
        return np.concatenate([np.array(self.model.inertias[j].toDynamicParameters(), dtype=np.float64)
                               for j in range(1, self.model.njoints)])

    def mass_matrix(self, q: FloatArray | None = None) -> FloatArray:
        """Joint-space inertia matrix M(q) (kg m^2), symmetric (n, n), by CRBA; default q = current state."""
        M = np.array(pin.crba(self.model, self.data, self.q if q is None else q), dtype=np.float64)
        return np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle

    def kinetic_energy(self) -> float:
        """T = 1/2 v^T M(q) v (J) at the current state."""
        return float(pin.computeKineticEnergy(self.model, self.data, self.q, self.v))

    def potential_energy(self) -> float:
        """Gravitational potential energy U(q) (J) at the current q (constant for the horizontal SCARA)."""
        return float(pin.computePotentialEnergy(self.model, self.data, self.q))
