"""What ran instead: a scheduler trace of the machine beside a realtime run's late periods and late answers.

Usage::

    .venv/bin/python bench/trace_realtime.py [--duration S] [--skip S] [--trace S] [--json FILE] [--out DIR]

Starts ``experiment --scenario line --mode realtime --duration S`` (recording, ``--no-report``), and from
``--skip`` s after its start records every context switch on every CPU for ``--trace`` s (``perf record -e
sched:sched_switch -k CLOCK_MONOTONIC -a``; needs ``perf`` and root or ``kernel.perf_event_paranoid`` <= -1). The
plant lists its late periods (the deadline's action later than 0.2 ms) and its late answers (state to command
longer than 0.7 ms) with their monotonic times (its stats file, ``events``: ``ros/realtime.LoopStats``). For each
event inside the trace the script sums, per task, the time it ran on the CPU that mattered -- the plant's for a
late period (from the deadline to the action), the controller's for a late answer (from the state's publication
to the command's arrival) -- and prints per task in how many events it ran at least 50 us, and for how long in all; and
for each thread of our processes how often it ran in the trace and how long a run took (its cost to the CPU a
wake, e.g. a CPU guard's pass).
Tasks are named by process (``plant``, ``controller``, ``camera``, ``recorder``, ``runner``; a CPU guard by
whose it is, ``guard(plant)``) and thread, other processes by their thread name. What the tables showed on
2026-12-21: README, realtime.

Every process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the ROS_DOMAIN_ID of this process (default
229 if unset).
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', '229')

#: Our processes, by a part of their command line.
ROLES = (('cpu_guard', 'guard'), ('plant_node', 'plant'), ('sim_hardware', 'plant'), ('camera_node', 'camera'),
         ('controller_recorder', 'controller'), ('controller_node', 'controller'), ('recorder_node', 'recorder'),
         ('tools.experiment', 'runner'))
#: A task counts in an event when it ran at least this long inside it (s).
MIN_RUN = 50e-6

_SWITCH = re.compile(r'\s*(?P<comm>.+?)\s+(?P<tid>\d+)\s+\[(?P<cpu>\d+)\]\s+(?P<t>\d+\.\d+):\s+sched:sched_switch:'
                     r'.*?next_comm=(?P<ncomm>.+?) next_pid=(?P<npid>\d+) next_prio=')


def parse_switches(text: str) -> dict[int, list[tuple[float, float, int, str]]]:
    """``perf script`` text of sched_switch events -> per CPU the segments (start s, end s, tid, thread name)."""
    last: dict[int, tuple[float, int, str]] = {}
    out: dict[int, list[tuple[float, float, int, str]]] = {}
    for line in text.splitlines():
        m = _SWITCH.match(line)
        if m is None:
            continue
        cpu, t = int(m['cpu']), float(m['t'])
        if cpu in last:
            t0, tid, comm = last[cpu]
            out.setdefault(cpu, []).append((t0, t, tid, comm))
        last[cpu] = (t, int(m['npid']), m['ncomm'])
    return out


def attribute(per_cpu: list[list[tuple[float, float, int, str]]], windows: list[tuple[float, float]],
              name_of: Any) -> tuple[Counter[str], dict[str, float], int]:
    """Per task (``name_of(tid, comm)``; None: not counted, e.g. idle), over the CPUs' segment lists (each sorted,
    as :func:`parse_switches` makes them): in how many windows it ran >= MIN_RUN, and its total time (s) inside
    them; and how many windows the trace covers."""
    events: Counter[str] = Counter()
    total: defaultdict[str, float] = defaultdict(float)
    covered = 0
    per_cpu = [segs for segs in per_cpu if segs]
    starts = [[s[0] for s in segs] for segs in per_cpu]
    for a, b in windows:
        if not per_cpu or any(a < segs[0][0] or b > segs[-1][1] for segs in per_cpu):
            continue
        covered += 1
        ran: defaultdict[str, float] = defaultdict(float)
        for segs, st in zip(per_cpu, starts, strict=True):
            i = bisect.bisect_left(st, b) - 1          # the last segment that starts before the window ends
            while i >= 0 and segs[i][1] > a:
                s0, s1, tid, comm = segs[i]
                if (name := name_of(tid, comm)) is not None:
                    ran[name] += min(s1, b) - max(s0, a)
                i -= 1
        for name, d in ran.items():
            total[name] += d
            events[name] += d >= MIN_RUN
    return events, dict(total), covered


def _cmdline(pid: str) -> str:
    return Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode(errors='replace')


def _role(cmd: str) -> str | None:
    role = next((r for part, r in ROLES if part in cmd), None)
    if role == 'guard':              # a CPU guard: whose (python -m ...cpu_guard PID BUDGET WINDOW PRIORITY)
        with contextlib.suppress(OSError, IndexError):
            role = f"guard({_role(_cmdline(cmd.split('cpu_guard ', 1)[1].split()[0])) or '?'})"
    return role


def _generic(comm: str) -> str:
    """A thread's name with its numbers as ``#`` (``dds.asyn.1234`` and ``dds.asyn.99`` are one kind)."""
    return re.sub(r'[0-9]+', '#', comm)


def thread_names() -> dict[int, str]:
    """Every thread of the machine now: tid -> 'role:thread' for our processes, else the thread's name."""
    out: dict[int, str] = {}
    for pid in filter(str.isdigit, os.listdir('/proc')):
        try:
            cmd = _cmdline(pid)
            tids = os.listdir(f'/proc/{pid}/task')
        except OSError:
            continue
        role = _role(cmd)
        for tid in tids:
            try:
                comm = Path(f'/proc/{pid}/task/{tid}/comm').read_text().strip()
            except OSError:
                continue
            out[int(tid)] = f'{role}:{_generic(comm)}' if role else _generic(comm)
    return out


