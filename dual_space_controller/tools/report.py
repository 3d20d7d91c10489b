"""Reports of a run: the paper's Fig. 7-12 style plots, torque, θ_hat, V and phase, metrics JSON, a summary.

Everything is drawn from a time-series table (column name -> array, as written to ``timeseries.csv``) and a
``meta`` mapping (regions, field of view, true camera, θ_true): the offline loop, the ROS experiment and a
bag all produce those, so one report serves them all.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.bag.errors import DamagedBagError
from dual_space_controller.core.camera_model import camera_from_params
from dual_space_controller.core.errors import DscError
from dual_space_controller.tools.metrics import compute_metrics, feature_count, image_error_norm
from dual_space_controller.tools.progress import Progress

Array = NDArray[np.float64]

PHASE_NAMES = ('reaching', 'transition', 'tracking')
PHASE_COLORS = ('#f4cccc', '#fff2cc', '#d9ead3')


def write_timeseries_csv(path: Path, table: Mapping[str, Array]) -> None:
    """Write the table as CSV with a header row (``%.12g``; NaN as ``nan``)."""
    cols = list(table)
    data = np.column_stack([table[c] for c in cols])
    np.savetxt(path, data, delimiter=',', header=','.join(cols), comments='', fmt='%.12g')


def read_timeseries_csv(path: Path) -> dict[str, Array]:
    """Read a table written by :func:`write_timeseries_csv`."""
    with open(path, newline='') as f:
        header = next(csv.reader(f))
    data = np.loadtxt(path, delimiter=',', skiprows=1, ndmin=2)
    return {c: data[:, j] for j, c in enumerate(header)}


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f'not JSON serializable: {type(o).__name__}')


def write_json(path: Path, obj: Any) -> None:
    """JSON with NaN written as null (strict JSON readers reject NaN)."""
    def clean(x: Any) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [clean(v) for v in x]
        return x
    path.write_text(json.dumps(clean(obj), indent=2, default=_json_default) + '\n')


def _true_camera(meta: Mapping[str, Any]) -> Any:
    cam = meta.get('true_camera')
    if not cam:
        return None
    try:
        return camera_from_params(dict(cam), '')
    except Exception:
        return None


def _shade_phases(ax: Any, t: Array, phase: Array) -> None:
    if t.size == 0:
        return
    change = np.flatnonzero(np.diff(phase) != 0)
    starts = np.concatenate([[0], change + 1])
    ends = np.concatenate([change + 1, [t.size - 1]])
    for a, b in zip(starts, ends, strict=True):
        p = int(phase[a]) if math.isfinite(phase[a]) else 0
        ax.axvspan(t[a], t[b], color=PHASE_COLORS[p % 3], alpha=0.5, lw=0)


def make_plots(table: Mapping[str, Array], meta: Mapping[str, Any], out: Path) -> list[Path]:
    """Write the report's PNG files into ``out``; returns their paths."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    out.mkdir(parents=True, exist_ok=True)
    t = table['t']
    title = f"{meta.get('scenario', '')} ({meta.get('controller_type', 'dual_space')})"
    files: list[Path] = []
    phase = table.get('phase', np.zeros_like(t))
    cam = _true_camera(meta)
    fov = meta.get('fov')
    m = feature_count(table)

    # Fig. 7 / 10: Cartesian path
    fig, ax = plt.subplots(figsize=(6, 5.5))
    rx, ry, r_label = table['r_x'], table['r_y'], 'end effector r'
    if not np.isfinite(rx).any() and 'r_hat_x' in table:     # no ground truth (a real robot's bag)
        rx, ry, r_label = table['r_hat_x'], table['r_hat_y'], "end effector r (controller's kinematics)"
    ax.plot(rx, ry, 'b-', lw=1.2, label=r_label)
    ax.plot(rx[0], ry[0], 'ko', label='start')
    cr = meta.get('cartesian_region')
    if cr:
        (cx, cy), (wx, wy) = cr['center'], cr['half_width']
        ax.add_patch(Rectangle((cx - wx, cy - wy), 2 * wx, 2 * wy, fill=False, ec='g', lw=1.5,
                                   label='Cartesian region'))
    if cam is not None and fov:
        s = np.linspace(0, 1, 50)
        h0, h1, v0, v1 = fov['h_min'][0], fov['h_max'][0], fov['v_min'][0], fov['v_max'][0]
        edge = np.concatenate([np.column_stack([h0 + (h1 - h0) * s, np.full_like(s, v0)]),
                               np.column_stack([np.full_like(s, h1), v0 + (v1 - v0) * s]),
                               np.column_stack([h1 - (h1 - h0) * s, np.full_like(s, v1)]),
                               np.column_stack([np.full_like(s, h0), v1 - (v1 - v0) * s])])
        try:
            foot = np.array([cam.cameras[0].inverse(p) for p in edge])
            ax.plot(foot[:, 0], foot[:, 1], 'r--', lw=1, label='camera field of view')
            xd = np.column_stack([table['x_dh'], table['x_dv']])[:: max(1, t.size // 2000)]
            rd = np.array([cam.cameras[0].inverse(p) for p in xd])
            ax.plot(rd[:, 0], rd[:, 1], 'm-', lw=0.8, alpha=0.7, label='desired (through true camera)')
        except (ValueError, ArithmeticError):
            pass
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    ax.set_aspect('equal', adjustable='datalim')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc='best')
    ax.set_title(f'Path in Cartesian space - {title}')
    files.append(_save(fig, out / 'cartesian_path.png'))

    # Fig. 8 / 11: image path
    fig, ax = plt.subplots(figsize=(6, 5.5))
    for i in range(m):
        sfx = '' if i == 0 else f'_{i + 1}'
        ax.plot(table[f'x_h{sfx}'], table[f'x_v{sfx}'], color='0.7', lw=0.8,
                label='true projection (outside: not measured)' if i == 0 else None)
        vis = table.get('visible', np.ones_like(t)) > 0.5
        xh = np.where(vis, table[f'x_h{sfx}'], np.nan)
        xv = np.where(vis, table[f'x_v{sfx}'], np.nan)
        ax.plot(xh, xv, 'b-', lw=1.2, label='image point x (measured)' if i == 0 else None)
        ax.plot(table[f'x_dh{sfx}'], table[f'x_dv{sfx}'], 'm--', lw=1.0, label='desired x_d' if i == 0 else None)
    if fov:
        for i in range(len(fov['h_min'])):
            h0, h1, v0, v1 = fov['h_min'][i], fov['h_max'][i], fov['v_min'][i], fov['v_max'][i]
            ax.add_patch(Rectangle((h0, v0), h1 - h0, v1 - v0, fill=False, ec='r', lw=1.5,
                                       label='field of view' if i == 0 else None))
        pad = 0.03
        ax.set_xlim(min(fov['h_min']) - pad, max(fov['h_max']) + pad)
        ax.set_ylim(min(fov['v_min']) - pad, max(fov['v_max']) + pad)
    elif meta.get('image_region'):     # no camera parameters (e.g. a real robot's bag): the controller's region
        reg = meta['image_region']
        for i in range(len(reg['x_hL'])):
            h0, h1, v0, v1 = reg['x_hL'][i], reg['x_hR'][i], reg['x_vB'][i], reg['x_vT'][i]
            ax.add_patch(Rectangle((h0, v0), h1 - h0, v1 - v0, fill=False, ec='r', ls='--', lw=1.2,
                                   label="image region (controller's)" if i == 0 else None))
    ax.set_xlabel('x_h (V)')
    ax.set_ylabel('x_v (V)')
    ax.set_aspect('equal')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc='upper right')
    ax.set_title(f'Path in image space - {title}')
    files.append(_save(fig, out / 'image_path.png'))

    # Fig. 9 / 12: tracking errors
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    vis = table.get('visible', np.ones_like(t)) > 0.5
    for i in range(m):
        sfx = '' if i == 0 else f'_{i + 1}'
        a1.plot(t, np.where(vis, table[f'x_h{sfx}'] - table[f'x_dh{sfx}'], np.nan), label=f'x_h{sfx} - x_dh{sfx}')
        a1.plot(t, np.where(vis, table[f'x_v{sfx}'] - table[f'x_dv{sfx}'], np.nan), label=f'x_v{sfx} - x_dv{sfx}')
    a1.set_ylabel('image error (V)')
    a1.legend(fontsize=8)
    a1.grid(True, alpha=0.3)
    err = np.where(vis, image_error_norm(table), np.nan)
    a2.semilogy(t, np.maximum(err, 1e-12), 'k-', lw=1)
    a2.set_ylabel('||x - x_d|| (V)')
    a2.set_xlabel('t (s)')
    a2.grid(True, which='both', alpha=0.3)
    _shade_phases(a2, t, phase)
    a1.set_title(f'Tracking errors - {title} (not measured while outside the view)')
    files.append(_save(fig, out / 'tracking_errors.png'))

    # torque and phase
    fig, ax = plt.subplots(figsize=(8, 4))
    _shade_phases(ax, t, phase)
    j = 1
    while f'tau{j}' in table:
        ax.plot(t, table[f'tau{j}'], lw=1, label=f'tau{j}')
        j += 1
    ax.set_xlabel('t (s)')
    ax.set_ylabel('torque (N m)')
    ax.grid(True, alpha=0.3)
    handles = [Rectangle((0, 0), 1, 1, color=c, alpha=0.5) for c in PHASE_COLORS]
    leg = ax.legend(fontsize=8, loc='upper right')
    ax.add_artist(leg)
    ax.legend(handles, PHASE_NAMES, fontsize=8, loc='lower right', title='phase')
    ax.set_title(f'Commanded torque - {title}')
    files.append(_save(fig, out / 'torque.png'))

    # theta_hat
    fig, ax = plt.subplots(figsize=(8, 4))
    truth = meta.get('theta_true') or []
    j = 1
    while f'theta_hat{j}' in table:
        line, = ax.plot(t, table[f'theta_hat{j}'], lw=1.2, label=f'theta_hat{j}')
        if j - 1 < len(truth) and truth[j - 1] is not None and math.isfinite(truth[j - 1]):
            ax.axhline(truth[j - 1], color=line.get_color(), ls='--', lw=0.8)
        j += 1
    ax.set_xlabel('t (s)')
    ax.set_ylabel('estimate')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f'Dynamic parameter estimates (dashed: true) - {title}')
    files.append(_save(fig, out / 'theta_hat.png'))

    # V
    fig, ax = plt.subplots(figsize=(8, 4))
    if 'V' in table and np.isfinite(table['V']).any():
        ax.semilogy(t, np.maximum(table['V'], 1e-15), 'k-', lw=1.2, label='V (28), true')
    if 'V_hat' in table:
        ax.semilogy(t, np.maximum(table['V_hat'], 1e-15), 'b--', lw=0.8, label="V_hat (controller's estimate)")
    _shade_phases(ax, t, phase)
    ax.set_xlabel('t (s)')
    ax.set_ylabel('V')
    ax.grid(True, which='both', alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f'Lyapunov-like function - {title}')
    files.append(_save(fig, out / 'lyapunov.png'))

    # phase timeline: the phase and the flags that decide it
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True, gridspec_kw={'height_ratios': [1, 1.6]})
    _shade_phases(a1, t, phase)
    a1.step(t, phase, 'k-', where='post', lw=1.2)
    a1.set_yticks(range(len(PHASE_NAMES)), PHASE_NAMES)
    a1.set_ylim(-0.5, len(PHASE_NAMES) - 0.5)
    a1.grid(True, alpha=0.3)
    flags = [(k, label) for k, label in (('visible', 'feature visible'), ('in_image', 'in image region'),
                                          ('in_cartesian', 'in Cartesian region'),
                                          ('running', 'trajectory clock runs'),
                                          ('theta_held', 'adaptation held')) if k in table]
    for i, (k, _label) in enumerate(flags):
        on = table[k] > 0.5
        a2.fill_between(t, i + 0.1, i + 0.9, where=on, step='post', color=f'C{i}', lw=0)
    a2.set_yticks([i + 0.5 for i in range(len(flags))], [label for _, label in flags])
    a2.set_ylim(0, max(1, len(flags)))
    a2.set_xlabel('t (s)')
    a2.grid(True, axis='x', alpha=0.3)
    a1.set_title(f'Phase timeline - {title}')
    files.append(_save(fig, out / 'phases.png'))
    return files


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def summary_markdown(metrics: Mapping[str, Any], meta: Mapping[str, Any], plots: list[Path]) -> str:
    """A short Markdown summary of a run."""
    def f(x: Any, fmt: str = '.4g') -> str:
        if x is None:
            return 'never'
        if isinstance(x, list):
            return '[' + ', '.join(f(v, fmt) for v in x) + ']'
        return format(x, fmt) if isinstance(x, float | int) else str(x)

    lines = [f"# Run: {meta.get('scenario', '?')} ({meta.get('controller_type', 'dual_space')})", '']
    recovery = meta.get('recovery') or []
    if recovery:
        lines += ['**Warning: this bag is not the complete recording**; the figures cover what could be read:', '']
        lines += [f'- {note}' for note in recovery] + ['']
    lines += [
        '| metric | value |', '|---|---|',
        f"| duration (s) | {f(metrics.get('duration'))} |",
        f"| t_v: feature enters the image region (s) | {f(metrics.get('t_v'))} |",
        f"| t_r: end effector reaches the Cartesian region (s) | {f(metrics.get('t_r'))} |",
        f"| image error RMS, last 2 s (V) | {f(metrics.get('image_error_rms_last_2s'), '.3e')} |",
        f"| image error max, last 2 s (V) | {f(metrics.get('image_error_max_last_2s'), '.3e')} |",
        f"| peak torque per joint (N m) | {f(metrics.get('tau_peak'))} |",
        f"| largest torque jump between steps (N m) | {f(metrics.get('tau_jump_max'))} |",
        f"| theta_hat final | {f(metrics.get('theta_hat_final'))} |",
        f"| theta true | {f(metrics.get('theta_true'))} |",
        f"| largest rise of V between steps | {f(metrics.get('v_max_rise'), '.3e')} |",
        f"| rise of V at trajectory-clock events | {f(metrics.get('v_rise_at_clock_events'), '.3e')} |",
        '',
    ]
    if meta.get('source'):
        lines += [f"Source: `{meta['source']}` ({meta.get('mode', '?')}); image error from the "
                  f"{meta.get('image_truth', 'true projection')} image points.", '']
    notes = [n for n in meta.get('notes') or [] if n not in recovery]
    lines += [f'- {note}' for note in notes]
    if notes:
        lines.append('')
    lines += [f'![{p.stem}]({p.name})' for p in plots]
    return '\n'.join(lines) + '\n'


