"""Parameter tables of the simulated world's nodes: ``scara_plant`` and ``psd_camera``.

One :class:`~dual_space_controller.core.params.ParamTable` per node is the single definition of its parameters
(name, type, default, units, range, read-only); the ROS nodes declare them from here, the offline loop
validates with the same tables, and ``config/scara_plant.yaml`` / ``config/psd_camera.yaml`` list every one
at its default. Cross-parameter rules (lengths that must match the URDF or the number of feature points,
h_min < h_max, ...) are checked by ``ScaraPlant.from_params`` and ``PsdCamera.from_params``.

Defaults are the world of DESIGN.md section 3.
"""

from __future__ import annotations

import math

from dual_space_controller.core.camera_model import camera_param_specs
from dual_space_controller.core.params import ParamSpec, ParamTable

__all__ = ['CAMERA_PARAMS', 'PLANT_PARAMS']

PLANT_PARAMS = ParamTable('scara_plant', [
    ParamSpec('urdf_file', 'string', 'scara.urdf',
              'robot description; relative paths and package://dual_space_controller/config/ are resolved '
              'against the config directory', read_only=True),
    ParamSpec('joint_names', 'string_array', ['joint1', 'joint2'],
              "the URDF's moving joints, in kinematic order (the order of q, v and efforts)", read_only=True),
    ParamSpec('end_effector_frame', 'string', 'tool', 'URDF frame of the marker the camera sees',
              read_only=True),
    ParamSpec('initial_position', 'double_array', [0.0, math.radians(100.0)],
              'joint positions q at t = 0 (and on reset), one per joint', units='rad'),
    ParamSpec('initial_velocity', 'double_array', [0.0, 0.0],
              'joint velocities at t = 0 (and on reset), one per joint', units='rad/s'),
    ParamSpec('control_period', 'double', 0.001, 'time advanced by one plant step (zero-order hold)',
              units='s', min=0.0, min_exclusive=True, read_only=True),
    ParamSpec('integrator_substeps', 'integer', 1, 'RK4 sub-steps per control period', min=1),
    ParamSpec('torque_limit', 'double_array', [20.0, 10.0],
              'symmetric effort saturation |tau_i| <= limit_i, one per joint', units='N m', min=0.0,
              min_exclusive=True),
    ParamSpec('viscous_friction', 'double_array', [0.0, 0.0],
              'viscous friction b_i: tau_f = -b v, one per joint', units='N m s/rad', min=0.0),
])

_FOV_DEFAULTS = {'h_min': -0.635, 'h_max': -0.505, 'v_min': 0.625, 'v_max': 0.755}  # V, DESIGN.md section 3

CAMERA_PARAMS = ParamTable('psd_camera', [
    *camera_param_specs(''),
    *(ParamSpec(f'fov.{k}', 'double_array', [v],
                f'sensor window: {k[0]}-coordinate {k[2:]} where the PSD gives a valid position, '
                'one per feature point', units='V', read_only=True)
      for k, v in _FOV_DEFAULTS.items()),
    ParamSpec('noise_std', 'double', 0.0, 'standard deviation of the Gaussian noise on each coordinate',
              units='V', min=0.0),
    ParamSpec('seed', 'integer', 0, 'seed of the noise generator (numpy default_rng)', min=0, read_only=True),
    ParamSpec('frame_rate', 'double', 1000.0, 'frames captured per second, at t = k / frame_rate',
              units='Hz', min=0.0, min_exclusive=True, read_only=True),
    ParamSpec('latency', 'double', 0.0, 'delay from capture to availability of a frame', units='s',
              min=0.0),
])
