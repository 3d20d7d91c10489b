"""rosbag2-compatible MCAP bags: writer, reader, and the ``recorder`` and ``replay`` nodes.

The libraries (:mod:`.writer`, :mod:`.reader`, :mod:`.msgdefs`, :mod:`.qos`) do not import rclpy; only the
node modules (:mod:`.recorder_node`, :mod:`.replay_node`) do.
"""

from dual_space_controller.bag.errors import BagError, BagFormatError, BagWriteError, MessageDefinitionError
from dual_space_controller.bag.qos import QosProfile, QosTime
from dual_space_controller.bag.reader import (
    BagMessage,
    BagReader,
    DecodedMessage,
    Recovery,
    TopicInfo,
    recover_bag,
)
from dual_space_controller.bag.writer import BagSummary, BagWriter

__all__ = [
    'BagError', 'BagFormatError', 'BagMessage', 'BagReader', 'BagSummary', 'BagWriteError', 'BagWriter',
    'DecodedMessage', 'MessageDefinitionError', 'QosProfile', 'QosTime', 'Recovery', 'TopicInfo',
    'recover_bag',
]
