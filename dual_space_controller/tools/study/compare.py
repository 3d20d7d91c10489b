"""``compare``: the dual-space controller against the baselines under calibration errors, on the Dask cluster.

The controller's camera calibration or kinematics are made wrong by chosen amounts, from a start outside the
view and one inside it; every (error, start, controller) combination is one offline run::

    compare [--scenario line] [--duration 20] [--out out/compare] [--grid default|small]
            [--scheduler ADDRESS | --processes N]

writes ``compare.csv``, ``compare.md`` and ``compare.png`` (the same files wherever the runs executed).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dual_space_controller.core.errors import DscError
from dual_space_controller.tools.study.cluster import Progress, Runner, add_cluster_options, open_client
from dual_space_controller.tools.study.runs import Job, label_text, write_csv

CONTROLLERS = ('dual_space', 'cartesian_only', 'image_only')
#: error kind -> amounts; rotation in degrees (camera.phi), scale as a factor on camera.beta, offset in V on
#: both coordinates of camera.x_o, link as a factor on every link length of the controller's kinematic model
GRIDS: dict[str, dict[str, tuple[float, ...]]] = {
    'default': {'none': (0.0,), 'rotation_deg': (5.0, 10.0, 20.0), 'scale': (0.8, 1.2),
                'offset_V': (0.005, 0.01), 'link_scale': (0.98, 1.02)},
    'small': {'none': (0.0,), 'rotation_deg': (10.0,)},
}
#: the target counts as reached when the final image error is below this (V): 1 % of the 0.13 V view
REACHED_TOL = 1.3e-3


def calibration_overrides(kind: str, amount: float, camera: Mapping[str, Any]) -> dict[str, Any]:
    """Controller overrides that make its camera calibration or kinematics wrong by ``amount``."""
    if kind == 'none':
        return {}
    if kind == 'rotation_deg':
        return {'camera.phi': [float(p) + math.radians(amount) for p in camera['camera.phi']]}
    if kind == 'scale':
        return {'camera.beta': [float(b) * amount for b in camera['camera.beta']]}
    if kind == 'offset_V':
        return {'camera.x_o': [float(x) + amount for x in camera['camera.x_o']]}
    if kind == 'link_scale':
        return {'kinematic_scale': float(amount)}
    raise DscError(f'unknown calibration error kind {kind!r}')


def inside_start(plant: Mapping[str, Any], target: Sequence[float] = (0.47, 0.21)) -> list[float]:
    """A joint configuration whose marker is at ``target`` (m): in view, outside the Cartesian region."""
    from dual_space_controller.core.kinematics import ArmKinematics, load_urdf_model
    from dual_space_controller.core.params import resolve_config_path

    kin = ArmKinematics(load_urdf_model(resolve_config_path(plant['urdf_file']), plant['joint_names']),
                        plant['end_effector_frame'])
    q = np.array(plant['initial_position'], dtype=float)
    for _ in range(100):
        r, J, _ = kin.update(q, np.zeros_like(q))
        q = q + np.linalg.pinv(J) @ (np.asarray(target) - r)
    return [float(x) for x in q]


def comparison_jobs(scenario: str, files: Sequence[str], duration: float | None, grid: str) -> list[Job]:
    """Every (controller, start, error) combination of a grid."""
    from dual_space_controller.tools.scenario import load_scenario

    base = load_scenario(scenario, files)
    starts = {'outside': list(base.plant['initial_position']), 'inside': inside_start(base.plant)}
    limit = list(base.plant['torque_limit'])
    jobs = []
    for kind, amounts in GRIDS[grid].items():
        for amount in amounts:
            cal = calibration_overrides(kind, amount, base.controller)
            for start, q0 in starts.items():
                for ctrl in CONTROLLERS:
                    jobs.append(Job(
                        label={'controller': ctrl, 'start': start, 'error_kind': kind, 'error_amount': amount},
                        scenario=scenario, files=tuple(files), duration=duration,
                        overrides={'controller': {'controller_type': ctrl, 'torque_limit': limit, **cal},
                                   'scara_plant': {'initial_position': q0}}))
    return jobs


def comparison_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Markdown table of a comparison."""
    lines = ['| error | amount | start | controller | reached | final image error (V) | RMS last 2 s (V) '
             '| t_v (s) | t_r (s) | peak torque (N m) |', '|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        if r.get('error'):
            lines.append(f"| {r['error_kind']} | {r['error_amount']:g} | {r['start']} | {r['controller']} | "
                         f"refused at start-up: {r['error']} | | | | | |")
            continue
        lines.append(
            f"| {r['error_kind']} | {r['error_amount']:g} | {r['start']} | {r['controller']} | "
            f"{'yes' if r['reached'] else 'no'} | {r['image_error_final']:.2e} | "
            f"{r['image_error_rms_last_2s']:.2e} | {_opt(r['t_v'])} | "
            f"{_opt(r['t_r']) if r['controller'] == 'dual_space' else 'n/a'} | "
            f"{r['tau_peak_max']:.3g} |")
    return '\n'.join(lines) + '\n'


def _opt(x: Any) -> str:
    return 'never' if x is None else f'{x:.3g}'


def comparison_plot(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """Final image error against the calibration error, one panel per error kind and start."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    kinds = [k for k in dict.fromkeys(r['error_kind'] for r in rows) if k != 'none']
    starts = list(dict.fromkeys(r['start'] for r in rows))
    if not kinds:
        kinds = ['none']
    fig, axes = plt.subplots(len(starts), len(kinds), figsize=(3.6 * len(kinds), 3.2 * len(starts)),
                             squeeze=False)
    for i, start in enumerate(starts):
        for j, kind in enumerate(kinds):
            ax = axes[i][j]
            for ctrl, style in zip(CONTROLLERS, ('o-', 's--', '^:'), strict=True):
                pts = [(0.0 if r['error_kind'] == 'none' else r['error_amount'],
                        r.get('image_error_final') if not r.get('error') else None)
                       for r in rows if r['controller'] == ctrl and r['start'] == start
                       and r['error_kind'] in (kind, 'none')]
                if kind in ('scale', 'link_scale'):
                    pts = [(1.0 if a == 0.0 else a, e) for a, e in pts]
                clean = sorted((float(a), float(e) if e is not None else math.nan) for a, e in pts)
                if clean:
                    ax.semilogy([p[0] for p in clean], [max(p[1], 1e-9) for p in clean], style, label=ctrl,
                                mfc='none')
            ax.axhline(REACHED_TOL, color='0.5', ls=':', lw=1)
            ax.set_title(f'{kind}, start {start}', fontsize=9)
            ax.set_xlabel(kind)
            ax.grid(True, which='both', alpha=0.3)
            if j == 0:
                ax.set_ylabel('final image error (V)')
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def describe(row: Mapping[str, Any]) -> str:
    """A finished comparison run in a few words (progress lines)."""
    res = row.get('error') or f"final error {row.get('image_error_final', math.nan):.3g} V"
    return f'{label_text(row)}: {res}'


def compare_main(argv: list[str] | None = None) -> int:
    """Entry point of ``compare``."""
    ap = argparse.ArgumentParser(prog='compare', description='Dual-space controller vs baselines under '
                                 'calibration errors (offline loop, on a Dask cluster).')
    ap.add_argument('--scenario', default='line')
    ap.add_argument('--params-file', action='append', default=[], metavar='FILE')
    ap.add_argument('--duration', type=float, default=None)
    ap.add_argument('--grid', choices=sorted(GRIDS), default='default')
    ap.add_argument('--out', default='out/compare')
    add_cluster_options(ap)
    args = ap.parse_args(argv)
    out = Path(args.out)
    t0 = time.perf_counter()
    try:
        jobs = comparison_jobs(args.scenario, args.params_file, args.duration, args.grid)
        out.mkdir(parents=True, exist_ok=True)
        with open_client(args.scheduler, args.processes, args.connect_timeout) as client:
            rows = Runner(client, Progress(describe)).run(jobs)
    except (DscError, OSError) as e:
        print(f'compare: error: {e}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('compare: interrupted', file=sys.stderr)
        return 130
    for r in rows:
        r['reached'] = (not r.get('error')) and bool(r.get('entered_image_region')) and \
            r['image_error_final'] is not None and r['image_error_final'] < REACHED_TOL
    write_csv(out / 'compare.csv', rows)
    table = comparison_table(rows)
    (out / 'compare.md').write_text(f'# Comparison ({args.scenario}, grid {args.grid})\n\n' + table)
    comparison_plot(rows, out / 'compare.png')
    print(table)
    print(f'compare: {len(rows)} runs in {time.perf_counter() - t0:.1f} s -> {out}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(compare_main())
