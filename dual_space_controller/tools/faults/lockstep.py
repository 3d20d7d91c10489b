# mypy: allow-untyped-calls
"""Lockstep cases: the three nodes in this process (run_experiment), each compared with the offline loop."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from dual_space_controller.tools.faults.base import (
    DROPOUT_ERROR_BOUND,
    DROPOUT_RECOVERY_BOUND,
    LATENCY,
    LATENCY_COMPENSATED_FACTOR,
    LATENCY_HURTS_FACTOR,
    NOISE_STD,
    CaseResult,
    _fault_file,
    _fmt,
    _recovery,
    _torque_text,
)
from dual_space_controller.tools.scenario import Scenario, load_scenario


@contextlib.contextmanager
def offline_dropout(start: float, duration: float) -> Iterator[None]:
    """The offline loop's camera drops out over [start, start + duration): frames with NaN values.

    What the camera node does in lockstep with ``fault.dropout_*`` (the frame keeps its capture time), so the
    offline loop is the reference of the ROS run. Patches :meth:`sim_plant.camera.PsdCamera.latest` for the
    duration of the ``with`` block.
    """
    from sim_plant.camera import PsdCamera

    original = PsdCamera.latest

    def latest(self: PsdCamera, t: float) -> Any:
        frame = original(self, t)
        if frame is not None and start <= t < start + duration:
            return type(frame)(frame.capture_time, np.full_like(frame.values, np.nan),
                               np.zeros_like(frame.visible))
        return frame

    PsdCamera.latest = latest     # type: ignore[method-assign]
    try:
        yield
    finally:
        PsdCamera.latest = original   # type: ignore[method-assign]


def _largest_difference(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray]) -> tuple[float, str]:
    """Largest |a - b| over the common columns (NaN must match NaN: else inf); the column."""
    worst, where = 0.0, ''
    if a.keys() != b.keys():
        return math.inf, 'different columns'
    for c in a:
        x, y = a[c], b[c]
        if x.shape != y.shape:
            return math.inf, f'{c}: {x.shape[0]} vs {y.shape[0]} rows'
        nx, ny = np.isnan(x), np.isnan(y)
        if not np.array_equal(nx, ny):
            return math.inf, f'{c}: NaN at different steps'
        d = float(np.max(np.abs(x[~nx] - y[~ny]), initial=0.0))
        if d > worst:
            worst, where = d, c
    return worst, where


def _image_error(table: Mapping[str, np.ndarray]) -> np.ndarray:
    """||x_true - x_d|| per step (V), point 0 (the true image, also when the camera does not see it)."""
    return np.asarray(np.hypot(table['x_h'] - table['x_dh'], table['x_v'] - table['x_dv']))


def _lockstep(res: CaseResult, scenario: str, duration: float, run_dir: Path,
              nodes: Mapping[str, Mapping[str, Any]]) -> tuple[Any, Scenario] | None:
    """Run the scenario in lockstep (nodes in this process) with the fault parameters; the common checks."""
    from dual_space_controller.tools.experiment import run_experiment

    scn = load_scenario(scenario, [_fault_file(run_dir, nodes)])
    try:
        exp = run_experiment(scn, 'lockstep', duration, run_dir, in_process=True, log=lambda _t: None)
    except Exception as e:   # an exception from a node's callback surfaces here: the check fails, with its text
        res.check('no node raised', False, f'{type(e).__name__}: {e}')
        return None
    res.check('no node raised; the lockstep run completed', exp.status == 0 and exp.table is not None,
              '; '.join(exp.errors) or f"{exp.table['t'].shape[0] if exp.table else 0} steps")
    if exp.table is None:
        return None
    limit = np.asarray(scn.plant['torque_limit'])
    eff = np.column_stack([exp.table[f'effort{j + 1}'] for j in range(limit.shape[0])])
    peak = np.max(np.abs(eff), axis=0)
    res.check('applied torque within the plant torque_limit', np.all(peak <= limit + 1e-12),
              f'peak {_torque_text(peak.tolist())}, limit {limit.tolist()}')
    res.figures['peak torque'] = _torque_text(peak.tolist())
    rec = exp.recording
    layout = rec.layout if rec is not None else None
    if rec is not None and layout is not None and rec.states:
        last = rec.states[-1][1]
        rejected = int(layout.get(last, 'rejected_joint_states') + layout.get(last, 'rejected_images'))
        withheld = int(layout.get(last, 'withheld_commands'))
        res.check('no input rejected and no command withheld (the graph itself sends nothing bad)',
                  rejected == 0 and withheld == 0, f'{rejected} rejected, {withheld} withheld')
        res.figures['messages rejected'] = str(rejected)
    return exp, scn


def _equal_offline(res: CaseResult, exp: Any, reference: Any) -> None:
    diff, col = _largest_difference(reference.table, exp.table)
    res.check('the ROS graph equals the offline loop with the same fault (every column, every step)', diff == 0.0,
              f'largest difference {diff:g}' + (f' ({col})' if col else ''))


def _dropout(run_dir: Path, length: float) -> CaseResult:
    """Camera dropout of ``length`` s at t = 4 s while tracking the ellipse (t_r = 2.31 s), lockstep, 6 s."""
    from dual_space_controller.tools.offline import run_offline

    res = CaseResult(f'camera_dropout_{length:g}s')
    start, duration = 4.0, 6.0
    got = _lockstep(res, 'ellipse', duration, run_dir,
                    {'psd_camera': {'fault.dropout_start': start, 'fault.dropout_duration': length}})
    if got is None:
        return res
    exp, scn = got
    with offline_dropout(start, length):
        ref = run_offline(scn, duration)
    _equal_offline(res, exp, ref)
    tb = exp.table
    t = tb['t']
    err = _image_error(tb)
    during = (t >= start - 1e-9) & (t < start + length - 1e-9)
    res.check('tracking when the camera drops out', bool(tb['phase'][t < start][-1] == 2.0),
              f"phase {tb['phase'][t < start][-1]:g} at t = {start} s")
    res.check('while out: not visible, the trajectory clock frozen (region errors zero, x_d held)',
              bool(np.all(tb['visible'][during] == 0.0) and np.all(tb['running'][during] == 0.0)
                   and np.ptp(tb['x_dh'][during]) == 0.0),
              f'{int(during.sum())} steps without an image')
    pre = float(err[(t >= start - 0.5) & (t < start)].max())
    after = t >= start + length - 1e-9
    peak = float(err[during | after].max())
    res.check(f'peak image error below {DROPOUT_ERROR_BOUND:g} V (inside the view)', peak < DROPOUT_ERROR_BOUND,
              f'{peak:.3g} V')
    end = start + length
    recovery = _recovery(np.round(t * 1e9).astype(np.int64), err, round(end * 1e9), pre)
    res.check(f'the error is back below its pre-fault peak ({pre:.2g} V) within {DROPOUT_RECOVERY_BOUND:g} s '
              'of the camera returning, for good', recovery is not None and recovery <= DROPOUT_RECOVERY_BOUND,
              _fmt(recovery, 's'))
    res.figures |= {'recovery time': _fmt(recovery, 's'), 'peak error': _fmt(peak, 'V')}
    return res


def camera_dropout_short(run_dir: Path) -> CaseResult:
    """Camera dropout of 0.1 s while tracking the ellipse (lockstep).

    Injected: the camera node publishes no image (frames marked not visible) for 0.1 s at t = 4 s while the arm
    tracks the ellipse (lockstep, 6 s).
    Holds: the controller treats the feature as outside the image region (not visible, clock frozen), the image
    error stays below 15 mV, returns below its pre-fault peak within 1.5 s of the camera returning; the run
    equals the offline loop with the same dropout exactly.
    """
    return _dropout(run_dir, 0.1)


def camera_dropout_long(run_dir: Path) -> CaseResult:
    """Camera dropout of 0.5 s while tracking the ellipse (lockstep).

    Injected: as the 0.1 s dropout, for 0.5 s.
    Holds: the same bounds.
    """
    return _dropout(run_dir, 0.5)


def _latency(run_dir: Path, compensate: bool) -> CaseResult:
    from dual_space_controller.tools.offline import run_offline

    res = CaseResult('camera_latency_20ms' + ('_compensated' if compensate else ''))
    duration = 6.0
    got = _lockstep(res, 'ellipse', duration, run_dir,
                    {'psd_camera': {'latency': LATENCY}, 'controller': {'latency_compensation': compensate}})
    if got is None:
        return res
    exp, scn = got
    _equal_offline(res, exp, run_offline(scn, duration))
    m = exp.metrics
    rms = float(m['image_error_rms_last_2s'])
    res.check('enters the image region and reaches the Cartesian region',
              m['entered_image_region'] and m['reached_cartesian_region'], f"t_v = {m['t_v']} s, t_r = {m['t_r']} s")
    free = run_offline(load_scenario('ellipse'), duration).metrics['image_error_rms_last_2s']
    lag = None
    if compensate:
        res.check(f'compensated: error RMS (last 2 s) within {LATENCY_COMPENSATED_FACTOR:g}x the latency-free run',
                  rms <= LATENCY_COMPENSATED_FACTOR * free, f'{rms:.3g} V vs {free:.3g} V without latency')
        lag = run_offline(load_scenario('ellipse', overrides={'psd_camera': {'latency': LATENCY}}),
                          duration).metrics['image_error_rms_last_2s']
        res.check(f'compensation removes at least {LATENCY_HURTS_FACTOR:g}x of the lag error',
                  lag >= LATENCY_HURTS_FACTOR * rms, f'{lag:.3g} V uncompensated')
    else:
        res.check('uncompensated: bounded lag error, below 10 mV (the feature lags x_d by ~20 ms x 0.3 V/s)',
                  free < rms < 0.01, f'{rms:.3g} V (latency-free {free:.3g} V)')
    res.figures |= {'recovery time': 'n/a (no recovery: a standing fault)', 'peak error':
                    f"{m['image_error_max_last_2s']:.3g} V (last 2 s; RMS {rms:.3g} V)"}
    return res


def camera_latency(run_dir: Path) -> CaseResult:
    """20 ms camera latency, no compensation (lockstep).

    Injected: 20 ms camera latency (frames available 20 ms after capture) on the ellipse, no compensation
    (lockstep, 6 s).
    Holds: converges with a bounded lag error (RMS over the last 2 s between the latency-free figure and 10 mV);
    equals the offline loop with the same latency exactly.
    """
    return _latency(run_dir, False)


def camera_latency_compensated(run_dir: Path) -> CaseResult:
    """20 ms camera latency with latency compensation (lockstep).

    Injected: 20 ms camera latency with ``latency_compensation`` (x += J_I (h(q_now) - h(q_capture)) from the
    encoder history and the frames' capture stamps).
    Holds: error RMS (last 2 s) within 1.5x the latency-free run and at least 10x below the uncompensated one;
    equals the offline loop exactly.
    """
    return _latency(run_dir, True)


def camera_noise(run_dir: Path) -> CaseResult:
    """PSD noise (lockstep).

    Injected: Gaussian PSD noise of 1 mV per coordinate (seeded) on the line (lockstep, 5 s).
    Holds: reaches, sees and tracks; the true image error (RMS, last 2 s) stays below the noise level; no
    command exceeds the limit; equals the offline loop with the same seed exactly.
    """
    from dual_space_controller.tools.offline import run_offline

    res = CaseResult('camera_noise_1mV')
    duration = 5.0
    got = _lockstep(res, 'line', duration, run_dir, {'psd_camera': {'noise_std': NOISE_STD}})
    if got is None:
        return res
    exp, scn = got
    _equal_offline(res, exp, run_offline(scn, duration))
    m = exp.metrics
    rms = float(m['image_error_rms_last_2s'])
    res.check('reaches the Cartesian region and the image region', m['reached_cartesian_region']
              and m['entered_image_region'], f"t_v = {m['t_v']} s, t_r = {m['t_r']} s")
    res.check(f'true image error RMS (last 2 s) below the noise std {NOISE_STD:g} V', rms < NOISE_STD, f'{rms:.3g} V')
    res.figures |= {'recovery time': 'n/a (a standing fault)',
                    'peak error': f"{m['image_error_max_last_2s']:.3g} V (last 2 s; RMS {rms:.3g} V)"}
    return res