def _table(title: str, n: int, covered: int, events: Counter[str], total: dict[str, float]) -> list[str]:
    lines = [f'{title}: {n} listed, {covered} inside the trace']
    for name, count in events.most_common(12):
        lines.append(f'  {name:32s} ran >= 50 us in {count:4d} of them, {1e3 * total[name]:8.2f} ms in all')
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--duration', type=float, default=10.0, help='the realtime run (s, default 10)')
    ap.add_argument('--skip', type=float, default=6.0, help='start of the trace after the start (s, default 6)')
    ap.add_argument('--trace', type=float, default=4.0, help='length of the trace (s, default 4)')
    ap.add_argument('--json', metavar='FILE', help='write the tables as JSON')
    ap.add_argument('--out', metavar='DIR', help='the run directory (default: a temporary one)')
    args = ap.parse_args(argv)
    if shutil.which('perf') is None:
        print('trace_realtime: error: perf is not installed (linux-tools / linux-perf)', file=sys.stderr)
        return 2
    run = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix='dsc-trace-'))
    run.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, '-m', 'dual_space_controller.tools.experiment', '--scenario', 'line', '--mode',
           'realtime', '--duration', repr(args.duration), '--out', str(run / 'run'), '--bag', str(run / 'bag'),
           '--no-plots', '--no-report', '--accept-incomplete']
    with open(run / 'experiment.log', 'wb') as log:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        try:
            time.sleep(args.skip)
            names = thread_names()
            perf = subprocess.run(['perf', 'record', '-q', '-e', 'sched:sched_switch', '-k', 'CLOCK_MONOTONIC', '-a',
                                   '-o', str(run / 'perf.data'), '--', 'sleep', repr(args.trace)],
                                  capture_output=True, text=True)
            names |= thread_names()
        finally:
            status = proc.wait()
    if perf.returncode != 0:
        print(f'trace_realtime: error: perf record failed: {perf.stderr.strip()[-300:]}', file=sys.stderr)
        return 2
    if status != 0:
        print(f'trace_realtime: error: the experiment exited with {status} (see {run / "experiment.log"})',
              file=sys.stderr)
        return 1
    text = subprocess.run(['perf', 'script', '-i', str(run / 'perf.data')], capture_output=True, text=True).stdout
    per_cpu = parse_switches(text)
    plant = json.loads((run / 'run' / 'scara_plant_stats.json').read_text())
    controller = json.loads((run / 'run' / 'controller_stats.json').read_text())
    cpu_plant = (plant['realtime'].get('cpus') or [0])[0]
    cpus_ctl = controller['realtime'].get('cpus') or sorted(per_cpu)

    def name_of(tid: int, comm: str) -> str | None:
        return None if tid == 0 else names.get(tid, _generic(comm))

    ev = plant.get('events', [])
    late = [(d * 1e-9, (d + n) * 1e-9) for kind, _, n, d in ev if kind == 'deadline']
    slow = [(d * 1e-9, (d + n) * 1e-9) for kind, _, n, d in ev if kind == 'answer']
    result: dict[str, Any] = {'periods': plant.get('periods'), 'skipped_periods': plant.get('skipped_periods'),
                              'missing_command_share': plant.get('missing_command_share')}
    lines = [f"plant: {plant.get('periods')} periods, {plant.get('skipped_periods')} skipped, missing commands "
             f"{plant.get('missing_command_share')}; trace {args.trace:g} s from {args.skip:g} s (run in {run})"]
    for key, title, windows, cpus in (('late_periods', f'late periods (> 0.2 ms), plant CPU {cpu_plant}', late,
                                       [cpu_plant]),
                                      ('late_answers', f'late answers (> 0.7 ms), controller CPUs {cpus_ctl}', slow,
                                       cpus_ctl)):
        events, total, covered = attribute([per_cpu.get(c, []) for c in cpus], windows, name_of)
        lines += _table(title, len(windows), covered, events, total)
        result[key] = {'listed': len(windows), 'in_trace': covered,
                       'tasks': {n: {'events': events[n], 'ms': round(1e3 * total[n], 3)} for n in events}}
    # what each of our processes' threads costs its CPU a wake: a run from a switch in to the next switch out
    runs: defaultdict[str, list[float]] = defaultdict(list)
    for segs in per_cpu.values():
        for s0, s1, tid, comm in segs:
            if (name := name_of(tid, comm)) is not None and ':' in name:
                runs[name].append(s1 - s0)
    span = max((segs[-1][1] - segs[0][0] for segs in per_cpu.values() if segs), default=0.0) or 1.0
    lines.append('our threads: runs a second, CPU a run mean / max (us), share of a core')
    result['runs'] = {}
    for name, r in sorted(runs.items(), key=lambda kv: -sum(kv[1])):
        result['runs'][name] = {'per_s': round(len(r) / span, 1), 'mean_us': round(1e6 * sum(r) / len(r), 1),
                                'max_us': round(1e6 * max(r), 1), 'share': round(sum(r) / span, 4)}
        x = result['runs'][name]
        lines.append(f"  {name:32s} {x['per_s']:8.1f} /s {x['mean_us']:8.1f} / {x['max_us']:8.1f} us "
                     f"{100 * x['share']:6.2f} %")
    print('\n'.join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
