# mypy: allow-untyped-calls
"""Shared rclpy helpers of the package's nodes: parameters, QoS, message conversions, executors, ``main()``.

Parameters
    :func:`declare_params` declares every parameter of a :class:`~dual_space_controller.params.ParamTable` on a
    node with a ``ParameterDescriptor`` (description with units and rule, ``FloatingPointRange`` /
    ``IntegerRange`` for bounded scalars, ``read_only``), after validating the values the node got from
    ``--ros-args --params-file`` / ``-p`` with the table, so a bad value raises
    :class:`~dual_space_controller.errors.ConfigError` naming the parameter, its value and the rule (the same
    text as the offline tools). Two ROS quirks are absorbed there: an integer where a double is declared
    (YAML ``50`` for ``50.0``) is accepted, and an empty YAML list (which rcl passes as "not set") means an
    empty array. :func:`read_params` reads the values back into the table's flat dict.

QoS (chosen by measurement, see ``bench/bench_ros.py`` and the report of issue 3)
    Every topic of the control loop (joint states, commands, marker, image points, controller state, desired
    image points) is published with :data:`LOOP_QOS`: reliable, keep-last 1000, volatile. Reliable + ordered is what
    lockstep needs (the k-th joint state goes with the k-th image message; nothing may be lost), and the
    depth of 1000 (1 s at 1 kHz) absorbs bursts when a consumer is descheduled (measured: with 100, the
    experiment's collector lost samples in realtime runs on this 2-core machine). In realtime mode the two inputs the
    loop acts on (the controller's joint states, the plant's commands) are subscribed with :data:`LATEST_QOS`
    (reliable, keep-last 1): a consumer that fell behind acts on the newest sample, not on a backlog.
    ``/clock`` is :data:`CLOCK_QOS` (reliable, keep-last 1), compatible with rclpy's best-effort clock
    subscription.

Messages
    Conversions keep float64 end to end (``JointState``, ``PoseArray``, ``Float64MultiArray`` carry float64),
    so a value crosses the graph bit for bit. Times are integer nanoseconds (``builtin_interfaces/Time``).

Executors
    :func:`make_executor` makes ``rclpy.experimental.EventsExecutor`` (default; 2-3x faster than the
    SingleThreadedExecutor for the lockstep loop) or a SingleThreadedExecutor. Nodes are spun with a
    ``spin_once(timeout)`` loop: the EventsExecutor's own ``spin()`` keeps a core busy while idle.

Status (fault reporting)
    Each node publishes its health on ``/<node>/status`` (:data:`TOPIC_PLANT_STATUS`,
    :data:`TOPIC_CAMERA_STATUS`, :data:`TOPIC_CONTROLLER_STATUS`) as ``diagnostic_msgs/DiagnosticArray``
    with one ``DiagnosticStatus`` (level OK / WARN / ERROR, a message saying what is wrong, and every counter
    of rejected inputs as key-values), every ``status_period`` s and at once when the level or the message
    changes (:class:`StatusReporter`). QoS :data:`STATUS_QOS` (reliable, transient local, depth 1: a late
    subscriber gets the current status). Remap to ``/diagnostics`` for the ROS diagnostics tools
    (``--ros-args -r /scara_plant/status:=/diagnostics``).

Input checks
    :meth:`JointOrder.check` and :func:`check_image_points` classify a malformed joint state or image message
    (missing or unknown joints, wrong sizes, NaN / inf other than the camera's all-NaN "not visible" point,
    values out of range) so the nodes can reject and count it by reason (:data:`JOINT_STATE_REJECTS`,
    :data:`IMAGE_REJECTS`).

``main()``
    :func:`run_node` is the ros2/examples pattern: ``rclpy.init()``, construct, spin inside ``try``,
    ``KeyboardInterrupt`` / ``ExternalShutdownException`` end the spin, then ``destroy_node()`` and
    ``rclpy.try_shutdown()`` in ``finally``. A ConfigError during construction is logged (naming the
    parameter), printed on stderr and gives exit status 1.
"""

from __future__ import annotations

import math
import os
import sys
import time
from array import array
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import rclpy
import rclpy.logging
from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PointStamped, Pose, PoseArray, Quaternion
from numpy.typing import NDArray
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import try_shutdown
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from dual_space_controller.errors import ConfigError, DscError
from dual_space_controller.params import ROS_BUILTIN_PARAMS, ParamSpec, ParamTable

