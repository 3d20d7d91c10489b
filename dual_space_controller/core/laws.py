"""Reference laws: the sliding vector (23) and the task-space part of the torque (24), as strategies.

A reference law turns the controller's models at one step (:class:`~.models.Kin`) and the region terms
(:class:`RegionTerms`: (16)-(22) and the reference vector) into ``q_dot_r``, its analytic derivative
``q_ddot_r``, ``s = q_dot - q_dot_r`` and the task-space force of (24); the controller adds ``-K_v s + Y_d θ_hat``
and adapts (25). Strategies:

- :class:`DualSpaceLaw` -- the paper (``dual_space``) and its vision-only variant (``image_only``: no Cartesian
  region), for any arm and cameras (numpy arrays):

      w        = J_I^+ x_a_dot + α_x J_I^T ξ - α_r ε                       (task-space reference rate, m/s)
      q_dot_r  = J_m^+ w,       s = q_dot - q_dot_r                          (23)
      q_ddot_r = (d/dt J_m^+) w + J_m^+ w_dot                                (analytic, contains ∂²f/∂Δx²)
      force    = k_p J_m^T (α_x J_I^T ξ - α_r ε)                             (the potentials' part of (24))

  with ``w_dot = J_I^+ x_a_ddot + α_x J_I^T ξ_dot - α_r ε_dot (+ d/dt J_I^+ x_a_dot + α_x J_I_dot^T ξ)``.
- :class:`DualSpaceLaw2x2` -- the same law for n = p = 2m = 2 with a constant J_I on Python floats (the
  default world); the tests hold it against :class:`DualSpaceLaw` to 1e-12.
- :class:`CartesianTrackingLaw` -- the ``cartesian_only`` baseline (Slotine & Li 1987, task-space form).

Near a singular J_m (``lam`` > 0, the singularity guard) J_m^+ is the damped inverse ``J^T (J J^T + λ² I)^-1``
and its rate is taken at constant λ.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.core.camera_model import StackedCameras
from dual_space_controller.core.kinematics import (
    damped_right_pinv,
    damped_right_pinv_rate,
    left_pinv,
    left_pinv_rate,
    right_pinv,
    right_pinv_rate,
)
from dual_space_controller.core.models import Kin

Array = NDArray[np.float64]


@dataclass(slots=True)
class RegionTerms:
    """The image and Cartesian terms of one step, (8)-(22) (lists: 2m image coordinates, p Cartesian)."""

    x_d: list[float]          #: desired image point (V)
    x_d_dot: list[float]      #: its rate (zero while the clock of (22) is frozen)
    x_d_ddot: list[float]
    xi: list[float]           #: Δξ_h + Δξ_l (16)-(17)
    xi_dot: list[float]
    x_a_dot: list[float]      #: reference vector
    x_a_ddot: list[float]
    eps: list[float]          #: Δε_r (21)
    eps_dot: list[float]
    # diagnostics (read by the controller's output, not by the laws)
    dxi_h: list[float]
    dxi_l: list[float]
    f_h: list[float]          #: (m,) high-order region function; inf when not visible
    P_c: float                #: image potential (13), with k_p α_x
    P_r: float                #: Cartesian potential (19), with k_p α_r
    visible: bool             #: every feature point measured
    in_image: bool            #: inside the high-order image region
    in_cartesian: bool        #: Δε_r = 0
    running: bool             #: the trajectory clock advances (22)
    image_error: float        #: ||x - x_d|| (V), NaN when not visible


class Reference(NamedTuple):
    """What a reference law gives (lists of n floats)."""

    q_dot_r: list[float]
    q_ddot_r: list[float]
    s: list[float]
    force: list[float]        #: task-space part of the torque (24), N m


class ReferenceLaw(Protocol):
    """Seam: (23) and the task-space force of (24) from the models and the region terms."""

    floats: bool                  #: reads float-tuple matrices (the planar task model)
    uses_cartesian_region: bool   #: the Cartesian region (18)-(21) acts
    clock_always_runs: bool       #: the trajectory clock runs from t = 0 (no reaching phase)

    def reference(self, kin: Kin, lam: float, q_dot: list[float], terms: RegionTerms) -> Reference:
        """q_dot_r, q_ddot_r, s and the task-space force."""
        ...


def task_inverse(J_m: Array, J_m_dot: Array, lam: float) -> tuple[Array, Array]:
    """``J_m^+`` and ``d/dt J_m^+``: exact (right) pseudo-inverse, or damped by ``lam`` near a singularity.

    In the damped zone the rate is taken at constant λ (λ changes slowly with σ_min there); the
    paper's analysis assumes a non-singular J_m, so this zone is a safety net, not part of the proof.
    """
    if lam > 0.0:
        J_pinv, B_inv = damped_right_pinv(J_m, lam)
        return J_pinv, damped_right_pinv_rate(J_m, J_m_dot, B_inv)
    J_pinv = right_pinv(J_m)
    if J_m.shape[0] == J_m.shape[1]:   # d/dt J^-1 = -J^-1 J_dot J^-1
        return J_pinv, -J_pinv @ J_m_dot @ J_pinv
    return J_pinv, right_pinv_rate(J_m, J_m_dot, J_pinv)


class DualSpaceLaw:
    """(23)-(24) of the paper for any arm and cameras; ``use_cartesian`` False is the image_only baseline."""

    floats = False
    clock_always_runs = False

    def __init__(self, k_p: float, alpha_x: float, alpha_r: float, *, use_cartesian: bool = True) -> None:
        self.k_p, self.alpha_x, self.alpha_r = k_p, alpha_x, alpha_r
        self.uses_cartesian_region = use_cartesian

    def reference(self, kin: Kin, lam: float, q_dot: list[float], terms: RegionTerms) -> Reference:
        """The module's formulas on numpy arrays."""
        ax, ar = self.alpha_x, self.alpha_r
        J_I, J_I_pinv, J_I_dot = kin.J_I, kin.J_I_pinv, kin.J_I_dot
        J_I_T = J_I.T
        xi, x_a_dot, eps = np.array(terms.xi), np.array(terms.x_a_dot), np.array(terms.eps)
        task_force = ax * (J_I_T @ xi) - ar * eps         # α_x J_I^T ξ - α_r Δε_r (m/s)
        w = J_I_pinv @ x_a_dot + task_force
        w_dot = J_I_pinv @ np.array(terms.x_a_ddot) + ax * (J_I_T @ np.array(terms.xi_dot)) \
            - ar * np.array(terms.eps_dot)
        if J_I_dot is not None:
            w_dot = w_dot + left_pinv_rate(J_I, J_I_dot, J_I_pinv) @ x_a_dot + ax * (J_I_dot.T @ xi)
        J_m = kin.J_m
        J_m_pinv, J_m_pinv_rate = task_inverse(J_m, kin.J_m_dot, lam)
        q_dot_r = J_m_pinv @ w
        q_ddot_r = J_m_pinv_rate @ w + J_m_pinv @ w_dot
        s = np.array(q_dot) - q_dot_r
        force = self.k_p * (J_m.T @ task_force)
        return Reference(q_dot_r.tolist(), q_ddot_r.tolist(), s.tolist(), force.tolist())


