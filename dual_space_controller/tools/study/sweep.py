"""``sweep``: a tuning study of controller parameters over the offline loop, on the Dask cluster.

A grid, seeded random picks or an Optuna TPE search over ``--set`` parameters, ranked by a metric under
constraints; the best feasible set is written as a ROS 2 parameter file::

    sweep --set gains.k_p=30,50,80 --set gains.alpha_x=0.1:0.3:3 [--search grid|random|tpe] [--trials N]
          [--seed S] [--params-file F ...] [--scenario line] [--metric image_error_rms_last_2s]
          [--constraint tau_peak_max<10 ...] [--out out/sweep] [--scheduler ADDRESS | --processes N]
          [--storage URL] [--study NAME] [--startup N] [--parallel P]

Writes ``sweep.csv`` (parameters, metrics, feasibility, rank; the same wherever the runs executed) and
``best.yaml``; a TPE search also keeps its study in ``--storage`` (default ``study.db`` in ``--out``).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from dual_space_controller.core.errors import DscError
from dual_space_controller.core.params import write_param_file
from dual_space_controller.tools.study.cluster import Progress, Runner, StudyError, add_cluster_options, open_client
from dual_space_controller.tools.study.runs import ROW_METRICS, Job, label_text, write_csv
from dual_space_controller.tools.study.space import as_param_value, parse_constraint, parse_set, rank, sweep_points

#: metrics a sweep can minimise (numbers; ``t_v``/``t_r`` are missing for a run that never got there)
MINIMISABLE = ('image_error_rms_last_2s', 'image_error_max_last_2s', 'image_error_final', 'tau_jump_max',
               'v_max_rise', 'tau_peak_max', 't_v', 't_r')
#: what a constraint may test (booleans count as 0 / 1)
CONSTRAINABLE = (*ROW_METRICS, 'tau_peak_max')


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``sweep``."""
    ap = argparse.ArgumentParser(prog='sweep', description='Tuning sweep of controller parameters over the '
                                 'offline loop (on a Dask cluster), ranked by a metric under constraints.')
    ap.add_argument('--scenario', default='line')
    ap.add_argument('--params-file', action='append', default=[], metavar='FILE',
                    help='base parameter files (after the scenario)')
    ap.add_argument('--set', action='append', default=[], metavar='NAME=VALUES', required=True,
                    help='controller parameter and its values: a,b,c or lo:hi:n; lo:hi or lo:hi:log (an '
                    'interval, for random and tpe) (repeatable)')
    ap.add_argument('--search', choices=('grid', 'random', 'tpe'), default=None,
                    help='grid (default), seeded random picks, or an Optuna TPE search')
    ap.add_argument('--trials', type=int, default=None, metavar='N',
                    help='random: N picks; tpe: N finished trials in the study (a resumed study runs the rest)')
    ap.add_argument('--random', type=int, default=None, metavar='N', help='same as --search random --trials N')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--metric', default='image_error_rms_last_2s', choices=MINIMISABLE, help='metric to minimise')
    ap.add_argument('--constraint', action='append', default=[], metavar='METRIC<VALUE')
    ap.add_argument('--duration', type=float, default=None, help='simulated seconds per run (default: scenario)')
    ap.add_argument('--out', default='out/sweep')
    add_cluster_options(ap)
    t = ap.add_argument_group('TPE search (Optuna)')
    t.add_argument('--storage', default=None, metavar='URL',
                   help='Optuna storage (SQLAlchemy URL); default sqlite:///OUT/study.db')
    t.add_argument('--study', default='sweep', metavar='NAME', help='study name in the storage (default sweep)')
    t.add_argument('--startup', type=int, default=10, metavar='N',
                   help='random trials before TPE models the results (default 10)')
    t.add_argument('--parallel', type=int, default=None, metavar='P',
                   help='trials in flight (default: the worker threads when the search starts)')
    return ap


