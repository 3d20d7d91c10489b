"""The raw CDR codecs of the control loop against rclpy's own serialization (ros/cdr.py).

Every writer's bytes deserialize with ``rclpy.serialization.deserialize_message`` and with rosbags (the
independent reader the bag tests use) to the message they stand for; every reader decodes ``serialize_message``'s bytes
to the message's values (bit for bit: float64 end to end, NaN and inf included); malformed bytes raise
CdrError, never anything else.
"""

from __future__ import annotations

import math
import struct
from array import array

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point, PointStamped, Pose, PoseArray, Quaternion
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from dual_space_controller.ros import cdr

names = st.lists(st.text(st.characters(codec='utf-8', exclude_characters='\x00'), max_size=12), min_size=0,
                 max_size=8)
finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)
stamps = st.integers(min_value=0, max_value=2**31 * 10**9 - 1)
frames = st.text(st.characters(codec='utf-8', exclude_characters='\x00'), max_size=20)


_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def _rosbags(raw: bytes, typename: str):
    """rosbags' CDR deserializer (checks that the whole payload is consumed)."""
    return _TYPESTORE.deserialize_cdr(raw, typename)


def _same(a, b) -> bool:
    """Equal bit for bit (NaN == NaN)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and a.tobytes() == b.tobytes()


@settings(max_examples=150, deadline=None)
@given(nm=names, stamp=stamps, frame=frames, data=st.data())
def test_joint_state_writer_and_reader(nm, stamp, frame, data):
    n = len(nm)
    q, v, e = (data.draw(st.lists(finite_or_not, min_size=n, max_size=n)) for _ in range(3))
    raw = cdr.JointStateWriter(nm, frame).fill(stamp, q, v, e)
    msg = deserialize_message(raw, JointState)
    assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamp and msg.header.frame_id == frame
    assert list(msg.name) == nm and _same(msg.position, q) and _same(msg.velocity, v) and _same(msg.effort, e)
    ref = serialize_message(msg)
    assert _rosbags(raw, 'sensor_msgs/msg/JointState').name == nm
    d = cdr.read_joint_state(ref)
    assert (d.stamp, d.frame_id, d.name) == (stamp, frame, tuple(nm))
    assert _same(d.position, q) and _same(d.velocity, v) and _same(d.effort, e)


@settings(max_examples=80, deadline=None)
@given(nm=names, data=st.data())
def test_joint_state_reader_with_arrays_of_other_lengths(nm, data):
    """Position, velocity and effort may have any length (empty effort included): the reader says which."""
    msg = JointState(name=nm)
    msg.position = data.draw(st.lists(finite_or_not, max_size=4))
    msg.velocity = data.draw(st.lists(finite_or_not, max_size=4))
    msg.effort = data.draw(st.lists(finite_or_not, max_size=4))
    d = cdr.read_joint_state(serialize_message(msg))
    assert _same(d.position, msg.position) and _same(d.velocity, msg.velocity) and _same(d.effort, msg.effort)


@settings(max_examples=80, deadline=None)
@given(nm=names, stamp=stamps, data=st.data())
def test_named_vector_writer(nm, stamp, data):
    vals = data.draw(st.lists(finite_or_not, min_size=len(nm), max_size=len(nm)))
    raw = cdr.NamedVectorWriter(nm).fill(stamp, vals)
    msg = deserialize_message(raw, JointState)
    assert list(msg.name) == nm and _same(msg.position, vals) and len(msg.velocity) == 0
    assert _same(msg.effort, [0.0] * len(nm)) and _same(_rosbags(raw, 'sensor_msgs/msg/JointState').position, vals)
    assert cdr.read_stamp(raw) == stamp


@settings(max_examples=80, deadline=None)
@given(tau=st.lists(finite_or_not, min_size=1, max_size=7))
def test_command_writer_and_reader(tau):
    raw = cdr.CommandWriter(len(tau)).fill(tau)
    msg = deserialize_message(raw, Float64MultiArray)
    assert _same(msg.data, tau) and msg.layout.data_offset == 0
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [('joints', len(tau), len(tau))]
    assert _same(_rosbags(raw, 'std_msgs/msg/Float64MultiArray').data, tau)
    assert _same(cdr.read_command(serialize_message(msg)), tau)


@settings(max_examples=50, deadline=None)
@given(data=st.lists(finite_or_not, max_size=5), labels=st.lists(frames, max_size=3),
       offset=st.integers(0, 2**32 - 1))
def test_command_reader_with_any_layout(data, labels, offset):
    msg = Float64MultiArray(data=data)
    msg.layout.dim = [MultiArrayDimension(label=s, size=3, stride=4) for s in labels]
    msg.layout.data_offset = offset
    assert _same(cdr.read_command(serialize_message(msg)), data)


@settings(max_examples=80, deadline=None)
@given(stamp=stamps, frame=frames, xyz=st.lists(finite_or_not, min_size=3, max_size=3))
def test_point_writer_and_reader(stamp, frame, xyz):
    raw = cdr.PointWriter(frame).fill(stamp, xyz)
    msg = deserialize_message(raw, PointStamped)
    assert _same([msg.point.x, msg.point.y, msg.point.z], xyz) and msg.header.frame_id == frame
    assert _rosbags(raw, 'geometry_msgs/msg/PointStamped').header.frame_id == frame
    s, f, p = cdr.read_point(serialize_message(msg))
    assert (s, f) == (stamp, frame) and _same(p, xyz)


@settings(max_examples=80, deadline=None)
@given(stamp=stamps, frame=frames, m=st.integers(1, 4), data=st.data())
def test_image_points_writer_and_reader(stamp, frame, m, data):
    vals = data.draw(st.lists(finite_or_not, min_size=2 * m, max_size=2 * m))
    w = cdr.ImagePointsWriter(m, frame)
    for no_frame in (False, True):
        raw = w.fill(stamp, np.array(vals), no_frame=no_frame)
        msg = deserialize_message(raw, PoseArray)
        assert msg.header.frame_id == ('' if no_frame else frame) and len(msg.poses) == m
        got = [c for p in msg.poses for c in (p.position.x, p.position.y)]
        assert _same(got, vals)
        assert all((p.position.z, p.orientation.w) == (0.0, 1.0) for p in msg.poses)
        assert len(_rosbags(raw, 'geometry_msgs/msg/PoseArray').poses) == m
        s, f, x = cdr.read_image_points(serialize_message(msg))
        assert s == stamp and f == msg.header.frame_id and _same(x, vals)


def test_image_points_reader_ignores_z_and_orientation():
    msg = PoseArray(poses=[Pose(position=Point(x=1.0, y=2.0, z=3.0), orientation=Quaternion(x=0.5, w=0.5))])
    _, _, x = cdr.read_image_points(serialize_message(msg))
    assert x.tolist() == [1.0, 2.0]
    assert cdr.read_image_points(serialize_message(PoseArray()))[2].shape == (0,)


def test_clock():
    raw = cdr.clock_message(12_345_678_901)
    msg = deserialize_message(raw, Clock)
    assert (msg.clock.sec, msg.clock.nanosec) == (12, 345_678_901)
    assert cdr.read_clock(serialize_message(msg)) == 12_345_678_901


@settings(max_examples=100, deadline=None)
@given(stamp=stamps, statuses=st.lists(st.tuples(st.integers(0, 3), frames, frames, frames,
                                                 st.lists(st.tuples(frames, frames), max_size=6)), max_size=3))
def test_diagnostic_array(stamp, statuses):
    """The status encoder against rclpy's deserializer and rosbags' (which checks the whole payload is read)."""
    raw = cdr.diagnostic_array(stamp, statuses)
    msg = deserialize_message(raw, DiagnosticArray)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(stamp, 10**9) and msg.header.frame_id == ''
    got = [(s.level[0], s.name, s.message, s.hardware_id, [(kv.key, kv.value) for kv in s.values])
           for s in msg.status]
    assert got == [(lv, n, m, h, list(v)) for lv, n, m, h, v in statuses]
    assert len(_rosbags(raw, 'diagnostic_msgs/msg/DiagnosticArray').status) == len(statuses)
    assert deserialize_message(serialize_message(msg), DiagnosticArray) == msg


def test_writers_reuse_their_buffer_without_aliasing():
    """A writer's result is an immutable copy: the next fill does not change a message already handed out."""
    w = cdr.CommandWriter(2)
    a = w.fill([1.0, 2.0])
    b = w.fill([3.0, 4.0])
    assert cdr.read_command(a).tolist() == [1.0, 2.0] and cdr.read_command(b).tolist() == [3.0, 4.0]


