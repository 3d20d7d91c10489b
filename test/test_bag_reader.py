"""BagReader: truncated files (every cut point), a SIGKILLed writer, malformed bags, recover_bag."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from conftest import REPO, ros_env
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import NonSeekingReader, make_reader
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from std_msgs.msg import Float64MultiArray

from dual_space_controller.bag import BagFormatError, BagReader, BagWriteError, BagWriter, recover_bag, recovery_notes

T0 = 1_700_000_000_000_000_000  # ns
STEP = 1_000  # ns between log times: message i has log time T0 + i * STEP


def _value(data: bytes) -> int:
    return int(deserialize_message(data, Float64MultiArray).data[0])


@pytest.fixture(scope='module')
def chunked_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, list[tuple[int, int, int]]]:
    """A complete MCAP file of 600 messages in many small chunks, and its chunks (start, end, count)."""
    d = tmp_path_factory.mktemp('chunked') / 'bag'
    with BagWriter(d, chunk_size=1024, max_chunk_duration_s=60.0) as bag:
        bag.add_topic('/counter', 'std_msgs/msg/Float64MultiArray')
        for i in range(600):
            bag.write('/counter', serialize_message(Float64MultiArray(data=[float(i)])), T0 + i * STEP)
    data = (d / 'bag_0.mcap').read_bytes()
    with (d / 'bag_0.mcap').open('rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunks = [(ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length,
               (ci.message_end_time - ci.message_start_time) // STEP + 1) for ci in summary.chunk_indexes]
    assert len(chunks) > 20
    return data, chunks


def _check_cut(path: Path, data: bytes, chunks: list[tuple[int, int, int]], cut: int) -> None:
    path.write_bytes(data[:cut])
    expected = sum(n for _, end, n in chunks if end <= cut)
    with BagReader(path) as reader:
        assert not reader.complete
        (rec,) = reader.recovery
        assert rec.messages == expected == reader.message_count
        assert rec.file_size == cut and rec.bytes_used <= cut
        values = [_value(m.data) for m in reader.messages()]
        assert values == list(range(expected))  # a prefix, in order, nothing invented
        topics = reader.topics()  # the channel record sits in the first chunk: unknown before it is complete
        assert (topics['/counter'].message_count if '/counter' in topics else 0) == expected
    # mcap's own linear reader yields the same complete chunks, then fails on the incomplete rest.
    got: list[int] = []
    with path.open('rb') as f, pytest.raises(Exception):  # noqa: B017 - mcap raises several types
        for _, _, m in NonSeekingReader(f).iter_messages(log_time_order=False):
            got.append(_value(m.data))
    assert got == list(range(expected))


def test_every_chunk_boundary(tmp_path: Path, chunked_file: tuple[bytes, list[tuple[int, int, int]]]) -> None:
    data, chunks = chunked_file
    cuts = sorted({c for start, end, _ in chunks for c in (start, start + 5, end - 1, end, end + 3)})
    for cut in cuts:
        _check_cut(tmp_path / 'cut.mcap', data, chunks, cut)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fraction=st.floats(min_value=0.0, max_value=1.0, exclude_max=True))
def test_any_cut_point(tmp_path: Path, chunked_file: tuple[bytes, list[tuple[int, int, int]]],
                       fraction: float) -> None:
    data, chunks = chunked_file
    cut = 8 + int(fraction * (len(data) - 8))
    _check_cut(tmp_path / 'any.mcap', data, chunks, cut)


CHILD = textwrap.dedent('''
    import sys, time
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray
    from dual_space_controller.bag import BagWriter
    bag_dir, rate, duration = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    bag = BagWriter(bag_dir, max_chunk_duration_s=duration)
    bag.add_topic('/counter', 'std_msgs/msg/Float64MultiArray')
    i = 0
    while True:
        bag.write('/counter', serialize_message(Float64MultiArray(data=[float(i)])), time.time_ns())
        print(i, time.monotonic(), flush=True)  # reported after the write returned
        i += 1
        time.sleep(1.0 / rate)  # no catching up after a delay: never faster than `rate`
''')

RATE = 200.0  # messages/s written by the child
CHUNK_DURATION = 0.1  # s, the child's max_chunk_duration_s
# The flush thread closes a chunk CHUNK_DURATION after its first message, plus its wake-up latency: a timed
# Condition.wait and the GIL (the child's main thread sleeps most of the time). A few ms on an idle machine;
# 0.1 s allows for a loaded, shared CI host.
FLUSH_SLACK = 0.1  # s


def test_sigkill_loses_at_most_the_open_chunk(tmp_path: Path, ros_domain: int,
                                               no_leftover_processes: None) -> None:
    bag_dir = tmp_path / 'killed'
    script = tmp_path / 'child.py'
    script.write_text(CHILD)
    env = ros_env(ros_domain)
    env['PYTHONPATH'] = str(REPO)
    child = subprocess.Popen([sys.executable, str(script), str(bag_dir), str(RATE), str(CHUNK_DURATION)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    reported: list[tuple[int, float]] = []

    def read() -> None:
        assert child.stdout is not None
        for line in child.stdout:
            i, t = line.split()
            reported.append((int(i), float(t)))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 20.0
        while len(reported) < RATE * 1.5 and time.monotonic() < deadline and child.poll() is None:
            time.sleep(0.01)
        assert child.poll() is None, child.stderr.read() if child.stderr else ''
        assert len(reported) >= RATE * 1.5, 'the child did not get going'
        t_kill = time.monotonic()
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    reader.join(timeout=5)
    assert child.returncode == -signal.SIGKILL

    with BagReader(bag_dir) as bag:  # no metadata.yaml: the directory's .mcap file is found and scanned
        assert not bag.complete
        (rec,) = bag.recovery
        values = [_value(m.data) for m in bag.messages()]
    n_reported = len(reported)
    assert values == list(range(len(values)))  # a gap-free prefix
    # A message may have been written (and flushed) but not reported before the kill.
    assert len(values) <= n_reported + 1
    lost = n_reported - len(values)
    # Everything written longer than the chunk duration (+ flush latency) before the kill is on disk ...
    old = [i for i, t in reported if t < t_kill - CHUNK_DURATION - FLUSH_SLACK]
    assert old and old[-1] < len(values), f'{rec}; lost {lost}'
    # ... so at most one chunk's worth is lost: rate x (duration + slack) messages, +1 for the one in flight.
    assert lost <= RATE * (CHUNK_DURATION + FLUSH_SLACK) + 1, f'{rec}; lost {lost}'
    print(f"SIGKILL: reported {n_reported}, recovered {len(values)}, lost {lost}; {rec}")
    assert rec.messages == len(values) and rec.chunks >= 1

    # mcap's own reader reads the same messages from what is recoverable.
    mcap_values: list[int] = []
    with rec.path.open('rb') as f:
        try:
            for _, _, m in NonSeekingReader(f).iter_messages(log_time_order=False):
                mcap_values.append(_value(m.data))
        except Exception:  # the incomplete tail ends mcap's iteration with some error
            pass
    assert mcap_values == values

    # The killed bag can be rewritten into a complete one that rosbags reads.
    summary = recover_bag(bag_dir, tmp_path / 'recovered')
    assert summary.message_count == len(values)
    with AnyReader([tmp_path / 'recovered']) as r:
        assert [_value(raw) for _, _, raw in r.messages()] == values
    with BagReader(tmp_path / 'recovered') as r2:
        assert r2.complete
        assert r2.custom_data['recovery.messages'] == str(len(values))
        assert r2.custom_data['recovery.source_messages'] == 'unknown'   # no summary in a killed file
        assert r2.custom_data['recovery'].endswith('(no summary: the messages after the last complete chunk are '
                                                   'lost)')
        assert 'scan stopped' in r2.custom_data['recovery.lost']


def test_malformed_bags_give_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(BagFormatError, match='does not exist'):
        BagReader(tmp_path / 'nothing')
    text = tmp_path / 'text.mcap'
    text.write_text('hello, not a bag')
    with pytest.raises(BagFormatError, match='not an MCAP file'):
        BagReader(text)
    (tmp_path / 'empty_dir').mkdir()
    with pytest.raises(BagFormatError, match=r'neither metadata\.yaml nor an \.mcap'):
        BagReader(tmp_path / 'empty_dir')
    bad_yaml = tmp_path / 'bad_yaml'
    bad_yaml.mkdir()
    (bad_yaml / 'metadata.yaml').write_text('rosbag2_bagfile_information: [unclosed')
    with pytest.raises(BagFormatError, match='not valid YAML'):
        BagReader(bad_yaml)
    (bad_yaml / 'metadata.yaml').write_text('just: text')
    with pytest.raises(BagFormatError, match='no rosbag2_bagfile_information'):
        BagReader(bad_yaml)
    (bad_yaml / 'metadata.yaml').write_text(
        'rosbag2_bagfile_information:\n  storage_identifier: mcap\n  relative_file_paths: [gone_0.mcap]\n')
    with pytest.raises(BagFormatError, match='lists files that do not exist'):
        BagReader(bad_yaml)


def corrupt_chunks(path: Path, which: list[int]) -> list[tuple[int, int]]:
    """Overwrite 8 bytes inside the compressed data of the chunks ``which`` (file order) of a complete MCAP
    file; return each damaged chunk's (message count, first value) from its time range."""
    with path.open('rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    raw = bytearray(path.read_bytes())
    out = []
    indexes = sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)
    for k in which:
        ci = indexes[k]
        middle = ci.chunk_start_offset + ci.chunk_length - 20  # inside the compressed data
        raw[middle:middle + 8] = b'\xff' * 8
        out.append(((ci.message_end_time - ci.message_start_time) // STEP + 1, (ci.message_start_time - T0) // STEP))
    path.write_bytes(bytes(raw))
    return out


def _counter_bag(d: Path, n: int = 300) -> Path:
    with BagWriter(d, chunk_size=1024) as bag:
        bag.add_topic('/counter', 'std_msgs/msg/Float64MultiArray')
        for i in range(n):
            bag.write('/counter', serialize_message(Float64MultiArray(data=[float(i)])), T0 + i * STEP)
    return d / f'{d.name}_0.mcap'


def test_corrupt_chunk_in_complete_file(tmp_path: Path) -> None:
    d = tmp_path / 'corrupt'
    path = _counter_bag(d)
    with BagReader(d) as reader:
        assert reader.verify() == []  # the intact file
    (lost, first), = corrupt_chunks(path, [5])
    with BagReader(d) as reader:
        assert reader.complete  # the summary is intact ...
        with pytest.raises(BagFormatError, match=r'corrupt_0\.mcap: chunk 6 of \d+ \(bytes \d+-\d+, log times '
                           r'\d+-\d+ ns\) is unreadable: '):  # ... the chunk is not, and the error names it
            list(reader.messages())
        (damage,) = reader.damaged
        assert damage.index == 5
    with BagReader(d) as reader:
        (damage,) = reader.verify()  # found up front, without reading the messages
        assert damage.index == 5 and str(damage).startswith('corrupt_0.mcap: chunk 6 of')
        values = [_value(m.data) for m in reader.messages(skip_damaged=True)]
    # every message of the readable chunks, in order, nothing of the damaged one
    assert values == [i for i in range(300) if not first <= i < first + lost]
    assert lost > 0


def test_recover_bag_skips_damaged_chunks_and_marks_the_bag(tmp_path: Path) -> None:
    d = tmp_path / 'src'
    path = _counter_bag(d)
    damaged = corrupt_chunks(path, [2, 7])
    lost = sum(n for n, _ in damaged)
    dst = tmp_path / 'recovered'
    summary = recover_bag(d, dst)
    assert summary.bag_dir == dst and summary.message_count == 300 - lost
    assert sorted(p.name for p in tmp_path.iterdir()) == ['recovered', 'src']  # no temporary left
    with BagReader(dst) as r:
        assert r.complete and r.verify() == []
        custom = r.custom_data
        assert custom['recovery.messages'] == str(300 - lost)
        assert custom['recovery.source_messages'] == '300'
        assert custom['recovery.source'] == str(d.resolve()) and custom['recovery.files'] == 'src_0.mcap'
        assert custom['recovery'] == f'recovered {300 - lost} of 300 messages from src_0.mcap ({lost} lost in 2 ' \
            'damaged chunk(s))'
        assert 'chunk 3 of' in custom['recovery.lost'] and 'chunk 8 of' in custom['recovery.lost']
        assert recovery_notes(r)[0].startswith(f'recovered bag: recovered {300 - lost} of 300 messages')
    with AnyReader([dst]) as r2:  # an independent reader agrees
        assert sum(1 for _ in r2.messages()) == 300 - lost


def test_recover_bag_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    d = tmp_path / 'src'
    _counter_bag(d)
    dst = tmp_path / 'out'

    # A failure half-way (here: the 100th message cannot be written) leaves neither dst nor a temporary.
    real_write = BagWriter.write
    calls = {'n': 0}

    def failing_write(self: BagWriter, *args: object, **kwargs: object) -> None:
        calls['n'] += 1
        if calls['n'] == 100:
            raise OSError(28, 'No space left on device')
        real_write(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(BagWriter, 'write', failing_write)
    with pytest.raises(OSError, match='No space left'):
        recover_bag(d, dst)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['src']
    monkeypatch.undo()
    # An existing non-empty target is refused, and left alone.
    dst.mkdir()
    (dst / 'keep.txt').write_text('mine')
    with pytest.raises(BagWriteError, match='exists and is not an empty directory'):
        recover_bag(d, dst)
    assert [p.name for p in dst.iterdir()] == ['keep.txt']
    # An unreadable source: the error names it, nothing is created.
    with pytest.raises(BagFormatError, match='does not exist'):
        recover_bag(tmp_path / 'nothing', tmp_path / 'never')
    assert not (tmp_path / 'never').exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out', 'src']
    # An intact source: everything copied, and the mark says nothing was lost.
    summary = recover_bag(d, tmp_path / 'copy')
    assert summary.message_count == 300
    with BagReader(tmp_path / 'copy') as r:
        assert r.custom_data['recovery'] == 'recovered 300 of 300 messages from src_0.mcap (nothing was lost)'
