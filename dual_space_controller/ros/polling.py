# mypy: allow-untyped-calls
"""Polled subscriptions and a wait set: the nodes' own loops take their 1 kHz inputs directly, one wake a period.

Why (measured, ``bench/bench_ros.py`` and issue 9): on this machine every message delivered through an
executor costs its receiver 60-120 us of CPU (middleware thread, wake-up, take, callback), and a node of the
1 kHz loop receives two or three such messages per period; with a recorder beside them the graph asked for more
CPU than two cores have, and the realtime loop fell behind. A real-time node does not let an executor wake it
for every message: its loop blocks until the one input it needs (the plant: its deadline; the controller: the
joint state; the camera: its frame time), then *takes* whatever else arrived meanwhile without waiting for it.
So the loop topics are subscribed here, outside any executor (:class:`PolledSubscription`: an rcl subscription of
the node, so the graph shows it under the node's name, that no executor knows), and waited on with
:class:`WaitSet`. The node's executor (parameter services, status timers, markers) is spun by the loop itself
now and then, at low rate (``executor.spin_once(0)`` every few periods).

A message taken here comes with rmw's MessageInfo (``source_timestamp``, ``received_timestamp``,
``publication_sequence_number``), so a loop that takes a command at its deadline still knows when it arrived.
"""

from __future__ import annotations

import sys
import time
import weakref
from collections import deque
from collections.abc import Sequence
from typing import Any, Protocol, TypeVar

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile
from rclpy.type_support import check_is_valid_msg_type

from dual_space_controller.core.errors import ConfigError

_N = TypeVar('_N')


class PolledSubscription:
    """A raw subscription of ``node`` that no executor serves: :meth:`take` returns ``(bytes, info)`` or None."""

    def __init__(self, node: Node, msg_type: Any, topic: str, qos: QoSProfile) -> None:
        check_is_valid_msg_type(msg_type)
        self.msg_type = msg_type
        self.topic = node.resolve_topic_name(topic)
        bus = _BUSES.get(node.context)
        self._bus = bus if bus is not None and bus.serves(self.topic, node) else None
        # in-process delivery keeps what the middleware would (keep-last N: the newest N)
        depth = int(qos.depth) if qos.history != HistoryPolicy.KEEP_ALL else None
        if self._bus is not None:      # the middleware's copies are never taken: keep one (a full history is slow)
            qos = QoSProfile(depth=1, history=qos.history, reliability=qos.reliability, durability=qos.durability)
        with node.handle:
            self.handle = _rclpy.Subscription(node.handle, msg_type, self.topic, qos.get_c_qos_profile())
        self._destroyed = False
        #: in-process delivery (:class:`LocalBus`): the messages of this process's publishers, taken from here
        self.local: deque[tuple[bytes, dict[str, Any]]] | None = None
        if self._bus is not None:
            self._bus.add(self, depth)

    def take(self) -> tuple[bytes, dict[str, Any]] | None:
        """The oldest message not taken yet (serialized) and its MessageInfo, or None."""
        if self.local is not None:           # served by a LocalBus: the middleware's copies are never taken
            return self.local.popleft() if self.local else None
        got = self.handle.take_message(self.msg_type, True)
        return None if got is None else (got[0], got[1])

    def take_all(self) -> list[tuple[bytes, dict[str, Any]]]:
        """Every message waiting, oldest first."""
        if self.local is not None:
            out_local = list(self.local)
            self.local.clear()
            return out_local
        out: list[tuple[bytes, dict[str, Any]]] = []
        while True:
            got = self.handle.take_message(self.msg_type, True)
            if got is None:
                return out
            out.append((got[0], got[1]))

    def get_publisher_count(self) -> int:
        """Matched publishers."""
        return int(self.handle.get_publisher_count())

    def destroy(self) -> None:
        """Release the rcl subscription (before the node is destroyed)."""
        if not self._destroyed:
            self._destroyed = True
            if self._bus is not None:
                self._bus.remove(self)
            self.handle.destroy_when_not_in_use()


# ---------------------------------------------------------------------------------------------------------
# In-process delivery

_BUSES: weakref.WeakKeyDictionary[Any, LocalBus] = weakref.WeakKeyDictionary()
#: How often a tapped publisher counts its subscriptions again (a new one elsewhere waits at most this long, ns).
REMOTE_RECOUNT_NS = 5_000_000


