"""State-to-command latency across hosts (network namespaces, veth) beside loopback, measured side by side.

Usage::

    .venv/bin/python bench/bench_hosts.py [--pairs N] [--duration S] [--netem SPEC] [--json FILE]

Runs ``experiment --scenario line --mode realtime --no-record`` (three node processes, SCHED_FIFO as
``experiment`` lays them out) in turns: on loopback, across hosts (``--hosts netns``: plant and camera, the
controller and the collector in three namespaces joined by veth links through a bridge), and across hosts with
``--netem SPEC`` on the controller's link (default ``delay 1ms``; ``--netem ''`` skips it), ``--pairs`` times
(default 2), and prints per configuration the median over its runs of the plant's state-to-command latency
median and p99 (the plant publishing state k to the command answering it arriving in the plant), the share of
deadlines without a fresh command, and the image error RMS of the last 2 s. The machine is shared and noisy:
the runs alternate so each configuration sees the same load; compare within one run of this script.

Skips the runs across hosts (with the reason) where network namespaces are not permitted. Every ROS 2 process
outside the namespaces runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', '228')
os.environ.setdefault('ROS_LOG_DIR', tempfile.mkdtemp(prefix='bench-hosts-log-'))
if sys.prefix not in os.environ.get('AMENT_PREFIX_PATH', '').split(':'):
    os.environ['AMENT_PREFIX_PATH'] = ':'.join(p for p in (sys.prefix, os.environ.get('AMENT_PREFIX_PATH')) if p)

from dual_space_controller.tools import experiment  # noqa: E402
from dual_space_controller.tools.hosts import netns_unavailable  # noqa: E402


def _run(out: Path, duration: float, extra: list[str]) -> dict[str, Any] | None:
    argv = ['--scenario', 'line', '--mode', 'realtime', '--duration', str(duration), '--no-record', '--no-plots',
            '--out', str(out), *extra]
    rc = experiment.main(argv)
    if rc != 0:
        print(f'  experiment {" ".join(extra) or "(loopback)"} failed ({rc}): see above')
        return None
    m: dict[str, Any] = json.loads((out / 'metrics.json').read_text())
    loop = m['plant_loop']
    print(f"  run {' '.join(extra) or '(loopback)'}: latency median {loop['latency_median_ms']:.3f} ms, p99 "
          f"{loop['latency_p99_ms']:.2f} ms, t_r {m['t_r']} s, image error RMS (last 2 s) "
          f"{m['image_error_rms_last_2s']:.2e} V", flush=True)
    return m


def main() -> int:
    """Run the configurations in turns; print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--pairs', type=int, default=2, help='runs per configuration (default 2)')
    ap.add_argument('--duration', type=float, default=5.0, help='seconds per run (default 5)')
    ap.add_argument('--netem', default='delay 1ms', help="the third configuration's link fault ('': none)")
    ap.add_argument('--json', default=None, help='write the figures here')
    args = ap.parse_args()
    configs: list[tuple[str, list[str]]] = [('loopback', [])]
    why = netns_unavailable()
    if why is None:
        configs.append(('across hosts (veth)', ['--hosts', 'netns']))
        if args.netem:
            configs.append((f'across hosts, netem "{args.netem}"', ['--hosts', 'netns', '--netem', args.netem]))
    else:
        print(f'bench_hosts: runs across hosts skipped: network namespaces not permitted here: {why}')
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name, _ in configs}
    with tempfile.TemporaryDirectory(prefix='bench-hosts-') as tmp:
        for k in range(args.pairs):
            for i, (name, extra) in enumerate(configs):
                m = _run(Path(tmp) / f'{k}-{i}', args.duration, extra)
                if m is not None:
                    runs[name].append(m)
    rows = []
    print('| configuration | runs | state-to-command latency median (ms) | p99 (ms) | deadlines without a fresh '
          'command | image error RMS, last 2 s (V) |')
    print('|---|---|---|---|---|---|')
    for name, ms in runs.items():
        if not ms:
            print(f'| {name} | 0 | n/a | n/a | n/a | n/a |')
            continue
        loop = [m['plant_loop'] for m in ms]
        row = {'configuration': name, 'runs': len(ms),
               'latency_median_ms': statistics.median(x['latency_median_ms'] for x in loop),
               'latency_p99_ms': statistics.median(x['latency_p99_ms'] for x in loop),
               'missing_command_share': statistics.median(x['missing_command_share'] for x in loop),
               'image_error_rms_last_2s': statistics.median(m['image_error_rms_last_2s'] for m in ms)}
        rows.append(row)
        print(f"| {name} | {len(ms)} | {row['latency_median_ms']:.3f} | {row['latency_p99_ms']:.2f} | "
              f"{100 * row['missing_command_share']:.1f} % | {row['image_error_rms_last_2s']:.2e} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0 if all(runs.values()) else 1


if __name__ == '__main__':
    sys.exit(main())
