"""Camera geometry: the map from the marker's planar position r (m) to image points x (V), eq. (3).

The same classes serve both sides of the experiment: the simulated PSD camera (``sim_plant.camera``) uses
them with the TRUE calibration, the controller with its own ESTIMATED calibration. Nothing here imports
rclpy or knows which side it is on.

For each feature point the camera is a map x = h_I(r) from the marker plane (r in R^2, m) to the image
(x in R^2, V). The controller needs, besides x itself, the image Jacobian of eq. (3) of the paper,

    x_dot = J_I(r) r_dot,        J_I(r) = dx/dr   (2 x 2 per point),

and, because q_ddot_r contains d/dt J_I^+(r), its time derivative J_I_dot(r, r_dot) = d/dt J_I(r(t)), which
is given here analytically. m feature points (one per camera, several cameras of the same marker) are
stacked as x = [x_1; ...; x_m] in R^2m, J_I in R^(2m x 2) (:class:`StackedCameras`).

Models:

- :class:`AffineCamera` -- optical axis perpendicular to the plane (DESIGN.md section 3):
  x = beta R(phi) (r - r_o) + x_o; J_I = beta R(phi) is constant and J_I_dot = 0.
- :class:`PinholeCamera` -- a general, possibly tilted, pinhole camera; J_I depends on r through the
  depth. :meth:`PinholeCamera.looking_down` builds one that equals a given affine camera exactly.

Speed: these calls run in a 1 kHz control loop. Constant matrices are precomputed in ``__init__``; the
per-call arithmetic is done on Python floats (for 2-vectors this is about twice as fast as numpy's
small-array operations) and only the returned array is allocated. Returned arrays must be treated as
read-only: constant ones (the affine J_I and its zero derivative) are shared and marked non-writeable.

References: Chien Chern Cheah et al., "Reach then see" (the paper in /work/shared/reference), eq. (3);
R. Hartley and A. Zisserman, Multiple View Geometry, 2nd ed., ch. 6 (the pinhole camera) and ch. 8.1
(the homography induced by a world plane).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from dual_space_controller.core.errors import ConfigError, MeasurementError
from dual_space_controller.core.params import ParamSpec

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

__all__ = [
    'AffineCamera',
    'CameraModel',
    'PinholeCamera',
    'StackedCameras',
    'camera_from_params',
    'camera_param_specs',
    'rotation_rpy',
]


@runtime_checkable
class CameraModel(Protocol):
    """One feature point: the map r (m, in the marker plane) -> x (V, on the sensor), and its derivatives."""

    @property
    def dim_in(self) -> int:
        """Dimension of r (2: the marker moves in a plane)."""
        ...

    def project(self, r: FloatArray) -> FloatArray:
        """Image point x = h_I(r), shape (2,), V."""
        ...

    def jacobian(self, r: FloatArray) -> FloatArray:
        """J_I(r) = dx/dr of eq. (3), shape (2, 2), V/m."""
        ...

    def jacobian_dot(self, r: FloatArray, r_dot: FloatArray) -> FloatArray:
        """d/dt J_I(r(t)) for r_dot = dr/dt, shape (2, 2), V/(m s)."""
        ...

    def inverse(self, x: FloatArray) -> FloatArray:
        """The point r of the marker plane that projects to x, shape (2,), m."""
        ...

    def in_front(self, r: FloatArray) -> bool:
        """Whether r is in front of the camera (a point behind it cannot be seen)."""
        ...


def _as_vector(name: str, value: Any, n: int) -> FloatArray:
    """``value`` as a finite float array of shape (n,), or ValueError naming ``name``."""
    a = np.array(value, dtype=np.float64)
    if a.shape != (n,):
        raise ValueError(f'{name} must have shape ({n},), got {a.shape}')
    if not np.all(np.isfinite(a)):
        raise ValueError(f'{name} must be finite, got {a}')
    return a


def _read_only(a: FloatArray) -> FloatArray:
    a.flags.writeable = False
    return a


def _check_r(r: FloatArray, what: str = 'r') -> None:
    if r.shape != (2,):
        raise MeasurementError(f'{what} must have shape (2,), got {r.shape}')


def rotation_rpy(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll) (fixed axes x, y, z; the URDF/ROS convention).

    Example: ``rotation_rpy(math.pi, 0, 0)`` = diag(1, -1, -1) (a frame whose z axis points down).
    """
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


