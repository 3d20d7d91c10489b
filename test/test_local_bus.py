"""In-process delivery (ros/polling.LocalBus): a message published in the process reaches the polled subscriptions
of the process without the middleware, in order, with its own MessageInfo, and reaches other processes' (here:
another context's) subscriptions through the middleware only while they exist."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import rclpy
import rclpy.executors
import rclpy.experimental
from conftest import wait_until
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray

from dual_space_controller.ros import cdr
from dual_space_controller.ros.polling import (
    REMOTE_RECOUNT_NS,
    Input,
    PolledSubscription,
    _drain,
    enable_local_delivery,
    run_loop,
)

QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
TOPIC = '/local_bus_test'


@pytest.fixture
def contexts(ros_domain: int) -> Iterator[tuple[rclpy.Context, rclpy.Context]]:
    a, b = rclpy.Context(), rclpy.Context()
    rclpy.init(context=a)
    rclpy.init(context=b)
    try:
        yield a, b
    finally:
        rclpy.try_shutdown(context=a)
        rclpy.try_shutdown(context=b)


def test_local_delivery_in_order_with_sequence_numbers_and_middleware_only_for_others(contexts):
    here, elsewhere = contexts
    bus = enable_local_delivery(here)
    assert enable_local_delivery(here) is bus                  # one bus per context
    pub_node, sub_node = Node('bus_pub', context=here), Node('bus_sub', context=here)
    other = Node('bus_other', context=elsewhere)
    try:
        pub = pub_node.create_publisher(Float64MultiArray, TOPIC, QOS)
        bus.tap(pub_node)
        bus.tap(pub_node)                                      # tapping twice does not deliver twice
        sub = PolledSubscription(sub_node, Float64MultiArray, TOPIC, QOS)
        got: list[tuple[list[float], dict[str, Any]]] = []
        inputs = [Input(sub, lambda raw, info: got.append((list(cdr.read_command(raw)), info)), wakes=True)]
        assert wait_until(lambda: pub.get_subscription_count() == 1)

        t0 = time.time_ns()
        for k in range(3):
            pub.publish(Float64MultiArray(data=[float(k), 0.5]))   # a message object: serialized once
        assert _drain(inputs, time.monotonic_ns() + 10**9) == 3
        assert [v for v, _ in got] == [[0.0, 0.5], [1.0, 0.5], [2.0, 0.5]]
        assert [i['publication_sequence_number'] for _, i in got] == [1, 2, 3]
        assert all(t0 <= i['source_timestamp'] == i['received_timestamp'] <= time.time_ns() for _, i in got)
        assert bus.delivered == 3
        # the middleware copy is neither taken by the loop nor sent while every subscription is local
        assert sub.handle.take_message(sub.msg_type, True) is None

        # a subscription in another participant: from now on the middleware carries the messages as well
        heard: list[bytes] = []
        late = other.create_subscription(Float64MultiArray, TOPIC, heard.append, QOS, raw=True)
        assert wait_until(lambda: pub.get_subscription_count() == 2 and late.get_publisher_count() == 1)
        time.sleep(REMOTE_RECOUNT_NS * 1e-9 + 0.01)           # the publisher looks at its count this often
        ex = rclpy.executors.SingleThreadedExecutor(context=elsewhere)
        ex.add_node(other)
        pub.publish(serialize_message(Float64MultiArray(data=[3.0, 0.5])))
        pub.publish(Float64MultiArray(data=[3.5, 0.5]))
        # the middleware's copies wait until the loop has nothing else to do (run_loop: before it blocks)
        assert len(bus.deferred) == 2
        for _ in range(5):
            ex.spin_once(0.02)
        assert heard == []
        assert bus.send_deferred() == 2 and not bus.deferred
        assert wait_until(lambda: (ex.spin_once(0.05), heard)[1] and len(heard) == 2)
        assert [list(cdr.read_command(r)) for r in heard] == [[3.0, 0.5], [3.5, 0.5]]
        assert _drain(inputs, time.monotonic_ns() + 10**9) == 2
        assert got[-1][0] == [3.5, 0.5] and got[-1][1]['publication_sequence_number'] == 5
        pub.publish(Float64MultiArray(data=[4.0, 0.5]))         # deferred ...
        sub.destroy()
        assert bus.subs[TOPIC] == []                           # a destroyed subscription gets nothing more
        time.sleep(REMOTE_RECOUNT_NS * 1e-9 + 0.01)
        # ... and sent before the next direct publish: the middleware keeps the publisher's order
        pub.publish(serialize_message(Float64MultiArray(data=[5.0, 0.5])))
        assert not bus.deferred and bus.delivered == 6
        assert wait_until(lambda: (ex.spin_once(0.05), heard)[1] and len(heard) == 4)
        assert [float(cdr.read_command(r)[0]) for r in heard] == [3.0, 3.5, 4.0, 5.0]
        ex.remove_node(other)
        ex.shutdown()
    finally:
        for n in (pub_node, sub_node, other):
            n.destroy_node()


def test_a_context_without_a_bus_delivers_through_the_middleware(contexts):
    here, _ = contexts
    node = Node('bus_none', context=here)
    try:
        pub = node.create_publisher(Float64MultiArray, TOPIC, QOS)
        sub = PolledSubscription(node, Float64MultiArray, TOPIC, QOS)
        assert sub.local is None
        assert wait_until(lambda: pub.get_subscription_count() == 1)
        pub.publish(serialize_message(Float64MultiArray(data=[1.0])))
        assert wait_until(lambda: sub.take() is not None)
        sub.destroy()
    finally:
        node.destroy_node()


def test_a_transient_local_publisher_still_publishes_for_later_subscribers(contexts):
    """Status and static markers are transient local: with nobody subscribed yet they still go to the middleware,
    whose history gives the last one to a subscriber that comes later (a late RViz, ``ros2 topic echo``)."""
    here, elsewhere = contexts
    bus = enable_local_delivery(here)
    node, other = Node('bus_latched', context=here), Node('bus_late', context=elsewhere)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    try:
        pub = node.create_publisher(Float64MultiArray, TOPIC + '_latched', latched)
        bus.tap(node)
        pub.publish(Float64MultiArray(data=[7.0]))              # no subscriber anywhere yet
        heard: list[bytes] = []
        other.create_subscription(Float64MultiArray, TOPIC + '_latched', heard.append, latched, raw=True)
        ex = rclpy.executors.SingleThreadedExecutor(context=elsewhere)
        ex.add_node(other)
        assert wait_until(lambda: (ex.spin_once(0.05), heard)[1] != [])
        assert [list(cdr.read_command(r)) for r in heard] == [[7.0]]
        ex.remove_node(other)
        ex.shutdown()
    finally:
        node.destroy_node()
        other.destroy_node()


def test_a_subscription_keeps_what_its_keep_last_depth_keeps(contexts):
    """A loop that does not take its messages loses the oldest ones, as from the middleware's keep-last history."""
    here, _ = contexts
    bus = enable_local_delivery(here)
    node = Node('bus_depth', context=here)
    try:
        pub = node.create_publisher(Float64MultiArray, TOPIC + '_depth', QOS)
        bus.tap(node)
        sub = PolledSubscription(node, Float64MultiArray, TOPIC + '_depth',
                                 QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE))
        got: list[list[float]] = []
        for k in range(5):
            pub.publish(Float64MultiArray(data=[float(k)]))
        assert _drain([Input(sub, lambda raw, info: got.append(list(cdr.read_command(raw))), wakes=True)],
                      time.monotonic_ns() + 10**9) == 2
        assert got == [[3.0], [4.0]]
        sub.destroy()
    finally:
        node.destroy_node()


