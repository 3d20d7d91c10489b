# mypy: allow-untyped-calls
"""The ``controller`` node: the dual-space controller core on the ROS 2 graph.

The core is :class:`~dual_space_controller.core.controller.DualSpaceController`.

A thin adapter (ros2_controllers style): subscription callbacks only store messages; one update step applies
accepted parameter changes (top of the cycle), reads the inputs, calls the core's ``step`` and writes the
outputs. The node never imports sim_plant: it knows the arm only through its own parameters.

Topics (QoS :data:`dual_space_controller.ros.topics.LOOP_QOS`: reliable, keep-last 1000, volatile)
    subscribes ``/joint_states`` sensor_msgs/JointState: mapped by name to ``joint_names``.
    subscribes ``/psd_camera/image_points`` geometry_msgs/PoseArray: (x_h, x_v) per point in V; a point with
    both coordinates NaN = not visible.
    publishes ``/effort_controller/commands`` std_msgs/Float64MultiArray: tau (N m) in ``joint_names`` order.
    publishes ``/controller/controller_state`` sensor_msgs/JointState used as a named vector (``name[i]`` =
    field, ``position[i]`` = value; ``effort`` zeros; header.stamp = the stamp of the joint state answered).
    publishes ``/controller/desired_image_points`` geometry_msgs/PoseArray: x_d (V), same stamp.
    publishes ``/controller/status`` diagnostic_msgs/DiagnosticArray (QoS ``STATUS_QOS``): level, what is
    wrong, and every counter below.
    publishes ``/controller/markers`` visualization_msgs/MarkerArray, once at start-up, transient local: the
    field of view, the Cartesian region and the desired paths (:func:`~dual_space_controller.ros.markers.
    static_markers`, frames ``base_link`` and ``psd_image``).
    publishes ``/controller/path_markers`` visualization_msgs/MarkerArray every ``markers.period`` s while
    someone subscribes: the end-effector and image paths (one point per 10 ms of control time, the last
    ``markers.path_points``), the current x and x_d (:func:`~dual_space_controller.ros.markers.path_markers`).

Bad input (nothing that arrives on a topic can raise out of a callback)
    A joint state is rejected and counted, by reason, when: it names a joint that is not configured (or
    repeats one), lacks a configured joint, has position/velocity arrays of the wrong size, a NaN or inf
    position or velocity, a velocity above ``input_limits.joint_velocity``, a stamp not after the previous
    accepted one (``stamp_backwards``), or (realtime) a stamp more than ``max_stamp_lead`` ahead of the
    system clock (``stamp_future``: it would make every later state look old). An image message is rejected
    when: it has the wrong number of points, an inf or a single NaN coordinate (the camera's explicit "not
    visible" is both coordinates NaN), a coordinate beyond ``input_limits.image``, or (among messages with a
    frame) a capture stamp before the previous one or too far ahead. Lockstep keeps its pairing: a rejected
    image message counts as "not visible" for its step. A stale or not-visible image point is handled by
    the core (outside the image region, clock frozen), from the capture stamp passed as ``x_stamp``.
    No torque command is published (the plant's watchdog then stops the arm) when (realtime) the joint state
    is older than ``joint_state_timeout`` at the step (``stale_joint_state``), the control step raised
    (``step_error``), or the torque or the new θ_hat is not finite (``non_finite_output``); the controller
    state is not advanced. Every such event is logged (throttled), counted, reported in the next
    controller_state (``withheld_commands``, ``last_withheld_reason``) and at once on the status topic.

Modes (parameter ``mode``)
    ``lockstep``: FIFO queues of joint states and image messages; one control step whenever both have an
    element (the k-th joint state with the k-th image message), at t = k * control_period with k from the
    joint state's stamp (k * dt as a float, exactly as the offline loop). Uses sim time.
    ``realtime``: one control step per joint state, with the latest image message (NaN before the first);
    t = time since the first joint state. The image's capture time (its stamp, in the same time base) goes to
    the core, which treats an image older than ``image_timeout`` as not visible and, with
    ``latency_compensation``, moves it to the present. The state vector is published every ``state_publish_every``-th
    step.

Start-up: the joint-state subscription is created only when the command topic has ``wait_for_subscribers``
matched subscriptions (and the state topic ``wait_for_state_subscribers``), so no command is lost.

Index table of ``/controller/controller_state`` (m feature points, n joints, p = 2 task coordinates,
n_theta dynamic parameters; ``[i]`` = element i of a vector; booleans are 0/1; "never" is NaN):

==========================  ==========================================================================
name                        value
==========================  ==========================================================================
phase                       0 reaching, 1 transition, 2 tracking (``core.controller.Phase``)
in_image_region             feature inside the image region (f_h < 0 for every point)
in_cartesian_region         Δε_r = 0 (inside the Cartesian region)
running                     the trajectory clock (22) advances after this step
visible                     every feature point measured
t                           control time of the step (s)
clock_tau                   trajectory clock τ before the step (s)
t_r, t_v                    first time in the Cartesian region / in the image region (s)
image_error                 ||x - x_d|| (V); NaN when not visible
V_hat, P_c, P_r             1/2 s^T M(θ_hat) s + P_c + P_r; image and Cartesian potentials (13), (19)
rejected_joint_states       joint states rejected so far (every reason)
input_age                   realtime: system time at the command's publication minus the joint state's
                            stamp (s); lockstep: 0
rejected_images             image messages rejected so far (every reason)
stale_joint_states          joint states too old to act on (no command) so far
withheld_commands           steps without a torque command so far (every reason)
last_withheld_reason        why the last command was withheld: 0 never, 1 stale joint state, 2 step error,
                            3 non-finite torque or estimate (:data:`WITHHELD_REASONS`)
x[0..2m-1]                  measured image points used (x_h, x_v per point, V)
x_d[0..2m-1]                desired image points (V);  x_d_dot[...] their rate (V/s)
dxi_h[..], dxi_l[..]        image region errors (16)-(17)
f_h[0..m-1]                 high-order region function per point
deps_r[0..p-1]              Cartesian region error (21)
r[0..p-1]                   end effector position from the controller's kinematics (m)
s[0..n-1], q_dot_r[..]      sliding vector (23) (rad/s) and reference joint rate
tau[0..n-1], tau_raw[..]    commanded torque after / before the optional limit (N m)
theta_hat[0..n_theta-1]     the estimate used in this step (before the update (25))
theta_dot[..]               its rate (25)
==========================  ==========================================================================

Parameters: :data:`~dual_space_controller.core.config.CONTROLLER_PARAMS` plus
:data:`~dual_space_controller.ros.tables.CONTROLLER_NODE_PARAMS`.
Only :data:`~dual_space_controller.core.config.RUNTIME_TUNABLE` are
writable; a change is validated with ``ControllerConfig.with_updates`` in the on-set callback (refused with
the ConfigError text otherwise) and applied with ``set_config`` at the top of the next control cycle.

Run: ``controller --ros-args --params-file config/controller.yaml -p mode:=realtime``
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import PoseArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray

from dual_space_controller.core.config import (
    CONTROLLER_PARAMS,
    RUNTIME_TUNABLE,
    ControllerConfig,
    build_config,
)
from dual_space_controller.core.controller import ControllerState, DualSpaceController, StepOutput
from dual_space_controller.core.errors import ConfigError, DscError
from dual_space_controller.ros.diagnostics import LEVEL_ERROR, LEVEL_OK, LEVEL_WARN, StatusReporter
from dual_space_controller.ros.markers import path_markers, static_markers
from dual_space_controller.ros.messages import (
    IMAGE_REJECTS,
    JOINT_STATE_REJECTS,
    CommandWriter,
    ImagePointsWriter,
    JointOrder,
    NamedVectorWriter,
    check_image_points,
    image_values,
    period_ns,
    stamp_ns,
    time_msg,
)
from dual_space_controller.ros.params import (
    declare_params,
    parameter_updates,
)
from dual_space_controller.ros.process import run_node, set_realtime_priority, steady_clock
from dual_space_controller.ros.tables import CONTROLLER_NODE_TABLE
from dual_space_controller.ros.topics import (
    DIAGNOSTICS_QOS,
    LATCHED_QOS,
    LATEST_QOS,
    LOOP_DEPTH,
    LOOP_QOS,
    TOPIC_COMMANDS,
    TOPIC_CONTROLLER_STATE,
    TOPIC_CONTROLLER_STATUS,
    TOPIC_DESIRED_POINTS,
    TOPIC_IMAGE_POINTS,
    TOPIC_JOINT_STATES,
    TOPIC_MARKERS,
    TOPIC_PATH_MARKERS,
    VIS_QOS,
)

NODE_TABLE = CONTROLLER_NODE_TABLE   #: every parameter of the node (plain data, see there)

#: Lockstep: a queue this long means the other input stopped; the node logs an error (once).
QUEUE_ALARM = 10 * LOOP_DEPTH


#: The fields of the vector that come from the node, not from :class:`StepOutput` (in this order).
NODE_FIELDS = ('t', 'clock_tau', 't_r', 't_v', 'in_cartesian_region', 'rejected_joint_states', 'input_age',
               'rejected_images', 'stale_joint_states', 'withheld_commands', 'last_withheld_reason')

#: Why a step published no torque command: the code in ``last_withheld_reason`` (0: never happened).
WITHHELD_REASONS = {'stale_joint_state': 1, 'step_error': 2, 'non_finite_output': 3}

#: Control time between two points of the path markers (s).
PATH_SAMPLE_PERIOD = 0.01


class StateVector:
    """The layout of ``/controller/controller_state``: fixed at the first step (see the module's index table).

    After :data:`NODE_FIELDS`, ``x[...]`` (the measurement given to the step) and ``theta_hat[...]`` (the
    estimate used), every field of :class:`StepOutput` in its order: scalars by name (booleans 0/1, the phase
    as its number), 1-D arrays as ``name[i]``; 2-D arrays (Y_d) are left out; an optional array that is None
    is NaN. New fields of the core appear without a change here.
    """

    def __init__(self, x: np.ndarray, theta_hat: np.ndarray, out: StepOutput) -> None:
        self.names: list[str] = list(NODE_FIELDS)
        self.names += [f'x[{i}]' for i in range(x.shape[0])] + [f'theta_hat[{i}]' for i in range(theta_hat.shape[0])]
        self.fields: list[tuple[str, int]] = []       # (name, 0 for a scalar / size of a vector)
        for f in dataclasses.fields(out):
            v = getattr(out, f.name)
            if v is None:
                size = x.shape[0]          # the optional arrays are measurement-like (x_used)
            elif isinstance(v, np.ndarray | list | tuple):
                a = np.asarray(v)
                if a.ndim != 1:
                    continue
                size = a.shape[0]
            else:
                size = 0
            self.fields.append((f.name, size))
            self.names += [f.name] if size == 0 else [f'{f.name}[{i}]' for i in range(size)]

    def values(self, t: float, x: np.ndarray, state: ControllerState, new_state: ControllerState,
               out: StepOutput, counters: Sequence[float], input_age: float) -> list[float]:
        """Values in the order of :attr:`names` (``state``: before the step, ``new_state``: after).

        ``counters``: rejected_joint_states, rejected_images, stale_joint_states, withheld_commands,
        last_withheld_reason.
        """
        nan = math.nan
        clk = new_state.clock
        vals = [t, state.clock.tau, nan if clk.t_r is None else clk.t_r,
                nan if new_state.t_v is None else new_state.t_v, float(not np.asarray(out.deps_r).any()),
                float(counters[0]), input_age, *(float(c) for c in counters[1:])]
        vals += x.tolist()
        vals += state.theta_hat.tolist()
        for name, size in self.fields:
            v = getattr(out, name)
            if size == 0:
                vals.append(float(v))
            elif v is None:
                vals += [nan] * size
            else:
                vals += np.asarray(v, dtype=np.float64).tolist()
        return vals


class ControllerNode(Node):
    """Adapter: joint states + image points -> :class:`DualSpaceController` -> effort commands."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__('controller', **node_kwargs)
        self.values = declare_params(
            self, NODE_TABLE, read_only=lambda s: s.read_only or (s.name in CONTROLLER_PARAMS
                                                                 and s.name not in RUNTIME_TUNABLE))
        self.core = DualSpaceController(build_config({k: self.values[k] for k in CONTROLLER_PARAMS.specs}))
        cfg = self.core.cfg
        v = self.values
        self.mode: str = v['mode']
        self.lockstep = self.mode == 'lockstep'
        if self.lockstep:
            self.set_parameters([Parameter('use_sim_time', Parameter.Type.BOOL, True)])
        self.dt_ns = period_ns(cfg.control_period)
        self.order = JointOrder(cfg.values['joint_names'])
        self.state = self.core.initial_state()
        self.layout: StateVector | None = None          # fixed at the first step
        self._nan_x = np.full(2 * cfg.m, math.nan)
        # input checks (ROS-only parameters, read-only)
        self._max_v = float(v['input_limits.joint_velocity'])
        self._max_x = float(v['input_limits.image'])
        self._js_timeout_ns = 0 if self.lockstep else round(float(v['joint_state_timeout']) * 1e9)
        self._lead_ns = 0 if self.lockstep else round(float(v['max_stamp_lead']) * 1e9)

        self._cmd_writer = CommandWriter(cfg.n)
        self._state_writer: NamedVectorWriter | None = None
        self._desired_writer = ImagePointsWriter(cfg.m)
        self.cmd_pub = self.create_publisher(Float64MultiArray, TOPIC_COMMANDS, LOOP_QOS)
        self.state_pub = self.create_publisher(JointState, TOPIC_CONTROLLER_STATE, DIAGNOSTICS_QOS)
        self.desired_pub = self.create_publisher(PoseArray, TOPIC_DESIRED_POINTS, DIAGNOSTICS_QOS)
        self.image_sub = self.create_subscription(PoseArray, TOPIC_IMAGE_POINTS, self._on_image, LOOP_QOS)
        self.js_sub: Any = None

        # inputs stored by the callbacks
        self._js_queue: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
        self._img_queue: deque[tuple[np.ndarray, int | None]] = deque()   # x (V), capture stamp (ns) or None
        self._latest_img: tuple[np.ndarray, int | None] = (self._nan_x, None)
        self._last_js_ns: int | None = None             # stamp of the last accepted joint state
        self._last_img_ns: int | None = None            # capture stamp of the last accepted frame
        self._t0_ns: int | None = None
        self._pending_cfg: ControllerConfig | None = None
        self._alarmed = False
        # counters (status topic; totals also in controller_state)
        self.js_rejects = dict.fromkeys(JOINT_STATE_REJECTS, 0)
        self.img_rejects = dict.fromkeys(IMAGE_REJECTS, 0)
        self.withheld = dict.fromkeys(WITHHELD_REASONS, 0)
        self.joint_states_received = 0
        self.images_received = 0
        self.last_withheld = 0                          # code of WITHHELD_REASONS, 0: never
        self._last_withheld_text = ''
        self._faults_at_status = (0, 0)                 # (rejected, withheld) when the status was last published
        self.steps = 0
        self.last_output: StepOutput | None = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.status = StatusReporter(self, TOPIC_CONTROLLER_STATUS, 'controller: inputs and commands',
                                     'dual_space_controller', self._status, float(v['status_period']))
        self._setup_markers()
        if not self.lockstep:
            set_realtime_priority(int(v['realtime.priority']), self.get_logger())
        self._gate = self.create_timer(0.02, self._check_ready, clock=steady_clock())
        self._check_ready()

    # -- start-up -------------------------------------------------------------------------------------------
    def _check_ready(self) -> None:
        if self.js_sub is not None:
            return
        if (self.cmd_pub.get_subscription_count() >= int(self.values['wait_for_subscribers'])
                and self.state_pub.get_subscription_count() >= int(self.values['wait_for_state_subscribers'])):
            self.js_sub = self.create_subscription(JointState, TOPIC_JOINT_STATES, self._on_joint_state,
                                                   LOOP_QOS if self.lockstep else LATEST_QOS)
            self._gate.cancel()
            self.get_logger().info(f'{self.mode}: command topic matched, taking joint states')

    # -- parameters -----------------------------------------------------------------------------------------
    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Validate a change against the whole configuration; apply it at the top of the next cycle."""
        updates, error = parameter_updates(NODE_TABLE, params)
        if error is not None:
            return SetParametersResult(successful=False, reason=error)
        updates = {k: v for k, v in updates.items() if k in CONTROLLER_PARAMS}
        if not updates:
            return SetParametersResult(successful=True)
        frozen = sorted(set(updates) - RUNTIME_TUNABLE)
        if frozen:   # read-only descriptors make rclpy refuse these first; kept for direct callers
            return SetParametersResult(successful=False, reason=f"parameter '{frozen[0]}' is structural: "
                                       'read-only while the node runs')
        base = self._pending_cfg or self.core.cfg
        try:
            candidate = base.with_updates(updates)
        except ConfigError as e:
            return SetParametersResult(successful=False, reason=str(e))
        self._pending_cfg = candidate
        return SetParametersResult(successful=True)

    # -- callbacks: check and store, then run the update step -----------------------------------------------
    @property
    def rejected_joint_states(self) -> int:
        """Joint states rejected so far (every reason)."""
        return sum(self.js_rejects.values())

    @property
    def rejected_images(self) -> int:
        """Image messages rejected so far (every reason)."""
        return sum(self.img_rejects.values())

    def _stamp_problem(self, stamp: int, last: int | None, *, strict: bool) -> tuple[str | None, str]:
        """``stamp_backwards`` (before the last accepted; ``strict``: also equal) or ``stamp_future``."""
        if last is not None and (stamp <= last if strict else stamp < last):
            return 'stamp_backwards', f'stamp {stamp} ns is not after the previous {last} ns'
        if self._lead_ns:
            lead = stamp - time.time_ns()
            if lead > self._lead_ns:
                return 'stamp_future', (f'stamp {lead * 1e-9:.3f} s ahead of the system clock '
                                        f"(> max_stamp_lead = {self.values['max_stamp_lead']:g} s)")
        return None, ''

    def _on_joint_state(self, msg: JointState) -> None:
        q, v, reason, text = self.order.check(msg, self._max_v)
        stamp = stamp_ns(msg.header.stamp)
        if reason is None:
            reason, text = self._stamp_problem(stamp, self._last_js_ns, strict=True)
        if reason is not None:
            self.js_rejects[reason] += 1
            n = self.rejected_joint_states
            self.get_logger().warning(f'joint state rejected ({n} so far): {reason}: {text}',
                                      throttle_duration_sec=1.0)
            self.status.event(LEVEL_WARN)
            return
        self.joint_states_received += 1
        self._last_js_ns = stamp
        self._js_queue.append((stamp, q, v))
        self._update()

    def _on_image(self, msg: PoseArray) -> None:
        x = image_values(msg)
        reason, text = check_image_points(x, self.core.cfg.m, self._max_x)
        # an empty frame_id: the camera has no frame yet (no capture time); see sim_plant.camera_node
        has_frame = bool(msg.header.frame_id)
        stamp = stamp_ns(msg.header.stamp)
        if reason is None and has_frame:
            reason, text = self._stamp_problem(stamp, self._last_img_ns, strict=False)
        if reason is not None:
            self.img_rejects[reason] += 1
            n = self.rejected_images
            self.get_logger().warning(f'image points rejected ({n} so far): {reason}: {text}',
                                      throttle_duration_sec=1.0)
            self.status.event(LEVEL_WARN)
            if not self.lockstep:
                return
            img: tuple[np.ndarray, int | None] = (self._nan_x, None)   # lockstep: the step's slot, not visible
        else:
            self.images_received += 1
            if has_frame:
                self._last_img_ns = stamp
            img = (x, stamp if has_frame else None)
        if self.lockstep:
            self._img_queue.append(img)
            self._update()
        else:
            self._latest_img = img

    # -- the update step ------------------------------------------------------------------------------------
    def _update(self) -> None:
        if self.lockstep:
            dt = self.core.cfg.control_period
            while self._js_queue and self._img_queue:
                stamp, q, v = self._js_queue.popleft()
                x, x_ns = self._img_queue.popleft()
                # times as the offline loop computes them: k * dt (captures happen at control steps)
                x_stamp = None if x_ns is None else round(x_ns / self.dt_ns) * dt
                self._cycle(stamp, round(stamp / self.dt_ns) * dt, q, v, x, x_stamp, publish_state=True)
            if not self._alarmed and max(len(self._js_queue), len(self._img_queue)) > QUEUE_ALARM:
                self._alarmed = True
                self.get_logger().error(f'lockstep: {len(self._js_queue)} joint states and {len(self._img_queue)} '
                                        'image messages waiting: one input has stopped')
        else:
            while self._js_queue:
                stamp, q, v = self._js_queue.popleft()
                if self._t0_ns is None:
                    self._t0_ns = stamp
                if self._js_timeout_ns:
                    age = time.time_ns() - stamp
                    if age > self._js_timeout_ns:
                        self._withhold('stale_joint_state', f'joint state {age * 1e-9:.3f} s old (> joint_state_'
                                       f"timeout = {self.values['joint_state_timeout']:g} s)")
                        continue
                every = int(self.values['state_publish_every'])
                x, x_ns = self._latest_img
                x_stamp = None if x_ns is None else (x_ns - self._t0_ns) * 1e-9
                self._cycle(stamp, (stamp - self._t0_ns) * 1e-9, q, v, x, x_stamp,
                            publish_state=self.steps % every == 0)

    def _withhold(self, reason: str, text: str) -> None:
        """No torque command for this step (the state does not advance); counted, logged, on the status."""
        self.withheld[reason] += 1
        self.last_withheld = WITHHELD_REASONS[reason]
        self._last_withheld_text = f'{reason}: {text}'
        n = sum(self.withheld.values())
        text = f'no torque command ({n} withheld so far): {self._last_withheld_text}'
        # two call sites: rclpy's throttled logging keys on the call site and refuses a change of severity
        if reason == 'stale_joint_state':
            self.get_logger().warning(text, throttle_duration_sec=1.0)
        else:
            self.get_logger().error(text, throttle_duration_sec=1.0)
        self.status.event(LEVEL_ERROR)

    def _cycle(self, stamp: int, t: float, q: np.ndarray, v: np.ndarray, x: np.ndarray, x_stamp: float | None,
               *, publish_state: bool) -> None:
        """One control cycle: parameters, core step (``x_stamp``: capture time of x, s), outputs."""
        if self._pending_cfg is not None:
            self.core.set_config(self._pending_cfg)
            self._pending_cfg = None
            self.get_logger().info('new gains applied')
        state = self.state
        try:
            tau, new_state, out = self.core.step(state, t, q, v, x, x_stamp)
        except (DscError, ArithmeticError, ValueError, RuntimeError, np.linalg.LinAlgError) as e:
            self._withhold('step_error', f'{type(e).__name__}: {e}')
            return
        if not (np.isfinite(tau).all() and np.isfinite(new_state.theta_hat).all()):
            self._withhold('non_finite_output', f'tau = {tau.tolist()}, theta_hat = {new_state.theta_hat.tolist()}')
            return
        self.cmd_pub.publish(self._cmd_writer.fill(tau))
        if publish_state:   # diagnostics: only serialized when someone listens
            if self.state_pub.get_subscription_count():
                age = 0.0 if self.lockstep else (time.time_ns() - stamp) * 1e-9
                if self.layout is None or self._state_writer is None:
                    self.layout = StateVector(x, state.theta_hat, out)
                    self._state_writer = NamedVectorWriter(self.layout.names)
                counters = (self.rejected_joint_states, self.rejected_images, self.withheld['stale_joint_state'],
                            sum(self.withheld.values()), self.last_withheld)
                self.state_pub.publish(self._state_writer.fill(stamp, self.layout.values(
                    t, x, state, new_state, out, counters, age)))
            if self.desired_pub.get_subscription_count():
                self.desired_pub.publish(self._desired_writer.fill(stamp, out.x_d))
        if self._path_every and self.steps % self._path_every == 0:
            self._ee_path.append(out.r[:2].tolist())
            self._image_path.append(x[:2].tolist())
        self.state = new_state
        self.last_output = out
        self._last_stamp = stamp
        self._last_x = x
        self.steps += 1

    # -- status ---------------------------------------------------------------------------------------------
    def _status(self) -> tuple[int, str, dict[str, Any]]:
        """Health for the status topic: withheld commands (ERROR), rejected inputs (WARN) since the last one."""
        rejected = self.rejected_joint_states + self.rejected_images
        withheld = sum(self.withheld.values())
        values: dict[str, Any] = {
            'mode': self.mode, 'commands_sent': self.steps, 'joint_states_received': self.joint_states_received,
            'joint_states_rejected': self.rejected_joint_states, 'images_received': self.images_received,
            'images_rejected': self.rejected_images, 'commands_withheld': withheld,
            'stale_joint_states': self.withheld['stale_joint_state']}
        values |= {f'joint_state.rejected.{k}': n for k, n in self.js_rejects.items()}
        values |= {f'image.rejected.{k}': n for k, n in self.img_rejects.items()}
        values |= {f'withheld.{k}': n for k, n in self.withheld.items()}
        values['last_withheld'] = self._last_withheld_text
        out = self.last_output
        if out is not None:
            values |= {'phase': out.phase.name.lower(), 'visible': out.visible}
        last_rejected, last_withheld = self._faults_at_status
        if withheld > last_withheld:
            level = LEVEL_ERROR
            text = f'{withheld - last_withheld} torque commands withheld: {self._last_withheld_text}'
        elif rejected > last_rejected:
            level, text = LEVEL_WARN, f'{rejected - last_rejected} input messages rejected'
        else:
            level, text = LEVEL_OK, 'ok'
        self._faults_at_status = (rejected, withheld)
        return level, text, values

    # -- markers (RViz / Foxglove) --------------------------------------------------------------------------
    def _setup_markers(self) -> None:
        """Static markers once (transient local); a timer for the path markers (see the module docstring)."""
        period = float(self.values['markers.period'])
        cfg = self.core.cfg
        self._path_every = 0 if period <= 0.0 else max(1, round(PATH_SAMPLE_PERIOD / cfg.control_period))
        npts = int(self.values['markers.path_points'])
        self._ee_path: deque[list[float]] = deque(maxlen=npts)
        self._image_path: deque[list[float]] = deque(maxlen=npts)
        self._last_stamp = 0
        self._last_x = self._nan_x
        self.markers_pub: Any = None
        self.path_pub: Any = None
        self.path_markers_published = 0
        if period <= 0.0:
            return
        self.markers_pub = self.create_publisher(MarkerArray, TOPIC_MARKERS, LATCHED_QOS)
        self.markers_pub.publish(static_markers(cfg, TimeMsg()))
        self.path_pub = self.create_publisher(MarkerArray, TOPIC_PATH_MARKERS, VIS_QOS)
        self._path_timer = self.create_timer(period, self._publish_path, clock=steady_clock())

    def _publish_path(self) -> None:
        """The path markers, only while someone subscribes and after the first step."""
        out = self.last_output
        if out is None or not self.path_pub.get_subscription_count():
            return
        self.path_pub.publish(path_markers(time_msg(self._last_stamp), list(self._ee_path), list(self._image_path),
                                           self._last_x.tolist(), out.x_d.tolist()))
        self.path_markers_published += 1


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the ``controller`` executable."""
    return run_node(ControllerNode, args, prog='controller')


if __name__ == '__main__':
    sys.exit(main())
