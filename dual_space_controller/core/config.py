"""Parameters of the ``controller`` node: one spec table, one frozen, typed, nested configuration view.

The same :data:`CONTROLLER_PARAMS` table declares the ROS parameters (with descriptors: units, ranges and the
reasons for them), validates YAML files for the offline loop, and validates run-time ``ros2 param set``
requests. :func:`build_config` turns validated values into a :class:`ControllerConfig` whose groups are named
like the parameters (``cfg.gains.k_p``, ``cfg.adaptation.L_d``, ``cfg.image_region.N_h``); every rule that
involves more than one parameter, or the controller's own URDF, is checked there once (lengths against m, n
and the size of θ, the torque limit against the URDF's effort limits, the θ_hat box and the inertia of
θ_hat0, the paper's proof conditions) and raises ConfigError naming the parameter.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.core.camera_model import StackedCameras, camera_from_params
from dual_space_controller.core.config_specs import CONTROLLER_PARAMS, RUNTIME_TUNABLE
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.core.kinematics import ArmKinematics, load_urdf_model, scale_link_lengths
from dual_space_controller.core.params import resolve_config_path
from dual_space_controller.core.regions import image_geometry
from dual_space_controller.core.regressor import Regressor
from dual_space_controller.core.trajectory import (
    ConstantPoint,
    EllipseTrajectory,
    LineTrajectory,
    Trajectory,
    sample,
)

Array = NDArray[np.float64]

__all__ = ['CONTROLLER_PARAMS', 'RUNTIME_TUNABLE', 'AdaptationConfig', 'CameraConfig', 'CartesianRegionConfig',
           'CartesianTrackingConfig', 'ControllerConfig', 'GainsConfig', 'ImageRegionConfig', 'SingularityConfig',
           'TrajectoryConfig', 'build_config', 'planar_inertia_positive']


def _ro(values: Any) -> Array:
    """A read-only float array (the configuration is immutable, arrays included)."""
    a = np.array(values, dtype=np.float64)
    a.flags.writeable = False
    return a


# ---------------------------------------------------------------------------------------------------------
# The view: one frozen dataclass per parameter group, fields named like the parameters


@dataclass(frozen=True)
class GainsConfig:
    """``gains.*``: potential stiffness k_p (13), (19), (24); weights α_x, α_r (23)-(24); K_v (24)."""

    k_p: float
    alpha_x: float
    alpha_r: float
    K_v: Array            #: (n,) N m s/rad


@dataclass(frozen=True)
class ImageRegionConfig:
    """``image_region.*``: the four boundaries per point (9)-(10), the orders and weights of (8)-(13)."""

    x_hL: Array           #: (m,) V
    x_hR: Array
    x_vB: Array
    x_vT: Array
    N_h: int
    N_l: int
    a_h: float
    a_l: float
    lower: Array          #: derived: (2m,) [x_hL1, x_vB1, x_hL2, ...] V
    upper: Array          #: derived: (2m,) [x_hR1, x_vT1, ...] V


@dataclass(frozen=True)
class CartesianRegionConfig:
    """``cartesian_region.*`` (18): centre r_c and half-widths |r_b - r_c| (m)."""

    center: Array
    half_width: Array


@dataclass(frozen=True)
class CartesianTrackingConfig:
    """``cartesian_tracking.*``: the cartesian_only baseline (``lambda_`` is ``cartesian_tracking.lambda``)."""

    lambda_: float        #: 1/s
    stiffness: float      #: N/m


@dataclass(frozen=True)
class AdaptationConfig:
    """``adaptation.*``: the parameterization of θ_d, its initial estimate and the update law (25)."""

    parameterization: str
    theta_hat0: Array     #: as given (empty: from the URDF, see ControllerConfig.initial_theta_hat)
    initial_scale: float
    L_d: Array            #: as given: one value or one per parameter
    enabled: bool
    theta_min: Array | None   #: None: no lower bound
    theta_max: Array | None
    keep_inertia_positive: bool


@dataclass(frozen=True)
class SingularityConfig:
    """``singularity.*``: the damped pseudo-inverse near singular J_m (m)."""

    sigma_threshold: float
    damping_max: float


@dataclass(frozen=True)
class TrajectoryConfig:
    """``trajectory.*``: the desired image trajectory of Section IV and the horizon of the start-up checks."""

    type: str
    k: float
    origin: Array
    velocity: Array
    center: Array
    amplitude: Array
    omega: float
    phase: float
    horizon: float


@dataclass(frozen=True)
class CameraConfig:
    """``camera.*``: the controller's own calibration estimate, per feature point (see camera_model)."""

    model: tuple[str, ...]
    beta: Array
    phi: Array
    r_o: Array
    x_o: Array
    focal: Array
    principal_point: Array
    position: Array
    rpy: Array
    marker_height: Array