def test_a_bus_for_some_topics_leaves_the_others_to_the_middleware(contexts):
    """``sim_hardware``: the marker handed over in the process, the commands (published elsewhere) heard from the
    middleware by the same process."""
    here, elsewhere = contexts
    bus = enable_local_delivery(here, [TOPIC + '_mine'])
    with pytest.raises(ValueError, match='LocalBus for topics'):
        enable_local_delivery(here)                            # one bus per context, one set of topics
    node, other = Node('bus_some', context=here), Node('bus_theirs', context=elsewhere)
    try:
        mine = node.create_publisher(Float64MultiArray, TOPIC + '_mine', QOS)
        theirs = other.create_publisher(Float64MultiArray, TOPIC + '_theirs', QOS)
        bus.tap(node)
        local = PolledSubscription(node, Float64MultiArray, TOPIC + '_mine', QOS)
        remote = PolledSubscription(node, Float64MultiArray, TOPIC + '_theirs', QOS)
        assert local.local is not None and remote.local is None and bus.subs == {TOPIC + '_mine': [local]}
        assert wait_until(lambda: theirs.get_subscription_count() == 1 and mine.get_subscription_count() == 1)
        got: list[tuple[str, float]] = []
        inputs = [Input(local, lambda raw, info: got.append(('mine', cdr.read_command(raw)[0])), wakes=True),
                  Input(remote, lambda raw, info: got.append(('theirs', cdr.read_command(raw)[0])), wakes=True)]
        mine.publish(Float64MultiArray(data=[1.0]))
        theirs.publish(Float64MultiArray(data=[2.0]))
        assert wait_until(lambda: (_drain(inputs, time.monotonic_ns() + 10**9), got)[1] and len(got) == 2)
        assert sorted(got) == [('mine', 1.0), ('theirs', 2.0)]
        local.destroy()
        remote.destroy()
    finally:
        node.destroy_node()
        other.destroy_node()