class AffineCamera:
    """Camera whose optical axis is perpendicular to the marker plane: an affine map (DESIGN.md section 3).

    x = beta R(phi) (r - r_o) + x_o,        R(phi) = [[cos phi, -sin phi], [sin phi, cos phi]]

    J_I = beta R(phi) (constant, eq. (3)),  J_I_dot = 0,  r = R(-phi) (x - x_o) / beta + r_o.

    Parameters: ``beta`` scale (V/m, > 0), ``phi`` rotation of the image axes (rad), ``r_o`` the plane point
    (m) that projects to ``x_o`` (V).

    Example: ``AffineCamera(1.0, 0.0, (0.4, 0.2), (0, 0)).project(np.array([0.5, 0.2]))`` = [0.1, 0.0].
    """

    dim_in: int = 2

    def __init__(self, beta: float, phi: float, r_o: npt.ArrayLike, x_o: npt.ArrayLike) -> None:
        if not (math.isfinite(beta) and beta > 0.0):
            raise ValueError(f'beta must be finite and > 0 (V/m), got {beta}')
        if not math.isfinite(phi):
            raise ValueError(f'phi must be finite (rad), got {phi}')
        self.beta = float(beta)  # V/m
        self.phi = float(phi)  # rad
        self.r_o = _read_only(_as_vector('r_o', r_o, 2))  # m
        self.x_o = _read_only(_as_vector('x_o', x_o, 2))  # V
        c, s = math.cos(self.phi), math.sin(self.phi)
        # J_I = beta R(phi), V/m; x = J_I r + b with b = x_o - J_I r_o.
        self._j = (self.beta * c, -self.beta * s, self.beta * s, self.beta * c)
        j00, j01, j10, j11 = self._j
        self._b = (float(self.x_o[0]) - j00 * float(self.r_o[0]) - j01 * float(self.r_o[1]),
                   float(self.x_o[1]) - j10 * float(self.r_o[0]) - j11 * float(self.r_o[1]))
        # J_I^-1 = R(-phi) / beta, m/V.
        self._jinv = (c / self.beta, s / self.beta, -s / self.beta, c / self.beta)
        self.J_I = _read_only(np.array([[j00, j01], [j10, j11]]))
        self._zero = _read_only(np.zeros((2, 2)))

    def __repr__(self) -> str:
        return (f'AffineCamera(beta={self.beta!r}, phi={self.phi!r}, r_o={self.r_o.tolist()!r}, '
                f'x_o={self.x_o.tolist()!r})')

    def project(self, r: FloatArray) -> FloatArray:
        """Image point x = beta R(phi) (r - r_o) + x_o (V), shape (2,)."""
        _check_r(r)
        r0, r1 = r.tolist()
        j00, j01, j10, j11 = self._j
        return np.array((j00 * r0 + j01 * r1 + self._b[0], j10 * r0 + j11 * r1 + self._b[1]))

    def project_floats(self, r0: float, r1: float) -> tuple[float, float]:
        """:meth:`project` on floats (the same operations)."""
        j00, j01, j10, j11 = self._j
        return j00 * r0 + j01 * r1 + self._b[0], j10 * r0 + j11 * r1 + self._b[1]

    def project_rows(self, R: FloatArray) -> FloatArray:
        """:meth:`project` of every row of ``R`` (K, 2), shape (K, 2): the same operations, elementwise."""
        j00, j01, j10, j11 = self._j
        r0, r1 = R[:, 0], R[:, 1]
        return np.column_stack((j00 * r0 + j01 * r1 + self._b[0], j10 * r0 + j11 * r1 + self._b[1]))

    def jacobian(self, r: FloatArray) -> FloatArray:
        """J_I = beta R(phi) (V/m), eq. (3); constant, returned as a shared read-only array."""
        _check_r(r)
        return self.J_I

    def jacobian_dot(self, r: FloatArray, r_dot: FloatArray) -> FloatArray:
        """J_I_dot = 0 (shared read-only zero matrix)."""
        _check_r(r)
        _check_r(r_dot, 'r_dot')
        return self._zero

    def inverse(self, x: FloatArray) -> FloatArray:
        """Plane point r = R(-phi) (x - x_o) / beta + r_o (m): exact."""
        _check_r(x, 'x')
        d0 = float(x[0]) - float(self.x_o[0])
        d1 = float(x[1]) - float(self.x_o[1])
        i00, i01, i10, i11 = self._jinv
        return np.array((i00 * d0 + i01 * d1 + float(self.r_o[0]), i10 * d0 + i11 * d1 + float(self.r_o[1])))

    def in_front(self, r: FloatArray) -> bool:
        """Always True: the affine model has no depth (the camera is infinitely far above the plane)."""
        return True


