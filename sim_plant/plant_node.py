# mypy: allow-untyped-calls
"""The ``scara_plant`` node: the simulated SCARA (:class:`sim_plant.plant.ScaraPlant`) on the ROS 2 graph.

Topics (messages are read and written as serialized CDR with :mod:`dual_space_controller.ros.cdr`; the types
are the standard ones)
    subscribes ``/effort_controller/commands`` std_msgs/Float64MultiArray: one effort per joint (N m), in
    ``joint_names`` order (ros2_control JointGroupEffortController convention). Accepted only from the publisher
    of ``peers.controller`` (:class:`~dual_space_controller.ros.peers.PublisherLock`); a command of another
    publisher, of the wrong length, with a non-finite value or that does not decode is rejected and counted (the
    previous command stays).
    publishes ``/joint_states`` sensor_msgs/JointState: header.stamp = plant time t_k, ``name``,
    ``position`` (rad), ``velocity`` (rad/s), ``effort`` = the torque applied over the period that ended at t_k
    (N m; 0 while braking).
    publishes ``/scara_plant/marker_position`` geometry_msgs/PointStamped: ground-truth marker position
    (frame ``base_link``, m), same stamp as the joint state.
    publishes ``/clock`` rosgraph_msgs/Clock in lockstep mode: t_k = k * control_period as integer ns.
    publishes ``/scara_plant/status`` diagnostic_msgs/DiagnosticArray: level OK / WARN (commands rejected in the
    last period) / ERROR (the supervisor brakes, or the CPU guard dropped SCHED_FIFO), the supervisor's state, the
    counters ``commands_received``, ``rejected.*``, ``commands_saturated`` (accepted, clipped to ``torque_limit``),
    ``trips.<rule>``, and the published counts.

Safety (:mod:`sim_plant.supervisor`, ROS-free)
    Every command is clipped to +-``torque_limit``, which may not exceed the URDF's effort limits. The supervisor
    brakes (zero motor torque and ``watchdog.brake_damping`` as a viscous brake, integrated with the dynamics) on
    a command watchdog (realtime), a joint speed above the URDF velocity limit, commands saturated for longer
    than ``supervisor.saturation_time`` (realtime), or a non-finite integrated state (the last finite position is
    restored with zero velocity: the process never dies of it). Each trip and its end are logged once and
    reported on the status topic at once. The plant's physics and safety parameters are read-only.

Modes (parameter ``mode``)
    ``lockstep``: publish /clock, the joint state and the marker of step k, wait for the command, apply it
    with a zero-order hold over one period, advance. The torque of state k is applied over [t_k, t_k+1), as
    in :func:`dual_space_controller.tools.offline.run_offline`, so the run is bit-identical to the offline loop.
    With ``duration`` T > 0 the plant answers steps k = 0..K, K = round(T / dt) (the offline loop's
    steps), publishes the state K + 1 (whose ``effort`` is the last applied torque) and exits 0. A step that
    gets no command within ``step_timeout`` ends the node with status 1.
    ``realtime``: a deadline loop on the monotonic clock: at each deadline the latest command is applied over
    the period that just ended (ZOH), then the new state is published, stamped with the deadline's system time.
    Between deadlines the loop **blocks**: in the executor (a command wakes it) until ``realtime.wake_margin``
    before the deadline, then in a sleep to the deadline; it never polls. A deadline reached more than one period
    late integrates the skipped periods with the held command (the world does not wait) and publishes the latest
    state only. Loop statistics (constant memory, :class:`~dual_space_controller.ros.realtime.Histogram`) are
    logged at the end and written to ``stats_file``: late and skipped periods; commands missing at a deadline
    (the previous state had no answer yet); with ``realtime.measure_latency``, the state-to-command latency from
    publishing state k to receiving the answer to k. Commands carry no stamp (the ros2_control convention), so
    the answer is recognized by the ``/controller/controller_state`` message the controller publishes right after
    each command, whose stamp is that of the state answered.

Start-up
    The plant starts stepping only when ``/joint_states`` has a subscription of ``peers.controller``, the marker
    topic one of ``peers.camera``, every node of ``wait_for_nodes`` has subscribed to both, each has at least
    ``wait_for_subscribers`` subscriptions, and the command topic has a publisher of ``peers.controller``; a
    tool that merely listens (``ros2 topic echo``) does not start the loop. After ``wait_timeout`` s without
    them, or when another node named ``/scara_plant`` is on the domain (another run), it exits with status 1.

Parameters: :data:`sim_plant.params.PLANT_NODE_TABLE` (plain data, with descriptors); all read-only.

Run: ``scara_plant --ros-args --params-file config/scara_plant.yaml -p mode:=lockstep -p duration:=3.0``
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from geometry_msgs.msg import PointStamped
from rclpy.executors import Executor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from dual_space_controller.core.errors import ConfigError, MeasurementError
from dual_space_controller.ros import cdr, realtime
from dual_space_controller.ros.diagnostics import LEVEL_ERROR, LEVEL_OK, LEVEL_WARN, StatusReporter
from dual_space_controller.ros.messages import all_finite, period_ns
from dual_space_controller.ros.params import declare_params
from dual_space_controller.ros.peers import PublisherLock, another_run, missing_subscribers
from dual_space_controller.ros.polling import Input, PolledSubscription, WallLimit, destroy_inputs, run_loop
from dual_space_controller.ros.process import run_node, running, spin_once_guarded
from dual_space_controller.ros.realtime import Histogram, LoopStats, RealtimeSetup, enter_for_node
from dual_space_controller.ros.topics import (
    CLOCK_QOS,
    FRAME_BASE,
    INPUT_QOS,
    LOOP_QOS,
    TOPIC_CLOCK,
    TOPIC_COMMANDS,
    TOPIC_CONTROLLER_STATE,
    TOPIC_JOINT_STATES,
    TOPIC_MARKER,
    TOPIC_PLANT_STATUS,
)
from sim_plant.params import PLANT_NODE_TABLE, PLANT_PARAMS
from sim_plant.plant import ScaraPlant
from sim_plant.supervisor import RULES, Supervisor, SupervisorConfig

NODE_TABLE = PLANT_NODE_TABLE   #: every parameter of the node (plain data, see there)

#: Skipped periods are integrated in RK4 steps of up to this many control periods (4 ms at 1 kHz: the arm's
#: fastest time constant under the torque limits is far longer).
CATCH_UP_STEP = 4

#: Reasons a command is rejected, counted as ``rejected.<reason>``.
COMMAND_REJECTS = ('wrong_length', 'non_finite', 'malformed', 'foreign_publisher')


class PlantNode(Node):
    """Adapter: commands -> :class:`ScaraPlant` -> joint states, marker, clock."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__('scara_plant', **node_kwargs)
        self.values = v = declare_params(self, NODE_TABLE)
        plant_values = self._plant_values(v)
        self.plant = ScaraPlant.from_params(plant_values)
        self._check_limits(self.plant)
        self.mode: str = v['mode']
        self.lockstep = self.mode == 'lockstep'
        self.dt = float(v['control_period'])
        self.dt_ns = period_ns(self.dt)
        self.duration = float(v['duration'])
        #: lockstep: index of the last step the plant answers (round(T / dt), as the offline loop); -1: no end
        self.last_k = round(self.duration / self.dt) if self.duration > 0 else -1
        self.names = list(self.plant.joint_names)
        self.n = self.plant.n
        self.stats = LoopStats(round(v['realtime.late_threshold'] * 1e9))
        # hops of the loop: realtime: deadline -> state published; both modes: the controller's publish -> this
        # middleware -> taken; lockstep: the command taken -> the marker's publish (the plant's turn: its step; the
        # marker goes first, see _publish_state) -> the joint state's publish
        self.hop_publish, self.hop_command, self.hop_command_wait, self.hop_turn, self.hop_marker_state = (
            Histogram(10_000_000) for _ in range(5))

        self.js_pub = self.create_publisher(JointState, TOPIC_JOINT_STATES, LOOP_QOS)
        self.marker_pub = self.create_publisher(PointStamped, TOPIC_MARKER, LOOP_QOS)
        self.clock_pub = self.create_publisher(Clock, TOPIC_CLOCK, CLOCK_QOS) if self.lockstep else None
        self._js_writer = cdr.JointStateWriter(self.names)
        self._marker_writer = cdr.PointWriter(FRAME_BASE)
        self.published = {TOPIC_JOINT_STATES: 0, TOPIC_MARKER: 0, TOPIC_CLOCK: 0}
        self.cmd_lock = PublisherLock(self, TOPIC_COMMANDS, str(v['peers.controller']))
        # the loop's inputs are polled by the node's own loop (ros/polling.py), not served by the executor
        self.cmd_sub = PolledSubscription(self, Float64MultiArray, TOPIC_COMMANDS,
                                          LOOP_QOS if self.lockstep else INPUT_QOS)
        self.inputs = [Input(self.cmd_sub, self._on_command, wakes=self.lockstep)]

        # inputs stored by the callback, consumed by the update step
        self._command = np.zeros(self.n)        # N m, the held command (ZOH)
        self._new_command: np.ndarray | None = None
        self.counts = {'commands_received': 0, 'commands_saturated': 0,
                       **{f'rejected.{r}': 0 for r in COMMAND_REJECTS}}
        self._rejected_at_status = 0
        # safety: the supervisor and the braked plant (built once, here)
        self._normal = self.plant
        self._braked = self._braked_plant(plant_values)
        self.supervisor = Supervisor(SupervisorConfig(
            watchdog_ns=round(float(v['watchdog.timeout']) * 1e9),
            velocity_limit=tuple(float(x) for x in self.plant.model.velocityLimit),
            saturation_ns=round(float(v['supervisor.saturation_time']) * 1e9),
            hold_ns=round(float(v['supervisor.hold_time']) * 1e9),
            resume_fraction=float(v['supervisor.resume_fraction']),
            realtime=not self.lockstep))
        self._zero = np.zeros(self.n)
        self.k = 0                       # index of the state last published
        self.started = False
        self.done = False
        self.failure: str | None = None
        # realtime: system time (ns) each state k was published, until the controller's echo of k arrives
        self._pub_times: dict[int, int] = {}
        self._cmds: list[tuple[int, int]] = []   # (controller's publish time, arrival time) of recent commands
        self._cmd_since_pub = False      # a command arrived since the last publication
        self._stamp0 = 0
        self._t0 = 0
        self._rt_k = 0                   # realtime: index of the next deadline
        self.echo_sub: PolledSubscription | None = None
        if not self.lockstep and v['realtime.measure_latency']:
            self.echo_sub = PolledSubscription(self, JointState, TOPIC_CONTROLLER_STATE, INPUT_QOS)
            self.inputs.append(Input(self.echo_sub, self._on_echo, wakes=False, deferred=True))
        self._last_cmd_time = 0.0
        self.rt = RealtimeSetup()
        self.wall = WallLimit(float(self.values['max_wall_time']))
        self.status = StatusReporter(self, TOPIC_PLANT_STATUS, 'scara_plant: commands and safety', 'sim_plant',
                                     self._status, float(v['status_period']))

    @staticmethod
    def _plant_values(values: dict[str, Any]) -> dict[str, Any]:
        return {k: values[k] for k in PLANT_PARAMS.specs}

    @staticmethod
    def _check_limits(plant: ScaraPlant) -> None:
        """The torque limit may not exceed the URDF's effort limits (the drive's rating)."""
        urdf = np.asarray(plant.model.effortLimit, dtype=np.float64)
        lim = np.asarray(plant.torque_limit, dtype=np.float64)
        if urdf.shape == lim.shape and (urdf > 0).all() and (lim > urdf).any():
            raise ConfigError('torque_limit', lim.tolist(), f'must not exceed the URDF effort limits {urdf.tolist()} '
                              'N m')

    def _braked_plant(self, plant_values: dict[str, Any]) -> ScaraPlant | None:
        """The same plant with ``watchdog.brake_damping`` added to its viscous friction (None: no brake)."""
        b = float(self.values['watchdog.brake_damping'])
        if b <= 0.0:
            return None
        friction = [f + b for f in plant_values['viscous_friction']]
        return ScaraPlant.from_params(plant_values | {'viscous_friction': friction})

    def destroy_node(self) -> None:
        """Release the polled subscriptions, then the node."""
        destroy_inputs(self.inputs)
        super().destroy_node()

    # -- status ---------------------------------------------------------------------------------------------
    def _rejected(self) -> int:
        return sum(self.counts[f'rejected.{r}'] for r in COMMAND_REJECTS)

    def _status(self) -> tuple[int, str, dict[str, Any]]:
        """Health for the status topic: braking first, then the CPU guard, then rejected commands."""
        rejected = self._rejected()
        sup = self.supervisor
        values: dict[str, Any] = {'mode': self.mode, 'steps': self.k, 'commands_rejected': rejected, **self.counts}
        values |= {f'trips.{r}': n for r, n in sup.trips.items()}
        values['supervisor'] = sup.active or 'ok'
        values['watchdog.timeout'] = sup.cfg.watchdog_ns * 1e-9
        values |= {f'published.{t}': n for t, n in self.published.items()}
        values |= self.cmd_lock.describe()
        values |= {f'realtime.{k}': v for k, v in self.rt.as_dict().items()}
        if sup.active is not None:
            level, text = LEVEL_ERROR, f'{sup.active}: zero torque, brake on'
        elif self.rt.guard is not None and self.rt.guard.tripped:
            level, text = LEVEL_ERROR, self.rt.guard.tripped
        elif rejected > self._rejected_at_status:
            level, text = LEVEL_WARN, f'{rejected - self._rejected_at_status} commands rejected'
        else:
            level, text = LEVEL_OK, 'ok'
        self._rejected_at_status = rejected
        return level, text, values

    def _reject(self, reason: str, text: str) -> None:
        self.counts[f'rejected.{reason}'] += 1
        self.get_logger().warning(f'command rejected ({self._rejected()} so far): {reason}: {text}',
                                  throttle_duration_sec=1.0)
        self.status.event(LEVEL_WARN)

    # -- callbacks: store, then let the update step run ----------------------------------------------------
    def _on_command(self, raw: bytes, info: dict[str, Any]) -> None:
        taken = time.time_ns()
        try:
            tau = cdr.read_command(raw)
        except cdr.CdrError as e:
            self._reject('malformed', str(e))
            return
        if tau.shape != (self.n,):
            self._reject('wrong_length', f'need {self.n} efforts (N m), got {tau.shape[0]}')
            return
        if not all_finite(tau):
            self._reject('non_finite', f'efforts {tau.tolist()}')
            return
        if not self.cmd_lock.accept(info.get('publication_sequence_number')):
            self._reject('foreign_publisher', f'a command from another publisher than {self.cmd_lock.peer} '
                         f'(publishers: {", ".join(self.cmd_lock.foreign) or "not yet known"})')
            return
        self.counts['commands_received'] += 1
        saturated = any(abs(e) > lim for e, lim in zip(tau.tolist(), self.plant.torque_limit.tolist(), strict=True))
        if saturated:
            self.counts['commands_saturated'] += 1
        self._new_command = tau.copy()
        realtime.record_arrival(self.hop_command, self.hop_command_wait, info, taken)
        if self.lockstep:
            if (published := self._lockstep_update()) is not None:
                self.hop_turn.add(published[0] - taken)
                self.hop_marker_state.add(published[1] - published[0])
        else:
            self._cmd_since_pub = True
            self.supervisor.command(time.monotonic_ns(), saturated)
            if self.echo_sub is not None:
                self._cmds.append((int(info.get('source_timestamp') or 0), int(info.get('received_timestamp') or 0)))
                del self._cmds[:-64]

    def _on_echo(self, raw: bytes, info: dict[str, Any]) -> None:
        """Realtime latency probe: the controller_state the controller publishes right after each command.

        Commands carry no stamp (ros2_control's convention); the controller_state published right after each
        command carries the stamp of the state answered. Its command is the last one the controller published
        before it (by the publishers' source timestamps); the latency is that command's arrival in this node's
        subscription (rmw's received_timestamp, so it does not depend on when this loop takes it) minus the
        system time the state was published.
        """
        try:
            stamp = cdr.read_stamp(raw)
        except cdr.CdrError:
            return
        k = (stamp - self._stamp0) // self.dt_ns
        t_pub = self._pub_times.pop(k, None)
        if t_pub is None:
            return
        sent = int(info.get('source_timestamp') or 0)
        arrival = max((rcv for src, rcv in self._cmds if src <= sent), default=0, key=lambda r: r)
        if arrival and arrival >= t_pub:
            self.stats.answer(k, arrival - t_pub, arrival > self._stamp0 + (k + 1) * self.dt_ns,
                              t_pub + self._t0 - self._stamp0)     # the publication on the monotonic clock

    # -- the update step ------------------------------------------------------------------------------------
    def _swap(self, new: ScaraPlant) -> None:
        """Make ``new`` the active plant, with the state of the current one."""
        old = self.plant
        if new is old:
            return
        new.reset(old.q, old.v, old.t)
        new.applied_effort = old.applied_effort
        self.plant = new

    def _advance(self, tau: np.ndarray, periods: int = 1) -> None:
        """Apply ``tau`` over ``periods`` periods (ZOH; one RK4 step when more than one).

        A non-finite result restores the last finite position with zero velocity (reported to the supervisor).
        """
        p = self.plant
        q0, t0 = p.q, p.t          # step() replaces the arrays, it does not write into them
        try:
            if periods == 1:
                p.step(tau)
            else:
                p.step(tau, dt=periods * self.dt, substeps=1)
            finite = all_finite(p.q, p.v)
        except (MeasurementError, ArithmeticError, ValueError):
            finite = False
        if not finite:
            p.reset(q0, np.zeros(self.n), t0 + periods * self.dt)
            p.applied_effort = np.zeros(self.n)
            self.supervisor.report_non_finite()
        self.k += periods

    def _supervise(self, now: int) -> bool:
        """Ask the supervisor (see sim_plant.supervisor); swap the braked plant in or out; True: brake."""
        brake, event = self.supervisor.decide(now, self.plant.v)
        if event is not None:
            if event.cleared:
                self._swap(self._normal)
                self.get_logger().info(event.text)
                self.status.publish()
            else:
                self._command = self._zero
                if self._braked is not None:
                    self._swap(self._braked)
                self.get_logger().error(f'{event.text} (t = {self.plant.t:.3f} s)')
                self.status.event(LEVEL_ERROR)
        return brake

    def _publish_state(self, stamp: int) -> tuple[int, int]:
        """Marker, joint state, /clock of ``stamp``; the system ns their publishes began (where the hops end)."""
        p = self.plant
        # the marker first: it starts the longest chain (camera -> image -> controller); /clock last (only
        # logs and timers of the sim-time nodes use it, not the computation)
        marker = self._marker_writer.fill(stamp, p.marker_position_3d())
        t_marker = time.time_ns()
        self.marker_pub.publish(marker)
        state = self._js_writer.fill(stamp, p.q, p.v, p.applied_effort)
        t_state = time.time_ns()
        self.js_pub.publish(state)
        self.published[TOPIC_MARKER] += 1
        self.published[TOPIC_JOINT_STATES] += 1
        if self.clock_pub is not None:
            self.clock_pub.publish(cdr.clock_message(stamp))
            self.published[TOPIC_CLOCK] += 1
        return t_marker, t_state

    def _lockstep_update(self) -> tuple[int, int] | None:
        """Step k, publish state k + 1: :meth:`_publish_state`'s times; None when there is nothing to step."""
        if not self.started or self.done or self._new_command is None:
            return None
        tau, self._new_command = self._new_command, None
        brake = self._supervise(self.k * self.dt_ns)   # lockstep: the supervisor's clock is sim time
        self._command = self._zero if brake else tau
        self._advance(self._command)
        self._last_cmd_time = time.monotonic()
        published = self._publish_state(self.k * self.dt_ns)
        if self.last_k >= 0 and self.k > self.last_k:
            self.done = True
        return published

    # -- start-up ------------------------------------------------------------------------------------------
    def _missing(self) -> list[str]:
        """What the graph still lacks before the first step (empty: ready); see the module docstring."""
        v = self.values
        n = int(v['wait_for_subscribers'])
        ctrl, cam = str(v['peers.controller']), str(v['peers.camera'])
        extra = [str(x) for x in v['wait_for_nodes']]
        out = [f'{name} on {topic}' for topic, names in ((TOPIC_JOINT_STATES, [ctrl, *extra]),
                                                         (TOPIC_MARKER, [cam, *extra]))
               for name in missing_subscribers(self, topic, names)]
        if self.js_pub.get_subscription_count() < n or self.marker_pub.get_subscription_count() < n:
            out.append(f'{n} subscriptions on {TOPIC_JOINT_STATES} and {TOPIC_MARKER} (have '
                       f'{self.js_pub.get_subscription_count()} and {self.marker_pub.get_subscription_count()})')
        if ctrl:
            self.cmd_lock.look(force=True)
            if not self.cmd_lock.peer_publishers:
                out.append(f'a publisher of {ctrl} on {TOPIC_COMMANDS}')
        elif n and self.cmd_sub.get_publisher_count() < 1:
            out.append(f'a publisher on {TOPIC_COMMANDS}')
        return out

    def _wait_ready(self, executor: Executor) -> bool:
        deadline = time.monotonic() + float(self.values['wait_timeout'])
        next_check = 0.0
        while running(executor.context):
            now = time.monotonic()
            if now >= next_check:
                next_check = now + 0.05
                failure = another_run(self)
                if failure is not None:
                    self.failure = failure
                    return False
                missing = self._missing()
                if not missing:
                    return True
                if now > deadline:
                    self.failure = (f"no complete graph after wait_timeout = {self.values['wait_timeout']} s: "
                                    f"waiting for {'; '.join(missing)}")
                    return False
            spin_once_guarded(executor, 0.02)
        return False

    def run(self, executor: Executor) -> int:
        """Wait for the graph, then step until ``duration`` (or shutdown); the exit status."""
        if not self._wait_ready(executor):
            if self.failure:
                self.get_logger().error(self.failure)
                print(f'scara_plant: error: {self.failure}', file=sys.stderr, flush=True)
                return 1
            return 0
        self.get_logger().info(f'{self.mode}: stepping at dt = {self.dt} s'
                               + (f' for {self.duration} s' if self.duration > 0 else ''))
        if not self.lockstep:
            self._enter_realtime()
        try:
            status = self._run_lockstep(executor) if self.lockstep else self._run_realtime(executor)
        finally:
            self.rt.stop()
        c = self.counts
        trips = sum(self.supervisor.trips.values())
        if self._rejected() or trips:
            by_reason = ', '.join(f'{r}: {c["rejected." + r]}' for r in COMMAND_REJECTS)
            self.get_logger().warning(f'{self._rejected()} commands rejected ({by_reason}), '
                                      f'{trips} supervisor trips ({self.supervisor.trips})')
        if executor.context.ok():
            self.status.publish()
        return status

    def _enter_realtime(self) -> None:
        self.rt = enter_for_node(self.values, self.get_logger())

    # -- the loop (driven by ros/polling.run_loop, with the other loop nodes of this process) ------------------
    def next_deadline(self) -> int | None:
        """Realtime: the next period's deadline (monotonic ns); lockstep: None (driven by the commands)."""
        if self.lockstep or self.done or not self.started:
            return None
        return self._t0 + self._rt_k * self.dt_ns

    def finished(self) -> bool:
        """The run is over (duration reached, or a failure)."""
        return self.done or self.failure is not None

    def _loop_nodes(self, executor: Executor) -> list[Any]:
        """This node first, then the other loop nodes of the executor (in-process: they share the loop)."""
        others = [n for n in executor.get_nodes() if n is not self and hasattr(n, 'inputs')]
        return [self, *others]

    def _idle(self) -> bool:
        """Checked once a loop pass: lockstep step timeout and the wall-clock limit."""
        if self.lockstep:
            timeout = float(self.values['step_timeout'])
            if timeout > 0 and time.monotonic() - self._last_cmd_time > timeout and not self.done:
                self.failure = f'no command for step {self.k} (t = {self.k * self.dt:.6f} s) within ' \
                               f'step_timeout = {timeout} s'
                return True
        if self.wall.check():
            self.get_logger().error(f"max_wall_time = {self.values['max_wall_time']} s reached at step {self.k}")
            self.done = True
            return True
        return False

    def _run_lockstep(self, executor: Executor) -> int:
        self.started = True
        self._last_cmd_time = t0 = time.monotonic()
        self._publish_state(0)
        run_loop(executor, self._loop_nodes(executor), idle=self._idle)
        if self.failure is not None:
            self.get_logger().error(self.failure)
            print(f'scara_plant: error: {self.failure}', file=sys.stderr, flush=True)
            return 1
        if self.done and self.last_k >= 0 and self.k > self.last_k:
            wall = time.monotonic() - t0
            d = {'steps': self.k, 'wall_s': wall, 'steps_per_second': self.k / wall if wall > 0 else None,
                 'hops_ms': realtime.summaries(
                     command_transport=self.hop_command, command_wait=self.hop_command_wait,
                     command_to_marker_published=self.hop_turn, marker_to_state_published=self.hop_marker_state)}
            self.get_logger().info(f'lockstep run finished: {self.k} steps to t = {self.k * self.dt:.6f} s in '
                                   f'{wall:.3f} s ({self.k / wall:.0f} steps/s)')
            self._write_stats(d)
        return 0

    def _run_realtime(self, executor: Executor) -> int:
        """Deadline loop on the monotonic clock (see the module docstring): blocks between deadlines."""
        self._end_k = round(self.duration / self.dt) if self.duration > 0 else -1
        self._t0 = time.monotonic_ns()
        self._stamp0 = time.time_ns()
        self._rt_k = 0
        self.started = True
        self.supervisor.start(self._t0)
        try:
            run_loop(executor, self._loop_nodes(executor), idle=self._idle,
                     margin_ns=round(float(self.values['realtime.wake_margin']) * 1e9))
        finally:              # also when stopped by SIGINT (a run without duration): the stats of what ran
            self._report_stats()
        return 0

    def on_deadline(self, now: int) -> None:
        """Realtime, at the deadline of period k: integrate the period(s) that ended, publish state k."""
        stats, dt_ns = self.stats, self.dt_ns
        k = self._rt_k
        deadline = self._t0 + k * dt_ns
        if k > 0:
            if not self._cmd_since_pub:
                stats.missing_commands += 1
            behind = int((now - deadline) // dt_ns)   # whole periods the loop is late: integrate them silently
            self._step_realtime(now)
            if behind:
                self._catch_up(now, behind)
            stats.deadline(k, deadline, now, behind, dt_ns)
            k += behind
        stats.periods += 1
        self._cmd_since_pub = False
        if self.echo_sub is not None:
            self._pub_times[k] = time.time_ns()
            self._pub_times.pop(k - 200, None)    # never answered: forget it
        self._publish_state(self._stamp0 + k * dt_ns)
        published = time.monotonic_ns()
        self.hop_publish.add(published - deadline)
        self.supervisor.published(published)
        self.k = k
        if self._end_k >= 0 and k >= self._end_k:
            self.done = True
        self._rt_k = k + 1

    def _catch_up(self, now: int, periods: int) -> None:
        """The world did not wait: ``periods`` skipped periods under the held command.

        In RK4 steps of at most :data:`CATCH_UP_STEP` periods, so a late plant does not fall further behind
        integrating its backlog.
        """
        brake = self._supervise(now)
        tau = self._zero if brake else self._command
        while periods > 0:
            n = min(periods, CATCH_UP_STEP)
            self._advance(tau, n)
            periods -= n

    def _step_realtime(self, now: int) -> None:
        """One period at a deadline: the newest valid command, or the held one, or zero while braking."""
        if self._new_command is not None:
            self._command, self._new_command = self._new_command, None
        brake = self._supervise(now)
        self._advance(self._zero if brake else self._command)

    def _report_stats(self) -> None:
        d = self.stats.as_dict()
        d['hops_ms'] = realtime.summaries(deadline_to_state_published=self.hop_publish,
                                          command_transport=self.hop_command, command_wait=self.hop_command_wait)
        self.get_logger().info('realtime loop: ' + ', '.join(f'{k} = {v}' for k, v in d.items() if k != 'events')
                               + f", events = {len(d['events'])} (stats_file)")
        self._write_stats(d)

    def _write_stats(self, d: dict[str, Any]) -> None:
        path = self.values['stats_file']
        if path:
            out = {'mode': self.mode} | d | {'faults': self.counts, 'trips': self.supervisor.trips,
                                             'published': self.published, 'realtime': self.rt.as_dict()}
            try:
                Path(path).write_text(json.dumps(out, indent=1))
            except OSError as e:
                self.get_logger().error(f'stats_file = {path!r}: cannot write: {e}')


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the ``scara_plant`` executable."""
    return run_node(PlantNode, args, prog='scara_plant')


if __name__ == '__main__':
    sys.exit(main())


__all__ = ['COMMAND_REJECTS', 'RULES', 'PlantNode', 'main']
