"""The Slotine-Li dynamic regressor of (7)/(24)-(25) from a pinocchio model.

``Y_d(q, q_dot, q_dot_r, q_ddot_r) θ = M(q) q_ddot_r + C(q, q_dot) q_dot_r + g(q)`` with C the Christoffel
matrix, so that ``M_dot - 2C`` is skew (Property 2). With pinocchio's joint torque regressor
``Y(q, v, a) π = M(q) a + C(q, v) v + g(q)``, the Coriolis term is the quadratic form ``Q(v) = C(q, v) v``
whose symmetric bilinear form ``C(q, v) w`` follows by polarization (gravity cancels in the difference):

    Y_d = Y(q, 0, q_ddot_r) + (Y(q, q_dot + q_dot_r, 0) - Y(q, q_dot - q_dot_r, 0)) / 4

Parameterizations: ``full`` uses pinocchio's 10 inertial parameters per link
``[m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]`` (inertia about the joint frame origin);
``base`` is a minimal set found numerically for any arm (independent columns of the regressor over random
states; see :func:`base_parameter_map`); ``planar_2link`` is the textbook base set of a horizontal two-link
arm whose link-2 centre of mass lies on the link's x axis (Slotine & Li, "Applied Nonlinear Control",
1991, Sec. 9.2; Spong et al.):

    θ1 = I_zz1 + I_zz2 + m2 l1^2,   θ2 = I_zz2,   θ3 = l1 m2 c2x

so that M = [[θ1 + 2 θ3 cos q2, θ2 + θ3 cos q2], [θ2 + θ3 cos q2, θ2]].
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from dual_space_controller.core.errors import ConfigError

Array = NDArray[np.float64]

PARAMETERIZATIONS = ('planar_2link', 'base', 'full')
#: index of I_zz and of m c_x in pinocchio's 10 dynamic parameters of one link
_IZZ, _MCX, _M = 9, 1, 0


class Regressor:
    """Slotine-Li regressor in a chosen parameterization ``θ = K π`` with ``Y_θ = Y_π P``."""

    def __init__(self, model: pin.Model, parameterization: str = 'planar_2link') -> None:
        self.model = model
        self.data = model.createData()
        self.n = model.nv
        n10 = 10 * self.n
        if parameterization == 'full':
            self.P: Array = np.eye(n10)
            self.K: Array = np.eye(n10)
        elif parameterization == 'planar_2link':
            l1 = self._check_planar_2link(model)
            P = np.zeros((n10, 3))
            P[_IZZ, 0] = 1.0
            P[10 + _IZZ, 1] = 1.0
            P[_IZZ, 1] = -1.0
            P[10 + _MCX, 2] = 1.0 / l1
            K = np.zeros((3, n10))
            K[0, _IZZ] = K[0, 10 + _IZZ] = 1.0
            K[0, 10 + _M] = l1 * l1
            K[1, 10 + _IZZ] = 1.0
            K[2, 10 + _MCX] = l1
            self.P, self.K = P, K
        elif parameterization == 'base':
            self.P, self.K = base_parameter_map(model)
        else:
            raise ConfigError('adaptation.parameterization', parameterization,
                              f'must be one of {", ".join(PARAMETERIZATIONS)}')
        self.parameterization = parameterization
        self.size = self.P.shape[1]
        self._zero = np.zeros(self.n)

    @staticmethod
    def _check_planar_2link(model: pin.Model) -> float:
        bad = ConfigError('adaptation.parameterization', 'planar_2link',
                          'needs a 2-joint arm with parallel z joint axes and joint 2 on link 1 x axis')
        if model.nv != 2:
            raise bad
        for j in (1, 2):
            if model.joints[j].shortname() != 'JointModelRZ':
                raise bad
        M2 = model.jointPlacements[2]
        t = M2.translation
        if abs(t[1]) > 1e-12 or not np.allclose(M2.rotation, np.eye(3)) or t[0] <= 0:
            raise bad
        return float(t[0])

    def base_from_inertial(self, pi: Array) -> Array:
        """``θ = K π`` from pinocchio's 10-per-link inertial parameters."""
        return self.K @ pi

    def joint_torque(self, q: Array, v: Array, a: Array) -> Array:
        """Pinocchio's regressor ``Y(q, v, a)`` in this parameterization: ``Y θ = M a + C(q, v) v + g``."""
        Y: Array = pin.computeJointTorqueRegressor(self.model, self.data, q, v, a) @ self.P
        return Y

    def slotine_li(self, q: Array, q_dot: Array, q_dot_r: Array, q_ddot_r: Array) -> Array:
        """``Y_d(q, q_dot, q_dot_r, q_ddot_r)`` (n, size) by polarization of the Coriolis quadratic form."""
        m, d, z = self.model, self.data, self._zero
        Y = pin.computeJointTorqueRegressor(m, d, q, z, q_ddot_r)
        Yp = pin.computeJointTorqueRegressor(m, d, q, q_dot + q_dot_r, z)
        Ym = pin.computeJointTorqueRegressor(m, d, q, q_dot - q_dot_r, z)
        Y_d: Array = (Y + 0.25 * (Yp - Ym)) @ self.P
        return Y_d

    def kinetic_energy_row(self, q: Array, v: Array) -> Array:
        """Row ``y`` with ``1/2 v^T M(q) v = y θ`` (pinocchio's kinetic-energy regressor)."""
        return np.asarray(pin.computeKineticEnergyRegressor(self.model, self.data, q, v)) @ self.P


