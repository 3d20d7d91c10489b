# mypy: allow-untyped-calls
"""One graph per run: named peers, publisher locks, duplicate nodes (application level, no DDS security).

A run is one graph: the plant must apply the commands of *its* controller only, the controller must act on *its*
plant's joint states and camera's image points, and a second graph on the same ROS_DOMAIN_ID must be refused,
not mixed in (issue 10: two experiments on one domain each drove the other's plant; a second publisher of
well-formed commands moved the arm). rclpy's MessageInfo carries no publisher GID, so a subscription cannot ask
"who sent this?". What it has is the graph (which node owns which endpoint, with its GID) and, per message, the
publication sequence number that the sending DDS writer counts up by one per message. :class:`PublisherLock`
combines the two:

* while the configured peer node is the only publisher of the topic, every message is accepted and its sequence
  number remembered;
* while another node also publishes on the topic (the graph says so, or a sequence number jumps backwards or far
  ahead, which a single writer never does), only messages that continue the remembered sequence (at most
  :data:`SEQUENCE_WINDOW` ahead; keep-last-1 subscriptions may skip a few) are accepted; the rest are refused and
  counted;
* when the peer's publisher is replaced (the peer restarted: a new writer counts from 1), the lock follows the
  new writer once the old one has been silent for :data:`RELOCK_SILENCE` (the graph may still list the dead
  writer for the length of its lease), provided every publisher of the topic is the peer's.

That decides what a message *is*, not who may speak: it is not authentication (anyone on the domain can publish
anything, and a writer that imitates the sequence could pass). Transport security is SROS2's job (README). The
checks that keep the graph whole at start-up are :func:`duplicate_nodes` (two nodes with this node's name: another
run on the domain) and :func:`missing_subscribers` (named peers have not subscribed yet).
"""

from __future__ import annotations

import time
from typing import Any

from rclpy.node import Node

#: How far ahead of the last accepted sequence number a message of the locked writer may be (keep-last-1 drops).
SEQUENCE_WINDOW = 1000
#: Longest interval between two looks at the graph (s); an anomaly in the sequence looks at once.
GRAPH_PERIOD = 0.2
#: The node name the graph gives an endpoint whose node it does not know yet (rmw's placeholder).
UNKNOWN_NODE = '_NODE_NAME_UNKNOWN_'
#: A locked writer silent this long (s) may be replaced by a new writer of the same peer (a restart).
RELOCK_SILENCE = 0.25


def full_name(name: str, namespace: str) -> str:
    """``/ns/name`` of a node."""
    ns = namespace.rstrip('/')
    return f'{ns}/{name}' if ns else f'/{name}'


def duplicate_nodes(node: Node) -> int:
    """How many other nodes on the domain have this node's fully qualified name."""
    me = full_name(node.get_name(), node.get_namespace())
    return sum(1 for n, ns in node.get_node_names_and_namespaces() if full_name(n, ns) == me) - 1


def another_run(node: Node) -> str | None:
    """The start-up failure when another node on the domain has this node's name (another run), else None."""
    if duplicate_nodes(node):
        return (f'another node named {node.get_fully_qualified_name()} is on this ROS_DOMAIN_ID '
                '(another run?): refusing to start; give each run its own ROS_DOMAIN_ID')
    return None


def subscriber_nodes(node: Node, topic: str) -> list[str]:
    """Fully qualified names of the nodes subscribed to ``topic``."""
    return [full_name(i.node_name, i.node_namespace) for i in node.get_subscriptions_info_by_topic(topic)]


def missing_subscribers(node: Node, topic: str, names: list[str]) -> list[str]:
    """The names among ``names`` (fully qualified; '' skipped) that have no subscription to ``topic`` yet."""
    subs = set(subscriber_nodes(node, topic))
    return [n for n in names if n and n not in subs]


