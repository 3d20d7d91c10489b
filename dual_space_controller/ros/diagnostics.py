# mypy: allow-untyped-calls
"""Status topics: each node's health as ``diagnostic_msgs/DiagnosticArray`` (:class:`StatusReporter`).

Each node publishes its health on ``/<node>/status`` (:data:`~dual_space_controller.ros.topics.TOPIC_PLANT_STATUS`, ...)
with one ``DiagnosticStatus`` (level OK / WARN / ERROR, a message saying what is wrong, and every counter
of rejected inputs as key-values), every ``status_period`` s and at once when the level or the message
changes. QoS ``STATUS_QOS`` (reliable, transient local, depth 1: a late subscriber gets the current
status). Remap to ``/diagnostics`` for the ROS diagnostics tools
(``--ros-args -r /scara_plant/status:=/diagnostics``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from numpy.typing import NDArray
from rclpy.node import Node

from dual_space_controller.ros import cdr
from dual_space_controller.ros.process import steady_clock
from dual_space_controller.ros.topics import STATUS_QOS

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------------------------------------
# Status (diagnostic_msgs)

#: DiagnosticStatus levels (the message's byte constants as ints).
LEVEL_OK, LEVEL_WARN, LEVEL_ERROR = 0, 1, 2
LEVEL_NAMES = {LEVEL_OK: 'OK', LEVEL_WARN: 'WARN', LEVEL_ERROR: 'ERROR', 3: 'STALE'}

#: (level, message, key-values) of a node's health, built by the node on demand.
StatusSource = Callable[[], tuple[int, str, Mapping[str, Any]]]


def _text(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, bool):
        return 'true' if value else 'false'
    return str(value)


class StatusReporter:
    """A node's health on its status topic: one ``DiagnosticStatus`` in a ``DiagnosticArray``.

    ``source()`` returns (level, message, key-values). The status is published every ``period`` s (a
    steady-clock timer: also in lockstep, where the node's clock is sim time), by :meth:`event` at once when a
    fault is worse than the last status published (so a fault is reported when it happens, and a flood of
    faults costs one message per period), and by :meth:`publish` when the node wants to report a recovery at
    once. ``name`` is the DiagnosticStatus name (``<node>: <what>``), ``hardware_id`` the simulated device.
    """

    def __init__(self, node: Node, topic: str, name: str, hardware_id: str, source: StatusSource,
                 period: float) -> None:
        self.node = node
        self.name = name
        self.hardware_id = hardware_id
        self._source = source
        self.pub = node.create_publisher(DiagnosticArray, topic, STATUS_QOS)
        self.level = -1          #: level of the last status published (-1: none yet)
        self.published = 0
        self.timer = node.create_timer(period, self.publish, clock=steady_clock())

    def publish(self) -> None:
        """Publish the current status (serialized here: it is published from inside the nodes' realtime loops)."""
        level, message, values = self._source()
        self.pub.publish(cdr.diagnostic_array(
            self.node.get_clock().now().nanoseconds,
            [(level, self.name, message, self.hardware_id, [(k, _text(v)) for k, v in values.items()])]))
        self.level = level
        self.published += 1

    def event(self, level: int) -> None:
        """A fault of ``level`` happened: publish now if that is worse than the last status published."""
        if level > self.level:
            self.publish()


def status_fields(arr: DiagnosticArray) -> tuple[int, str, dict[str, str]]:
    """(level, message, key-values) of the first status of a DiagnosticArray (for tests and tools)."""
    st = arr.status[0]
    level = st.level[0] if isinstance(st.level, bytes | bytearray) else int(st.level)
    return int(level), str(st.message), {kv.key: kv.value for kv in st.values}


