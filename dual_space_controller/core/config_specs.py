"""The parameter table of the ``controller`` node: names, types, defaults, units, ranges and why.

Every gain has a range a physical argument gives (stated in its description, so ``ros2 param describe``
shows it); the figures are for the default world (SCARA, l1 + l2 = 0.65 m, effort limits 20 / 10 N m, 1 kHz)
and leave at least 10x room around the defaults. :mod:`dual_space_controller.core.config` builds the typed
configuration from these values and checks the rules that involve several parameters or the URDF.
"""

from __future__ import annotations

import math
from typing import Any

from dual_space_controller.core.camera_model import camera_param_specs
from dual_space_controller.core.params import ParamSpec, ParamTable

CONTROLLER_TYPES = ('dual_space', 'image_only', 'cartesian_only')
TRAJECTORY_TYPES = ('line', 'ellipse', 'constant')

#: Upper bound of the controller's torque limit (N m); the URDF's effort limits bound it as well.
TORQUE_LIMIT_MAX = 1e4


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
              'cartesian_only baseline: q_dot_r = J_m^+ (r_d_dot - lambda (r - r_d)); at most 1e3: an error '
              'time constant 1/lambda shorter than the 1 ms control period cannot be realised', '1/s', min=0.0,
              min_exclusive=True, max=1e3),
    ParamSpec('cartesian_tracking.stiffness', 'double', 500.0,
              'cartesian_only baseline: tau = -stiffness J_m^T (r - r_d) - K_v s + Y_d theta_hat; at most 1e5: '
              'then a 1 mm error already asks for ~50 N m, above the SCARA effort limits', 'N/m',
              min=0.0, max=1e5),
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
    ParamSpec('image_region.a_h', 'double', 0.002, 'weight a_h of the high-order potential (13); the region '
              'error (16) scales with it; at most 1 (500x the default)', '1', min=0.0, min_exclusive=True,
              max=1.0),
    ParamSpec('image_region.a_l', 'double', 0.1, 'weight a_l of the low-order potential (13); the region error '
              '(17) scales with it: at a_l = 1 its peak is ~12 /V, a reference rate of 2.4 m/s with the default '
              'alpha_x; at most 1', '1', min=0.0, min_exclusive=True, max=1.0),
    # Cartesian region (18)-(21)
    ParamSpec('cartesian_region.center', 'double_array', [0.42, 0.18], 'reference point r_c (18)', 'm',
              length=2, read_only=True),
    ParamSpec('cartesian_region.half_width', 'double_array', [0.045, 0.045], '|r_b - r_c| per coordinate (18)',
              'm', length=2, min=0.0, min_exclusive=True, read_only=True),
    # gains (23)-(25)
    ParamSpec('gains.k_p', 'double', 50.0, 'potential stiffness k_p (13), (19), (24); at most 1e3: the image '
              'spring k_p alpha_x J_m^T J_I^T dxi peaks at 5.4 N m in the default ellipse run, so at 1e3 it asks '
              'for over 100 N m, five times the SCARA effort limit', '1', min=0.0, min_exclusive=True, max=1e3),
    ParamSpec('gains.alpha_x', 'double', 0.2, 'image weight alpha_x (23)-(24): alpha_x J_I^T dxi is a reference '
              'velocity; with the region error up to ~1.3 /V, alpha_x = 10 asks for ~13 m/s, more than a 0.65 m arm '
              'with 10 rad/s joint limits can move; at most 10', '1', min=0.0, min_exclusive=True, max=10.0),
    ParamSpec('gains.alpha_r', 'double', 1e-4, 'Cartesian weight alpha_r (23)-(24): alpha_r deps_r is a '
              'reference velocity; at the default start (0.17 m from the region) deps_r ~ (-770, 640) /m, so '
              'alpha_r = 0.01 asks for ~10 m/s; at most 0.01', '1', min=0.0, min_exclusive=True, max=0.01),
    ParamSpec('gains.K_v', 'double_array', [8.0, 3.0], 'diagonal of K_v (24), one per joint; at least 1e-3 (a '
              'damping time constant M/K_v of a minute for a 0.06 kg m^2 link: no damping) and at most 1e3 (the '
              '1 kHz zero-order hold needs K_v dt / M < 2, i.e. M > 0.5 kg m^2 at 1e3)', 'N m s/rad',
              min=1e-3, max=1e3),
    ParamSpec('torque_limit', 'double_array', [], 'symmetric torque limit per joint, never above the effort '
              f"limits of the controller's URDF (nor {TORQUE_LIMIT_MAX:g} N m); empty: none", 'N m',
              length=0, min=0.0, min_exclusive=True, max=TORQUE_LIMIT_MAX),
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
              min=0.0, max=10.0, read_only=True),
    ParamSpec('adaptation.L_d', 'double_array', [0.5, 0.5, 0.5],
              'diagonal of the adaptation gain L_d (25); one value applies to every parameter; at most 1e3: the '
              'Euler step of (25) overshoots once L_d dt |Y_d|^2 > 2, at 1 kHz and L_d = 1e3 already for '
              '|Y_d| ~ 1.4 (a slow move)', '1', min=0.0, min_exclusive=True, max=1e3),
    ParamSpec('adaptation.enabled', 'bool', True, 'integrate (25); false holds theta_hat'),
    ParamSpec('adaptation.theta_min', 'double_array', [],
              'lower bounds of theta_hat (projection onto a box, a valid projection for diagonal L_d); empty: none',
              length=0, read_only=True),
    ParamSpec('adaptation.theta_max', 'double_array', [], 'upper bounds of theta_hat; empty: none', length=0,
              read_only=True),
    ParamSpec('adaptation.keep_inertia_positive', 'bool', True,
              'planar_2link: hold theta_hat where an update would make M(theta_hat, q) indefinite for some q '
              '(then adaptation.theta_hat0 must give a positive M); false: no hold, and an indefinite '
              'theta_hat0 is accepted with a warning'),
    # faults and measurement handling
    ParamSpec('singularity.sigma_threshold', 'double', 0.02,
              'smallest singular value of J_m below which J_m^+ is damped (0: never); at most 1 m (the '
              "singular values of an arm's J_m are below its reach)", 'm', min=0.0, max=1.0),
    ParamSpec('singularity.damping_max', 'double', 0.02,
              'damping at a singular configuration: |J_m^+| <= 1 / (2 damping_max); at most 1 m', 'm', min=0.0,
              min_exclusive=True, max=1.0),
    ParamSpec('image_timeout', 'double', 0.1,
              'an image measurement older than this (by its stamp) counts as not visible (0: no check)', 's',
              min=0.0, max=60.0),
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