class PublisherLock:
    """Accept messages on ``topic`` from the publisher of node ``peer`` only (see the module docstring).

    ``accept(seq)`` is called per message with its publication sequence number. ``refused`` counts what was
    refused; ``foreign`` lists the other publishers last seen.
    """

    def __init__(self, node: Node, topic: str, peer: str, *, look_in_turns: bool = True) -> None:
        self.node = node
        self.topic = topic
        self.peer = peer
        self.refused = 0
        self.relocks = 0
        self.foreign: list[str] = []
        self._peer_gids: list[tuple[int, ...]] = []
        self._all_gids: list[tuple[int, ...]] = []
        self._unknown_gids: list[tuple[int, ...]] = []
        self._gid: tuple[int, ...] | None = None      # the locked writer
        self._last_seq: int | None = None
        self._last_accepted = 0.0
        self._next_look = 0.0
        self._next_forced = 0.0
        #: The periodic look at the graph in a timer (the executor's turn, which a realtime loop gives in its slack),
        #: not in accept(): inside the input's handler the query (rclpy's get_publishers_info_by_topic, 0.05 ms
        #: warm, more in a loop) made the plant's deadline 0.2-0.47 ms late every GRAPH_PERIOD (measured
        #: 2026-12-21, README). One timer per node looks at one of its locks a firing (:class:`_Looker`).
        #: ``look_in_turns=False`` (a node without an executor, tests): accept() looks every GRAPH_PERIOD itself.
        self.timer = _Looker.of(node).add(self) if look_in_turns and peer else None

    @property
    def peer_publishers(self) -> int:
        """Publishers of the peer node on the topic at the last look."""
        return len(self._peer_gids)

    @property
    def locked(self) -> bool:
        """A writer is locked."""
        return self._gid is not None

    def look(self, force: bool = False) -> None:
        """Read the topic's publishers from the graph: every GRAPH_PERIOD s, or now (at most every 10 ms)."""
        now = time.monotonic()
        if now < (self._next_forced if force else self._next_look):
            return
        self.refresh(now)

    def refresh(self, now: float) -> None:
        """Read the topic's publishers from the graph now (``now``: time.monotonic())."""
        self._next_look, self._next_forced = now + GRAPH_PERIOD, now + 0.01
        infos = self.node.get_publishers_info_by_topic(self.topic)
        named = [(full_name(i.node_name, i.node_namespace), tuple(i.endpoint_gid)) for i in infos
                 if i.node_name != UNKNOWN_NODE]
        self._peer_gids = [g for n, g in named if n == self.peer]
        self._all_gids = [tuple(i.endpoint_gid) for i in infos]
        self._unknown_gids = [tuple(i.endpoint_gid) for i in infos if i.node_name == UNKNOWN_NODE]
        self.foreign = sorted(n for n, _ in named if n != self.peer)

    def _ours(self) -> bool:
        """A writer is locked and the graph names it the peer's, or nobody's yet."""
        return self._gid is not None and (self._gid in self._peer_gids or self._gid in self._unknown_gids)

    def accept(self, seq: int | None) -> bool:
        """Whether the message with publication sequence number ``seq`` comes from the locked writer."""
        if not self.peer:
            return True
        now = time.monotonic()
        if self.timer is None or not self._next_look:     # the first look, or no timer
            self.look()
        last = self._last_seq
        if self._ours() and seq is not None and last is not None and last < seq <= last + SEQUENCE_WINDOW:
            self._last_seq, self._last_accepted = seq, now
            return True
        self.look(force=True)
        if self._ours() and self._all_gids == [self._gid] and (seq is None or last is None or seq > last):
            self._last_seq, self._last_accepted = seq, now   # our writer alone, after a gap (skipped messages)
            return True
        if self._peer_gids and not self.foreign:
            # every publisher is the peer's. One: (re)lock to it. Several: a restarted peer whose dead writer the
            # graph still lists (until its lease ends): follow the new sequence once the locked one has been
            # silent for RELOCK_SILENCE s (a live second writer of the same name is refused at start-up)
            if len(self._peer_gids) == 1 or self._gid is None or now - self._last_accepted > RELOCK_SILENCE:
                if self._gid is not None and (len(self._peer_gids) > 1 or self._peer_gids[0] != self._gid):
                    self.relocks += 1
                self._gid = self._peer_gids[0] if len(self._peer_gids) == 1 else (self._gid or self._peer_gids[0])
                self._last_seq, self._last_accepted = seq, now
                return True
        if self._gid is None and not self.foreign and len(self._all_gids) == 1 and self._unknown_gids:
            # start-up: the graph knows the topic's only writer but not yet its node (the node names come on
            # their own discovery topic, which can lag behind the data). Refusing would lose a lockstep step
            # for good; lock to the sole writer -- a later look that names another node refuses what follows.
            self._gid = self._unknown_gids[0]
            self._last_seq, self._last_accepted = seq, now
            return True
        self.refused += 1
        return False

    def describe(self) -> dict[str, Any]:
        """Status key-values."""
        return {f'{self.topic} foreign publishers': ', '.join(self.foreign) or 'none',
                f'{self.topic} refused (foreign)': self.refused}


class _Looker:
    """One steady timer per node for its locks' periodic looks at the graph.

    One lock a firing, in turn, every GRAPH_PERIOD / n: each lock is looked at every GRAPH_PERIOD, and an executor
    turn holds at most one query (the controller's two locks, made together, would otherwise look in the same
    turn, which a realtime loop gives between its answer and the next joint state).
    """

    @classmethod
    def of(cls, node: Any) -> _Looker:
        """The node's looker (made with its first lock, kept by the node)."""
        looker = getattr(node, '_publisher_lock_looker', None)
        if looker is None:
            looker = cls(node)
            node._publisher_lock_looker = looker
        return looker

    def __init__(self, node: Any) -> None:
        from dual_space_controller.ros.process import steady_clock

        self.locks: list[PublisherLock] = []
        self._next = 0
        self.timer = node.create_timer(GRAPH_PERIOD, self._fire, clock=steady_clock())

    def add(self, lock: PublisherLock) -> Any:
        """Look at ``lock`` too; the timer."""
        self.locks.append(lock)
        self.timer.timer_period_ns = round(GRAPH_PERIOD * 1e9 / len(self.locks))
        return self.timer

    def _fire(self) -> None:
        lock = self.locks[self._next % len(self.locks)]
        self._next += 1
        lock.refresh(time.monotonic())
