"""The controller's own models at one step, behind two seams: geometry (1)-(3) and the regressor (7).

- :class:`TaskModel` evaluates the kinematics ``r = h(q)``, ``J_m``, ``J_m_dot`` (1)-(2) and the image
  Jacobian ``J_I(r)`` (3) with its pseudo-inverse and rate, giving a :class:`Kin`. :class:`GeneralModel` does it
  for any arm (pinocchio) and any cameras (numpy arrays); :class:`PlanarAffineModel` for the default world's
  case (two joints about parallel vertical axes, one affine camera) on Python floats.
- :class:`AdaptiveDynamics` gives the regressor ``Y_d(q, q_dot, q_dot_r, q_ddot_r)`` (7) with the terms of the
  torque (24), the adaptation (25) and V_hat that contain it: :class:`PinocchioDynamics` for every
  parameterization (numpy), :class:`Planar2LinkDynamics` in closed form (floats).

Vectors cross these seams as Python lists of floats (the control step's currency: numpy costs ~1 us per call
on 2-vectors); matrices stay in the representation of the model that made them (numpy arrays, or row-major
float tuples for the planar model) and are read only by the matching reference law (:mod:`.laws`).
:func:`select_models` picks the fast models when their closed forms hold; ``test_core.py`` holds them against
the general ones to 1e-12 over states of real runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.core.camera_model import AffineCamera, StackedCameras
from dual_space_controller.core.kinematics import ArmKinematics, left_pinv, smallest_singular_value
from dual_space_controller.core.planar import (
    PlanarKinematics,
    planar_2link_kinetic_row,
    planar_2link_regressor,
    planar_geometry,
)
from dual_space_controller.core.regressor import Regressor

if TYPE_CHECKING:
    from dual_space_controller.core.laws import Reference

Array = NDArray[np.float64]


@dataclass(slots=True)
class Kin:
    """The controller's models at one step. ``J_*`` are arrays (general) or row-major float tuples (planar)."""

    r: list[float]          #: h(q) (m)
    r_dot: list[float]      #: J_m q_dot (m/s)
    J_m: Any                #: (p, n)
    J_m_dot: Any            #: (p, n)
    sigma: float            #: smallest singular value of J_m (m)
    J_I: Any                #: (2m, p) V/m at r
    J_I_pinv: Any           #: (p, 2m) its left pseudo-inverse
    J_I_dot: Array | None   #: d/dt J_I; None when J_I is constant (affine cameras)
    x_dot: list[float]      #: J_I r_dot (V/s)


class TaskModel(Protocol):
    """Seam: the controller's geometry at (q, q_dot)."""

    floats: bool  #: True: matrices are float tuples (the float reference law reads them)

    def evaluate(self, q: list[float], q_dot: list[float]) -> Kin:
        """Kinematics (1)-(2) and the image Jacobian (3) at the state."""
        ...

    def position(self, q: Array) -> Array:
        """``h(q)`` (p,) m."""
        ...


class GeneralModel:
    """Any arm (pinocchio, :class:`ArmKinematics`) and any stacked cameras, on numpy arrays."""

    floats = False

    def __init__(self, kin: ArmKinematics, cameras: StackedCameras) -> None:
        self.kin = kin
        self.cameras = cameras
        self._affine: tuple[Array, Array] | None = None
        if all(isinstance(c, AffineCamera) for c in cameras.cameras):   # J_I constant, J_I_dot = 0
            J_I = np.array(cameras.jacobian(np.zeros(2)))
            self._affine = (J_I, left_pinv(J_I))

    def evaluate(self, q: list[float], q_dot: list[float]) -> Kin:
        """Pinocchio's kinematics, the cameras' J_I at r."""
        qd = np.array(q_dot)
        r, J_m, J_m_dot = self.kin.update(np.array(q), qd)
        r_dot = J_m @ qd
        J_I_dot: Array | None = None
        if self._affine is not None:
            J_I, J_I_pinv = self._affine
        else:
            J_I = self.cameras.jacobian(r)
            J_I_pinv = left_pinv(J_I)
            J_I_dot = self.cameras.jacobian_dot(r, r_dot)
        return Kin(r.tolist(), r_dot.tolist(), J_m, J_m_dot, smallest_singular_value(J_m), J_I, J_I_pinv, J_I_dot,
                   (J_I @ r_dot).tolist())

    def position(self, q: Array) -> Array:
        """``h(q)`` by pinocchio."""
        return self.kin.position(q)


class PlanarAffineModel:
    """The planar 2R arm (closed form, :mod:`.planar`) seen by one affine camera, on floats."""

    floats = True

    def __init__(self, kin: PlanarKinematics, camera: AffineCamera) -> None:
        self.kin = kin
        J_I = camera.J_I
        #: J_I and its left pseudo-inverse, row-major floats (V/m, m/V)
        self.J_I: tuple[float, float, float, float] = tuple(J_I.ravel().tolist())  # type: ignore[assignment]
        self.J_I_pinv: tuple[float, float, float, float] = tuple(left_pinv(J_I).ravel().tolist())  # type: ignore[assignment]

    def evaluate(self, q: list[float], q_dot: list[float]) -> Kin:
        """r, J_m, J_m_dot and σ_min(J_m) in closed form."""
        rx, ry, rdx, rdy, J, J_dot, sigma = self.kin.floats(q[0], q[1], q_dot[0], q_dot[1])
        i00, i01, i10, i11 = self.J_I
        return Kin([rx, ry], [rdx, rdy], J, J_dot, sigma, self.J_I, self.J_I_pinv, None,
                   [i00 * rdx + i01 * rdy, i10 * rdx + i11 * rdy])

    def position(self, q: Array) -> Array:
        """``h(q)`` in closed form."""
        q1, q2 = q.tolist()
        return np.array(self.kin.position_floats(q1, q2))


