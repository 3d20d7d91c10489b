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
from pathlib import Path
from typing import Any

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
                     'process (needs CAP_SYS_NICE; refused: a warning, normal scheduling), under the CPU budget '
                     '(realtime.cpu_budget); 0: normal scheduling', min=0, max=98, read_only=True)


def realtime_specs() -> list[ParamSpec]:
    """Scheduling of a node of the control loop in realtime mode (see :mod:`dual_space_controller.ros.realtime`)."""
    return [
        priority_spec(),
        ParamSpec('realtime.cpus', 'integer_array', [], 'realtime: CPUs every thread of the process may run on '
                  '(sched_setaffinity); []: no pinning', min=0, max=1023, length=0, read_only=True),
        ParamSpec('realtime.cpu_budget', 'double', 0.6, 'realtime with SCHED_FIFO: largest share of one core the '
                  'process may use over realtime.budget_window; above it every thread goes back to normal '
                  'scheduling (logged, on the status topic), so a runaway loop cannot take the machine', min=0.05,
                  max=1.0, read_only=True),
        ParamSpec('realtime.budget_window', 'double', 1.0, 'window of the CPU budget', 's', min=0.05, max=10.0,
                  read_only=True),
        ParamSpec('realtime.cpu_latency_us', 'integer', -1, 'realtime: while the node runs, ask the kernel (PM QoS, '
                  '/dev/cpu_dma_latency, needs root; refused: a warning) that the CPUs wake within this many us; 0: '
                  'an idle CPU polls instead of halting (on a virtual machine every wake-up from a halt goes '
                  'through the hypervisor); -1: no request', 'us', min=-1, max=1_000_000, read_only=True),
    ]


def _stats_file_rule(value: Any) -> str | None:
    """``stats_file``: '' or a path in an existing directory (checked at start-up, not when writing)."""
    if value and not Path(value).expanduser().resolve().parent.is_dir():
        return f'the directory {str(Path(value).expanduser().resolve().parent)!r} does not exist'
    return None


def stats_file_spec() -> ParamSpec:
    """``stats_file``: where a node writes its statistics and published counts as JSON at the end."""
    return ParamSpec('stats_file', 'string', '', "write the node's statistics (loop, published counts, faults) "
                     "as JSON here at the end; '': do not write", read_only=True, check=_stats_file_rule)


def max_wall_time_spec() -> ParamSpec:
    """``max_wall_time``: a node's own wall-clock limit (a safety net when its runner cannot stop it)."""
    return ParamSpec('max_wall_time', 'double', 0.0, 'exit 0 after this much wall-clock time since start-up, '
                     'whatever happens (a run whose runner is starved or killed still ends); 0: no limit', 's',
                     min=0.0, read_only=True)


def peer_spec(name: str, default: str, what: str) -> ParamSpec:
    """``peers.<name>``: the fully qualified name of the node this node trusts for ``what``."""
    return ParamSpec(f'peers.{name}', 'string', default, f'fully qualified name of the node that {what}; messages '
                     "from another node's publisher are refused and counted once it is known; '': any publisher",
                     read_only=True, check=_node_name_rule)


def _node_name_rule(value: object) -> str | None:
    if value and not (isinstance(value, str) and value.startswith('/') and ' ' not in value):
        return "must be '' or a fully qualified node name such as /controller"
    return None


def wait_for_nodes_spec(what: str) -> ParamSpec:
    """``wait_for_nodes``: further nodes that must subscribe before the node starts (e.g. the recorder)."""
    return ParamSpec('wait_for_nodes', 'string_array', [], f'fully qualified names of further nodes that must '
                     f'have subscribed to {what} before the first step (e.g. /recorder), besides the peers', length=0,
                     read_only=True)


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
    *realtime_specs(),
    max_wall_time_spec(),
    peer_spec('plant', '/scara_plant', 'publishes /joint_states'),
    peer_spec('camera', '/psd_camera', 'publishes the image points'),
    wait_for_nodes_spec('the command and controller_state topics'),
    stats_file_spec(),
    ParamSpec('wait_for_subscribers', 'integer', 1, 'matched subscriptions the command topic must have before '
              'the controller takes joint states', min=0, read_only=True),
    ParamSpec('wait_for_state_subscribers', 'integer', 0, 'matched subscriptions the controller_state topic '
              'must have before the controller takes joint states', min=0, read_only=True),
    ParamSpec('state_publish_every', 'integer', 1, 'realtime: publish controller_state and the desired image '
              'points every N-th control step (lockstep: every step)', min=1, read_only=True),
    ParamSpec('desired_publish_every', 'integer', 10, 'realtime: publish the desired image points every N-th '
              'control step (lockstep: every step); x_d is in every controller_state too. Each 1 kHz topic costs '
              'every node on its path a delivery per period', min=1, read_only=True),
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
