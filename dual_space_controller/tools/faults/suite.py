# mypy: allow-untyped-calls
"""The suite: every case in table order, running one, the README table, the command line."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from dual_space_controller.tools.faults.base import CaseResult, FaultCase
from dual_space_controller.tools.faults.intruders import rogue_main, rogue_publisher, stranger_main, stranger_publisher
from dual_space_controller.tools.faults.links import link_delay_loss, link_partition
from dual_space_controller.tools.faults.lockstep import (
    camera_dropout_long,
    camera_dropout_short,
    camera_latency,
    camera_latency_compensated,
    camera_noise,
)
from dual_space_controller.tools.faults.params import parameter_files
from dual_space_controller.tools.faults.restarts import camera_kill_restart, controller_kill_restart


def _case(fault: str, fn: Callable[[Path], CaseResult]) -> FaultCase:
    """A FaultCase from a case function whose docstring has an 'Injected: ...' and a 'Holds: ...' paragraph."""
    doc = ' '.join((fn.__doc__ or '').split())
    _, _, rest = doc.partition('Injected:')
    injected, _, holds = rest.partition('Holds:')
    if not injected.strip() or not holds.strip():
        raise ValueError(f'{fn.__name__}: the docstring must state what is injected and what must hold')
    return FaultCase(fn.__name__, fault, injected.strip(), holds.strip(), fn)


#: Every fault case, in the order of the table (the tests run the same functions).
CASES: list[FaultCase] = [
    _case('camera dropout 0.1 s', camera_dropout_short),
    _case('camera dropout 0.5 s', camera_dropout_long),
    _case('camera latency 20 ms', camera_latency),
    _case('camera latency 20 ms, compensated', camera_latency_compensated),
    _case('PSD noise 1 mV', camera_noise),
    _case('camera killed and restarted', camera_kill_restart),
    _case('controller killed and restarted', controller_kill_restart),
    _case('rogue publisher', rogue_publisher),
    _case('a second publisher of commands', stranger_publisher),
    _case('controller link: delay, jitter, 1 % loss', link_delay_loss),
    _case('controller link cut for 0.5 s', link_partition),
    _case('bad parameter files', parameter_files),
]
CASE_BY_NAME = {c.name: c for c in CASES}


def run_case(case: FaultCase, run_dir: Path) -> CaseResult:
    """Run one case (errors of the runner itself become a failed check, never an exception)."""
    t0 = time.monotonic()
    try:
        res = case.run(run_dir)
    except Exception as e:    # a failed case, reported with its cause, must not stop the suite
        import traceback

        res = CaseResult(case.name)
        res.check('the case ran', False, f'{type(e).__name__}: {e}\n{traceback.format_exc()}')
    res.wall_time = time.monotonic() - t0
    return res


def table_markdown(results: Sequence[tuple[FaultCase, CaseResult]]) -> str:
    """The Markdown table of the README: fault, what was injected, what held, the measured figures."""
    lines = ['| fault | injected | what held | recovery time | peak error | peak torque | messages rejected |',
             '|---|---|---|---|---|---|---|']
    for case, r in results:
        verdict = 'all held' if r.passed else 'FAILED: ' + '; '.join(c.what for c in r.checks if not c.ok)
        figures = (r.figures.get(k, 'n/a') for k in ('recovery time', 'peak error', 'peak torque', 'messages rejected'))
        cells = [case.fault, case.injected, f'{verdict}: {case.holds}', *figures]
        lines.append('| ' + ' | '.join(c.replace('|', '\\|') for c in cells) + ' |')
    return '\n'.join(lines) + '\n'


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``faults`` (and ``faults rogue ...``, the rogue publisher process)."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    if args_list[:1] == ['rogue']:
        return rogue_main(args_list[1:])
    if args_list[:1] == ['stranger']:
        return stranger_main(args_list[1:])
    ap = argparse.ArgumentParser(prog='faults', description='Run the fault-injection cases on the ROS 2 graph and '
                                 'write the table of what held (OUT/faults.md, OUT/faults.json).')
    ap.add_argument('--out', default='out/faults', help='output directory')
    ap.add_argument('--case', action='append', default=[], choices=sorted(CASE_BY_NAME), help='run only these')
    ap.add_argument('--domain-id', type=int, default=None,
                    help='ROS_DOMAIN_ID of the first case (+1 per case); default: the environment\'s, else 0')
    ap.add_argument('--list', action='store_true', help='list the cases and exit')
    args = ap.parse_args(args_list)
    if args.list:
        for c in CASES:
            print(f'{c.name}: {c.injected}')
        return 0
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    base = args.domain_id if args.domain_id is not None else int(os.environ.get('ROS_DOMAIN_ID', '0'))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    selected = [CASE_BY_NAME[n] for n in args.case] if args.case else CASES
    results: list[tuple[FaultCase, CaseResult]] = []
    for i, case in enumerate(selected):
        domain = base + i
        os.environ['ROS_DOMAIN_ID'] = str(domain if domain <= 230 else 1 + (domain - 1) % 230)
        r = run_case(case, (out / case.name).resolve())
        results.append((case, r))
        print(f"faults: {case.name}: {'ok' if r.passed else 'FAILED'} in {r.wall_time:.1f} s; "
              + '; '.join(f'{k}: {v}' for k, v in r.figures.items()), flush=True)
        if not r.passed:
            print(r.failures(), file=sys.stderr, flush=True)
    (out / 'faults.md').write_text(table_markdown(results))
    (out / 'faults.json').write_text(json.dumps(
        [{'case': c.name, 'fault': c.fault, 'injected': c.injected, 'holds': c.holds, 'passed': r.passed,
          'wall_time_s': r.wall_time, 'figures': r.figures,
          'checks': [{'what': k.what, 'ok': k.ok, 'detail': k.detail} for k in r.checks]} for c, r in results],
        indent=1))
    ok = all(r.passed for _, r in results)
    print(f"faults: {sum(r.passed for _, r in results)}/{len(results)} cases held; wrote {out / 'faults.md'}")
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
