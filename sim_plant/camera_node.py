# mypy: allow-untyped-calls
"""The ``psd_camera`` node: the simulated PSD camera (:class:`sim_plant.camera.PsdCamera`) on the ROS 2 graph.

Topics
    subscribes ``/scara_plant/marker_position`` geometry_msgs/PointStamped (ground truth, base_link, m).
    publishes ``/psd_camera/image_points`` geometry_msgs/PoseArray: header.stamp = capture time of the frame,
    frame_id ``psd_image``; ``poses[i].position`` = (x_h, x_v, 0) of feature point i in V (float64),
    orientation w = 1; x = y = NaN: point i is not visible (explicit, never silence).
    QoS: :data:`dual_space_controller.ros_common.LOOP_QOS`.

Modes (parameter ``mode``)
    ``lockstep``: exactly one PoseArray per marker message: ``update(t_k, r)``, ``latest(t_k)`` (as the offline
    loop does; t_k from the marker's stamp), the frame's values, or, if no frame is available yet (latency),
    NaN with the marker's stamp and an empty frame_id (there is no capture time). The marker subscription is
    created only once the image topic has ``wait_for_subscribers`` matched subscriptions, so the first frame
    is never lost.
    ``realtime``: frames are captured on a timer at ``frame_rate`` from the latest marker position (none yet:
    no frame), with the camera's seeded noise, and each frame is published individually when
    ``capture_time + latency`` is reached (a second timer at the frame rate, offset by the latency).

Parameters: :data:`sim_plant.params.CAMERA_PARAMS` (with descriptors) plus :data:`CAMERA_NODE_PARAMS`;
``noise_std`` and ``latency`` may change at run time (validated in the on-set callback, applied at the next
frame).

Run: ``psd_camera --ros-args --params-file config/psd_camera.yaml -p mode:=realtime``
"""

from __future__ import annotations

import math
import sys
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
from geometry_msgs.msg import PointStamped, PoseArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter

from dual_space_controller.params import ParamSpec
from dual_space_controller.ros_common import (
    LOOP_QOS,
    TOPIC_IMAGE_POINTS,
    TOPIC_MARKER,
    ImagePointsWriter,
    combine_tables,
    declare_params,
    executor_spec,
    mode_spec,
    parameter_updates,
    point_values,
    priority_spec,
    run_node,
    set_realtime_priority,
    stamp_ns,
    steady_clock,
)
from sim_plant.camera import Frame, PsdCamera
from sim_plant.params import CAMERA_PARAMS

CAMERA_NODE_PARAMS = [
    mode_spec(),
    executor_spec(),
    priority_spec(),
    ParamSpec('wait_for_subscribers', 'integer', 1, 'lockstep: matched subscriptions the image topic must have '
              'before the camera takes marker messages', min=0, read_only=True),
]

NODE_TABLE = combine_tables('psd_camera', CAMERA_PARAMS, CAMERA_NODE_PARAMS)


class CameraNode(Node):
    """Adapter: marker position -> :class:`PsdCamera` -> image points."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__('psd_camera', **node_kwargs)
        self.values = declare_params(self, NODE_TABLE)
        self.camera = PsdCamera.from_params({k: self.values[k] for k in CAMERA_PARAMS.specs})
        self.mode: str = self.values['mode']
        self.lockstep = self.mode == 'lockstep'
        if self.lockstep:
            self.set_parameters([Parameter('use_sim_time', Parameter.Type.BOOL, True)])
        self._nan = np.full(2 * self.camera.m, math.nan)
        self._writer = ImagePointsWriter(self.camera.m)
        self.image_pub = self.create_publisher(PoseArray, TOPIC_IMAGE_POINTS, LOOP_QOS)
        self.marker_sub: Any = None
        self._pending_updates: dict[str, Any] = {}
        self.frames_published = 0
        self.add_on_set_parameters_callback(self._on_set_parameters)
        if self.lockstep:
            self._gate = self.create_timer(0.02, self._check_ready, clock=steady_clock())
            self._check_ready()
        else:
            self._r: np.ndarray | None = None        # latest marker position (m)
            self._t0_ns = self.get_clock().now().nanoseconds
            self._queue: deque[Frame] = deque()      # captured, waiting for capture_time + latency
            self.marker_sub = self.create_subscription(PointStamped, TOPIC_MARKER, self._on_marker_rt, LOOP_QOS)
            self._capture_timer = self.create_timer(1.0 / self.camera.frame_rate, self._capture)
            self._publish_timer: Any = None
            self._offset_timer: Any = None
            set_realtime_priority(int(self.values['realtime.priority']), self.get_logger())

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

    # -- lockstep -------------------------------------------------------------------------------------------
    def _check_ready(self) -> None:
        if self.marker_sub is not None:
            return
        if self.image_pub.get_subscription_count() >= int(self.values['wait_for_subscribers']):
            self.marker_sub = self.create_subscription(PointStamped, TOPIC_MARKER, self._on_marker_lockstep,
                                                       LOOP_QOS)
            self._gate.cancel()
            self.get_logger().info('lockstep: image topic matched, taking marker messages')

    def _on_marker_lockstep(self, msg: PointStamped) -> None:
        """One frame per marker message (the update step is this short chain: it only calls the core)."""
        self._apply_pending_parameters()
        stamp = stamp_ns(msg.header.stamp)
        t = stamp * 1e-9
        self.camera.update(t, point_values(msg))
        frame = self.camera.latest(t)
        if frame is None:
            self.image_pub.publish(self._writer.fill(stamp, self._nan, no_frame=True))
        else:
            self.image_pub.publish(self._writer.fill(round(frame.capture_time * 1e9), frame.values))
        self.frames_published += 1

    # -- realtime -------------------------------------------------------------------------------------------
    def _on_marker_rt(self, msg: PointStamped) -> None:
        self._r = point_values(msg)

    def _now(self) -> float:
        """Camera time (s since the node started)."""
        return (self.get_clock().now().nanoseconds - self._t0_ns) * 1e-9

    def _capture(self) -> None:
        self._apply_pending_parameters()
        if self._r is None:
            return
        cam = self.camera
        t = self._now()
        n0 = cam.frames_captured
        cam.update(t, self._r)
        if cam.frames_captured == n0:
            return
        # The frame just captured (latest() at its own availability time pops it from the core's queue).
        frame = cam.latest(t + cam.latency)
        if frame is None:
            return
        self._queue.append(frame)
        if cam.latency <= 0.0:
            self._publish_due()
        elif self._publish_timer is None and self._offset_timer is None:
            # publish ticks at capture + latency, one per frame period from then on
            self._offset_timer = self.create_timer(cam.latency, self._start_publish_timer)

    def _start_publish_timer(self) -> None:
        if self._offset_timer is not None:
            self._offset_timer.cancel()
            self.destroy_timer(self._offset_timer)
            self._offset_timer = None
        self._publish_timer = self.create_timer(1.0 / self.camera.frame_rate, self._publish_due)
        self._publish_due()

    def _publish_due(self) -> None:
        t = self._now()
        slack = 0.5 / self.camera.frame_rate   # ticks are on the frames' due times: half a period of jitter
        while self._queue and self._queue[0].capture_time + self.camera.latency <= t + slack:
            f = self._queue.popleft()
            self.image_pub.publish(self._writer.fill(self._t0_ns + round(f.capture_time * 1e9), f.values))
            self.frames_published += 1


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the ``psd_camera`` executable."""
    return run_node(CameraNode, args, prog='psd_camera')


if __name__ == '__main__':
    sys.exit(main())