class PinholeCamera:
    """A general (possibly tilted) pinhole camera viewing the marker plane z = z_m.

    The marker is at p = (r_x, r_y, z_m) (m, world frame). With the camera's world-from-camera rotation
    R_wc = Rz(yaw) Ry(pitch) Rx(roll) and its position t_w (m),

        p_c = R_cw (p - t_w),   R_cw = R_wc^T                     (camera frame, z_c along the optical axis)
        x   = f (.) (p_c[0] / p_c[2], p_c[1] / p_c[2]) + c        (V; (.) elementwise, f = (f_h, f_v))

    with depth d(r) = p_c[2] > 0 in front of the camera. Because p is affine in r, p_c = A r + b with
    A = R_cw[:, :2] (3 x 2) and b = R_cw ((0, 0, z_m) - t_w): the plane-to-image map is the homography
    H = [A | b] (Hartley-Zisserman 8.1), so :meth:`inverse` is exact.

    Image Jacobian (eq. (3)), with u = p_c[0]/d, v = p_c[1]/d and a_i the rows of A:

        J_I(r) = (1/d) [ f_h (a_0 - u a_2) ;  f_v (a_1 - v a_2) ]                          (V/m)

    and its time derivative along r_dot (d_dot = a_2 r_dot, u_dot = (a_0 - u a_2) r_dot / d, same for v):

        J_I_dot = (1/d) [ f_h (-u_dot a_2 - (a_0 - u a_2) d_dot / d) ;
                          f_v (-v_dot a_2 - (a_1 - v a_2) d_dot / d) ]

    ``focal`` is (f_h, f_v) in V per unit of normalized image coordinate (a scalar f means f_h = f_v = f);
    a negative f_v reverses the vertical image axis. That is needed to model a camera above the plane
    looking down whose image is not mirrored: a proper rotation that turns z_c downwards maps the plane's
    x-y axes to image axes with a reflection (det -1), which no scalar focal can undo.

    Example: ``PinholeCamera(1.0, (0, 0), (0, 0, 1), (math.pi, 0, 0)).project(np.array([0.1, 0.2]))`` =
    [0.1, -0.2] (camera 1 m above the origin looking down; image v axis = -y).
    """

    dim_in: int = 2

    def __init__(self, focal: float | npt.ArrayLike, principal_point: npt.ArrayLike, position: npt.ArrayLike,
                 rpy: npt.ArrayLike, marker_height: float = 0.0) -> None:
        f = np.array(focal, dtype=np.float64)
        if f.shape == ():
            f = np.array([f, f], dtype=np.float64)
        f = _as_vector('focal', f, 2)
        if np.any(f == 0.0):
            raise ValueError(f'focal must be nonzero (V), got {f}')
        self.focal = _read_only(f)  # (f_h, f_v), V
        self.principal_point = _read_only(_as_vector('principal_point', principal_point, 2))  # V
        self.position = _read_only(_as_vector('position', position, 3))  # t_w, m
        self.rpy = _read_only(_as_vector('rpy', rpy, 3))  # rad
        if not math.isfinite(marker_height):
            raise ValueError(f'marker_height must be finite (m), got {marker_height}')
        self.marker_height = float(marker_height)  # z_m, m
        if self.position[2] == self.marker_height:
            # det H = det(R_cw) (z_m - t_z): the camera centre in the plane sees the plane edge-on.
            raise ValueError('the camera centre lies in the marker plane (position z == marker_height)')
        self.R_wc = _read_only(rotation_rpy(*self.rpy.tolist()))
        R_cw = self.R_wc.T
        A = R_cw[:, :2]
        b = R_cw @ (np.array([0.0, 0.0, self.marker_height]) - self.position)
        self.H = _read_only(np.column_stack([A, b]))  # p_c = H [r; 1]
        self._Hinv = np.linalg.inv(self.H)
        self._a: tuple[float, ...] = tuple(A.ravel().tolist())  # a00 a01 a10 a11 a20 a21
        self._b: tuple[float, ...] = tuple(b.tolist())
        self._f: tuple[float, float] = (float(f[0]), float(f[1]))
        self._c: tuple[float, float] = (float(self.principal_point[0]), float(self.principal_point[1]))

    @classmethod
    def looking_down(cls, affine: AffineCamera, *, height: float = 1.0,
                     marker_height: float = 0.0) -> PinholeCamera:
        """The pinhole camera, optical axis straight down, that equals ``affine`` exactly.

        Camera at t_w = (r_o, z_m + height) (m) above the plane point r_o, z_c = -z_w, image x axis at
        angle -phi: R_wc = Rz(-phi) Rx(pi), so rpy = (pi, 0, -phi). Then d = height for every r, and
        x = (f_h u, f_v v) + c = (f/height) R(phi) (r - r_o) + c with f_h = f, f_v = -f; choosing
        f = beta height and c = x_o gives x = beta R(phi) (r - r_o) + x_o.
        """
        if not (math.isfinite(height) and height > 0.0):
            raise ValueError(f'height must be finite and > 0 (m), got {height}')
        f = affine.beta * height
        r_o = affine.r_o.tolist()
        return cls(focal=(f, -f), principal_point=affine.x_o.copy(),
                   position=(r_o[0], r_o[1], marker_height + height), rpy=(math.pi, 0.0, -affine.phi),
                   marker_height=marker_height)

    def __repr__(self) -> str:
        return (f'PinholeCamera(focal={self.focal.tolist()!r}, '
                f'principal_point={self.principal_point.tolist()!r}, position={self.position.tolist()!r}, '
                f'rpy={self.rpy.tolist()!r}, '
                f'marker_height={self.marker_height!r})')

    def depth(self, r: FloatArray) -> float:
        """d(r) = p_c[2] = a_2 r + b_2 (m): distance along the optical axis; > 0 in front of the camera."""
        _check_r(r)
        r0, r1 = r.tolist()
        a = self._a
        return float(a[4] * r0 + a[5] * r1 + self._b[2])

    def in_front(self, r: FloatArray) -> bool:
        """d(r) > 0."""
        return self.depth(r) > 0.0

    def project(self, r: FloatArray) -> FloatArray:
        """Image point x = f (.) (p_c[0], p_c[1]) / p_c[2] + c (V), shape (2,); meaningless if d(r) <= 0."""
        _check_r(r)
        r0, r1 = r.tolist()
        a, b = self._a, self._b
        iz = 1.0 / (a[4] * r0 + a[5] * r1 + b[2])
        return np.array((self._f[0] * (a[0] * r0 + a[1] * r1 + b[0]) * iz + self._c[0],
                         self._f[1] * (a[2] * r0 + a[3] * r1 + b[1]) * iz + self._c[1]))

    def jacobian(self, r: FloatArray) -> FloatArray:
        """J_I(r) = (1/d) [f_h (a_0 - u a_2); f_v (a_1 - v a_2)] (V/m), eq. (3)."""
        _check_r(r)
        r0, r1 = r.tolist()
        a, b = self._a, self._b
        iz = 1.0 / (a[4] * r0 + a[5] * r1 + b[2])
        u = (a[0] * r0 + a[1] * r1 + b[0]) * iz
        v = (a[2] * r0 + a[3] * r1 + b[1]) * iz
        gh = self._f[0] * iz
        gv = self._f[1] * iz
        return np.array(((gh * (a[0] - u * a[4]), gh * (a[1] - u * a[5])),
                         (gv * (a[2] - v * a[4]), gv * (a[3] - v * a[5]))))

    def jacobian_dot(self, r: FloatArray, r_dot: FloatArray) -> FloatArray:
        """J_I_dot(r, r_dot) = d/dt J_I(r(t)) (V/(m s)); see the class docstring for the formula."""
        _check_r(r)
        _check_r(r_dot, 'r_dot')
        r0, r1 = r.tolist()
        rd0, rd1 = r_dot.tolist()
        a, b = self._a, self._b
        iz = 1.0 / (a[4] * r0 + a[5] * r1 + b[2])
        u = (a[0] * r0 + a[1] * r1 + b[0]) * iz
        v = (a[2] * r0 + a[3] * r1 + b[1]) * iz
        # rows of (a_0 - u a_2) and (a_1 - v a_2)
        hu0, hu1 = a[0] - u * a[4], a[1] - u * a[5]
        hv0, hv1 = a[2] - v * a[4], a[3] - v * a[5]
        zd_iz = (a[4] * rd0 + a[5] * rd1) * iz  # d_dot / d, 1/s
        ud = (hu0 * rd0 + hu1 * rd1) * iz  # 1/s
        vd = (hv0 * rd0 + hv1 * rd1) * iz
        gh = self._f[0] * iz
        gv = self._f[1] * iz
        return np.array(((-gh * (ud * a[4] + hu0 * zd_iz), -gh * (ud * a[5] + hu1 * zd_iz)),
                         (-gv * (vd * a[4] + hv0 * zd_iz), -gv * (vd * a[5] + hv1 * zd_iz))))

    def inverse(self, x: FloatArray) -> FloatArray:
        """Intersect the ray through image point x with the plane z = z_m: r (m), exact.

        [r; 1] / d = H^-1 (u, v, 1) with (u, v) = (x - c) / f; raises ValueError if the ray meets the plane
        behind the camera or not at all (then no visible point projects to x).
        """
        _check_r(x, 'x')
        u = (float(x[0]) - self._c[0]) / self._f[0]
        v = (float(x[1]) - self._c[1]) / self._f[1]
        w = self._Hinv @ np.array((u, v, 1.0))
        if not w[2] > 0.0:
            raise ValueError(f'the ray through x = {x.tolist()} does not meet the marker plane in front of '
                             'the camera')
        return np.array((w[0] / w[2], w[1] / w[2]))