@settings(max_examples=200, deadline=None)
@given(junk=st.binary(max_size=200))
def test_malformed_bytes_raise_cdr_error_only(junk):
    for read in (cdr.read_joint_state, cdr.read_command, cdr.read_point, cdr.read_image_points, cdr.read_clock):
        try:
            read(junk)
        except cdr.CdrError:
            pass


def test_truncated_messages_are_refused():
    msg = JointState(name=['a', 'b'], position=[1.0, 2.0], velocity=[3.0, 4.0], effort=[5.0, 6.0])
    raw = serialize_message(msg)
    for cut in range(0, len(raw) - 1, 3):
        with pytest.raises(cdr.CdrError):
            cdr.read_joint_state(raw[:cut])
    huge = bytearray(raw)
    struct.pack_into('<I', huge, 4 + 8 + 8, 2**31)   # the name count
    with pytest.raises(cdr.CdrError, match='does not fit'):
        cdr.read_joint_state(bytes(huge))
    with pytest.raises(cdr.CdrError, match='little-endian'):
        cdr.read_command(b'\x00\x00\x00\x00' + bytes(8))


def test_reused_rclpy_message_types_still_match():
    """The JointState the plant used to build with array('d') fields serializes to the writer's layout."""
    msg = JointState(name=['joint1', 'joint2'])
    msg.header.stamp.sec, msg.header.stamp.nanosec = 3, 5
    msg.position, msg.velocity = array('d', [0.1, 0.2]), array('d', [math.pi, 1e-300])
    msg.effort = array('d', [-0.0, 7.0])
    raw = cdr.JointStateWriter(['joint1', 'joint2']).fill(3_000_000_005, [0.1, 0.2], [math.pi, 1e-300], [-0.0, 7.0])
    assert deserialize_message(raw, JointState) == msg


