# mypy: allow-untyped-calls
# (rclpy in Jazzy leaves Node.get_logger, QoSProfile, publish etc. unannotated.)
"""The ``replay`` node: republishes a bag's messages with their recorded timing, optionally with ``/clock``.

Usage::

    replay [<bag>] [--rate R] [--start-offset S] [--topics T ...] [--remap old:=new ...] [--loop]
           [--clock [HZ]] [--delay S] [--wait-for-subscribers S] [--wait-for-all-acked S]
           [--queue-depth N] [--ros-args ...]

Every option is also a ROS parameter of the node (``bag``, ``rate``, ``start_offset``, ``topics``, ``remap``,
``loop``, ``clock_hz``, ``delay``, ``wait_for_subscribers``, ``wait_for_all_acked``, ``queue_depth``), so a
``--params-file`` works too; command-line options win over ``--ros-args -p``.

Messages are published as the serialized bytes stored in the bag (``Publisher.publish`` takes ``bytes`` and
hands them to ``rcl_publish_serialized_message``), in log-time order, message *k* at wall time
``t_start + (log_time_k - log_time_first - start_offset) / rate``. Topics are published under their recorded
name, or the ``remap`` name, with the QoS their publishers offered when recorded if those offers agree
(rosbag2's rule; otherwise reliable/volatile), history keep_last ``queue_depth``.

With ``--clock HZ`` (``clock_hz`` > 0) the node publishes ``rosgraph_msgs/Clock`` on ``/clock`` HZ times per
wall second, carrying the bag time of the playback position, ``log_time_first + start_offset +
(t - t_start) * rate``; nodes with ``use_sim_time:=true`` then run on the recorded time. (A ``/clock`` topic
recorded in the bag is not replayed in that case.)

The node exits when the bag has been played (unless ``--loop``), optionally after waiting for reliable
subscribers to acknowledge (``--wait-for-all-acked``); SIGINT/SIGTERM stop it cleanly (exit status 0).
``main()`` is :func:`~dual_space_controller.ros.process.run_node`, as every node's: :meth:`Replayer.run` plays
in a thread while the executor spins, so the node's parameter services answer during playback.

**Damaged bags are refused up front.** Before anything is published, every chunk of the bag is read once
(decompressed, CRC-checked: :meth:`~dual_space_controller.bag.reader.BagReader.verify`); a damaged chunk
makes the node exit 1 with one line naming it (``replay: error: ...: chunk 5 of 12 (bytes ...) is
unreadable: ...``), nothing played; ``recover_bag BAG NEW`` writes a bag of the readable messages, which
plays. A bag whose recorder was killed (no summary) is read up to its last complete chunk and played with a
warning saying so. Should a read still fail while playing (the file changed), the node stops publishing,
says how many messages it had published, and exits 1.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from builtin_interfaces.msg import Time
from rclpy.duration import Duration
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from dual_space_controller.bag.errors import BagError, BagFormatError, DamagedBagError
from dual_space_controller.bag.qos import QosProfile, QosTime, adapt_offer_to_recorded, load_qos
from dual_space_controller.bag.reader import BagReader, get_message_class
from dual_space_controller.bag.tables import REPLAY_PARAMS
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.ros.params import declare_params, validate_on_set
from dual_space_controller.ros.process import run_node, spin_until_shutdown

__all__ = ['CLOCK_TOPIC', 'DEFAULT_CLOCK_HZ', 'REPLAY_PARAMS', 'ReplayStats', 'Replayer', 'main', 'parse_args',
           'qos_to_rclpy', 'split_ros_args']

CLOCK_TOPIC = '/clock'
DEFAULT_CLOCK_HZ = 40.0  # as ros2 bag play --clock without a value


def qos_to_rclpy(offer: QosProfile | None, depth: int) -> QoSProfile:
    """An rclpy publisher profile from a recorded offer (None: reliable, volatile), keep_last ``depth``."""
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth)
    if offer is None:
        return qos
    qos.reliability = ReliabilityPolicy.BEST_EFFORT if offer.reliability == 'best_effort' \
        else ReliabilityPolicy.RELIABLE
    qos.durability = DurabilityPolicy.TRANSIENT_LOCAL if offer.durability == 'transient_local' \
        else DurabilityPolicy.VOLATILE

    def duration(t: QosTime) -> Duration | None:
        # Infinite or unspecified: leave the middleware default (infinite).
        return None if t.is_infinite or t.is_unspecified else Duration(nanoseconds=t.nanoseconds)

    if (d := duration(offer.deadline)) is not None:
        qos.deadline = d
    if (d := duration(offer.lifespan)) is not None:
        qos.lifespan = d
    if offer.liveliness == 'manual_by_topic':
        qos.liveliness = LivelinessPolicy.MANUAL_BY_TOPIC
    elif offer.liveliness == 'automatic':
        qos.liveliness = LivelinessPolicy.AUTOMATIC
    if (d := duration(offer.liveliness_lease_duration)) is not None:
        qos.liveliness_lease_duration = d
    return qos


@dataclass
class ReplayStats:
    """What :meth:`Replayer.play` did."""

    published: dict[str, int] = field(default_factory=dict)
    clocks: int = 0
    loops: int = 0
    max_late_s: float = 0.0
    late: int = 0  # messages published more than 1 ms after their due time
    stopped: bool = False


class Replayer(Node):
    """Plays a bag (see the module docstring); construct, then call :meth:`play`.

    Raises ConfigError naming the parameter for a bad parameter, an unknown topic or an unreadable bag, and
    BagFormatError naming the chunk for a bag with a damaged chunk (see the module docstring).
    """

    _reader: BagReader  # set in __init__ (which raises if the bag cannot be opened)

    def __init__(self, node_name: str = 'replay', **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        try:
            self.params = p = declare_params(self, REPLAY_PARAMS)
            self.add_on_set_parameters_callback(validate_on_set(REPLAY_PARAMS))
            try:
                self._reader = BagReader(p['bag'])
            except BagFormatError as e:
                raise ConfigError('bag', p['bag'], str(e)) from e
            damaged = self._reader.verify()
            if damaged:
                raise DamagedBagError(f'{p["bag"]}: {len(damaged)} damaged chunk(s), nothing played; the first: '
                                      f'{damaged[0]} ({DamagedBagError.HINT.replace("BAG", p["bag"])})')
            self._setup(p)
        except Exception:
            self.destroy_node()
            raise

    def _setup(self, p: dict[str, Any]) -> None:
        reader = self._reader
        info = reader.topics()
        if not reader.complete:
            for r in reader.recovery:
                self.get_logger().warning(f'incomplete bag: {r}')
        wanted = list(p['topics']) or list(info)
        unknown = [t for t in wanted if t not in info]
        if unknown:
            raise ConfigError('topics', p['topics'], f'not in the bag: {", ".join(unknown)} '
                              f'(it has {", ".join(info) or "no topics"})')
        self.clock_hz: float = p['clock_hz']
        if self.clock_hz > 0 and CLOCK_TOPIC in wanted:
            self.get_logger().warning(f'not replaying the recorded {CLOCK_TOPIC}: --clock publishes it')
            wanted.remove(CLOCK_TOPIC)
        remap = dict(r.split(':=', 1) for r in p['remap'])
        stray = [old for old in remap if old not in info]
        if stray:
            raise ConfigError('remap', p['remap'], f'renames topics not in the bag: {", ".join(stray)}')
        self.topics = wanted
        self.rate: float = p['rate']
        self.start_offset_ns = round(p['start_offset'] * 1e9)
        self.loop: bool = p['loop']
        self._bag_publishers: dict[str, Publisher] = {}
        for topic in wanted:
            try:
                offers = load_qos(info[topic].offered_qos_profiles)
            except BagFormatError as e:
                self.get_logger().warning(f'{topic}: recorded QoS unreadable ({e}); using reliable/volatile')
                offers = []
            qos = qos_to_rclpy(adapt_offer_to_recorded(offers), p['queue_depth'])
            try:
                cls = get_message_class(info[topic].type_name)
            except BagError as e:
                raise ConfigError('topics', topic, f'cannot be played: {e}') from e
            self._bag_publishers[topic] = self.create_publisher(cls, remap.get(topic, topic), qos)
        self._clock_pub = self.create_publisher(Clock, CLOCK_TOPIC, 10) if self.clock_hz > 0 else None
        self._delay: float = p['delay']
        self._wait: float = p['wait_for_subscribers']
        self._wait_acked: float = p['wait_for_all_acked']

    def destroy_node(self) -> None:
        """Close the bag, then destroy the node."""
        reader: BagReader | None = getattr(self, '_reader', None)
        if reader is not None:
            reader.close()
        super().destroy_node()

    # -- playing -----------------------------------------------------------------------------------------
    def wait_for_subscribers(self, timeout_s: float, stop: threading.Event) -> bool:
        """Wait until every publisher has a subscriber, up to ``timeout_s``; True if they all have one."""
        deadline = time.monotonic() + timeout_s
        pubs = list(self._bag_publishers.values()) + ([self._clock_pub] if self._clock_pub else [])
        while True:
            if all(p.get_subscription_count() > 0 for p in pubs):
                return True
            if time.monotonic() >= deadline or stop.wait(0.01):
                return False

    def play(self, stop: threading.Event | None = None, progress: dict[str, int] | None = None) -> ReplayStats:
        """Publish the bag (repeatedly if ``loop``) until done or ``stop`` is set; return statistics.

        ``progress['messages']``, if given, counts the messages published so far. Raises BagFormatError if
        the bag cannot be read while playing.
        """
        stop = stop or threading.Event()
        stats = ReplayStats(published={t: 0 for t in self.topics})
        reader = self._reader
        if self._wait > 0 and not self.wait_for_subscribers(self._wait, stop):
            self.get_logger().warning(
                f'not every topic has a subscriber after {self._wait} s; playing anyway')
        if self._delay > 0 and stop.wait(self._delay):
            stats.stopped = True
            return stats
        bag_start = reader.start_time_ns + self.start_offset_ns
        clock_period_ns = round(1e9 / self.clock_hz) if self.clock_hz > 0 else 0
        last_played = bag_start
        self.get_logger().info(
            f'playing {len(self.topics)} topic(s) of {reader.path} from +{self.start_offset_ns / 1e9:g} s at '
            f'rate {self.rate:g}' + (f', /clock at {self.clock_hz:g} Hz' if clock_period_ns else ''))
        while not stop.is_set():
            wall_start = time.monotonic_ns()
            next_clock = wall_start
            for m in reader.messages(self.topics):
                if m.log_time_ns < bag_start:
                    continue
                due = wall_start + round((m.log_time_ns - bag_start) / self.rate)
                while clock_period_ns and next_clock <= due:
                    if not self._sleep_until(next_clock, stop):
                        break
                    self._publish_clock(bag_start + round((next_clock - wall_start) * self.rate))
                    stats.clocks += 1
                    next_clock += clock_period_ns
                if not self._sleep_until(due, stop):
                    break
                late = (time.monotonic_ns() - due) / 1e9
                if late > 1e-3:
                    stats.late += 1
                stats.max_late_s = max(stats.max_late_s, late)
                self._bag_publishers[m.topic].publish(m.data)
                stats.published[m.topic] += 1
                if progress is not None:
                    progress['messages'] += 1
                last_played = m.log_time_ns
            if stop.is_set() or not self.loop:
                break
            stats.loops += 1
        stats.stopped = stop.is_set()
        if clock_period_ns and not stats.stopped:
            self._publish_clock(last_played)  # the clock ends at the last message played
            stats.clocks += 1
        if self._wait_acked > 0:
            # Across processes an acknowledgement may wait for the writer's next heartbeat (Fast DDS: 3 s).
            deadline = time.monotonic() + self._wait_acked
            for pub in self._bag_publishers.values():
                if pub.qos_profile.reliability == ReliabilityPolicy.RELIABLE:
                    left = max(deadline - time.monotonic(), 0.0)
                    if not pub.wait_for_all_acked(Duration(nanoseconds=round(left * 1e9))):
                        self.get_logger().warning(f'{pub.topic_name}: not acknowledged by every subscriber')
        self.get_logger().info(
            f'played {sum(stats.published.values())} messages'
            + (f', {stats.clocks} clock messages' if clock_period_ns else '')
            + (f'; {stats.late} more than 1 ms late (max {stats.max_late_s * 1e3:.1f} ms)'
               if stats.late else ''))
        return stats

    def run(self, executor: Executor) -> int:
        """The executable's loop: :meth:`play` in a thread while ``executor`` spins (parameter services).

        SIGINT/SIGTERM (context shutdown) stop the playback: 0. A read error while playing: one line on
        stderr, 1.
        """
        stop = threading.Event()
        failure: list[BaseException] = []
        played = {'messages': 0}

        def play() -> None:
            try:
                self.play(stop, progress=played)
            except BagError as e:
                failure.append(e)

        thread = threading.Thread(target=play, name='replay', daemon=True)
        thread.start()
        try:
            spin_until_shutdown(executor, until=lambda: not thread.is_alive())
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            stop.set()
            thread.join()
        if failure:
            hint = f'; {DamagedBagError.HINT}' if isinstance(failure[0], DamagedBagError) else ''
            print(f'replay: error: {failure[0]} (stopped after {played["messages"]} messages{hint})',
                  file=sys.stderr, flush=True)
            return 1
        return 0

    @staticmethod
    def _sleep_until(t_ns: int, stop: threading.Event) -> bool:
        """Sleep until monotonic time ``t_ns``; False if stopped meanwhile."""
        remaining = (t_ns - time.monotonic_ns()) / 1e9
        if remaining > 0:
            return not stop.wait(remaining)
        return not stop.is_set()

    def _publish_clock(self, t_ns: int) -> None:
        if self._clock_pub is not None:
            sec, nsec = divmod(max(t_ns, 0), 1_000_000_000)
            self._clock_pub.publish(Clock(clock=Time(sec=sec, nanosec=nsec)))


def parse_args(argv: Sequence[str]) -> list[Parameter]:
    """Command-line options (without ``--ros-args``) -> parameter overrides for :class:`Replayer`."""
    ap = argparse.ArgumentParser(prog='replay', description='Republish an MCAP bag with its recorded timing.')
    ap.add_argument('bag', nargs='?', help='bag directory or .mcap file (or the parameter bag, e.g. from a '
                    '--params-file)')
    ap.add_argument('--rate', type=float, help='playback speed factor (default 1)')
    ap.add_argument('--start-offset', type=float, metavar='S', help='start S seconds into the bag')
    ap.add_argument('--topics', nargs='+', metavar='T', help='play only these topics')
    ap.add_argument('--remap', nargs='+', metavar='OLD:=NEW', help='publish topic OLD as NEW')
    ap.add_argument('--loop', action='store_true', default=None, help='repeat until stopped')
    ap.add_argument('--clock', type=float, nargs='?', const=DEFAULT_CLOCK_HZ, metavar='HZ',
                    help=f'publish /clock from the recorded times (default {DEFAULT_CLOCK_HZ:g} Hz)')
    ap.add_argument('--delay', type=float, metavar='S', help='wait S seconds before playing')
    ap.add_argument('--wait-for-subscribers', type=float, metavar='S',
                    help='wait up to S seconds for a subscriber on every topic')
    ap.add_argument('--wait-for-all-acked', type=float, metavar='S',
                    help='at the end, wait up to S seconds for reliable subscribers to acknowledge')
    ap.add_argument('--queue-depth', type=int, metavar='N', help='publisher history depth (default 100)')
    a = ap.parse_args(list(argv))
    values = {'bag': a.bag, 'rate': a.rate, 'start_offset': a.start_offset, 'topics': a.topics,
              'remap': a.remap, 'loop': a.loop, 'clock_hz': a.clock, 'delay': a.delay,
              'wait_for_subscribers': a.wait_for_subscribers, 'wait_for_all_acked': a.wait_for_all_acked,
              'queue_depth': a.queue_depth}
    return [Parameter(k, value=v) for k, v in values.items() if v is not None]


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Split ``argv[1:]`` into (our options, ROS arguments): ROS arguments are ``--ros-args ... [--]`` blocks.

    rcl would take a bare ``old:=new`` outside those blocks for a (deprecated) remapping rule, so the
    ``--remap old:=new`` options must not reach it.
    """
    ours: list[str] = []
    ros: list[str] = []
    inside = False
    for token in argv[1:]:
        if token == '--ros-args':
            inside = True
            ros.append(token)
        elif inside and token == '--':
            inside = False
            ros.append(token)
        elif inside:
            ros.append(token)
        else:
            ours.append(token)
    return ours, ros


def main(args: Sequence[str] | None = None) -> int:
    """Play a bag (``run_node``).

    Exit status 0 when done or stopped by SIGINT/SIGTERM; 1 (one line on stderr) for a bad parameter, an
    unreadable or damaged bag, or a read error while playing; 2 for bad command-line options.
    """
    argv = list(sys.argv if args is None else args)
    ours, ros = split_ros_args(argv)
    overrides = parse_args(ours)
    return run_node(lambda: Replayer(parameter_overrides=overrides), [argv[0], *ros], prog='replay')


if __name__ == '__main__':
    sys.exit(main())