class StackedCameras:
    """m >= 1 feature points, one per camera, of the same marker: x = [x_1; ...; x_m] in R^2m (V).

    J_I(r) = [J_I1(r); ...; J_Im(r)] (2m x 2, V/m), J_I_dot likewise. With m = 1 the single camera's
    arrays are returned unchanged (no copy).
    """

    dim_in: int = 2

    def __init__(self, cameras: Sequence[CameraModel]) -> None:
        if len(cameras) < 1:
            raise ValueError('StackedCameras needs at least one camera')
        for i, c in enumerate(cameras):
            if not isinstance(c, CameraModel) or c.dim_in != 2:
                raise ValueError(f'camera {i} is not a planar CameraModel: {c!r}')
        self.cameras: tuple[CameraModel, ...] = tuple(cameras)
        self.m: int = len(self.cameras)
        self._single = self.cameras[0] if self.m == 1 else None

    def __repr__(self) -> str:
        return f'StackedCameras({list(self.cameras)!r})'

    def __len__(self) -> int:
        return self.m

    def project(self, r: FloatArray) -> FloatArray:
        """Image points x = [h_I1(r); ...; h_Im(r)] (V), shape (2m,)."""
        if self._single is not None:
            return self._single.project(r)
        return np.concatenate([c.project(r) for c in self.cameras])

    def project_rows(self, R: FloatArray) -> FloatArray:
        """:meth:`project` of every row of ``R`` (K, 2), shape (K, 2m), the same numbers row by row."""
        if R.ndim != 2 or R.shape[1] != 2:
            raise MeasurementError(f'R must have shape (K, 2), got {R.shape}')
        cols = [c.project_rows(R) if isinstance(c, AffineCamera)
                else np.array([c.project(r) for r in R], dtype=np.float64).reshape(len(R), 2)
                for c in self.cameras]
        return cols[0] if len(cols) == 1 else np.concatenate(cols, axis=1)

    def jacobian(self, r: FloatArray) -> FloatArray:
        """J_I(r) (V/m), shape (2m, 2), eq. (3)."""
        if self._single is not None:
            return self._single.jacobian(r)
        return np.concatenate([c.jacobian(r) for c in self.cameras])

    def jacobian_dot(self, r: FloatArray, r_dot: FloatArray) -> FloatArray:
        """d/dt J_I(r(t)) (V/(m s)), shape (2m, 2)."""
        if self._single is not None:
            return self._single.jacobian_dot(r, r_dot)
        return np.concatenate([c.jacobian_dot(r, r_dot) for c in self.cameras])

    def in_front(self, r: FloatArray) -> BoolArray:
        """Per point: whether r is in front of that camera, shape (m,)."""
        return np.array([c.in_front(r) for c in self.cameras], dtype=np.bool_)

    def inverse(self, x: FloatArray) -> FloatArray:
        """Plane point r (m) from the finite points of x (2m,): mean of their inverses (exact if consistent).

        Raises MeasurementError if no point is finite (NaN marks a point that is not visible).
        """
        if x.shape != (2 * self.m,):
            raise MeasurementError(f'x must have shape ({2 * self.m},), got {x.shape}')
        rs = [c.inverse(x[2 * i:2 * i + 2]) for i, c in enumerate(self.cameras)
              if math.isfinite(float(x[2 * i])) and math.isfinite(float(x[2 * i + 1]))]
        if not rs:
            raise MeasurementError('no feature point of x is finite')
        return rs[0] if len(rs) == 1 else np.mean(rs, axis=0)


