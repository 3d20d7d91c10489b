# mypy: allow-untyped-calls
"""What a run published, per topic: the serialized messages and their decoded values.

A :class:`Recording` is filled with the serialized bytes of the loop topics, by the experiment's collector
node (raw subscriptions) or from a bag (:func:`~dual_space_controller.tools.bag_tools.recording_from_bag`), and
decoded once with :meth:`Recording.decode`; the controller's state vector is decoded with its codec
(:mod:`~dual_space_controller.core.state_vector`). :func:`~dual_space_controller.tools.run_table.build_table`
turns it into the time series of a report.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from geometry_msgs.msg import PointStamped, PoseArray
from numpy.typing import NDArray
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from dual_space_controller.core.state_vector import StateLayout
from dual_space_controller.ros import messages as ros_messages
from dual_space_controller.ros import topics as ros_topics
from dual_space_controller.tools.progress import Progress

Array = NDArray[np.float64]

#: The topics a recording decodes (what the time series of a run is made of).
RECORDING_TOPICS = (ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_MARKER, ros_topics.TOPIC_IMAGE_POINTS,
                    ros_topics.TOPIC_CONTROLLER_STATE, ros_topics.TOPIC_COMMANDS)


#: Progress units per message decoded (reading one from a bag: 1).
DECODE_UNITS = 2


class Recording:
    """What was received, per topic, in arrival order (stamps in ns); decoded by :meth:`decode`."""

    def __init__(self) -> None:
        self.raw: dict[str, list[bytes]] = {}
        self.joint_states: list[tuple[int, Array, Array, Array]] = []   # stamp, q, v, effort
        self.markers: dict[int, Array] = {}
        self.images: list[tuple[int, Array]] = []
        self.states: list[tuple[int, Array]] = []
        self.state_names: list[str] | None = None
        self.commands: list[Array] = []
        self._layout: StateLayout | None = None

    def count(self) -> int:
        """Messages received so far (all topics)."""
        return sum(len(v) for v in self.raw.values())

    @property
    def layout(self) -> StateLayout | None:
        """The codec of the recorded controller states (the names of the first one); None before one."""
        if self._layout is None and self.state_names is not None:
            self._layout = StateLayout(self.state_names)
        return self._layout

    def decode(self, joint_names: Sequence[str] = (), progress: Progress | None = None) -> None:
        """Deserialize the stored messages into the per-topic lists (joint states in ``joint_names`` order).

        ``progress``: counts :data:`DECODE_UNITS` per message (deserializing costs about twice reading it).
        """
        units = DECODE_UNITS

        def tick() -> None:
            if progress is not None:
                progress.advance(units)

        order = ros_messages.JointOrder(joint_names) if joint_names else None
        raw = self.raw
        self.joint_states = []
        for b in raw.get(ros_topics.TOPIC_JOINT_STATES, []):
            msg = deserialize_message(b, JointState)
            tick()
            n = len(msg.name)
            idx = order.index(msg.name) if order is not None else list(range(n))
            if idx is None:
                continue
            eff = np.array(msg.effort)[idx] if len(msg.effort) == n else np.full(len(idx), math.nan)
            self.joint_states.append((ros_messages.stamp_ns(msg.header.stamp), np.array(msg.position)[idx],
                                      np.array(msg.velocity)[idx], eff))
        self.markers = {}
        for b in raw.get(ros_topics.TOPIC_MARKER, []):
            pm = deserialize_message(b, PointStamped)
            tick()
            self.markers[ros_messages.stamp_ns(pm.header.stamp)] = ros_messages.point_values(pm)
        self.images = []
        for b in raw.get(ros_topics.TOPIC_IMAGE_POINTS, []):
            im = deserialize_message(b, PoseArray)
            tick()
            self.images.append((ros_messages.stamp_ns(im.header.stamp), ros_messages.image_values(im)))
        self.states = []
        for b in raw.get(ros_topics.TOPIC_CONTROLLER_STATE, []):
            sm = deserialize_message(b, JointState)
            tick()
            if self.state_names is None:
                self.state_names = list(sm.name)
            self.states.append((ros_messages.stamp_ns(sm.header.stamp), np.array(sm.position)))
        self.commands = []
        for b in raw.get(ros_topics.TOPIC_COMMANDS, []):
            self.commands.append(np.array(deserialize_message(b, Float64MultiArray).data))
            tick()