@dataclass(frozen=True)
class ControllerConfig:
    """The validated configuration of one controller (immutable; a gain change builds a new one).

    Groups and top-level fields are named like the parameters. Derived members (not parameters): ``m``, ``n``,
    ``p``, ``n_theta``, ``cameras`` (the camera model h_I built from ``camera``), ``desired_trajectory``
    (x_d(τ) built from ``trajectory``), ``initial_theta_hat`` (θ_hat0, or the URDF's in the chosen set),
    ``effort_limit`` (the URDF's, N m) and ``warnings`` (accepted but worth saying). ``values`` keeps the
    validated flat parameters (for :meth:`with_updates` and parameter dumps).
    """

    values: Mapping[str, Any]
    urdf_file: str
    joint_names: tuple[str, ...]
    end_effector_frame: str
    control_period: float
    controller_type: str
    kinematic_scale: float
    torque_limit: Array | None     #: None: no limit in the controller
    image_timeout: float
    latency_compensation: bool
    encoder_history: float
    cartesian_tracking: CartesianTrackingConfig
    image_region: ImageRegionConfig
    cartesian_region: CartesianRegionConfig
    gains: GainsConfig
    adaptation: AdaptationConfig
    singularity: SingularityConfig
    trajectory: TrajectoryConfig
    camera: CameraConfig
    m: int
    n: int
    p: int
    n_theta: int
    cameras: StackedCameras
    desired_trajectory: Trajectory
    initial_theta_hat: Array
    effort_limit: Array
    warnings: tuple[str, ...] = ()

    def with_updates(self, updates: Mapping[str, Any]) -> ControllerConfig:
        """A new validated configuration with ``updates`` applied (all rules checked again)."""
        return build_config(dict(self.values) | dict(updates), validated=False)


# ---------------------------------------------------------------------------------------------------------
# What the controller's URDF says (cached: the on-set callback rebuilds the configuration on every change)


@dataclass(frozen=True)
class _ArmFacts:
    effort_limit: tuple[float, ...]
    p: int
    n_theta: int
    theta_urdf: tuple[float, ...]     #: the URDF's inertials in the chosen parameterization


@functools.lru_cache(maxsize=32)
def _arm_facts_cached(path: str, stamp: tuple[int, int], joints: tuple[str, ...], frame: str, scale: float,
                      parameterization: str) -> _ArmFacts:
    model = load_urdf_model(path, joints)
    if scale != 1.0:
        scale_link_lengths(model, scale)
    kin = ArmKinematics(model, frame)
    reg = Regressor(model, parameterization)
    pi = np.concatenate([model.inertias[j].toDynamicParameters() for j in range(1, model.njoints)])
    return _ArmFacts(effort_limit=tuple(float(e) for e in model.effortLimit), p=kin.p, n_theta=reg.size,
                     theta_urdf=tuple(reg.base_from_inertial(pi).tolist()))


def _arm_facts(v: Mapping[str, Any]) -> _ArmFacts:
    path = resolve_config_path(v['urdf_file'])
    try:
        st = path.stat()
    except OSError:
        load_urdf_model(path, v['joint_names'])     # raises the ConfigError naming urdf_file
        raise
    return _arm_facts_cached(str(path), (st.st_mtime_ns, st.st_size), tuple(v['joint_names']),
                             str(v['end_effector_frame']), float(v['kinematic_scale']),
                             str(v['adaptation.parameterization']))


# ---------------------------------------------------------------------------------------------------------
# Building the view; the cross-parameter rules


def planar_inertia_positive(theta: Array | tuple[float, ...] | list[float]) -> bool:
    """Whether the planar 2-link ``M(θ, q)`` is positive definite for every q.

    ``M = [[θ1 + 2θ3 c, θ2 + θ3 c], [θ2 + θ3 c, θ2]]`` with c = cos q2; its determinant is
    ``θ2 (θ1 - θ2) - θ3² c²``, so: ``θ2 > 0`` and ``θ2 (θ1 - θ2) > θ3²``.
    """
    t1, t2, t3 = theta
    return bool(t2 > 0.0 and t2 * (t1 - t2) > t3 * t3)


