# mypy: allow-untyped-calls
"""``rerun``: the controller core on a bag's recorded inputs, compared with the recorded commands.

    rerun BAG [--params-file FILE ...] [--mode lockstep|realtime] [--out DIR]

No middleware: the bag's joint states and image points (with their capture stamps) are fed to
:meth:`~dual_space_controller.core.controller.DualSpaceController.step` one control step at a time, in the recorded
order, and each step's torque is compared with the command the controller published for that step on
``/effort_controller/commands``. This is an open-loop replay: the re-run controller sees the recorded
states, not the states its own commands would have produced.

Parameters
    The controller's validated flat parameters recorded in the bag (``metadata.yaml`` custom_data
    ``dual_space_controller.core.config``, see :func:`~dual_space_controller.tools.bag_tools.write_run_meta`);
    each ``--params-file`` (a ROS 2 parameter file; its ``controller`` section strictly, ``/**`` where the
    controller has the parameter) is applied over them, later files winning, and the result is validated
    as at the node's start-up (a bad value: exit 1 naming the parameter). A bag without recorded parameters
    needs ``--params-file`` (applied over the defaults, e.g. ``config/controller.yaml`` plus the scenario file).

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
    latest image received before it, and ``pairing_exact`` is false.
    Inputs the node rejects are rejected here by the node's own checks
    (:meth:`~dual_space_controller.ros.messages.JointOrder.check`,
    :func:`~dual_space_controller.ros.messages.check_image_points`, stamps that go backwards), with its
    ``input_limits.*`` (the node's defaults, or a ``--params-file`` value): a rejected joint state is skipped,
    a rejected image is "not visible" for its lockstep step and ignored in realtime. The realtime checks
    against the system clock (``max_stamp_lead``, ``joint_state_timeout``) cannot be repeated offline; the
    realtime pairing takes the steps that did run from controller_state instead. A step whose core call
    raises or gives a non-finite torque or estimate gets no command and does not advance the state, as in
    the node. Commands are matched to steps by the stamp of their controller_state (by order if it was not
    recorded for every command).

    A recorded lockstep run is reproduced exactly (largest difference 0.0: the core is deterministic and the
    messages carry float64 end to end). Run-time parameter changes (``ros2 param set``) during the recording
    are not replayed.

Output (DIR, default ``BAG/rerun``, or ``<stem>_rerun`` beside a lone .mcap file)
    ``rerun.json``: steps, pairing, the largest absolute difference between re-run and recorded torque
    (overall, per joint, where), steps commanded on one side only, rejected inputs, the parameters that
    differ from the recorded ones. With ``--params-file``,
    or when the difference is not zero, also ``commands.csv`` (t, stamp, recorded and re-run torque per
    joint) and ``torque_rerun.png`` (recorded vs re-run torque and their difference).
Exit status 0; 1 with the reason on stderr (bag without the needed topics, no parameters, bad parameter
file); 2 on bad usage.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.bag.reader import BagReader
from dual_space_controller.core.config import CONTROLLER_PARAMS, build_config
from dual_space_controller.core.controller import DualSpaceController
from dual_space_controller.core.errors import ConfigError, DscError
from dual_space_controller.core.params import ROS_BUILTIN_PARAMS, merge_param_files
from dual_space_controller.ros import messages as ros_messages
from dual_space_controller.ros import topics as ros_topics
from dual_space_controller.ros.tables import MODES
from dual_space_controller.tools.bag_tools import (
    PARAMS_KEY,
    BagRunError,
    bag_name,
    infer_mode,
    publishers_per_topic,
    read_run_info,
    recording_from_bag,
)

Array = NDArray[np.float64]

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


# ---------------------------------------------------------------------------------------------------------
# Parameters


def effective_parameters(recorded: Mapping[str, Any] | None,
                         files: Sequence[str | Path]) -> tuple[dict[str, Any], dict[str, Any], InputLimits]:
    """The re-run's parameters: ``recorded`` (or the defaults) with ``files`` applied; the overrides; limits.

    Validated as the node validates its start-up parameters (types, ranges, then :func:`build_config`'s
    cross-parameter rules); raises ConfigError naming the parameter. The input limits are the node's
    (not recorded in the bag): its defaults, or the files' values.
    """
    if recorded is None and not files:
        raise ConfigError(PARAMS_KEY, None, 'is not in the bag: give the controller parameters with '
                          '--params-file (e.g. config/controller.yaml and the scenario file)')
    from dual_space_controller.core.params import ParamTable
    from dual_space_controller.ros.tables import CONTROLLER_NODE_PARAMS
    from dual_space_controller.tools.scenario import ROS_ONLY_PARAMS

    merged = merge_param_files(files)
    node_only = ROS_ONLY_PARAMS['controller']          # mode, executor, ...: the node's, not the core's
    section = merged.get('controller', {})
    own = {k: v for k, v in section.items() if k not in ROS_BUILTIN_PARAMS | node_only}
    wild = {k: v for k, v in merged.get('/**', {}).items() if k in CONTROLLER_PARAMS}
    overrides = wild | own
    values = CONTROLLER_PARAMS.validate(overrides, base=recorded)
    build_config(values)      # the cross-parameter rules, as at the node's start-up
    node_table = ParamTable('controller', CONTROLLER_NODE_PARAMS)
    node = node_table.validate({k: v for k, v in section.items() if k.startswith('input_limits.')})
    return values, overrides, InputLimits(float(node['input_limits.joint_velocity']),
                                          float(node['input_limits.image']))


def changed_parameters(before: Mapping[str, Any], after: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """``{name: {'recorded': old, 'rerun': new}}`` for every parameter whose value differs."""
    return {k: {'recorded': before.get(k), 'rerun': v} for k, v in after.items() if before.get(k) != v}


# ---------------------------------------------------------------------------------------------------------
# Inputs from the bag


def _same(a: Array, b: Array) -> bool:
    """Bitwise-equal arrays, NaN equal to NaN (the values the node stored are the message's float64)."""
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


def load_inputs(reader: BagReader, params: Mapping[str, Any], mode: str | None = None,
                recorded_mode: str | None = None, limits: InputLimits | None = None) -> RecordedInputs:
    """The control steps of a bag and the recorded commands (see the module docstring for the pairing).

    ``params``: the controller's parameters (joint names, m, control period); ``limits``: the node's input
    checks (default: its defaults). ``mode`` overrides ``recorded_mode`` (from the meta), which overrides the
    mode inferred from the messages. Raises BagRunError if a needed topic is missing or empty.
    """
    from geometry_msgs.msg import PoseArray
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    counts = {t: i.message_count for t, i in reader.topics().items()}
    missing = [t for t in NEEDED_TOPICS if not counts.get(t)]
    if missing:
        raise BagRunError(f'{reader.path}: no messages on {", ".join(missing)}; a re-run needs '
                          f'{", ".join(NEEDED_TOPICS)} (the bag has '
                          + (', '.join(f'{t} ({c})' for t, c in counts.items()) or 'no topics') + ')')
    if limits is None:
        limits = effective_parameters(params, ())[2]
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
        cmds.append(np.array(deserialize_message(msg.data, Float64MultiArray).data, dtype=np.float64))
    if any(c.shape != (cfg.n,) for c in cmds):
        raise BagRunError(f'{reader.path}: commands must have {cfg.n} efforts (joints {list(params["joint_names"])})')
    commands = np.array(cmds, dtype=np.float64).reshape(len(cmds), cfg.n)
    rec = recording_from_bag(reader, params['joint_names'], topics=(ros_topics.TOPIC_CONTROLLER_STATE,))
    crowded = {t: k for t, k in
               publishers_per_topic(reader, (*NEEDED_TOPICS, ros_topics.TOPIC_CONTROLLER_STATE)).items()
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
        names = rec.state_names or []
        if rec.states and 'x[0]' in names:    # check the pairing against what the node reported
            i0 = names.index('x[0]')
            by_stamp = {s.stamp_ns: s for s in steps}
            for stamp, vec in rec.states:
                s = by_stamp.get(stamp)
                if s is None or not _same(np.asarray(vec[i0:i0 + m2]), s.x):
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


def _realtime_steps(rec: Any, joints: list[tuple[int, int, Array, Array]],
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
    import bisect

    names = rec.state_names or []
    if not (rec.states and len(rec.states) == len(cmd_log) and 'x[0]' in names):
        return _approximate_steps(rec, joints, images, cmd_log, nan_x, notes)
    i0 = names.index('x[0]')
    u0 = names.index('x_used[0]') if 'x_used[0]' in names else None
    by_stamp: dict[int, tuple[Array, Array]] = {}
    for _, stamp, q, v in joints:
        by_stamp.setdefault(stamp, (q, v))
    where: dict[bytes, list[int]] = {}       # values -> indices of the images that have them, ascending
    for i, (_, x, _) in enumerate(images):
        where.setdefault(x.tobytes(), []).append(i)
    timeout = float(cfg.image_timeout)
    t_index = names.index('t') if 't' in names else None
    t0 = rec.states[0][0] if t_index is None else _time_origin(rec.states[0][0], float(rec.states[0][1][t_index]),
                                                                  joints)
    steps: list[RecordedStep] = []
    exact = True
    problems: dict[str, list[int]] = {}      # what went wrong -> the steps where it did
    lo = 0                                   # the earliest image the current step may have used
    for k, (stamp, vec) in enumerate(rec.states):
        if stamp not in by_stamp:
            notes.append(f'step {k}: no recorded joint state has the stamp {stamp} ns of its controller_state')
            return steps, 'realtime: joint state and image message named by each controller_state', False
        t = (stamp - t0) * 1e-9
        x_given = np.asarray(vec[i0:i0 + m2], dtype=np.float64)
        visible = bool(np.isfinite(x_given).any())
        reported_stale = visible and u0 is not None and bool(np.isnan(np.asarray(vec[u0:u0 + m2])).all())

        def consistent(i: int, t: float = t, reported_stale: bool = reported_stale, visible: bool = visible) -> bool:
            if not visible or u0 is None:     # not visible anyway: stale or not, the core sees NaN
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


def _approximate_steps(rec: Any, joints: list[tuple[int, int, Array, Array]],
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


# ---------------------------------------------------------------------------------------------------------
# The re-run


#: Exceptions the node catches around the core's step (its command is then withheld).
STEP_ERRORS = (DscError, ArithmeticError, ValueError, RuntimeError, np.linalg.LinAlgError)


def run_core(steps: Sequence[RecordedStep], params: Mapping[str, Any]) -> tuple[Array, list[str | None]]:
    """The core's torque (N m) for each step from θ_hat0 and a fresh trajectory clock, as the node steps it.

    Returns (K, n) torques and, per step, None or why its command is withheld (``step_error``: the step
    raised; ``non_finite_output``: a non-finite torque or θ_hat); a withheld step's row is NaN and the
    state does not advance.
    """
    ctrl = DualSpaceController(build_config(params))
    state = ctrl.initial_state()
    out = np.full((len(steps), ctrl.cfg.n), np.nan)
    withheld: list[str | None] = []
    for k, s in enumerate(steps):
        try:
            tau, new_state, _ = ctrl.step(state, s.t, s.q, s.q_dot, s.x, s.x_stamp)
        except STEP_ERRORS:
            withheld.append('step_error')
            continue
        if not (np.isfinite(tau).all() and np.isfinite(new_state.theta_hat).all()):
            withheld.append('non_finite_output')
            continue
        withheld.append(None)
        out[k] = tau
        state = new_state
    return out, withheld


@dataclass
class Comparison:
    """Re-run vs recorded commands, step by step."""

    recorded: Array       #: (K, n) the recorded command of each step (NaN: none recorded for it)
    summary: dict[str, Any]


def compare(inputs: RecordedInputs, rerun: Array, withheld: Sequence[str | None]) -> Comparison:
    """Match the recorded commands to the re-run's steps; the largest absolute difference (N m), and where.

    By stamp when every command has its controller_state, else the k-th recorded command with the re-run's
    k-th commanded step. Steps commanded on one side only are counted (a reproduced run has none).
    """
    steps, cmds = inputs.steps, inputs.commands
    n = rerun.shape[1]
    per_step = np.full((len(steps), n), np.nan)
    commanded = [k for k, w in enumerate(withheld) if w is None]
    only_recorded = 0
    if inputs.command_stamps is not None:
        index = {s.stamp_ns: k for k, s in enumerate(steps)}
        for i, stamp in enumerate(inputs.command_stamps):
            k = index.get(stamp)
            if k is None:
                only_recorded += 1
            else:
                per_step[k] = cmds[i]
    else:
        for i, k in enumerate(commanded[:cmds.shape[0]]):
            per_step[k] = cmds[i]
        only_recorded = max(0, cmds.shape[0] - len(commanded))
    has_rec = ~np.isnan(per_step).all(axis=1)
    has_rerun = np.array([w is None for w in withheld], dtype=bool)
    both = has_rec & has_rerun
    reasons: dict[str, int] = {}
    for w in withheld:
        if w is not None:
            reasons[w] = reasons.get(w, 0) + 1
    summary: dict[str, Any] = {
        'steps': len(steps), 'recorded_commands': int(cmds.shape[0]), 'rerun_commands': len(commanded),
        'compared': int(both.sum()), 'commanded_only_in_rerun': int((has_rerun & ~has_rec).sum()),
        'commanded_only_in_recording': int((has_rec & ~has_rerun).sum()) + only_recorded,
        'withheld_in_rerun': reasons}
    if not both.any():
        summary.update(max_abs_diff=None, max_abs_diff_per_joint=None, at_step=None, at_t=None)
        return Comparison(per_step, summary)
    d = np.abs(rerun[both] - per_step[both])
    k_of = np.flatnonzero(both)
    i = int(k_of[int(np.argmax(d.max(axis=1)))])
    summary.update(max_abs_diff=float(d.max()), max_abs_diff_per_joint=[float(x) for x in d.max(axis=0)],
                   at_step=i, at_t=steps[i].t)
    return Comparison(per_step, summary)


def write_commands_csv(path: Path, steps: Sequence[RecordedStep], recorded: Array, rerun: Array) -> None:
    """One row per step: ``t, stamp_ns, tau_recorded1.., tau_rerun1..`` (NaN: no command on that side)."""
    n = rerun.shape[1]
    data = np.column_stack([np.array([s.t for s in steps]), np.array([float(s.stamp_ns) for s in steps]),
                            recorded, rerun]) if steps else np.zeros((0, 2 + 2 * n))
    header = ['t', 'stamp_ns', *[f'tau_recorded{j + 1}' for j in range(n)], *[f'tau_rerun{j + 1}' for j in range(n)]]
    np.savetxt(path, data, delimiter=',', header=','.join(header), comments='', fmt='%.17g')


def plot_torques(path: Path, steps: Sequence[RecordedStep], recorded: Array, rerun: Array, title: str) -> Path:
    """Recorded (solid) vs re-run (dashed) torque per joint, and their difference."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    t = np.array([s.t for s in steps])
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for j in range(rerun.shape[1]):
        line, = a1.plot(t, recorded[:, j], lw=1.2, label=f'tau{j + 1} recorded')
        a1.plot(t, rerun[:, j], '--', lw=1.0, color=line.get_color(), label=f'tau{j + 1} re-run')
        a2.plot(t, rerun[:, j] - recorded[:, j], lw=1.0, color=line.get_color(), label=f'tau{j + 1}')
    a1.set_ylabel('torque (N m)')
    a1.grid(True, alpha=0.3)
    a1.legend(fontsize=8)
    a1.set_title(title)
    a2.set_ylabel('re-run - recorded (N m)')
    a2.set_xlabel('t (s)')
    a2.grid(True, alpha=0.3)
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def default_out(bag: Path) -> Path:
    """``BAG/rerun`` for a bag directory, ``<stem>_rerun`` beside a lone .mcap file."""
    return bag.with_name(f'{bag.stem}_rerun') if bag.is_file() else bag / 'rerun'


def rerun_bag(bag: str | Path, params_files: Sequence[str | Path] = (), *, mode: str | None = None,
              out: Path | None = None) -> dict[str, Any]:
    """Re-run the controller core on ``bag``; write the outputs into ``out``; return the result (rerun.json).

    Raises DscError (BagFormatError, BagRunError, ConfigError) with the reason.
    """
    path = Path(bag)
    with BagReader(path) as reader:
        info = read_run_info(reader)
        params, overrides, limits = effective_parameters(info.controller_params, params_files)
        recorded_mode = (info.meta or {}).get('mode')
        inputs = load_inputs(reader, params, mode, recorded_mode, limits)
    taus, withheld = run_core(inputs.steps, params)
    cmp = compare(inputs, taus, withheld)
    s = cmp.summary
    result: dict[str, Any] = {
        'bag': str(path), 'mode': inputs.mode, 'pairing': inputs.pairing, 'pairing_exact': inputs.pairing_exact,
        'parameters': ('recorded' if info.controller_params is not None else 'defaults')
        + (' + ' + ', '.join(str(f) for f in params_files) if params_files else ''),
        'parameter_overrides': overrides,
        'changed_parameters': changed_parameters(info.controller_params or CONTROLLER_PARAMS.defaults(), params)
        if params_files else {},
        **s,
        'reproduced': s['max_abs_diff'] == 0.0 and s['commanded_only_in_rerun'] == 0
        and s['commanded_only_in_recording'] == 0,
        'rejected_inputs': inputs.rejected,
        'notes': info.notes + inputs.notes,
    }
    out_dir = out if out is not None else default_out(path)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {'result': str(out_dir / 'rerun.json')}
    if params_files or not result['reproduced']:
        csv_path = out_dir / 'commands.csv'
        write_commands_csv(csv_path, inputs.steps, cmp.recorded, taus)
        files['commands'] = str(csv_path)
        what = 're-tuned' if params_files else 're-run'
        files['plot'] = str(plot_torques(out_dir / 'torque_rerun.png', inputs.steps, cmp.recorded, taus,
                                         f'Recorded vs {what} torque - {bag_name(path)}'))
    result['files'] = files
    (out_dir / 'rerun.json').write_text(json.dumps(_json_ready(result), indent=2) + '\n')
    return result


def _json_ready(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_ready(v) for v in obj]
    return obj


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``rerun``."""
    ap = argparse.ArgumentParser(prog='rerun', description='Feed a bag\'s joint states and image points to the '
                                 'controller core and compare its commands with the recorded ones.')
    ap.add_argument('bag', help='bag directory or .mcap file')
    ap.add_argument('--params-file', action='append', default=[], metavar='FILE',
                    help='ROS 2 parameter file applied over the recorded parameters (repeatable; later wins)')
    ap.add_argument('--mode', choices=MODES, help='pairing rule (default: recorded, else inferred)')
    ap.add_argument('--out', help='output directory (default: BAG/rerun)')
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``rerun`` executable."""
    args = build_parser().parse_args(argv)
    for f in args.params_file:
        if not Path(f).is_file():
            print(f'rerun: error: --params-file {f}: no such file', file=sys.stderr)
            return 1
    try:
        res = rerun_bag(args.bag, args.params_file, mode=args.mode,
                        out=Path(args.out) if args.out else None)
    except (DscError, OSError) as e:
        print(f'rerun: error: {e}', file=sys.stderr)
        return 1
    diff = res['max_abs_diff']
    where = '' if diff in (None, 0.0) else f" (joint torques {res['max_abs_diff_per_joint']}, at step " \
        f"{res['at_step']}, t = {res['at_t']:.6g} s)"
    one_sided = res['commanded_only_in_rerun'] + res['commanded_only_in_recording']
    print(f"rerun: {res['bag']}: {res['steps']} steps, {res['recorded_commands']} recorded commands "
          f"({res['pairing']}); parameters: {res['parameters']}; largest |tau_rerun - tau_recorded| = {diff!r} N m"
          f"{where}" + (f"; {one_sided} steps commanded on one side only" if one_sided else '')
          + f" -> {res['files']['result']}")
    for note in res['notes']:
        print(f'rerun: note: {note}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
