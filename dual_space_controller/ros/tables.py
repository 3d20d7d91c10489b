"""The ROS-only parameter tables of the package's nodes, as plain data (no rclpy).

Each node declares the parameters of its core's table (``CONTROLLER_PARAMS``, ``PLANT_PARAMS``,
``CAMERA_PARAMS``) plus its own ROS-only ones, defined here (controller) and in :mod:`sim_plant.params`
(plant, camera). This module imports no rclpy, so offline tools (e.g. scenario loading, which must know which
names of a parameter file belong to the nodes only) and the documentation generator read the same tables the
nodes declare.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace

from dual_space_controller.core.config import CONTROLLER_PARAMS, RUNTIME_TUNABLE
from dual_space_controller.core.params import ParamSpec, ParamTable

#: Time modes of the graph (parameter ``mode`` of every node).
MODES = ('lockstep', 'realtime')
#: Executors a node process can be spun with (parameter ``executor``).
EXECUTORS = ('events', 'single')


def mode_spec() -> ParamSpec:
    """The ``mode`` parameter every node of the graph has."""
    return ParamSpec('mode', 'string', 'realtime',
                     'lockstep: sim time, the plant advances when the controller answered (deterministic, '
                     'equals the offline loop); realtime: wall clock, the plant steps at 1/control_period',
                     choices=MODES, read_only=True)


def executor_spec() -> ParamSpec:
    """The ``executor`` parameter of the node executables (which rclpy executor spins the process)."""
    return ParamSpec('executor', 'string', 'events',
                     'executor of the process: events (rclpy.experimental.EventsExecutor, measured 2-3x faster for '
                     'the lockstep loop) or single (SingleThreadedExecutor); ignored when nodes share an executor',
                     choices=EXECUTORS, read_only=True)


def priority_spec() -> ParamSpec:
    """The ``realtime.priority`` parameter of the nodes of the control loop."""
    return ParamSpec('realtime.priority', 'integer', 0, 'realtime: SCHED_FIFO priority of every thread of the '
                     'process (needs CAP_SYS_NICE; refused: a warning, normal scheduling); 0: normal scheduling',
                     min=0, max=99, read_only=True)


def status_period_spec() -> ParamSpec:
    """The ``status_period`` parameter of every node (its status topic, see :class:`StatusReporter`)."""
    return ParamSpec('status_period', 'double', 1.0, 'period of the status topic (diagnostic_msgs/DiagnosticArray); '
                     'it is also published at once when the level or the message changes', 's', min=0.0,
                     min_exclusive=True, max=3600.0, read_only=True)


def combine_tables(node_name: str, *tables: ParamTable | Iterable[ParamSpec]) -> ParamTable:
    """One table for declaration: a core's table plus a node's ROS-only specs (names must not clash)."""
    specs: list[ParamSpec] = []
    for t in tables:
        specs.extend(t)
    return ParamTable(node_name, specs)


CONTROLLER_NODE_PARAMS = [
    mode_spec(),
    executor_spec(),
    priority_spec(),
    ParamSpec('wait_for_subscribers', 'integer', 1, 'matched subscriptions the command topic must have before '
              'the controller takes joint states', min=0, read_only=True),
    ParamSpec('wait_for_state_subscribers', 'integer', 0, 'matched subscriptions the controller_state topic '
              'must have before the controller takes joint states', min=0, read_only=True),
    ParamSpec('state_publish_every', 'integer', 1, 'realtime: publish controller_state and the desired image '
              'points every N-th control step (lockstep: every step)', min=1, read_only=True),
    ParamSpec('joint_state_timeout', 'double', 0.05, 'realtime: a joint state older than this (system clock '
              'minus its stamp) when its step runs gets no torque command; 0: no check', 's', min=0.0, max=10.0,
              read_only=True),
    ParamSpec('max_stamp_lead', 'double', 0.01, 'realtime: an input stamped more than this ahead of the system '
              'clock is rejected; 0: no check', 's', min=0.0, max=10.0, read_only=True),
    ParamSpec('input_limits.joint_velocity', 'double', 50.0, 'a joint state with |velocity| above this is '
              'rejected as out of range; 0: no bound', 'rad/s', min=0.0, read_only=True),
    ParamSpec('input_limits.image', 'double', 10.0, 'an image point with a coordinate beyond +-this is rejected '
              'as out of range (a PSD gives a few V); 0: no bound', 'V', min=0.0, read_only=True),
    ParamSpec('markers.period', 'double', 0.1, 'period of the path markers (published only while subscribed); '
              '0: no markers at all', 's', min=0.0, max=60.0, read_only=True),
    ParamSpec('markers.path_points', 'integer', 1000, 'points kept per path marker (one per 10 ms of control time)',
              min=2, max=100_000, read_only=True),
    status_period_spec(),
]

#: Every parameter of the controller node: the core's and the node's own. On the node, the core's parameters
#: outside :data:`~dual_space_controller.core.config.RUNTIME_TUNABLE` (structure: URDF, regions, trajectory,
#: camera model, ...) are read-only; the tunable ones change at run time, at the top of the next cycle.
CONTROLLER_NODE_TABLE = combine_tables(
    'controller', [replace(s, read_only=s.read_only or s.name not in RUNTIME_TUNABLE) for s in CONTROLLER_PARAMS],
    CONTROLLER_NODE_PARAMS)