def make_trajectory(tr: TrajectoryConfig, m: int) -> Trajectory:
    """x_d(τ) of the ``trajectory.*`` parameters (lengths checked against m)."""
    names = {'line': ('origin', 'velocity'), 'constant': ('origin',), 'ellipse': ('center', 'amplitude')}[tr.type]
    for name in names:
        value: Array = getattr(tr, name)
        if value.shape[0] != 2 * m:
            raise ConfigError(f'trajectory.{name}', value.tolist(),
                              f'must have 2m = {2 * m} elements (x_h, x_v per point)')
    if tr.type == 'line':
        return LineTrajectory(tr.origin, tr.velocity, tr.k)
    if tr.type == 'constant':
        return ConstantPoint(tr.origin)
    return EllipseTrajectory(tr.center, tr.amplitude, tr.omega, tr.phase, tr.k)


def _image_region(v: Mapping[str, Any], m: int) -> ImageRegionConfig:
    """``image_region.*`` with the boundaries checked against m and each other."""
    bounds = {k: _ro(v[f'image_region.{k}']) for k in ('x_hL', 'x_hR', 'x_vB', 'x_vT')}
    for k, b in bounds.items():
        if b.shape[0] != m:
            raise ConfigError(f'image_region.{k}', v[f'image_region.{k}'],
                              f'must have one value per feature point (m = {m})')
    for lo, hi in (('x_hL', 'x_hR'), ('x_vB', 'x_vT')):
        if np.any(bounds[lo] >= bounds[hi]):
            raise ConfigError(f'image_region.{lo}', v[f'image_region.{lo}'],
                              f'must be below image_region.{hi} = {v[f"image_region.{hi}"]}')
    if v['image_region.N_l'] > v['image_region.N_h']:
        raise ConfigError('image_region.N_l', v['image_region.N_l'], 'must not exceed image_region.N_h')
    return ImageRegionConfig(**bounds, N_h=int(v['image_region.N_h']), N_l=int(v['image_region.N_l']),
                             a_h=float(v['image_region.a_h']), a_l=float(v['image_region.a_l']),
                             lower=_ro(np.ravel(np.column_stack([bounds['x_hL'], bounds['x_vB']]))),
                             upper=_ro(np.ravel(np.column_stack([bounds['x_hR'], bounds['x_vT']]))))


def _groups(v: Mapping[str, Any], m: int) -> dict[str, Any]:
    """The parameter groups of validated flat values (the only place that reads the flat names)."""
    return dict(
        cartesian_tracking=CartesianTrackingConfig(lambda_=float(v['cartesian_tracking.lambda']),
                                                   stiffness=float(v['cartesian_tracking.stiffness'])),
        image_region=_image_region(v, m),
        cartesian_region=CartesianRegionConfig(center=_ro(v['cartesian_region.center']),
                                               half_width=_ro(v['cartesian_region.half_width'])),
        gains=GainsConfig(k_p=float(v['gains.k_p']), alpha_x=float(v['gains.alpha_x']),
                          alpha_r=float(v['gains.alpha_r']), K_v=_ro(v['gains.K_v'])),
        adaptation=AdaptationConfig(
            parameterization=str(v['adaptation.parameterization']), theta_hat0=_ro(v['adaptation.theta_hat0']),
            initial_scale=float(v['adaptation.initial_scale']), L_d=_ro(v['adaptation.L_d']),
            enabled=bool(v['adaptation.enabled']),
            theta_min=_ro(v['adaptation.theta_min']) if v['adaptation.theta_min'] else None,
            theta_max=_ro(v['adaptation.theta_max']) if v['adaptation.theta_max'] else None,
            keep_inertia_positive=bool(v['adaptation.keep_inertia_positive'])),
        singularity=SingularityConfig(sigma_threshold=float(v['singularity.sigma_threshold']),
                                      damping_max=float(v['singularity.damping_max'])),
        trajectory=TrajectoryConfig(
            type=str(v['trajectory.type']), k=float(v['trajectory.k']), origin=_ro(v['trajectory.origin']),
            velocity=_ro(v['trajectory.velocity']), center=_ro(v['trajectory.center']),
            amplitude=_ro(v['trajectory.amplitude']), omega=float(v['trajectory.omega']),
            phase=float(v['trajectory.phase']), horizon=float(v['trajectory.horizon'])),
        camera=CameraConfig(model=tuple(v['camera.model']),
                            **{k: _ro(v[f'camera.{k}']) for k in ('beta', 'phi', 'r_o', 'x_o', 'focal',
                                                                  'principal_point', 'position', 'rpy',
                                                                  'marker_height')}),
    )


