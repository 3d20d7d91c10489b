"""Cost of one plant step and one camera update+latest, as the offline loop calls them.

The default plant takes the closed-form planar path (sim_plant.plant); the general path (RK4 over
pinocchio's ABA, any URDF) is timed beside it.

Usage: ``.venv/bin/python bench/bench_plant.py [--steps N] [--repeat R]``

Each figure is the per-call time of a tight loop of N calls, the loop repeated R times after a warm-up:
median and p99 over the R loop means (so one figure is not a single noisy call), plus median and p99 over
N single calls timed one by one with ``perf_counter_ns`` (those include the timer's own ~0.1 us). The
machine is shared: compare figures measured side by side in one run, not across runs.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

# Runnable from a source checkout without `pip install -e .` (scripts/dev.sh bench runs bench/*.py directly).
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim_plant.camera import PsdCamera
from sim_plant.params import CAMERA_PARAMS, PLANT_PARAMS
from sim_plant.plant import ScaraPlant


def loop_means(fn: Callable[[int], object], steps: int, repeat: int, k0: int) -> np.ndarray:
    """Per-call time (us) of R loops of ``steps`` calls, call indices from k0 on."""
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for k in range(k0, k0 + steps):
            fn(k)
        out.append((time.perf_counter() - t0) / steps * 1e6)
        k0 += steps
    return np.array(out)


def single_calls(fn: Callable[[int], object], steps: int, k0: int) -> np.ndarray:
    """Time (us) of ``steps`` single calls."""
    out = np.empty(steps)
    clock = time.perf_counter_ns
    for i in range(steps):
        t0 = clock()
        fn(k0 + i)
        out[i] = (clock() - t0) * 1e-3
    return out


def report(name: str, fn: Callable[[int], object], steps: int, repeat: int) -> None:
    for k in range(steps):  # warm-up
        fn(k)
    means = loop_means(fn, steps, repeat, steps)
    single = single_calls(fn, steps, (repeat + 1) * steps)
    print(f'{name:42s} loop: median {np.median(means):6.2f} us  p99 {np.percentile(means, 99):6.2f} us | '
          f'single calls: median {np.median(single):6.2f} us  p99 {np.percentile(single, 99):6.2f} us')


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--steps', type=int, default=5000)
    ap.add_argument('--repeat', type=int, default=20)
    args = ap.parse_args()

    dt = 0.001  # s
    rng = np.random.default_rng(0)
    taus = rng.uniform(-15.0, 15.0, size=(1000, 2))  # N m, some saturate joint 2

    def plant_step(plant: ScaraPlant) -> Callable[[int], object]:
        def fn(k: int) -> None:
            plant.step(taus[k % 1000])
            if k % 1000 == 999:
                plant.reset()
        return fn

    p1 = ScaraPlant.from_params(PLANT_PARAMS.validate({}))
    assert p1.fast_path
    report('plant step (1 ms, 1 substep)', plant_step(p1), args.steps, args.repeat)
    p0 = ScaraPlant.from_params(PLANT_PARAMS.validate({}), fast=False)
    report('plant step, general path (pinocchio ABA)', plant_step(p0), args.steps, args.repeat)
    p2 = ScaraPlant.from_params(PLANT_PARAMS.validate({'viscous_friction': [0.1, 0.05]}))
    report('plant step (1 ms, 1 substep, friction)', plant_step(p2), args.steps, args.repeat)
    p3 = ScaraPlant.from_params(PLANT_PARAMS.validate({}))
    report('plant marker_position', lambda k: p3.marker_position(), args.steps, args.repeat)

    r = np.array([0.42, 0.18])  # m, inside the view

    def camera_step(cam: PsdCamera) -> Callable[[int], object]:
        def fn(k: int) -> object:
            t = k * dt
            cam.update(t, r)
            return cam.latest(t)
        return fn

    default = PsdCamera.from_params(CAMERA_PARAMS.validate({}))
    report('camera update+latest (default world)', camera_step(default), args.steps, args.repeat)
    noisy = PsdCamera.from_params(CAMERA_PARAMS.validate({'noise_std': 0.001, 'latency': 0.005}))
    report('camera update+latest (noise, 5 ms latency)', camera_step(noisy), args.steps, args.repeat)
    pinhole = PsdCamera.from_params(CAMERA_PARAMS.validate({'model': ['pinhole']}))
    report('camera update+latest (pinhole)', camera_step(pinhole), args.steps, args.repeat)


if __name__ == '__main__':
    main()