# ---------------------------------------------------------------------------------------------------------
# Parameters: one definition for the camera node (true calibration) and the controller (its estimate).

PHI_DEFAULT = math.radians(20.0)  # rad, DESIGN.md section 3

#: Per-point parameters: name -> (type, values per point, default for m = 1, units, description).
#: The pinhole defaults are :meth:`PinholeCamera.looking_down` of the affine defaults at height 1 m, so
#: switching ``model`` to 'pinhole' keeps the same camera.
_CAMERA_FIELDS: dict[str, tuple[str, int, list[Any], str, str]] = {
    'model': ('string_array', 1, ['affine'], '',
              "camera model of each feature point: 'affine' or 'pinhole'; its length is m"),
    'beta': ('double_array', 1, [1.0], 'V/m', 'affine: scale of x = beta R(phi) (r - r_o) + x_o'),
    'phi': ('double_array', 1, [PHI_DEFAULT], 'rad', 'affine: rotation of the image axes'),
    'r_o': ('double_array', 2, [0.42, 0.18], 'm', 'affine: plane point (x, y) that projects to x_o'),
    'x_o': ('double_array', 2, [-0.57, 0.69], 'V', 'affine: image point (h, v) of r_o'),
    'focal': ('double_array', 2, [1.0, -1.0], 'V',
              'pinhole: (f_h, f_v) per point, V per unit normalized image coordinate; f_v < 0 reverses v'),
    'principal_point': ('double_array', 2, [-0.57, 0.69], 'V', 'pinhole: principal point c = (c_h, c_v)'),
    'position': ('double_array', 3, [0.42, 0.18, 1.0], 'm', 'pinhole: camera position t_w (x, y, z), world'),
    'rpy': ('double_array', 3, [math.pi, 0.0, -PHI_DEFAULT], 'rad',
            'pinhole: world-from-camera rotation Rz(yaw) Ry(pitch) Rx(roll) as (roll, pitch, yaw)'),
    'marker_height': ('double_array', 1, [0.0], 'm', 'pinhole: height z_m of the marker plane, world'),
}