Array = NDArray[np.float64]

# ---------------------------------------------------------------------------------------------------------
# Topics (absolute names; remap with --ros-args -r OLD:=NEW)

TOPIC_COMMANDS = '/effort_controller/commands'        #: std_msgs/Float64MultiArray, N m per joint
TOPIC_JOINT_STATES = '/joint_states'                  #: sensor_msgs/JointState (rad, rad/s, N m)
TOPIC_MARKER = '/scara_plant/marker_position'         #: geometry_msgs/PointStamped, base_link, m
TOPIC_IMAGE_POINTS = '/psd_camera/image_points'       #: geometry_msgs/PoseArray, psd_image, V
TOPIC_CONTROLLER_STATE = '/controller/controller_state'  #: sensor_msgs/JointState as a named vector
TOPIC_DESIRED_POINTS = '/controller/desired_image_points'  #: geometry_msgs/PoseArray, psd_image, V
TOPIC_CLOCK = '/clock'                                #: rosgraph_msgs/Clock (lockstep mode)
TOPIC_PLANT_STATUS = '/scara_plant/status'            #: diagnostic_msgs/DiagnosticArray (watchdog, commands)
TOPIC_CAMERA_STATUS = '/psd_camera/status'            #: diagnostic_msgs/DiagnosticArray (markers, frames)
TOPIC_CONTROLLER_STATUS = '/controller/status'        #: diagnostic_msgs/DiagnosticArray (inputs, commands)
TOPIC_MARKERS = '/controller/markers'                 #: visualization_msgs/MarkerArray, static, transient local
TOPIC_PATH_MARKERS = '/controller/path_markers'       #: visualization_msgs/MarkerArray, paths (low rate)

FRAME_BASE = 'base_link'
FRAME_IMAGE = 'psd_image'

MODES = ('lockstep', 'realtime')

# ---------------------------------------------------------------------------------------------------------
# QoS

#: Depth of the loop topics' queues (lockstep: FIFO pairing needs every message; realtime: 1 s at 1 kHz, so
#: a collector or recorder that is starved of CPU for a while catches up instead of losing samples).
LOOP_DEPTH = 1000

LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=LOOP_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
#: Diagnostics (controller_state, desired image points): the loop profile.
DIAGNOSTICS_QOS = LOOP_QOS
#: Realtime mode, the inputs the loop acts on (the controller's joint states, the plant's commands): reliable,
#: keep-last 1, so a consumer that fell behind acts on the newest sample instead of working through a backlog.
LATEST_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
#: Status topics and the static markers: reliable, transient local, depth 1 (a late subscriber, e.g. RViz or
#: Foxglove started after the run, gets the latest message at once).
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
LATCHED_QOS = STATUS_QOS
#: Live visualization (path markers): reliable, keep-last 1, volatile (only the newest path matters).
VIS_QOS = LATEST_QOS

# ---------------------------------------------------------------------------------------------------------
# Parameters

EXECUTORS = ('events', 'single')

_ROS_TYPES = {
    'bool': Parameter.Type.BOOL,
    'integer': Parameter.Type.INTEGER,
    'double': Parameter.Type.DOUBLE,
    'string': Parameter.Type.STRING,
    'bool_array': Parameter.Type.BOOL_ARRAY,
    'integer_array': Parameter.Type.INTEGER_ARRAY,
    'double_array': Parameter.Type.DOUBLE_ARRAY,
    'string_array': Parameter.Type.STRING_ARRAY,
}
_INT64_MIN = -(1 << 63)
_INT64_MAX = (1 << 63) - 1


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


def set_realtime_priority(priority: int, logger: Any) -> bool:
    """Put every thread of this process (executor and middleware threads) under SCHED_FIFO ``priority``.

    Also sets the timer slack of the calling thread to 1 ns (sleeps end closer to their deadline). Returns
    False (after a warning) when the system refuses. Linux only.
    """
    if priority <= 0:
        return False
    try:
        tids = [int(t) for t in os.listdir('/proc/self/task')]
        for tid in tids:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as e:
        logger.warning(f'realtime.priority = {priority}: SCHED_FIFO refused ({e}); normal scheduling')
        return False
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(29, 1, 0, 0, 0)   # PR_SET_TIMERSLACK, 1 ns
    except (OSError, AttributeError):
        pass
    logger.info(f'SCHED_FIFO priority {priority} on {len(tids)} threads')
    return True


