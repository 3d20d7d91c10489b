"""rosbag2-compatible MCAP bags: writer, reader, recovery, and the ``recorder`` and ``replay`` nodes.

The libraries (:mod:`.writer`, :mod:`.reader`, :mod:`.recover`, :mod:`.msgdefs`, :mod:`.qos`) and the nodes'
parameter tables (:mod:`.tables`) do not import rclpy; only the node modules (:mod:`.recorder_node`,
:mod:`.replay_node`) do.
"""

from dual_space_controller.bag.errors import (
    BagError,
    BagFormatError,
    BagWriteError,
    DamagedBagError,
    MessageDefinitionError,
)
from dual_space_controller.bag.qos import QosProfile, QosTime
from dual_space_controller.bag.reader import (
    BagMessage,
    BagReader,
    DamagedChunk,
    DecodedMessage,
    Recovery,
    TopicInfo,
)
from dual_space_controller.bag.recover import recorder_failure, recover_bag, recovery_notes
from dual_space_controller.bag.writer import BagSummary, BagWriter

__all__ = [
    'BagError', 'BagFormatError', 'BagMessage', 'BagReader', 'BagSummary', 'BagWriteError', 'BagWriter',
    'DamagedBagError', 'DamagedChunk', 'DecodedMessage', 'MessageDefinitionError', 'QosProfile', 'QosTime',
    'Recovery', 'TopicInfo', 'recorder_failure', 'recover_bag', 'recovery_notes',
]
