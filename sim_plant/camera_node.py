# mypy: allow-untyped-calls
"""The ``psd_camera`` node: the simulated PSD camera (:class:`sim_plant.camera.PsdCamera`) on the ROS 2 graph.

Topics
    subscribes ``/scara_plant/marker_position`` geometry_msgs/PointStamped (ground truth, base_link, m).
    publishes ``/psd_camera/image_points`` geometry_msgs/PoseArray: header.stamp = capture time of the frame,
    frame_id ``psd_image``; ``poses[i].position`` = (x_h, x_v, 0) of feature point i in V (float64),
    orientation w = 1; x = y = NaN: point i is not visible (explicit, never silence).
    QoS: :data:`dual_space_controller.ros.topics.LOOP_QOS`.

Modes (parameter ``mode``)
    ``lockstep``: exactly one PoseArray per marker message: ``update(t_k, r)``, ``latest(t_k)`` (as the offline
    loop does; t_k from the marker's stamp), the frame's values, or, if no frame is available yet (latency),
    NaN with the marker's stamp and an empty frame_id (there is no capture time). The marker subscription is
    created only once the image topic has ``wait_for_subscribers`` matched subscriptions, so the first frame
    is never lost.
    ``realtime``: frames are captured on a timer at ``frame_rate`` from the latest marker position (none yet:
    no frame), with the camera's seeded noise, and each frame is published individually when
    ``capture_time + latency`` is reached (a second timer at the frame rate, offset by the latency). Capturing
    starts once the image topic has its subscribers, as in lockstep (a recorder that matched 20 ms after the
    first frames lacked them: its bag was incomplete).

Faults
    A marker message with a NaN or inf coordinate, or (lockstep) a stamp before the previous one, is rejected
    and counted (lockstep: the frame of that step is published as "no frame" so that the one-message-per-step
    pairing holds); nothing a topic carries can raise out of a callback.
    Fault injection: ``fault.dropout_start`` / ``fault.dropout_duration`` (s) make the camera drop out over
    [start, start + duration) of camera time (lockstep: the marker's sim time; realtime: s since the node
    started). Lockstep: the frames of the window are published with their capture stamps and all-NaN values
    (not visible: lockstep needs one message per step); realtime: nothing is published in the window, so
    the controller sees the image age (its ``image_timeout``).
    Status on ``/psd_camera/status`` (diagnostic_msgs/DiagnosticArray): ``markers_received``,
    ``markers_rejected``, ``rejected.non_finite``, ``rejected.stamp_backwards``, ``frames_published``,
    ``frames_dropped`` (fault injection); level WARN while markers are rejected or during a dropout.

Parameters: :data:`sim_plant.params.CAMERA_PARAMS` (with descriptors) plus :data:`CAMERA_NODE_PARAMS`;
``noise_std``, ``latency`` and the ``fault.*`` window may change at run time (validated in the on-set
callback, applied at the next frame).

Run: ``psd_camera --ros-args --params-file config/psd_camera.yaml -p mode:=realtime``
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from geometry_msgs.msg import PointStamped, PoseArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter

from dual_space_controller.core.errors import MeasurementError
from dual_space_controller.ros import cdr
from dual_space_controller.ros.diagnostics import LEVEL_ERROR, LEVEL_OK, LEVEL_WARN, StatusReporter
from dual_space_controller.ros.messages import all_finite
from dual_space_controller.ros.params import (
    declare_params,
    parameter_updates,
)
from dual_space_controller.ros.peers import PublisherLock, another_run, missing_subscribers
from dual_space_controller.ros.polling import Input, PolledSubscription, WallLimit, destroy_inputs, run_node_loop
from dual_space_controller.ros.process import run_node, steady_clock
from dual_space_controller.ros.realtime import Histogram, RealtimeSetup, enter_for_node, record_arrival, summaries
from dual_space_controller.ros.topics import (
    FRAME_IMAGE,
    INPUT_QOS,
    LOOP_QOS,
    TOPIC_CAMERA_STATUS,
    TOPIC_IMAGE_POINTS,
    TOPIC_MARKER,
)
from sim_plant.camera import Frame, PsdCamera
from sim_plant.params import CAMERA_NODE_TABLE, CAMERA_PARAMS

NODE_TABLE = CAMERA_NODE_TABLE   #: every parameter of the node (plain data, see there)


class CameraNode(Node):
    """Adapter: marker position -> :class:`PsdCamera` -> image points."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__('psd_camera', **node_kwargs)
        self.values = declare_params(self, NODE_TABLE)
        self.camera = PsdCamera.from_params({k: self.values[k] for k in CAMERA_PARAMS.specs})
        self.mode: str = self.values['mode']
        self.lockstep = self.mode == 'lockstep'
        self._nan = np.full(2 * self.camera.m, math.nan)
        self._writer = cdr.ImagePointsWriter(self.camera.m, FRAME_IMAGE)
        self.image_pub = self.create_publisher(PoseArray, TOPIC_IMAGE_POINTS, LOOP_QOS)
        self.marker_sub: Any = None
        self._pending_updates: dict[str, Any] = {}
        self.frames_published = 0
        self.counts = {'markers_received': 0, 'rejected.non_finite': 0, 'rejected.stamp_backwards': 0,
                       'rejected.error': 0, 'rejected.malformed': 0, 'rejected.foreign_publisher': 0,
                       'frames_dropped': 0}
        self.marker_lock = PublisherLock(self, TOPIC_MARKER, str(self.values['peers.plant']))
        self.inputs: list[Input] = []
        self._alone_checks = 0
        self._next_alone = 0.0
        self.failure: str | None = None
        self.rt = RealtimeSetup()
        self.wall = WallLimit(float(self.values['max_wall_time']))
        self._last_marker_ns = -1            # lockstep: stamp of the last marker accepted
        # hops: the plant's publish -> this middleware -> taken; lockstep: taken -> the image message published
        self.hop_transport, self.hop_wait, self.hop_turn = (Histogram(10_000_000) for _ in range(3))
        self._rejected_at_status = 0
        self._dropout = (float(self.values['fault.dropout_start']), float(self.values['fault.dropout_duration']))
        self._in_dropout = False
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.status = StatusReporter(self, TOPIC_CAMERA_STATUS, 'psd_camera: markers and frames', 'sim_plant',
                                     self._status, float(self.values['status_period']))
        if self.lockstep:
            self._gate = self.create_timer(0.02, self._check_ready, clock=steady_clock())
            self._check_ready()
        else:
            self._r: np.ndarray | None = None        # latest marker position (m)
            self._t0_ns = time.time_ns()             # camera time 0 (system clock: the frames' stamps)
            self._t0_mono = time.monotonic_ns()      # the same instant on the loop's clock
            self._ticks = 0                          # frame ticks handled (captures at t = k / frame_rate)
            self._queue: deque[Frame] = deque()      # captured, waiting for capture_time + latency
            self.marker_sub = PolledSubscription(self, PointStamped, TOPIC_MARKER, INPUT_QOS)
            self.inputs = [Input(self.marker_sub, self._on_marker_rt, wakes=False)]
            self._capturing = False                  # until the image topic has its subscribers (_image_matched)
            self._gate = self.create_timer(0.02, self._check_ready, clock=steady_clock())
            self._enter_realtime()

    # -- process --------------------------------------------------------------------------------------------
    def _enter_realtime(self) -> None:
        self.rt = enter_for_node(self.values, self.get_logger())

    def destroy_node(self) -> None:
        """Release the polled subscriptions, then the node."""
        destroy_inputs(self.inputs)
        super().destroy_node()

    # -- the loop (ros/polling.run_loop): lockstep driven by the markers, realtime by the frame times ---------
    def next_deadline(self) -> int | None:
        """Realtime: the next frame tick or the next frame due for publication (monotonic ns)."""
        if self.lockstep:
            return None
        due = self._t0_mono + round(self._ticks * 1e9 / self.camera.frame_rate)
        if self._queue:
            due = min(due, self._t0_mono + round((self._queue[0].capture_time + self.camera.latency) * 1e9))
        return due

    def on_deadline(self, now: int) -> None:
        """Realtime: capture at a frame tick (the latest marker), publish the frames whose latency is over."""
        t = (now - self._t0_mono) * 1e-9
        tick = self._t0_mono + round(self._ticks * 1e9 / self.camera.frame_rate)
        if now >= tick:
            self._capture(t)
            self._ticks = int(t * self.camera.frame_rate) + 1    # a late loop skips the ticks it missed
        self._publish_due(t)

    def finished(self) -> bool:
        """A start-up failure, or ``max_wall_time`` reached."""
        if self.wall.check():
            self.get_logger().info(f'max_wall_time = {self.wall.seconds:g} s reached: stopping')
        if not self.lockstep and self._alone_checks < 30 and time.monotonic() > self._next_alone:
            self._alone_checks += 1            # realtime: look for another run during the first 3 s
            self._next_alone = time.monotonic() + 0.1
            self._check_alone()
        return self.failure is not None or self.wall.reached

    def _check_alone(self) -> bool:
        """Start-up: whether another node has this node's name (another run on the domain); sets the failure."""
        failure = another_run(self)
        if failure is not None:
            self.failure = failure
        return failure is not None

    def run(self, executor: Any) -> int:
        """Run the loop until shutdown, a start-up failure or ``max_wall_time``; the exit status."""
        return run_node_loop(executor, self, 'psd_camera')

    def close(self) -> None:
        """End of the process: the statistics file (published counts, faults)."""
        path = self.values['stats_file']
        if path:
            d = {'mode': self.mode, 'published': {TOPIC_IMAGE_POINTS: self.frames_published}, 'faults': self.counts,
                 'realtime': self.rt.as_dict(),
                 'hops_ms': summaries(marker_transport=self.hop_transport, marker_wait=self.hop_wait,
                                      marker_to_image_published=self.hop_turn)}
            try:
                Path(path).write_text(json.dumps(d, indent=1))
            except OSError as e:
                self.get_logger().error(f'stats_file = {path!r}: cannot write: {e}')

    # -- parameters -----------------------------------------------------------------------------------------
    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        updates, error = parameter_updates(NODE_TABLE, params)
        if error is not None:
            return SetParametersResult(successful=False, reason=error)
        self._pending_updates.update(updates)
        return SetParametersResult(successful=True)

    def _apply_pending_parameters(self) -> None:
        """Top of a frame: apply accepted run-time changes (noise_std, latency)."""
        if not self._pending_updates:
            return
        upd, self._pending_updates = self._pending_updates, {}
        if 'noise_std' in upd:
            self.camera.noise_std = upd['noise_std']
        if 'latency' in upd:
            self.camera.latency = upd['latency']
        self.values = self.values | upd
        self._dropout = (float(self.values['fault.dropout_start']), float(self.values['fault.dropout_duration']))

    # -- faults and status ----------------------------------------------------------------------------------
    def _dropped(self, t: float) -> bool:
        """Fault injection: whether camera time ``t`` (s) is inside the dropout window."""
        start, length = self._dropout
        inside = length > 0.0 and start <= t < start + length
        if inside != self._in_dropout:
            self._in_dropout = inside
            text = f'fault injection: camera dropout from t = {start:g} s for {length:g} s'
            self.get_logger().warning(text if inside else 'fault injection: dropout ended')
            if inside:
                self.status.event(LEVEL_WARN)
            else:
                self.status.publish()
        if inside:
            self.counts['frames_dropped'] += 1
        return inside

    def _marker(self, raw: bytes, info: dict[str, Any]) -> tuple[int, np.ndarray | None] | None:
        """(stamp ns, marker position (m) or None when rejected) of a message; None when not our plant's."""
        if not self.marker_lock.accept(info.get('publication_sequence_number')):
            self.counts['rejected.foreign_publisher'] += 1
            self.get_logger().warning(f'marker message from another publisher than {self.marker_lock.peer} '
                                      'refused', throttle_duration_sec=1.0)
            self.status.event(LEVEL_WARN)
            return None
        try:
            stamp, _, p = cdr.read_point(raw)
        except cdr.CdrError as e:
            self._reject('rejected.malformed', str(e))
            return 0, None
        if not all_finite(p):
            self._reject('rejected.non_finite', f'non-finite marker position {tuple(p.tolist())}')
            return stamp, None
        return stamp, p[:2].copy()

    def _reject(self, reason: str, text: str) -> None:
        self.counts[reason] += 1
        n = self._rejected()
        self.get_logger().warning(f'marker message rejected ({n} so far): {text}', throttle_duration_sec=1.0)
        self.status.event(LEVEL_WARN)

    def _rejected(self) -> int:
        return sum(n for k, n in self.counts.items() if k.startswith('rejected.'))

    def _status(self) -> tuple[int, str, dict[str, Any]]:
        rejected = self._rejected()
        values = {'mode': self.mode, 'frames_published': self.frames_published, 'markers_rejected': rejected,
                  **self.counts}
        values |= self.marker_lock.describe()
        values |= {f'realtime.{k}': v for k, v in self.rt.as_dict().items()}
        guard = self.rt.guard.tripped if self.rt.guard is not None else None
        if guard:
            level, text = LEVEL_ERROR, guard
        elif self._in_dropout:
            level, text = LEVEL_WARN, (f'fault injection: camera dropout from t = {self._dropout[0]:g} s for '
                                       f'{self._dropout[1]:g} s')
        elif rejected > self._rejected_at_status:
            level, text = LEVEL_WARN, f'{rejected} marker messages rejected'
        else:
            level, text = LEVEL_OK, 'ok'
        self._rejected_at_status = rejected
        return level, text, values

    # -- the start gate (both modes) and lockstep -----------------------------------------------------------
    def _image_matched(self) -> bool:
        v = self.values
        return (self.image_pub.get_subscription_count() >= int(v['wait_for_subscribers'])
                and not missing_subscribers(self, TOPIC_IMAGE_POINTS,
                                            [str(v['peers.controller']), *(str(x) for x in v['wait_for_nodes'])]))

    def _check_ready(self) -> None:
        """The start gate (a timer until it opens): the image topic's subscribers are there."""
        if not self.lockstep:                 # realtime: capture from now on
            if not self._capturing and self._image_matched():
                self._capturing = True
                self._gate.cancel()
                self.get_logger().info('realtime: image topic matched, capturing frames')
            return
        if self.marker_sub is not None or self._check_alone():
            return
        if self._image_matched():
            self.marker_sub = PolledSubscription(self, PointStamped, TOPIC_MARKER, LOOP_QOS)
            self.inputs = [Input(self.marker_sub, self._on_marker_lockstep, wakes=True)]
            self._gate.cancel()
            self.get_logger().info('lockstep: image topic matched, taking marker messages')

    def _on_marker_lockstep(self, raw: bytes, info: dict[str, Any]) -> None:
        """One image message per marker message (:meth:`_frame_lockstep`), with its hops."""
        taken = time.time_ns()
        data = self._frame_lockstep(raw, info)
        if data is None:
            return
        start = time.time_ns()            # the turn ends where the publish starts (the message's source stamp)
        self.image_pub.publish(data)
        self.frames_published += 1
        record_arrival(self.hop_transport, self.hop_wait, info, taken)
        self.hop_turn.add(start - taken)

    def _frame_lockstep(self, raw: bytes, info: dict[str, Any]) -> bytes | None:
        """The image message of one marker message; None for another publisher's marker (not a step of this run).

        The update step is this short chain: it only calls the core. A rejected marker still gets its message
        ("no frame", NaN), so the controller's pairing of the k-th joint state with the k-th image message holds.
        """
        self._apply_pending_parameters()
        got = self._marker(raw, info)
        if got is None:      # another publisher's: not a step of this run
            return None
        stamp, r = got
        frame = None
        if r is not None and stamp < self._last_marker_ns:
            self._reject('rejected.stamp_backwards', f'stamp {stamp} ns before the previous {self._last_marker_ns} ns')
            r = None
        if r is not None:
            self.counts['markers_received'] += 1
            self._last_marker_ns = stamp
            t = stamp * 1e-9
            try:
                self.camera.update(t, r)
                frame = self.camera.latest(t)
            except (MeasurementError, ArithmeticError, ValueError) as e:
                self._reject('rejected.error', str(e))
                frame = None
            if frame is not None and self._dropped(t):
                return self._writer.fill(round(frame.capture_time * 1e9), self._nan)
        if frame is None:
            return self._writer.fill(stamp, self._nan, no_frame=True)
        return self._writer.fill(round(frame.capture_time * 1e9), frame.values)

    # -- realtime -------------------------------------------------------------------------------------------
    def _on_marker_rt(self, raw: bytes, info: dict[str, Any]) -> None:
        record_arrival(self.hop_transport, self.hop_wait, info, time.time_ns())
        got = self._marker(raw, info)
        r = None if got is None else got[1]
        if r is not None:
            self.counts['markers_received'] += 1
            self._r = r

    def _capture(self, t: float) -> None:
        """Realtime: a frame at camera time ``t`` (s) from the latest marker position."""
        self._apply_pending_parameters()
        if self._r is None or not self._capturing:
            return
        cam = self.camera
        n0 = cam.frames_captured
        try:
            cam.update(t, self._r)
        except (MeasurementError, ArithmeticError, ValueError) as e:
            self._reject('rejected.error', str(e))
            return
        if cam.frames_captured == n0:
            return
        # The frame just captured (latest() at its own availability time pops it from the core's queue).
        frame = cam.latest(t + cam.latency)
        if frame is None or self._dropped(t):
            return
        self._queue.append(frame)

    def _publish_due(self, t: float) -> None:
        """Publish every queued frame whose capture time + latency has come (camera time ``t``, s)."""
        while self._queue and self._queue[0].capture_time + self.camera.latency <= t + 1e-6:
            f = self._queue.popleft()
            self.image_pub.publish(self._writer.fill(self._t0_ns + round(f.capture_time * 1e9), f.values))
            self.frames_published += 1


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the ``psd_camera`` executable."""
    return run_node(CameraNode, args, prog='psd_camera')


if __name__ == '__main__':
    sys.exit(main())
