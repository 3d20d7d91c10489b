# mypy: allow-untyped-calls
"""Message conversions (float64 end to end, integer-nanosecond times), input checks, reused messages.

Conversions keep float64 end to end (``JointState``, ``PoseArray``, ``Float64MultiArray`` carry float64),
so a value crosses the graph bit for bit. Times are integer nanoseconds (``builtin_interfaces/Time``).

:meth:`JointOrder.check` and :func:`check_image_points` classify a malformed joint state or image message
(missing or unknown joints, wrong sizes, NaN / inf other than the camera's all-NaN "not visible" point,
values out of range) so the nodes can reject and count it by reason (:data:`JOINT_STATE_REJECTS`,
:data:`IMAGE_REJECTS`).
"""

from __future__ import annotations

from array import array
from collections.abc import Sequence
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import Point, PointStamped, Pose, PoseArray, Quaternion
from numpy.typing import NDArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from dual_space_controller.core.errors import ConfigError
from dual_space_controller.ros.topics import FRAME_BASE, FRAME_IMAGE

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------------------------------------
# Time and messages


def time_msg(ns: int) -> TimeMsg:
    """``builtin_interfaces/Time`` of ``ns`` nanoseconds (>= 0)."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return TimeMsg(sec=sec, nanosec=nsec)


def stamp_ns(stamp: TimeMsg) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time``."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def period_ns(dt: float) -> int:
    """A control period in whole nanoseconds (lockstep stamps are ``k * period_ns``)."""
    ns = round(dt * 1e9)
    if ns <= 0 or abs(ns - dt * 1e9) > 1e-3:
        raise ConfigError('control_period', dt, 'must be a whole number of nanoseconds > 0 (s)')
    return ns


def joint_state_msg(stamp: int, names: Sequence[str], q: Array, v: Array, effort: Array) -> JointState:
    """``sensor_msgs/JointState`` (rad, rad/s, N m), header stamped ``stamp`` ns, frame ''."""
    msg = JointState()
    msg.header.stamp = time_msg(stamp)
    msg.name = list(names)
    msg.position = q.tolist()
    msg.velocity = v.tolist()
    msg.effort = effort.tolist()
    return msg


class JointOrder:
    """Maps the names of JointState messages to a configured joint order (cached per name list)."""

    def __init__(self, joint_names: Sequence[str]) -> None:
        self.joint_names = tuple(joint_names)
        self._names: tuple[str, ...] | None = None
        self._index: list[int] | None = None
        # cache of check(): the last name list and its (index, reason, text)
        self._check_names: tuple[str, ...] | None = None
        self._check_result: tuple[list[int] | None, str | None, str] = (None, None, '')

    def index(self, names: Sequence[str]) -> list[int] | None:
        """Positions of the configured joints in ``names``; None if one is missing."""
        key = tuple(names)
        if key != self._names:
            pos = {n: i for i, n in enumerate(key)}
            idx = [pos.get(n, -1) for n in self.joint_names]
            self._names, self._index = key, (None if -1 in idx else idx)
        return self._index

    def extract(self, msg: JointState) -> tuple[Array, Array, str | None]:
        """(q, v) in the configured order, or an error text when the message cannot be used."""
        idx = self.index(msg.name)
        if idx is None:
            missing = [n for n in self.joint_names if n not in tuple(msg.name)]
            return _EMPTY, _EMPTY, f'joint state lacks joint(s) {missing} (has {list(msg.name)})'
        pos = np.frombuffer(msg.position, dtype=np.float64) if len(msg.position) else _EMPTY
        vel = np.frombuffer(msg.velocity, dtype=np.float64) if len(msg.velocity) else _EMPTY
        if pos.shape[0] != len(msg.name) or vel.shape[0] != len(msg.name):
            return _EMPTY, _EMPTY, (f'joint state needs position and velocity for every name '
                                    f'({len(msg.name)} names, {pos.shape[0]} positions, {vel.shape[0]} velocities)')
        return pos[idx], vel[idx], None

    def check(self, msg: JointState, max_velocity: float = 0.0) -> tuple[Array, Array, str | None, str]:
        """(q, v) in the configured order, or the reason (one of :data:`JOINT_STATE_REJECTS`) and a text.

        Rejected: a configured joint missing; a name that is not a configured joint (another robot's
        message on this topic) or a repeated name; position or velocity arrays whose length differs from the
        names; a NaN or inf position or velocity; ``|velocity| > max_velocity`` (rad/s; 0: no bound). The
        effort field is not used and not checked.
        """
        names = msg.name
        key = tuple(names)
        if key != self._check_names:
            self._check_names = key
            self._check_result = self._classify_names(key)
        idx, reason, text = self._check_result
        if idx is None:
            return _EMPTY, _EMPTY, reason, text
        n = len(key)
        pos = _float_array(msg.position)
        vel = _float_array(msg.velocity)
        if pos.shape[0] != n or vel.shape[0] != n:
            return _EMPTY, _EMPTY, 'wrong_size', (f'{n} names, {pos.shape[0]} positions, {vel.shape[0]} '
                                                  'velocities: need one position and velocity per name')
        q, v = pos[idx], vel[idx]
        if not (np.isfinite(q).all() and np.isfinite(v).all()):
            return _EMPTY, _EMPTY, 'non_finite', f'non-finite position or velocity: q = {q.tolist()}, v = {v.tolist()}'
        if max_velocity > 0.0 and float(np.abs(v).max()) > max_velocity:
            return _EMPTY, _EMPTY, 'out_of_range', (f'|velocity| {float(np.abs(v).max()):.6g} rad/s > '
                                                    f'input_limits.joint_velocity = {max_velocity:g}')
        return q, v, None, ''

    def _classify_names(self, names: tuple[str, ...]) -> tuple[list[int] | None, str | None, str]:
        """Index of the configured joints in ``names``, or a reason and text (see :meth:`check`)."""
        configured = set(self.joint_names)
        unknown = [x for x in names if x not in configured]
        if unknown:
            return None, 'unknown_joint', f'unknown joint name(s) {unknown} (configured: {list(self.joint_names)})'
        if len(set(names)) != len(names):
            return None, 'unknown_joint', f'repeated joint name(s) in {list(names)}'
        missing = [x for x in self.joint_names if x not in names]
        if missing:
            return None, 'missing_joint', f'joint state lacks joint(s) {missing} (has {list(names)})'
        pos = {x: i for i, x in enumerate(names)}
        return [pos[x] for x in self.joint_names], None, ''


#: Reasons for rejecting a joint state (controller), in the order they are checked.
JOINT_STATE_REJECTS = ('foreign_publisher', 'malformed', 'unknown_joint', 'missing_joint', 'wrong_size',
                       'non_finite', 'out_of_range', 'stamp_backwards', 'stamp_future')
#: Reasons for rejecting an image-points message (controller).
IMAGE_REJECTS = ('foreign_publisher', 'malformed', 'wrong_size', 'non_finite', 'out_of_range', 'stamp_backwards',
                 'stamp_future')


def _float_array(values: Any) -> Array:
    """float64 view (array('d') from a deserialized message) or copy (a Python list) of a message array."""
    if not len(values):
        return _EMPTY
    try:
        return np.frombuffer(values, dtype=np.float64)
    except TypeError:
        return np.asarray(values, dtype=np.float64)


def check_image_points(x: Array, m: int, limit: float = 0.0) -> tuple[str | None, str]:
    """Why an image measurement ``x`` (2m,) V cannot be used, as (reason, text); (None, '') if it can.

    A point with both coordinates NaN is the camera's explicit "not visible" and is valid. Rejected: a number
    of points other than m; a point with one NaN coordinate or an inf; a finite coordinate with ``|x| >
    limit`` (V; 0: no bound): a PSD's output range is a few volts, and the region potentials of order
    N_h overflow float arithmetic for absurd values.
    """
    if x.shape != (2 * m,):
        return 'wrong_size', f'need {m} image point(s), got {x.shape[0] / 2:g}'
    finite = np.isfinite(x)
    if not finite.all():
        nan = np.isnan(x).reshape(m, 2)
        if not (finite.reshape(m, 2).all(axis=1) | nan.all(axis=1)).all():
            return 'non_finite', f'image point with inf or a single NaN coordinate: {x.tolist()}'
    if limit > 0.0:
        big = float(np.max(np.abs(x[finite]), initial=0.0))
        if big > limit:
            return 'out_of_range', f'|x| = {big:.6g} V > input_limits.image = {limit:g}'
    return None, ''


_EMPTY = np.zeros(0)


def command_msg(tau: Array) -> Float64MultiArray:
    """Effort command, one value per joint (N m): the JointGroupEffortController convention."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='joints', size=tau.shape[0], stride=tau.shape[0])]
    msg.data = tau.tolist()
    return msg