#: relative tolerance on the regressor's column residual below which a column counts as dependent
BASE_TOL = 1e-8


def base_parameter_map(model: pin.Model, samples: int = 60, seed: int = 0) -> tuple[Array, Array]:
    """A minimal (base) parameter set of any arm: ``Y_base = Y_full P``, ``θ_base = K π``.

    The joint-torque regressor is sampled at random states (q, v, a); its columns are taken in pinocchio's
    order and kept when they are not in the span of those already kept (the classic numerical base-parameter
    method, cf. Gautier 1990). The dropped columns are exact combinations ``Y_dep = Y_ind B`` of the kept
    ones, so ``Y_full π = Y_ind (π_ind + B π_dep)``: P selects the kept columns, ``K = [I | B]``. For the
    horizontal 2R arm this gives 4 parameters (the planar_2link set plus m2 c2y, which the textbook set
    assumes zero); for a horizontal 3R arm 7.
    """
    rng = np.random.default_rng(seed)
    data = model.createData()
    n = model.nv
    rows = []
    for _ in range(samples):
        # seeded (not pinocchio's global generator): the same model always gives the same map
        lo = np.where(np.isfinite(model.lowerPositionLimit), model.lowerPositionLimit, -np.pi)
        hi = np.where(np.isfinite(model.upperPositionLimit), model.upperPositionLimit, np.pi)
        q = rng.uniform(lo, hi)
        v, a = rng.uniform(-2, 2, (2, n))
        rows.append(np.array(pin.computeJointTorqueRegressor(model, data, q, v, a)))
    W = np.vstack(rows)
    scale = float(np.linalg.norm(W, axis=0).max())
    keep: list[int] = []
    for j in range(W.shape[1]):
        col = W[:, j]
        if np.linalg.norm(col) <= BASE_TOL * scale:
            continue
        if keep:
            B, *_ = np.linalg.lstsq(W[:, keep], col, rcond=None)
            if np.linalg.norm(col - W[:, keep] @ B) <= BASE_TOL * scale:
                continue
        keep.append(j)
    n10 = W.shape[1]
    P = np.zeros((n10, len(keep)))
    P[keep, range(len(keep))] = 1.0
    coeffs, *_ = np.linalg.lstsq(W[:, keep], W, rcond=None)     # W = W_ind @ coeffs
    K = np.where(np.abs(coeffs) < 1e-9, 0.0, coeffs)
    return P, K
