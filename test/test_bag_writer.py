"""BagWriter round trips: rosbags (independent reader), mcap + mcap-ros2-support, and our BagReader."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
import yaml
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.reader import read_ros2_messages
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from dual_space_controller.bag import BagReader, BagWriteError, BagWriter, MessageDefinitionError, QosProfile
from dual_space_controller.bag.msgdefs import DELIMITER, default_definitions
from dual_space_controller.bag.qos import load_qos

T0 = 1_700_000_000_000_000_000  # ns, an arbitrary epoch time
N = 40  # messages per topic


def _joint_state(i: int) -> JointState:
    m = JointState(name=['shoulder', 'elbow'], position=[0.1 * i, -0.2 * i], velocity=[1.0 + i, 2.0],
                   effort=[0.5 * i, -0.5 * i])  # effort filled: see DESIGN.md section 5
    m.header.stamp = Time(sec=1000 + i, nanosec=i * 1000)
    m.header.frame_id = 'base'
    return m


def _array(i: int) -> Float64MultiArray:
    m = Float64MultiArray(data=[float(i), -float(i), math.pi])
    m.layout.dim = [MultiArrayDimension(label='joint', size=3, stride=3)]
    return m


def _point(i: int) -> PointStamped:
    m = PointStamped()
    m.header.stamp = Time(sec=i, nanosec=7)
    m.header.frame_id = 'camera'
    m.point.x, m.point.y, m.point.z = 0.42 + i, 0.18, -1.0
    return m


def _clock(i: int) -> Clock:
    return Clock(clock=Time(sec=i // 10, nanosec=(i % 10) * 100_000_000))


TOPICS = {
    '/joint_states': ('sensor_msgs/msg/JointState', _joint_state),
    '/effort_controller/commands': ('std_msgs/msg/Float64MultiArray', _array),
    '/marker': ('geometry_msgs/msg/PointStamped', _point),
    '/clock': ('rosgraph_msgs/msg/Clock', _clock),
}


def _write_bag(bag_dir: Path, **options: object) -> dict[str, list[tuple[int, object, bytes]]]:
    """Write N messages per topic, interleaved, 1 ms apart; return {topic: [(log_time, msg, data)]}.

    The serialized bytes are kept: Fast-CDR leaves alignment padding uninitialized, so serializing the same
    message twice need not give the same bytes.
    """
    written: dict[str, list[tuple[int, object, bytes]]] = {t: [] for t in TOPICS}
    with BagWriter(bag_dir, **options) as bag:  # type: ignore[arg-type]
        for topic, (type_name, _) in TOPICS.items():
            bag.add_topic(topic, type_name)
        k = 0
        for i in range(N):
            for topic, (_, make) in TOPICS.items():
                msg = make(i)
                t = T0 + k * 1_000_000
                data = serialize_message(msg)
                bag.write(topic, data, t, t - 500)
                written[topic].append((t, msg, data))
                k += 1
    return written


def _fields_equal(a: object, b: object) -> None:
    """Compare an rclpy message with a rosbags/mcap_ros2 decoded one, field by field (recursively)."""
    if hasattr(a, 'get_fields_and_field_types'):
        for name in a.get_fields_and_field_types():
            _fields_equal(getattr(a, name), getattr(b, name))
    elif isinstance(a, str | int | float | bool):
        assert a == b
    else:
        av, bv = list(a), list(b)  # type: ignore[call-overload]
        assert len(av) == len(bv)
        for x, y in zip(av, bv, strict=True):
            _fields_equal(x, y)


def test_round_trip_rosbags_mcap_and_ours(tmp_path: Path) -> None:
    bag_dir = tmp_path / 'roundtrip'
    written = _write_bag(bag_dir, chunk_size=4096)
    assert (bag_dir / 'metadata.yaml').is_file()
    mcap_file = bag_dir / 'roundtrip_0.mcap'
    assert mcap_file.is_file()

    # rosbags: every topic, counts, deserialized fields equal.
    with AnyReader([bag_dir]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {t: v[0] for t, v in TOPICS.items()}
        assert {c.topic: c.msgcount for c in reader.connections} == {t: N for t in TOPICS}
        got: dict[str, list[tuple[int, object]]] = {t: [] for t in TOPICS}
        for conn, timestamp, raw in reader.messages():
            got[conn.topic].append((timestamp, reader.deserialize(raw, conn.msgtype)))
    for topic in TOPICS:
        assert [t for t, _ in got[topic]] == [w[0] for w in written[topic]]
        for (_, ours, _), (_, theirs) in zip(written[topic], got[topic], strict=True):
            _fields_equal(ours, theirs)

    # mcap + mcap-ros2-support: decoded fields equal, in log-time order.
    decoded = list(read_ros2_messages(str(mcap_file)))
    assert len(decoded) == N * len(TOPICS)
    by_topic: dict[str, list[object]] = {t: [] for t in TOPICS}
    for m in decoded:
        by_topic[m.channel.topic].append(m.ros_msg)
        assert m.channel.message_encoding == 'cdr'
        assert m.schema.encoding == 'ros2msg'
    for topic in TOPICS:
        for (_, ours, _), theirs in zip(written[topic], by_topic[topic], strict=True):
            _fields_equal(ours, theirs)

    # Our reader: bytes identical, decoded equal, log-time order, publish times kept.
    with BagReader(bag_dir) as ours_reader:
        assert ours_reader.complete
        info = ours_reader.topics()
        assert {t: (i.type_name, i.message_count) for t, i in info.items()} == \
            {t: (v[0], N) for t, v in TOPICS.items()}
        msgs = list(ours_reader.messages())
        assert [m.log_time_ns for m in msgs] == sorted(m.log_time_ns for m in msgs)
        assert all(m.publish_time_ns == m.log_time_ns - 500 for m in msgs)
        for topic in TOPICS:
            mine = [m for m in msgs if m.topic == topic]
            assert [m.data for m in mine] == [data for _, _, data in written[topic]]
        for d in ours_reader.decoded(['/joint_states']):
            i = (d.log_time_ns - T0) // 1_000_000 // len(TOPICS)
            assert d.message == _joint_state(i)

    # metadata.yaml: counts equal to what was written, rosbag2 v9 layout.
    meta = yaml.safe_load((bag_dir / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap' and meta['ros_distro'] == 'jazzy'
    assert meta['message_count'] == N * len(TOPICS)
    assert meta['relative_file_paths'] == ['roundtrip_0.mcap']
    assert meta['files'][0]['message_count'] == N * len(TOPICS)
    assert meta['starting_time']['nanoseconds_since_epoch'] == T0
    assert meta['duration']['nanoseconds'] == (N * len(TOPICS) - 1) * 1_000_000
    assert meta['compression_format'] == '' and meta['compression_mode'] == ''
    counts = {e['topic_metadata']['name']: e['message_count'] for e in meta['topics_with_message_count']}
    assert counts == {t: N for t in TOPICS}

    # MCAP structure: profile, schemas, channels, statistics, indexes, zstd chunks.
    with mcap_file.open('rb') as f:
        r = make_reader(f)
        header = r.get_header()
        assert header.profile == 'ros2' and header.library.startswith('dual_space_controller.bag/')
        summary = r.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == N * len(TOPICS)
        assert sorted(summary.statistics.channel_message_counts.values()) == [N] * len(TOPICS)
        assert summary.statistics.message_start_time == T0
        assert len(summary.chunk_indexes) > 1  # chunk_size=4096 forces several
        assert {ci.compression for ci in summary.chunk_indexes} == {'zstd'}
        assert all(ci.compressed_size < ci.uncompressed_size for ci in summary.chunk_indexes)
        assert all(ci.message_index_offsets for ci in summary.chunk_indexes)
        for ch in summary.channels.values():
            type_name = TOPICS[ch.topic][0]
            schema = summary.schemas[ch.schema_id]
            assert schema.name == type_name and schema.encoding == 'ros2msg'
            assert ch.metadata['topic_type_hash'] == default_definitions().type_hash(type_name)
            assert ch.metadata['topic_type_hash'].startswith('RIHS01_')
            # The trap of DESIGN.md section 5: metadata.yaml's QoS must parse to the channel's.
            entry = next(e for e in meta['topics_with_message_count']
                         if e['topic_metadata']['name'] == ch.topic)
            assert load_qos(entry['topic_metadata']['offered_qos_profiles']) == \
                load_qos(ch.metadata['offered_qos_profiles'])
            assert entry['topic_metadata']['type_description_hash'] == ch.metadata['topic_type_hash']
        assert [m.name for m in r.iter_metadata()] == ['rosbag2']


def test_schema_text_is_rosbag2s_concatenation(tmp_path: Path) -> None:
    """Independent spelling of rosbag2's format for two types: root text, then each dependency."""
    share = Path(default_definitions().share_dir('builtin_interfaces')).parent

    def text(pkg: str, name: str) -> str:
        return (share / pkg / 'msg' / f'{name}.msg').read_text()

    expected_clock = text('rosgraph_msgs', 'Clock') + f'\n{DELIMITER}\nMSG: builtin_interfaces/Time\n' + \
        text('builtin_interfaces', 'Time')
    expected_js = (text('sensor_msgs', 'JointState') + f'\n{DELIMITER}\nMSG: std_msgs/Header\n'
                   + text('std_msgs', 'Header') + f'\n{DELIMITER}\nMSG: builtin_interfaces/Time\n'
                   + text('builtin_interfaces', 'Time'))
    with BagWriter(tmp_path / 'defs') as bag:
        bag.add_topic('/clock', 'rosgraph_msgs/Clock')  # short spelling is normalized
        bag.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
    with BagReader(tmp_path / 'defs') as reader:
        assert reader.schema('rosgraph_msgs/msg/Clock') == ('ros2msg', expected_clock)
        assert reader.schema('sensor_msgs/msg/JointState') == ('ros2msg', expected_js)
        assert reader.topics()['/clock'].type_name == 'rosgraph_msgs/msg/Clock'


