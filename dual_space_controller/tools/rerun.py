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
    As the node paired them (lockstep: the k-th accepted joint state with the k-th image message; realtime:
    from each recorded controller_state), with the node's own input checks and ``input_limits.*`` (its
    defaults, or a ``--params-file`` value): see :mod:`~dual_space_controller.tools.rerun_inputs`. A step whose
    core call raises or gives a non-finite torque or estimate gets no command and does not advance the state,
    as in the node. Commands are matched to steps by the stamp of their controller_state (by order if it was
    not recorded for every command).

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.bag.errors import DamagedBagError
from dual_space_controller.bag.reader import BagReader
from dual_space_controller.bag.recover import recovery_notes
from dual_space_controller.core.config import CONTROLLER_PARAMS, build_config
from dual_space_controller.core.controller import DualSpaceController
from dual_space_controller.core.errors import ConfigError, DscError
from dual_space_controller.core.params import ROS_BUILTIN_PARAMS, merge_param_files
from dual_space_controller.ros.tables import MODES
from dual_space_controller.ros.topics import TOPIC_CONTROLLER_STATE, TOPIC_JOINT_STATES
from dual_space_controller.tools.bag_tools import PARAMS_KEY, bag_name, read_run_info
from dual_space_controller.tools.progress import Progress
from dual_space_controller.tools.recording import DECODE_UNITS
from dual_space_controller.tools.rerun_inputs import (
    NEEDED_TOPICS,
    InputLimits,
    RecordedInputs,
    RecordedStep,
    load_inputs,
)
from dual_space_controller.tools.scenario import ROS_ONLY_PARAMS

Array = NDArray[np.float64]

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
    merged = merge_param_files(files)
    node_only = ROS_ONLY_PARAMS['controller']          # mode, executor, ...: the node's, not the core's
    section = merged.get('controller', {})
    own = {k: v for k, v in section.items() if k not in ROS_BUILTIN_PARAMS | node_only}
    wild = {k: v for k, v in merged.get('/**', {}).items() if k in CONTROLLER_PARAMS}
    overrides = wild | own
    values = CONTROLLER_PARAMS.validate(overrides, base=recorded)
    build_config(values)      # the cross-parameter rules, as at the node's start-up
    return values, overrides, InputLimits.from_params(section)


def changed_parameters(before: Mapping[str, Any], after: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """``{name: {'recorded': old, 'rerun': new}}`` for every parameter whose value differs."""
    return {k: {'recorded': before.get(k), 'rerun': v} for k, v in after.items() if before.get(k) != v}


# ---------------------------------------------------------------------------------------------------------
# The re-run


#: Exceptions the node catches around the core's step (its command is then withheld).
STEP_ERRORS = (DscError, ArithmeticError, ValueError, RuntimeError, np.linalg.LinAlgError)


def run_core(steps: Sequence[RecordedStep], params: Mapping[str, Any], progress: Progress | None = None
             ) -> tuple[Array, list[str | None]]:
    """The core's torque (N m) for each step from θ_hat0 and a fresh trajectory clock, as the node steps it.

    Returns (K, n) torques and, per step, None or why its command is withheld (``step_error``: the step
    raised; ``non_finite_output``: a non-finite torque or θ_hat); a withheld step's row is NaN and the
    state does not advance. ``progress`` counts one unit per step.
    """
    ctrl = DualSpaceController(build_config(params))
    state = ctrl.initial_state()
    out = np.full((len(steps), ctrl.cfg.n), np.nan)
    withheld: list[str | None] = []
    for k, s in enumerate(steps):
        if progress is not None:
            progress.advance()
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
    import matplotlib  # only when a plot is drawn, with the Agg backend chosen before pyplot loads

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
              out: Path | None = None, progress: Progress | None = None) -> dict[str, Any]:
    """Re-run the controller core on ``bag``; write the outputs into ``out``; return the result (rerun.json).

    ``progress`` (its total is set here): the messages read, the steps re-run. Raises DscError
    (BagFormatError, BagRunError, ConfigError) with the reason.
    """
    path = Path(bag)
    with BagReader(path) as reader:
        info = read_run_info(reader)
        params, overrides, limits = effective_parameters(info.controller_params, params_files)
        recorded_mode = (info.meta or {}).get('mode')
        if progress is not None:
            counts = {t: i.message_count for t, i in reader.topics().items()}
            read = sum(counts.get(t, 0) for t in (*NEEDED_TOPICS, TOPIC_CONTROLLER_STATE))
            progress.set_total((2 + DECODE_UNITS) * read + counts.get(TOPIC_JOINT_STATES, 0))   # + a step each
        inputs = load_inputs(reader, params, mode, recorded_mode, limits, progress=progress)
        recovery = recovery_notes(reader)        # a recovered bag's mark, a killed recording read up to its end
    taus, withheld = run_core(inputs.steps, params, progress=progress)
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
        'recovery': recovery,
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
    files['summary'] = str(out_dir / 'summary.md')
    result['files'] = files
    (out_dir / 'rerun.json').write_text(json.dumps(_json_ready(result), indent=2) + '\n')
    (out_dir / 'summary.md').write_text(summary_markdown(result))
    return result


