"""Parameters of the ``controller`` node: one spec table, one frozen validated configuration.

The same :data:`CONTROLLER_PARAMS` table declares the ROS parameters (with descriptors), validates YAML
files for the offline loop, and validates run-time ``ros2 param set`` requests. :func:`build_config` adds the
cross-parameter rules (boundaries contain x_d, the Cartesian region lies inside the image region for every x_d
of the trajectory: the paper's "slightly overlapped" condition) and raises ConfigError naming the parameter.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.core.camera_model import StackedCameras, camera_from_params, camera_param_specs
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.core.params import ParamSpec, ParamTable
from dual_space_controller.core.regions import image_geometry
from dual_space_controller.core.trajectory import (
    ConstantPoint,
    EllipseTrajectory,
    LineTrajectory,
    Trajectory,
    sample,
)

Array = NDArray[np.float64]

CONTROLLER_TYPES = ('dual_space', 'image_only', 'cartesian_only')
TRAJECTORY_TYPES = ('line', 'ellipse', 'constant')


def _even(v: Any) -> str | None:
    return None if int(v) % 2 == 0 else 'must be an even integer (the proof needs N - 1 odd)'


#: Gains may change at run time; everything else is structural (read-only on a running node).
RUNTIME_TUNABLE = frozenset({
    'gains.k_p', 'gains.alpha_x', 'gains.alpha_r', 'gains.K_v', 'adaptation.L_d', 'image_region.a_h',
    'image_region.a_l', 'adaptation.enabled', 'torque_limit', 'cartesian_tracking.lambda',
    'cartesian_tracking.stiffness', 'adaptation.keep_inertia_positive', 'singularity.sigma_threshold',
    'singularity.damping_max', 'image_timeout', 'latency_compensation',
})

_SPECS: list[ParamSpec] = [
    ParamSpec('urdf_file', 'string', 'scara.urdf',
              "the controller's kinematic model of the arm (URDF); relative paths are in the package config/",
              read_only=True),
    ParamSpec('joint_names', 'string_array', ['joint1', 'joint2'], 'joint order of q, tau and K_v',
              read_only=True),
    ParamSpec('end_effector_frame', 'string', 'tool', 'URDF frame whose x-y position is r = h(q)',
              read_only=True),
    ParamSpec('control_period', 'double', 0.001, 'control period (zero-order hold of the torque)', 's',
              min=0.0, min_exclusive=True, max=0.1, read_only=True),
    ParamSpec('controller_type', 'string', 'dual_space',
              'dual_space (the paper); baselines: image_only (no Cartesian region: vision-only tracking) or '
              'cartesian_only (Slotine-Li tracking in Cartesian space of x_d mapped to the plane through '
              "the controller's camera calibration)", choices=CONTROLLER_TYPES, read_only=True),
    ParamSpec('kinematic_scale', 'double', 1.0,
              "scale of every link length of the controller's kinematic model (1: the URDF; a calibration error "
              'study sets e.g. 1.05)', '1', min=0.5, max=2.0, read_only=True),
    ParamSpec('cartesian_tracking.lambda', 'double', 10.0,
              'cartesian_only baseline: q_dot_r = J_m^+ (r_d_dot - lambda (r - r_d))', '1/s', min=0.0,
              min_exclusive=True),
    ParamSpec('cartesian_tracking.stiffness', 'double', 500.0,
              'cartesian_only baseline: tau = -stiffness J_m^T (r - r_d) - K_v s + Y_d theta_hat', 'N/m',
              min=0.0),
    # image region (8)-(17)
    ParamSpec('image_region.x_hL', 'double_array', [-0.635], 'left boundary x_hL per feature point (9)', 'V',
              read_only=True),
    ParamSpec('image_region.x_hR', 'double_array', [-0.505], 'right boundary x_hR per feature point (9)', 'V',
              read_only=True),
    ParamSpec('image_region.x_vB', 'double_array', [0.625], 'bottom boundary x_vB per feature point (10)',
              'V', read_only=True),
    ParamSpec('image_region.x_vT', 'double_array', [0.755], 'top boundary x_vT per feature point (10)', 'V',
              read_only=True),
    ParamSpec('image_region.N_h', 'integer', 20, 'order of the high-order region function f_h (even)',
              min=2, max=200, check=_even, read_only=True),
    ParamSpec('image_region.N_l', 'integer', 2, 'order of the low-order region function f_l (even)',
              min=2, max=200, check=_even, read_only=True),
    ParamSpec('image_region.a_h', 'double', 0.002, 'weight a_h of the high-order potential (13)', '1',
              min=0.0, min_exclusive=True),
    ParamSpec('image_region.a_l', 'double', 0.1, 'weight a_l of the low-order potential (13)', '1',
              min=0.0, min_exclusive=True),
    # Cartesian region (18)-(21)
    ParamSpec('cartesian_region.center', 'double_array', [0.42, 0.18], 'reference point r_c (18)', 'm',
              length=2, read_only=True),
    ParamSpec('cartesian_region.half_width', 'double_array', [0.045, 0.045], '|r_b - r_c| per coordinate (18)',
              'm', length=2, min=0.0, min_exclusive=True, read_only=True),
    # gains (23)-(25)
    ParamSpec('gains.k_p', 'double', 50.0, 'potential stiffness k_p (13), (19), (24)', '1',
              min=0.0, min_exclusive=True),
    ParamSpec('gains.alpha_x', 'double', 0.2, 'image weight alpha_x (23)-(24)', '1', min=0.0,
              min_exclusive=True),
    ParamSpec('gains.alpha_r', 'double', 1e-4, 'Cartesian weight alpha_r (23)-(24)', '1', min=0.0,
              min_exclusive=True),
    ParamSpec('gains.K_v', 'double_array', [8.0, 3.0], 'diagonal of K_v (24), one per joint', 'N m s/rad',
              min=0.0, min_exclusive=True),
    ParamSpec('torque_limit', 'double_array', [], 'symmetric torque limit per joint; empty: none', 'N m',
              length=0, min=0.0, min_exclusive=True),
    # adaptation (25)
    ParamSpec('adaptation.parameterization', 'string', 'planar_2link',
              'dynamic parameters θ_d: planar_2link (3 textbook base parameters), base (a minimal set found '
              'numerically, any arm) or full (10 per link)', choices=('planar_2link', 'base', 'full'),
              read_only=True),
    ParamSpec('adaptation.theta_hat0', 'double_array', [0.25, 0.09, 0.06],
              'initial estimate of θ_d (planar_2link: θ1 = I1+I2+m2 l1^2, θ2 = I2, θ3 = m2 l1 lc2); empty: the '
              "controller URDF's inertial parameters in the chosen set, times adaptation.initial_scale",
              'kg m^2', length=0, read_only=True),
    ParamSpec('adaptation.initial_scale', 'double', 1.0,
              'factor on the URDF-derived initial estimate when adaptation.theta_hat0 is empty', '1',
              min=0.0, read_only=True),
    ParamSpec('adaptation.L_d', 'double_array', [0.5, 0.5, 0.5],
              'diagonal of the adaptation gain L_d (25); one value applies to every parameter', '1', min=0.0,
              min_exclusive=True),
    ParamSpec('adaptation.enabled', 'bool', True, 'integrate (25); false holds theta_hat'),
    ParamSpec('adaptation.theta_min', 'double_array', [],
              'lower bounds of theta_hat (projection onto a box, a valid projection for diagonal L_d); empty: none',
              length=0, read_only=True),
    ParamSpec('adaptation.theta_max', 'double_array', [], 'upper bounds of theta_hat; empty: none', length=0,
              read_only=True),
    ParamSpec('adaptation.keep_inertia_positive', 'bool', True,
              'planar_2link: hold theta_hat where an update would make M(theta_hat, q) indefinite for some q'),
    # faults and measurement handling
    ParamSpec('singularity.sigma_threshold', 'double', 0.02,
              'smallest singular value of J_m below which J_m^+ is damped (0: never)', 'm', min=0.0),
    ParamSpec('singularity.damping_max', 'double', 0.02,
              'damping at a singular configuration: |J_m^+| <= 1 / (2 damping_max)', 'm', min=0.0,
              min_exclusive=True),
    ParamSpec('image_timeout', 'double', 0.1,
              'an image measurement older than this (by its stamp) counts as not visible (0: no check)', 's',
              min=0.0),
    ParamSpec('latency_compensation', 'bool', False,
              'move a stamped measurement to the present: x += J_I (h(q_now) - h(q_capture)) with an encoder '
              'history'),
    ParamSpec('encoder_history', 'double', 0.25, 'length of the encoder history for latency compensation', 's',
              min=0.0, max=5.0, read_only=True),
    # desired trajectory (22) and Section IV
    ParamSpec('trajectory.type', 'string', 'line', 'desired image trajectory', choices=TRAJECTORY_TYPES,
              read_only=True),
    ParamSpec('trajectory.k', 'double', 1.0, 'ramp constant k of (1 - exp(-k (t - t_r)))', '1/s',
              min=0.0, min_exclusive=True, read_only=True),
    ParamSpec('trajectory.origin', 'double_array', [-0.55, 0.71],
              'line start / constant set-point, per point (x_h, x_v)', 'V', read_only=True),
    ParamSpec('trajectory.velocity', 'double_array', [-0.002, -0.002], 'line velocity per point', 'V/s',
              read_only=True),
    ParamSpec('trajectory.center', 'double_array', [-0.57, 0.69], 'ellipse centre per point', 'V',
              read_only=True),
    ParamSpec('trajectory.amplitude', 'double_array', [0.026, 0.028], 'ellipse semi-axes per point', 'V',
              min=0.0, read_only=True),
    ParamSpec('trajectory.omega', 'double', 12.0, 'ellipse angular rate', 'rad/s', min=0.0, read_only=True),
    ParamSpec('trajectory.phase', 'double', math.pi, 'ellipse phase', 'rad', read_only=True),
    ParamSpec('trajectory.horizon', 'double', 20.0,
              'clock time over which x_d must stay inside the regions (checked at start-up)', 's',
              min=0.0, min_exclusive=True, read_only=True),
]

CONTROLLER_PARAMS = ParamTable('controller', _SPECS + camera_param_specs('camera.'))


@dataclass(frozen=True)
class ControllerConfig:
    """The validated configuration of one controller (immutable; a gain change builds a new one)."""

    values: Mapping[str, Any]
    m: int
    n: int
    camera: StackedCameras
    trajectory: Trajectory
    lower: Array
    upper: Array
    N_h: int
    N_l: int
    a_h: float
    a_l: float
    r_c: Array
    r_w: Array
    k_p: float
    alpha_x: float
    alpha_r: float
    K_v: Array
    L_d: Array
    theta_hat0: Array
    adapt: bool
    torque_limit: Array | None
    dt: float
    use_cartesian: bool
    controller_type: str
    lam: float
    k_c: float
    theta_min: Array | None
    theta_max: Array | None
    keep_pd: bool
    sigma0: float
    lambda_max: float
    image_timeout: float
    latency_comp: bool
    history: float

    def with_updates(self, updates: Mapping[str, Any]) -> ControllerConfig:
        """A new validated configuration with ``updates`` applied (all rules checked again)."""
        return build_config(dict(self.values) | dict(updates), validated=False)


def _arr(values: Mapping[str, Any], name: str) -> Array:
    return np.asarray(values[name], dtype=np.float64)


def make_trajectory(values: Mapping[str, Any], m: int) -> Trajectory:
    """The trajectory object of the ``trajectory.*`` parameters (lengths checked against m)."""
    kind = values['trajectory.type']
    names = {'line': ('trajectory.origin', 'trajectory.velocity'), 'constant': ('trajectory.origin',),
             'ellipse': ('trajectory.center', 'trajectory.amplitude')}[kind]
    for name in names:
        if len(values[name]) != 2 * m:
            raise ConfigError(name, values[name], f'must have 2m = {2 * m} elements (x_h, x_v per point)')
    if kind == 'line':
        return LineTrajectory(_arr(values, 'trajectory.origin'), _arr(values, 'trajectory.velocity'),
                              float(values['trajectory.k']))
    if kind == 'constant':
        return ConstantPoint(_arr(values, 'trajectory.origin'))
    return EllipseTrajectory(_arr(values, 'trajectory.center'), _arr(values, 'trajectory.amplitude'),
                             float(values['trajectory.omega']), float(values['trajectory.phase']),
                             float(values['trajectory.k']))


def build_config(values: Mapping[str, Any], *, validated: bool = False, n_params: int | None = None
                 ) -> ControllerConfig:
    """Validate ``values`` (overrides of the defaults unless ``validated``) into a ControllerConfig.

    ``n_params`` is the size of θ_d when known (the regressor's parameterization decides it); the controller
    checks it. Raises ConfigError naming the first parameter that breaks a rule.
    """
    v = dict(values) if validated else CONTROLLER_PARAMS.validate(values)
    camera = camera_from_params(v, 'camera.')
    m = camera.m
    n = len(v['joint_names'])
    bounds = {k: _arr(v, f'image_region.{k}') for k in ('x_hL', 'x_hR', 'x_vB', 'x_vT')}
    for k, b in bounds.items():
        if b.shape[0] != m:
            raise ConfigError(f'image_region.{k}', v[f'image_region.{k}'],
                              f'must have one value per feature point (m = {m})')
    for lo, hi in (('x_hL', 'x_hR'), ('x_vB', 'x_vT')):
        if np.any(bounds[lo] >= bounds[hi]):
            raise ConfigError(f'image_region.{lo}', v[f'image_region.{lo}'],
                              f'must be below image_region.{hi} = {v[f"image_region.{hi}"]}')
    lower = np.ravel(np.column_stack([bounds['x_hL'], bounds['x_vB']]))
    upper = np.ravel(np.column_stack([bounds['x_hR'], bounds['x_vT']]))
    for name in ('gains.K_v',):
        if len(v[name]) != n:
            raise ConfigError(name, v[name], f'must have one value per joint (n = {n})')
    if v['torque_limit'] and len(v['torque_limit']) != n:
        raise ConfigError('torque_limit', v['torque_limit'], f'must be empty or have n = {n} values')
    n_theta = len(v['adaptation.theta_hat0']) or n_params
    if len(v['adaptation.L_d']) != 1 and n_theta is not None and len(v['adaptation.L_d']) != n_theta:
        raise ConfigError('adaptation.L_d', v['adaptation.L_d'],
                          f'must have one value or as many as adaptation.theta_hat0 ({n_theta})')
    if n_params is not None and v['adaptation.theta_hat0'] and len(v['adaptation.theta_hat0']) != n_params:
        raise ConfigError('adaptation.theta_hat0', v['adaptation.theta_hat0'],
                          f"must have {n_params} values for parameterization {v['adaptation.parameterization']}")
    if v['image_region.N_l'] > v['image_region.N_h']:
        raise ConfigError('image_region.N_l', v['image_region.N_l'], 'must not exceed image_region.N_h')
    traj = make_trajectory(v, m)
    cfg = ControllerConfig(
        values=v, m=m, n=n, camera=camera, trajectory=traj, lower=lower, upper=upper,
        N_h=int(v['image_region.N_h']), N_l=int(v['image_region.N_l']),
        a_h=float(v['image_region.a_h']), a_l=float(v['image_region.a_l']),
        r_c=_arr(v, 'cartesian_region.center'), r_w=_arr(v, 'cartesian_region.half_width'),
        k_p=float(v['gains.k_p']), alpha_x=float(v['gains.alpha_x']), alpha_r=float(v['gains.alpha_r']),
        K_v=_arr(v, 'gains.K_v'), L_d=_arr(v, 'adaptation.L_d'), theta_hat0=_arr(v, 'adaptation.theta_hat0'),
        adapt=bool(v['adaptation.enabled']),
        torque_limit=_arr(v, 'torque_limit') if v['torque_limit'] else None,
        dt=float(v['control_period']), use_cartesian=v['controller_type'] == 'dual_space',
        controller_type=v['controller_type'], lam=float(v['cartesian_tracking.lambda']),
        k_c=float(v['cartesian_tracking.stiffness']),
        theta_min=_arr(v, 'adaptation.theta_min') if v['adaptation.theta_min'] else None,
        theta_max=_arr(v, 'adaptation.theta_max') if v['adaptation.theta_max'] else None,
        keep_pd=bool(v['adaptation.keep_inertia_positive']),
        sigma0=float(v['singularity.sigma_threshold']), lambda_max=float(v['singularity.damping_max']),
        image_timeout=float(v['image_timeout']), latency_comp=bool(v['latency_compensation']),
        history=float(v['encoder_history']),
    )
    check_proof_conditions(cfg)
    return cfg


def check_proof_conditions(cfg: ControllerConfig) -> None:
    """Start-up checks of the conditions the stability argument needs.

    1. Every x_d of the trajectory over ``trajectory.horizon`` lies strictly inside the four boundaries.
    2. The Cartesian region (its boundary, mapped into the image by the controller's camera model) lies inside
       the high-order image region f_h <= 0 for every such x_d ("slightly overlapped": once the arm is in the
       Cartesian region, the image region errors cannot vanish away from x_d).
    3. J_I is square and non-singular there (J_I J_I^+ = I) when m = 1.
    """
    v = cfg.values
    xs = sample(cfg.trajectory, float(v['trajectory.horizon']))
    traj_name = {'line': 'trajectory.origin', 'constant': 'trajectory.origin',
                 'ellipse': 'trajectory.center'}[v['trajectory.type']]
    names = ('image_region.x_hL', 'image_region.x_vB', 'image_region.x_hR', 'image_region.x_vT')
    for j in range(2):
        lo = xs[:, j::2] <= cfg.lower[j::2]
        hi = xs[:, j::2] >= cfg.upper[j::2]
        if lo.any():
            raise ConfigError(names[j], v[names[j]], f'does not contain the desired trajectory x_d '
                              f'({traj_name}: x_d reaches {xs[:, j::2].min():.4f} V within the horizon)')
        if hi.any():
            raise ConfigError(names[2 + j], v[names[2 + j]], f'does not contain the desired trajectory x_d '
                              f'({traj_name}: x_d reaches {xs[:, j::2].max():.4f} V within the horizon)')
    if not cfg.use_cartesian:
        return
    # Boundary of the Cartesian rectangle, 40 points a side.
    s = np.linspace(-1.0, 1.0, 41)
    ones = np.ones_like(s)
    unit = np.concatenate([np.column_stack([s, -ones]), np.column_stack([ones, s]),
                           np.column_stack([-s, ones]), np.column_stack([-ones, -s])])
    rs = cfg.r_c + unit * cfg.r_w
    img = np.array([cfg.camera.project(r) for r in rs])          # (B, 2m)
    worst = -np.inf
    for x_d in xs[:: max(1, len(xs) // 400)]:
        geo = image_geometry(img, np.broadcast_to(x_d, img.shape), cfg.lower, cfg.upper)
        u = geo.u.reshape(len(rs), cfg.m, 2)
        f = (u[..., 0] ** cfg.N_h + u[..., 1] ** cfg.N_h - 1.0).max()
        worst = max(worst, float(f))
    if worst >= 0.0:
        raise ConfigError('cartesian_region.half_width', v['cartesian_region.half_width'],
                          'the Cartesian region (centre cartesian_region.center) must lie inside the image region '
                          f'f_h <= 0 for every x_d of the trajectory (worst f_h on its boundary = {worst:.3g})')
    if cfg.m == 1:
        J_I = cfg.camera.jacobian(cfg.r_c)
        if abs(float(np.linalg.det(J_I))) < 1e-9:
            name = 'camera.beta' if v['camera.model'][0] == 'affine' else 'camera.rpy'
            raise ConfigError(name, v.get(name), 'the image Jacobian J_I is singular at the Cartesian region')