def _multiple_of(k: int) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        return None if len(v) % k == 0 else f'must have {k} values per feature point'
    return check


def _nonzero_multiple_of(k: int) -> Callable[[Any], str | None]:
    multiple = _multiple_of(k)

    def check(v: Any) -> str | None:
        return multiple(v) or ('elements must be nonzero' if any(x == 0.0 for x in v) else None)
    return check


def camera_param_specs(prefix: str = '', *, defaults: Mapping[str, Any] | None = None,
                       read_only: bool = True) -> list[ParamSpec]:
    """The ParamSpecs of the camera parameters, named ``prefix + field`` (e.g. 'camera.beta').

    Per feature point i (m = len(model)): ``model[i]`` in {'affine', 'pinhole'}; affine: ``beta[i]`` (V/m),
    ``phi[i]`` (rad), ``r_o[2i:2i+2]`` (m), ``x_o[2i:2i+2]`` (V); pinhole: ``focal[2i:2i+2]`` (V),
    ``principal_point[2i:2i+2]`` (V), ``position[3i:3i+3]`` (m), ``rpy[3i:3i+3]`` (rad),
    ``marker_height[i]`` (m). Every array has its entries for all m points; the entries of the other model
    are ignored. ``defaults`` overrides defaults by field name (without prefix); the built-in defaults are
    the world of DESIGN.md section 3 (one affine camera).
    """
    over = dict(defaults or {})
    unknown = set(over) - set(_CAMERA_FIELDS)
    if unknown:
        raise ValueError(f'unknown camera parameter(s) {sorted(unknown)}')
    specs: list[ParamSpec] = []
    for field, (typ, k, default, units, descr) in _CAMERA_FIELDS.items():
        kw: dict[str, Any] = {}
        if field == 'model':
            kw['choices'] = ('affine', 'pinhole')
        elif field == 'beta':
            kw.update(min=0.0, min_exclusive=True)
        if field == 'focal':
            kw['check'] = _nonzero_multiple_of(k)
        elif k > 1:
            kw['check'] = _multiple_of(k)
        specs.append(ParamSpec(prefix + field, typ, list(over.get(field, default)), descr, units=units,
                               read_only=read_only, **kw))
    return specs