def test_a_deferred_topic_waits_for_the_loop_even_without_local_subscribers(contexts):
    """``sim_hardware`` defers ``/clock``: only recorders and tools read it, not the step's next hop."""
    here, elsewhere = contexts
    bus = enable_local_delivery(here, [], defer=[TOPIC + '_clock'])
    node, other = Node('bus_defer', context=here), Node('bus_reader', context=elsewhere)
    try:
        pub = node.create_publisher(Float64MultiArray, TOPIC + '_clock', QOS)
        bus.tap(node)
        heard: list[bytes] = []
        other.create_subscription(Float64MultiArray, TOPIC + '_clock', heard.append, QOS, raw=True)
        assert wait_until(lambda: pub.get_subscription_count() == 1)
        time.sleep(REMOTE_RECOUNT_NS * 1e-9 + 0.01)
        ex = rclpy.executors.SingleThreadedExecutor(context=elsewhere)
        ex.add_node(other)
        for k in range(3):
            pub.publish(Float64MultiArray(data=[float(k)]))
        for _ in range(5):
            ex.spin_once(0.02)
        assert heard == [] and len(bus.deferred) == 3 and bus.delivered == 0
        assert bus.send_deferred() == 3
        assert wait_until(lambda: (ex.spin_once(0.05), heard)[1] and len(heard) == 3)
        assert [float(cdr.read_command(r)[0]) for r in heard] == [0.0, 1.0, 2.0]
        ex.remove_node(other)
        ex.shutdown()
    finally:
        node.destroy_node()
        other.destroy_node()


class _IdleLoopNode:
    """A loop node (ros/polling.LoopNode) with given inputs, no deadlines, finished after ``seconds``."""

    def __init__(self, context: rclpy.Context, inputs: list[Input], seconds: float) -> None:
        self.context = context          # the wait set's
        self.inputs = inputs
        self._end = time.monotonic() + seconds

    def next_deadline(self) -> None:
        return None

    def on_deadline(self, now: int) -> None:
        pass

    def finished(self) -> bool:
        return time.monotonic() >= self._end


