"""The recorder node: in-process on an executor, and as a process stopped by SIGINT or SIGTERM."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import rclpy
from builtin_interfaces.msg import Time
from conftest import REPO, ros_env
from geometry_msgs.msg import PointStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from dual_space_controller.bag import BagReader, BagWriter, recorder_failure
from dual_space_controller.bag.recorder_node import Recorder
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.ros.process import make_executor

pytestmark = pytest.mark.ros

N = 300  # messages per topic
RATE = 300.0  # Hz per topic


def _messages(i: int) -> dict[str, Any]:
    js = JointState(name=['shoulder', 'elbow'], position=[0.01 * i, 1.0], velocity=[0.5, -0.5],
                    effort=[float(i), 2.0])  # effort filled: DESIGN.md section 5
    js.header.stamp = Time(sec=i, nanosec=0)
    ps = PointStamped()
    ps.header.frame_id = 'camera'
    ps.point.x = float(i)
    return {'/joint_states': js, '/effort_controller/commands': Float64MultiArray(data=[float(i), -1.0]),
            '/marker': ps}


@pytest.fixture
def context(ros_domain: int) -> Iterator[rclpy.Context]:
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


class Spinner:
    """Spins an executor with spin_once(timeout) in a thread until stopped."""

    def __init__(self, executor: Any) -> None:
        self.executor = executor
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        assert not self._thread.is_alive()


def _wait(predicate: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f'timed out after {timeout} s waiting for {what}')
        time.sleep(0.01)


@pytest.mark.parametrize('executor_kind', ['events', 'single'])
def test_records_published_messages_in_process(tmp_path: Path, context: rclpy.Context,
                                               executor_kind: str) -> None:
    bag_dir = tmp_path / 'rec'
    topics = list(_messages(0))
    recorder = Recorder(context=context, parameter_overrides=[
        Parameter('output', value=str(bag_dir)), Parameter('topics', value=topics),
        Parameter('discovery_period', value=0.05), Parameter('max_chunk_duration', value=0.2)])
    talker = Node('talker', context=context)
    executor = make_executor(executor_kind, context=context)
    spinner = None
    published: dict[str, list[Any]] = {t: [] for t in topics}
    try:
        pubs = {t: talker.create_publisher(type(m), t, 10) for t, m in _messages(0).items()}
        executor.add_node(recorder)
        executor.add_node(talker)
        spinner = Spinner(executor)
        _wait(lambda: set(recorder.subscribed_topics) == set(topics), 10, 'the recorder to subscribe')
        _wait(lambda: all(p.get_subscription_count() > 0 for p in pubs.values()), 10, 'matching')
        t_start = time.time_ns()
        for i in range(N):
            for topic, msg in _messages(i).items():
                pubs[topic].publish(msg)
                published[topic].append(msg)
            time.sleep(1.0 / RATE)
        _wait(lambda: all(c.written == N for c in recorder.counters().values()), 10, 'all messages')
        spinner.stop()
        spinner = None
        summary = recorder.close()
    finally:
        if spinner is not None:
            spinner.stop()
        recorder.destroy_node()
        talker.destroy_node()
        executor.shutdown()
    assert summary.message_count == N * len(topics)
    assert {t: s.message_count for t, s in summary.topics.items()} == {t: N for t in topics}

    with BagReader(bag_dir) as reader:
        assert reader.complete
        assert reader.custom_data[f'recorder.received.{topics[0]}'] == str(N)
        assert reader.custom_data[f'recorder.written.{topics[0]}'] == str(N)
        decoded: dict[str, list[Any]] = {t: [] for t in topics}
        for d in reader.decoded():
            decoded[d.topic].append(d.message)
            # log time = receive time, publish time = the publisher's source timestamp (not a copy of it).
            assert t_start <= d.publish_time_ns <= d.log_time_ns <= time.time_ns()
            assert d.log_time_ns - d.publish_time_ns < 1_000_000_000
        assert any(m.publish_time_ns != m.log_time_ns for m in reader.messages())
        qos = reader.topics()['/joint_states'].offered_qos_profiles
        assert 'reliability: reliable' in qos and 'history: unknown' in qos  # the publisher's offer
    for topic in topics:
        assert decoded[topic] == published[topic]  # same payloads, same order
    with AnyReader([bag_dir]) as r:
        assert {c.topic: c.msgcount for c in r.connections} == {t: N for t in topics}


def test_bad_parameters_name_themselves(tmp_path: Path, context: rclpy.Context) -> None:
    cases = [('compression', 'gzip', 'one of zstd, none'), ('max_chunk_duration', 0.0, '>= 0.001'),
             ('chunk_size', 10, '>= 1024'), ('discovery_period', 'fast', 'must be a number'),
             ('topics', ['bad topic name'], 'not a valid topic name')]
    for name, value, rule in cases:
        with pytest.raises(ConfigError, match=rule) as info:
            Recorder(context=context, parameter_overrides=[
                Parameter('output', value=str(tmp_path / name)), Parameter(name, value=value)])
        assert info.value.name == name
        assert not (tmp_path / name).exists()  # nothing created for a rejected configuration


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM])
def test_recorder_process_closes_bag_on_signal(tmp_path: Path, ros_domain: int, no_leftover_processes: None,
                                               signum: int) -> None:
    bag_dir = tmp_path / 'proc'
    env = ros_env(ros_domain)
    env['PYTHONPATH'] = str(REPO)
    cmd = [sys.executable, '-m', 'dual_space_controller.bag.recorder_node', '--ros-args',
           '-p', f'output:={bag_dir}', '-p', 'discovery_period:=0.1',
           '-p', 'exclude_topics:=[/rosout, /parameter_events]']
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = None
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    n = 100
    try:
        node = Node('talker', context=ctx)
        pub = node.create_publisher(Float64MultiArray, '/chatter', 10)
        _wait(lambda: pub.get_subscription_count() > 0 or proc.poll() is not None, 20, 'the recorder')
        assert proc.poll() is None, proc.communicate()[0]
        for i in range(n):
            pub.publish(Float64MultiArray(data=[float(i)]))
            time.sleep(0.005)
        time.sleep(0.3)  # let the last messages arrive
        proc.send_signal(signum)
        out, _ = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert proc.returncode == 0, out
    assert '/chatter: received 100, written 100' in out
    with BagReader(bag_dir) as reader:
        assert reader.complete
        assert set(reader.topics()) == {'/chatter'}  # every discovered topic except the excluded ones
        values = [int(d.message.data[0]) for d in reader.decoded()]
        assert reader.custom_data['recorder.written./chatter'] == str(n)
    assert values == list(range(n))
    with AnyReader([bag_dir]) as r:
        assert sum(1 for _ in r.messages()) == n


def test_recorder_process_rejects_bad_parameter(tmp_path: Path, ros_domain: int,
                                                no_leftover_processes: None) -> None:
    env = ros_env(ros_domain)
    env['PYTHONPATH'] = str(REPO)
    proc = subprocess.run([sys.executable, '-m', 'dual_space_controller.bag.recorder_node', '--ros-args',
                           '-p', f'output:={tmp_path / "x"}', '-p', 'max_chunk_duration:=-1.0'],
                          env=env, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 1
    assert "recorder: error: parameter 'max_chunk_duration' = -1.0" in proc.stderr
    assert 'Traceback' not in proc.stderr


def _tmpfs_in_user_namespace() -> bool:
    """True if this machine lets an unprivileged process mount a tmpfs in its own user+mount namespace."""
    if shutil.which('unshare') is None:
        return False
    r = subprocess.run(['unshare', '--user', '--map-root-user', '--mount', 'sh', '-c',
                        'mount -t tmpfs -o size=64k tmpfs /tmp && true'], capture_output=True, timeout=30)
    return r.returncode == 0


@pytest.mark.skipif(not _tmpfs_in_user_namespace(), reason='needs unshare --user --mount (a tmpfs of its own)')
@pytest.mark.parametrize('executable', ['recorder', 'controller_recorder'])
def test_recorder_on_a_full_disk_exits_non_zero_naming_the_cause(tmp_path: Path, ros_domain: int, executable: str,
                                                                  no_leftover_processes: None) -> None:
    """The bag's filesystem fills up while recording (a 256 KiB tmpfs in the recorder's own mount namespace,
    no root needed); on SIGINT the recorder cannot close the bag: exit status 1, one line naming the cause,
    and recorder_failure() reads that cause back from the log. Likewise for a recorder in the controller's
    process (``controller_recorder``; its controller waits for a plant that never comes)."""
    small = tmp_path / 'small'
    small.mkdir()
    bag_dir = small / 'bag'
    env = ros_env(ros_domain)
    env['PYTHONPATH'] = str(REPO)
    params = [f'output:={bag_dir}', '"topics:=[/chatter]"', 'max_chunk_duration:=0.05', 'compression:=none']
    if executable == 'recorder':
        recorder = (f'exec {sys.executable} -m dual_space_controller.bag.recorder_node --ros-args '
                    + ' '.join(f'-p {p}' for p in params))
    else:
        recorder = (f'exec {sys.executable} -m dual_space_controller.ros.controller_recorder --ros-args '
                    f'--params-file {REPO / "config" / "controller.yaml"} -p controller:mode:=lockstep '
                    + ' '.join(f'-p recorder:{p}' for p in params))
    proc = subprocess.Popen(['unshare', '--user', '--map-root-user', '--mount', 'sh', '-c',
                             f'mount -t tmpfs -o size=256k tmpfs {small} && {recorder}'],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = None
    try:
        node = Node('talker', context=ctx)
        pub = node.create_publisher(Float64MultiArray, '/chatter', 10)
        _wait(lambda: pub.get_subscription_count() > 0 or proc.poll() is not None, 30, 'the recorder')
        assert proc.poll() is None, proc.communicate()[0]
        for i in range(100):      # 100 x 16 KiB: six times the filesystem
            pub.publish(Float64MultiArray(data=[float(i)] * 2048))
            time.sleep(0.01)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert proc.returncode == 1, out[-3000:]
    errors = [ln for ln in out.splitlines() if ln.startswith('recorder: error: ')]
    assert len(errors) == 1, out[-3000:]    # one line, the cause first
    assert errors[0].startswith(f'recorder: error: cannot close bag {bag_dir}: No space left on device'), errors
    assert 'messages could not be written' in errors[0]
    assert 'Traceback' not in out and 'context is invalid' not in out, out[-3000:]
    log = tmp_path / 'recorder.log'
    log.write_text(out)
    cause = recorder_failure(bag_dir, log)
    assert cause is not None and 'No space left on device' in cause, cause


def test_recorder_failure_from_the_bag_directory(tmp_path: Path) -> None:
    """Without a log line, the bag directory says what went wrong (and an intact bag is no failure)."""
    assert 'does not exist' in str(recorder_failure(tmp_path / 'none'))
    killed = tmp_path / 'killed'
    killed.mkdir()
    (killed / 'killed_0.mcap').write_bytes(b'\x89MCAP0\r\n')
    assert 'no metadata.yaml' in str(recorder_failure(killed))
    log = tmp_path / 'other.log'
    log.write_text('[ERROR] [recorder]: cannot write a message of /x: cannot write to y: Disk quota exceeded\n')
    assert str(recorder_failure(killed, log)).startswith('Disk quota exceeded')
    with BagWriter(tmp_path / 'good') as w:
        w.add_topic('/x', 'std_msgs/msg/Float64MultiArray')
    assert recorder_failure(tmp_path / 'good') is None
