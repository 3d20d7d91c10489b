"""Many offline runs at once: the baseline comparison under calibration errors, and tuning sweeps.

Both commands run the offline closed loop (``offline.run_offline``) for a list of parameter variants in a
process pool (one process per core by default) and tabulate the metrics.

``compare``: the dual-space controller against the baselines (``cartesian_only``, ``image_only``) with the
controller's camera calibration or kinematics wrong by chosen amounts, from a start outside the view and one
inside it::

    compare [--scenario line] [--duration 20] [--out out/compare] [--grid default|small] [--processes N]

``sweep``: a grid or seeded random search over chosen parameters, ranked by a metric under constraints, the
best set written as a ROS 2 parameter file::

    sweep --set gains.k_p=30,50,80 --set gains.alpha_x=0.1:0.3:3 [--random N --seed S]
          [--params-file F ...] [--scenario line] [--metric image_error_rms_last_2s]
          [--constraint tau_peak_max<10 ...] [--out out/sweep]
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dual_space_controller.core.errors import ConfigError, DscError
from dual_space_controller.core.params import write_param_file

# ---------------------------------------------------------------------------------------------------------
# running many variants


@dataclass(frozen=True)
class Job:
    """One offline run: a scenario, extra parameter files and overrides ``{node: {param: value}}``."""

    label: dict[str, Any]
    scenario: str
    files: tuple[str, ...] = ()
    overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    duration: float | None = None


def run_job(job: Job) -> dict[str, Any]:
    """Run one job; a ConfigError is an outcome (``error``), not a crash."""
    from dual_space_controller.tools.offline import run_offline
    from dual_space_controller.tools.scenario import load_scenario

    row: dict[str, Any] = dict(job.label)
    try:
        res = run_offline(load_scenario(job.scenario, job.files, job.overrides), job.duration)
    except (ConfigError, DscError, ValueError) as e:
        row['error'] = str(e)
        return row
    m = res.metrics
    row.update({k: m[k] for k in ('t_v', 't_r', 'image_error_rms_last_2s', 'image_error_max_last_2s',
                                  'image_error_final', 'tau_jump_max', 'v_max_rise', 'entered_image_region',
                                  'reached_cartesian_region')})
    row['tau_peak_max'] = max(m['tau_peak'])
    row['tau_peak'] = m['tau_peak']
    row['error'] = ''
    return row


def run_jobs(jobs: Sequence[Job], processes: int | None = None,
             progress: Callable[[int, int, dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run jobs in a process pool (``processes`` default: the number of cores), results in job order."""
    n = processes or os.cpu_count() or 1
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    if n <= 1 or len(jobs) <= 1:
        for i, j in enumerate(jobs):
            results[i] = run_job(j)
            if progress:
                progress(i + 1, len(jobs), results[i] or {})
        return [r for r in results if r is not None]
    ctx = mp.get_context('spawn')   # no fork of a process that may hold pinocchio/numpy thread state
    with ctx.Pool(n) as pool:
        for done, (i, row) in enumerate(pool.imap_unordered(_indexed, list(enumerate(jobs))), start=1):
            results[i] = row
            if progress:
                progress(done, len(jobs), row)
    return [r for r in results if r is not None]


def _indexed(item: tuple[int, Job]) -> tuple[int, dict[str, Any]]:
    return item[0], run_job(item[1])


def print_progress(done: int, total: int, row: Mapping[str, Any]) -> None:
    """One line per finished run on stderr."""
    label = ' '.join(f'{k}={v}' for k, v in row.items() if k in _LABEL_KEYS or k.startswith('p:'))
    res = row.get('error') or f"rms={row.get('image_error_rms_last_2s', float('nan')):.3g} V"
    print(f'[{done}/{total}] {label}: {res}', file=sys.stderr, flush=True)