def test_a_loop_blocks_while_the_middleware_holds_a_copy_of_a_handed_over_message(contexts):
    """The middleware's copy of a message handed over in the process (sent for a subscriber elsewhere: the
    recorder's marker in ``sim_hardware``) also reaches the local subscription's reader, where nobody takes it; in
    the loop's wait set it kept the loop from blocking (sim_hardware at 110 % CPU instead of 75 % in a recorded
    lockstep run). The loop waits on such an input through its queue, not the middleware."""
    here, elsewhere = contexts
    bus = enable_local_delivery(here, [TOPIC + '_marker'])
    node, other = Node('bus_block', context=here), Node('bus_block_rec', context=elsewhere)
    try:
        pub = node.create_publisher(Float64MultiArray, TOPIC + '_marker', QOS)
        bus.tap(node)
        sub = PolledSubscription(node, Float64MultiArray, TOPIC + '_marker', QOS)
        got: list[float] = []
        inputs = [Input(sub, lambda raw, info: got.append(cdr.read_command(raw)[0]), wakes=True)]
        other.create_subscription(Float64MultiArray, TOPIC + '_marker', lambda m: None, QOS, raw=True)
        assert wait_until(lambda: pub.get_subscription_count() == 2)
        time.sleep(REMOTE_RECOUNT_NS * 1e-9 + 0.01)
        pub.publish(Float64MultiArray(data=[7.0]))       # handed over, and deferred for the other context
        assert bus.send_deferred() == 1
        assert wait_until(lambda: sub.handle.take_message(sub.msg_type, True) is not None)   # the reader's copy
        ex = rclpy.experimental.EventsExecutor(context=here)     # as the node processes' (make_executor)
        ex.add_node(node)
        run_loop(ex, [_IdleLoopNode(here, inputs, 0.0)])     # one pass (takes 7.0; the loop's imports are done)
        pub.publish(Float64MultiArray(data=[8.0]))
        cpu = time.thread_time()
        run_loop(ex, [_IdleLoopNode(here, inputs, 0.5)])     # takes 8.0, sends its copy, then has nothing to do
        cpu = time.thread_time() - cpu
        ex.shutdown()
        assert got == [7.0, 8.0], got
        assert cpu < 0.15, f'the loop used {cpu:.2f} s of CPU in 0.5 s with nothing to do'
        sub.destroy()
    finally:
        node.destroy_node()
        other.destroy_node()


class _AnsweringLoopNode(_IdleLoopNode):
    """A loop node that answers each input it takes (the controller's command: ``answered_ns``)."""

    def __init__(self, context: rclpy.Context, inputs: list[Input], seconds: float) -> None:
        super().__init__(context, inputs, seconds)
        self.answered_ns = 0
        self.answers: list[int] = []

    def after_inputs(self) -> None:
        self.answered_ns = time.monotonic_ns()
        self.answers.append(self.answered_ns)


def test_a_loop_that_answers_a_periodic_input_gives_the_executor_its_turn_right_after_an_answer(contexts):
    """The controller has no deadlines; its executor's turn (status, markers, parameter services: ~0.05 ms
    median, ~0.5 ms p99 in realtime runs, its stats' executor_turn) came every 10 ms wherever the period was,
    also just before the next joint state, which then waited for it. A node that says when it answered
    (``answered_ns``) gets the turn right after an answer (polling.ANSWER_SLACK_NS), when the next input is most
    of a period away: with inputs at 1 kHz from another context, the executor's timer runs within 0.5 ms of an
    answer (without the rule, 28 of 114 turns came later than that)."""
    here, elsewhere = contexts
    node, other = Node('answer_loop', context=here), Node('answer_src', context=elsewhere)
    try:
        pub = other.create_publisher(Float64MultiArray, TOPIC + '_periodic', QOS)
        sub = PolledSubscription(node, Float64MultiArray, TOPIC + '_periodic', QOS)
        loop = _AnsweringLoopNode(here, [Input(sub, lambda raw, info: None, wakes=True)], 1.5)
        turns: list[int] = []
        node.create_timer(0.001, lambda: turns.append(time.monotonic_ns()))
        assert wait_until(lambda: pub.get_subscription_count() == 1)
        stop = False

        def publish() -> None:
            t = time.monotonic()
            while not stop:
                pub.publish(Float64MultiArray(data=[1.0]))
                t += 0.001
                time.sleep(max(0.0, t - time.monotonic()))

        th = threading.Thread(target=publish)
        th.start()
        ex = rclpy.experimental.EventsExecutor(context=here)
        ex.add_node(node)
        try:
            run_loop(ex, [loop])
        finally:
            stop = True
            th.join()
            ex.shutdown()
        answers = loop.answers
        assert len(answers) > 500, len(answers)
        after = [t - max(a for a in answers if a <= t) for t in turns[5:] if t >= answers[0]]
        assert len(after) > 50, len(after)
        late = [d for d in after if d > 500_000]
        assert len(late) <= 0.1 * len(after), (len(late), len(after))
        sub.destroy()
    finally:
        node.destroy_node()
        other.destroy_node()
