# mypy: allow-untyped-calls
"""Topic names, frames, time modes and QoS profiles of the package's graph (one place).

QoS (chosen by measurement, see ``bench/bench_ros.py``): see the comments at each profile.
"""

from __future__ import annotations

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

#: Depth of the loop topics' queues (lockstep: FIFO pairing needs every message; realtime: 1 s at 1 kHz, so
#: a collector or recorder that is starved of CPU for a while catches up instead of losing samples).
LOOP_DEPTH = 1000

LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=LOOP_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
#: Diagnostics (controller_state, desired image points): the loop profile.
DIAGNOSTICS_QOS = LOOP_QOS
#: Realtime mode, the inputs the loop acts on (the controller's joint states, the plant's commands): reliable,
#: keep-last 1, so a consumer that fell behind acts on the newest sample instead of working through a backlog.
LATEST_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
#: Realtime, the inputs a node's own loop takes (ros/polling.py): reliable, keep-last 100. The loop takes every
#: message waiting and acts on the newest; the depth bounds what a loop that fell behind has to take.
INPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
#: Status topics and the static markers: reliable, transient local, depth 1 (a late subscriber, e.g. RViz or
#: Foxglove started after the run, gets the latest message at once).
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
LATCHED_QOS = STATUS_QOS
#: Live visualization (path markers): reliable, keep-last 1, volatile (only the newest path matters).
VIS_QOS = LATEST_QOS

