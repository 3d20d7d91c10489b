"""Cost of one control step and the offline closed-loop rate, for the default world at 1 kHz.

Usage: ``scripts/dev.sh env python bench/bench_controller.py [--steps N]``

- one control step (regions, sliding vector, analytic q_ddot_r, regressor, torque, adaptation, V_hat), timed
  call by call with ``perf_counter_ns`` over N recorded states of a real ellipse run (so every phase and the
  high-order terms are exercised): median and p99 in microseconds;
- the offline closed loop (plant RK4 + camera + controller + true V + recording) in control steps per
  second, over 20 s of the ellipse experiment.

The machine is shared and noisy: quote the medians, and compare figures measured side by side in one run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dual_space_controller.core.config import build_config
from dual_space_controller.core.controller import DualSpaceController
from dual_space_controller.tools.offline import run_offline
from dual_space_controller.tools.scenario import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--steps', type=int, default=20_000, help='control steps in the offline run (1 ms each)')
    args = ap.parse_args()

    scn = load_scenario('ellipse')
    t0 = time.perf_counter()
    res = run_offline(scn, args.steps / 1000.0)
    wall = time.perf_counter() - t0
    rate = res.metrics['steps'] / wall

    tb = res.table
    ctrl = DualSpaceController(build_config(scn.controller))
    state = ctrl.initial_state()
    qs = np.column_stack([tb['q1'], tb['q2']])
    vs = np.column_stack([tb['dq1'], tb['dq2']])
    xs = np.column_stack([tb['x_meas_h'], tb['x_meas_v']])
    times = np.empty(qs.shape[0])
    for k in range(qs.shape[0]):
        q, v, x = qs[k], vs[k], xs[k]
        c0 = time.perf_counter_ns()
        _, state, _ = ctrl.step(state, k * 1e-3, q, v, x)
        times[k] = (time.perf_counter_ns() - c0) * 1e-3
    warm = times[100:]
    visible = np.isfinite(xs[100:, 0])
    print('control step (default world, planar_2link, m = 1), us per call over', warm.size, 'calls:')
    print(f'  all phases:        median {np.median(warm):6.1f}   p99 {np.percentile(warm, 99):6.1f}')
    print(f'  feature visible:   median {np.median(warm[visible]):6.1f}   p99 {np.percentile(warm[visible], 99):6.1f}')
    if (~visible).any():
        print(f'  outside the view:  median {np.median(warm[~visible]):6.1f}   '
              f'p99 {np.percentile(warm[~visible], 99):6.1f}')
    print(f'offline closed loop (ellipse, {res.metrics["steps"]} steps of 1 ms): {rate:,.0f} steps/s '
          f'= {rate / 1000:.1f}x real time at 1 kHz')


if __name__ == '__main__':
    main()