class ProcessPriority:
    """Context manager: SCHED_FIFO ``priority`` on every thread of this process, normal scheduling after.

    For a process that only collects (the experiment runner during a realtime run), so that its middleware
    threads are not starved by the node processes running under SCHED_FIFO. ``priority`` 0: no change.
    """

    def __init__(self, priority: int) -> None:
        self.priority = priority
        self._tids: list[int] = []

    def __enter__(self) -> ProcessPriority:
        if self.priority > 0:
            try:
                for t in os.listdir('/proc/self/task'):
                    os.sched_setscheduler(int(t), os.SCHED_FIFO, os.sched_param(self.priority))
                    self._tids.append(int(t))
            except (OSError, AttributeError):
                pass
        return self

    def __exit__(self, *exc: object) -> None:
        for tid in [int(t) for t in os.listdir('/proc/self/task')] if self._tids else []:
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass


def combine_tables(node_name: str, *tables: ParamTable | Iterable[ParamSpec]) -> ParamTable:
    """One table for declaration: a core's table plus a node's ROS-only specs (names must not clash)."""
    specs: list[ParamSpec] = []
    for t in tables:
        specs.extend(t)
    return ParamTable(node_name, specs)


def descriptor_for(spec: ParamSpec, *, read_only: bool | None = None) -> ParameterDescriptor:
    """The ``ParameterDescriptor`` of one spec: description with units and rule, range, read-only."""
    text = spec.description
    if spec.units:
        text += f' [{spec.units}]'
    rule = spec.rule
    if spec.check is not None:
        rule = f'{rule}; further rules checked by the node' if rule else 'rules checked by the node'
    if spec.rule:
        text += f' (must be {spec.rule})'
    d = ParameterDescriptor(name=spec.name, type=_ROS_TYPES[spec.type].value, description=text,
                            additional_constraints=rule,
                            read_only=spec.read_only if read_only is None else read_only)
    # Ranges are defined for scalar parameters only (rcl_interfaces/ParameterDescriptor); they are inclusive,
    # so a strict bound (> 0) is stated in additional_constraints and enforced by the table.
    if spec.min is not None or spec.max is not None:
        if spec.type == 'double':
            d.floating_point_range = [FloatingPointRange(
                from_value=float(spec.min) if spec.min is not None else -math.inf,
                to_value=float(spec.max) if spec.max is not None else math.inf, step=0.0)]
        elif spec.type == 'integer':
            d.integer_range = [IntegerRange(
                from_value=math.ceil(spec.min) if spec.min is not None else _INT64_MIN,
                to_value=math.floor(spec.max) if spec.max is not None else _INT64_MAX, step=1)]
    return d


def _override_value(spec: ParamSpec, p: Parameter) -> Any:
    """The Python value of an override; rcl gives an empty YAML list as NOT_SET."""
    if p.type_ == Parameter.Type.NOT_SET:
        if spec.type.endswith('_array'):
            return []
        raise ConfigError(spec.name, None, f'has no value (expected {spec.type})')
    v = p.value
    # an array parameter given a scalar (a string is iterable!) stays a scalar: the table says 'must be a list'
    return list(v) if spec.type.endswith('_array') and isinstance(v, list | tuple | array) else v


def ros_value(spec: ParamSpec, value: Any) -> Any:
    """A validated value as rclpy wants it for ``spec``'s type (floats for doubles, lists for arrays)."""
    if spec.type == 'double':
        return float(value)
    if spec.type == 'double_array':
        return [float(x) for x in value]
    if spec.type.endswith('_array'):
        return list(value)
    return value


