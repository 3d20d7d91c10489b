# mypy: allow-untyped-calls
"""The ``recorder`` node: records topics, type-agnostic, as serialized messages into a rosbag2 MCAP bag.

Usage::

    recorder --ros-args -p output:=bags/run1 -p "topics:=[/joint_states, /effort_controller/commands]"
    recorder                      # every topic it discovers, into bags/recording-<timestamp>

Subscriptions are raw (``raw=True``): the CDR bytes rclpy receives go unchanged into
:class:`~dual_space_controller.bag.writer.BagWriter`. A topic is subscribed once it has a publisher: its
type comes from the graph; the requested reliability/durability are adapted to what its publishers offer
(rosbag2's rule: reliable/transient_local only if every publisher offers it), and the publishers' offered
profiles and type hash go into the bag. The graph is re-scanned every ``discovery_period`` s, so topics
that appear later are recorded from then on.

Times, per message (ns since the epoch, system clock):

* ``log_time`` = receive time: the ``received_timestamp`` the middleware stamps on arrival (rmw
  MessageInfo), or ``time.time_ns()`` in the callback if the middleware gives none;
* ``publish_time`` = the sender's ``source_timestamp`` (rmw MessageInfo: the publisher's clock when it
  published), or the receive time if unavailable.

rclpy (Jazzy) hands a subscription callback the MessageInfo dict when the callback takes two arguments
(``Subscription.CallbackType.WithMessageInfo``; ``Executor._take_subscription``). Jazzy's
``rclpy.experimental.EventsExecutor`` (C++) calls such a callback with one argument, the ``(message, info)``
tuple, instead of two (seen with rclpy 7.1.x: a two-argument callback fails there). So the callback here is
``on_message(msg, info=None)``, which rclpy would classify as message-only, and the subscription's
``_callback_type`` is set to ``WithMessageInfo`` after creation; the callback unpacks the tuple when it gets
one. Both executors thus deliver the MessageInfo (tested with both).

Per-topic received/written counters are logged at the end and stored in ``metadata.yaml``'s
``custom_data`` (``recorder.received.<topic>``, ``recorder.written.<topic>``).

SIGINT and SIGTERM close the bag with its summary; the process exits 0, or 1 with one line on stderr
(``recorder: error: ...``, e.g. ``cannot close bag bags/x: No space left on device``) when the bag could not be
closed or messages could not be written; :func:`~dual_space_controller.bag.recover.recorder_failure` reads
that line back for a runner. ``main()`` is :func:`~dual_space_controller.ros.process.run_node` (as every node's):
the executor comes from :func:`~dual_space_controller.ros.process.make_executor` (parameter ``executor``,
EventsExecutor by default, driven by ``spin_once(timeout)``), and :meth:`Recorder.run` spins until shutdown,
then closes the bag. :class:`Recorder` can also be embedded in another process: add it to an executor, and
call :meth:`Recorder.close` (or ``destroy_node``) at the end; or, with ``polled=True``, let it ride along with the
loop of that process's node (:func:`~dual_space_controller.ros.polling.run_loop`: its subscriptions are ``inputs``
that never wake the loop; with ``trigger``, only a message of that topic takes and writes the others, so the
recorder works when the loop's owner has just published it), and call :meth:`Recorder.end_of_run` at the end
(``controller_recorder`` does both).

What a SIGKILL loses: the writer's open chunk (at most ``max_chunk_duration`` s of messages, see
:mod:`~dual_space_controller.bag.writer`), plus what the middleware had received but the executor not yet
handed to the callback (normally well under a millisecond's worth); the bag then has no summary and no
metadata.yaml, and :class:`~dual_space_controller.bag.reader.BagReader` or
:func:`~dual_space_controller.bag.recover.recover_bag` recover the rest.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from rclpy import logging as rclpy_logging
from rclpy.duration import Duration
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.expand_topic_name import expand_topic_name
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription
from rclpy.topic_endpoint_info import TopicEndpointInfo
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden

from dual_space_controller.bag.errors import BagError
from dual_space_controller.bag.qos import QosProfile, QosTime, adapt_request_to_offers
from dual_space_controller.bag.reader import get_message_class
from dual_space_controller.bag.recover import RECORDER_ERROR_PREFIX
from dual_space_controller.bag.tables import RECORDER_PARAMS
from dual_space_controller.bag.writer import BagSummary, BagWriter
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.ros.params import declare_params, validate_on_set
from dual_space_controller.ros.polling import Input, PolledSubscription
from dual_space_controller.ros.process import run_node, running, spin_once_guarded, spin_until_shutdown

__all__ = ['RECORDER_PARAMS', 'Recorder', 'TopicCounters', 'default_output', 'main', 'qos_from_rclpy']

_UINT32 = 0xFFFFFFFF

def _times(info: dict[str, Any] | None) -> tuple[int, int, int]:
    """(log time, publish time, sequence) of a message from its MessageInfo (see the module docstring)."""
    if not info:
        return time.time_ns(), 0, 0
    return (info.get('received_timestamp') or time.time_ns(), info.get('source_timestamp') or 0,
            (info.get('publication_sequence_number') or 0) & _UINT32)


def default_output() -> str:
    """``bags/recording-<YYYYmmdd-HHMMSS>`` relative to the working directory."""
    return f'bags/recording-{datetime.now().strftime("%Y%m%d-%H%M%S")}'


def qos_from_rclpy(profile: QoSProfile) -> QosProfile:
    """An rclpy QoS profile (e.g. a publisher's offer from the graph) in rosbag2's vocabulary."""

    def t(d: Duration) -> QosTime:
        sec, nsec = divmod(d.nanoseconds, 1_000_000_000)
        return QosTime(sec, nsec)

    return QosProfile(
        history=profile.history.name.lower(), depth=int(profile.depth),
        reliability=profile.reliability.name.lower(), durability=profile.durability.name.lower(),
        deadline=t(profile.deadline), lifespan=t(profile.lifespan),
        liveliness=profile.liveliness.name.lower(),
        liveliness_lease_duration=t(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


@dataclass
class TopicCounters:
    """Messages of one topic: received by the callback, written into the bag, failed to write."""

    received: int = 0
    written: int = 0
    failed: int = 0


class Recorder(Node):
    """Records topics into a rosbag2 MCAP bag (see the module docstring).

    Raises ConfigError (naming the parameter) for a bad parameter and BagError if the bag cannot be
    created. Node keyword arguments (``context``, ``parameter_overrides``, ``namespace``, ``cli_args``...)
    are passed to :class:`rclpy.node.Node`.
    """

    _writer: BagWriter  # set in __init__ (which raises if it cannot be created)

    def __init__(self, node_name: str = 'recorder', *, polled: bool = False, trigger: str = '',
                 **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self._polled = polled
        self._trigger = self.resolve_topic_name(trigger) if trigger else ''
        self._polled_inputs: list[Input] = []     # every polled subscription, with the handler that holds its messages
        #: what the loop of a process it rides along in (:func:`~dual_space_controller.ros.polling.run_loop`) takes:
        #: every subscription, or, with a ``trigger`` topic, that one (its message takes and writes the others)
        self.inputs: list[Input] = []
        self._last_log_time = 0
        self._lock = threading.Lock()
        self._subs: dict[str, Subscription] = {}
        self._counters: dict[str, TopicCounters] = {}
        self._skipped: set[str] = set()
        self._summary: BagSummary | None = None
        self._first_write_error: str | None = None
        self._held: list[tuple[int, str, bytes, int, int, TopicCounters]] = []
        self._timer: Any = None
        try:
            self.params = declare_params(self, RECORDER_PARAMS)
            self.add_on_set_parameters_callback(validate_on_set(RECORDER_PARAMS))
            p = self.params
            self._explicit = [self._expand('topics', t) for t in p['topics']]
            self._exclude = {self._expand('exclude_topics', t) for t in p['exclude_topics']}
            self._writer = BagWriter(p['output'] or default_output(), chunk_size=p['chunk_size'],
                                     max_chunk_duration_s=p['max_chunk_duration'],
                                     compression=p['compression'])
        except Exception:
            self.destroy_node()
            raise
        self.get_logger().info(
            f'recording {"topics " + ", ".join(self._explicit) if self._explicit else "every topic"} '
            f'into {self._writer.bag_dir} (chunks: <= {p["max_chunk_duration"]} s, <= {p["chunk_size"]} B, '
            f'{p["compression"]})')
        self._timer = self.create_timer(p['discovery_period'], self.discover)
        self.discover()

    def _expand(self, param: str, topic: str) -> str:
        try:
            return expand_topic_name(topic, self.get_name(), self.get_namespace())
        except Exception as e:  # rclpy raises several types for invalid names
            raise ConfigError(param, topic, f'is not a valid topic name: {e}') from e

    # -- properties --------------------------------------------------------------------------------------
    @property
    def bag_dir(self) -> Path:
        """The bag directory being written."""
        return self._writer.bag_dir

    @property
    def subscribed_topics(self) -> list[str]:
        """Topics subscribed so far."""
        with self._lock:
            return list(self._subs)

    def counters(self) -> dict[str, TopicCounters]:
        """A copy of the per-topic counters."""
        with self._lock:
            return {k: TopicCounters(v.received, v.written, v.failed) for k, v in self._counters.items()}

    # -- discovery ---------------------------------------------------------------------------------------
    def discover(self) -> None:
        """Subscribe to every wanted topic that has publishers and is not yet recorded."""
        if self._summary is not None:
            return
        names_types = dict(self.get_topic_names_and_types())
        candidates: Sequence[str] = self._explicit or sorted(names_types)
        for topic in candidates:
            if topic in self._subs or topic in self._exclude or topic in self._skipped:
                continue
            if not self._explicit and not self.params['include_hidden_topics'] \
                    and topic_or_service_is_hidden(topic):
                continue
            types = names_types.get(topic)
            if not types:
                continue
            if len(types) > 1:
                self.get_logger().error(f'not recording {topic}: it has several types ({", ".join(types)})')
                self._skipped.add(topic)
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue  # only subscriptions so far: wait for a publisher, whose offer decides the QoS
            self._subscribe(topic, types[0], publishers)

    def _subscribe(self, topic: str, type_name: str, publishers: list[TopicEndpointInfo]) -> None:
        offers = [qos_from_rclpy(info.qos_profile) for info in publishers]
        reliability, durability = adapt_request_to_offers(offers)
        if len({o.reliability for o in offers}) > 1 or len({o.durability for o in offers}) > 1:
            self.get_logger().warning(
                f'publishers of {topic} offer different QoS: requesting {reliability}/{durability}, which '
                'reaches all of them')
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.params['queue_depth'],
                         reliability=ReliabilityPolicy.RELIABLE if reliability == 'reliable'
                         else ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if durability == 'transient_local'
                         else DurabilityPolicy.VOLATILE)
        digest = str(publishers[0].topic_type_hash)
        try:
            msg_class = get_message_class(type_name)
            self._writer.add_topic(topic, type_name, qos=offers,
                                   type_hash=None if digest == 'INVALID' else digest)
        except BagError as e:
            self.get_logger().error(f'not recording {topic}: {e}')
            self._skipped.add(topic)
            return
        counters = TopicCounters()
        sub: Any
        if self._polled:      # the executable: taken in batches by run() (ros/polling.py)
            sub = PolledSubscription(self, msg_class, topic, qos)
            held = Input(sub, self._holder(topic, counters), wakes=False, deferred=True)
            self._polled_inputs.append(held)
            if not self._trigger:
                self.inputs = [*self.inputs, held]
            elif topic == self._trigger:
                self.inputs = [Input(sub, self._on_trigger(held.handler), wakes=False, deferred=True)]
        else:
            sub = self.create_subscription(msg_class, topic, self._callback(topic, counters), qos, raw=True)
            # Ask for the MessageInfo with a callback that also accepts one argument (see the module docstring).
            if hasattr(Subscription, 'CallbackType'):
                sub._callback_type = Subscription.CallbackType.WithMessageInfo
        with self._lock:
            self._subs[topic] = sub
            self._counters[topic] = counters
        self.get_logger().info(f'recording {topic} [{type_name}] ({reliability}, {durability}, '
                               f'{len(publishers)} publisher(s))')

    def _write(self, topic: str, raw: bytes, log_time: int, publish_time: int, sequence: int,
               counters: TopicCounters) -> None:
        """Write one message, counted; a failed write is counted and the first one logged.

        The log time never goes back: messages of different topics are taken in an order that may differ from
        their receive times by a few microseconds.
        """
        log_time = max(log_time, self._last_log_time)
        self._last_log_time = log_time
        try:
            self._writer.write(topic, raw, log_time, publish_time or log_time, sequence)
        except BagError as e:
            counters.failed += 1
            if counters.failed == 1:
                self.get_logger().error(f'cannot write a message of {topic}: {e}')
                if self._first_write_error is None:
                    self._first_write_error = str(e)
            return
        counters.written += 1

    def _callback(self, topic: str, counters: TopicCounters) -> Any:
        def on_message(msg: Any, info: Any = None) -> None:
            if info is None and type(msg) is tuple:
                msg, info = msg
            counters.received += 1
            self._write(topic, msg, *_times(info), counters)

        return on_message

    # -- riding along with another node's loop (ros/polling.run_loop) --------------------------------------
    def _holder(self, topic: str, counters: TopicCounters) -> Any:
        held = self._held

        def on_message(raw: bytes, info: dict[str, Any]) -> None:
            counters.received += 1
            log_time, publish_time, sequence = _times(info)
            held.append((log_time, topic, raw, publish_time, sequence, counters))
        return on_message

    def _on_trigger(self, hold: Any) -> Any:
        def on_trigger(raw: bytes, info: dict[str, Any]) -> None:
            hold(raw, info)
            for i in self._polled_inputs:
                if i.handler is not hold:
                    for m in i.sub.take_all():
                        i.handler(*m)
        return on_trigger

    def after_inputs(self) -> None:
        """After the loop took the inputs: write what it took, in receive-time order."""
        if self._held:
            self._write_held()

    def next_deadline(self) -> None:
        """No deadlines: the recorder takes what the loop's owner wakes for."""
        return None

    def finished(self) -> bool:
        """Never: it records until the process ends."""
        return False

    def _write_held(self, received_by: int | None = None) -> int:
        """Write the held messages received by ``received_by`` (ns; None: all) in receive-time order; how many."""
        batch = self._held
        batch.sort(key=lambda m: m[0])
        cut = len(batch) if received_by is None else \
            next((i for i, m in enumerate(batch) if m[0] > received_by), len(batch))
        for log_time, topic, raw, publish_time, sequence, counters in batch[:cut]:
            self._write(topic, raw, log_time, publish_time, sequence, counters)
        del batch[:cut]
        return cut

    # -- closing -----------------------------------------------------------------------------------------
    def close(self) -> BagSummary:
        """Stop recording, close the bag (summary, metadata.yaml with counters), log counts; idempotent."""
        if self._summary is not None:
            return self._summary
        writer: BagWriter | None = getattr(self, '_writer', None)
        if writer is None:
            raise BagError('the recorder has no bag (its construction failed)')
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None
        if self._polled:
            try:
                self._take_batch(final=True)     # what arrived since the last batch
            except Exception as e:  # the middleware may refuse takes once the context is shut down
                self.get_logger().warning(f'last batch not taken: {e}')
        with self._lock:
            subs = list(self._subs.values())
        for sub in subs:
            if isinstance(sub, PolledSubscription):
                sub.destroy()
            else:
                self.destroy_subscription(sub)
        counters = self.counters()
        for topic, c in counters.items():
            writer.custom_data[f'recorder.received.{topic}'] = str(c.received)
            writer.custom_data[f'recorder.written.{topic}'] = str(c.written)
        writer.custom_data['recorder.node'] = self.get_fully_qualified_name()
        error: BagError | None = None
        try:
            summary = writer.close()
        except BagError as e:
            error = e
            summary = writer.close()   # closing again returns what the first close attempted, without raising
        self._summary = summary
        # After SIGINT/SIGTERM the context is shut down: a logger that is not the node's does not try /rosout.
        logger = self.get_logger() if self.context.ok() else rclpy_logging.get_logger(f'{self.get_name()}.bag')
        if error is None:
            logger.info(f'closed {summary.mcap_path}: {summary.message_count} messages, '
                        f'{summary.chunk_count} chunks')
        else:
            logger.error(f'{error}; {summary.message_count} messages were given to the bag')
        for topic, c in counters.items():
            logger.info(f'  {topic}: received {c.received}, written {c.written}'
                        + (f', FAILED {c.failed}' if c.failed else ''))
        if error is not None:
            raise error
        return summary

    # -- the executable's batches ------------------------------------------------------------------------
    def _take_batch(self, *, final: bool = False) -> int:
        """Take every waiting message of every topic; write those received before the batch began, in order.

        A message that arrives while the batch is being taken may be taken before one that arrived earlier on a
        topic already taken; so messages received after the batch's start are held for the next batch, and the
        bag's log times (= receive times) never go back (``mcap doctor`` clean). ``final``: write everything.
        """
        start = time.time_ns()
        for i in self._polled_inputs:
            for raw, info in i.sub.take_all():
                i.handler(raw, info)
        return self._write_held(None if final else start)

    def _run_batches(self, executor: Executor) -> None:
        """Sleep a batch period, take and write a batch, let the executor serve discovery and parameters."""
        period = float(self.params['batch_period'])
        ctx = executor.context
        next_batch = time.monotonic()
        while running(ctx):
            next_batch += period
            delay = next_batch - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_batch = time.monotonic()     # fell behind: no catch-up burst
            self._take_batch()
            spin_once_guarded(executor, 0.0)

    def run(self, executor: Executor) -> int:
        """The executable's loop: record until SIGINT/SIGTERM (or shutdown), then close the bag.

        The executable subscribes outside the executor and takes every topic's messages in batches
        (``batch_period``), in receive-time order (:meth:`_take_batch`); embedded in another process (added to
        any executor), the recorder records from its subscriptions' callbacks instead.

        Returns 0, or 1 after one line on stderr (``recorder: error: ...``) when the bag could not be closed
        (e.g. No space left on device) or messages could not be written.
        """
        try:
            if self._polled:
                self._run_batches(executor)
            else:
                spin_until_shutdown(executor)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        return self.end_of_run()

    def end_of_run(self) -> int:
        """Close the bag; 0, or 1 after one line on stderr (``recorder: error: ...``) as :meth:`run` says.

        :func:`~dual_space_controller.ros.process.run_node` calls it for a recorder that rides along with another
        node of its process (``controller_recorder``).
        """
        errors: list[str] = []
        try:
            self.close()
        except BagError as e:
            errors.append(str(e))
        counters = self.counters()
        failed = sum(c.failed for c in counters.values())
        if failed:
            received = sum(c.received for c in counters.values())
            errors.append(f'{failed} of {received} messages could not be written'
                          + ('' if errors else f' ({self._first_write_error})'))
        if errors:   # one line, the cause first
            print(f'{RECORDER_ERROR_PREFIX}{"; ".join(errors)}', file=sys.stderr, flush=True)
        return 1 if errors else 0

    def destroy_node(self) -> None:
        """Close the bag (if open), then destroy the node."""
        if getattr(self, '_writer', None) is not None and self._summary is None:
            try:
                self.close()
            except BagError as e:
                self.get_logger().error(f'closing the bag failed: {e}')
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    """Run the recorder until SIGINT/SIGTERM (``run_node``).

    Exit status 0, or 1 (one line on stderr) for a bad parameter, a bag that cannot be created or closed, or
    messages that could not be written.
    """
    return run_node(lambda: Recorder(polled=True), args, prog='recorder')


if __name__ == '__main__':
    sys.exit(main())
