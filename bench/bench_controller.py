"""Cost of one control step and the offline closed-loop rate, for the default world at 1 kHz.

Usage: ``scripts/dev.sh env python bench/bench_controller.py [--steps N] [--repeat R] [--json FILE]``

- one control step (regions, sliding vector, analytic q_ddot_r, regressor, torque, adaptation, V_hat), timed
  call by call with ``perf_counter_ns`` over the recorded states of a real ellipse run (so every phase and the
  high-order terms are exercised), called as the offline loop calls it (with the frame's capture stamp):
  median and p99 in microseconds, R passes over the states. The default world takes the fused step
  (``core/planar_step.py``); beside it, timed alternately in the same run, the seams it fuses
  (``DualSpaceController(cfg, fused=False)``, which it equals bit for bit) and the general path (pinocchio
  and numpy, ``fast=False``, which both equal to 1e-12; test_core.py);
- the offline closed loop (plant RK4 + camera + controller + true V + recording) in control steps per
  second over N steps of the ellipse experiment, construction included: the median of R runs, by the wall
  clock (the figure) and by the process's CPU time (less moved by other work on a shared machine).

``--json FILE`` writes ``{"step_median_us", "step_p99_us", "offline_steps_per_s", ...}``. The machine is shared
and noisy: quote the medians, and compare figures measured side by side in one run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dual_space_controller.core.config import build_config
from dual_space_controller.core.controller import DualSpaceController
from dual_space_controller.tools.offline import run_offline
from dual_space_controller.tools.scenario import load_scenario


def time_steps(ctrl: DualSpaceController, qs: np.ndarray, vs: np.ndarray, xs: np.ndarray, repeat: int
               ) -> np.ndarray:
    """Per-call times (us) of ``repeat`` passes over the recorded inputs, the controller's own states."""
    clock = time.perf_counter_ns
    out = np.empty((repeat, qs.shape[0]))
    for r in range(repeat):
        state = ctrl.initial_state()
        for k in range(qs.shape[0]):
            q, v, x, t = qs[k], vs[k], xs[k], k * 1e-3
            c0 = clock()
            _, state, _ = ctrl.step(state, t, q, v, x, t)
            out[r, k] = (clock() - c0) * 1e-3
    return out[:, 100:]   # after the warm-up


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--steps', type=int, default=20_000, help='control steps in the offline run (1 ms each)')
    ap.add_argument('--repeat', type=int, default=3, help='offline runs and passes over the states')
    ap.add_argument('--json', type=Path, help='write the figures to this file')
    args = ap.parse_args()

    scn = load_scenario('ellipse')
    rates, cpu_rates = [], []
    res = run_offline(scn, 0.2)     # imports and first-call costs out of the figures
    for _ in range(args.repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        res = run_offline(scn, args.steps / 1000.0)
        rates.append(res.metrics['steps'] / (time.perf_counter() - t0))
        cpu_rates.append(res.metrics['steps'] / (time.process_time() - c0))
    rate, cpu_rate = float(np.median(rates)), float(np.median(cpu_rates))

    tb = res.table
    qs = np.column_stack([tb['q1'], tb['q2']])
    vs = np.column_stack([tb['dq1'], tb['dq2']])
    xs = np.column_stack([tb['x_meas_h'], tb['x_meas_v']])
    visible = np.isfinite(xs[100:, 0])
    fast = DualSpaceController(build_config(scn.controller))
    seams = DualSpaceController(build_config(scn.controller), fused=False)
    general = DualSpaceController(build_config(scn.controller), fast=False)
    runs, runs_seams = [], []
    for _ in range(args.repeat):     # alternately, so both see the same machine
        runs.append(time_steps(fast, qs, vs, xs, 1))
        runs_seams.append(time_steps(seams, qs, vs, xs, 1))
    times, times_seams = np.vstack(runs), np.vstack(runs_seams)
    times_general = time_steps(general, qs, vs, xs, 1)
    vis = np.broadcast_to(visible, times.shape)

    def fig(a: np.ndarray) -> tuple[float, float]:
        return float(np.median(a)), float(np.percentile(a, 99))

    med, p99 = fig(times)
    med_v, p99_v = fig(times[vis])
    med_o, p99_o = fig(times[~vis]) if (~vis).any() else (float('nan'), float('nan'))
    med_s, p99_s = fig(times_seams)
    med_g, p99_g = fig(times_general)
    print(f'control step (default world, planar_2link, m = 1, fused step: {fast.fused_path}), us per call, '
          f'{times.size} calls:')
    print(f'  all phases:        median {med:6.1f}   p99 {p99:6.1f}')
    print(f'  feature visible:   median {med_v:6.1f}   p99 {p99_v:6.1f}')
    print(f'  outside the view:  median {med_o:6.1f}   p99 {p99_o:6.1f}')
    print(f'  seams, not fused:  median {med_s:6.1f}   p99 {p99_s:6.1f}   (fused=False, timed alternately)')
    print(f'  general path:      median {med_g:6.1f}   p99 {p99_g:6.1f}   (pinocchio + numpy, fast=False)')
    print(f'offline closed loop (ellipse, {res.metrics["steps"]} steps of 1 ms): {rate:,.0f} steps/s '
          f'= {rate / 1000:.1f}x real time at 1 kHz (median of {len(rates)}: '
          + ', '.join(f'{r:,.0f}' for r in rates) + f'); by CPU time {cpu_rate:,.0f} steps/s')
    if args.json:
        args.json.write_text(json.dumps({
            'step_median_us': med, 'step_p99_us': p99, 'offline_steps_per_s': rate,
            'step_visible_median_us': med_v, 'step_outside_median_us': med_o,
            'step_seams_median_us': med_s, 'step_seams_p99_us': p99_s,
            'step_general_median_us': med_g, 'step_general_p99_us': p99_g,
            'offline_runs_steps_per_s': rates, 'offline_cpu_steps_per_s': cpu_rate,
            'offline_steps': int(res.metrics['steps']), 'fast_path': fast.fast_path, 'fused_path': fast.fused_path,
        }, indent=2) + '\n')


if __name__ == '__main__':
    main()
