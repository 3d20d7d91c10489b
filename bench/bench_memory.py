"""Memory of a long realtime run: every process of ``experiment --mode realtime`` sampled while it runs.

Usage::

    .venv/bin/python bench/bench_memory.py [--duration S] [--interval S] [--json FILE] [--out DIR] [--with-report]

Starts ``experiment --scenario line --mode realtime --duration S`` (recording, as a user runs it), samples the
resident memory (VmRSS) of the runner and of each of its children every ``interval`` s while the loop runs,
and prints per process the RSS at the first sample after start-up, the last sample, the largest, and the
growth rate fitted over the run (MiB/hour; a least-squares slope over the samples after the first minute or
the first tenth of the run). Memory bounded by the run's configuration shows as a slope near 0 whatever
``--duration``. The experiment runs with ``--no-report`` (record only: the bag gets the run's meta and its
completeness check) unless ``--with-report``: building the report holds the whole run in memory (the runner
held 788 MB while building the report of a 150 s realtime run, 2026-12-20), which is the part of a long run
that is not yet bounded (README); it is not part of the figure either way.

Every process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the ROS_DOMAIN_ID of this process
(default 228 if unset).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', '228')


def rss_mib(pid: int) -> float | None:
    """Resident memory of a process (MiB), None if it is gone."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def children(pid: int) -> dict[int, str]:
    """Direct children of ``pid``: pid -> a short name (the module they run)."""
    out = subprocess.run(['ps', '-o', 'pid=,args=', '--ppid', str(pid)], capture_output=True, text=True).stdout
    found = {}
    for line in out.splitlines():
        p, _, args = line.strip().partition(' ')
        name = next((a.rsplit('.', 1)[-1] for a in args.split() if a.startswith(('sim_plant.', 'dual_space'))),
                    args.split()[0] if args else '?')
        found[int(p)] = name
    return found


def slope(samples: list[tuple[float, float]]) -> float | None:
    """Least-squares slope (MiB per hour) of (t s, rss MiB) samples."""
    if len(samples) < 3:
        return None
    n = len(samples)
    mt = sum(t for t, _ in samples) / n
    mr = sum(r for _, r in samples) / n
    den = sum((t - mt) ** 2 for t, _ in samples)
    return None if den == 0 else 3600.0 * sum((t - mt) * (r - mr) for t, r in samples) / den


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or '').splitlines()[0])
    ap.add_argument('--duration', type=float, default=600.0, help='realtime seconds to run (README: 3600)')
    ap.add_argument('--interval', type=float, default=10.0, help='seconds between samples')
    ap.add_argument('--out', default=None, help='run directory (default: a temporary one)')
    ap.add_argument('--json', metavar='FILE', help='write the figures as JSON here')
    ap.add_argument('--with-report', action='store_true',
                    help='let the experiment build its report after the loop (default: --no-report, record only)')
    args = ap.parse_args(argv)
    run = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix='bench-memory-'))
    run.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, '-m', 'dual_space_controller.tools.experiment', '--scenario', 'line', '--mode',
           'realtime', '--duration', str(args.duration), '--out', str(run / 'out'), '--bag', str(run / 'bag'),
           '--no-plots', '--accept-incomplete', *([] if args.with_report else ['--no-report'])]
    print(f'bench_memory: {" ".join(cmd[2:])} (ROS_DOMAIN_ID={os.environ["ROS_DOMAIN_ID"]}); logs in {run}')
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=open(run / 'experiment.log', 'wb'), stderr=subprocess.STDOUT)
    series: dict[str, list[tuple[float, float]]] = {}
    started = None
    try:
        while proc.poll() is None:
            time.sleep(args.interval)
            kids = children(proc.pid)
            plant_runs = 'plant_node' in kids.values()
            if started is None and plant_runs:
                started = time.monotonic()
            if started is None:
                continue
            t = time.monotonic() - started
            # the loop is over when the plant has ended (or the duration has passed): what follows is the
            # runner's work on the bag, not the run
            if t > args.duration or not plant_runs:
                break
            for pid, name in [(proc.pid, 'experiment'), *kids.items()]:
                r = rss_mib(pid)
                if r is not None:
                    series.setdefault(name, []).append((t, r))
        proc.wait(timeout=args.duration + 3600)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(60)
    skip = min(60.0, 0.1 * args.duration)
    out: dict[str, Any] = {'duration_s': args.duration, 'interval_s': args.interval, 'exit_status': proc.returncode,
                           'processes': {}}
    print(f'{"process":<16} {"start MiB":>10} {"end MiB":>10} {"max MiB":>10} {"MiB/hour":>10}')
    for name, s in sorted(series.items()):
        fit = [x for x in s if x[0] >= skip]
        d = {'start_mib': s[0][1], 'end_mib': s[-1][1], 'max_mib': max(r for _, r in s),
             'growth_mib_per_hour': slope(fit), 'samples': len(s),
             'series': [[round(t, 1), round(r, 2)] for t, r in s]}
        out['processes'][name] = d
        g = d['growth_mib_per_hour']
        print(f'{name:<16} {d["start_mib"]:10.1f} {d["end_mib"]:10.1f} {d["max_mib"]:10.1f} '
              f'{"n/a" if g is None else f"{g:10.2f}":>10}')
    print(f'bench_memory: experiment exit status {proc.returncode} (its log: {run / "experiment.log"})')
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
