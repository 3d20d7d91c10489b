"""``simulate``: run the paper's experiments in the offline closed loop and write a report.

    simulate --scenario line|ellipse|FILE.yaml [--params-file FILE ...] [--duration S] [--out DIR]

Parameter files are ROS 2 parameter files (the nodes' own format); later files override earlier ones. Writes
``DIR/metrics.json``, ``DIR/timeseries.csv``, ``DIR/meta.json``, the plots and ``DIR/summary.md``. Exit status
0 on success, 1 on any error (the reason on stderr), 2 on bad usage.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from dual_space_controller.core.errors import DscError
from dual_space_controller.tools.offline import run_offline
from dual_space_controller.tools.report import write_report
from dual_space_controller.tools.scenario import load_scenario


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``simulate``."""
    ap = argparse.ArgumentParser(prog='simulate', description='Offline closed-loop run of the dual-space '
                                 'controller on the simulated SCARA and PSD camera, with a report.')
    ap.add_argument('--scenario', default='line', help="'line', 'ellipse' or a scenario YAML file")
    ap.add_argument('--params-file', action='append', default=[], metavar='FILE',
                    help='ROS 2 parameter file applied after the scenario (repeatable; later wins)')
    ap.add_argument('--duration', type=float, default=None, help='simulated seconds (default: the scenario)')
    ap.add_argument('--out', default=None, help='output directory (default: out/<scenario>)')
    ap.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``simulate`` executable."""
    args = build_parser().parse_args(argv)
    try:
        for f in args.params_file:
            if not Path(f).is_file():
                raise DscError(f'--params-file {f}: no such file')
        overrides = {'controller': {}} if args.duration is None else \
            {'experiment': {'duration': args.duration}}
        scn = load_scenario(args.scenario, args.params_file, overrides)
        out = Path(args.out) if args.out else Path('out') / scn.name
        t0 = time.perf_counter()
        res = run_offline(scn)
        wall = time.perf_counter() - t0
        res.metrics['wall_time_s'] = wall
        res.metrics['steps_per_second'] = res.metrics['steps'] / wall
        paths = write_report(out, res.table, res.metrics, res.meta, plots=not args.no_plots)
    except (DscError, ValueError, OSError) as e:
        print(f'simulate: error: {e}', file=sys.stderr)
        return 1
    m = res.metrics
    print(f"simulate: {scn.name}: t_v = {m['t_v']} s, t_r = {m['t_r']} s, image error RMS (last 2 s) = "
          f"{m['image_error_rms_last_2s']:.3e} V, peak torque = {[round(x, 3) for x in m['tau_peak']]} N m, "
          f"{m['steps_per_second']:.0f} steps/s -> {paths['metrics'].parent}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