def declare_params(node: Node, table: ParamTable, *, read_only: Callable[[ParamSpec], bool] | None = None,
                   warn_unknown: bool = True) -> dict[str, Any]:
    """Declare every parameter of ``table`` on ``node``; return the validated flat values.

    The node's overrides (parameter files, ``-p``) are validated by the table first, so the error names the
    parameter and the rule; then each parameter is declared with its descriptor and the validated value.
    ``read_only(spec)`` overrides the descriptors' read-only flag (e.g. everything but the run-time gains).
    Overrides the table does not know are logged as warnings (they may come from a ``/**`` section).
    Raises ConfigError.
    """
    overrides: Mapping[str, Parameter] = getattr(node, '_parameter_overrides', {}) or {}
    given: dict[str, Any] = {}
    for name, p in overrides.items():
        spec = table.specs.get(name)
        if spec is None:
            if warn_unknown and name not in ROS_BUILTIN_PARAMS and not name.startswith('qos_overrides.'):
                node.get_logger().warning(f"parameter '{name}' is not a parameter of node "
                                          f"'{table.node_name}': ignored")
            continue
        given[name] = _override_value(spec, p)
    values = table.validate(given)
    for spec in table:
        v = values[spec.name]
        default: Any = _ROS_TYPES[spec.type] if spec.type.endswith('_array') and not v else ros_value(spec, v)
        ro = spec.read_only if read_only is None else read_only(spec)
        node.declare_parameter(spec.name, default, descriptor_for(spec, read_only=ro), ignore_override=True)
    return values


def read_params(node: Node, table: ParamTable) -> dict[str, Any]:
    """The current values of ``table``'s parameters on ``node`` (an unset array reads as empty)."""
    out: dict[str, Any] = {}
    for spec in table:
        p = node.get_parameter(spec.name)
        out[spec.name] = _override_value(spec, p)
    return out


def parameter_updates(table: ParamTable, params: Sequence[Parameter]) -> tuple[dict[str, Any], str | None]:
    """The table's parameters among ``params`` as ``{name: python value}``, or an error text.

    Used by on-set callbacks: each value is validated by its spec; names outside the table are skipped.
    """
    updates: dict[str, Any] = {}
    for p in params:
        spec = table.specs.get(p.name)
        if spec is None:
            continue
        try:
            updates[p.name] = spec.validate(_override_value(spec, p))
        except ConfigError as e:
            return {}, str(e)
    return updates, None


# ---------------------------------------------------------------------------------------------------------
# Time and messages


