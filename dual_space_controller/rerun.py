# mypy: allow-untyped-calls
"""``rerun``: the controller core on a bag's recorded inputs, compared with the recorded commands.

    rerun BAG [--params-file FILE ...] [--mode lockstep|realtime] [--out DIR]

No middleware: the bag's joint states and image points (with their capture stamps) are fed to
:meth:`~dual_space_controller.core.DualSpaceController.step` one control step at a time, in the recorded
order, and each step's torque is compared with the command the controller published for that step on
``/effort_controller/commands``. This is an open-loop replay: the re-run controller sees the recorded
states, not the states its own commands would have produced.

Parameters
    The controller's validated flat parameters recorded in the bag (``metadata.yaml`` custom_data
    ``dual_space_controller.controller_params``, see :func:`~dual_space_controller.bag_tools.write_run_meta`);
    each ``--params-file`` (a ROS 2 parameter file; its ``controller`` section strictly, ``/**`` where the
    controller has the parameter) is applied over them, later files winning, and the result is validated
    as at the node's start-up (a bad value: exit 1 naming the parameter). A bag without recorded parameters
    needs ``--params-file`` (applied over the defaults, e.g. ``config/controller.yaml`` plus the scenario file).

Pairing (which image message went with which joint state)
    ``lockstep``: the controller's FIFO rule: the k-th accepted joint state with the k-th image message;
    time ``t = k dt`` with k from the joint state's stamp, capture time likewise (as the node computes them).
    ``realtime``: one step per recorded ``controller_state``: its stamp names the joint state answered and
    its ``x[..]`` the measurement used, i.e. the latest image message the controller had; that message (for
    its capture stamp) is the last one received before the step's command whose values equal ``x``
    bit for bit. ``t`` and capture times count from the first answered joint state. When the bag has no
    controller_state for every command (``state_publish_every`` > 1, or not recorded), the pairing is
    approximate: every joint state, with the latest image received before it, and ``pairing_exact`` is false.
    Joint states the node would reject (a configured joint missing) are skipped as the node skips them; an
    image message with the wrong number of points counts as "not visible", as in the node.

    A recorded lockstep run is reproduced exactly (largest difference 0.0: the core is deterministic and the
    messages carry float64 end to end). Run-time parameter changes (``ros2 param set``) during the recording
    are not replayed.

Output (DIR, default ``BAG/rerun``, or ``<stem>_rerun`` beside a lone .mcap file)
    ``rerun.json``: steps, pairing, the largest absolute difference between re-run and recorded torque
    (overall, per joint, where), the parameters that differ from the recorded ones. With ``--params-file``,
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

from dual_space_controller import ros_common as rc
from dual_space_controller.bag.reader import BagReader
from dual_space_controller.bag_tools import (
    PARAMS_KEY,
    BagRunError,
    bag_name,
    infer_mode,
    read_run_info,
    recording_from_bag,
)
from dual_space_controller.controller_params import CONTROLLER_PARAMS, build_config
from dual_space_controller.core import DualSpaceController
from dual_space_controller.errors import ConfigError, DscError
from dual_space_controller.params import ROS_BUILTIN_PARAMS, merge_param_files

Array = NDArray[np.float64]

#: The topics a re-run needs.
NEEDED_TOPICS = (rc.TOPIC_JOINT_STATES, rc.TOPIC_IMAGE_POINTS, rc.TOPIC_COMMANDS)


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
    pairing: str                 #: how image messages were paired with joint states
    pairing_exact: bool
    notes: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------------------
# Parameters


def effective_parameters(recorded: Mapping[str, Any] | None,
                         files: Sequence[str | Path]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The re-run's parameters: ``recorded`` (or the defaults) with ``files`` applied; also the overrides.

    Validated as the node validates its start-up parameters (types, ranges, then :func:`build_config`'s
    cross-parameter rules); raises ConfigError naming the parameter.
    """
    if recorded is None and not files:
        raise ConfigError(PARAMS_KEY, None, 'is not in the bag: give the controller parameters with '
                          '--params-file (e.g. config/controller.yaml and the scenario file)')
    from dual_space_controller.scenario import ROS_ONLY_PARAMS

    merged = merge_param_files(files)
    node_only = ROS_ONLY_PARAMS['controller']          # mode, executor, ...: the node's, not the core's
    own = {k: v for k, v in merged.get('controller', {}).items() if k not in ROS_BUILTIN_PARAMS | node_only}
    wild = {k: v for k, v in merged.get('/**', {}).items() if k in CONTROLLER_PARAMS}
    overrides = wild | own
    values = CONTROLLER_PARAMS.validate(overrides, base=recorded)
    build_config(values)      # the cross-parameter rules, as at the node's start-up
    return values, overrides