def command_values(msg: Float64MultiArray) -> Array:
    """The efforts of a command (N m), float64 (a copy)."""
    return np.array(msg.data, dtype=np.float64)


def point_msg(stamp: int, r: Array, frame: str = FRAME_BASE) -> PointStamped:
    """``geometry_msgs/PointStamped`` of a planar position r (m); z = r[2] if given, else 0."""
    msg = PointStamped()
    msg.header.stamp = time_msg(stamp)
    msg.header.frame_id = frame
    msg.point.x = float(r[0])
    msg.point.y = float(r[1])
    msg.point.z = float(r[2]) if r.shape[0] > 2 else 0.0
    return msg


def point_values(msg: PointStamped) -> Array:
    """(x, y) of a PointStamped (m)."""
    return np.array([msg.point.x, msg.point.y], dtype=np.float64)


_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def image_points_msg(stamp: int, values: Array, frame: str = FRAME_IMAGE) -> PoseArray:
    """PoseArray of m image points: poses[i].position = (x_h, x_v, 0) V; NaN for a point not visible."""
    msg = PoseArray()
    msg.header.stamp = time_msg(stamp)
    msg.header.frame_id = frame
    vals = values.tolist()
    msg.poses = [Pose(position=Point(x=vals[i], y=vals[i + 1], z=0.0), orientation=_IDENTITY)
                 for i in range(0, len(vals), 2)]
    return msg