class LocalBus:
    """Hands a message published in this process straight to the polled subscriptions of this process.

    In-process runs (``experiment --in-process``) put plant, camera, controller and collector on one loop; through
    the middleware every message then cost its receiver a wake-up of that loop, the wait set and a take (in
    lockstep, half of a step's time: README, benchmarks). With a bus on the context, a tapped publisher
    (:meth:`tap`) appends the serialized message, with a MessageInfo of its own (source = received = the publish
    time, the publication sequence number counted per publisher from 1 as the DDS writer counts it), to every
    polled subscription of the topic in the context; :func:`run_loop` takes those instead of the middleware's
    copies. As rclcpp's intra-process publish, the message goes through the middleware only while the topic has
    subscriptions the bus does not serve (recounted every :data:`REMOTE_RECOUNT_NS`: recorders and tools elsewhere
    see everything), and always when the publisher is transient local (a later subscriber gets the last messages
    from the middleware's history). That middleware copy of a message handed over here (not transient local) is
    *deferred* (:meth:`send_deferred`): :func:`run_loop` sends it when it has nothing else to do, before it
    blocks, so a recorder's copy of the plant's marker is not on the path of the step the camera's copy serves
    (a publish to a subscriber in another process is the dearest thing a node does in a step here: the
    plant's ``marker_to_state_published`` hop, ``bench/bench_ros.py``);
    each publisher's messages keep their order (a direct publish sends what it deferred first). The
    subscriptions stay in DDS (the graph, the matching and the peer checks see them as before) with a history of
    one (their copies are never taken, and a full deep history made every publish slow), so a publisher in
    another process is not heard on such a topic.

    ``topics``: serve only the polled subscriptions of these topics (names as the nodes write them; resolved by
    each subscribing node); the others are ordinary middleware subscriptions. A process that hosts some nodes of
    the graph (``sim_hardware``: the plant and the camera) hands over the topics it publishes itself and hears
    the others (the commands) from the middleware. None: every topic (``experiment --in-process``).
    ``defer``: topics whose messages go to the middleware only when the loop has nothing else to do, whoever
    subscribes (``sim_hardware``: ``/clock``, which only recorders and tools read, not the step's next hop).
    """

    def __init__(self, topics: Sequence[str] | None = None, defer: Sequence[str] = ()) -> None:
        self.subs: dict[str, list[PolledSubscription]] = {}
        self.topics = None if topics is None else tuple(topics)
        self.defer = tuple(defer)
        self.delivered = 0                       #: messages handed over (to every subscription: once each)
        #: the middleware's copies of handed-over messages, not sent yet: (publish, serialized, pending counter)
        self.deferred: deque[tuple[Any, bytes, list[int]]] = deque()

    def serves(self, topic: str, node: Node) -> bool:
        """Whether a polled subscription of ``node`` on ``topic`` (resolved) is served from here."""
        return self.topics is None or any(node.resolve_topic_name(t) == topic for t in self.topics)

    def add(self, sub: PolledSubscription, depth: int | None = None) -> None:
        """Serve ``sub`` from here, keeping its newest ``depth`` messages (None: all).

        A polled subscription made in the bus's context registers itself with its QoS depth: what the
        middleware's keep-last history would keep for a loop that does not take its messages.
        """
        sub.local = deque(maxlen=depth)
        self.subs.setdefault(sub.topic, []).append(sub)

    def remove(self, sub: PolledSubscription) -> None:
        """No more messages for ``sub`` (destroyed)."""
        subs = self.subs.get(sub.topic, [])
        if sub in subs:
            subs.remove(sub)

    def tap(self, node: Node) -> None:
        """Every publisher of ``node`` delivers here too (call before the node publishes on a loop topic)."""
        for pub in node.publishers:
            if getattr(pub, '_dsc_tapped', False):
                continue
            defer = any(node.resolve_topic_name(t) == pub.topic_name for t in self.defer)
            pub.publish = self._tapped(pub, defer)  # type: ignore[method-assign]
            pub._dsc_tapped = True                  # type: ignore[attr-defined]

    def _tapped(self, pub: Any, defer: bool) -> Any:
        from rclpy.serialization import serialize_message

        publish, topic, subs, count = pub.publish, pub.topic_name, self.subs, [0]
        remote = [0, 0]                  # subscriptions not served here, and when to count them again (ns)
        # transient local (status, static markers): always through the middleware, which keeps the last ones
        # for subscribers that come later
        latched = pub.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
        monotonic_ns, time_ns = time.monotonic_ns, time.time_ns

        pending = [0]                    # this publisher's messages in self.deferred
        deferred = self.deferred

        def serialized(msg: Any) -> bytes:
            return msg if isinstance(msg, bytes) else serialize_message(msg)

        def tapped(msg: Any) -> None:
            targets = subs.get(topic) or ()
            now = monotonic_ns()
            if latched:
                remote[0] = 1
            elif now >= remote[1]:
                remote[0], remote[1] = pub.get_subscription_count() - len(targets), now + REMOTE_RECOUNT_NS
            count[0] += 1
            raw = None
            if targets:
                stamp = time_ns()
                raw = serialized(msg)
                info = {'source_timestamp': stamp, 'received_timestamp': stamp,
                        'publication_sequence_number': count[0], 'reception_sequence_number': count[0]}
                for s in targets:
                    s.local.append((raw, info))     # type: ignore[union-attr]
                self.delivered += len(targets)
            # as rclcpp's intra-process publish: through the middleware only for the subscriptions elsewhere; the
            # copy of a message handed over here (or of a deferred topic) waits until the loop has nothing else to
            # do (send_deferred), a transient-local one never waits
            if remote[0] <= 0:
                return
            if latched or not (targets or defer):
                if pending[0]:                  # its deferred messages first: the middleware keeps their order
                    self.send_deferred()
                publish(msg)
                return
            pending[0] += 1
            deferred.append((publish, raw if raw is not None else serialized(msg), pending))
        return tapped

    def send_deferred(self) -> int:
        """Publish through the middleware what :meth:`tap`'s publishers deferred, oldest first; how many."""
        n = 0
        deferred = self.deferred
        while deferred:
            publish, raw, pending = deferred.popleft()
            pending[0] -= 1
            publish(raw)
            n += 1
        return n


