# mypy: allow-untyped-calls
"""The inputs of a bag's control steps, as the controller node handed them to its core (for ``rerun``).

:func:`load_inputs` reads a bag's joint states, image points (with their capture stamps) and commands, applies
the node's own input checks, and pairs them into :class:`RecordedStep` s in the node's order.

Pairing (which image message went with which joint state)
    ``lockstep``: the controller's FIFO rule: the k-th accepted joint state with the k-th image message;
    time ``t = k dt`` with k from the joint state's stamp, capture time likewise (as the node computes them).
    ``realtime``: one step per recorded ``controller_state``: its stamp names the joint state answered and
    its ``x[..]`` the measurement used, i.e. the latest image message the controller had taken. The node
    takes image messages in order, so that message (for its capture stamp) is the first one after the
    previous step's whose values equal ``x`` bit for bit; among repeated values, the first whose age agrees
    with the staleness the node reported (``x_used``). ``t`` and capture times count from the node's first
    joint state, found from the first step's ``t``. When the bag has no controller_state for every command
    (``state_publish_every`` > 1, or not recorded), the pairing is approximate: every joint state, with the
    latest image received before it, and ``pairing_exact`` is false. The controller states are decoded with
    the node's codec (:mod:`~dual_space_controller.core.state_vector`).
    Inputs the node rejects are rejected here by the node's own checks
    (:meth:`~dual_space_controller.ros.messages.JointOrder.check`,
    :func:`~dual_space_controller.ros.messages.check_image_points`, stamps that go backwards), with its
    ``input_limits.*`` (:class:`InputLimits`): a rejected joint state is skipped, a rejected image is "not
    visible" for its lockstep step and ignored in realtime. The realtime checks against the system clock
    (``max_stamp_lead``, ``joint_state_timeout``) cannot be repeated offline; the realtime pairing takes the
    steps that did run from controller_state instead.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseArray
from numpy.typing import NDArray
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from dual_space_controller.bag.reader import BagReader
from dual_space_controller.core.config import build_config
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.core.params import ParamTable
from dual_space_controller.ros import messages as ros_messages
from dual_space_controller.ros import topics as ros_topics
from dual_space_controller.ros.tables import CONTROLLER_NODE_PARAMS, MODES
from dual_space_controller.tools.bag_tools import BagRunError, infer_mode, publishers_per_topic, recording_from_bag
from dual_space_controller.tools.progress import Progress
from dual_space_controller.tools.recording import DECODE_UNITS, Recording

Array = NDArray[np.float64]

#: The controller node's own (ROS-only) parameters: the input limits are among them.
_NODE_ONLY = ParamTable('controller', CONTROLLER_NODE_PARAMS)

#: The topics a re-run needs.
NEEDED_TOPICS = (ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_IMAGE_POINTS, ros_topics.TOPIC_COMMANDS)


@dataclass(frozen=True)
class RecordedStep:
    """The inputs of one recorded control step, as the controller node handed them to the core."""

    stamp_ns: int                #: stamp of the joint state (ns)
    t: float                     #: control time of the step (s)
    q: Array                     #: joint positions (rad), in joint_names order
    q_dot: Array                 #: joint velocities (rad/s)
    x: Array                     #: image points (V), NaN = not visible
    x_stamp: float | None        #: capture time of x in the controller's time base (s); None: no frame yet


@dataclass
class RecordedInputs:
    """A bag's control steps and the commands recorded for them."""

    mode: str
    steps: list[RecordedStep]
    commands: Array              #: (K, n) recorded torques (N m), in publication order
    command_stamps: list[int] | None   #: stamp of the joint state each command answered (None: unknown)
    pairing: str                 #: how image messages were paired with joint states
    pairing_exact: bool
    rejected: dict[str, int] = field(default_factory=dict)   #: inputs rejected by the node's checks, by reason
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class InputLimits:
    """The controller node's input checks (``input_limits.*`` of its parameter table; 0: no bound)."""

    joint_velocity: float        #: rad/s
    image: float                 #: V

    @classmethod
    def from_params(cls, section: Mapping[str, Any]) -> InputLimits:
        """The limits of a controller parameter section (the node's defaults for those it lacks), validated."""
        node = _NODE_ONLY.validate({k: v for k, v in section.items() if k.startswith('input_limits.')})
        return cls(float(node['input_limits.joint_velocity']), float(node['input_limits.image']))


# ---------------------------------------------------------------------------------------------------------
# Inputs from the bag