def console_line(res: Mapping[str, Any]) -> str:
    """The one line ``rerun`` prints for a result of :func:`rerun_bag`."""
    diff = res['max_abs_diff']
    where = '' if diff in (None, 0.0) else f" (joint torques {res['max_abs_diff_per_joint']}, at step " \
        f"{res['at_step']}, t = {res['at_t']:.6g} s)"
    one_sided = res['commanded_only_in_rerun'] + res['commanded_only_in_recording']
    recovery = res.get('recovery') or []
    return (f"rerun: {res['bag']}: {res['steps']} steps, {res['recorded_commands']} recorded commands "
            f"({res['pairing']}); parameters: {res['parameters']}; largest |tau_rerun - tau_recorded| = {diff!r} N m"
            f"{where}" + (f"; {one_sided} steps commanded on one side only" if one_sided else '')
            + (f"; WARNING: not the complete recording ({recovery[0]})" if recovery else '')
            + f" -> {res['files']['result']}")


def summary_markdown(res: Mapping[str, Any]) -> str:
    """``summary.md`` of a re-run: the console line's figures, the recovery warning and the notes."""
    lines = [f"# Re-run of `{res['bag']}`", '']
    recovery = res.get('recovery') or []
    if recovery:
        lines += ['**Warning: this bag is not the complete recording**; the comparison covers what could be read:',
                  ''] + [f'- {note}' for note in recovery] + ['']
    rows = [('steps', res['steps']), ('recorded commands', res['recorded_commands']),
            ('pairing', res['pairing']), ('parameters', res['parameters']),
            ('largest abs(tau_rerun - tau_recorded) (N m)', res['max_abs_diff']),
            ('reproduced exactly', res['reproduced']),
            ('steps commanded by the re-run only', res['commanded_only_in_rerun']),
            ('steps commanded in the recording only', res['commanded_only_in_recording'])]
    lines += ['| figure | value |', '|---|---|'] + [f'| {k} | {v} |' for k, v in rows] + ['']
    lines += [f'- {note}' for note in res.get('notes') or []]
    return '\n'.join(lines) + '\n'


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
        with Progress(f'rerun: {args.bag}') as progress:
            res = rerun_bag(args.bag, args.params_file, mode=args.mode,
                            out=Path(args.out) if args.out else None, progress=progress)
    except (DscError, OSError) as e:
        hint = f' ({DamagedBagError.HINT.replace("BAG", args.bag)})' if isinstance(e, DamagedBagError) else ''
        print(f'rerun: error: {e}{hint}', file=sys.stderr)
        return 1
    for note in res['recovery']:
        print(f"rerun: warning: {res['bag']}: {note}", file=sys.stderr)
    print(console_line(res))
    for note in res['notes']:
        print(f'rerun: note: {note}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