_LABEL_KEYS = ('controller', 'start', 'error_kind', 'error_amount')


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Rows (dicts) as CSV, columns in first-seen order."""
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    with open(path, 'w', newline='') as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(v) for k, v in r.items()})


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f'{v:.6g}'
    if isinstance(v, list):
        return ' '.join(_fmt(x) for x in v)
    return v


# ---------------------------------------------------------------------------------------------------------
# compare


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


def compare_main(argv: list[str] | None = None) -> int:
    """Entry point of ``compare``."""
    ap = argparse.ArgumentParser(prog='compare', description='Dual-space controller vs baselines under '
                                 'calibration errors (offline loop).')
    ap.add_argument('--scenario', default='line')
    ap.add_argument('--params-file', action='append', default=[], metavar='FILE')
    ap.add_argument('--duration', type=float, default=None)
    ap.add_argument('--grid', choices=sorted(GRIDS), default='default')
    ap.add_argument('--processes', type=int, default=None)
    ap.add_argument('--out', default='out/compare')
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        jobs = comparison_jobs(args.scenario, args.params_file, args.duration, args.grid)
        t0 = time.perf_counter()
        rows = run_jobs(jobs, args.processes, print_progress)
    except (DscError, OSError) as e:
        print(f'compare: error: {e}', file=sys.stderr)
        return 1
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


# ---------------------------------------------------------------------------------------------------------
# sweep


def parse_values(spec: str) -> list[Any]:
    """``a,b,c`` (a list) or ``lo:hi:n`` (n evenly spaced values); numbers become floats, else strings."""
    if ':' in spec and ',' not in spec:
        parts = spec.split(':')
        if len(parts) != 3:
            raise DscError(f'range {spec!r} must be lo:hi:n')
        lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
        if n < 1:
            raise DscError(f'range {spec!r}: n must be >= 1')
        return [float(x) for x in np.linspace(lo, hi, n)]
    out: list[Any] = []
    for tok in spec.split(','):
        tok = tok.strip()
        try:
            out.append(float(tok))
        except ValueError:
            out.append(tok)
    return out


def parse_set(items: Iterable[str]) -> dict[str, list[Any]]:
    """``--set name=values`` options -> {name: values}; names are controller parameters."""
    out: dict[str, list[Any]] = {}
    for it in items:
        if '=' not in it:
            raise DscError(f'--set {it!r} must be NAME=VALUES')
        name, vals = it.split('=', 1)
        out[name.strip()] = parse_values(vals)
    return out


_OPS: dict[str, Callable[[float, float], bool]] = {
    '<=': lambda a, b: a <= b, '>=': lambda a, b: a >= b, '<': lambda a, b: a < b, '>': lambda a, b: a > b}


def parse_constraint(c: str) -> tuple[str, str, float]:
    """``metric<value`` (also <=, >, >=)."""
    for op in ('<=', '>=', '<', '>'):
        if op in c:
            k, v = c.split(op, 1)
            return k.strip(), op, float(v)
    raise DscError(f'constraint {c!r} must be METRIC<VALUE (or <=, >, >=)')


def sweep_points(space: Mapping[str, Sequence[Any]], random_n: int | None, seed: int) -> list[dict[str, Any]]:
    """The grid (all combinations) or ``random_n`` seeded random picks from the value lists."""
    names = list(space)
    if random_n is None:
        return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*(space[n] for n in names))]
    rng = np.random.default_rng(seed)
    return [{n: space[n][int(rng.integers(len(space[n])))] for n in names} for _ in range(random_n)]


def _as_param_value(name: str, value: Any) -> Any:
    """A swept scalar for an array parameter (e.g. gains.K_v) applies to every element."""
    from dual_space_controller.core.config import CONTROLLER_PARAMS

    spec = CONTROLLER_PARAMS.specs.get(name)
    if spec is None:
        raise ConfigError(name, value, 'unknown parameter of node controller')
    if spec.type.endswith('_array') and not isinstance(value, list):
        n = len(spec.default) if spec.default else 1
        return [value] * n
    if spec.type == 'integer':
        return int(value)
    return value


def sweep_main(argv: list[str] | None = None) -> int:
    """Entry point of ``sweep``."""
    ap = argparse.ArgumentParser(prog='sweep', description='Tuning sweep of controller parameters over the '
                                 'offline loop, ranked by a metric under constraints.')
    ap.add_argument('--scenario', default='line')
    ap.add_argument('--params-file', action='append', default=[], metavar='FILE',
                    help='base parameter files (after the scenario)')
    ap.add_argument('--set', action='append', default=[], metavar='NAME=VALUES', required=True,
                    help='controller parameter and its values: a,b,c or lo:hi:n (repeatable)')
    ap.add_argument('--random', type=int, default=None, metavar='N', help='N seeded random picks, not the grid')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--metric', default='image_error_rms_last_2s', help='metric to minimise')
    ap.add_argument('--constraint', action='append', default=[], metavar='METRIC<VALUE')
    ap.add_argument('--duration', type=float, default=None)
    ap.add_argument('--processes', type=int, default=None)
    ap.add_argument('--out', default='out/sweep')
    args = ap.parse_args(argv)
    out = Path(args.out)
    try:
        space = parse_set(args.set)
        constraints = [parse_constraint(c) for c in args.constraint]
        points = sweep_points(space, args.random, args.seed)
        jobs = []
        for i, p in enumerate(points):
            ctrl = {k: _as_param_value(k, v) for k, v in p.items()}
            jobs.append(Job(label={'run': i, **{f'p:{k}': v for k, v in p.items()}}, scenario=args.scenario,
                            files=tuple(args.params_file), duration=args.duration,
                            overrides={'controller': ctrl}))
        out.mkdir(parents=True, exist_ok=True)
        rows = run_jobs(jobs, args.processes, print_progress)
    except (DscError, OSError) as e:
        print(f'sweep: error: {e}', file=sys.stderr)
        return 1
    for r in rows:
        ok = not r.get('error') and r.get(args.metric) is not None
        for k, op, v in constraints:
            x = r.get(k)
            ok = ok and x is not None and _OPS[op](float(x), v)
        r['feasible'] = ok
    ranked = sorted(rows, key=lambda r: (not r['feasible'], r.get(args.metric) if r.get(args.metric)
                                         is not None else math.inf))
    for rank, r in enumerate(ranked, start=1):
        r['rank'] = rank
    write_csv(out / 'sweep.csv', ranked)
    best = ranked[0] if ranked and ranked[0]['feasible'] else None
    if best is None:
        print('sweep: no run satisfies the constraints; see sweep.csv', file=sys.stderr)
        return 1
    params = {k[2:]: _as_param_value(k[2:], v) for k, v in best.items() if k.startswith('p:')}
    write_param_file(out / 'best.yaml', {'controller': params})
    print(f"sweep: {len(rows)} runs; best (run {best['run']}): "
          + ', '.join(f'{k} = {v}' for k, v in params.items())
          + f" -> {args.metric} = {best[args.metric]:.4g}; wrote {out / 'best.yaml'}")
    return 0
