# mypy: allow-untyped-calls
"""The ``scara_plant`` node: the simulated SCARA (:class:`sim_plant.plant.ScaraPlant`) on the ROS 2 graph.

Topics
    subscribes ``/effort_controller/commands`` std_msgs/Float64MultiArray: one effort per joint (N m), in
    ``joint_names`` order (ros2_control JointGroupEffortController convention); a command of the wrong
    length or with a non-finite value is rejected and counted (the previous command stays).
    publishes ``/joint_states`` sensor_msgs/JointState: header.stamp = plant time t_k, ``name``,
    ``position`` (rad), ``velocity`` (rad/s), ``effort`` = the saturated torque applied over the period that
    ended at t_k (N m; always filled).
    publishes ``/scara_plant/marker_position`` geometry_msgs/PointStamped: ground-truth marker position
    (frame ``base_link``, m), same stamp as the joint state.
    publishes ``/clock`` rosgraph_msgs/Clock in lockstep mode: t_k = k * control_period as integer ns.
    publishes ``/scara_plant/status`` diagnostic_msgs/DiagnosticArray (:class:`~dual_space_controller.ros.
    StatusReporter`): level OK / ERROR (watchdog tripped) / WARN (commands rejected in the last period), the
    watchdog state, and the counters ``commands_received``, ``commands_rejected`` (total),
    ``rejected.non_finite``, ``rejected.wrong_length``, ``commands_saturated`` (accepted, clipped to
    ``torque_limit``), ``watchdog_trips``.
    QoS: :data:`dual_space_controller.ros.topics.LOOP_QOS` (clock: ``CLOCK_QOS``, status: ``STATUS_QOS``).

Faults
    Torque saturation: every command is clipped to +-``torque_limit`` (the joint state's ``effort`` is the
    clipped value); a command with a NaN or inf, or with a length other than the number of joints, is
    rejected and counted (the previous command stays, and a rejected command does not feed the watchdog).
    Command watchdog (realtime): when no valid command arrived for longer than ``watchdog.timeout`` after
    the first state published since the last command (a plant that was late itself, and published nothing
    the controller could answer, does not trip it), the motor torque is set to zero (safe torque off: the
    held command is dropped, ``effort`` reads 0) and ``watchdog.brake_damping`` acts on every joint as a
    viscous brake (dynamic braking; integrated with the dynamics, not a command), so a moving arm stops. The
    trip is logged once per episode and reported on the status topic at once (level ERROR); the next valid
    command ends the episode (logged with its length, level back to OK). In lockstep the plant never advances
    without a command (``step_timeout`` ends such a run), so the watchdog does not apply there.

Modes (parameter ``mode``)
    ``lockstep``: publish /clock, the joint state and the marker of step k, wait for the command, apply it
    with a zero-order hold over one period, advance. The torque of state k is applied over [t_k, t_k+1), as
    in :func:`dual_space_controller.tools.offline.run_offline`, so the run is bit-identical to the offline loop.
    With ``duration`` T > 0 the plant answers steps k = 0..K, K = round(T / dt) (the offline loop's
    steps), publishes the state K + 1 (whose ``effort`` is the last applied torque) and exits 0. A step that
    gets no command within ``step_timeout`` ends the node with status 1.
    ``realtime``: step on the wall clock every control_period: at each deadline the latest command is applied
    over the period that just ended (ZOH), then the new state is published, stamped with the deadline's
    system time. A deadline reached more than one period late integrates the skipped periods with the held
    command (the world does not wait) and publishes the latest state only. Loop statistics are logged at the
    end and written to ``stats_file`` as JSON if set: late and skipped periods; commands missing at a
    deadline (the previous state had no answer yet, so the hold kept an older torque); with
    ``realtime.measure_latency``, the state-to-command latency from publishing state k to receiving the answer
    to k at the plant. Commands carry no stamp (the ros2_control convention), so the answer is recognized by
    the ``/controller/controller_state`` message the controller publishes right after each command, whose
    stamp is that of the state answered: the latency is taken at the last command arrival before that echo.

Start-up
    The plant starts stepping only when ``/joint_states`` and the marker topic each have at least
    ``wait_for_subscribers`` matched subscriptions (and the command topic a publisher), so the first state
    is not lost; after ``wait_timeout`` s without them it exits with status 1.

Parameters: :data:`sim_plant.params.PLANT_PARAMS` (with descriptors) plus :data:`PLANT_NODE_PARAMS`.
``integrator_substeps``, ``torque_limit``, ``viscous_friction``, ``initial_position`` and
``initial_velocity`` may change at run time: a change is validated by building the new plant in the on-set
callback (rejected with the reason otherwise) and takes effect at the top of the next step.

Run: ``scara_plant --ros-args --params-file config/scara_plant.yaml -p mode:=lockstep -p duration:=3.0``
"""