def send_deferred(context: Any) -> None:
    """What the :class:`LocalBus` of ``context`` deferred, sent now (nothing without a bus)."""
    bus = _BUSES.get(context)
    if bus is not None:
        bus.send_deferred()


def enable_local_delivery(context: Any, topics: Sequence[str] | None = None, defer: Sequence[str] = ()) -> LocalBus:
    """The :class:`LocalBus` of ``context`` (made on the first call, with ``topics`` and ``defer``).

    Polled subscriptions made from now on in ``context`` use it (those of its topics).
    """
    bus = _BUSES.get(context)
    if bus is None:
        bus = _BUSES[context] = LocalBus(topics, defer)
    elif (bus.topics, bus.defer) != (None if topics is None else tuple(topics), tuple(defer)):
        raise ValueError(f'the context has a LocalBus for topics {bus.topics} deferring {bus.defer}, not {topics} '
                         f'deferring {tuple(defer)}')
    return bus


def tap_lockstep_node(node: _N, bus: LocalBus, prog: str, instead: str) -> _N:
    """``node`` with its publishers tapped into ``bus``, for an executable that composes lockstep nodes.

    A node not in lockstep is destroyed and refused (ConfigError naming ``mode``: "PROG runs lockstep only;
    INSTEAD"): in realtime each node owns its process, CPU and priority.
    """
    n: Any = node           # a plant, camera or controller node (``lockstep``, ``mode``)
    if not n.lockstep:
        n.destroy_node()
        raise ConfigError('mode', n.mode, f'{prog} runs lockstep only; {instead}')
    bus.tap(n)
    return node


class WaitSet:
    """Blocks until one of some polled subscriptions has a message, or a timeout (an rcl wait set)."""

    def __init__(self, node: Node, subs: Sequence[PolledSubscription]) -> None:
        self.subs = list(subs)
        self._ws = _rclpy.WaitSet(len(self.subs), 0, 0, 0, 0, 0, node.context.handle)

    def wait(self, timeout_ns: int) -> bool:
        """Wait at most ``timeout_ns`` (>= 0) for a message on any of the subscriptions; True if one is ready."""
        ws = self._ws
        ws.clear_entities()
        for s in self.subs:
            ws.add_subscription(s.handle)
        ws.wait(max(0, int(timeout_ns)))
        return any(ws.is_ready('subscription', i) for i in range(len(self.subs)))