class AdaptiveDynamics(Protocol):
    """Seam: the Slotine-Li regressor (7) and the adaptive terms of (24), (25) and V_hat.

    ``Y`` is the seam's own representation (an array, or a tuple of floats), passed back to it unchanged.
    """

    def torque(self, q: list[float], q_dot: list[float], ref: Reference, theta: list[float], K_v: list[float]
               ) -> tuple[Any, list[float], float]:
        """``(Y_d, τ, T)``: (24) before any limit and the kinetic term of V_hat.

        ``τ = force - K_v s + Y_d θ_hat`` (N m), ``T = 1/2 s^T M(θ_hat, q) s`` (J).
        """
        ...

    def theta_rate(self, Y: Any, s: list[float], L_d: list[float]) -> list[float]:
        """``θ_hat' = -L_d Y_d^T s`` (25)."""
        ...

    def matrix(self, Y: Any) -> Array:
        """``Y_d`` as an (n, n_theta) array."""
        ...


class PinocchioDynamics:
    """:class:`Regressor` (pinocchio's joint-torque regressor by polarization) for any parameterization."""

    def __init__(self, reg: Regressor) -> None:
        self.reg = reg

    def torque(self, q: list[float], q_dot: list[float], ref: Reference, theta: list[float], K_v: list[float]
               ) -> tuple[Any, list[float], float]:
        """Via :meth:`Regressor.slotine_li` and pinocchio's kinetic-energy regressor."""
        qa, s, th = np.array(q), np.array(ref.s), np.array(theta)
        Y = self.reg.slotine_li(qa, np.array(q_dot), np.array(ref.q_dot_r), np.array(ref.q_ddot_r))
        tau: list[float] = (np.array(ref.force) - np.array(K_v) * s + Y @ th).tolist()
        return Y, tau, float(self.reg.kinetic_energy_row(qa, s) @ th)

    def theta_rate(self, Y: Any, s: list[float], L_d: list[float]) -> list[float]:
        """``-L_d (Y_d^T s)`` on arrays."""
        rate: list[float] = (-np.array(L_d) * (Y.T @ np.array(s))).tolist()
        return rate

    def matrix(self, Y: Any) -> Array:
        """``Y`` is already the array."""
        out: Array = Y
        return out


class Planar2LinkDynamics:
    """The planar_2link set in closed form, on floats (the formulas of :mod:`.planar`)."""

    def torque(self, q: list[float], q_dot: list[float], ref: Reference, theta: list[float], K_v: list[float]
               ) -> tuple[Any, list[float], float]:
        """(24) written out for n = 2, n_theta = 3, and T from :func:`.planar.planar_2link_kinetic_row`."""
        (v1, v2), (a1, a2) = ref.q_dot_r, ref.q_ddot_r
        Y = planar_2link_regressor(q[1], q_dot[0], q_dot[1], v1, v2, a1, a2)
        y0, y1, y2, y3, y4, y5 = Y
        t1, t2, t3 = theta
        (f0, f1), (s0, s1), (k0, k1) = ref.force, ref.s, K_v
        k1_, k2_, k3_ = planar_2link_kinetic_row(q[1], s0, s1)
        T = k1_ * t1 + k2_ * t2 + k3_ * t3
        return Y, [f0 - k0 * s0 + (y0 * t1 + y1 * t2 + y2 * t3), f1 - k1 * s1 + (y3 * t1 + y4 * t2 + y5 * t3)], T

    def theta_rate(self, Y: Any, s: list[float], L_d: list[float]) -> list[float]:
        """(25) written out."""
        y0, y1, y2, y3, y4, y5 = Y
        s0, s1 = s
        l1, l2, l3 = L_d
        return [-l1 * (y0 * s0 + y3 * s1), -l2 * (y1 * s0 + y4 * s1), -l3 * (y2 * s0 + y5 * s1)]

    def matrix(self, Y: Any) -> Array:
        """The 2 x 3 array."""
        return np.array((Y[:3], Y[3:]))


def select_models(kin: ArmKinematics, reg: Regressor, cameras: StackedCameras, *, general_law: bool,
                  fast: bool = True) -> tuple[TaskModel, AdaptiveDynamics]:
    """The fastest models whose closed forms hold for this arm and camera (``fast=False``: the general ones).

    Planar geometry: two revolute joints about parallel axes along gravity (:func:`.planar.planar_geometry`),
    p = 2; the float task model also needs m = 1 affine camera and a reference law that reads floats
    (``general_law`` False). Closed-form regressor: additionally the planar_2link parameterization.
    """
    geometry = planar_geometry(kin.model, kin.frame_id) if fast and kin.p == 2 else None
    task: TaskModel = GeneralModel(kin, cameras)
    if geometry is not None and not general_law and cameras.m == 1 and isinstance(cameras.cameras[0],
                                                                                   AffineCamera):
        task = PlanarAffineModel(PlanarKinematics(geometry), cameras.cameras[0])
    dyn: AdaptiveDynamics = PinocchioDynamics(reg)
    if geometry is not None and reg.parameterization == 'planar_2link':
        dyn = Planar2LinkDynamics()
    return task, dyn
