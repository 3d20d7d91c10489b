"""The README's main job: the paper's two experiments on the ROS 2 graph, recorded and checked offline.

    scripts/dev.sh experiment [--out DIR] [--duration S] [--bags DIR] [--hosts netns]

For the line and the ellipse scenario: ``experiment --mode lockstep`` (the controller and the simulated
hardware, plant and camera, as two processes, the recorder in the controller's, every topic recorded to
``BAGS/<scenario>-lockstep-<timestamp>/``, the report computed from the bag) into ``DIR/<scenario>-lockstep``,
then ``simulate`` (the offline loop) into ``DIR/<scenario>``; writes ``DIR/summary.md`` with both runs' figures
and the largest difference between the lockstep ROS run and the offline run over every time-series column (0.0:
identical). ``--hosts netns``: the lockstep runs across hosts
(plant and camera, controller, recorder each in a network namespace of the run: ``experiment --hosts netns``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from dual_space_controller.tools import experiment, simulate
from dual_space_controller.tools.report import read_timeseries_csv


def max_abs_difference(a: Path, b: Path) -> tuple[float, int]:
    """Largest |a - b| over the common columns of two timeseries.csv files (NaN where both are NaN: 0)."""
    ta, tb = read_timeseries_csv(a), read_timeseries_csv(b)
    n = min(ta['t'].shape[0], tb['t'].shape[0])
    worst = 0.0
    for c in ta:
        if c not in tb:
            continue
        x, y = ta[c][:n], tb[c][:n]
        both_nan = np.isnan(x) & np.isnan(y)
        d = np.where(both_nan, 0.0, np.abs(x - y))
        worst = max(worst, float(np.nanmax(np.where(np.isnan(d), np.inf, d))))
    return worst, n


def main(argv: list[str] | None = None) -> int:
    """Run both scenarios on the graph and offline; exit non-zero if any run fails."""
    ap = argparse.ArgumentParser(prog='main job')
    ap.add_argument('--out', default='out', help='output directory (default: out)')
    ap.add_argument('--bags', default='bags', help='where the recordings go (default: bags)')
    ap.add_argument('--duration', type=float, default=None, help='simulated seconds per run')
    ap.add_argument('--hosts', choices=('local', 'netns'), default='local',
                    help='netns: the ROS runs across hosts (network namespaces, veth links; see README)')
    args = ap.parse_args(argv)
    out = Path(args.out)
    extra = ['--duration', str(args.duration)] if args.duration else []
    hosts = ['--hosts', args.hosts] if args.hosts != 'local' else []
    stamp = time.strftime('%Y%m%d-%H%M%S')
    rows = []
    for scenario in ('line', 'ellipse'):
        ros_dir, off_dir = out / f'{scenario}-lockstep', out / scenario
        bag = Path(args.bags) / f'{scenario}-lockstep-{stamp}'
        rc = experiment.main(['--scenario', scenario, '--mode', 'lockstep', '--out', str(ros_dir),
                              '--bag', str(bag), *extra, *hosts])
        if rc != 0:
            return rc
        rc = simulate.main(['--scenario', scenario, '--out', str(off_dir), *extra])
        if rc != 0:
            return rc
        diff, n = max_abs_difference(ros_dir / 'timeseries.csv', off_dir / 'timeseries.csv')
        rows.append((scenario, json.loads((ros_dir / 'metrics.json').read_text()),
                     json.loads((off_dir / 'metrics.json').read_text()), diff, n, bag))
    lines = ['# Reach then see: the two experiments', '',
             'Lockstep ROS 2 graph (the controller and sim_hardware processes, recorded; metrics from the bag) and '
             'the offline loop.'
             + (' The ROS runs across hosts: plant and camera, controller, recorder each in a network namespace '
                'of the run, DDS over veth links.' if hosts else ''), '',
             '| scenario | t_v (s) | t_r (s) | image error RMS last 2 s (V) | max last 2 s (V) | peak torque (N m) '
             '| largest torque step (N m) | largest V rise | ROS vs offline: max abs diff | bag |',
             '|---|---|---|---|---|---|---|---|---|---|']
    for name, m, _off, diff, n, bag in rows:
        lines.append(f"| {name} | {m['t_v']} | {m['t_r']} | {m['image_error_rms_last_2s']:.3e} | "
                     f"{m['image_error_max_last_2s']:.3e} | {[round(x, 3) for x in m['tau_peak']]} | "
                     f"{m['tau_jump_max']:.3f} | {m['v_max_rise']:.2e} | {diff:.3g} over {n} steps | {bag} |")
    lines += ['', '| scenario | lockstep ROS steps/s | offline steps/s |', '|---|---|---|']
    lines += [f"| {name} | {m['steps_per_second']:.0f} | {off['steps_per_second']:.0f} |"
              for name, m, off, *_ in rows]
    (out / 'summary.md').write_text('\n'.join(lines) + '\n')
    print('\n'.join(lines))
    return 0 if all(r[3] == 0.0 for r in rows) else 1


if __name__ == '__main__':
    sys.exit(main())
