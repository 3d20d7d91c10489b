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
    step, the desired image points every ``desired_publish_every``-th (default 10: x_d is in the state vector).

Start-up: the joint-state subscription is created only when the command topic has ``wait_for_subscribers``
matched subscriptions (and the state topic ``wait_for_state_subscribers``), so no command is lost.

The layout of ``/controller/controller_state`` (its index table) and its codec:
:mod:`~dual_space_controller.core.state_vector` (the node encodes with it, every reader decodes with it).

Parameters: :data:`~dual_space_controller.core.config.CONTROLLER_PARAMS` plus
:data:`~dual_space_controller.ros.tables.CONTROLLER_NODE_PARAMS`.
Only :data:`~dual_space_controller.core.config.RUNTIME_TUNABLE` are
writable; a change is validated with ``ControllerConfig.with_updates`` in the on-set callback (refused with
the ConfigError text otherwise) and applied with ``set_config`` at the top of the next control cycle.

Run: ``controller --ros-args --params-file config/controller.yaml -p mode:=realtime``
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from dual_space_controller.core.config import (
    CONTROLLER_PARAMS,
    RUNTIME_TUNABLE,
    ControllerConfig,
    build_config,
)
from dual_space_controller.core.controller import DualSpaceController, StepOutput
from dual_space_controller.core.errors import ConfigError, DscError
from dual_space_controller.core.state_vector import WITHHELD_REASONS, StateLayout
from dual_space_controller.ros import cdr
from dual_space_controller.ros.diagnostics import LEVEL_ERROR, LEVEL_OK, LEVEL_WARN, StatusReporter
from dual_space_controller.ros.markers import MarkerPublisher
from dual_space_controller.ros.messages import (
    IMAGE_REJECTS,
    JOINT_STATE_REJECTS,
    JointOrder,
    all_finite,
    check_image_points,
    period_ns,
)
from dual_space_controller.ros.params import declare_params, parameter_updates
from dual_space_controller.ros.peers import PublisherLock, another_run, missing_subscribers
from dual_space_controller.ros.polling import Input, PolledSubscription, WallLimit, destroy_inputs, run_node_loop
from dual_space_controller.ros.process import run_node, steady_clock
from dual_space_controller.ros.realtime import Histogram, RealtimeSetup, enter_for_node, record_arrival, summaries
from dual_space_controller.ros.tables import CONTROLLER_NODE_TABLE
from dual_space_controller.ros.topics import (
    DIAGNOSTICS_QOS,
    FRAME_IMAGE,
    INPUT_QOS,
    LOOP_DEPTH,
    LOOP_QOS,
    TOPIC_COMMANDS,
    TOPIC_CONTROLLER_STATE,
    TOPIC_CONTROLLER_STATUS,
    TOPIC_DESIRED_POINTS,
    TOPIC_IMAGE_POINTS,
    TOPIC_JOINT_STATES,
)

NODE_TABLE = CONTROLLER_NODE_TABLE   #: every parameter of the node (plain data, see there)

