# mypy: allow-untyped-calls
"""Topic names, frames, QoS profiles and the topic table of the package's graph (one place).

QoS (chosen by measurement, see ``bench/bench_ros.py``): see the comments at each profile. :data:`TOPICS` is
the table of every topic as plain data (type, who publishes and subscribes with which profile, content and
units); ``docs/topics.md`` is generated from it (``python -m dual_space_controller.tools.reference_docs``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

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


# ---------------------------------------------------------------------------------------------------------
# QoS

#: Depth of the loop topics' queues (lockstep: FIFO pairing needs every message; realtime: 5 s at 1 kHz, so a
#: recorder that is starved of CPU for a while catches up from the writers' histories instead of losing samples).
LOOP_DEPTH = 5000

LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=LOOP_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
#: Diagnostics (controller_state, desired image points): the loop profile.
DIAGNOSTICS_QOS = LOOP_QOS
#: Reliable, keep-last 1: only the newest sample matters (live visualization).
LATEST_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
#: Realtime, the inputs a node's own loop takes (ros/polling.py): reliable, keep-last 100. The loop takes every
#: message waiting and acts on the newest; the depth bounds what a loop that fell behind has to take.
INPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
#: The plant's /clock (lockstep): reliable and as deep as the loop topics -- with depth 1 a recorder that fell
#: behind lost clock messages (the writer keeps only what it has not replaced); a time-source subscriber
#: (TIME_SOURCE_QOS, best effort, depth 1) still sees only the newest.
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=LOOP_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
#: Status topics and the static markers: reliable, transient local, depth 1 (a late subscriber, e.g. RViz or
#: Foxglove started after the run, gets the latest message at once).
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
LATCHED_QOS = STATUS_QOS
#: Live visualization (path markers): reliable, keep-last 1, volatile (only the newest path matters).
VIS_QOS = LATEST_QOS

#: rclpy's time source (a node with ``use_sim_time``) subscribes ``/clock`` best effort, keep-last 1.
TIME_SOURCE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)
#: The replay node's ``/clock`` publisher (``--clock``): rclpy's default profile, keep-last 10.
REPLAY_CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)

#: The profiles of this module by name (as :class:`Endpoint` names them).
QOS_PROFILES: dict[str, QoSProfile] = {
    'LOOP_QOS': LOOP_QOS, 'DIAGNOSTICS_QOS': DIAGNOSTICS_QOS, 'LATEST_QOS': LATEST_QOS, 'INPUT_QOS': INPUT_QOS,
    'CLOCK_QOS': CLOCK_QOS,
    'STATUS_QOS': STATUS_QOS, 'LATCHED_QOS': LATCHED_QOS, 'VIS_QOS': VIS_QOS, 'TIME_SOURCE_QOS': TIME_SOURCE_QOS,
    'REPLAY_CLOCK_QOS': REPLAY_CLOCK_QOS,
}


# ---------------------------------------------------------------------------------------------------------
# The topic table (plain data)


@dataclass(frozen=True)
class Endpoint:
    """One node's publisher or subscription of a topic: the node, the QoS profile's name, when it exists."""

    node: str
    qos: str           #: a key of :data:`QOS_PROFILES`
    when: str = ''     #: '' (always) or the condition, e.g. 'realtime', 'lockstep'


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the graph: name, message type, endpoints, and what a message holds (with units)."""

    name: str
    type: str                          #: pkg/msg/Type
    publishers: tuple[Endpoint, ...]
    subscribers: tuple[Endpoint, ...]
    content: str


def _status(node: str, what: str) -> TopicSpec:
    return TopicSpec(
        f'/{node}/status', 'diagnostic_msgs/msg/DiagnosticArray', (Endpoint(node, 'STATUS_QOS'),), (),
        f'one DiagnosticStatus: level OK / WARN / ERROR, a message saying what is wrong, and {what} as key-values; '
        'every status_period s and at once when the level or the message changes (remap to /diagnostics for '
        'the ROS diagnostics tools)')


