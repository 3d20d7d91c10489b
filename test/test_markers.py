"""Markers for RViz/Foxglove: built from a configuration, parseable, in the documented frames."""

from __future__ import annotations

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore
from visualization_msgs.msg import Marker, MarkerArray

from dual_space_controller.core.config import build_config
from dual_space_controller.ros.markers import (
    BASE_FRAME,
    IMAGE_FRAME,
    _marker,
    path_marker_specs,
    path_markers,
    static_markers,
)


def test_static_markers_show_regions_and_paths_in_both_frames():
    cfg = build_config({'trajectory.type': 'ellipse'})
    arr = static_markers(cfg, Time(sec=1))
    back = deserialize_message(serialize_message(arr), MarkerArray)
    by_ns = {m.ns: m for m in back.markers}
    assert set(by_ns) == {'image_region', 'fov', 'cartesian_region', 'desired_image_path', 'desired_path'}
    assert by_ns['fov'].header.frame_id == BASE_FRAME and by_ns['image_region'].header.frame_id == IMAGE_FRAME
    assert all(m.type == Marker.LINE_STRIP and len(m.points) > 4 for m in back.markers)
    # the field of view drawn on the plane maps back onto the image region's boundary
    cam = cfg.cameras.cameras[0]
    for p in by_ns['fov'].points[::7]:
        x = cam.project(np.array([p.x, p.y]))
        on_edge = np.isclose(x[0], [-0.635, -0.505], atol=1e-9).any() or np.isclose(x[1], [0.625, 0.755],
                                                                                    atol=1e-9).any()
        assert on_edge
    cr = np.array([[p.x, p.y] for p in by_ns['cartesian_region'].points])
    np.testing.assert_allclose(cr.min(axis=0), [0.375, 0.135])
    np.testing.assert_allclose(cr.max(axis=0), [0.465, 0.225])
    dip = np.array([[p.x, p.y] for p in by_ns['desired_image_path'].points])
    assert np.all(np.abs(dip - [-0.57, 0.69]) <= [0.0261, 0.0281])   # the ellipse's semi-axes


def test_path_markers_skip_invisible_points():
    raw = path_markers(1_500_000_007, [[0.3, 0.2], [0.31, 0.21]], [[np.nan, np.nan], [-0.6, 0.7]], None,
                       [-0.55, 0.71])
    arr = deserialize_message(raw, MarkerArray)
    by_ns = {m.ns: m for m in arr.markers}
    assert len(by_ns['image_path'].points) == 1 and len(by_ns['image_point'].points) == 0
    assert len(by_ns['ee_path'].points) == 2 and by_ns['desired_image_point'].points[0].x == -0.55
    assert by_ns['ee_path'].header.stamp.sec == 1 and by_ns['ee_path'].header.stamp.nanosec == 500_000_007


@pytest.mark.parametrize('n', [0, 1, 3, 500])
def test_raw_path_markers_equal_the_rclpy_message(n):
    """The packed bytes decode to exactly the MarkerArray that rclpy objects of the same markers make."""
    rng = np.random.default_rng(n)
    ee, img = rng.uniform(-1, 1, (n, 2)).tolist(), rng.uniform(-1, 1, (n, 2)).tolist()
    x, x_d = [-0.6, 0.7], [-0.55, 0.71]
    raw = path_markers(12_000_000_345, ee, img, x, x_d)
    want = MarkerArray()
    for spec in path_marker_specs(12_000_000_345, ee, img, x, x_d):
        m = _marker(spec.ns, spec.frame, Time(sec=12, nanosec=345), spec.kind, spec.points.tolist(), width=spec.width)
        want.markers.append(m)
    assert [len(m.points) for m in want.markers] == [n, n, 1, 1]
    # through rclpy's own serialization (colors are float32 on the wire) the same message, field by field
    assert deserialize_message(raw, MarkerArray) == deserialize_message(serialize_message(want), MarkerArray)
    # rosbags' deserializer checks that the whole payload is consumed (no field missing or extra)
    assert len(get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(raw, 'visualization_msgs/msg/MarkerArray').markers) == 4