# ---------------------------------------------------------------------------------------------------------
# The loop that drives one or several nodes


class Input:
    """A polled input of a node: its subscription, the handler of each message, whether it wakes the loop.

    ``deferred``: not taken in the last stretch before a deadline (an input the deadline's action does not
    need, e.g. the plant's latency probe: taking it there delayed every published state).
    """

    __slots__ = ('deferred', 'handler', 'sub', 'wakes')

    def __init__(self, sub: PolledSubscription, handler: Any, *, wakes: bool, deferred: bool = False) -> None:
        self.sub = sub
        self.handler = handler
        self.wakes = wakes
        self.deferred = deferred


class WallLimit:
    """A node's ``max_wall_time`` (s; 0: none), counted from its construction."""

    def __init__(self, seconds: float) -> None:
        self.seconds = float(seconds)
        self._start = time.monotonic()
        self.reached = False           #: latched by :meth:`check`

    def check(self) -> bool:
        """True once: at the first call past the limit (``reached`` stays True from then on)."""
        if self.seconds > 0 and not self.reached and time.monotonic() - self._start > self.seconds:
            self.reached = True
            return True
        return False


def run_node_loop(executor: Any, node: Any, prog: str) -> int:
    """Drive one loop node until it is finished; the exit status (1 for a start-up failure).

    The other loop nodes of ``executor`` ride along (``controller_recorder``: the recorder). Afterwards the node's
    realtime set-up (``node.rt``) is undone and a start-up failure (``node.failure``) is logged and printed on
    stderr as ``PROG: error: ...``.
    """
    try:
        run_loop(executor, [node, *(n for n in loop_nodes(executor) if n is not node)])
    finally:
        node.rt.stop()
    if node.failure is not None:
        node.get_logger().error(node.failure)
        print(f'{prog}: error: {node.failure}', file=sys.stderr, flush=True)
        return 1
    return 0


def destroy_inputs(inputs: Sequence[Input]) -> None:
    """Release the polled subscriptions of a node (call before ``Node.destroy_node``)."""
    for i in inputs:
        i.sub.destroy()


class LoopNode(Protocol):
    """What :func:`run_loop` drives: polled inputs, and optionally deadlines (monotonic ns)."""

    inputs: list[Input]

    def next_deadline(self) -> int | None:
        """The next time the node must act (monotonic ns), or None (driven by its inputs only)."""
        ...

    def on_deadline(self, now: int) -> None:
        """Act at (just after) the deadline."""
        ...

    def finished(self) -> bool:
        """The node's run is over (the loop ends when every node's is)."""
        ...


#: How often the loop lets the executor serve services, timers and the rest (s).
SERVICE_PERIOD_NS = 10_000_000
#: A loop with deadlines gives the executor its turn only this long or longer before the next one (ns): the turn
#: (a status message, path markers, parameter services) must not run into a deadline. Right after a deadline's
#: action there is most of a period; the turn waits for that moment.
SERVICE_SLACK_NS = 500_000
#: ... unless the turn is this late (a period shorter than the slack would starve the services otherwise).
SERVICE_OVERDUE_NS = 100_000_000
#: A loop without deadlines whose node answers a periodic input (``answered_ns``: the controller's last command)
#: has its slack right after an answer, when the next input is most of a period away: the turn comes within this
#: long of an answer (ns; the controller's turns: ~0.05 ms median, ~0.5 ms p99, its stats' ``executor_turn``) ...
ANSWER_SLACK_NS = 200_000
#: ... or when the node has not answered for this long (no periodic input now: start-up, a stopped plant).
ANSWER_IDLE_NS = 5_000_000
#: Longest single wait (the loop looks at the context, deadlines and the executor at least this often).
MAX_WAIT_NS = 50_000_000


#: Messages taken between two looks at the clock while draining.
DRAIN_CHECK_EVERY = 16