def time_msg(ns: int) -> TimeMsg:
    """``builtin_interfaces/Time`` of ``ns`` nanoseconds (>= 0)."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return TimeMsg(sec=sec, nanosec=nsec)


def stamp_ns(stamp: TimeMsg) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time``."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def period_ns(dt: float) -> int:
    """A control period in whole nanoseconds (lockstep stamps are ``k * period_ns``)."""
    ns = round(dt * 1e9)
    if ns <= 0 or abs(ns - dt * 1e9) > 1e-3:
        raise ConfigError('control_period', dt, 'must be a whole number of nanoseconds > 0 (s)')
    return ns


def joint_state_msg(stamp: int, names: Sequence[str], q: Array, v: Array, effort: Array) -> JointState:
    """``sensor_msgs/JointState`` (rad, rad/s, N m), header stamped ``stamp`` ns, frame ''."""
    msg = JointState()
    msg.header.stamp = time_msg(stamp)
    msg.name = list(names)
    msg.position = q.tolist()
    msg.velocity = v.tolist()
    msg.effort = effort.tolist()
    return msg


class JointOrder:
    """Maps the names of JointState messages to a configured joint order (cached per name list)."""

    def __init__(self, joint_names: Sequence[str]) -> None:
        self.joint_names = tuple(joint_names)
        self._names: tuple[str, ...] | None = None
        self._index: list[int] | None = None
        # cache of check(): the last name list and its (index, reason, text)
        self._check_names: tuple[str, ...] | None = None
        self._check_result: tuple[list[int] | None, str | None, str] = (None, None, '')

    def index(self, names: Sequence[str]) -> list[int] | None:
        """Positions of the configured joints in ``names``; None if one is missing."""
        key = tuple(names)
        if key != self._names:
            pos = {n: i for i, n in enumerate(key)}
            idx = [pos.get(n, -1) for n in self.joint_names]
            self._names, self._index = key, (None if -1 in idx else idx)
        return self._index

    def extract(self, msg: JointState) -> tuple[Array, Array, str | None]:
        """(q, v) in the configured order, or an error text when the message cannot be used."""
        idx = self.index(msg.name)
        if idx is None:
            missing = [n for n in self.joint_names if n not in tuple(msg.name)]
            return _EMPTY, _EMPTY, f'joint state lacks joint(s) {missing} (has {list(msg.name)})'
        pos = np.frombuffer(msg.position, dtype=np.float64) if len(msg.position) else _EMPTY
        vel = np.frombuffer(msg.velocity, dtype=np.float64) if len(msg.velocity) else _EMPTY
        if pos.shape[0] != len(msg.name) or vel.shape[0] != len(msg.name):
            return _EMPTY, _EMPTY, (f'joint state needs position and velocity for every name '
                                    f'({len(msg.name)} names, {pos.shape[0]} positions, {vel.shape[0]} velocities)')
        return pos[idx], vel[idx], None

    def check(self, msg: JointState, max_velocity: float = 0.0) -> tuple[Array, Array, str | None, str]:
        """(q, v) in the configured order, or the reason (one of :data:`JOINT_STATE_REJECTS`) and a text.

        Rejected: a configured joint missing; a name that is not a configured joint (another robot's
        message on this topic) or a repeated name; position or velocity arrays whose length differs from the
        names; a NaN or inf position or velocity; ``|velocity| > max_velocity`` (rad/s; 0: no bound). The
        effort field is not used and not checked.
        """
        names = msg.name
        key = tuple(names)
        if key != self._check_names:
            self._check_names = key
            self._check_result = self._classify_names(key)
        idx, reason, text = self._check_result
        if idx is None:
            return _EMPTY, _EMPTY, reason, text
        n = len(key)
        pos = _float_array(msg.position)
        vel = _float_array(msg.velocity)
        if pos.shape[0] != n or vel.shape[0] != n:
            return _EMPTY, _EMPTY, 'wrong_size', (f'{n} names, {pos.shape[0]} positions, {vel.shape[0]} '
                                                  'velocities: need one position and velocity per name')
        q, v = pos[idx], vel[idx]
        if not (np.isfinite(q).all() and np.isfinite(v).all()):
            return _EMPTY, _EMPTY, 'non_finite', f'non-finite position or velocity: q = {q.tolist()}, v = {v.tolist()}'
        if max_velocity > 0.0 and float(np.abs(v).max()) > max_velocity:
            return _EMPTY, _EMPTY, 'out_of_range', (f'|velocity| {float(np.abs(v).max()):.6g} rad/s > '
                                                    f'input_limits.joint_velocity = {max_velocity:g}')
        return q, v, None, ''

    def _classify_names(self, names: tuple[str, ...]) -> tuple[list[int] | None, str | None, str]:
        """Index of the configured joints in ``names``, or a reason and text (see :meth:`check`)."""
        configured = set(self.joint_names)
        unknown = [x for x in names if x not in configured]
        if unknown:
            return None, 'unknown_joint', f'unknown joint name(s) {unknown} (configured: {list(self.joint_names)})'
        if len(set(names)) != len(names):
            return None, 'unknown_joint', f'repeated joint name(s) in {list(names)}'
        missing = [x for x in self.joint_names if x not in names]
        if missing:
            return None, 'missing_joint', f'joint state lacks joint(s) {missing} (has {list(names)})'
        pos = {x: i for i, x in enumerate(names)}
        return [pos[x] for x in self.joint_names], None, ''


#: Reasons for rejecting a joint state (controller), in the order they are checked.
JOINT_STATE_REJECTS = ('unknown_joint', 'missing_joint', 'wrong_size', 'non_finite', 'out_of_range',
                       'stamp_backwards', 'stamp_future')
#: Reasons for rejecting an image-points message (controller).
IMAGE_REJECTS = ('wrong_size', 'non_finite', 'out_of_range', 'stamp_backwards', 'stamp_future')


def _float_array(values: Any) -> Array:
    """float64 view (array('d') from a deserialized message) or copy (a Python list) of a message array."""
    if not len(values):
        return _EMPTY
    try:
        return np.frombuffer(values, dtype=np.float64)
    except TypeError:
        return np.asarray(values, dtype=np.float64)


def check_image_points(x: Array, m: int, limit: float = 0.0) -> tuple[str | None, str]:
    """Why an image measurement ``x`` (2m,) V cannot be used, as (reason, text); (None, '') if it can.

    A point with both coordinates NaN is the camera's explicit "not visible" and is valid. Rejected: a number
    of points other than m; a point with one NaN coordinate or an inf; a finite coordinate with ``|x| >
    limit`` (V; 0: no bound): a PSD's output range is a few volts, and the region potentials of order
    N_h overflow float arithmetic for absurd values.
    """
    if x.shape != (2 * m,):
        return 'wrong_size', f'need {m} image point(s), got {x.shape[0] / 2:g}'
    finite = np.isfinite(x)
    if not finite.all():
        nan = np.isnan(x).reshape(m, 2)
        if not (finite.reshape(m, 2).all(axis=1) | nan.all(axis=1)).all():
            return 'non_finite', f'image point with inf or a single NaN coordinate: {x.tolist()}'
    if limit > 0.0:
        big = float(np.max(np.abs(x[finite]), initial=0.0))
        if big > limit:
            return 'out_of_range', f'|x| = {big:.6g} V > input_limits.image = {limit:g}'
    return None, ''


_EMPTY = np.zeros(0)


def command_msg(tau: Array) -> Float64MultiArray:
    """Effort command, one value per joint (N m): the JointGroupEffortController convention."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='joints', size=tau.shape[0], stride=tau.shape[0])]
    msg.data = tau.tolist()
    return msg