def test_exception_inside_with_leaves_complete_bag(tmp_path: Path) -> None:
    bag_dir = tmp_path / 'crashy'
    payload = serialize_message(_array(1))
    with pytest.raises(RuntimeError, match='boom'), BagWriter(bag_dir) as bag:
        bag.add_topic('/a', 'std_msgs/msg/Float64MultiArray')
        for i in range(10):
            bag.write('/a', payload, T0 + i)
        raise RuntimeError('boom')
    assert bag.closed
    with BagReader(bag_dir) as reader:
        assert reader.complete and reader.message_count == 10
    with AnyReader([bag_dir]) as reader:
        assert sum(1 for _ in reader.messages()) == 10


def test_chunks_bounded_by_duration_even_without_further_writes(tmp_path: Path) -> None:
    """A chunk is written once its first message is max_chunk_duration_s old, by the flush thread."""
    duration = 0.05  # s
    bag = BagWriter(tmp_path / 'timed', max_chunk_duration_s=duration)
    try:
        bag.add_topic('/a', 'std_msgs/msg/Float64MultiArray')
        bag.write('/a', serialize_message(_array(0)), T0)
        # Poll the file while the writer is open: it has no summary yet, so BagReader scans it.
        deadline = time.monotonic() + 5.0
        recovered = 0
        while time.monotonic() < deadline:
            with BagReader(bag.mcap_path) as partial:
                assert not partial.complete
                recovered = partial.message_count
            if recovered:
                break
            time.sleep(duration / 5)
        assert recovered == 1
        assert bag.chunk_count == 1
    finally:
        bag.close()


