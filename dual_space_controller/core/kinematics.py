"""The controller's kinematic model of the arm (its own estimate, from a URDF): h(q), J_m(q) and its rate.

The controller never sees the simulated plant; it builds a pinocchio model from the URDF named by its own
parameters (eq. (1)-(2): ``r = h(q)``, ``r_dot = J_m(q) q_dot``). Only the planar position (the first ``p``
coordinates of the end-effector frame in the base frame, m) is used: the paper's p < 3.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from dual_space_controller.core.errors import ConfigError

Array = NDArray[np.float64]

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def load_urdf_model(path: str | Path, joint_names: Sequence[str], *, param: str = 'urdf_file') -> pin.Model:
    """Load a URDF with pinocchio and check that its joints are exactly ``joint_names`` in that order.

    Raises ConfigError naming ``param`` (the file) or ``joint_names``.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(param, str(path), 'file not found')
    try:
        model = pin.buildModelFromUrdf(str(p))
    except Exception as e:
        raise ConfigError(param, str(path), f'is not a URDF pinocchio can load: {e}') from e
    names = list(model.names)[1:]
    if names != list(joint_names):
        raise ConfigError('joint_names', list(joint_names), f'must equal the URDF joints in order: {names}')
    if model.nq != model.nv:
        raise ConfigError(param, str(path), 'only revolute/prismatic joints (nq == nv) are supported')
    return model


def scale_link_lengths(model: pin.Model, scale: float) -> None:
    """Scale every joint and frame offset of ``model`` in place (a link-length calibration error)."""
    for j in range(1, model.njoints):
        M = model.jointPlacements[j]
        model.jointPlacements[j] = pin.SE3(M.rotation, M.translation * scale)
    for i in range(len(model.frames)):
        f = model.frames[i]
        f.placement = pin.SE3(f.placement.rotation, f.placement.translation * scale)
        model.frames[i] = f