def command_values(msg: Float64MultiArray) -> Array:
    """The efforts of a command (N m), float64 (a copy)."""
    return np.array(msg.data, dtype=np.float64)


def point_msg(stamp: int, r: Array, frame: str = FRAME_BASE) -> PointStamped:
    """``geometry_msgs/PointStamped`` of a planar position r (m); z = r[2] if given, else 0."""
    msg = PointStamped()
    msg.header.stamp = time_msg(stamp)
    msg.header.frame_id = frame
    msg.point.x = float(r[0])
    msg.point.y = float(r[1])
    msg.point.z = float(r[2]) if r.shape[0] > 2 else 0.0
    return msg


def point_values(msg: PointStamped) -> Array:
    """(x, y) of a PointStamped (m)."""
    return np.array([msg.point.x, msg.point.y], dtype=np.float64)


_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def image_points_msg(stamp: int, values: Array, frame: str = FRAME_IMAGE) -> PoseArray:
    """PoseArray of m image points: poses[i].position = (x_h, x_v, 0) V; NaN for a point not visible."""
    msg = PoseArray()
    msg.header.stamp = time_msg(stamp)
    msg.header.frame_id = frame
    vals = values.tolist()
    msg.poses = [Pose(position=Point(x=vals[i], y=vals[i + 1], z=0.0), orientation=_IDENTITY)
                 for i in range(0, len(vals), 2)]
    return msg


def image_values(msg: PoseArray) -> Array:
    """(2m,) V from a PoseArray of image points (x_h, x_v per point; NaN = not visible)."""
    out: list[float] = []
    for p in msg.poses:
        out.append(p.position.x)
        out.append(p.position.y)
    return np.array(out, dtype=np.float64)


def named_vector_msg(stamp: int, names: Sequence[str], values: Sequence[float]) -> JointState:
    """A JointState used as a named vector: ``name[i]`` = field, ``position[i]`` = value.

    ``effort`` is filled with zeros (an empty trailing array trips some CDR readers, DESIGN.md section 5).
    """
    msg = JointState()
    msg.header.stamp = time_msg(stamp)
    msg.name = list(names)
    msg.position = list(values)
    msg.effort = [0.0] * len(names)
    return msg


# ---------------------------------------------------------------------------------------------------------
# Reused messages: the loop fills one message object per topic instead of building a new one every step
# (publish serializes synchronously, so the object may be refilled right after ``publish``).


class JointStateWriter:
    """One reused ``sensor_msgs/JointState`` with fixed names (rad, rad/s, N m)."""

    def __init__(self, names: Sequence[str]) -> None:
        self.msg = JointState()
        self.msg.name = list(names)

    def fill(self, stamp: int, q: Array, v: Array, effort: Array) -> JointState:
        """The message with a new stamp (ns) and values."""
        m = self.msg
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
        m.position = array('d', q.tolist())
        m.velocity = array('d', v.tolist())
        m.effort = array('d', effort.tolist())
        return m


class NamedVectorWriter:
    """One reused named vector (see :func:`named_vector_msg`)."""

    def __init__(self, names: Sequence[str]) -> None:
        self.msg = named_vector_msg(0, names, [0.0] * len(names))

    def fill(self, stamp: int, values: Sequence[float]) -> JointState:
        """The message with a new stamp (ns) and values."""
        m = self.msg
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
        m.position = array('d', values)
        return m