def image_values(msg: PoseArray) -> Array:
    """(2m,) V from a PoseArray of image points (x_h, x_v per point; NaN = not visible)."""
    out: list[float] = []
    for p in msg.poses:
        out.append(p.position.x)
        out.append(p.position.y)
    return np.array(out, dtype=np.float64)


def named_vector_msg(stamp: int, names: Sequence[str], values: Sequence[float]) -> JointState:
    """A JointState used as a named vector: ``name[i]`` = field, ``position[i]`` = value.

    ``effort`` is filled with zeros (an empty trailing array trips some CDR readers, DESIGN.md section 5).
    """
    msg = JointState()
    msg.header.stamp = time_msg(stamp)
    msg.name = list(names)
    msg.position = list(values)
    msg.effort = [0.0] * len(names)
    return msg


# ---------------------------------------------------------------------------------------------------------
# Reused messages: the loop fills one message object per topic instead of building a new one every step
# (publish serializes synchronously, so the object may be refilled right after ``publish``).


class JointStateWriter:
    """One reused ``sensor_msgs/JointState`` with fixed names (rad, rad/s, N m)."""

    def __init__(self, names: Sequence[str]) -> None:
        self.msg = JointState()
        self.msg.name = list(names)

    def fill(self, stamp: int, q: Array, v: Array, effort: Array) -> JointState:
        """The message with a new stamp (ns) and values."""
        m = self.msg
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
        m.position = array('d', q.tolist())
        m.velocity = array('d', v.tolist())
        m.effort = array('d', effort.tolist())
        return m


class NamedVectorWriter:
    """One reused named vector (see :func:`named_vector_msg`)."""

    def __init__(self, names: Sequence[str]) -> None:
        self.msg = named_vector_msg(0, names, [0.0] * len(names))

    def fill(self, stamp: int, values: Sequence[float]) -> JointState:
        """The message with a new stamp (ns) and values."""
        m = self.msg
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
        m.position = array('d', values)
        return m


class PointWriter:
    """One reused ``geometry_msgs/PointStamped`` (m)."""

    def __init__(self, frame: str = FRAME_BASE) -> None:
        self.msg = point_msg(0, np.zeros(3), frame)

    def fill(self, stamp: int, r: Array) -> PointStamped:
        """The message with a new stamp (ns) and position (x, y[, z])."""
        m = self.msg
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
        vals = r.tolist()
        p = m.point
        p.x, p.y = vals[0], vals[1]
        p.z = vals[2] if len(vals) > 2 else 0.0
        return m


class ImagePointsWriter:
    """One reused ``geometry_msgs/PoseArray`` of m image points (see :func:`image_points_msg`)."""

    def __init__(self, m: int, frame: str = FRAME_IMAGE) -> None:
        self.frame = frame
        self.msg = image_points_msg(0, np.zeros(2 * m), frame)
        self._points = [p.position for p in self.msg.poses]

    def fill(self, stamp: int, values: Array, *, no_frame: bool = False) -> PoseArray:
        """The message with a new stamp (ns) and (x_h, x_v) per point (V, NaN = not visible).

        ``no_frame``: the camera has no frame yet: an empty frame_id (no capture time; values NaN).
        """
        m = self.msg
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
        m.header.frame_id = '' if no_frame else self.frame
        vals = values.tolist()
        for i, p in enumerate(self._points):
            p.x, p.y = vals[2 * i], vals[2 * i + 1]
        return m


class CommandWriter:
    """One reused effort command (see :func:`command_msg`)."""

    def __init__(self, n: int) -> None:
        self.msg = command_msg(np.zeros(n))

    def fill(self, tau: Array) -> Float64MultiArray:
        """The message with new efforts (N m)."""
        self.msg.data = array('d', tau.tolist())
        return self.msg


