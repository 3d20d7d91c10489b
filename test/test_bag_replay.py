"""The replay node: order, relative timing, rate, topic selection, remapping, /clock for sim time, SIGINT."""

from __future__ import annotations

import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import rclpy
from conftest import REPO, ros_env
from geometry_msgs.msg import PointStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray

from dual_space_controller.bag import BagWriter, QosProfile
from dual_space_controller.bag.replay_node import Replayer
from dual_space_controller.core.errors import ConfigError

pytestmark = pytest.mark.ros

T0 = 1_700_000_000_000_000_000  # ns: the bag's first log time
OFFSETS_MS = [0, 10, 20, 50, 100, 105, 200, 350, 400, 600, 610, 800]  # log times of /a, ms after T0
# Relative timing of received messages, s. Each message's error is its arrival time (stamped by the
# listener's middleware) minus its due time (recorded offset / rate), after removing the median offset. The
# replayer sleeps until each due time (overshoot ~0.1 ms idle), the message crosses a process boundary
# (one-way latency ~0.2 ms, p99 ~1 ms, 3-5x worse on a loaded shared host: PERFORMANCE-NOTES). Measured on an
# idle machine: every error < 1 ms. TYPICAL_TOL bounds the median error, MAX_TOL every single one: a
# loaded 2-core host can deschedule the replayer or the listener for a few tens of ms now and then. The rate
# is checked by the fitted slope of arrival vs recorded time: rate 1 vs 2 differ by 50 %, RATE_TOL is 3 %.
TYPICAL_TOL = 0.003
MAX_TOL = 0.05
RATE_TOL = 0.03
# The timing tests play after --wait-for-subscribers *and* --delay SETTLE s. The replayer's wait ends when its
# publishers have matched the listener's readers; the listener's side may match the replayer's writer later (its
# participant learns of the writer from its own discovery traffic), and what the writer sent before that arrives
# in one burst when the reader matches and asks for it. Seen in full suite runs on a loaded host: the first
# messages 150-300 ms late, together. `ros2 bag play` users meet the same asymmetry (its --delay).
SETTLE = 1.0


@pytest.fixture
def bag(tmp_path: Path) -> Path:
    """/a: Float64MultiArray [i] at OFFSETS_MS; /b: PointStamped every 100 ms, best-effort offered."""
    d = tmp_path / 'play'
    with BagWriter(d) as w:
        w.add_topic('/a', 'std_msgs/msg/Float64MultiArray')
        w.add_topic('/b', 'geometry_msgs/msg/PointStamped', qos=QosProfile(reliability='best_effort'))
        msgs = [(T0 + ms * 1_000_000, '/a', serialize_message(Float64MultiArray(data=[float(i)])))
                for i, ms in enumerate(OFFSETS_MS)]
        for k in range(9):
            p = PointStamped()
            p.point.x = float(k)
            msgs.append((T0 + k * 100_000_000 + 3_000_000, '/b', serialize_message(p)))
        for t, topic, data in sorted(msgs):
            w.write(topic, data, t)
    return d


class Listener:
    """A node in its own context, spun in a thread, recording what arrives and when."""

    def __init__(self, topics: dict[str, type], *, use_sim_time: bool = False) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = Node('listener', context=self.context,
                         parameter_overrides=[Parameter('use_sim_time', value=use_sim_time)])
        self.got: dict[str, list[tuple[Any, int, int]]] = {t: [] for t in topics}
        for topic, cls in topics.items():
            # Reliable where the bag's offer is reliable (/a), best effort for /b (offered best effort).
            reliability = ReliabilityPolicy.BEST_EFFORT if topic == '/b' else ReliabilityPolicy.RELIABLE
            qos = QoSProfile(depth=100, reliability=reliability)
            self.node.create_subscription(cls, topic, self._callback(topic), qos)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _callback(self, topic: str) -> Any:
        def cb(msg: Any, info: dict[str, Any]) -> None:
            # (message, middleware receive time ns, this node's clock ns: sim time if use_sim_time)
            self.got[topic].append((msg, info['received_timestamp'], self.node.get_clock().now().nanoseconds))
        return cb

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def listener_factory(ros_domain: int) -> Iterator[Any]:
    made: list[Listener] = []

    def make(topics: dict[str, type], **kw: Any) -> Listener:
        made.append(Listener(topics, **kw))
        return made[-1]

    try:
        yield make
    finally:
        for lst in made:
            lst.close()


