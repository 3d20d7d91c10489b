"""The parameter tables of the bag nodes, ``recorder`` and ``replay``, as plain data (no rclpy).

The nodes (:mod:`~dual_space_controller.bag.recorder_node`, :mod:`~dual_space_controller.bag.replay_node`)
declare them through the one parameter bridge, :func:`~dual_space_controller.ros.params.declare_params`;
the reference documentation (``docs/parameters.md``) is generated from the same tables.
"""

from __future__ import annotations

from dual_space_controller.core.params import ParamSpec, ParamTable
from dual_space_controller.ros.tables import executor_spec

RECORDER_PARAMS = ParamTable('recorder', [
    ParamSpec('output', 'string', '',
              'bag directory to create (must not exist or be empty); empty: bags/recording-<timestamp>',
              read_only=True),
    ParamSpec('topics', 'string_array', [],
              'topics to record (relative names are expanded in the node namespace); empty: every topic '
              'discovered', length=0, read_only=True),
    ParamSpec('exclude_topics', 'string_array', [], 'topics never to record', length=0, read_only=True),
    ParamSpec('include_hidden_topics', 'bool', False,
              'with topics empty, also record hidden topics (a name part starting with _)', read_only=True),
    ParamSpec('discovery_period', 'double', 1.0, 'period of the graph scan for new topics', units='s',
              min=0.01, max=3600.0, read_only=True),
    ParamSpec('max_chunk_duration', 'double', 0.5,
              'an MCAP chunk is written when its first message is this old; bounds the loss on SIGKILL',
              units='s', min=0.001, max=3600.0, read_only=True),
    ParamSpec('chunk_size', 'integer', 1 << 20, 'an MCAP chunk is written when it holds this much data',
              units='bytes', min=1024, max=1 << 30, read_only=True),
    ParamSpec('compression', 'string', 'zstd', 'compression of the MCAP chunks', choices=('zstd', 'none'),
              read_only=True),
    ParamSpec('queue_depth', 'integer', 5000, 'history depth (keep_last) of each subscription: how many '
              'messages per topic wait for a recorder that is briefly starved of CPU', units='messages', min=1,
              max=1_000_000, read_only=True),
    ParamSpec('batch_period', 'double', 0.005, 'the executable takes every waiting message of every topic this '
              'often and writes them in receive-time order (one wake-up per batch instead of one per message)',
              units='s', min=0.0005, max=1.0, read_only=True),
    executor_spec(),
])


def _check_remap(values: list[str]) -> str | None:
    """Each entry old:=new."""
    for v in values:
        old, sep, new = v.partition(':=')
        if not sep or not old or not new:
            return f'each entry must be old:=new, not {v!r}'
    return None


def _check_bag(value: str) -> str | None:
    """Not empty."""
    return None if value else 'must name a bag directory or .mcap file'


REPLAY_PARAMS = ParamTable('replay', [
    ParamSpec('bag', 'string', '', 'bag directory or .mcap file to play', read_only=True, check=_check_bag),
    ParamSpec('rate', 'double', 1.0, 'playback speed factor (2: twice as fast)', min=0.0, min_exclusive=True,
              max=1000.0, read_only=True),
    ParamSpec('start_offset', 'double', 0.0, 'start this long after the first message of the bag', units='s',
              min=0.0, read_only=True),
    ParamSpec('topics', 'string_array', [], 'topics to play (empty: all)', length=0, read_only=True),
    ParamSpec('remap', 'string_array', [], 'topic renames, each old:=new', length=0, read_only=True,
              check=_check_remap),
    ParamSpec('loop', 'bool', False, 'start again at the end, until stopped', read_only=True),
    ParamSpec('clock_hz', 'double', 0.0, 'publish /clock from the recorded times at this rate (0: off)',
              units='Hz', min=0.0, max=10000.0, read_only=True),
    ParamSpec('delay', 'double', 0.0, 'wait this long after creating the publishers before playing',
              units='s', min=0.0, max=3600.0, read_only=True),
    ParamSpec('wait_for_subscribers', 'double', 0.0,
              'before playing, wait up to this long until every played topic has a subscriber', units='s',
              min=0.0, max=3600.0, read_only=True),
    ParamSpec('wait_for_all_acked', 'double', 0.0,
              'at the end, wait up to this long until reliable subscribers acknowledged all (0: no wait)',
              units='s', min=0.0, max=3600.0, read_only=True),
    ParamSpec('queue_depth', 'integer', 100, 'history depth (keep_last) of each publisher', units='messages',
              min=1, max=1_000_000, read_only=True),
    executor_spec(),
])
