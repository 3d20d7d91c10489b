# mypy: allow-untyped-calls
"""The runner's collector: an rclpy node in the runner's process that stores the serialized messages the nodes publish.

``experiment`` (without a recording, and as the cross-check of one) and the fault suite's realtime graph build
their time series from it (:class:`~dual_space_controller.tools.recording.Recording`, decoded after the run).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from dual_space_controller.tools.graph import COLLECT_LOCKSTEP, COLLECT_REALTIME
from dual_space_controller.tools.recording import Recording

#: The collector's subscriptions: reliable and deep (10 s at 1 kHz), so a briefly starved collector catches up.
COLLECTOR_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10_000, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.VOLATILE)


def make_collector(context: Any = None, topics: Sequence[str] = COLLECT_LOCKSTEP) -> Any:
    """The collector node (``experiment_collector``): raw subscriptions that only store the bytes."""
    from geometry_msgs.msg import PointStamped, PoseArray
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from dual_space_controller.ros import topics as ros_topics
    known = {'joint_states': (JointState, ros_topics.TOPIC_JOINT_STATES),
             'marker': (PointStamped, ros_topics.TOPIC_MARKER),
             'image_points': (PoseArray, ros_topics.TOPIC_IMAGE_POINTS),
             'controller_state': (JointState, ros_topics.TOPIC_CONTROLLER_STATE),
             'commands': (Float64MultiArray, ros_topics.TOPIC_COMMANDS)}

    from dual_space_controller.ros.polling import Input, PolledSubscription, destroy_inputs

    class Collector(Node):
        """Stores the serialized messages the nodes publish (decoded after the run).

        Its subscriptions are polled (ros/polling.py): taken by whatever loop drives the process's loop nodes
        (in-process: the plant's; otherwise ``polling.spin_once``), every message, in order.
        """

        def __init__(self) -> None:
            super().__init__('experiment_collector', context=context)
            self.rec = Recording()
            self.inputs: list[Input] = []
            for key in topics:
                typ, topic = known[key]
                store = self.rec.raw.setdefault(topic, [])
                self.inputs.append(Input(PolledSubscription(self, typ, topic, COLLECTOR_QOS),
                                         lambda raw, info, store=store: store.append(raw), wakes=False))

        def next_deadline(self) -> int | None:
            return None

        def on_deadline(self, now: int) -> None:
            """No deadlines."""

        def finished(self) -> bool:
            return False

        def destroy_node(self) -> None:
            destroy_inputs(self.inputs)
            super().destroy_node()

    return Collector()


def start_collector(mode: str) -> tuple[Any, Any, Any]:
    """An rclpy context, executor and collector node in this process."""
    import rclpy
    from rclpy.context import Context

    from dual_space_controller.ros.process import make_executor

    ctx = Context()
    rclpy.init(args=['experiment'], context=ctx)
    executor = make_executor('events', context=ctx)
    collector = make_collector(ctx, COLLECT_LOCKSTEP if mode == 'lockstep' else COLLECT_REALTIME)
    executor.add_node(collector)
    return ctx, executor, collector


def stop_collector(ctx: Any, executor: Any, collector: Any) -> None:
    """Destroy the collector, its executor and its context (from :func:`start_collector`)."""
    from rclpy.utilities import try_shutdown

    executor.remove_node(collector)
    collector.destroy_node()
    executor.shutdown()
    try_shutdown(context=ctx)


def spin_for(executor: Any, seconds: float) -> None:
    """Serve messages in a burst of ``seconds`` (the supervision loop looks at the children in between)."""
    from dual_space_controller.ros import polling

    end = time.monotonic() + seconds
    while time.monotonic() < end:
        polling.spin_once(executor, max(0.0, min(0.01, end - time.monotonic())))


def drain(executor: Any, rec: Recording, quiet: float = 0.3, limit: float = 5.0) -> None:
    """Spin until no message arrived for ``quiet`` s (the last states and commands in flight).

    In-process, the nodes sharing the executor take their inputs too (their loop has ended with the plant's).
    """
    from dual_space_controller.ros import polling

    count = rec.count
    end = time.monotonic() + limit
    last, last_t = count(), time.monotonic()
    while time.monotonic() < end and time.monotonic() - last_t < quiet:
        polling.spin_once(executor, 0.02)
        if count() != last:
            last, last_t = count(), time.monotonic()