def _drain(inputs: Sequence[Input], until_ns: int) -> int:
    """Take every waiting message of every input and hand it to its handler; the number taken.

    Stops early once ``time.monotonic_ns() >= until_ns`` (looked at every :data:`DRAIN_CHECK_EVERY` messages):
    a handler may cause the next message (lockstep: the plant's state answers a command, whose answer is the
    next command), and a drain without a bound would then never return to the loop -- the services and
    timers of the process, its deadlines and its end would wait for the whole run (they did: parameter
    services unanswered for the length of a lockstep run). What is left is taken in the next pass.
    """
    n = 0
    monotonic_ns = time.monotonic_ns
    while True:
        for i in inputs:
            q = i.sub.local
            if q is not None:                  # in-process delivery (LocalBus)
                while q:
                    raw, info = q.popleft()
                    i.handler(raw, info)
                    n += 1
                    if n % DRAIN_CHECK_EVERY == 0 and monotonic_ns() >= until_ns:
                        return n
                continue
            take = i.sub.handle.take_message
            msg_type = i.sub.msg_type
            while True:
                got = take(msg_type, True)
                if got is None:
                    break
                i.handler(got[0], got[1])
                n += 1
                if n % DRAIN_CHECK_EVERY == 0 and monotonic_ns() >= until_ns:
                    return n
        # a handler's publish may have handed a message to an input served earlier in this pass
        if not any(i.sub.local for i in inputs) or monotonic_ns() >= until_ns:
            return n


def _earliest_deadline(nodes: Sequence[LoopNode]) -> int | None:
    due: int | None = None
    for n in nodes:
        d = n.next_deadline()
        if d is not None and (due is None or d < due):
            due = d
    return due


def _in_slack(nodes: Sequence[LoopNode], due: int | None, margin_ns: int, now: int) -> bool:
    """Whether the executor's turn may run now: far enough from the next deadline, or right after an answer."""
    if due is not None:
        return due - margin_ns - now >= SERVICE_SLACK_NS
    return all(not ANSWER_SLACK_NS < now - a < ANSWER_IDLE_NS
               for a in (getattr(n, 'answered_ns', None) for n in nodes) if a is not None)


def _after_inputs(nodes: Sequence[LoopNode]) -> None:
    for n in nodes:
        hook = getattr(n, 'after_inputs', None)
        if hook is not None:
            hook()


def run_loop(executor: Any, nodes: Sequence[LoopNode], *, margin_ns: int = 100_000,
             idle: Any = None) -> None:
    """Drive ``nodes`` until the first is finished or the context shuts down (the loop of every node process).

    The first node owns the loop; the others (in-process runs: every node of the executor) ride along.

    Each pass takes every message waiting on every input (oldest first, input by input, in the order the nodes
    list them) and hands it to its handler, then calls each node's ``after_inputs()`` if it has one (a realtime
    controller steps there, once, on the newest joint state); then acts on a deadline that has come; then
    blocks: in the wait set of the waking inputs until the next deadline minus ``margin_ns`` (then in a sleep
    to the deadline itself, and the inputs are taken once more just before acting), or until the executor is
    due, at most
    :data:`MAX_WAIT_NS`. The executor (services, timers) is spun without waiting every
    :data:`SERVICE_PERIOD_NS`, by a loop with deadlines only when the next one is :data:`SERVICE_SLACK_NS` away
    (so in practice right after acting on one), by one whose node answers a periodic input (``answered_ns``) only
    right after an answer (:data:`ANSWER_SLACK_NS`) or after a pause in its answers (:data:`ANSWER_IDLE_NS`).
    Nothing polls: with no input and no deadline the loop sleeps.
    Before it blocks, and when it ends, it sends what the context's :class:`LocalBus` deferred.
    ``idle()``, if given, is called once a pass (e.g. to check a wall-clock limit; return True to stop).
    """
    ctx = executor.context
    try:
        _run_loop(executor, nodes, margin_ns, idle, _BUSES.get(ctx))
    finally:
        if ctx.ok():
            send_deferred(ctx)


