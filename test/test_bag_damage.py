"""A recorded run with a damaged chunk through every tool (issue 10 item 7), as the user runs them.

A copy of ``bags/line-reference`` gets 8 bytes of garbage inside the compressed data of its 12th chunk.
Then: ``replay`` refuses it up front (one line naming the chunk, exit 1, nothing published); ``report`` and
``rerun`` refuse it the same way and say how to recover the rest; ``recover_bag`` writes a complete bag of
the readable messages that says what it is; ``report`` and ``rerun`` of that bag work and warn on their
console line and in summary.md. A recovered bag replays.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
from conftest import REPO, ros_env
from mcap.reader import make_reader
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState

from dual_space_controller.bag import BagReader

pytestmark = pytest.mark.ros

REFERENCE = REPO / 'bags' / 'line-reference'
DAMAGED_CHUNK = 11     # 0-based, in file order: the 12th of 25


def _run(module: str, args: list[str], env: dict[str, str], timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, '-m', module, *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope='module')
def damaged(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int, int]:
    """The damaged copy, the messages the damaged chunk held, and the bag's message count."""
    d = tmp_path_factory.mktemp('damaged') / 'line'
    shutil.copytree(REFERENCE, d)
    path = d / 'line-reference_0.mcap'
    with path.open('rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    ci = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[DAMAGED_CHUNK]
    with BagReader(path) as r:
        total = r.message_count
        lost = sum(1 for m in r.messages() if ci.message_start_time <= m.log_time_ns <= ci.message_end_time)
    raw = bytearray(path.read_bytes())
    at = ci.chunk_start_offset + ci.chunk_length - 20    # inside the compressed data
    raw[at:at + 8] = b'\xff' * 8
    path.write_bytes(bytes(raw))
    return d, lost, total


def _one_error_line(stderr: str, prog: str) -> str:
    assert 'Traceback' not in stderr, stderr[-3000:]
    lines = [ln for ln in stderr.splitlines() if ln.startswith(f'{prog}: error: ')]
    assert len(lines) == 1, stderr[-3000:]
    return lines[0]


def test_replay_refuses_a_damaged_bag_up_front(damaged: tuple[Path, int, int], ros_domain: int,
                                               no_leftover_processes: None) -> None:
    bag, _, _ = damaged
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    got: list[JointState] = []
    node = Node('listener', context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    try:
        node.create_subscription(JointState, '/joint_states', got.append, 10)
        proc = subprocess.Popen([sys.executable, '-m', 'dual_space_controller.bag.replay_node', str(bag)], cwd=REPO,
                                env=ros_env(ros_domain), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline:   # listen while it runs
            executor.spin_once(timeout_sec=0.05)
        _, err = proc.communicate(timeout=10)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert proc.returncode == 1, err[-3000:]
    line = _one_error_line(err, 'replay')
    assert 'nothing played' in line and 'chunk 12 of 25 (bytes ' in line and 'is unreadable' in line, line
    assert f'recover_bag {bag} NEW' in line, line
    assert got == []


def test_report_and_rerun_refuse_a_damaged_bag_and_say_how_to_recover(damaged: tuple[Path, int, int],
                                                                       tmp_path: Path, ros_domain: int) -> None:
    bag, _, _ = damaged
    env = ros_env(ros_domain)
    for module, prog, args in (('dual_space_controller.tools.report', 'report', ['--no-plots']),
                               ('dual_space_controller.tools.rerun', 'rerun', [])):
        r = _run(module, [str(bag), '--out', str(tmp_path / prog), *args], env)
        assert r.returncode == 1, r.stderr[-3000:]
        line = _one_error_line(r.stderr, prog)
        assert 'chunk 12 of 25 (bytes ' in line and f'recover_bag {bag} NEW' in line, line


def test_recover_bag_then_report_rerun_and_replay_state_the_recovery(damaged: tuple[Path, int, int],
                                                                     tmp_path: Path, ros_domain: int,
                                                                     no_leftover_processes: None) -> None:
    bag, lost, total = damaged
    assert (total, lost) == (35014, 1360)    # the figures README's "Bad bags" quotes
    env = ros_env(ros_domain)
    rec = tmp_path / 'recovered'
    r = _run('dual_space_controller.bag.recover', [str(bag), str(rec)], env)
    assert r.returncode == 0, r.stderr
    note = (f'recovered {total - lost} of {total} messages from line-reference_0.mcap ({lost} lost in 1 damaged '
            'chunk(s))')
    assert r.stdout.strip() == f'recover_bag: {rec}: {note}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['recovered']      # no temporary directory left
    with BagReader(rec) as reader:
        assert reader.complete and reader.verify() == [] and reader.message_count == total - lost
        assert reader.custom_data['recovery'] == note
        assert 'dual_space_controller.meta' in reader.custom_data    # the run's meta came along
    # again into the same target: refused, the bag left as it is
    r = _run('dual_space_controller.bag.recover', [str(bag), str(rec)], env)
    assert r.returncode == 1 and 'exists and is not an empty directory' in _one_error_line(r.stderr, 'recover_bag')

    r = _run('dual_space_controller.tools.report', [str(rec), '--no-plots', '--out', str(tmp_path / 'report')], env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f'WARNING: not the complete recording (recovered bag: {note})' in r.stdout, r.stdout
    assert f'report: warning: {rec}: recovered bag: {note}' in r.stderr
    summary = (tmp_path / 'report' / 'summary.md').read_text()
    assert '**Warning: this bag is not the complete recording**' in summary and note in summary
    assert 'chunk 12 of 25' in summary
    meta = json.loads((tmp_path / 'report' / 'meta.json').read_text())
    assert meta['recovery'][0] == f'recovered bag: {note}'

    r = _run('dual_space_controller.tools.rerun', [str(rec), '--out', str(tmp_path / 'rerun')], env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f'WARNING: not the complete recording (recovered bag: {note})' in r.stdout, r.stdout
    summary = (tmp_path / 'rerun' / 'summary.md').read_text()
    assert '**Warning: this bag is not the complete recording**' in summary and note in summary
    assert json.loads((tmp_path / 'rerun' / 'rerun.json').read_text())['recovery'][0] == f'recovered bag: {note}'

    # the recovered bag plays (fast: rate 100)
    r = _run('dual_space_controller.bag.replay_node', [str(rec), '--rate', '100', '--topics', '/clock'], env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert 'Traceback' not in r.stderr


def test_report_of_a_killed_recording_warns_that_it_is_incomplete(tmp_path: Path, ros_domain: int) -> None:
    """A recorder SIGKILLed mid-run leaves no summary and no metadata.yaml (here: the reference file cut at
    60 %): report reads it up to its last complete chunk and says so on stderr, the console line and summary.md."""
    d = tmp_path / 'killed'
    d.mkdir()
    data = (REFERENCE / 'line-reference_0.mcap').read_bytes()
    (d / 'killed_0.mcap').write_bytes(data[:int(len(data) * 0.6)])
    r = _run('dual_space_controller.tools.report', [str(d), '--no-plots', '--out', str(tmp_path / 'report')],
             ros_env(ros_domain))
    assert r.returncode == 0, r.stderr[-3000:]
    assert f'report: warning: {d}: incomplete bag: killed_0.mcap: recovered ' in r.stderr, r.stderr[-3000:]
    assert 'WARNING: not the complete recording (incomplete bag: killed_0.mcap: recovered ' in r.stdout, r.stdout
    summary = (tmp_path / 'report' / 'summary.md').read_text()
    assert '**Warning: this bag is not the complete recording**' in summary and 'scan stopped' in summary