def _same(a: Array, b: Array) -> bool:
    """Bitwise-equal arrays, NaN equal to NaN (the values the node stored are the message's float64)."""
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


def load_inputs(reader: BagReader, params: Mapping[str, Any], mode: str | None = None,
                recorded_mode: str | None = None, limits: InputLimits | None = None,
                progress: Progress | None = None) -> RecordedInputs:
    """The control steps of a bag and the recorded commands (see the module docstring for the pairing).

    ``params``: the controller's parameters (joint names, m, control period); ``limits``: the node's input
    checks (default: its defaults). ``mode`` overrides ``recorded_mode`` (from the meta), which overrides the
    mode inferred from the messages. ``progress`` counts ``1 + DECODE_UNITS`` per message (read, decoded)
    and one per message of the publishers' scan. Raises BagRunError if a needed topic is missing or empty.
    """
    units = 1 + DECODE_UNITS

    def tick() -> None:
        if progress is not None:
            progress.advance(units)

    counts = {t: i.message_count for t, i in reader.topics().items()}
    missing = [t for t in NEEDED_TOPICS if not counts.get(t)]
    if missing:
        raise BagRunError(f'{reader.path}: no messages on {", ".join(missing)}; a re-run needs '
                          f'{", ".join(NEEDED_TOPICS)} (the bag has '
                          + (', '.join(f'{t} ({c})' for t, c in counts.items()) or 'no topics') + ')')
    if limits is None:
        limits = InputLimits.from_params({})
    cfg = build_config(params)
    dt, dt_ns, m2 = cfg.control_period, ros_messages.period_ns(cfg.control_period), 2 * cfg.m
    nan_x = np.full(m2, math.nan)
    order = ros_messages.JointOrder(params['joint_names'])
    notes: list[str] = []
    rejected: dict[str, int] = {}

    joints: list[tuple[int, int, Array, Array]] = []       # (log time, stamp, q, q_dot), accepted ones
    last_js: int | None = None
    for msg in reader.messages({ros_topics.TOPIC_JOINT_STATES}):
        js = deserialize_message(msg.data, JointState)
        tick()
        q, v, reason, _ = order.check(js, limits.joint_velocity)
        stamp = ros_messages.stamp_ns(js.header.stamp)
        if reason is None and last_js is not None and stamp <= last_js:
            reason = 'stamp_backwards'
        if reason is not None:
            rejected[f'joint_state.{reason}'] = rejected.get(f'joint_state.{reason}', 0) + 1
            continue
        last_js = stamp
        joints.append((msg.log_time_ns, stamp, q.copy(), v.copy()))
    if not joints:
        raise BagRunError(f'{reader.path}: no joint state the controller accepts (joints '
                          f'{list(params["joint_names"])}; rejected: {rejected})')
    images: list[tuple[int, Array, int | None, bool]] = []   # (log time, x, capture stamp or None, accepted)
    last_img: int | None = None
    for msg in reader.messages({ros_topics.TOPIC_IMAGE_POINTS}):
        pa = deserialize_message(msg.data, PoseArray)
        tick()
        x = ros_messages.image_values(pa)
        reason, _ = ros_messages.check_image_points(x, cfg.m, limits.image)
        has_frame = bool(pa.header.frame_id)
        stamp = ros_messages.stamp_ns(pa.header.stamp)
        if reason is None and has_frame and last_img is not None and stamp < last_img:
            reason = 'stamp_backwards'
        if reason is not None:
            rejected[f'image.{reason}'] = rejected.get(f'image.{reason}', 0) + 1
            images.append((msg.log_time_ns, nan_x, None, False))   # lockstep: the step's slot, not visible
            continue
        if has_frame:
            last_img = stamp
        images.append((msg.log_time_ns, x, stamp if has_frame else None, True))
    cmd_log: list[int] = []
    cmds: list[Array] = []
    for msg in reader.messages({ros_topics.TOPIC_COMMANDS}):
        cmd_log.append(msg.log_time_ns)
        tick()
        cmds.append(np.array(deserialize_message(msg.data, Float64MultiArray).data, dtype=np.float64))
    if any(c.shape != (cfg.n,) for c in cmds):
        raise BagRunError(f'{reader.path}: commands must have {cfg.n} efforts (joints {list(params["joint_names"])})')
    commands = np.array(cmds, dtype=np.float64).reshape(len(cmds), cfg.n)
    rec = recording_from_bag(reader, params['joint_names'], topics=(ros_topics.TOPIC_CONTROLLER_STATE,),
                             progress=progress)
    crowded = {t: k for t, k in
               publishers_per_topic(reader, (*NEEDED_TOPICS, ros_topics.TOPIC_CONTROLLER_STATE), progress).items()
               if k > 1}
    if crowded:
        notes.append(f'several publishers per topic {crowded}: another graph on the same ROS_DOMAIN_ID was '
                     'recorded too; the recording mixes them and cannot be reproduced')
    run_mode = mode or recorded_mode or infer_mode(rec, counts)
    if run_mode not in MODES:
        raise ConfigError('mode', run_mode, f'must be one of {", ".join(MODES)}')
    # a controller_state accompanies every command the node published (withheld steps have neither)
    command_stamps = [st for st, _ in rec.states] if rec.states and len(rec.states) == len(cmds) else None
    if command_stamps is None:
        notes.append(f'{len(rec.states)} controller_state messages for {len(cmds)} commands: commands matched to '
                     'steps by order')
    if rejected:
        notes.append(f'inputs rejected by the node\'s checks: {rejected}')

    steps: list[RecordedStep] = []
    if run_mode == 'lockstep':
        for (_, stamp, q, v), (_, x, x_ns, _) in zip(joints, images, strict=False):
            steps.append(RecordedStep(stamp, round(stamp / dt_ns) * dt, q, v, x,
                                      None if x_ns is None else round(x_ns / dt_ns) * dt))
        if len(joints) != len(images):
            notes.append(f'{len(joints)} accepted joint states and {len(images)} image messages: the last '
                         f'{abs(len(joints) - len(images))} found no partner (the node would wait for it)')
        pairing, exact = 'lockstep: the k-th joint state with the k-th image message', True
        layout = rec.layout
        if rec.states and layout is not None and 'x' in layout:    # check the pairing against what the node reported
            at = layout.slice('x')
            by_stamp = {s.stamp_ns: s for s in steps}
            for stamp, vec in rec.states:
                s = by_stamp.get(stamp)
                if s is None or not _same(np.asarray(vec[at]), s.x):
                    notes.append(f'the controller_state of stamp {stamp} ns does not match the paired inputs: '
                                 'messages were lost or reordered')
                    exact = False
                    break
    else:
        accepted = [(log, x, x_ns) for log, x, x_ns, ok in images if ok]
        steps, pairing, exact = _realtime_steps(rec, joints, accepted, cmd_log, m2, nan_x, cfg, notes)
    exact = exact and not crowded
    return RecordedInputs(run_mode, steps, commands, command_stamps, pairing, exact, rejected, notes)


