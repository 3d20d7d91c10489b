"""Publisher locks (ros/peers.py): a node acts on its configured peer's messages only.

The lock decides from the graph (which node owns which publisher) and the messages' publication sequence
numbers; a fake node stands in for the graph, a fake clock for time.
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from dual_space_controller.ros import peers


@dataclass
class _Info:
    node_name: str
    node_namespace: str
    endpoint_gid: list[int]


class _Graph:
    """A node whose publishers on the topic are ``pubs``: (node name, gid)."""

    def __init__(self) -> None:
        self.pubs: list[tuple[str, int]] = []

    def get_publishers_info_by_topic(self, topic: str) -> list[_Info]:
        return [_Info(name, '/', [gid]) for name, gid in self.pubs]


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> list[float]:
    now = [100.0]
    monkeypatch.setattr(peers.time, 'monotonic', lambda: now[0])
    return now


def _advance(clock: list[float], dt: float = 0.011) -> None:
    clock[0] += dt      # past the forced-look rate limit


def test_peer_alone_every_message_is_accepted(clock):
    g = _Graph()
    g.pubs = [('controller', 1)]
    lock = peers.PublisherLock(g, '/cmd', '/controller', look_in_turns=False)
    assert all(lock.accept(s) for s in range(1, 50))
    assert lock.accept(500), 'a gap (a starved subscriber skipped messages) of the locked writer alone'
    assert lock.refused == 0


def test_a_foreign_publisher_is_refused_and_ours_go_on(clock):
    g = _Graph()
    g.pubs = [('controller', 1)]
    lock = peers.PublisherLock(g, '/cmd', '/controller', look_in_turns=False)
    for s in range(1, 101):
        assert lock.accept(s)
    g.pubs.append(('rogue', 2))
    _advance(clock)
    ours, theirs = 101, 1
    for _ in range(50):             # interleaved: the rogue's counter is its own
        assert lock.accept(ours)
        _advance(clock)
        assert not lock.accept(theirs)
        ours, theirs = ours + 1, theirs + 1
    assert lock.refused == 50 and lock.foreign == ['/rogue']
    assert not lock.accept(ours + 5000), 'a jump far ahead while contested is not ours'


def test_nothing_is_accepted_from_a_stranger_alone(clock):
    g = _Graph()
    g.pubs = [('rogue', 2)]
    lock = peers.PublisherLock(g, '/cmd', '/controller', look_in_turns=False)
    assert not lock.accept(1) and not lock.accept(2)


def test_a_restarted_peer_is_followed_once_the_old_writer_is_silent(clock):
    g = _Graph()
    g.pubs = [('controller', 1)]
    lock = peers.PublisherLock(g, '/cmd', '/controller', look_in_turns=False)
    for s in range(1, 300):
        assert lock.accept(s)
    g.pubs.append(('controller', 7))        # the new process; the graph still lists the killed one
    _advance(clock, 0.05)
    assert not lock.accept(1), 'the old writer spoke 50 ms ago: not yet'
    _advance(clock, peers.RELOCK_SILENCE)
    assert lock.accept(2) and lock.accept(3) and lock.relocks == 1
    g.pubs = [('controller', 7)]            # the old writer's lease ended
    _advance(clock, peers.GRAPH_PERIOD)
    assert lock.accept(4)


def test_no_peer_configured_accepts_anything(clock):
    g = _Graph()
    g.pubs = [('a', 1), ('b', 2)]
    lock = peers.PublisherLock(g, '/cmd', '')
    assert lock.accept(1) and lock.accept(1) and lock.accept(None)


def test_the_sole_writer_whose_node_the_graph_does_not_know_yet_is_accepted_until_named(clock):
    """Start-up: the node names come on their own discovery topic and can lag behind the data (a lockstep run lost
    its first marker, and deadlocked, when such a message was refused). The topic's only writer, not yet named,
    is locked to; once the graph names it another node, what follows is refused."""
    g = _Graph()
    g.pubs = [(peers.UNKNOWN_NODE, 1)]
    lock = peers.PublisherLock(g, '/marker', '/scara_plant', look_in_turns=False)
    assert lock.accept(1) and lock.accept(2)
    g.pubs = [('scara_plant', 1)]                   # named: ours
    _advance(clock, peers.GRAPH_PERIOD)
    assert all(lock.accept(s) for s in range(3, 20)) and lock.refused == 0
    g2 = _Graph()
    g2.pubs = [(peers.UNKNOWN_NODE, 7)]
    lock2 = peers.PublisherLock(g2, '/marker', '/scara_plant', look_in_turns=False)
    assert lock2.accept(1)
    g2.pubs = [('rogue', 7)]                        # named: a stranger
    _advance(clock, peers.GRAPH_PERIOD)
    assert not lock2.accept(2) and not lock2.accept(3) and lock2.foreign == ['/rogue']
    g3 = _Graph()
    g3.pubs = [(peers.UNKNOWN_NODE, 1), (peers.UNKNOWN_NODE, 2)]
    lock3 = peers.PublisherLock(g3, '/marker', '/scara_plant', look_in_turns=False)
    assert not lock3.accept(1), 'two unnamed writers: not known'


class _FakeTimer:
    def __init__(self, period: float, callback) -> None:
        self.timer_period_ns = round(period * 1e9)
        self.callback = callback


class _NodeWithTimers(_Graph):
    """A fake node that also makes timers (kept, not run) and counts the graph queries."""

    def __init__(self) -> None:
        super().__init__()
        self.timers: list[_FakeTimer] = []
        self.queries = 0

    def create_timer(self, period: float, callback: object, clock: object = None) -> object:
        timer = _FakeTimer(period, callback)
        self.timers.append(timer)
        return timer

    def get_publishers_info_by_topic(self, topic: str) -> list[_Info]:
        self.queries += 1
        return super().get_publishers_info_by_topic(topic)


def test_the_periodic_look_at_the_graph_runs_in_a_timer_not_in_the_message_path(clock):
    """A lock on a node looks at the graph from a timer every GRAPH_PERIOD (the executor's turn, in a realtime
    loop's slack): accept() queries the graph once at the start and on anomalies only -- the query cost ~0.3 ms
    inside the handler, a late deadline every GRAPH_PERIOD. A change the timer's look finds refuses what follows."""
    g = _NodeWithTimers()
    g.pubs = [(peers.UNKNOWN_NODE, 7)]
    lock = peers.PublisherLock(g, '/marker', '/scara_plant')
    assert [t.timer_period_ns for t in g.timers] == [round(peers.GRAPH_PERIOD * 1e9)]
    for s in range(1, 1001):                       # 1 s of messages at 1 kHz
        assert lock.accept(s)
        _advance(clock, 0.001)
    assert g.queries == 1
    g.pubs = [('rogue', 7)]                        # the graph names the writer: a stranger
    g.timers[0].callback()                         # the timer's turn
    assert g.queries == 2
    _advance(clock)
    assert not lock.accept(1001) and lock.foreign == ['/rogue']
    assert peers.PublisherLock(g, '/cmd', '').timer is None, 'no peer: nothing to look for'


def test_a_nodes_locks_share_one_timer_that_looks_at_one_of_them_a_firing(clock):
    """Two locks of one node (the controller's joint states and images): one timer at GRAPH_PERIOD / 2, each
    firing one query, in turn, so each lock is looked at every GRAPH_PERIOD and a turn holds one query."""
    g = _NodeWithTimers()
    g.pubs = [('scara_plant', 1)]
    a = peers.PublisherLock(g, '/joint_states', '/scara_plant')
    b = peers.PublisherLock(g, '/image_points', '/scara_plant')
    assert len(g.timers) == 1 and a.timer is b.timer is g.timers[0]
    assert g.timers[0].timer_period_ns == round(peers.GRAPH_PERIOD * 1e9 / 2)
    looked = []
    a.refresh = lambda now: looked.append('a')   # type: ignore[method-assign]
    b.refresh = lambda now: looked.append('b')   # type: ignore[method-assign]
    for _ in range(4):
        g.timers[0].callback()
    assert looked == ['a', 'b', 'a', 'b']
    assert peers.PublisherLock(_NodeWithTimers(), '/x', '/p').timer is not g.timers[0], 'one timer per node'