class PointWriter:
    """One reused ``geometry_msgs/PointStamped`` (m)."""

    def __init__(self, frame: str = FRAME_BASE) -> None:
        self.msg = point_msg(0, np.zeros(3), frame)

    def fill(self, stamp: int, r: Array) -> PointStamped:
        """The message with a new stamp (ns) and position (x, y[, z])."""
        m = self.msg
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
        vals = r.tolist()
        p = m.point
        p.x, p.y = vals[0], vals[1]
        p.z = vals[2] if len(vals) > 2 else 0.0
        return m


class ImagePointsWriter:
    """One reused ``geometry_msgs/PoseArray`` of m image points (see :func:`image_points_msg`)."""

    def __init__(self, m: int, frame: str = FRAME_IMAGE) -> None:
        self.frame = frame
        self.msg = image_points_msg(0, np.zeros(2 * m), frame)
        self._points = [p.position for p in self.msg.poses]

    def fill(self, stamp: int, values: Array, *, no_frame: bool = False) -> PoseArray:
        """The message with a new stamp (ns) and (x_h, x_v) per point (V, NaN = not visible).

        ``no_frame``: the camera has no frame yet: an empty frame_id (no capture time; values NaN).
        """
        m = self.msg
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
        m.header.frame_id = '' if no_frame else self.frame
        vals = values.tolist()
        for i, p in enumerate(self._points):
            p.x, p.y = vals[2 * i], vals[2 * i + 1]
        return m


class CommandWriter:
    """One reused effort command (see :func:`command_msg`)."""

    def __init__(self, n: int) -> None:
        self.msg = command_msg(np.zeros(n))

    def fill(self, tau: Array) -> Float64MultiArray:
        """The message with new efforts (N m)."""
        self.msg.data = array('d', tau.tolist())
        return self.msg


# ---------------------------------------------------------------------------------------------------------
# Status (diagnostic_msgs)

#: DiagnosticStatus levels (the message's byte constants as ints).
LEVEL_OK, LEVEL_WARN, LEVEL_ERROR = 0, 1, 2
LEVEL_NAMES = {LEVEL_OK: 'OK', LEVEL_WARN: 'WARN', LEVEL_ERROR: 'ERROR', 3: 'STALE'}

#: (level, message, key-values) of a node's health, built by the node on demand.
StatusSource = Callable[[], tuple[int, str, Mapping[str, Any]]]


def _text(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, bool):
        return 'true' if value else 'false'
    return str(value)


class StatusReporter:
    """A node's health on its status topic: one ``DiagnosticStatus`` in a ``DiagnosticArray``.

    ``source()`` returns (level, message, key-values). The status is published every ``period`` s (a
    steady-clock timer: also in lockstep, where the node's clock is sim time), by :meth:`event` at once when a
    fault is worse than the last status published (so a fault is reported when it happens, and a flood of
    faults costs one message per period), and by :meth:`publish` when the node wants to report a recovery at
    once. ``name`` is the DiagnosticStatus name (``<node>: <what>``), ``hardware_id`` the simulated device.
    """

    def __init__(self, node: Node, topic: str, name: str, hardware_id: str, source: StatusSource,
                 period: float) -> None:
        self.node = node
        self.name = name
        self.hardware_id = hardware_id
        self._source = source
        self.pub = node.create_publisher(DiagnosticArray, topic, STATUS_QOS)
        self.level = -1          #: level of the last status published (-1: none yet)
        self.published = 0
        self.timer = node.create_timer(period, self.publish, clock=steady_clock())

    def publish(self) -> None:
        """Publish the current status."""
        level, message, values = self._source()
        arr = DiagnosticArray()
        arr.header.stamp = self.node.get_clock().now().to_msg()
        arr.status = [DiagnosticStatus(level=bytes([level]), name=self.name, message=message,
                                       hardware_id=self.hardware_id,
                                       values=[KeyValue(key=k, value=_text(v)) for k, v in values.items()])]
        self.pub.publish(arr)
        self.level = level
        self.published += 1

    def event(self, level: int) -> None:
        """A fault of ``level`` happened: publish now if that is worse than the last status published."""
        if level > self.level:
            self.publish()


def status_fields(arr: DiagnosticArray) -> tuple[int, str, dict[str, str]]:
    """(level, message, key-values) of the first status of a DiagnosticArray (for tests and tools)."""
    st = arr.status[0]
    level = st.level[0] if isinstance(st.level, bytes | bytearray) else int(st.level)
    return int(level), str(st.message), {kv.key: kv.value for kv in st.values}


# ---------------------------------------------------------------------------------------------------------
# Executors and main()