def test_chunks_bounded_by_size(tmp_path: Path) -> None:
    payload = serialize_message(_joint_state(3))
    chunk_size = 2048  # bytes
    with BagWriter(tmp_path / 'sized', chunk_size=chunk_size, max_chunk_duration_s=60.0) as bag:
        bag.add_topic('/js', 'sensor_msgs/msg/JointState')
        for i in range(500):
            bag.write('/js', payload, T0 + i)
    record = 31 + len(payload)  # one message record in a chunk
    with (tmp_path / 'sized' / 'sized_0.mcap').open('rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    sizes = [ci.uncompressed_size for ci in summary.chunk_indexes]
    assert len(sizes) >= 500 * record // (chunk_size + record)
    # Each chunk ends as soon as it reaches chunk_size (the first also holds the schema and channel).
    assert max(sizes[1:]) < chunk_size + record
    assert sum(1 for _ in StreamReader(str(tmp_path / 'sized' / 'sized_0.mcap')).records) > 0


def test_qos_and_hash_recorded_as_given(tmp_path: Path) -> None:
    offers = [QosProfile(reliability='best_effort', durability='transient_local', depth=5,
                         history='keep_last'), QosProfile()]
    with BagWriter(tmp_path / 'qos', custom_data={'run': 'a'}) as bag:
        bag.add_topic('/a', 'std_msgs/msg/Float64MultiArray', qos=offers)
        bag.write('/a', serialize_message(_array(0)), T0)
        bag.custom_data['note'] = 'set before close'
    with BagReader(tmp_path / 'qos') as reader:
        info = reader.topics()['/a']
        assert load_qos(info.offered_qos_profiles) == offers
        assert reader.custom_data == {'run': 'a', 'note': 'set before close'}
    # rosbags matches the channel's QoS with metadata.yaml's, and checks the type hash against its own
    # RIHS01 computation from the stored definition.
    with AnyReader([tmp_path / 'qos']) as reader:
        assert sum(1 for _ in reader.messages()) == 1
        assert len(reader.connections[0].ext.offered_qos_profiles) == 2

    fake = 'RIHS01_' + '0' * 64
    with BagWriter(tmp_path / 'hash') as bag:
        bag.add_topic('/b', 'std_msgs/msg/Float64MultiArray', type_hash=fake)
    with BagReader(tmp_path / 'hash') as reader:
        assert reader.topics()['/b'].type_hash == fake


def test_writer_errors_name_the_problem(tmp_path: Path) -> None:
    with BagWriter(tmp_path / 'e') as bag:
        bag.add_topic('/a', 'std_msgs/msg/Float64MultiArray')
        with pytest.raises(BagWriteError, match="topic '/b' was not added"):
            bag.write('/b', b'\x00\x01\x00\x00', T0)
        with pytest.raises(BagWriteError, match='log_time_ns'):
            bag.write('/a', b'\x00\x01\x00\x00', -1)
        with pytest.raises(BagWriteError, match='data must be bytes'):
            bag.write('/a', 'text', T0)  # type: ignore[arg-type]
        with pytest.raises(BagWriteError, match='was added with type std_msgs/msg/Float64MultiArray'):
            bag.add_topic('/a', 'std_msgs/msg/String')
        with pytest.raises(MessageDefinitionError, match='not_a_pkg'):
            bag.add_topic('/c', 'not_a_pkg/msg/Thing')
        with pytest.raises(MessageDefinitionError, match='not of the form'):
            bag.add_topic('/c', 'JointState')
        bag.add_topic('/a', 'std_msgs/Float64MultiArray')  # same type again: accepted
    with pytest.raises(BagWriteError, match='closed'):
        bag.write('/a', b'\x00\x01\x00\x00', T0)
    with pytest.raises(BagWriteError, match='not empty'):
        BagWriter(tmp_path / 'e')
    with pytest.raises(BagWriteError, match='max_chunk_duration_s'):
        BagWriter(tmp_path / 'f', max_chunk_duration_s=0.0)
    with pytest.raises(BagWriteError, match='compression'):
        BagWriter(tmp_path / 'g', compression='gzip')
    with BagWriter(tmp_path / 'e', overwrite=True) as bag:
        bag.add_topic('/a', 'std_msgs/msg/Float64MultiArray')
    with BagReader(tmp_path / 'e') as reader:
        assert reader.message_count == 0 and list(reader.topics()) == ['/a']


def test_empty_bag_is_readable_by_rosbags(tmp_path: Path) -> None:
    with BagWriter(tmp_path / 'empty') as bag:
        bag.add_topic('/a', 'std_msgs/msg/Float64MultiArray')
    with AnyReader([tmp_path / 'empty']) as reader:
        assert [c.topic for c in reader.connections] == ['/a']
        assert list(reader.messages()) == []


def test_the_message_appender_writes_what_mcaps_add_message_writes_byte_for_byte(tmp_path: Path) -> None:
    """BagWriter appends message records itself (writer._MessageAppender: 5.9 -> ~2 us a message): the same writes,
    three topics, log times out of order and equal, several chunks, make the same file as mcap's own add_message
    (and the same metadata.yaml)."""
    payloads = [serialize_message(_joint_state(3)), b'\x00\x01\x00\x00' + bytes(13), b'']
    writes = [(('/a', '/b', '/c')[i % 3], payloads[i % 3], T0 + 1000 * i - (700 if i % 7 == 3 else 0), i % 5)
              for i in range(400)]
    files = []
    for name, fast in (('fast', True), ('mcap', False)):
        with BagWriter(tmp_path / name / 'bag', chunk_size=4096, max_chunk_duration_s=3600.0, auto_flush=False) as bag:
            assert bag._append is not None, 'the appender did not attach to this mcap version'
            if not fast:
                bag._append = None
            bag.add_topic('/a', 'sensor_msgs/msg/JointState')
            bag.add_topic('/b', 'std_msgs/msg/Float64MultiArray')
            bag.add_topic('/c', 'rosgraph_msgs/msg/Clock')
            for topic, data, t, seq in writes:
                bag.write(topic, data, t, publish_time_ns=t - 5, sequence=seq)
        files.append(((tmp_path / name / 'bag' / 'bag_0.mcap').read_bytes(),
                      (tmp_path / name / 'bag' / 'metadata.yaml').read_text()))
    assert files[0][0] == files[1][0]
    assert files[0][1] == files[1][1]
    with (tmp_path / 'fast' / 'bag' / 'bag_0.mcap').open('rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) > 3 and summary.statistics.message_count == 400