#: Lockstep: a queue this long means the other input stopped; the node logs an error (once).
QUEUE_ALARM = 10 * LOOP_DEPTH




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
        self.dt_ns = period_ns(cfg.control_period)
        self.order = JointOrder(cfg.values['joint_names'])
        self.state = self.core.initial_state()
        self.layout: StateLayout | None = None          # fixed at the first step
        self._nan_x = np.full(2 * cfg.m, math.nan)
        # input checks (ROS-only parameters, read-only)
        self._max_v = float(v['input_limits.joint_velocity'])
        self._max_x = float(v['input_limits.image'])
        self._js_timeout_ns = 0 if self.lockstep else round(float(v['joint_state_timeout']) * 1e9)
        self._lead_ns = 0 if self.lockstep else round(float(v['max_stamp_lead']) * 1e9)
        self._desired_every = 1 if self.lockstep else int(v['desired_publish_every'])

        # outputs: serialized with ros/cdr.py (the types are the standard ones)
        self._cmd_writer = cdr.CommandWriter(cfg.n)
        self._state_writer: cdr.NamedVectorWriter | None = None
        self._desired_writer = cdr.ImagePointsWriter(cfg.m, FRAME_IMAGE)
        self.cmd_pub = self.create_publisher(Float64MultiArray, TOPIC_COMMANDS, LOOP_QOS)
        self.state_pub = self.create_publisher(JointState, TOPIC_CONTROLLER_STATE, DIAGNOSTICS_QOS)
        self.desired_pub = self.create_publisher(PoseArray, TOPIC_DESIRED_POINTS, DIAGNOSTICS_QOS)
        self.published = {TOPIC_COMMANDS: 0, TOPIC_CONTROLLER_STATE: 0, TOPIC_DESIRED_POINTS: 0}
        # inputs: only from the configured peers' publishers (ros/peers.py)
        self.js_lock = PublisherLock(self, TOPIC_JOINT_STATES, str(v['peers.plant']))
        self.img_lock = PublisherLock(self, TOPIC_IMAGE_POINTS, str(v['peers.camera']))
        # the loop's inputs are polled by the node's own loop (ros/polling.py): realtime wakes on joint states only
        # and takes the images waiting then; lockstep wakes on both
        self.image_sub = PolledSubscription(self, PoseArray, TOPIC_IMAGE_POINTS,
                                            LOOP_QOS if self.lockstep else INPUT_QOS)
        self.js_sub: PolledSubscription | None = None
        self.inputs = [Input(self.image_sub, self._on_image, wakes=self.lockstep)]

        # inputs stored by the callbacks
        self._js_queue: deque[tuple[int, np.ndarray, np.ndarray, int]] = deque()   # stamp, q, v, arrival (ns)
        self._img_queue: deque[tuple[np.ndarray, int | None]] = deque()   # x (V), capture stamp (ns) or None
        self._latest_img: tuple[np.ndarray, int | None] = (self._nan_x, None)
        self._last_js_ns: int | None = None             # stamps of the last accepted joint state and frame
        self._last_img_ns: int | None = None
        self._t0_ns: int | None = None
        self._arrival = 0                               # monotonic ns when the input that completed the step came
        self.answered_ns = 0      # monotonic ns of the last command (polling.run_loop: the executor's turn after it)
        self._js_reader, self._img_reader = cdr.JointStateReader(), cdr.ImagePointsReader()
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
        # overruns (realtime): joint states not answered because a newer one was waiting, inputs older than a
        # period when their command went out
        self.overruns = {'unanswered_states': 0, 'late_inputs': 0}
        self.input_age = Histogram()                    # ns from the joint state's stamp to the command's publish
        # hops (system clock): per input, its publish -> this middleware -> taken; the step: the input that
        # completed it taken -> the command's publish starts; after: the command sent -> diagnostics done
        self.hop_transport, self.hop_wait, self.hop_img_transport, self.hop_img_wait, self.step_time, \
            self.hop_after, self.executor_turns = (Histogram(10_000_000) for _ in range(7))   # turns: run_loop's
        self._overruns_at_status = 0
        self.failure: str | None = None
        self.wall = WallLimit(float(self.values['max_wall_time']))
        self.rt = RealtimeSetup()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.status = StatusReporter(self, TOPIC_CONTROLLER_STATUS, 'controller: inputs and commands',
                                     'dual_space_controller', self._status, float(v['status_period']))
        self.markers = MarkerPublisher(self, self.core.cfg, float(v['markers.period']), int(v['markers.path_points']))
        if not self.lockstep:
            self._warm_up()
            self._enter_realtime()
        self._gate = self.create_timer(0.02, self._check_ready, clock=steady_clock())
        self._check_ready()

    def destroy_node(self) -> None:
        """Release the polled subscriptions, then the node."""
        destroy_inputs(self.inputs)
        super().destroy_node()

    # -- start-up -------------------------------------------------------------------------------------------
    def _warm_up(self, steps: int = 20) -> None:
        """Realtime: throwaway steps and encodings before the first joint state.

        The first calls cost milliseconds (first use of code paths, numpy and pinocchio caches, the state
        layout): measured 3.5, 1.1 and 0.9 ms for the first three steps of a run, each a period not answered
        in time. The core is a function of the state passed in (``self.state`` is not touched); nothing is
        published.
        """
        cfg = self.core.cfg
        state = self.core.initial_state()
        q, v = np.zeros(cfg.n), np.zeros(cfg.n)
        layout: StateLayout | None = None
        writer: cdr.NamedVectorWriter | None = None
        for k in range(steps):
            t = k * cfg.control_period
            try:
                tau, state, out = self.core.step(state, t, q, v, self._nan_x, None)
            except (DscError, ArithmeticError, ValueError, RuntimeError, np.linalg.LinAlgError):
                return          # the real steps report it
            self._cmd_writer.fill(tau)
            if layout is None or writer is None:
                layout = StateLayout.from_step(self._nan_x, state.theta_hat, out)
                writer = cdr.NamedVectorWriter(layout.names)
            writer.fill(0, layout.encode(t, self._nan_x, state, state, out, (0, 0, 0, 0, 0), 0.0))
            self._desired_writer.fill(0, out.x_d)

    def _enter_realtime(self) -> None:
        self.rt = enter_for_node(self.values, self.get_logger())

    def _check_ready(self) -> None:
        """Start-up gate: take joint states once the named peers (and ``wait_for_nodes``) have subscribed."""
        if self.js_sub is not None:
            return
        failure = another_run(self)
        if failure is not None:
            self.failure = failure
            self._gate.cancel()
            return
        v = self.values
        extra = [str(x) for x in v['wait_for_nodes']]
        if (self.cmd_pub.get_subscription_count() >= int(v['wait_for_subscribers'])
                and self.state_pub.get_subscription_count() >= int(v['wait_for_state_subscribers'])
                and not missing_subscribers(self, TOPIC_COMMANDS, [str(v['peers.plant']), *extra])
                and not missing_subscribers(self, TOPIC_CONTROLLER_STATE, extra)):
            self.js_sub = PolledSubscription(self, JointState, TOPIC_JOINT_STATES,
                                             LOOP_QOS if self.lockstep else INPUT_QOS)
            self.inputs = [*self.inputs, Input(self.js_sub, self._on_joint_state, wakes=True)]
            self._gate.cancel()
            self.get_logger().info(f'{self.mode}: command topic matched, taking joint states')

    # -- the loop (ros/polling.run_loop): driven by the joint states (and, in lockstep, the images) ------------
    def next_deadline(self) -> int | None:
        """No deadlines of its own: the controller answers its inputs."""
        return None

    def on_deadline(self, now: int) -> None:
        """Not used (no deadlines)."""

    def after_inputs(self) -> None:
        """Realtime: one control step on the newest valid joint state, after each take.

        Every message was checked (and a bad one counted) as it was taken -- a decode costs ~5-10 us, a step
        ~100 us; the older valid joint states were periods this controller could not answer in time (overruns).
        """
        if not self.lockstep and self._js_queue:
            self._update()

    def finished(self) -> bool:
        """A start-up failure, or ``max_wall_time`` reached."""
        if self.wall.check():
            self.get_logger().info(f'max_wall_time = {self.wall.seconds:g} s reached: stopping')
        return self.failure is not None or self.wall.reached

    def run(self, executor: Any) -> int:
        """Run the loop until shutdown, a start-up failure or ``max_wall_time``; the exit status."""
        return run_node_loop(executor, self, 'controller')

    def close(self) -> None:
        """End of the process: the statistics file (published counts, overruns, step times)."""
        path = self.values['stats_file']
        if not path:
            return
        import json
        from pathlib import Path

        d = {'mode': self.mode, 'steps': self.steps, 'published': self.published, 'overruns': self.overruns,
             'withheld': self.withheld, 'rejected_joint_states': self.js_rejects, 'rejected_images': self.img_rejects,
             'step_time_median_ms': self.step_time.percentile(50), 'step_time_p99_ms': self.step_time.percentile(99),
             'input_age_median_ms': self.input_age.percentile(50), 'input_age_p99_ms': self.input_age.percentile(99),
             'hops_ms': summaries(state_transport=self.hop_transport, state_wait=self.hop_wait,
                                  image_transport=self.hop_img_transport, image_wait=self.hop_img_wait,
                                  step=self.step_time, after_command=self.hop_after, executor_turn=self.executor_turns),
             'realtime': self.rt.as_dict()}
        try:
            Path(path).write_text(json.dumps(d, indent=1))
        except OSError as e:
            self.get_logger().error(f'stats_file = {path!r}: cannot write: {e}')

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

    def _reject_joint_state(self, reason: str, text: str) -> None:
        self.js_rejects[reason] += 1
        self.get_logger().warning(f'joint state rejected ({self.rejected_joint_states} so far): {reason}: {text}',
                                  throttle_duration_sec=1.0)
        self.status.event(LEVEL_WARN)

    def _on_joint_state(self, raw: bytes, info: dict[str, Any]) -> None:
        """Check it; lockstep: queue it; realtime: keep the newest valid one (stepped on in after_inputs)."""
        if not self.js_lock.accept(info.get('publication_sequence_number')):
            self._reject_joint_state('foreign_publisher', f'from another publisher than {self.js_lock.peer} '
                                     f'(publishers: {", ".join(self.js_lock.foreign) or "not yet known"})')
            return
        record_arrival(self.hop_transport, self.hop_wait, info, time.time_ns())
        self._take_joint_state(raw, time.monotonic_ns())

    def _take_joint_state(self, raw: bytes, t_arrival: int) -> None:
        try:
            msg = self._js_reader.read(raw)
        except cdr.CdrError as e:
            self._reject_joint_state('malformed', str(e))
            return
        q, v, reason, text = self.order.check(msg, self._max_v)
        stamp = msg.stamp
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
        if not self.lockstep and self._js_queue:
            self._js_queue.clear()                          # realtime: only the newest valid one is answered;
            self.overruns['unanswered_states'] += 1         # a newer one came before the loop could answer
        self._js_queue.append((stamp, q.copy(), v.copy(), t_arrival))
        if self.lockstep:
            self._arrival = t_arrival
            self._update()       # realtime: after the loop took every waiting input (after_inputs)

    def _on_image(self, raw: bytes, info: dict[str, Any]) -> None:
        """Check it; lockstep: queue it (one per step); realtime: the newest valid one is the image."""
        if not self.img_lock.accept(info.get('publication_sequence_number')):
            self.img_rejects['foreign_publisher'] += 1     # not our camera's: no lockstep slot either
            self.get_logger().warning(f'image points rejected ({self.rejected_images} so far): from another '
                                      f'publisher than {self.img_lock.peer}', throttle_duration_sec=1.0)
            self.status.event(LEVEL_WARN)
            return
        record_arrival(self.hop_img_transport, self.hop_img_wait, info, time.time_ns())
        if self.lockstep:
            self._arrival = time.monotonic_ns()
        self._take_image(raw)

    def _take_image(self, raw: bytes) -> None:
        try:
            stamp, frame, x = self._img_reader.read(raw)
            reason, text = check_image_points(x, self.core.cfg.m, self._max_x)
        except cdr.CdrError as e:
            stamp, frame, x = 0, '', self._nan_x
            reason, text = 'malformed', str(e)
        # an empty frame_id: the camera has no frame yet (no capture time); see sim_plant.camera_node
        has_frame = bool(frame)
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
                stamp, q, v, _ = self._js_queue.popleft()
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
                stamp, q, v, t_arrival = self._js_queue.popleft()
                self._arrival = t_arrival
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
                            publish_state=self.steps % every == 0,
                            publish_desired=self.steps % self._desired_every == 0)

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
               *, publish_state: bool, publish_desired: bool = True) -> None:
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
        if not all_finite(tau, new_state.theta_hat):
            self._withhold('non_finite_output', f'tau = {tau.tolist()}, theta_hat = {new_state.theta_hat.tolist()}')
            return
        command = self._cmd_writer.fill(tau)
        self.step_time.add(time.monotonic_ns() - self._arrival)   # up to the publish (its source stamp)
        self.cmd_pub.publish(command)                       # the command first, then the diagnostics
        t_command = self.answered_ns = time.monotonic_ns()
        self.published[TOPIC_COMMANDS] += 1
        age = 0.0
        if not self.lockstep:
            age_ns = time.time_ns() - stamp
            age = age_ns * 1e-9
            self.input_age.add(age_ns)
            if age_ns > self.dt_ns:
                self.overruns['late_inputs'] += 1
        if publish_state:   # diagnostics: only serialized when someone listens
            if self.state_pub.get_subscription_count():
                if self.layout is None or self._state_writer is None:
                    self.layout = StateLayout.from_step(x, state.theta_hat, out)
                    self._state_writer = cdr.NamedVectorWriter(self.layout.names)
                counters = (self.rejected_joint_states, self.rejected_images, self.withheld['stale_joint_state'],
                            sum(self.withheld.values()), self.last_withheld)      # state_vector.COUNTERS
                self.state_pub.publish(self._state_writer.fill(stamp, self.layout.encode(
                    t, x, state, new_state, out, counters, age)))
                self.published[TOPIC_CONTROLLER_STATE] += 1
            if publish_desired and self.desired_pub.get_subscription_count():
                self.desired_pub.publish(self._desired_writer.fill(stamp, out.x_d))
                self.published[TOPIC_DESIRED_POINTS] += 1
        self.markers.sample(self.steps, stamp, out, x)
        self.state = new_state
        self.last_output = out
        self.steps += 1
        self.hop_after.add(time.monotonic_ns() - t_command)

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
        values |= {f'overruns.{k}': n for k, n in self.overruns.items()}
        values['step_time_p99_ms'] = self.step_time.percentile(99)
        values['input_age_p99_ms'] = self.input_age.percentile(99)
        values |= self.js_lock.describe() | self.img_lock.describe()
        values |= {f'published.{t}': n for t, n in self.published.items()}
        values |= {f'realtime.{k}': v for k, v in self.rt.as_dict().items()}
        out = self.last_output
        if out is not None:
            values |= {'phase': out.phase.name.lower(), 'visible': out.visible}
        last_rejected, last_withheld = self._faults_at_status
        overruns = sum(self.overruns.values())
        guard = self.rt.guard.tripped if self.rt.guard is not None else None
        if withheld > last_withheld:
            level = LEVEL_ERROR
            text = f'{withheld - last_withheld} torque commands withheld: {self._last_withheld_text}'
        elif guard:
            level, text = LEVEL_ERROR, guard
        elif overruns > self._overruns_at_status:
            level, text = LEVEL_WARN, (f'{overruns - self._overruns_at_status} overruns (joint states not answered, '
                                       'inputs older than a period)')
        elif rejected > last_rejected:
            level, text = LEVEL_WARN, f'{rejected - last_rejected} input messages rejected'
        else:
            level, text = LEVEL_OK, 'ok'
        self._faults_at_status = (rejected, withheld)
        self._overruns_at_status = overruns
        return level, text, values


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the ``controller`` executable."""
    return run_node(ControllerNode, args, prog='controller')


if __name__ == '__main__':
    sys.exit(main())
