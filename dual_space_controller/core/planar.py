"""Closed forms of the common case: a two-joint arm turning about parallel axes along gravity (the SCARA).

The general paths (pinocchio's kinematics, joint-torque regressor and ABA) serve any arm from a URDF; for a
planar two-revolute-joint arm they cost ~1 us per call in Python-to-C++ overhead, a third of a control step.
This module gives the same quantities on Python floats. :func:`planar_geometry` decides from the model
whether the closed forms hold (and returns ``None`` otherwise, so the general path is used); the tests hold
every formula here against pinocchio to 1e-12 over states of real runs (``test_core.py``, ``test_plant.py``).

Geometry (read from the pinocchio model, m, rad): joint 1 at ``t1`` turned by ``ψ1`` about z, joint 2 at
``t2`` in joint 1's frame turned by ``ψ2``, the end-effector frame at ``t_f`` in joint 2's frame. With
``φ1 = ψ1 + q1``, ``φ12 = φ1 + ψ2 + q2`` and ``R(φ)`` the planar rotation, eq. (1)-(2):

    r = t1 + R(φ1) t2 + R(φ12) t_f,      e = R(φ12) t_f,   d = r - t1,   ω = q_dot1 + q_dot2
    J_m = [[-d_y, -e_y], [d_x, e_x]],    J_m_dot = [[-r_dot_y, -ω e_x], [r_dot_x, -ω e_y]]

Dynamics of the arm (eq. (5); Spong, Hutchinson, Vidyasagar, "Robot Modeling and Control", 2006, Sec. 7.3),
with the inertias ``I1``, ``I2`` about the joint axes, the mass ``m2`` and first moment ``m2 c2`` of link 2 in
its joint frame, ``p = t2``:

    g(q2) = A cos(ψ2 + q2) + B sin(ψ2 + q2),   A = p_x m2c2_x + p_y m2c2_y,   B = p_y m2c2_x - p_x m2c2_y
    M = [[I1 + I2 + m2 |p|² + 2 g, I2 + g], [I2 + g, I2]]
    C(q, q_dot) q_dot = [g' (2 q_dot1 q_dot2 + q_dot2²), -g' q_dot1²]    (Christoffel symbols; g' = dg/dq2)

and the textbook base set of the controller (``planar_2link``: θ1 = I1 + I2 + m2 l1², θ2 = I2, θ3 = m2 l1 lc2,
i.e. A = θ3, B = 0, ψ2 = 0): Slotine-Li regressor (7) ``Y_d θ = M q_ddot_r + C(q, q_dot) q_dot_r`` with
``C = [[g' q_dot2, g' (q_dot1 + q_dot2)], [-g' q_dot1, 0]]``,

    Y_d = [[a1, a2, c (2 a1 + a2) - s (q_dot2 v1 + (q_dot1 + q_dot2) v2)],
           [0, a1 + a2, c a1 + s q_dot1 v1]]          (v = q_dot_r, a = q_ddot_r, c, s of q2)

and the kinetic-energy row ``1/2 v^T M(θ) v = [v1²/2, v1 v2 + v2²/2, c (v1² + v1 v2)] θ``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

#: Largest |entry| of a joint placement's rotation outside a rotation about z that still counts as one.
ROTATION_TOL = 1e-15


@dataclass(frozen=True)
class PlanarGeometry:
    """Where the joints and the end-effector frame of a planar 2R arm are (m, rad; see the module)."""

    t1: tuple[float, float]
    psi1: float
    t2: tuple[float, float]
    psi2: float
    t_f: tuple[float, float]


def _about_z(R: np.ndarray) -> float | None:
    """The angle of ``R`` if it is a rotation about z (to :data:`ROTATION_TOL`), else None."""
    psi = math.atan2(float(R[1, 0]), float(R[0, 0]))
    c, s = math.cos(psi), math.sin(psi)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return psi if float(np.abs(R - Rz).max()) <= ROTATION_TOL else None


def planar_geometry(model: pin.Model, frame_id: int | None = None) -> PlanarGeometry | None:
    """The geometry of ``model`` if it is a planar two-joint arm the closed forms describe, else None.

    Conditions: two revolute joints about their own z axes (pinocchio ``JointModelRZ``), joint 2 on link 1,
    both placements rotations about z only (so both axes are the base z axis), gravity along that axis (no
    joint torque), no rotor inertia (``armature``), and the frame (when given) on link 2.
    """
    if model.njoints != 3 or model.nv != 2 or model.nq != 2 or list(model.parents)[1:] != [0, 1]:
        return None
    if any(model.joints[j].shortname() != 'JointModelRZ' for j in (1, 2)):
        return None
    if np.any(np.asarray(model.armature) != 0.0):
        return None
    g = np.asarray(model.gravity.linear)
    if g[0] != 0.0 or g[1] != 0.0:
        return None
    P1, P2 = model.jointPlacements[1], model.jointPlacements[2]
    psi1, psi2 = _about_z(P1.rotation), _about_z(P2.rotation)
    if psi1 is None or psi2 is None:
        return None
    t_f = (0.0, 0.0)
    if frame_id is not None:
        frame = model.frames[frame_id]
        if frame.parentJoint != 2:
            return None
        t_f = (float(frame.placement.translation[0]), float(frame.placement.translation[1]))
    return PlanarGeometry(t1=(float(P1.translation[0]), float(P1.translation[1])), psi1=psi1,
                          t2=(float(P2.translation[0]), float(P2.translation[1])), psi2=psi2, t_f=t_f)


class PlanarKinematics:
    """h(q), J_m(q) and J_m_dot of a planar 2R arm on floats (eq. (1)-(2); formulas in the module)."""

    def __init__(self, geometry: PlanarGeometry) -> None:
        self.geometry = geometry
        self._t1 = geometry.t1
        self._psi1 = geometry.psi1
        self._t2 = geometry.t2
        self._psi2 = geometry.psi2
        self._tf = geometry.t_f

    def floats(self, q1: float, q2: float, v1: float, v2: float
               ) -> tuple[float, float, float, float, tuple[float, float, float, float],
                          tuple[float, float, float, float], float]:
        """``(r_x, r_y, r_dot_x, r_dot_y, J_m, J_m_dot, σ_min(J_m))``, the matrices row-major (m, m/s, m).

        σ_min = |det J_m| / σ_max with σ_max² = (t + sqrt(t² - 4 det²)) / 2, t = ||J_m||_F² (no cancellation
        near a singular J_m; :func:`~dual_space_controller.core.kinematics.sigma_min_2x2`).
        """
        a1 = self._psi1 + q1
        a12 = a1 + self._psi2 + q2
        c1, s1 = math.cos(a1), math.sin(a1)
        c12, s12 = math.cos(a12), math.sin(a12)
        t2x, t2y = self._t2
        tfx, tfy = self._tf
        ex, ey = c12 * tfx - s12 * tfy, s12 * tfx + c12 * tfy
        dx = c1 * t2x - s1 * t2y + ex
        dy = s1 * t2x + c1 * t2y + ey
        rdx = -dy * v1 - ey * v2
        rdy = dx * v1 + ex * v2
        w = v1 + v2
        det = ey * dx - dy * ex          # det [[-d_y, -e_y], [d_x, e_x]]
        tr = dy * dy + ey * ey + dx * dx + ex * ex
        smax = math.sqrt(0.5 * (tr + math.sqrt(max(0.0, tr * tr - 4.0 * det * det))))
        return (self._t1[0] + dx, self._t1[1] + dy, rdx, rdy, (-dy, -ey, dx, ex),
                (-rdy, -w * ex, rdx, -w * ey), abs(det) / smax if smax > 0.0 else 0.0)

    def position_floats(self, q1: float, q2: float) -> tuple[float, float]:
        """``h(q)`` (m)."""
        a1 = self._psi1 + q1
        a12 = a1 + self._psi2 + q2
        c1, s1 = math.cos(a1), math.sin(a1)
        c12, s12 = math.cos(a12), math.sin(a12)
        t2x, t2y = self._t2
        tfx, tfy = self._tf
        return (self._t1[0] + c1 * t2x - s1 * t2y + c12 * tfx - s12 * tfy,
                self._t1[1] + s1 * t2x + c1 * t2y + s12 * tfx + c12 * tfy)


def planar_2link_regressor(q2: float, qd1: float, qd2: float, v1: float, v2: float, a1: float, a2: float
                           ) -> tuple[float, float, float, float, float, float]:
    """Slotine-Li ``Y_d`` (2 x 3, row-major) of the planar_2link set (the module's formula)."""
    c, s = math.cos(q2), math.sin(q2)
    return (a1, a2, c * (2.0 * a1 + a2) - s * (qd2 * v1 + (qd1 + qd2) * v2),
            0.0, a1 + a2, c * a1 + s * qd1 * v1)


def planar_2link_kinetic_row(q2: float, v1: float, v2: float) -> tuple[float, float, float]:
    """``y`` with ``1/2 v^T M(θ, q) v = y θ`` for the planar_2link set (J per unit θ)."""
    return 0.5 * v1 * v1, v1 * v2 + 0.5 * v2 * v2, math.cos(q2) * (v1 * v1 + v1 * v2)


@dataclass(frozen=True)
class PlanarInertia:
    """The inertial constants of a planar 2R arm's M(q) (kg m², kg m; see the module)."""

    K1: float     #: I1 + I2 + m2 |p|²
    I2: float     #: I2 about joint 2's axis
    A: float      #: p_x m2c2_x + p_y m2c2_y
    B: float      #: p_y m2c2_x - p_x m2c2_y
    psi2: float

    @classmethod
    def from_model(cls, model: pin.Model, geometry: PlanarGeometry) -> PlanarInertia:
        """From pinocchio's link inertias (``toDynamicParameters``: I about the joint frame origin)."""
        pi1 = np.asarray(model.inertias[1].toDynamicParameters(), dtype=np.float64)
        pi2 = np.asarray(model.inertias[2].toDynamicParameters(), dtype=np.float64)
        px, py = geometry.t2
        m2, mcx, mcy = float(pi2[0]), float(pi2[1]), float(pi2[2])
        I1, I2 = float(pi1[9]), float(pi2[9])
        return cls(K1=I1 + I2 + m2 * (px * px + py * py), I2=I2, A=px * mcx + py * mcy, B=py * mcx - px * mcy,
                   psi2=geometry.psi2)

    def acceleration(self, q2: float, v1: float, v2: float, tau1: float, tau2: float) -> tuple[float, float]:
        """Forward dynamics ``q_ddot = M^-1 (tau - C q_dot)`` (rad/s²)."""
        a = self.psi2 + q2
        c, s = math.cos(a), math.sin(a)
        g = self.A * c + self.B * s
        gp = self.B * c - self.A * s
        m11 = self.K1 + 2.0 * g
        m12 = self.I2 + g
        m22 = self.I2
        h1 = tau1 - gp * (2.0 * v1 * v2 + v2 * v2)
        h2 = tau2 + gp * v1 * v1
        det = m11 * m22 - m12 * m12
        return (m22 * h1 - m12 * h2) / det, (m11 * h2 - m12 * h1) / det

    def mass_matrix(self, q2: float) -> tuple[float, float, float]:
        """``(M11, M12, M22)`` (kg m²)."""
        a = self.psi2 + q2
        g = self.A * math.cos(a) + self.B * math.sin(a)
        return self.K1 + 2.0 * g, self.I2 + g, self.I2
