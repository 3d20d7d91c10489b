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

import math
from collections.abc import Sequence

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


def all_finite(*arrays: Array) -> bool:
    """Every value of every array is finite.

    On Python floats: for a handful of values several times cheaper than numpy's ``isfinite(...).all()``, and the
    loops call it on every message.
    """
    isfinite = math.isfinite
    return all(all(map(isfinite, a.tolist())) for a in arrays)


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
        pos, vel = msg.position, msg.velocity
        if len(pos) != n or len(vel) != n:
            return _EMPTY, _EMPTY, 'wrong_size', (f'{n} names, {len(pos)} positions, {len(vel)} '
                                                  'velocities: need one position and velocity per name')
        # Python floats: for a handful of joints ~10x cheaper than numpy's isfinite/abs/max per message
        qs = [float(pos[i]) for i in idx]
        vs = [float(vel[i]) for i in idx]
        isfinite = math.isfinite
        if not (all(map(isfinite, qs)) and all(map(isfinite, vs))):
            return _EMPTY, _EMPTY, 'non_finite', f'non-finite position or velocity: q = {qs}, v = {vs}'
        if max_velocity > 0.0 and max(map(abs, vs)) > max_velocity:
            return _EMPTY, _EMPTY, 'out_of_range', (f'|velocity| {max(map(abs, vs)):.6g} rad/s > '
                                                    f'input_limits.joint_velocity = {max_velocity:g}')
        return np.array(qs), np.array(vs), None, ''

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




def check_image_points(x: Array, m: int, limit: float = 0.0) -> tuple[str | None, str]:
    """Why an image measurement ``x`` (2m,) V cannot be used, as (reason, text); (None, '') if it can.

    A point with both coordinates NaN is the camera's explicit "not visible" and is valid. Rejected: a number
    of points other than m; a point with one NaN coordinate or an inf; a finite coordinate with ``|x| >
    limit`` (V; 0: no bound): a PSD's output range is a few volts, and the region potentials of order
    N_h overflow float arithmetic for absurd values.
    """
    if x.shape != (2 * m,):
        return 'wrong_size', f'need {m} image point(s), got {x.shape[0] / 2:g}'
    vals = x.tolist()      # Python floats: cheaper than numpy for a few points
    big = 0.0
    for i in range(0, len(vals), 2):
        h, v = vals[i], vals[i + 1]
        if not (math.isfinite(h) and math.isfinite(v)):
            if not (math.isnan(h) and math.isnan(v)):
                return 'non_finite', f'image point with inf or a single NaN coordinate: {vals}'
            continue
        big = max(big, abs(h), abs(v))
    if limit > 0.0 and big > limit:
        return 'out_of_range', f'|x| = {big:.6g} V > input_limits.image = {limit:g}'
    return None, ''


_EMPTY = np.zeros(0)


def command_msg(tau: Array) -> Float64MultiArray:
    """Effort command, one value per joint (N m): the JointGroupEffortController convention."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='joints', size=tau.shape[0], stride=tau.shape[0])]
    msg.data = tau.tolist()
    return msg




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