def camera_from_params(p: Mapping[str, Any], prefix: str = '') -> StackedCameras:
    """Build the cameras from flat parameters named ``prefix + field`` (see :func:`camera_param_specs`).

    Every value is (re)validated by its ParamSpec, then the lengths are checked against m = len(model);
    a violation raises ConfigError naming the parameter.
    """
    specs = {s.name: s for s in camera_param_specs(prefix)}
    vals: dict[str, list[Any]] = {}
    for field in _CAMERA_FIELDS:
        name = prefix + field
        if name not in p:
            raise ConfigError(name, None, 'is missing')
        vals[field] = specs[name].validate(p[name])
    models = vals['model']
    m = len(models)
    for field, (_typ, k, _d, _u, _s) in _CAMERA_FIELDS.items():
        if len(vals[field]) != k * m:
            raise ConfigError(prefix + field, p[prefix + field],
                              f'must have {k * m} elements ({k} per feature point, m = {m} from '
                              f'{prefix}model), has {len(vals[field])}')
    cams: list[CameraModel] = []
    for i, model in enumerate(models):
        if model == 'affine':
            cams.append(AffineCamera(vals['beta'][i], vals['phi'][i], vals['r_o'][2 * i:2 * i + 2],
                                     vals['x_o'][2 * i:2 * i + 2]))
        else:
            z_cam, z_m = vals['position'][3 * i + 2], vals['marker_height'][i]
            if z_cam == z_m:
                raise ConfigError(prefix + 'position', p[prefix + 'position'],
                                  f'camera {i} lies in the marker plane (z = {prefix}marker_height)')
            cams.append(PinholeCamera(vals['focal'][2 * i:2 * i + 2],
                                      vals['principal_point'][2 * i:2 * i + 2],
                                      vals['position'][3 * i:3 * i + 3], vals['rpy'][3 * i:3 * i + 3], z_m))
    return StackedCameras(cams)