class DualSpaceLaw2x2:
    """:class:`DualSpaceLaw` for n = p = 2m = 2 and a constant J_I, on floats (matrices row-major tuples)."""

    floats = True
    clock_always_runs = False

    def __init__(self, k_p: float, alpha_x: float, alpha_r: float, *, use_cartesian: bool = True) -> None:
        self.k_p, self.alpha_x, self.alpha_r = k_p, alpha_x, alpha_r
        self.uses_cartesian_region = use_cartesian

    def reference(self, kin: Kin, lam: float, q_dot: list[float], terms: RegionTerms) -> Reference:
        """The module's formulas written out for 2 x 2 matrices."""
        ax, ar = self.alpha_x, self.alpha_r
        i00, i01, i10, i11 = kin.J_I
        p00, p01, p10, p11 = kin.J_I_pinv
        j00, j01, j10, j11 = kin.J_m
        d00, d01, d10, d11 = kin.J_m_dot
        g0, g1 = terms.xi
        gd0, gd1 = terms.xi_dot
        a0, a1 = terms.x_a_dot
        aa0, aa1 = terms.x_a_ddot
        e0, e1 = terms.eps
        ed0, ed1 = terms.eps_dot
        f0 = ax * (i00 * g0 + i10 * g1) - ar * e0          # α_x J_I^T ξ - α_r ε
        f1 = ax * (i01 * g0 + i11 * g1) - ar * e1
        w0 = p00 * a0 + p01 * a1 + f0
        w1 = p10 * a0 + p11 * a1 + f1
        wd0 = p00 * aa0 + p01 * aa1 + ax * (i00 * gd0 + i10 * gd1) - ar * ed0
        wd1 = p10 * aa0 + p11 * aa1 + ax * (i01 * gd0 + i11 * gd1) - ar * ed1
        if lam == 0.0:   # J_m^+ = J_m^-1, q_ddot_r = J_m^-1 (w_dot - J_m_dot q_dot_r)
            det = j00 * j11 - j01 * j10
            qr0 = (j11 * w0 - j01 * w1) / det
            qr1 = (j00 * w1 - j10 * w0) / det
            b0 = wd0 - (d00 * qr0 + d01 * qr1)
            b1 = wd1 - (d10 * qr0 + d11 * qr1)
            qa0, qa1 = (j11 * b0 - j01 * b1) / det, (j00 * b1 - j10 * b0) / det
        else:
            # B = J J^T + λ² I, u = B^-1 w, q_dot_r = J^T u,
            # q_ddot_r = J_dot^T u + J^T B^-1 (w_dot - J_dot q_dot_r - J J_dot^T u)   (rate at constant λ)
            l2 = lam * lam
            b00 = j00 * j00 + j01 * j01 + l2
            b01 = j00 * j10 + j01 * j11
            b11 = j10 * j10 + j11 * j11 + l2
            bdet = b00 * b11 - b01 * b01
            u0, u1 = (b11 * w0 - b01 * w1) / bdet, (b00 * w1 - b01 * w0) / bdet
            qr0, qr1 = j00 * u0 + j10 * u1, j01 * u0 + j11 * u1
            v0, v1 = d00 * u0 + d10 * u1, d01 * u0 + d11 * u1               # J_dot^T u
            c0 = wd0 - (d00 * qr0 + d01 * qr1) - (j00 * v0 + j01 * v1)
            c1 = wd1 - (d10 * qr0 + d11 * qr1) - (j10 * v0 + j11 * v1)
            z0, z1 = (b11 * c0 - b01 * c1) / bdet, (b00 * c1 - b01 * c0) / bdet
            qa0, qa1 = v0 + j00 * z0 + j10 * z1, v1 + j01 * z0 + j11 * z1
        kp = self.k_p
        return Reference([qr0, qr1], [qa0, qa1], [q_dot[0] - qr0, q_dot[1] - qr1],
                         [kp * (j00 * f0 + j10 * f1), kp * (j01 * f0 + j11 * f1)])


