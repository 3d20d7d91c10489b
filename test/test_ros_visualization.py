"""Live visualization: the controller node's markers on the graph, and the Foxglove layout of its topics.

In-process (one executor, the test's own ROS_DOMAIN_ID, DDS on loopback): a lockstep controller is fed joint
states and image points by a probe node, which subscribes to the marker topics.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
import rclpy
from conftest import no_peers
from geometry_msgs.msg import PoseArray
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.utilities import try_shutdown
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from dual_space_controller.ros import messages as ros_messages
from dual_space_controller.ros import polling
from dual_space_controller.ros import process as ros_process
from dual_space_controller.ros import topics as ros_topics
from dual_space_controller.tools import foxglove_layout
from dual_space_controller.tools.scenario import scenario_files

pytestmark = pytest.mark.ros

#: Steps fed to the controller: one path point per 10 ms of control time (PATH_SAMPLE_PERIOD) -> 6 points.
STEPS = 60


def _spin_until(ex, cond, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, 'timed out'
        polling.spin_once(ex, 0.01)


def test_markers_are_published_and_parse(ros_domain, no_leftover_processes):
    """Static markers once (transient local: a late subscriber gets them), path markers only while someone
    subscribes, both parseable, in base_link and psd_image; the path follows the controller's r; the
    controller_state names are the ones the Foxglove layout was generated from."""
    files = scenario_files('ellipse')
    ctx = Context()
    rclpy.init(args=['test', '--ros-args', *[a for f in files for a in ('--params-file', str(f))]], context=ctx)
    ex = ros_process.make_executor('events', context=ctx)
    nodes: list[Node] = []
    try:
        from dual_space_controller.ros.controller_node import ControllerNode

        ctrl = ControllerNode(context=ctx, parameter_overrides=[
            *no_peers('controller'), Parameter('mode', value='lockstep'),
                                                                Parameter('markers.period', value=0.05)])
        probe = Node('probe', context=ctx)
        nodes = [ctrl, probe]
        for n in nodes:
            ex.add_node(n)
        cmds: list[Float64MultiArray] = []
        states: list[JointState] = []
        probe.create_subscription(Float64MultiArray, ros_topics.TOPIC_COMMANDS, cmds.append, ros_topics.LOOP_QOS)
        probe.create_subscription(JointState, ros_topics.TOPIC_CONTROLLER_STATE, states.append, ros_topics.LOOP_QOS)
        js_pub = probe.create_publisher(JointState, ros_topics.TOPIC_JOINT_STATES, ros_topics.LOOP_QOS)
        img_pub = probe.create_publisher(PoseArray, ros_topics.TOPIC_IMAGE_POINTS, ros_topics.LOOP_QOS)
        _spin_until(ex, lambda: js_pub.get_subscription_count() >= 1 and img_pub.get_subscription_count() >= 1)
        q = np.array([0.5, 1.7])
        for k in range(STEPS):
            q = q + 0.001 * np.array([0.3, -0.2])
            js_pub.publish(ros_messages.joint_state_msg(k * 1_000_000, ['joint1', 'joint2'], q, np.array([0.3, -0.2]),
                                              np.zeros(2)))
            img_pub.publish(ros_messages.image_points_msg(k * 1_000_000, np.array([-0.56 + 1e-4 * k, 0.70])))
        _spin_until(ex, lambda: len(states) == STEPS)
        polling.spin_once(ex, 0.2)
        assert ctrl.markers.published == 0, 'path markers published with nobody subscribed'

        static: list[MarkerArray] = []
        paths: list[MarkerArray] = []
        probe.create_subscription(MarkerArray, ros_topics.TOPIC_MARKERS, static.append, ros_topics.LATCHED_QOS)
        probe.create_subscription(MarkerArray, ros_topics.TOPIC_PATH_MARKERS, paths.append, ros_topics.VIS_QOS)
        _spin_until(ex, lambda: static and paths)
        polling.spin_once(ex, 0.2)
        assert len(static) == 1, 'the static markers are published once'
        for arr in (static[0], paths[-1]):
            back = deserialize_message(serialize_message(arr), MarkerArray)
            assert len(back.markers) == len(arr.markers) > 0
        by_ns = {m.ns: m for m in static[0].markers}
        assert set(by_ns) == {'image_region', 'fov', 'cartesian_region', 'desired_image_path', 'desired_path'}
        path = {m.ns: m for m in paths[-1].markers}
        assert set(path) == {'ee_path', 'image_path', 'image_point', 'desired_image_point'}
        frames = {m.ns: m.header.frame_id for m in [*static[0].markers, *paths[-1].markers]}
        assert frames['fov'] == frames['ee_path'] == frames['cartesian_region'] == ros_topics.FRAME_BASE
        assert frames['image_region'] == frames['image_path'] == frames['image_point'] == ros_topics.FRAME_IMAGE
        assert all(m.type in (Marker.LINE_STRIP, Marker.SPHERE_LIST) and m.action == Marker.ADD
                   for m in paths[-1].markers)
        # one path point per 10 control steps, at the controller's r of those steps
        names = list(states[0].name)
        r = [(s.position[names.index('r[0]')], s.position[names.index('r[1]')]) for s in states[::10]]
        ee = [(p.x, p.y) for p in path['ee_path'].points]
        np.testing.assert_allclose(ee, r, rtol=0, atol=1e-15)
        x_last = states[-1].position[names.index('x[0]')]
        assert math.isclose(path['image_point'].points[0].x, x_last)
        assert names == foxglove_layout.state_names('ellipse'), 'the layout generator must see the node layout'
    finally:
        for n in nodes:
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()
        try_shutdown(context=ctx)


def test_foxglove_layout_is_the_generated_one():
    """config/foxglove_layout.json equals the layout generated from the node's state vector (regenerate with
    ``python -m dual_space_controller.tools.foxglove_layout``), and its plot indices name the fields they claim."""
    committed = foxglove_layout.LAYOUT_FILE.read_text()
    assert committed == foxglove_layout.layout_text('line'), 'run python -m dual_space_controller.tools.foxglove_layout'
    doc = json.loads(committed)
    names = foxglove_layout.state_names('line')
    topics = {ros_topics.TOPIC_CONTROLLER_STATE, ros_topics.TOPIC_JOINT_STATES}
    plotted = 0
    for pid, cfg in doc['configById'].items():
        for p in cfg.get('paths', []):
            topic, _, rest = p['value'].partition('.')
            assert topic in topics, p
            if topic == ros_topics.TOPIC_CONTROLLER_STATE:
                i = int(rest.removeprefix('position[').removesuffix(']'))
                assert names[i] == p['label'], (pid, p)
                plotted += 1
        if pid.startswith('3D!'):
            assert cfg['followTf'] in (ros_topics.FRAME_BASE, ros_topics.FRAME_IMAGE)
            assert set(cfg['topics']) == {ros_topics.TOPIC_MARKERS, ros_topics.TOPIC_PATH_MARKERS}
    assert plotted >= 20
    ids = set(doc['configById'])

    def leaves(node):
        return {node} if isinstance(node, str) else leaves(node['first']) | leaves(node['second'])

    assert leaves(doc['layout']) == ids, 'every panel is placed in the layout tree exactly once'