def _run_loop(executor: Any, nodes: Sequence[LoopNode], margin_ns: int, idle: Any, bus: LocalBus | None) -> None:
    import time as _time

    from dual_space_controller.ros.process import running, spin_once_guarded
    from dual_space_controller.ros.realtime import sleep_until

    monotonic_ns = _time.monotonic_ns
    ctx = executor.context
    owner = nodes[0]
    turns = getattr(owner, 'executor_turns', None)   # a Histogram of the executor's turns (ns), if it keeps one
    lists: list[int] = []
    inputs: list[Input] = []
    needed: list[Input] = []
    queues: list[deque[tuple[bytes, dict[str, Any]]]] = []
    waitset: WaitSet | None = None
    next_service = 0
    while running(ctx):
        if [id(n.inputs) for n in nodes] != lists:       # a node's inputs changed (a subscription made late)
            lists = [id(n.inputs) for n in nodes]
            inputs = [i for n in nodes for i in n.inputs]
            needed = [i for i in inputs if not i.deferred]
            queues = [i.sub.local for i in inputs if i.sub.local is not None]     # in-process delivery
            # an input served by the LocalBus wakes the loop through its queue (filled in this thread); the
            # middleware's copy of its message (sent for subscribers elsewhere) is never taken, and in the wait set
            # it would keep the loop from ever blocking
            waiting = [i.sub for i in inputs if i.wakes and i.sub.local is None]
            waitset = WaitSet(owner, waiting) if waiting else None   # type: ignore[arg-type]
        due = _earliest_deadline(nodes)
        # drain until the executor or the earliest deadline is due
        took = _drain(inputs, next_service if due is None else min(next_service, due - margin_ns))
        if took:
            _after_inputs(nodes)
        if owner.finished() or (idle is not None and idle()):
            return
        if took:
            due = _earliest_deadline(nodes)        # a handler may have moved a deadline
        now = monotonic_ns()
        if due is not None and now >= due - margin_ns:
            sleep_until(due)
            if _drain(needed, due + margin_ns):   # what arrived in the last stretch: before acting on the deadline
                _after_inputs(nodes)
            now = monotonic_ns()
            for n in nodes:
                d = n.next_deadline()
                if d is not None and now >= d:
                    n.on_deadline(now)
            continue
        service_now = now >= next_service
        if service_now and (_in_slack(nodes, due, margin_ns, now)
                            or now - next_service >= SERVICE_OVERDUE_NS):   # periods too short for the slack
            next_service = now + SERVICE_PERIOD_NS
            spin_once_guarded(executor, 0.0)
            turned, now = now, monotonic_ns()
            if turns is not None:
                turns.add(now - turned)
            service_now = False
        # a turn that waits for the next deadline's slack does not shorten the wait (that would poll)
        service_wait = MAX_WAIT_NS if service_now else next_service - now
        timeout = min(MAX_WAIT_NS, service_wait, (due - margin_ns - now) if due is not None else MAX_WAIT_NS)
        if timeout <= 0 or any(queues):       # in-process messages not taken yet
            continue
        if bus is not None and bus.deferred:  # the middleware's copies of what was handed over: nothing else to do
            bus.send_deferred()
            continue
        if waitset is not None:
            waitset.wait(timeout)
        else:
            sleep_until(now + timeout)


def loop_nodes(executor: Any) -> list[Any]:
    """The nodes of ``executor`` that have polled inputs."""
    return [n for n in executor.get_nodes() if hasattr(n, 'inputs')]


def spin_once(executor: Any, timeout_sec: float) -> int:
    """One turn for nodes embedded in an executor that nobody's :func:`run_loop` drives (tests, tools).

    Takes every waiting message of every loop node of ``executor``, then spins the executor once (for the other
    nodes' callbacks, services and timers), then takes again; returns how many messages the loop nodes took.
    Use it instead of ``executor.spin_once`` when a controller, plant or camera node shares your executor.
    """
    from dual_space_controller.ros.process import spin_once_guarded

    nodes = loop_nodes(executor)
    took = _drain([i for n in nodes for i in n.inputs], time.monotonic_ns() + SERVICE_PERIOD_NS)
    if took:
        _after_inputs(nodes)
    spin_once_guarded(executor, timeout_sec)
    nodes = loop_nodes(executor)
    more = _drain([i for n in nodes for i in n.inputs], time.monotonic_ns() + SERVICE_PERIOD_NS)
    if more:
        _after_inputs(nodes)
    send_deferred(executor.context)
    return took + more