class CartesianTrackingLaw:
    """Baseline: Slotine-Li adaptive tracking in Cartesian space (Slotine & Li 1987, task-space form).

    The desired image trajectory is mapped into the plane through the controller's camera calibration,
    ``r_d = h_I^-1(x_d)``, ``r_d_dot = J_I^+ x_d_dot``, ``r_d_ddot = J_I^+ (x_d_ddot - J_I_dot r_d_dot)``;
    then ``q_dot_r = J_m^+ (r_d_dot - λ e)``, ``e = r - r_d``, and ``τ = -K_c J_m^T e - K_v s + Y_d θ_hat``.
    A calibration error moves r_d, so this law converges to the wrong image point. It has no reaching phase:
    the trajectory clock runs from t = 0.
    """

    floats = False
    uses_cartesian_region = False
    clock_always_runs = True

    def __init__(self, cameras: StackedCameras, lam: float, stiffness: float) -> None:
        self.cameras, self.lam, self.k_c = cameras, lam, stiffness

    def reference(self, kin: Kin, lam: float, q_dot: list[float], terms: RegionTerms) -> Reference:
        """The class formulas (λ of the guard is ``lam``, this law's own gain ``self.lam``)."""
        cam = self.cameras
        x_d = np.array(terms.x_d)
        r_d = cam.inverse(x_d)
        J_I = cam.jacobian(r_d)
        J_I_pinv = left_pinv(J_I)
        r_d_dot = J_I_pinv @ np.array(terms.x_d_dot)
        r_d_ddot = J_I_pinv @ (np.array(terms.x_d_ddot) - cam.jacobian_dot(r_d, r_d_dot) @ r_d_dot)
        e, e_dot = np.array(kin.r) - r_d, np.array(kin.r_dot) - r_d_dot
        w = r_d_dot - self.lam * e
        w_dot = r_d_ddot - self.lam * e_dot
        J_m = kin.J_m
        J_m_pinv, J_m_pinv_rate = task_inverse(J_m, kin.J_m_dot, lam)
        q_dot_r = J_m_pinv @ w
        q_ddot_r = J_m_pinv_rate @ w + J_m_pinv @ w_dot
        s = np.array(q_dot) - q_dot_r
        return Reference(q_dot_r.tolist(), q_ddot_r.tolist(), s.tolist(), (-self.k_c * (J_m.T @ e)).tolist())
