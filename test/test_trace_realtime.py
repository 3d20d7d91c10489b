"""bench/trace_realtime.py's attribution: a perf sched_switch trace -> per task, the time it ran inside the plant's
late periods and late answers. perf itself is not needed (its text output is written here)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parent.parent / 'bench' / 'trace_realtime.py'


@pytest.fixture(scope='module')
def trace():
    spec = importlib.util.spec_from_file_location('trace_realtime', _PATH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _switch(comm: str, tid: int, cpu: int, t: float, ncomm: str, ntid: int) -> str:
    return (f'{comm:>16s} {tid:6d} [{cpu:03d}] {t:.6f}: sched:sched_switch: prev_comm={comm} prev_pid={tid} '
            f'prev_prio=77 prev_state=S ==> next_comm={ncomm} next_pid={ntid} next_prio=120')


def test_switches_become_segments_per_cpu_and_tasks_are_charged_inside_the_windows(trace) -> None:
    """Segments from one switch to the next on each CPU (thread names with spaces and digits too); a window
    charges every task that ran inside it, by the overlap, not idle; MIN_RUN decides what counts as an event;
    windows outside the trace are not covered."""
    text = '\n'.join([
        _switch('swapper/1', 0, 1, 10.000000, 'python', 500),
        _switch('python', 500, 1, 10.000200, 'tokio-rt-worker', 347),
        _switch('tokio-rt-worker', 347, 1, 10.002200, 'python', 500),
        _switch('python', 500, 1, 10.002500, 'swapper/1', 0),
        _switch('swapper/0', 0, 0, 10.000000, 'my worker 7', 900),
        'unrelated line',
        _switch('my worker 7', 900, 0, 10.000030, 'swapper/0', 0),
        _switch('swapper/0', 0, 0, 10.004000, 'python', 600),
    ])
    segs = trace.parse_switches(text)
    assert segs[1] == [(10.0, 10.0002, 500, 'python'), (10.0002, 10.0022, 347, 'tokio-rt-worker'),
                       (10.0022, 10.0025, 500, 'python')]
    assert segs[0][0] == (10.0, 10.00003, 900, 'my worker 7') and len(segs[0]) == 2
    names = {500: 'plant:python'}

    def name_of(tid, comm):
        return None if tid == 0 else names.get(tid, comm)

    # a late period from 10.0001 to 10.0024 on CPU 1; one window before the trace starts
    events, total, covered = trace.attribute([segs[1]], [(10.0001, 10.0024), (9.0, 9.001)], name_of)
    assert covered == 1
    assert events == {'tokio-rt-worker': 1, 'plant:python': 1}
    assert total['tokio-rt-worker'] == pytest.approx(0.002)
    assert total['plant:python'] == pytest.approx(0.0001 + 0.0002)
    # over two CPUs; a 30 us run is charged but is not an event
    events, total, covered = trace.attribute([segs[0], segs[1]], [(10.0, 10.0025)], name_of)
    assert covered == 1 and total['my worker 7'] == pytest.approx(30e-6) and events['my worker 7'] == 0