def build_config(values: Mapping[str, Any], *, validated: bool = False) -> ControllerConfig:
    """Validate ``values`` (overrides of the defaults unless ``validated``) into a ControllerConfig.

    Raises ConfigError naming the first parameter that breaks a rule.
    """
    v = dict(values) if validated else CONTROLLER_PARAMS.validate(values)
    cameras = camera_from_params(v, 'camera.')
    m, n = cameras.m, len(v['joint_names'])
    g = _groups(v, m)
    if g['gains'].K_v.shape[0] != n:
        raise ConfigError('gains.K_v', v['gains.K_v'], f'must have one value per joint (n = {n})')
    torque_limit = _ro(v['torque_limit']) if v['torque_limit'] else None
    if torque_limit is not None and torque_limit.shape[0] != n:
        raise ConfigError('torque_limit', v['torque_limit'], f'must be empty or have n = {n} values')

    arm = _arm_facts(v)
    if arm.p > n:
        raise ConfigError('joint_names', v['joint_names'], f'need n >= p = {arm.p} joints')
    effort = _ro(arm.effort_limit)
    if torque_limit is not None:
        over = [i for i in range(n) if 0.0 < effort[i] < math.inf and torque_limit[i] > effort[i]]
        if over:
            raise ConfigError('torque_limit', v['torque_limit'],
                              f"must not exceed the effort limits of the controller's URDF "
                              f"(urdf_file {v['urdf_file']!r}: {effort.tolist()} N m)")
    adaptation: AdaptationConfig = g['adaptation']
    theta0, warnings = _check_estimates(v, adaptation, arm)
    traj = make_trajectory(g['trajectory'], m)
    cfg = ControllerConfig(
        values=v, urdf_file=str(v['urdf_file']), joint_names=tuple(v['joint_names']),
        end_effector_frame=str(v['end_effector_frame']), control_period=float(v['control_period']),
        controller_type=str(v['controller_type']), kinematic_scale=float(v['kinematic_scale']),
        torque_limit=torque_limit, image_timeout=float(v['image_timeout']),
        latency_compensation=bool(v['latency_compensation']), encoder_history=float(v['encoder_history']),
        **g, m=m, n=n, p=arm.p, n_theta=arm.n_theta, cameras=cameras, desired_trajectory=traj,
        initial_theta_hat=theta0, effort_limit=effort, warnings=warnings)
    check_proof_conditions(cfg)
    return cfg


def _check_estimates(v: Mapping[str, Any], ad: AdaptationConfig, arm: _ArmFacts) -> tuple[Array, tuple[str, ...]]:
    """θ_hat0 (given or from the URDF), L_d and the box against the size of θ; the inertia of θ_hat0."""
    k = arm.n_theta
    if ad.theta_hat0.shape[0] == 0:
        theta0 = _ro(np.asarray(arm.theta_urdf) * ad.initial_scale)
    elif ad.theta_hat0.shape[0] != k:
        raise ConfigError('adaptation.theta_hat0', v['adaptation.theta_hat0'],
                          f'must have {k} values for parameterization {ad.parameterization}')
    else:
        theta0 = ad.theta_hat0
    if ad.L_d.shape[0] not in (1, k):
        raise ConfigError('adaptation.L_d', v['adaptation.L_d'],
                          f'must have one value or {k} (the size of theta_hat, parameterization '
                          f'{ad.parameterization})')
    for name, box in (('adaptation.theta_min', ad.theta_min), ('adaptation.theta_max', ad.theta_max)):
        if box is not None and box.shape[0] != k:
            raise ConfigError(name, v[name], f'must be empty or have {k} values')
    if ad.theta_min is not None and ad.theta_max is not None and np.any(ad.theta_min > ad.theta_max):
        raise ConfigError('adaptation.theta_min', v['adaptation.theta_min'], 'must not exceed adaptation.theta_max')
    if (ad.theta_min is not None and np.any(theta0 < ad.theta_min)) or \
            (ad.theta_max is not None and np.any(theta0 > ad.theta_max)):
        raise ConfigError('adaptation.theta_hat0', theta0.tolist(),
                          'must lie inside [adaptation.theta_min, adaptation.theta_max]')
    warnings: tuple[str, ...] = ()
    if ad.parameterization == 'planar_2link' and not planar_inertia_positive(theta0):
        rule = 'gives an indefinite inertia M(theta_hat) for some q (needs θ2 > 0 and θ2 (θ1 - θ2) > θ3²)'
        if ad.keep_inertia_positive:
            raise ConfigError('adaptation.theta_hat0', theta0.tolist(),
                              f'{rule}, and adaptation.keep_inertia_positive is true')
        # The law (23)-(25) does not need M(θ_hat) > 0 (only the true M enters the proof); V_hat is then
        # not a norm of s. Accepted, and said.
        warnings = (f"parameter 'adaptation.theta_hat0' = {theta0.tolist()!r}: {rule}; accepted because "
                    'adaptation.keep_inertia_positive is false (the control law does not need it; V_hat may be '
                    'negative)',)
    return theta0, warnings