#: Every topic of the graph. The ``recorder`` subscribes to the topics it is given (or every topic it
#: discovers), with the reliability/durability its publishers offer; ``replay`` publishes a bag's topics with
#: the QoS they were recorded with; neither is listed per topic.
TOPICS: tuple[TopicSpec, ...] = (
    TopicSpec(TOPIC_COMMANDS, 'std_msgs/msg/Float64MultiArray', (Endpoint('controller', 'LOOP_QOS'),),
              (Endpoint('scara_plant', 'LOOP_QOS', 'lockstep'), Endpoint('scara_plant', 'INPUT_QOS', 'realtime')),
              'torque per joint in joint_names order, N m (the convention of ros2_control\'s '
              'JointGroupEffortController, so the controller can drive a real ros2_control arm)'),
    TopicSpec(TOPIC_JOINT_STATES, 'sensor_msgs/msg/JointState', (Endpoint('scara_plant', 'LOOP_QOS'),),
              (Endpoint('controller', 'LOOP_QOS', 'lockstep'), Endpoint('controller', 'INPUT_QOS', 'realtime')),
              'stamp = plant time; name = joint_names; position rad, velocity rad/s, effort = the applied '
              '(saturated) torque N m'),
    TopicSpec(TOPIC_MARKER, 'geometry_msgs/msg/PointStamped', (Endpoint('scara_plant', 'LOOP_QOS'),),
              (Endpoint('psd_camera', 'LOOP_QOS', 'lockstep'), Endpoint('psd_camera', 'INPUT_QOS', 'realtime')),
              f'ground-truth position of the marker (the URDF frame end_effector_frame) in {FRAME_BASE}, m; '
              'stamp = plant time'),
    TopicSpec(TOPIC_IMAGE_POINTS, 'geometry_msgs/msg/PoseArray', (Endpoint('psd_camera', 'LOOP_QOS'),),
              (Endpoint('controller', 'LOOP_QOS', 'lockstep'), Endpoint('controller', 'INPUT_QOS', 'realtime')),
              f'stamp = capture time, frame {FRAME_IMAGE}; poses[i].position = (x_h, x_v, 0) V of feature point i; '
              'NaN = not visible (explicit, never silence)'),
    TopicSpec(TOPIC_CONTROLLER_STATE, 'sensor_msgs/msg/JointState', (Endpoint('controller', 'DIAGNOSTICS_QOS'),),
              (Endpoint('scara_plant', 'INPUT_QOS', 'realtime.measure_latency'),),
              'a named vector: name[i] = field, position[i] = value (phase, region errors, x, x_d, image error, '
              'V_hat, theta_hat, s, tau, input counters, ...; layout in core/state_vector.py); stamp = '
              'the step\'s joint-state stamp; realtime: every state_publish_every-th step'),
    TopicSpec(TOPIC_DESIRED_POINTS, 'geometry_msgs/msg/PoseArray', (Endpoint('controller', 'DIAGNOSTICS_QOS'),),
              (), f'x_d per feature point, frame {FRAME_IMAGE}, (x_dh, x_dv, 0) V; lockstep: every step, '
              'realtime: every desired_publish_every-th step'),
    TopicSpec(TOPIC_CLOCK, 'rosgraph_msgs/msg/Clock',
              (Endpoint('scara_plant', 'CLOCK_QOS', 'lockstep'), Endpoint('replay', 'REPLAY_CLOCK_QOS', '--clock')),
              (Endpoint('controller', 'TIME_SOURCE_QOS', 'with use_sim_time:=true (e.g. against replay --clock)'),),
              'lockstep: k * control_period as integer nanoseconds, published with step k (for recorders, RViz, '
              'tools; the graph\'s own nodes take their times from the message stamps and do not subscribe); '
              'replay: the bag time of the playback position'),
    _status('scara_plant', 'the commands received, rejected (by reason, foreign publishers included) and '
            'saturated, the supervisor\'s state and trips (watchdog, overspeed, saturation, non_finite), the '
            'published counts and the realtime set-up (priority, CPUs, CPU guard)'),
    _status('psd_camera', 'the marker messages received and rejected (by reason) and the frames published and '
            'dropped'),
    _status('controller', 'the inputs received and rejected (by reason), stale joint states, withheld '
            'commands, overruns (joint states not answered, inputs older than a period), step times and the '
            'published counts'),
    TopicSpec(TOPIC_MARKERS, 'visualization_msgs/msg/MarkerArray',
              (Endpoint('controller', 'LATCHED_QOS', 'markers.period > 0'),), (),
              f'published once: in {FRAME_BASE} (m) the camera\'s field of view on the plane, the Cartesian region '
              f'and the desired path (through the controller\'s camera calibration); in {FRAME_IMAGE} (V drawn as m) '
              'the image region and the desired image path'),
    TopicSpec(TOPIC_PATH_MARKERS, 'visualization_msgs/msg/MarkerArray',
              (Endpoint('controller', 'VIS_QOS', 'markers.period > 0'),), (),
              'every markers.period s while subscribed: the end effector\'s path (controller\'s kinematics, '
              f'{FRAME_BASE}), the measured image path and the current x and x_d ({FRAME_IMAGE}), the last '
              'markers.path_points points'),
)