from __future__ import annotations

import json
import struct
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import Executor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from dual_space_controller.core.errors import ConfigError, MeasurementError
from dual_space_controller.ros.diagnostics import LEVEL_ERROR, LEVEL_OK, LEVEL_WARN, StatusReporter
from dual_space_controller.ros.messages import JointStateWriter, PointWriter, command_values, period_ns, time_msg
from dual_space_controller.ros.params import (
    declare_params,
    parameter_updates,
)
from dual_space_controller.ros.process import run_node, set_realtime_priority, spin_once_guarded
from dual_space_controller.ros.topics import (
    CLOCK_QOS,
    LATEST_QOS,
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

NODE_TABLE = PLANT_NODE_TABLE   #: every parameter of the node (plain data, see there)

#: How late ``spin_once(timeout)`` returns when nothing arrives (measured on this machine: 0.1-0.2 ms).
_SPIN_OVERSHOOT_NS = 250_000


class LoopStats:
    """Real-time loop statistics: lateness per period, skipped periods, state-to-command latency (ns)."""

    def __init__(self, late_threshold_ns: int) -> None:
        self.late_threshold_ns = late_threshold_ns
        self.periods = 0             #: deadlines handled (steps published)
        self.skipped = 0             #: periods integrated without publishing (loop more than a period late)
        self.late = 0                #: periods whose step started later than the threshold
        self.missing_commands = 0    #: deadlines at which the previous state had no command yet
        self.lateness_ns: list[int] = []
        self.latency_ns: list[int] = []

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (times in ms)."""
        lat = np.array(self.latency_ns, dtype=np.float64) * 1e-6
        late = np.array(self.lateness_ns, dtype=np.float64) * 1e-6
        scheduled = self.periods + self.skipped
        missed = self.late + self.skipped

        def pct(a: np.ndarray, q: float) -> float | None:
            return float(np.percentile(a, q)) if a.size else None

        return {
            'periods': self.periods, 'skipped_periods': self.skipped, 'late_periods': self.late,
            'late_threshold_ms': self.late_threshold_ns * 1e-6,
            'missed_share': missed / scheduled if scheduled else None,
            'missing_commands': self.missing_commands,
            'missing_command_share': self.missing_commands / self.periods if self.periods else None,
            'latency_samples': int(lat.size),
            'latency_median_ms': pct(lat, 50), 'latency_p99_ms': pct(lat, 99), 'latency_max_ms': pct(lat, 100),
            'lateness_median_ms': pct(late, 50), 'lateness_p99_ms': pct(late, 99),
        }


class PlantNode(Node):
    """Adapter: commands -> :class:`ScaraPlant` -> joint states, marker, clock."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__('scara_plant', **node_kwargs)
        self.values = declare_params(self, NODE_TABLE)
        self.plant = ScaraPlant.from_params(self._plant_values(self.values))
        v = self.values
        self.mode: str = v['mode']
        self.lockstep = self.mode == 'lockstep'
        self.dt = float(v['control_period'])
        self.dt_ns = period_ns(self.dt)
        self.duration = float(v['duration'])
        #: lockstep: index of the last step the plant answers (round(T / dt), as the offline loop); -1: no end
        self.last_k = round(self.duration / self.dt) if self.duration > 0 else -1
        self.names = list(self.plant.joint_names)
        self.stats = LoopStats(round(v['realtime.late_threshold'] * 1e9))

        self.js_pub = self.create_publisher(JointState, TOPIC_JOINT_STATES, LOOP_QOS)
        self.marker_pub = self.create_publisher(PointStamped, TOPIC_MARKER, LOOP_QOS)
        self.clock_pub = self.create_publisher(Clock, TOPIC_CLOCK, CLOCK_QOS) if self.lockstep else None
        self._writers = (JointStateWriter(self.names), PointWriter())
        self.cmd_sub = self.create_subscription(Float64MultiArray, TOPIC_COMMANDS, self._on_command,
                                                LOOP_QOS if self.lockstep else LATEST_QOS)

        # inputs stored by the callback, consumed by the update step
        self._command = np.zeros(self.plant.n)   # N m, the held command (ZOH)
        self._new_command: np.ndarray | None = None
        self.rejected_commands = 0
        self.counts = {'commands_received': 0, 'rejected.non_finite': 0, 'rejected.wrong_length': 0,
                       'commands_saturated': 0, 'watchdog_trips': 0}
        self._pending_plant: tuple[ScaraPlant, ScaraPlant | None] | None = None
        # watchdog (realtime): the plant with the brake, swapped in while tripped (built once, here)
        self._watchdog_ns = round(float(v['watchdog.timeout']) * 1e9)
        self._normal = self.plant
        self._braked = self._braked_plant(self._plant_values(v))
        self.tripped = False
        self._trip_mono = 0              # monotonic ns of the trip
        self._last_cmd_mono = 0          # monotonic ns of the last valid command
        self._waiting_since = 0          # monotonic ns of the first state published after it (0: none yet)
        self._rejected_at_status = 0     # commands rejected when the status was last published
        self._zero = np.zeros(self.plant.n)
        self.k = 0                       # index of the state last published
        self.started = False
        self.done = False
        self.failure: str | None = None
        # realtime: perf_counter_ns of each published state k, until the controller's echo of k arrives
        self._pub_times: dict[int, int] = {}
        self._last_cmd_ns = 0            # perf_counter_ns of the last command arrival
        self._cmd_since_pub = False      # a command arrived since the last publication
        self._stamp0 = 0
        self.echo_sub: Any = None
        if not self.lockstep and v['realtime.measure_latency']:
            self.echo_sub = self.create_subscription(JointState, TOPIC_CONTROLLER_STATE, self._on_echo, LOOP_QOS,
                                                     raw=True)
        self._last_cmd_time = 0.0
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.status = StatusReporter(self, TOPIC_PLANT_STATUS, 'scara_plant: commands and watchdog', 'sim_plant',
                                     self._status, float(v['status_period']))

    @staticmethod
    def _plant_values(values: dict[str, Any]) -> dict[str, Any]:
        return {k: values[k] for k in PLANT_PARAMS.specs}

    def _braked_plant(self, plant_values: dict[str, Any]) -> ScaraPlant | None:
        """The same plant with ``watchdog.brake_damping`` added to its viscous friction (None: no brake)."""
        b = float(self.values['watchdog.brake_damping'])
        if b <= 0.0:
            return None
        friction = [f + b for f in plant_values['viscous_friction']]
        return ScaraPlant.from_params(plant_values | {'viscous_friction': friction})

    # -- status ---------------------------------------------------------------------------------------------
    def _status(self) -> tuple[int, str, dict[str, Any]]:
        """Health for the status topic: the watchdog first, then rejected commands since the last status."""
        c = self.counts
        rejected = c['rejected.non_finite'] + c['rejected.wrong_length']
        values: dict[str, Any] = {'mode': self.mode, 'steps': self.k, 'commands_received': c['commands_received'],
                                  'commands_rejected': rejected, **c}
        values['watchdog'] = ('inactive (lockstep)' if self.lockstep or self._watchdog_ns == 0
                              else 'tripped' if self.tripped else 'ok')
        values['watchdog.timeout'] = self._watchdog_ns * 1e-9
        if self.tripped:
            level, text = LEVEL_ERROR, (f'watchdog: no valid command for more than {self._watchdog_ns * 1e-9:g} s: '
                                        'zero torque, brake on')
        elif rejected > self._rejected_at_status:
            level, text = LEVEL_WARN, f'{rejected} commands rejected (NaN, inf or wrong length)'
        else:
            level, text = LEVEL_OK, 'ok'
        self._rejected_at_status = rejected
        return level, text, values

    # -- callbacks: store, then let the update step run ----------------------------------------------------
    def _on_command(self, msg: Float64MultiArray) -> None:
        tau = command_values(msg)
        n = self.plant.n
        if tau.shape != (n,) or not np.isfinite(tau).all():
            reason = 'rejected.wrong_length' if tau.shape != (n,) else 'rejected.non_finite'
            self.counts[reason] += 1
            self.rejected_commands += 1
            self.get_logger().warning(f'command rejected ({self.rejected_commands} so far): need {n} finite '
                                      f'efforts (N m), got {tau.tolist()[:8]}', throttle_duration_sec=1.0)
            self.status.event(LEVEL_WARN)
            return
        self.counts['commands_received'] += 1
        if np.any(np.abs(tau) > self.plant.torque_limit):
            self.counts['commands_saturated'] += 1
        self._new_command = tau
        if self.lockstep:
            self._lockstep_update()
        else:
            self._cmd_since_pub = True
            self._last_cmd_ns = time.perf_counter_ns()
            self._last_cmd_mono = time.monotonic_ns()
            self._waiting_since = 0

    def _on_echo(self, raw: bytes) -> None:
        """Realtime latency probe: the controller_state the controller publishes right after each command.

        Commands carry no stamp (ros2_control convention); controller_state's header carries the stamp of the
        joint state answered. Only its stamp is read from the CDR bytes (after the 4-byte encapsulation).
        """
        t_recv = time.perf_counter_ns()
        sec, nsec = struct.unpack_from('<iI', raw, 4)
        k = (sec * 1_000_000_000 + nsec - self._stamp0) // self.dt_ns
        t_pub = self._pub_times.pop(k, None)
        if t_pub is not None:
            # the command was published just before its echo: its arrival is the last command arrival
            t_cmd = self._last_cmd_ns if self._last_cmd_ns > t_pub else t_recv
            self.stats.latency_ns.append(t_cmd - t_pub)

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        updates, error = parameter_updates(NODE_TABLE, params)
        if error is not None:
            return SetParametersResult(successful=False, reason=error)
        plant_updates = {k: v for k, v in updates.items() if k in PLANT_PARAMS}
        if not plant_updates:
            return SetParametersResult(successful=True)
        try:
            values = PLANT_PARAMS.validate(self._plant_values(self.values) | plant_updates)
            candidate = (ScaraPlant.from_params(values), self._braked_plant(values))
        except ConfigError as e:
            return SetParametersResult(successful=False, reason=str(e))
        self.values = self.values | plant_updates
        self._pending_plant = candidate
        return SetParametersResult(successful=True)

    # -- the update step ------------------------------------------------------------------------------------
    def _apply_pending_parameters(self) -> None:
        """Top of a step: swap in a plant built from changed parameters, keeping the state."""
        pending = self._pending_plant
        if pending is None:
            return
        self._pending_plant = None
        self._normal, self._braked = pending
        self._swap(self._braked if self.tripped and self._braked is not None else self._normal)
        self.get_logger().info('plant parameters changed')

    def _swap(self, new: ScaraPlant) -> None:
        """Make ``new`` the active plant, with the state of the current one."""
        old = self.plant
        if new is old:
            return
        new.reset(old.q, old.v, old.t)
        new.applied_effort = old.applied_effort
        self.plant = new

    def _advance(self, tau: np.ndarray) -> None:
        """Apply ``tau`` over one period (ZOH) and move to the next step."""
        self._apply_pending_parameters()
        try:
            self.plant.step(tau)
        except MeasurementError as e:   # not reachable with the checks in _on_command; kept as a guard
            self.rejected_commands += 1
            self.get_logger().error(f'step {self.k}: {e}')
            self.plant.step(self._command)
        else:
            self._command = tau
        self.k += 1

    def _publish_state(self, stamp: int) -> None:
        p = self.plant
        js, mk = self._writers
        # the marker first: it starts the longest chain (camera -> image -> controller); /clock last (only
        # logs and timers of the sim-time nodes use it, not the computation)
        self.marker_pub.publish(mk.fill(stamp, p.marker_position_3d()))
        self.js_pub.publish(js.fill(stamp, p.q, p.v, p.applied_effort))
        if self.clock_pub is not None:
            self.clock_pub.publish(Clock(clock=time_msg(stamp)))

    def _lockstep_update(self) -> None:
        if not self.started or self.done or self._new_command is None:
            return
        tau, self._new_command = self._new_command, None
        self._advance(tau)
        self._last_cmd_time = time.monotonic()
        self._publish_state(self.k * self.dt_ns)
        if self.last_k >= 0 and self.k > self.last_k:
            self.done = True

    # -- main loop ------------------------------------------------------------------------------------------
    def ready(self) -> bool:
        """Every consumer of the first state is matched (see the module docstring)."""
        n = int(self.values['wait_for_subscribers'])
        return (self.js_pub.get_subscription_count() >= n and self.marker_pub.get_subscription_count() >= n
                and (n == 0 or self.cmd_sub.get_publisher_count() >= 1))

    def _wait_ready(self, executor: Executor) -> bool:
        deadline = time.monotonic() + float(self.values['wait_timeout'])
        while executor.context.ok() and not self.ready():
            if time.monotonic() > deadline:
                self.failure = (f"no complete graph after wait_timeout = {self.values['wait_timeout']} s: "
                                f'{TOPIC_JOINT_STATES} has {self.js_pub.get_subscription_count()} and '
                                f'{TOPIC_MARKER} {self.marker_pub.get_subscription_count()} matched '
                                f"subscriptions (need {self.values['wait_for_subscribers']}), "
                                f'{TOPIC_COMMANDS} {self.cmd_sub.get_publisher_count()} publishers')
                return False
            spin_once_guarded(executor, 0.02)
        return executor.context.ok()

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
            set_realtime_priority(int(self.values['realtime.priority']), self.get_logger())
        status = self._run_lockstep(executor) if self.lockstep else self._run_realtime(executor)
        c = self.counts
        if self.rejected_commands or c['watchdog_trips']:
            self.get_logger().warning(f"{self.rejected_commands} commands rejected ({c['rejected.non_finite']} "
                                      f"non-finite, {c['rejected.wrong_length']} of the wrong length), "
                                      f"{c['watchdog_trips']} watchdog trips")
        if executor.context.ok():
            self.status.publish()
        return status

    def _run_lockstep(self, executor: Executor) -> int:
        self.started = True
        self._last_cmd_time = t0 = time.monotonic()
        self._publish_state(0)
        timeout = float(self.values['step_timeout'])
        ctx = executor.context
        while ctx.ok() and not self.done:
            spin_once_guarded(executor, 0.1)
            if timeout > 0 and time.monotonic() - self._last_cmd_time > timeout and not self.done:
                self.failure = f'no command for step {self.k} (t = {self.k * self.dt:.6f} s) within ' \
                               f'step_timeout = {timeout} s'
                self.get_logger().error(self.failure)
                print(f'scara_plant: error: {self.failure}', file=sys.stderr, flush=True)
                return 1
        if self.done:
            wall = time.monotonic() - t0
            d = {'steps': self.k, 'wall_s': wall, 'steps_per_second': self.k / wall if wall > 0 else None}
            self.get_logger().info(f'lockstep run finished: {self.k} steps to t = {self.k * self.dt:.6f} s in '
                                   f'{wall:.3f} s ({self.k / wall:.0f} steps/s)')
            self._write_stats(d)
        return 0

    def _run_realtime(self, executor: Executor) -> int:
        """Deadline loop on the monotonic clock; see the module docstring."""
        shared = len(executor.get_nodes()) > 1   # in-process: never sleep, the other nodes need the executor
        window_ns = round(float(self.values['realtime.spin_window']) * 1e9)
        dt_ns = self.dt_ns
        stats = self.stats
        ctx = executor.context
        clock = self.get_clock()
        end_k = round(self.duration / self.dt) if self.duration > 0 else -1
        t0 = time.monotonic_ns()
        stamp0 = self._stamp0 = clock.now().nanoseconds
        k = 0
        self.started = True
        self._last_cmd_mono = t0            # the watchdog is armed from the first state published
        while ctx.ok():
            deadline = t0 + k * dt_ns
            while True:   # wait for the deadline, serving callbacks
                remaining = deadline - time.monotonic_ns()
                if remaining <= 0:
                    break
                if shared or remaining <= window_ns:
                    spin_once_guarded(executor, 0.0)
                elif remaining > window_ns + _SPIN_OVERSHOOT_NS:
                    # block in the executor (a command wakes it at once); its timeout overshoots by ~0.2 ms
                    spin_once_guarded(executor, (remaining - window_ns - _SPIN_OVERSHOOT_NS) * 1e-9)
                else:
                    time.sleep((remaining - window_ns) * 1e-9)
                if not ctx.ok():
                    return 0
            now = time.monotonic_ns()
            if k > 0:
                if not self._cmd_since_pub:
                    stats.missing_commands += 1
                behind = (now - deadline) // dt_ns     # whole periods the loop is late: integrate them silently
                self._step_realtime()
                for _ in range(int(behind)):
                    self._step_realtime()
                stats.skipped += int(behind)
                k += int(behind)
                deadline = t0 + k * dt_ns
                late = now - deadline
                stats.lateness_ns.append(late)
                if late > stats.late_threshold_ns:
                    stats.late += 1
            stats.periods += 1
            self._cmd_since_pub = False
            if self.echo_sub is not None:
                self._pub_times[k] = time.perf_counter_ns()
                self._pub_times.pop(k - 200, None)    # never answered: forget it
            self._publish_state(stamp0 + k * dt_ns)
            if not self._waiting_since:
                self._waiting_since = time.monotonic_ns()
            if end_k >= 0 and k >= end_k:
                break
            k += 1
        self.k = k
        self._report_stats()
        return 0

    def _step_realtime(self) -> None:
        """One period at a deadline: the newest valid command, or the held one, or zero after the watchdog."""
        now = time.monotonic_ns()
        if self._new_command is not None:
            tau, self._new_command = self._new_command, None
            if self.tripped:
                self._end_trip(now)
        else:
            tau = self._command
            waiting = self._waiting_since
            if self._watchdog_ns and not self.tripped and waiting and now - waiting > self._watchdog_ns:
                self._trip(now)
            if self.tripped:
                tau = self._zero
        self._advance(tau)

    def _trip(self, now: int) -> None:
        """Watchdog: zero torque (the held command is dropped), the brake on; reported once per episode."""
        self.tripped = True
        self._trip_mono = now
        self.counts['watchdog_trips'] += 1
        self._command = self._zero
        if self._braked is not None:
            self._swap(self._braked)
        age = (now - self._waiting_since) * 1e-9
        text = (f'watchdog: no valid command for {age:.3f} s after a published state (> watchdog.timeout = '
                f'{self._watchdog_ns * 1e-9:g} s; last command {(now - self._last_cmd_mono) * 1e-9:.3f} s ago) '
                f"at t = {self.plant.t:.3f} s: zero torque, brake {self.values['watchdog.brake_damping']:g} N m s/rad")
        self.get_logger().error(text)
        self.status.event(LEVEL_ERROR)

    def _end_trip(self, now: int) -> None:
        self.tripped = False
        self._swap(self._normal)
        text = f'watchdog: commands resumed after {(now - self._trip_mono) * 1e-9:.3f} s without torque'
        self.get_logger().info(text)
        self.status.publish()

    def _report_stats(self) -> None:
        d = self.stats.as_dict()
        self.get_logger().info('realtime loop: ' + ', '.join(f'{k} = {v}' for k, v in d.items()))
        self._write_stats(d)

    def _write_stats(self, d: dict[str, Any]) -> None:
        path = self.values['stats_file']
        if path:
            try:
                Path(path).write_text(json.dumps({'mode': self.mode} | d | {'faults': self.counts}, indent=1))
            except OSError as e:
                self.get_logger().error(f'stats_file = {path!r}: cannot write: {e}')


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the ``scara_plant`` executable."""
    return run_node(PlantNode, args, prog='scara_plant')


if __name__ == '__main__':
    sys.exit(main())
