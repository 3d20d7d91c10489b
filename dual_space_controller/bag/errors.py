"""The bag tools' exceptions, under the package's :class:`~dual_space_controller.core.errors.DscError`."""

from __future__ import annotations

from dual_space_controller.core.errors import DscError


class BagError(DscError):
    """Base of every error the bag tools raise on purpose."""


class BagFormatError(BagError, ValueError):
    """A file or directory is not a readable rosbag2/MCAP bag; the message names the path and the defect."""


class DamagedBagError(BagFormatError):
    """A chunk of a complete bag file cannot be read (bad CRC, undecodable data); the message names it."""

    #: What a tool adds for its user.
    HINT = 'recover_bag BAG NEW writes a bag of its readable messages'


class BagWriteError(BagError, RuntimeError):
    """A bag cannot be written (directory exists, unknown topic, writer closed, ...)."""


class MessageDefinitionError(BagError, LookupError):
    """A message type's definition (.msg/.idl) or type hash cannot be found through the ament index."""
