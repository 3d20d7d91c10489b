"""Raw CDR codecs for the messages of the control loop: serialized bytes in and out, without rclpy's conversion.

Why: rclpy converts a message between Python objects and C structs on every publish and take. On this machine
that costs 30-55 us per JointState (deserialize a 2-joint state: 34 us; publish the 60-name controller state:
29 us), against 2-5 us for packing the same bytes with :mod:`struct` (``bench/bench_ros.py --codec``). At 1 kHz
with four to six such messages per period in each node, the conversions were the largest cost of the loop after
the middleware itself. The nodes therefore subscribe with ``raw=True`` and publish ``bytes``
(``Publisher.publish(bytes)`` is ``publish_raw`` in rclpy Jazzy); the message *types* on the topics are unchanged
(sensor_msgs/JointState, std_msgs/Float64MultiArray, geometry_msgs/PointStamped, geometry_msgs/PoseArray,
rosgraph_msgs/Clock), so every other ROS tool, bag reader and rclpy subscriber sees ordinary messages.

Encoding (OMG CDR as ROS 2 uses it, XCDR1 little endian, i.e. what rmw_fastrtps_cpp produces): a 4-byte
encapsulation header ``00 01 00 00`` (CDR_LE), then the fields in declaration order, each primitive aligned to
its size relative to the first byte after the header; a string is a uint32 length that counts the terminating
NUL, the bytes, the NUL; a sequence is a uint32 count, then its elements (a double sequence aligned to 8 before
its first element; an empty one has no alignment padding). Padding bytes are written as zeros here (Fast-CDR
leaves them uninitialized); readers ignore them. ``test/test_ros_cdr.py`` holds every encoder against
``rclpy.serialization.deserialize_message`` and every decoder against ``serialize_message``, for random messages.

Writers (``*Writer``) keep a pre-encoded message whose layout is fixed (names, frame ids and sizes do not change
between messages) and pack only the stamp and the numbers into it; readers (``read_*``) decode any valid
message of their type and raise :class:`CdrError` (a ValueError) on a truncated or malformed one, which the
nodes count as a rejected input.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: Encapsulation header of little-endian plain CDR (the representation identifier CDR_LE, options 0).
HEADER = b'\x00\x01\x00\x00'
_ORIGIN = 4   # alignment is relative to the byte after the encapsulation header

_U32 = struct.Struct('<I')
_STAMP = struct.Struct('<iI')


class CdrError(ValueError):
    """A serialized message that is truncated, malformed or not little-endian CDR."""


def _align(pos: int, n: int) -> int:
    """``pos`` (absolute offset) moved to the next multiple of ``n`` relative to the payload origin."""
    rel = pos - _ORIGIN
    return pos + (-rel) % n


# ---------------------------------------------------------------------------------------------------------
# Encoding


class _Encoder:
    """Appends CDR fields to a bytearray (used once per layout; the writers then patch numbers in place)."""

    def __init__(self) -> None:
        self.buf = bytearray(HEADER)

    def _pad(self, n: int) -> None:
        self.buf += b'\x00' * ((-(len(self.buf) - _ORIGIN)) % n)

    def u32(self, v: int) -> int:
        self._pad(4)
        at = len(self.buf)
        self.buf += _U32.pack(v)
        return at

    def stamp(self, ns: int) -> int:
        self._pad(4)
        at = len(self.buf)
        self.buf += _STAMP.pack(*divmod(int(ns), 1_000_000_000))
        return at

    def string(self, s: str) -> None:
        b = s.encode('utf-8')
        self.u32(len(b) + 1)
        self.buf += b + b'\x00'

    def doubles(self, values: Sequence[float]) -> int:
        """Fixed-size run of doubles (a struct's fields): aligned to 8; returns the offset of the first."""
        self._pad(8)
        at = len(self.buf)
        self.buf += struct.pack(f'<{len(values)}d', *values)
        return at

    def double_seq(self, values: Sequence[float]) -> int:
        """A sequence<double>; returns the offset of its first element (of where it would be if empty)."""
        self.u32(len(values))
        if values:
            self._pad(8)
        at = len(self.buf)
        self.buf += struct.pack(f'<{len(values)}d', *values)
        return at

    def strings(self, values: Sequence[str]) -> None:
        """A sequence<string>: its length, then each string."""
        self.u32(len(values))
        for v in values:
            self.string(v)

    def header(self, ns: int, frame: str) -> int:
        at = self.stamp(ns)
        self.string(frame)
        return at


def _set_stamp(buf: bytearray, at: int, ns: int) -> None:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    _STAMP.pack_into(buf, at, sec, nsec)


class JointStateWriter:
    """sensor_msgs/JointState with fixed names (n joints): stamp and position/velocity/effort packed per message.

    ``fill(stamp_ns, q, v, effort)`` returns the serialized message (``bytes``, for ``Publisher.publish``).
    """

    def __init__(self, names: Sequence[str], frame: str = '') -> None:
        n = len(names)
        e = _Encoder()
        self._stamp = e.header(0, frame)
        e.strings(names)
        self._pos = e.double_seq([0.0] * n)
        self._vel = e.double_seq([0.0] * n)
        self._eff = e.double_seq([0.0] * n)
        self.n = n
        self._buf = e.buf
        self._vec = struct.Struct(f'<{n}d')

    def fill(self, stamp: int, q: Array | Sequence[float], v: Array | Sequence[float],
             effort: Array | Sequence[float]) -> bytes:
        """The message with a new stamp (ns) and values (rad, rad/s, N m)."""
        buf, vec = self._buf, self._vec
        _set_stamp(buf, self._stamp, stamp)
        vec.pack_into(buf, self._pos, *q)
        vec.pack_into(buf, self._vel, *v)
        vec.pack_into(buf, self._eff, *effort)
        return bytes(buf)


class NamedVectorWriter:
    """sensor_msgs/JointState used as a named vector: fixed names, ``position`` = values, ``effort`` = zeros.

    ``velocity`` is empty; ``effort`` is filled with zeros (an empty trailing array trips some CDR readers,
    DESIGN.md section 5).
    """

    def __init__(self, names: Sequence[str], frame: str = '') -> None:
        n = len(names)
        e = _Encoder()
        self._stamp = e.header(0, frame)
        e.strings(names)
        self._pos = e.double_seq([0.0] * n)
        e.double_seq([])
        e.double_seq([0.0] * n)
        self.n = n
        self._buf = e.buf
        self._vec = struct.Struct(f'<{n}d')

    def fill(self, stamp: int, values: Sequence[float]) -> bytes:
        """The message with a new stamp (ns) and ``len(names)`` values."""
        _set_stamp(self._buf, self._stamp, stamp)
        self._vec.pack_into(self._buf, self._pos, *values)
        return bytes(self._buf)


class CommandWriter:
    """std_msgs/Float64MultiArray effort command, one value per joint (N m), ros2_control's convention.

    layout.dim = [(label 'joints', size n, stride n)], data_offset 0.
    """

    def __init__(self, n: int) -> None:
        e = _Encoder()
        e.u32(1)
        e.string('joints')
        e.u32(n)
        e.u32(n)
        e.u32(0)
        self._data = e.double_seq([0.0] * n)
        self._buf = e.buf
        self._vec = struct.Struct(f'<{n}d')

    def fill(self, tau: Array | Sequence[float]) -> bytes:
        """The message with new efforts (N m)."""
        self._vec.pack_into(self._buf, self._data, *tau)
        return bytes(self._buf)


class PointWriter:
    """geometry_msgs/PointStamped (m) in a fixed frame."""

    def __init__(self, frame: str) -> None:
        e = _Encoder()
        self._stamp = e.header(0, frame)
        self._xyz = e.doubles([0.0, 0.0, 0.0])
        self._buf = e.buf
        self._vec = struct.Struct('<3d')

    def fill(self, stamp: int, r: Array | Sequence[float]) -> bytes:
        """The message with a new stamp (ns) and position (x, y[, z]); z = 0 when r has two elements."""
        x, y = float(r[0]), float(r[1])
        z = float(r[2]) if len(r) > 2 else 0.0
        _set_stamp(self._buf, self._stamp, stamp)
        self._vec.pack_into(self._buf, self._xyz, x, y, z)
        return bytes(self._buf)


class ImagePointsWriter:
    """geometry_msgs/PoseArray of m image points: ``poses[i].position`` = (x_h, x_v, 0) V, orientation w = 1.

    ``fill(stamp, values)``: values (2m,) V (NaN = not visible); ``no_frame=True`` writes an empty frame_id (the
    camera has no frame yet; the frame id then has another length, so that message has its own layout).
    """

    def __init__(self, m: int, frame: str) -> None:
        self.m = m
        self._layouts = {False: self._layout(frame), True: self._layout('')}

    def _layout(self, frame: str) -> tuple[bytearray, int, list[int]]:
        e = _Encoder()
        stamp = e.header(0, frame)
        e.u32(self.m)
        at = []
        for _ in range(self.m):
            at.append(e.doubles([0.0, 0.0, 0.0]))
            e.doubles([0.0, 0.0, 0.0, 1.0])
        return e.buf, stamp, at

    def fill(self, stamp: int, values: Array | Sequence[float], *, no_frame: bool = False) -> bytes:
        """The message with a new stamp (ns) and (x_h, x_v) per point (V)."""
        buf, st, at = self._layouts[no_frame]
        _set_stamp(buf, st, stamp)
        vals = values.tolist() if isinstance(values, np.ndarray) else list(values)
        for i, off in enumerate(at):
            struct.pack_into('<2d', buf, off, vals[2 * i], vals[2 * i + 1])
        return bytes(buf)


def clock_message(ns: int) -> bytes:
    """rosgraph_msgs/Clock of ``ns`` nanoseconds."""
    return HEADER + _STAMP.pack(*divmod(int(ns), 1_000_000_000))


def diagnostic_array(stamp: int, statuses: Sequence[tuple[int, str, str, str, Sequence[tuple[str, str]]]]) -> bytes:
    """diagnostic_msgs/DiagnosticArray of ``statuses``, each ``(level, name, message, hardware_id, [(k, v), ...])``.

    The header has the ``stamp`` (ns) and no frame.

    The nodes' status, published from inside their realtime loops: built as rclpy objects (a KeyValue per
    value) and converted by rclpy it cost ~120 us for 50 values, this costs a few.
    """
    e = _Encoder()
    e.header(stamp, '')
    e.u32(len(statuses))
    for level, name, message, hardware_id, values in statuses:
        e.buf.append(level & 0xFF)
        e.string(name)
        e.string(message)
        e.string(hardware_id)
        e.u32(len(values))
        for k, v in values:
            e.string(k)
            e.string(v)
    return bytes(e.buf)


class MarkerSpec(NamedTuple):
    """What a visualization_msgs/Marker of this package sets.

    Every other field is the message's default (identity orientation, zero lifetime, no colors, texture, uv
    coordinates, text or mesh).
    """

    ns: str
    frame: str
    stamp: int                      #: ns
    mid: int
    kind: int                       #: Marker.LINE_STRIP, SPHERE_LIST, ...
    width: float                    #: scale x = y = z
    color: tuple[float, float, float, float]
    points: Array                   #: (n, 3) doubles, m
    frame_locked: bool = True


_F32x4 = struct.Struct('<4f')
_I32x3 = struct.Struct('<3i')


def marker_array(markers: Sequence[MarkerSpec]) -> bytes:
    """visualization_msgs/MarkerArray (action ADD) of ``markers``; points packed from an array, not per object.

    The controller's path markers (two paths of up to ``markers.path_points`` points) cost ~2.5 ms as rclpy
    objects (a geometry_msgs/Point each), a missed period when published from the realtime loop.
    """
    e = _Encoder()
    e.u32(len(markers))
    for m in markers:
        e.header(m.stamp, m.frame)
        e.string(m.ns)
        e._pad(4)
        e.buf += _I32x3.pack(m.mid, m.kind, 0)
        e.doubles((0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))          # pose: position, orientation (x, y, z, w)
        e.doubles((m.width, m.width, m.width))                  # scale
        e._pad(4)
        e.buf += _F32x4.pack(*m.color)
        e.buf += _STAMP.pack(0, 0)                              # lifetime
        e.buf.append(1 if m.frame_locked else 0)
        pts = np.ascontiguousarray(m.points, dtype='<f8').reshape(-1, 3)
        e.u32(pts.shape[0])
        if pts.shape[0]:
            e._pad(8)
            e.buf += pts.tobytes()
        e.u32(0)                                                # colors
        e.string('')                                            # texture_resource
        e.header(0, '')                                         # texture: header, format, data
        e.string('')
        e.u32(0)
        e.u32(0)                                                # uv_coordinates
        e.string('')                                            # text
        e.string('')                                            # mesh_resource
        e.string('')                                            # mesh_file: filename, data
        e.u32(0)
        e.buf.append(0)                                         # mesh_use_embedded_materials
    return bytes(e.buf)


# ---------------------------------------------------------------------------------------------------------
# Decoding


class _Reader:
    """Sequential CDR reader over one message."""

    __slots__ = ('b', 'pos')

    def __init__(self, data: bytes) -> None:
        if len(data) < 4 or data[1] != 1:
            raise CdrError('not a little-endian CDR message (encapsulation header)'
                           if len(data) >= 4 else f'message of {len(data)} bytes is truncated')
        self.b = data
        self.pos = 4

    def _need(self, n: int) -> None:
        if self.pos + n > len(self.b):
            raise CdrError(f'message of {len(self.b)} bytes is truncated (needs {self.pos + n})')

    def u32(self) -> int:
        self.pos = _align(self.pos, 4)
        self._need(4)
        (v,) = _U32.unpack_from(self.b, self.pos)
        self.pos += 4
        return int(v)

    def count(self, elem_size: int) -> int:
        n = self.u32()
        if n * elem_size > len(self.b) - self.pos:
            raise CdrError(f'sequence of {n} elements does not fit in a message of {len(self.b)} bytes')
        return n

    def stamp(self) -> int:
        self.pos = _align(self.pos, 4)
        self._need(8)
        sec, nsec = _STAMP.unpack_from(self.b, self.pos)
        self.pos += 8
        return int(sec) * 1_000_000_000 + int(nsec)

    def string(self) -> str:
        n = self.count(1)
        if n == 0:
            raise CdrError('string without its terminating NUL')
        self._need(n)
        raw = self.b[self.pos:self.pos + n - 1]
        self.pos += n
        try:
            return raw.decode('utf-8')
        except UnicodeDecodeError as e:
            raise CdrError(f'string is not UTF-8: {e}') from None

    def skip_string(self) -> None:
        n = self.count(1)
        self._need(n)
        self.pos += n

    def doubles(self, n: int) -> Array:
        if n:
            self.pos = _align(self.pos, 8)
        self._need(8 * n)
        out = np.frombuffer(self.b, dtype='<f8', count=n, offset=self.pos)
        self.pos += 8 * n
        return out

    def double_seq(self) -> Array:
        return self.doubles(self.count(8))


class JointStateData(NamedTuple):
    """A decoded JointState (arrays are read-only views into the message bytes)."""

    stamp: int
    frame_id: str
    name: tuple[str, ...]
    position: Array
    velocity: Array
    effort: Array


def read_joint_state(data: bytes) -> JointStateData:
    """Decode sensor_msgs/JointState (raises CdrError)."""
    r = _Reader(data)
    stamp = r.stamp()
    frame = r.string()
    names = tuple(r.string() for _ in range(r.count(5)))
    return JointStateData(stamp, frame, names, r.double_seq(), r.double_seq(), r.double_seq())


def read_stamp(data: bytes) -> int:
    """The header stamp (ns) of any message that starts with a std_msgs/Header (raises CdrError)."""
    return _Reader(data).stamp()


def read_command(data: bytes) -> Array:
    """The ``data`` of a std_msgs/Float64MultiArray (N m per joint for an effort command; raises CdrError)."""
    r = _Reader(data)
    for _ in range(r.count(12)):
        r.skip_string()
        r.u32()
        r.u32()
    r.u32()   # data_offset
    return r.double_seq()


def read_point(data: bytes) -> tuple[int, str, Array]:
    """(stamp ns, frame_id, (x, y, z)) of a geometry_msgs/PointStamped (raises CdrError)."""
    r = _Reader(data)
    stamp = r.stamp()
    frame = r.string()
    return stamp, frame, r.doubles(3)


def read_image_points(data: bytes) -> tuple[int, str, Array]:
    """(stamp ns, frame_id, (x_h, x_v) per pose as a (2m,) array in V) of a geometry_msgs/PoseArray."""
    r = _Reader(data)
    stamp = r.stamp()
    frame = r.string()
    n = r.count(56)
    if n == 0:
        return stamp, frame, np.zeros(0)
    poses = r.doubles(7 * n).reshape(n, 7)
    return stamp, frame, np.ascontiguousarray(poses[:, :2]).reshape(2 * n)


def read_clock(data: bytes) -> int:
    """rosgraph_msgs/Clock in ns (raises CdrError)."""
    return _Reader(data).stamp()



# ---------------------------------------------------------------------------------------------------------
# Readers with a layout cache: a stream of messages from one publisher has the same frame id, names and
# sizes in every message, so after the first one only the stamp and the numbers are read (a bytes comparison
# of the fixed part guards the cache: any other message takes the general path).


class JointStateReader:
    """:func:`read_joint_state` for a stream of messages: the layout of the last one is remembered."""

    def __init__(self) -> None:
        self._len = -1
        self._fixed = b''
        self._frame = ''
        self._names: tuple[str, ...] = ()
        self._at: tuple[int, int, int, int] = (0, 0, 0, 0)   # end of the fixed part, offsets of the arrays
        self._n = 0

    def read(self, data: bytes) -> JointStateData:
        """Decode sensor_msgs/JointState (raises CdrError)."""
        end, p, v, e = self._at
        if len(data) == self._len and data[12:end] == self._fixed:
            n = self._n
            sec, nsec = _STAMP.unpack_from(data, 4)
            return JointStateData(int(sec) * 1_000_000_000 + int(nsec), self._frame, self._names,
                                  np.frombuffer(data, '<f8', n, p), np.frombuffer(data, '<f8', n, v),
                                  np.frombuffer(data, '<f8', n, e))
        d = read_joint_state(data)
        n = len(d.name)
        if len(d.position) == len(d.velocity) == len(d.effort) == n and n > 0:
            r = _Reader(data)
            r.stamp()
            r.string()
            for _ in range(r.count(5)):
                r.string()
            r.u32()
            p = _align(r.pos, 8)
            end = r.pos
            v = _align(p + 8 * n + 4, 8)
            e = _align(v + 8 * n + 4, 8)
            if e + 8 * n == len(data):
                # the fixed part: frame id, names, and the counts and padding around the arrays
                self._len, self._n, self._frame, self._names = len(data), n, d.frame_id, d.name
                self._fixed = data[12:end]
                self._at = (end, p, v, e)
        return d


class ImagePointsReader:
    """:func:`read_image_points` for a stream of messages: the layout of the last one is remembered."""

    def __init__(self) -> None:
        self._len = -1
        self._fixed = b''
        self._frame = ''
        self._poses: struct.Struct | None = None
        self._at = 0

    def read(self, data: bytes) -> tuple[int, str, Array]:
        """(stamp ns, frame_id, (x_h, x_v) per pose, (2m,) V) of a geometry_msgs/PoseArray (raises CdrError)."""
        if len(data) == self._len and self._poses is not None and data[12:self._at] == self._fixed:
            sec, nsec = _STAMP.unpack_from(data, 4)
            vals = self._poses.unpack_from(data, self._at)
            x = [c for i in range(0, len(vals), 7) for c in (vals[i], vals[i + 1])]
            return int(sec) * 1_000_000_000 + int(nsec), self._frame, np.array(x)
        out = read_image_points(data)
        r = _Reader(data)
        r.stamp()
        frame = r.string()
        n = r.u32()
        at = _align(r.pos, 8) if n else r.pos
        if n and at + 56 * n == len(data):
            self._len, self._frame, self._at = len(data), frame, at
            self._fixed = data[12:at]
            self._poses = struct.Struct(f'<{7 * n}d')
        return out