def check_proof_conditions(cfg: ControllerConfig) -> None:
    """Start-up checks of the conditions the stability argument needs.

    1. Every x_d of the trajectory over ``trajectory.horizon`` lies strictly inside the four boundaries.
    2. The Cartesian region (its boundary, mapped into the image by the controller's camera model) lies inside
       the high-order image region f_h <= 0 for every such x_d ("slightly overlapped": once the arm is in the
       Cartesian region, the image region errors cannot vanish away from x_d).
    3. J_I is square and non-singular there (J_I J_I^+ = I) when m = 1.
    """
    ir, tr = cfg.image_region, cfg.trajectory
    xs = sample(cfg.desired_trajectory, tr.horizon)
    traj_name = 'trajectory.center' if tr.type == 'ellipse' else 'trajectory.origin'
    names = ('image_region.x_hL', 'image_region.x_vB', 'image_region.x_hR', 'image_region.x_vT')
    for j in range(2):
        lo = xs[:, j::2] <= ir.lower[j::2]
        hi = xs[:, j::2] >= ir.upper[j::2]
        if lo.any():
            raise ConfigError(names[j], getattr(ir, names[j][13:]).tolist(), 'does not contain the desired '
                              f'trajectory x_d ({traj_name}: x_d reaches {xs[:, j::2].min():.4f} V within the horizon)')
        if hi.any():
            raise ConfigError(names[2 + j], getattr(ir, names[2 + j][13:]).tolist(), 'does not contain the desired '
                              f'trajectory x_d ({traj_name}: x_d reaches {xs[:, j::2].max():.4f} V within the horizon)')
    if cfg.controller_type != 'dual_space':
        return
    # Boundary of the Cartesian rectangle, 40 points a side.
    s = np.linspace(-1.0, 1.0, 41)
    ones = np.ones_like(s)
    unit = np.concatenate([np.column_stack([s, -ones]), np.column_stack([ones, s]),
                           np.column_stack([-s, ones]), np.column_stack([-ones, -s])])
    cr = cfg.cartesian_region
    rs = cr.center + unit * cr.half_width
    img = np.array([cfg.cameras.project(r) for r in rs])          # (B, 2m)
    x_ds = xs[:: max(1, len(xs) // 400)]                             # (K, 2m)
    # f_h of every boundary point for every x_d at once: (K, B, 2m) -> (K, B, m)
    geo = image_geometry(img[np.newaxis], x_ds[:, np.newaxis], ir.lower, ir.upper)
    u = geo.u.reshape(len(x_ds), len(rs), cfg.m, 2)
    worst = float((u[..., 0] ** ir.N_h + u[..., 1] ** ir.N_h - 1.0).max())
    if worst >= 0.0:
        raise ConfigError('cartesian_region.half_width', cr.half_width.tolist(),
                          'the Cartesian region (centre cartesian_region.center) must lie inside the image region '
                          f'f_h <= 0 for every x_d of the trajectory (worst f_h on its boundary = {worst:.3g})')
    if cfg.m == 1:
        J_I = cfg.cameras.jacobian(cr.center)
        if abs(float(np.linalg.det(J_I))) < 1e-9:
            if cfg.camera.model[0] == 'affine':
                raise ConfigError('camera.beta', cfg.camera.beta.tolist(),
                                  'the image Jacobian J_I is singular at the Cartesian region')
            raise ConfigError('camera.rpy', cfg.camera.rpy.tolist(),
                              'the image Jacobian J_I is singular at the Cartesian region')