def _time_origin(stamp: int, t: float, joints: list[tuple[int, int, Array, Array]]) -> int:
    """The realtime node's t0: the joint state it took first, found from its first step (stamp, t).

    The node sets t0 at the first joint state it dequeues, which may have got no command (too old); the
    first controller_state's ``t = (stamp - t0) * 1e-9`` names it among the recorded joint states.
    """
    for _, s, _, _ in joints:
        if s <= stamp and (stamp - s) * 1e-9 == t:
            return s
    return stamp - round(t * 1e9)


def _realtime_steps(rec: Recording, joints: list[tuple[int, int, Array, Array]],
                    images: list[tuple[int, Array, int | None]], cmd_log: list[int], m2: int, nan_x: Array,
                    cfg: Any, notes: list[str]) -> tuple[list[RecordedStep], str, bool]:
    """Realtime pairing (module docstring): from controller_state when it was recorded for every command.

    The node takes its image messages in order (a reliable FIFO, which may lag the camera by seconds when
    the node is starved), so the index of the image it used never decreases from step to step. Step k's
    image is the first one at or after step k-1's whose values equal ``x[..]`` of controller_state k, bit
    for bit (the earliest feasible choice keeps every later step feasible). The camera may publish several
    frames with the same values (the marker did not move between two captures) but different capture
    stamps; of such a run the first one is taken whose age is consistent with what the node reported
    (``x_used[..]`` NaN where the image was too old for ``image_timeout``): then the core's inputs are
    fixed up to stamps that give the same result -- except with latency compensation, where the stamp moves
    x_used (then ``pairing_exact`` is false).
    """
    layout = rec.layout
    if not (rec.states and len(rec.states) == len(cmd_log) and layout is not None and 'x' in layout):
        return _approximate_steps(rec, joints, images, cmd_log, nan_x, notes)
    x_at = layout.slice('x')
    used_at = layout.slice('x_used') if 'x_used' in layout else None
    by_stamp: dict[int, tuple[Array, Array]] = {}
    for _, stamp, q, v in joints:
        by_stamp.setdefault(stamp, (q, v))
    where: dict[bytes, list[int]] = {}       # values -> indices of the images that have them, ascending
    for i, (_, x, _) in enumerate(images):
        where.setdefault(x.tobytes(), []).append(i)
    timeout = float(cfg.image_timeout)
    t0 = rec.states[0][0] if 't' not in layout else _time_origin(rec.states[0][0],
                                                                  layout.get(rec.states[0][1], 't'), joints)
    steps: list[RecordedStep] = []
    exact = True
    problems: dict[str, list[int]] = {}      # what went wrong -> the steps where it did
    lo = 0                                   # the earliest image the current step may have used
    for k, (stamp, vec) in enumerate(rec.states):
        if stamp not in by_stamp:
            notes.append(f'step {k}: no recorded joint state has the stamp {stamp} ns of its controller_state')
            return steps, 'realtime: joint state and image message named by each controller_state', False
        t = (stamp - t0) * 1e-9
        x_given = np.asarray(vec[x_at], dtype=np.float64)
        visible = bool(np.isfinite(x_given).any())
        reported_stale = visible and used_at is not None and bool(np.isnan(np.asarray(vec[used_at])).all())

        def consistent(i: int, t: float = t, reported_stale: bool = reported_stale, visible: bool = visible) -> bool:
            if not visible or used_at is None:     # not visible anyway: stale or not, the core sees NaN
                return True
            ns = images[i][2]
            stale = ns is not None and timeout > 0.0 and t - (ns - t0) * 1e-9 > timeout + 1e-12
            return stale == reported_stale

        idx = where.get(x_given.tobytes(), [])
        pos = bisect.bisect_left(idx, lo)
        chosen: int | None = None
        run: list[int] = []                   # the consistent images of the first run that has one
        first_any: int | None = idx[pos] if pos < len(idx) else None
        while pos < len(idx) and chosen is None:
            run = [idx[pos]]                  # a run of consecutive images with these values
            while pos + 1 < len(idx) and idx[pos + 1] == idx[pos] + 1:
                pos += 1
                run.append(idx[pos])
            pos += 1
            run = [i for i in run if consistent(i)]
            chosen = run[0] if run else None
        if chosen is None and first_any is not None:
            problems.setdefault('no image with the values used has the age the controller reported', []).append(k)
            exact = False
            chosen = first_any
        if chosen is None:
            if visible:
                problems.setdefault('no image message has the values the controller used', []).append(k)
                exact = False
            x, x_ns = nan_x, None                  # before the first image: the node's NaN, no stamp
        else:
            if cfg.latency_compensation and len({images[i][2] for i in run}) > 1 and exact:
                notes.append(f'step {k} (and maybe later): repeated image values with latency compensation: the '
                             'capture stamp is ambiguous')
                exact = False
            x, x_ns = images[chosen][1], images[chosen][2]
            lo = chosen
        q, v = by_stamp[stamp]
        steps.append(RecordedStep(stamp, t, q, v, x, None if x_ns is None else (x_ns - t0) * 1e-9))
    for what, ks in problems.items():
        notes.append(f'{len(ks)} steps: {what} (steps {", ".join(map(str, ks[:5]))}{", ..." if len(ks) > 5 else ""})')
    return steps, 'realtime: joint state and image message named by each controller_state', exact


def _approximate_steps(rec: Recording, joints: list[tuple[int, int, Array, Array]],
                       images: list[tuple[int, Array, int | None]], cmd_log: list[int], nan_x: Array,
                       notes: list[str]) -> tuple[list[RecordedStep], str, bool]:
    """Realtime without a controller_state per command: every joint state with the latest image before it."""
    notes.append(f'{len(rec.states)} controller_state messages for {len(cmd_log)} commands: realtime pairing '
                 'approximated by receive order (every joint state with the latest image received before it)')
    t0 = joints[0][1]
    steps = []
    j = 0
    latest: tuple[Array, int | None] = (nan_x, None)
    for log, stamp, q, v in joints:
        while j < len(images) and images[j][0] <= log:
            latest = (images[j][1], images[j][2])
            j += 1
        x, x_ns = latest
        steps.append(RecordedStep(stamp, (stamp - t0) * 1e-9, q, v, x, None if x_ns is None else (x_ns - t0) * 1e-9))
    return steps, 'realtime (approximate): each joint state with the latest image received before it', False