@settings(max_examples=60, deadline=None)
@given(msgs=st.lists(st.tuples(st.sampled_from([['a', 'b'], ['a', 'b', 'c'], ['joint1', 'joint2']]),
                               st.sampled_from(['', 'f']), stamps, st.data()), min_size=1, max_size=6))
def test_cached_joint_state_reader_equals_the_plain_one(msgs):
    """A stream that changes its names, frame or sizes now and then: the cache never answers for another layout."""
    reader = cdr.JointStateReader()
    for nm, frame, stamp, data in msgs:
        n = len(nm)
        q, v, e = (data.draw(st.lists(finite_or_not, min_size=n, max_size=n)) for _ in range(3))
        raw = cdr.JointStateWriter(nm, frame).fill(stamp, q, v, e)
        for _ in range(2):   # the second time through the cache
            got, ref = reader.read(raw), cdr.read_joint_state(raw)
            want = (stamp, frame, tuple(nm))
            assert (got.stamp, got.frame_id, got.name) == (ref.stamp, ref.frame_id, ref.name) == want
            assert _same(got.position, q) and _same(got.velocity, v) and _same(got.effort, e)
    other = JointState(name=['a', 'b'], position=[1.0], velocity=[2.0, 3.0], effort=[4.0])
    d = reader.read(serialize_message(other))
    assert _same(d.position, [1.0]) and _same(d.velocity, [2.0, 3.0]) and _same(d.effort, [4.0])


@settings(max_examples=60, deadline=None)
@given(msgs=st.lists(st.tuples(st.integers(1, 3), st.sampled_from(['psd_image', '']), stamps, st.data()),
                     min_size=1, max_size=6))
def test_cached_image_points_reader_equals_the_plain_one(msgs):
    reader = cdr.ImagePointsReader()
    for m, frame, stamp, data in msgs:
        vals = data.draw(st.lists(finite_or_not, min_size=2 * m, max_size=2 * m))
        raw = cdr.ImagePointsWriter(m, frame).fill(stamp, np.array(vals))
        for _ in range(2):
            s, f, x = reader.read(raw)
            assert (s, f) == (stamp, frame) and _same(x, vals)
    assert reader.read(serialize_message(PoseArray()))[2].shape == (0,)
