"""visualization_msgs markers of a run, for RViz and Foxglove: construction (no rclpy) and the controller's publisher.

Two frames:

- ``base_link`` (the robot's base, m): the camera's field of view on the plane (the image region's boundary
  mapped through the controller's camera calibration), the Cartesian region, the desired path (x_d mapped
  the same way) and the end effector's path (from the controller's kinematics).
- ``psd_image`` (the image plane, x = x_h, y = x_v, in V drawn as m): the image region (field of view), the
  desired image path, the measured image path, and the current x and x_d.

Namespaces: ``fov``, ``cartesian_region``, ``desired_path``, ``ee_path`` (base_link); ``image_region``,
``desired_image_path``, ``image_path``, ``image_point``, ``desired_image_point`` (psd_image).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

BASE_FRAME = 'base_link'
IMAGE_FRAME = 'psd_image'

_COLORS = {
    'fov': (1.0, 0.2, 0.2, 0.9), 'cartesian_region': (0.1, 0.7, 0.1, 0.9), 'desired_path': (0.8, 0.1, 0.8, 0.8),
    'ee_path': (0.1, 0.3, 1.0, 1.0), 'image_region': (1.0, 0.2, 0.2, 0.9),
    'desired_image_path': (0.8, 0.1, 0.8, 0.8), 'image_path': (0.1, 0.3, 1.0, 1.0),
    'image_point': (0.1, 0.3, 1.0, 1.0), 'desired_image_point': (0.8, 0.1, 0.8, 1.0),
}


def _marker(ns: str, frame: str, stamp: Any, kind: int, points: Iterable[Sequence[float]], *, width: float,
            mid: int = 0) -> Any:
    from geometry_msgs.msg import Point
    from visualization_msgs.msg import Marker

    m = Marker()
    m.header.frame_id = frame
    m.header.stamp = stamp
    m.ns = ns
    m.id = mid
    m.type = kind
    m.action = Marker.ADD
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = width
    m.color.r, m.color.g, m.color.b, m.color.a = _COLORS[ns]
    m.frame_locked = True
    m.points = [Point(x=float(p[0]), y=float(p[1]), z=0.0) for p in points]
    return m


def _rectangle(lo: Sequence[float], hi: Sequence[float], n: int = 1) -> list[list[float]]:
    s = np.linspace(0.0, 1.0, n + 1)
    (x0, y0), (x1, y1) = lo, hi
    pts = [[x0 + (x1 - x0) * a, y0] for a in s] + [[x1, y0 + (y1 - y0) * a] for a in s[1:]]
    pts += [[x1 - (x1 - x0) * a, y1] for a in s[1:]] + [[x0, y1 - (y1 - y0) * a] for a in s[1:]]
    return pts


def static_markers(cfg: Any, stamp: Any, horizon_samples: int = 400) -> Any:
    """The markers that do not change during a run (regions, field of view, desired paths) of point 0."""
    from visualization_msgs.msg import Marker, MarkerArray

    from dual_space_controller.core.trajectory import sample

    cam = cfg.cameras.cameras[0]
    lower, upper = cfg.image_region.lower[:2].tolist(), cfg.image_region.upper[:2].tolist()
    img_rect = _rectangle(lower, upper, 20)
    arr = MarkerArray()
    ms = arr.markers
    ms.append(_marker('image_region', IMAGE_FRAME, stamp, Marker.LINE_STRIP, img_rect, width=0.001))
    ms.append(_marker('fov', BASE_FRAME, stamp, Marker.LINE_STRIP, [cam.inverse(np.array(p)) for p in img_rect],
                      width=0.002))
    c, w = cfg.cartesian_region.center, cfg.cartesian_region.half_width
    ms.append(_marker('cartesian_region', BASE_FRAME, stamp, Marker.LINE_STRIP,
                      _rectangle((c - w).tolist(), (c + w).tolist()), width=0.002))
    horizon = cfg.trajectory.horizon
    xs = sample(cfg.desired_trajectory, horizon, step=max(horizon / horizon_samples, 1e-3))[:, :2]
    ms.append(_marker('desired_image_path', IMAGE_FRAME, stamp, Marker.LINE_STRIP, xs, width=0.0006))
    ms.append(_marker('desired_path', BASE_FRAME, stamp, Marker.LINE_STRIP, [cam.inverse(x) for x in xs],
                      width=0.001))
    return arr


def _points3(points: Iterable[Sequence[float]]) -> np.ndarray:
    """(n, 3) float64 of 2-D points (z = 0)."""
    xy = np.array([[float(p[0]), float(p[1])] for p in points], dtype=float).reshape(-1, 2)
    return np.column_stack([xy, np.zeros(xy.shape[0])])


def path_marker_specs(stamp_ns: int, ee_path: Sequence[Sequence[float]], image_path: Sequence[Sequence[float]],
                      x: Sequence[float] | None, x_d: Sequence[float]) -> list[Any]:
    """The markers that grow with the run (see :func:`path_markers`), as ``cdr.MarkerSpec``."""
    from visualization_msgs.msg import Marker

    from dual_space_controller.ros.cdr import MarkerSpec

    finite = [p for p in image_path if np.isfinite(p[0]) and np.isfinite(p[1])]
    pts = [x[:2]] if x is not None and np.isfinite(x[0]) and np.isfinite(x[1]) else []
    out = []
    for ns, frame, kind, points, width in (('ee_path', BASE_FRAME, Marker.LINE_STRIP, ee_path, 0.0015),
                                           ('image_path', IMAGE_FRAME, Marker.LINE_STRIP, finite, 0.0006),
                                           ('desired_image_point', IMAGE_FRAME, Marker.SPHERE_LIST, [x_d[:2]], 0.003),
                                           ('image_point', IMAGE_FRAME, Marker.SPHERE_LIST, pts, 0.003)):
        out.append(MarkerSpec(ns, frame, int(stamp_ns), 0, kind, width, _COLORS[ns], _points3(points)))
    return out


def path_markers(stamp_ns: int, ee_path: Sequence[Sequence[float]], image_path: Sequence[Sequence[float]],
                 x: Sequence[float] | None, x_d: Sequence[float]) -> bytes:
    """The markers that grow with the run: end-effector and image paths, current x and x_d (point 0).

    A serialized visualization_msgs/MarkerArray (:func:`~dual_space_controller.ros.cdr.marker_array`): the
    controller publishes it from its realtime loop, where rclpy objects for every path point cost a period.
    """
    from dual_space_controller.ros.cdr import marker_array

    return marker_array(path_marker_specs(stamp_ns, ee_path, image_path, x, x_d))


#: Control time between two points of the path markers (s).
PATH_SAMPLE_PERIOD = 0.01


class MarkerPublisher:
    """The controller's markers: the static ones once (transient local), the paths every ``period`` s.

    The paths keep one point per :data:`PATH_SAMPLE_PERIOD` of control time (the last ``path_points``) and
    are published only while someone subscribes; ``period`` 0: no markers at all.
    """

    def __init__(self, node: Any, cfg: Any, period: float, path_points: int) -> None:
        # imported here: the construction functions above stay usable without rclpy (tools, tests)
        from builtin_interfaces.msg import Time as TimeMsg
        from visualization_msgs.msg import MarkerArray

        from dual_space_controller.ros.process import steady_clock
        from dual_space_controller.ros.topics import LATCHED_QOS, TOPIC_MARKERS, TOPIC_PATH_MARKERS, VIS_QOS

        self._every = 0 if period <= 0.0 else max(1, round(PATH_SAMPLE_PERIOD / cfg.control_period))
        self._ee_path: deque[list[float]] = deque(maxlen=path_points)
        self._image_path: deque[list[float]] = deque(maxlen=path_points)
        self._last: tuple[int, Any, Any] | None = None     # stamp, output, x of the last step
        self.static_pub: Any = None
        self.path_pub: Any = None
        self.published = 0
        if period <= 0.0:
            return
        self.static_pub = node.create_publisher(MarkerArray, TOPIC_MARKERS, LATCHED_QOS)
        self.static_pub.publish(static_markers(cfg, TimeMsg()))
        self.path_pub = node.create_publisher(MarkerArray, TOPIC_PATH_MARKERS, VIS_QOS)
        self._timer = node.create_timer(period, self._publish_path, clock=steady_clock())

    def sample(self, step: int, stamp: int, out: Any, x: Any) -> None:
        """After each control step: remember it; every PATH_SAMPLE_PERIOD a path point."""
        if self._every and step % self._every == 0:
            self._ee_path.append(out.r[:2].tolist())
            self._image_path.append(x[:2].tolist())
        self._last = (stamp, out, x)

    def _publish_path(self) -> None:
        if self._last is None or not self.path_pub.get_subscription_count():
            return
        stamp, out, x = self._last
        self.path_pub.publish(path_markers(stamp, list(self._ee_path), list(self._image_path),
                                           x.tolist(), out.x_d.tolist()))
        self.published += 1