def _search(args: argparse.Namespace) -> tuple[str, int | None]:
    search = args.search or ('random' if args.random is not None else 'grid')
    if args.random is not None and args.search not in (None, 'random'):
        raise StudyError(f'--random goes with --search random, not --search {args.search}')
    if args.random is not None and args.trials is not None and args.random != args.trials:
        raise StudyError('--random N and --trials N disagree')
    n = args.trials if args.trials is not None else args.random
    if search in ('random', 'tpe') and n is None:
        raise StudyError(f'--search {search} needs --trials N')
    if search == 'grid' and n is not None:
        raise StudyError('--trials applies to --search random or tpe; the grid runs every combination')
    if n is not None and n < 1:
        raise StudyError(f'--trials {n}: must be >= 1')
    if search != 'tpe':
        for opt in ('storage', 'parallel'):
            if getattr(args, opt) is not None:
                raise StudyError(f'--{opt} applies to --search tpe')
    return search, n


def sweep_main(argv: list[str] | None = None) -> int:
    """Entry point of ``sweep``."""
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    try:
        return _sweep(args, out)
    except (DscError, OSError) as e:
        print(f'sweep: error: {e}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('sweep: interrupted' + (f' (resume with the same command; the study is in {args.storage or out})'
                                      if args.search == 'tpe' else ''), file=sys.stderr)
        return 130


def _sweep(args: argparse.Namespace, out: Path) -> int:
    import dual_space_controller.tools.study.search as tpe  # here: optuna is imported only for --search tpe

    search, n = _search(args)
    space = parse_set(args.set)
    constraints = [parse_constraint(c) for c in args.constraint]
    for k, _, _ in constraints:
        if k not in CONSTRAINABLE:
            raise StudyError(f'--constraint {k!r}: unknown metric (one of {", ".join(CONSTRAINABLE)})')
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise StudyError(f'--duration {args.duration}: must be > 0 (s)')

    def make_job(run: int, point: Mapping[str, Any]) -> Job:
        return Job(label={'run': run, **{f'p:{k}': v for k, v in point.items()}}, scenario=args.scenario,
                   files=tuple(args.params_file), duration=args.duration,
                   overrides={'controller': {k: as_param_value(k, v) for k, v in point.items()}})

    def describe(row: Mapping[str, Any]) -> str:
        v = row.get(args.metric)
        return f"{label_text(row)}: {row.get('error') or (f'{args.metric} = {v:.4g}' if v is not None else 'n/a')}"

    progress = Progress(describe)
    out.mkdir(parents=True, exist_ok=True)
    if search == 'tpe':
        url = args.storage or tpe.default_storage(out)
        storage = tpe.open_storage(url, args.connect_timeout)   # before the cluster: a bad URL fails fast
        definition = {'scenario': args.scenario, 'params_files': list(args.params_file), 'set': list(args.set),
                      'metric': args.metric, 'constraints': list(args.constraint), 'duration': args.duration}
        study = tpe.prepare_study(storage, args.study, definition, seed=args.seed, startup=args.startup,
                                  progress=progress)
        with open_client(args.scheduler, args.processes, args.connect_timeout) as client:
            rows = tpe.run_tpe(Runner(client, progress), study, space, make_job, trials=n or 0,
                               parallel=args.parallel, metric=args.metric, constraints=constraints,
                               progress=progress)
        where = f'; study {args.study!r} in {tpe.shown_url(url)}'
    else:
        points = sweep_points(space, n if search == 'random' else None, args.seed)
        jobs = [make_job(i, p) for i, p in enumerate(points)]
        with open_client(args.scheduler, args.processes, args.connect_timeout) as client:
            rows = Runner(client, progress).run(jobs)
        where = ''
    ranked = rank(rows, args.metric, constraints)
    write_csv(out / 'sweep.csv', ranked)
    best = ranked[0] if ranked and ranked[0]['feasible'] else None
    if best is None:
        print(f'sweep: no run satisfies the constraints; see {out / "sweep.csv"}', file=sys.stderr)
        return 1
    params = {k[2:]: as_param_value(k[2:], v) for k, v in best.items() if k.startswith('p:')}
    write_param_file(out / 'best.yaml', {'controller': params})
    print(f"sweep: {len(rows)} runs{where}; best (run {best['run']}): "
          + ', '.join(f'{k} = {v}' for k, v in params.items())
          + f" -> {args.metric} = {best[args.metric]:.4g}; wrote {out / 'best.yaml'}")
    return 0


if __name__ == '__main__':
    sys.exit(sweep_main())