def steady_clock() -> Clock:
    """A steady clock for timers that must run whatever the node's time source (start-up gates)."""
    return Clock(clock_type=ClockType.STEADY_TIME)


def make_executor(kind: str = 'events', context: Any = None) -> Executor:
    """``'events'``: rclpy.experimental.EventsExecutor; ``'single'``: SingleThreadedExecutor."""
    if kind == 'events':
        from rclpy.experimental.events_executor import EventsExecutor

        return EventsExecutor(context=context)
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    raise ValueError(f'executor must be one of {EXECUTORS}, got {kind!r}')


class RunnableNode(Protocol):
    """A node with its own main loop (``run``), e.g. the plant; others are spun until shutdown."""

    def run(self, executor: Executor) -> int:
        """Spin ``executor`` until done; return the exit status."""
        ...


#: Executor errors survived by :func:`spin_once_guarded` in this process (see there).
SPIN_ERRORS = {'count': 0}


def spin_once_guarded(executor: Executor, timeout_sec: float) -> bool:
    """``executor.spin_once(timeout)``, surviving an error raised inside the executor itself.

    rclpy's experimental EventsExecutor can raise ``RuntimeError: Unable to convert call argument ...``
    from its C++ dispatch when a peer process dies mid-message (seen when the controller was SIGKILLed while
    the plant ran at 1 kHz). A node must not crash on what arrives from the middleware: the error is counted
    in :data:`SPIN_ERRORS`, logged to stderr (first few only), and the loop goes on. Returns False then.
    """
    try:
        executor.spin_once(timeout_sec=timeout_sec)
    except RuntimeError as e:
        SPIN_ERRORS['count'] += 1
        if SPIN_ERRORS['count'] <= 5:
            print(f'executor error survived ({SPIN_ERRORS["count"]}): {e}', file=sys.stderr, flush=True)
        return False
    return True


def spin_until_shutdown(executor: Executor, *, timeout_sec: float = 0.1,
                        until: Callable[[], bool] | None = None) -> None:
    """``spin_once(timeout)`` until the context shuts down (or ``until()`` is true)."""
    ctx = executor.context
    while ctx.ok() and (until is None or not until()):
        spin_once_guarded(executor, timeout_sec)


def wait_matched(executor: Executor, conditions: Callable[[], bool], timeout_sec: float,
                 poll_sec: float = 0.02) -> bool:
    """Spin until ``conditions()`` is true; False on timeout or shutdown."""
    deadline = time.monotonic() + timeout_sec
    while executor.context.ok():
        if conditions():
            return True
        if time.monotonic() > deadline:
            return False
        spin_once_guarded(executor, poll_sec)
    return False


def run_node(factory: Callable[[], Node], args: Sequence[str] | None = None, *, prog: str = '',
             executor_kind: str = 'events') -> int:
    """``main()`` of a node executable (ros2/examples pattern); returns the exit status.

    ``factory()`` builds the node after ``rclpy.init(args)``; its ``executor`` parameter, if it has one,
    chooses the executor (else ``executor_kind``). A node with a ``run(executor)`` method drives
    its own loop and returns the status; otherwise the node is spun until SIGINT/SIGTERM (status 0). A
    ConfigError (or another DscError) from the constructor: error log naming the parameter, the same text
    on stderr, status 1.
    """
    try:
        rclpy.init(args=list(args) if args is not None else None)
    except Exception as e:   # rcl refuses the arguments (e.g. a parameter file it cannot parse)
        print(f'{prog or "node"}: error: {e}', file=sys.stderr, flush=True)
        return 1
    node: Node | None = None
    executor: Executor | None = None
    status = 0
    try:
        try:
            node = factory()
        except DscError as e:
            rclpy.logging.get_logger(prog or 'dual_space_controller').error(str(e))
            print(f'{prog or "node"}: error: {e}', file=sys.stderr, flush=True)
            return 1
        if node.has_parameter('executor'):
            executor_kind = str(node.get_parameter('executor').value)
        executor = make_executor(executor_kind)
        executor.add_node(node)
        runner = getattr(node, 'run', None)
        try:
            if callable(runner):
                status = int(runner(executor))
            else:
                spin_until_shutdown(executor)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except DscError as e:
            node.get_logger().error(str(e))
            print(f'{prog or node.get_name()}: error: {e}', file=sys.stderr, flush=True)
            status = 1
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        try_shutdown()
    return status