def _replay(args: list[str], ros_domain: int, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    env = ros_env(ros_domain)
    env['PYTHONPATH'] = str(REPO)
    return subprocess.run([sys.executable, '-m', 'dual_space_controller.bag.replay_node', *args], env=env,
                          capture_output=True, text=True, timeout=timeout)


def _wait_for(predicate: Any, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.01)


def _check_timing(arrivals_ns: list[int], recorded_ms: list[int], rate: float) -> None:
    arrival = [a / 1e9 for a in arrivals_ns]
    due = [ms / 1e3 / rate for ms in recorded_ms]
    offset = statistics.median(a - d for a, d in zip(arrival, due, strict=True))
    errors = [a - d - offset for a, d in zip(arrival, due, strict=True)]
    detail = ', '.join(f'{ms}:{e * 1e3:+.1f}' for ms, e in zip(recorded_ms, errors, strict=True))
    assert statistics.median(abs(e) for e in errors) <= TYPICAL_TOL, f'errors (ms): {detail}'
    assert max(abs(e) for e in errors) <= MAX_TOL, f'errors (ms): {detail}'
    x = [ms / 1e3 for ms in recorded_ms]
    mx, my = statistics.fmean(x), statistics.fmean(arrival)
    slope = sum((xi - mx) * (yi - my) for xi, yi in zip(x, arrival, strict=True)) / \
        sum((xi - mx) ** 2 for xi in x)
    assert slope == pytest.approx(1.0 / rate, rel=RATE_TOL), f'errors (ms): {detail}'


@pytest.mark.parametrize('rate', [1.0, 2.0])
def test_replay_keeps_order_and_relative_timing(bag: Path, ros_domain: int, listener_factory: Any,
                                                no_leftover_processes: None, rate: float) -> None:
    lst = listener_factory({'/replayed/a': Float64MultiArray, '/b': PointStamped})
    proc = _replay([str(bag), '--rate', str(rate), '--topics', '/a', '--remap', '/a:=/replayed/a',
                    '--wait-for-subscribers', '10', '--delay', str(SETTLE)], ros_domain)
    assert proc.returncode == 0, proc.stderr
    _wait_for(lambda: len(lst.got['/replayed/a']) >= len(OFFSETS_MS))
    received = lst.got['/replayed/a']
    assert [int(m.data[0]) for m, _, _ in received] == list(range(len(OFFSETS_MS)))  # all, in order
    _check_timing([r for _, r, _ in received], OFFSETS_MS, rate)
    assert lst.got['/b'] == []  # not selected


def test_replay_clock_drives_sim_time(bag: Path, ros_domain: int, listener_factory: Any,
                                      no_leftover_processes: None) -> None:
    hz = 100.0
    lst = listener_factory({'/a': Float64MultiArray, '/b': PointStamped}, use_sim_time=True)
    proc = _replay([str(bag), '--clock', str(hz), '--start-offset', '0.1', '--wait-for-subscribers', '10',
                    '--delay', str(SETTLE)], ros_domain)
    assert proc.returncode == 0, proc.stderr
    # --start-offset 0.1 skips the messages logged in the first 100 ms (100 ms itself is kept).
    expected = [ms for ms in OFFSETS_MS if ms >= 100]
    _wait_for(lambda: len(lst.got['/a']) >= len(expected) and len(lst.got['/b']) >= 8)
    got_a = lst.got['/a']
    assert [int(m.data[0]) for m, _, _ in got_a] == [OFFSETS_MS.index(ms) for ms in expected]
    assert len(lst.got['/b']) == 8  # /b from 103 ms on
    _check_timing([r for _, r, _ in got_a], expected, 1.0)
    sim = [s for _, _, s in got_a]
    assert sim == sorted(sim)
    # When a message arrives, the listener's clock shows the last /clock it got: up to one clock period
    # behind the message's recorded time (two if that period's clock message came after the data), or ahead
    # if the listener handled the message late; same typical/maximum bounds as above.
    lag = [(T0 + ms * 1_000_000 - s) / 1e9 for ms, s in zip(expected, sim, strict=True)]
    detail = ', '.join(f'{ms}:{x * 1e3:+.1f}' for ms, x in zip(expected, lag, strict=True))
    assert all(-MAX_TOL <= x <= 2 / hz + MAX_TOL for x in lag), f'sim-time lag (ms): {detail}'
    assert statistics.median(lag) <= 1 / hz + TYPICAL_TOL, f'sim-time lag (ms): {detail}'
    assert lst.node.get_clock().ros_time_is_active
    # The last clock message carries the time of the last message played (/b at 803 ms).
    assert lst.node.get_clock().now().nanoseconds == T0 + 803_000_000


def test_replay_stops_on_sigint_while_looping(bag: Path, ros_domain: int, listener_factory: Any,
                                              no_leftover_processes: None) -> None:
    lst = listener_factory({'/a': Float64MultiArray})
    env = ros_env(ros_domain)
    env['PYTHONPATH'] = str(REPO)
    proc = subprocess.Popen([sys.executable, '-m', 'dual_space_controller.bag.replay_node', str(bag),
                             '--topics', '/a', '--rate', '4', '--loop', '--wait-for-subscribers', '10'],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 20
        while len(lst.got['/a']) < 2 * len(OFFSETS_MS) + 1 and time.monotonic() < deadline \
                and proc.poll() is None:
            time.sleep(0.01)
        assert proc.poll() is None, proc.communicate()[0]
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
    values = [int(m.data[0]) for m, _, _ in lst.got['/a']]
    n = len(OFFSETS_MS)
    assert values[:2 * n] == list(range(n)) * 2  # it looped
    assert 'played' in out


def test_replay_parameter_errors(bag: Path, ros_domain: int, tmp_path: Path,
                                 no_leftover_processes: None) -> None:
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        cases = [([Parameter('bag', value=str(tmp_path / 'missing'))], 'bag', 'does not exist'),
                 ([Parameter('bag', value=str(bag)), Parameter('topics', value=['/nope'])], 'topics',
                  r'not in the bag: /nope \(it has /a, /b\)'),
                 ([Parameter('bag', value=str(bag)), Parameter('remap', value=['/a=/b'])], 'remap',
                  'old:=new'),
                 ([Parameter('bag', value=str(bag)), Parameter('rate', value=0.0)], 'rate', '> 0'),
                 ([Parameter('bag', value='')], 'bag', 'must name a bag')]
        for overrides, name, rule in cases:
            with pytest.raises(ConfigError, match=rule) as info:
                Replayer(context=ctx, parameter_overrides=overrides)
            assert info.value.name == name
    finally:
        rclpy.try_shutdown(context=ctx)
    proc = _replay([str(tmp_path / 'missing')], ros_domain)
    assert proc.returncode == 1 and "replay: error: parameter 'bag'" in proc.stderr
    assert 'Traceback' not in proc.stderr