def write_report(out: Path, table: Mapping[str, Array], metrics: Mapping[str, Any], meta: Mapping[str, Any],
                 *, plots: bool = True, csv_file: bool = True) -> dict[str, Path]:
    """Write metrics.json, meta.json, timeseries.csv, the plots and summary.md into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {'metrics': out / 'metrics.json', 'meta': out / 'meta.json', 'summary': out / 'summary.md'}
    write_json(paths['metrics'], dict(metrics))
    write_json(paths['meta'], dict(meta))
    if csv_file:
        paths['timeseries'] = out / 'timeseries.csv'
        write_timeseries_csv(paths['timeseries'], table)
    pngs = make_plots(table, meta, out) if plots else []
    paths['summary'].write_text(summary_markdown(metrics, meta, pngs))
    for p in pngs:
        paths[p.stem] = p
    return paths


def default_out(source: Path) -> Path:
    """Where ``report SOURCE`` writes by default.

    A bag directory: ``SOURCE/report``; a lone ``.mcap`` file: ``<stem>_report`` beside it; a run directory
    (timeseries.csv): the directory itself.
    """
    if source.is_file():
        return source.with_name(f'{source.stem}_report')
    if (source / 'timeseries.csv').is_file():
        return source
    return source / 'report'


def main(argv: list[str] | None = None) -> int:
    """``report``: the report of a bag (issue 4) or of a ``timeseries.csv`` + ``meta.json`` directory.

    ``report SOURCE [--out DIR] [--mode lockstep|realtime] [--csv] [--no-plots]``. SOURCE is a bag (a
    directory with ``metadata.yaml`` and/or ``.mcap`` files, or one ``.mcap`` file: read with
    :func:`~dual_space_controller.tools.bag_tools.bag_to_run`) or a run directory with ``timeseries.csv`` and
    ``meta.json`` (as ``simulate`` and ``experiment`` write). Writes the plots, ``metrics.json``,
    ``meta.json`` and ``summary.md`` (and, for a bag with ``--csv``, ``timeseries.csv``) into DIR (default:
    :func:`default_out`). Exit status 0, or 1 with the reason on stderr.

    A bag that is not the complete recording -- recovered by ``recover_bag`` (its mark in custom_data), or a
    killed recording read up to its last complete chunk -- is reported with a warning on stderr, on the
    console line and at the top of summary.md (exit status 0). A bag with a damaged chunk is refused (exit 1,
    the chunk named, and how to recover the rest).
    """
    ap = argparse.ArgumentParser(prog='report', description=(__doc__ or '').splitlines()[0])
    ap.add_argument('source', help='a bag (directory or .mcap file) or a run directory with timeseries.csv and '
                    'meta.json')
    ap.add_argument('--out', help='output directory (default: BAG/report, <stem>_report beside a .mcap file, '
                    'or the run directory)')
    ap.add_argument('--mode', choices=('lockstep', 'realtime'), help='time mode of a bag (default: recorded or '
                    'inferred)')
    ap.add_argument('--csv', action='store_true', help='bag: also write timeseries.csv')
    ap.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    args = ap.parse_args(argv)
    src = Path(args.source)
    from_bag = not (src.is_dir() and (src / 'timeseries.csv').is_file())
    try:
        if not from_bag:
            table = read_timeseries_csv(src / 'timeseries.csv')
            meta = json.loads((src / 'meta.json').read_text()) if (src / 'meta.json').exists() else {}
        else:
            # the bag tools deserialize messages with rclpy: imported here, so a run directory's report
            # (and every offline tool that imports this module) stays without rclpy
            from dual_space_controller.tools.bag_tools import bag_to_run, is_bag

            if not is_bag(src):
                print(f'report: error: {src} is neither a bag (a directory with metadata.yaml or .mcap files, or a '
                      '.mcap file) nor a run directory with timeseries.csv', file=sys.stderr)
                return 1
            with Progress(f'report: {src}') as progress:
                table, meta = bag_to_run(src, mode=args.mode, progress=progress)
        metrics = compute_metrics(table, meta)
    except (OSError, ValueError, StopIteration, DscError) as e:
        hint = f' ({DamagedBagError.HINT.replace("BAG", str(src))})' if isinstance(e, DamagedBagError) else ''
        print(f'report: error: cannot read {src}: {e}{hint}', file=sys.stderr)
        return 1
    out = Path(args.out) if args.out else default_out(src)
    if from_bag:
        metrics['mode'] = meta.get('mode')
        metrics['source'] = str(src)
    try:
        paths = write_report(out, table, metrics, meta, plots=not args.no_plots,
                             csv_file=from_bag and args.csv)
    except OSError as e:
        print(f'report: error: cannot write {out}: {e}', file=sys.stderr)
        return 1
    rms = metrics.get('image_error_rms_last_2s')
    recovery = meta.get('recovery') or []
    for note in recovery:
        print(f'report: warning: {src}: {note}', file=sys.stderr)
    print(f"report: {src}: {metrics['steps']} steps, t_v = {metrics.get('t_v')} s, t_r = {metrics.get('t_r')} s, "
          f"image error RMS (last 2 s) = {'n/a' if rms is None else format(rms, '.3e')} V"
          + (f"; WARNING: not the complete recording ({recovery[0]})" if recovery else '')
          + f" -> {paths['summary'].parent}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
