"""Parameter tables of the simulated world's nodes: ``scara_plant`` and ``psd_camera`` (plain data, no rclpy).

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
from dual_space_controller.ros.tables import (
    combine_tables,
    executor_spec,
    max_wall_time_spec,
    mode_spec,
    peer_spec,
    realtime_specs,
    stats_file_spec,
    status_period_spec,
    wait_for_nodes_spec,
)

__all__ = ['CAMERA_NODE_PARAMS', 'CAMERA_NODE_TABLE', 'CAMERA_PARAMS', 'PLANT_NODE_PARAMS', 'PLANT_NODE_TABLE',
           'PLANT_PARAMS']

PLANT_PARAMS = ParamTable('scara_plant', [
    ParamSpec('urdf_file', 'string', 'scara.urdf',
              'robot description; relative paths and package://dual_space_controller/config/ are resolved '
              'against the config directory', read_only=True),
    ParamSpec('joint_names', 'string_array', ['joint1', 'joint2'],
              "the URDF's moving joints, in kinematic order (the order of q, v and efforts)", read_only=True),
    ParamSpec('end_effector_frame', 'string', 'tool', 'URDF frame of the marker the camera sees',
              read_only=True),
    ParamSpec('initial_position', 'double_array', [0.0, math.radians(100.0)],
              'joint positions q at t = 0 (and on reset), one per joint', units='rad', read_only=True),
    ParamSpec('initial_velocity', 'double_array', [0.0, 0.0],
              'joint velocities at t = 0 (and on reset), one per joint', units='rad/s', read_only=True),
    ParamSpec('control_period', 'double', 0.001, 'time advanced by one plant step (zero-order hold)',
              units='s', min=0.0, min_exclusive=True, read_only=True),
    ParamSpec('integrator_substeps', 'integer', 1, 'RK4 sub-steps per control period', min=1, read_only=True),
    ParamSpec('torque_limit', 'double_array', [20.0, 10.0],
              'symmetric effort saturation |tau_i| <= limit_i, one per joint', units='N m', min=0.0,
              min_exclusive=True, read_only=True),
    ParamSpec('viscous_friction', 'double_array', [0.0, 0.0],
              'viscous friction b_i: tau_f = -b v, one per joint', units='N m s/rad', min=0.0, read_only=True),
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


# ---------------------------------------------------------------------------------------------------------
# The nodes' own (ROS-only) parameters: plain data, declared by sim_plant.plant_node / camera_node

#: ROS-only parameters of the plant node (the core's own are PLANT_PARAMS).
PLANT_NODE_PARAMS = [
    mode_spec(),
    executor_spec(),
    *realtime_specs(),
    max_wall_time_spec(),
    peer_spec('controller', '/controller', 'publishes the effort commands (and subscribes to /joint_states)'),
    peer_spec('camera', '/psd_camera', 'subscribes to the marker position'),
    wait_for_nodes_spec('/joint_states and the marker topic'),
    ParamSpec('duration', 'double', 0.0, 'simulated (lockstep) or wall-clock (realtime) time to run, then '
              'exit 0; 0: run until stopped', 's', min=0.0, read_only=True),
    ParamSpec('wait_for_subscribers', 'integer', 1, 'matched subscriptions /joint_states and the marker topic '
              'must each have before the first step', min=0, read_only=True),
    ParamSpec('wait_timeout', 'double', 60.0, 'longest wait for those subscriptions, then exit 1', 's',
              min=0.0, min_exclusive=True, read_only=True),
    ParamSpec('step_timeout', 'double', 10.0, 'lockstep: longest wait for the command of one step, then '
              'exit 1; 0: wait forever', 's', min=0.0, read_only=True),
    stats_file_spec(),
    ParamSpec('watchdog.timeout', 'double', 0.1, 'realtime: no valid command for longer than this after a '
              'published state -> zero torque and the brake, reported on the status topic; 0: no watchdog', 's',
              min=0.0, max=60.0,
              read_only=True),
    ParamSpec('watchdog.brake_damping', 'double', 1.0, 'viscous brake on every joint while the watchdog is '
              'tripped (tau_b = -b v, integrated with the dynamics); 0: torque off only', 'N m s/rad', min=0.0,
              read_only=True),
    status_period_spec(),
    ParamSpec('realtime.late_threshold', 'double', 0.0005, 'realtime: a period whose step starts later than '
              'this after its deadline counts as missed', 's', min=0.0, read_only=True),
    ParamSpec('realtime.measure_latency', 'bool', False, 'realtime: measure the state-to-command latency from '
              "the controller's controller_state echo (one more subscription)", read_only=True),
    ParamSpec('realtime.wake_margin', 'double', 0.0001, 'realtime: the executor waits for commands until this long '
              'before a deadline (it may wake late by about this much), then the loop sleeps to the deadline',
              's', min=0.0, max=0.0005, read_only=True),
    ParamSpec('supervisor.saturation_time', 'double', 0.25, 'realtime: commands at the torque limit without a '
              'break for longer than this -> zero torque and the brake until they stop (the loop lost the arm); '
              '0: no check', 's', min=0.0, max=60.0, read_only=True),
    ParamSpec('supervisor.hold_time', 'double', 0.5, 'an over-speed, saturation or non-finite trip brakes at least '
              'this long, and until every joint is below supervisor.resume_fraction of its URDF velocity limit', 's',
              min=0.0, max=60.0, read_only=True),
    ParamSpec('supervisor.resume_fraction', 'double', 0.1, 'share of the URDF velocity limit below which a braked '
              'arm may move again', min=0.0, max=1.0, read_only=True),
]

#: Every parameter of the plant node.
PLANT_NODE_TABLE = combine_tables('scara_plant', PLANT_PARAMS, PLANT_NODE_PARAMS)


CAMERA_NODE_PARAMS = [
    mode_spec(),
    executor_spec(),
    *realtime_specs(),
    max_wall_time_spec(),
    peer_spec('plant', '/scara_plant', 'publishes the marker position'),
    peer_spec('controller', '/controller', 'subscribes to the image points'),
    wait_for_nodes_spec('the image topic'),
    stats_file_spec(),
    ParamSpec('wait_for_subscribers', 'integer', 1, 'matched subscriptions the image topic must have before the '
              'camera takes marker messages (lockstep) or captures frames (realtime)', min=0, read_only=True),
    ParamSpec('fault.dropout_start', 'double', 0.0, 'fault injection: start of a camera dropout (camera time)',
              's', min=0.0),
    ParamSpec('fault.dropout_duration', 'double', 0.0, 'fault injection: length of the dropout (lockstep: '
              'frames published as not visible; realtime: no frames); 0: none', 's', min=0.0),
    status_period_spec(),
]

#: Every parameter of the camera node.
CAMERA_NODE_TABLE = combine_tables('psd_camera', CAMERA_PARAMS, CAMERA_NODE_PARAMS)