def changed_parameters(before: Mapping[str, Any], after: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """``{name: {'recorded': old, 'rerun': new}}`` for every parameter whose value differs."""
    return {k: {'recorded': before.get(k), 'rerun': v} for k, v in after.items() if before.get(k) != v}


# ---------------------------------------------------------------------------------------------------------
# Inputs from the bag


def _same(a: Array, b: Array) -> bool:
    """Bitwise-equal arrays, NaN equal to NaN (the values the node stored are the message's float64)."""
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


def load_inputs(reader: BagReader, params: Mapping[str, Any], mode: str | None = None,
                recorded_mode: str | None = None) -> RecordedInputs:
    """The control steps of a bag and the recorded commands (see the module docstring for the pairing).

    ``params``: the controller's parameters (joint names, m, control period). ``mode`` overrides
    ``recorded_mode`` (from the meta), which overrides the mode inferred from the messages.
    Raises BagRunError if a needed topic is missing or empty.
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
    cfg = build_config(params)
    dt, dt_ns, m2 = cfg.dt, rc.period_ns(cfg.dt), 2 * cfg.m
    nan_x = np.full(m2, math.nan)
    order = rc.JointOrder(params['joint_names'])
    notes: list[str] = []

    joints: list[tuple[int, int, Array, Array]] = []       # (log time, stamp, q, q_dot)
    rejected = 0
    for msg in reader.messages({rc.TOPIC_JOINT_STATES}):
        js = deserialize_message(msg.data, JointState)
        q, v, error = order.extract(js)
        if error is not None:
            rejected += 1
            continue
        joints.append((msg.log_time_ns, rc.stamp_ns(js.header.stamp), q.copy(), v.copy()))
    if rejected:
        notes.append(f'{rejected} joint states skipped (the node rejects them: a configured joint is missing)')
    if not joints:
        raise BagRunError(f'{reader.path}: no joint state has the joints {list(params["joint_names"])}')
    images: list[tuple[int, Array, int | None]] = []      # (log time, x, capture stamp or None)
    for msg in reader.messages({rc.TOPIC_IMAGE_POINTS}):
        pa = deserialize_message(msg.data, PoseArray)
        x = rc.image_values(pa)
        images.append((msg.log_time_ns, x if x.shape == (m2,) else nan_x,
                       rc.stamp_ns(pa.header.stamp) if pa.header.frame_id else None))
    cmd_log: list[int] = []
    cmds: list[Array] = []
    for msg in reader.messages({rc.TOPIC_COMMANDS}):
        cmd_log.append(msg.log_time_ns)
        cmds.append(np.array(deserialize_message(msg.data, Float64MultiArray).data, dtype=np.float64))
    if any(c.shape != (cfg.n,) for c in cmds):
        raise BagRunError(f'{reader.path}: commands must have {cfg.n} efforts (joints {list(params["joint_names"])})')
    commands = np.array(cmds, dtype=np.float64).reshape(len(cmds), cfg.n)
    rec = recording_from_bag(reader, params['joint_names'], topics=(rc.TOPIC_CONTROLLER_STATE,))
    run_mode = mode or recorded_mode or infer_mode(rec, counts)
    if run_mode not in rc.MODES:
        raise ConfigError('mode', run_mode, f'must be one of {", ".join(rc.MODES)}')

    steps: list[RecordedStep] = []
    if run_mode == 'lockstep':
        for (_, stamp, q, v), (_, x, x_ns) in zip(joints, images, strict=False):
            steps.append(RecordedStep(stamp, round(stamp / dt_ns) * dt, q, v, x,
                                      None if x_ns is None else round(x_ns / dt_ns) * dt))
        if len(joints) != len(images):
            notes.append(f'{len(joints)} joint states and {len(images)} image messages: the last '
                         f'{abs(len(joints) - len(images))} found no partner (the node would wait for it)')
        pairing, exact = 'lockstep: the k-th joint state with the k-th image message', True
        names = rec.state_names or []
        if rec.states and 'x[0]' in names:    # check the pairing against what the node reported
            i0 = names.index('x[0]')
            for k, ((stamp, vec), s) in enumerate(zip(rec.states, steps, strict=False)):
                if stamp != s.stamp_ns or not _same(np.asarray(vec[i0:i0 + m2]), s.x):
                    notes.append(f'step {k}: the recorded controller_state (stamp {stamp} ns) does not match '
                                 'the paired inputs: messages were lost or reordered')
                    exact = False
                    break
    else:
        steps, pairing, exact = _realtime_steps(rec, joints, images, cmd_log, m2, nan_x, notes)
    return RecordedInputs(run_mode, steps, commands, pairing, exact, notes)


def _realtime_steps(rec: Any, joints: list[tuple[int, int, Array, Array]],
                    images: list[tuple[int, Array, int | None]], cmd_log: list[int], m2: int, nan_x: Array,
                    notes: list[str]) -> tuple[list[RecordedStep], str, bool]:
    """Realtime pairing (module docstring): from controller_state when it was recorded for every command."""
    names = rec.state_names or []
    if rec.states and len(rec.states) == len(cmd_log) and 'x[0]' in names:
        i0 = names.index('x[0]')
        by_stamp: dict[int, tuple[Array, Array]] = {}
        for _, stamp, q, v in joints:
            by_stamp.setdefault(stamp, (q, v))
        t0 = rec.states[0][0]
        steps: list[RecordedStep] = []
        exact = True
        j = 0                                   # images[:j] were received before the current command
        for k, ((stamp, vec), c_log) in enumerate(zip(rec.states, cmd_log, strict=True)):
            if stamp not in by_stamp:
                notes.append(f'step {k}: no recorded joint state has the stamp {stamp} ns of its controller_state')
                exact = False
                break
            while j < len(images) and images[j][0] <= c_log:
                j += 1
            x_used = np.asarray(vec[i0:i0 + m2], dtype=np.float64)
            match = next((i for i in range(j - 1, -1, -1) if _same(images[i][1], x_used)), None)
            if match is None:
                match = next((i for i in range(j, len(images)) if _same(images[i][1], x_used)), None)
            if match is None:
                if not np.isnan(x_used).all():
                    notes.append(f'step {k}: no image message has the values the controller used')
                    exact = False
                x, x_ns = nan_x, None             # before the first image: the node's NaN, no stamp
            else:
                x, x_ns = images[match][1], images[match][2]
            q, v = by_stamp[stamp]
            steps.append(RecordedStep(stamp, (stamp - t0) * 1e-9, q, v, x,
                                      None if x_ns is None else (x_ns - t0) * 1e-9))
        return steps, 'realtime: joint state and image message named by each controller_state', exact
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


def run_core(steps: Sequence[RecordedStep], params: Mapping[str, Any]) -> Array:
    """The core's torque (N m) for each step, from θ_hat0 and a fresh trajectory clock; (K, n)."""
    ctrl = DualSpaceController(build_config(params))
    state = ctrl.initial_state()
    out = np.empty((len(steps), ctrl.cfg.n), dtype=np.float64)
    for k, s in enumerate(steps):
        tau, state, _ = ctrl.step(state, s.t, s.q, s.q_dot, s.x, s.x_stamp)
        out[k] = tau
    return out


def compare(recorded: Array, rerun: Array, steps: Sequence[RecordedStep]) -> dict[str, Any]:
    """The largest absolute difference (N m) over the steps both have: overall, per joint, and where."""
    k = min(recorded.shape[0], rerun.shape[0])
    res: dict[str, Any] = {'steps': int(rerun.shape[0]), 'recorded_commands': int(recorded.shape[0]),
                           'compared': int(k)}
    if k == 0:
        return {**res, 'max_abs_diff': None, 'max_abs_diff_per_joint': None, 'at_step': None, 'at_t': None}
    d = np.abs(rerun[:k] - recorded[:k])
    d = np.where(np.isnan(d), np.inf, d)          # a NaN on one side only is a difference
    both_nan = np.isnan(rerun[:k]) & np.isnan(recorded[:k])
    d[both_nan] = 0.0
    i = int(np.argmax(d.max(axis=1)))
    return {**res, 'max_abs_diff': float(d.max()), 'max_abs_diff_per_joint': [float(x) for x in d.max(axis=0)],
            'at_step': i, 'at_t': steps[i].t}


def write_commands_csv(path: Path, steps: Sequence[RecordedStep], recorded: Array, rerun: Array) -> None:
    """``t, stamp_ns, tau_recorded1.., tau_rerun1..`` (NaN where one side has no value)."""
    k = max(len(steps), recorded.shape[0])
    n = rerun.shape[1] if rerun.ndim == 2 else recorded.shape[1]
    data = np.full((k, 2 + 2 * n), np.nan)
    data[:len(steps), 0] = [s.t for s in steps]
    data[:len(steps), 1] = [float(s.stamp_ns) for s in steps]
    data[:recorded.shape[0], 2:2 + n] = recorded
    data[:rerun.shape[0], 2 + n:] = rerun
    header = ['t', 'stamp_ns', *[f'tau_recorded{j + 1}' for j in range(n)], *[f'tau_rerun{j + 1}' for j in range(n)]]
    np.savetxt(path, data, delimiter=',', header=','.join(header), comments='', fmt='%.17g')


def plot_torques(path: Path, steps: Sequence[RecordedStep], recorded: Array, rerun: Array, title: str) -> Path:
    """Recorded (solid) vs re-run (dashed) torque per joint, and their difference."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    k = min(len(steps), recorded.shape[0], rerun.shape[0])
    t = np.array([s.t for s in steps[:k]])
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for j in range(rerun.shape[1]):
        line, = a1.plot(t, recorded[:k, j], lw=1.2, label=f'tau{j + 1} recorded')
        a1.plot(t, rerun[:k, j], '--', lw=1.0, color=line.get_color(), label=f'tau{j + 1} re-run')
        a2.plot(t, rerun[:k, j] - recorded[:k, j], lw=1.0, color=line.get_color(), label=f'tau{j + 1}')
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
        params, overrides = effective_parameters(info.controller_params, params_files)
        recorded_mode = (info.meta or {}).get('mode')
        inputs = load_inputs(reader, params, mode, recorded_mode)
    taus = run_core(inputs.steps, params)
    result: dict[str, Any] = {
        'bag': str(path), 'mode': inputs.mode, 'pairing': inputs.pairing, 'pairing_exact': inputs.pairing_exact,
        'parameters': ('recorded' if info.controller_params is not None else 'defaults')
        + (' + ' + ', '.join(str(f) for f in params_files) if params_files else ''),
        'parameter_overrides': overrides,
        'changed_parameters': changed_parameters(info.controller_params or CONTROLLER_PARAMS.defaults(), params)
        if params_files else {},
        **compare(inputs.commands, taus, inputs.steps),
        'notes': info.notes + inputs.notes,
    }
    out_dir = out if out is not None else default_out(path)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {'result': str(out_dir / 'rerun.json')}
    if params_files or result['max_abs_diff'] != 0.0:
        csv_path = out_dir / 'commands.csv'
        write_commands_csv(csv_path, inputs.steps, inputs.commands, taus)
        files['commands'] = str(csv_path)
        what = 're-tuned' if params_files else 're-run'
        files['plot'] = str(plot_torques(out_dir / 'torque_rerun.png', inputs.steps, inputs.commands, taus,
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
    ap.add_argument('--mode', choices=rc.MODES, help='pairing rule (default: recorded, else inferred)')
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
    print(f"rerun: {res['bag']}: {res['steps']} steps, {res['recorded_commands']} recorded commands "
          f"({res['pairing']}); parameters: {res['parameters']}; largest |tau_rerun - tau_recorded| = {diff!r} N m"
          f"{where} -> {res['files']['result']}")
    for note in res['notes']:
        print(f'rerun: note: {note}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