class ArmKinematics:
    """Forward kinematics, task Jacobian and its time derivative for one frame, with reused pinocchio data.

    Example (default SCARA, l1 = 0.35 m, l2 = 0.30 m): at q = (0, pi/2), r = (0.35, 0.30) and
    J_m = [[-0.30, -0.30], [0.65 - 0.30, 0]] ... = [[-0.3, -0.3], [0.35, 0.0]].
    """

    def __init__(self, model: pin.Model, frame: str, p: int = 2, *, param: str = 'end_effector_frame') -> None:
        if not model.existFrame(frame):
            raise ConfigError(param, frame, 'no such frame in the URDF')
        self.model = model
        self.data = model.createData()
        self.frame_id = model.getFrameId(frame)
        self.n = model.nv
        self.p = p

    def update(self, q: Array, q_dot: Array) -> tuple[Array, Array, Array]:
        """``(r, J_m, J_m_dot)`` at (q, q_dot): position (p,) m, Jacobian (p, n), its time rate (p, n)."""
        m, d = self.model, self.data
        pin.computeJointJacobiansTimeVariation(m, d, q, q_dot)
        pin.updateFramePlacements(m, d)
        J = pin.getFrameJacobian(m, d, self.frame_id, _LWA)[: self.p]
        J_dot = pin.getFrameJacobianTimeVariation(m, d, self.frame_id, _LWA)[: self.p]
        r = d.oMf[self.frame_id].translation[: self.p].copy()
        return r, J, J_dot

    def position(self, q: Array) -> Array:
        """``h(q)`` (p,) m (eq. (1))."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return np.array(self.data.oMf[self.frame_id].translation[: self.p])


def right_pinv(J: Array) -> Array:
    """``J^+ = J^T (J J^T)^-1`` for a full-row-rank J (p <= n); the inverse when square (2x2 in closed form)."""
    if J.shape == (2, 2):
        a, b, c, d = J.ravel().tolist()
        det = a * d - b * c
        return np.array([[d / det, -b / det], [-c / det, a / det]])
    return J.T @ np.linalg.inv(J @ J.T)


def sigma_min_2x2(j00: float, j01: float, j10: float, j11: float) -> float:
    """σ_min of a 2 x 2 matrix: ``|det J| / σ_max`` with ``σ_max² = (t + sqrt(t² - 4 det²)) / 2``, t = ||J||_F².

    (Not ``(t - sqrt(t² - 4 det²)) / 2``, which cancels catastrophically near a singular J.)
    """
    det = j00 * j11 - j01 * j10
    tr = j00 * j00 + j01 * j01 + j10 * j10 + j11 * j11
    smax = math.sqrt(0.5 * (tr + math.sqrt(max(0.0, tr * tr - 4.0 * det * det))))
    return abs(det) / smax if smax > 0.0 else 0.0


def smallest_singular_value(J: Array) -> float:
    """σ_min of a p x n task Jacobian (p <= n); for 2 x n in closed form (see :func:`sigma_min_2x2`)."""
    if J.shape == (2, 2):
        a, b, c, d = J.ravel().tolist()
        return sigma_min_2x2(a, b, c, d)
    if J.shape[0] == 2:
        (a, b), (_, c) = (J @ J.T).tolist()        # J J^T = [[a, b], [b, c]]: σ² are its eigenvalues
        tr, det = a + c, a * c - b * b
        lmax = 0.5 * (tr + math.sqrt(max(0.0, tr * tr - 4.0 * det)))
        return math.sqrt(max(0.0, det) / lmax) if lmax > 0.0 else 0.0
    return float(np.linalg.svd(J, compute_uv=False)[-1])


def damping(sigma_min: float, threshold: float, lambda_max: float) -> float:
    """Damping λ of the singularity guard (Nakamura & Hanafusa 1986; Chiaverini 1997, eq. 17).

    ``λ² = (1 - (σ_min / σ_0)²) λ_max²`` below the threshold σ_0, zero above it: far from singular
    configurations the pseudo-inverse is exact, near them ``|J^+| <= 1 / (2 λ)`` stays bounded.
    """
    if threshold <= 0.0 or sigma_min >= threshold:
        return 0.0
    return lambda_max * math.sqrt(1.0 - (sigma_min / threshold) ** 2)


def damped_right_pinv(J: Array, lam: float) -> tuple[Array, Array]:
    """``J^+ = J^T (J J^T + λ² I)^-1`` and ``B^-1 = (J J^T + λ² I)^-1``."""
    B_inv: Array = np.asarray(np.linalg.inv(J @ J.T + lam * lam * np.eye(J.shape[0])), dtype=np.float64)
    J_pinv: Array = J.T @ B_inv
    return J_pinv, B_inv


def damped_right_pinv_rate(J: Array, J_dot: Array, B_inv: Array) -> Array:
    """``d/dt J^+`` of the damped inverse at constant λ: ``J_dot^T B^-1 - J^T B^-1 (J_dot J^T + J J_dot^T) B^-1``."""
    return J_dot.T @ B_inv - J.T @ B_inv @ (J_dot @ J.T + J @ J_dot.T) @ B_inv


def right_pinv_rate(J: Array, J_dot: Array, J_pinv: Array) -> Array:
    """``d/dt J^+`` for the right pseudo-inverse: ``J_dot^T B^-1 - J^T B^-1 (J_dot J^T + J J_dot^T) B^-1``.

    For square J this reduces to ``-J^-1 J_dot J^-1``.
    """
    if J.shape[0] == J.shape[1]:
        return -J_pinv @ J_dot @ J_pinv
    B_inv = np.linalg.inv(J @ J.T)
    return J_dot.T @ B_inv - J.T @ B_inv @ (J_dot @ J.T + J @ J_dot.T) @ B_inv


def left_pinv(J: Array) -> Array:
    """``J^+ = (J^T J)^-1 J^T`` for a full-column-rank J (2m >= p); the inverse when square."""
    if J.shape[0] == J.shape[1]:
        return right_pinv(J)
    return np.linalg.inv(J.T @ J) @ J.T


def left_pinv_rate(J: Array, J_dot: Array, J_pinv: Array) -> Array:
    """``d/dt J^+`` for the left pseudo-inverse: ``-A^-1 (J_dot^T J + J^T J_dot) A^-1 J^T + A^-1 J_dot^T``."""
    if J.shape[0] == J.shape[1]:
        return -J_pinv @ J_dot @ J_pinv
    A_inv = np.linalg.inv(J.T @ J)
    return -A_inv @ (J_dot.T @ J + J.T @ J_dot) @ J_pinv + A_inv @ J_dot.T
