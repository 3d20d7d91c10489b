"""Metrics of a run, computed from its time series (offline loop, ROS graph or a bag alike).

Definitions (time series sampled once per control step):

- ``t_v``: first time the feature is inside the image region (f_h < 0 for every point), s.
- ``t_r``: first time the end effector is inside the Cartesian region (Δε_r = 0), s.
- ``image_error_rms_last_2s`` / ``image_error_max_last_2s``: RMS and max of ||x - x_d|| (V) over the last 2 s,
  with x the true (noise-free) image point.
- ``tau_peak``: max |τ_j| per joint (N m, commanded); ``tau_jump_max``: max over steps and joints of
  |τ_j(k) - τ_j(k-1)| (N m), at ``tau_jump_time`` (s).
- ``v_max_rise``: the largest rise V(k+1) - V(k) of the Lyapunov function (28) between control steps,
  excluding the steps where the trajectory clock starts or stops (there x_d_dot jumps, e.g. the ellipse at
  t_r, and V jumps with s); those are reported as ``v_rise_at_clock_events``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

LAST_WINDOW = 2.0  # s, the window of the final-error metrics


def _first_time(t: Array, flag: Array) -> float | None:
    idx = np.flatnonzero(flag > 0.5)
    return float(t[idx[0]]) if idx.size else None


def feature_count(table: Mapping[str, Array]) -> int:
    """Number of feature points m in a time-series table."""
    m = 1
    while f'x_h_{m + 1}' in table:
        m += 1
    return m


def image_error_norm(table: Mapping[str, Array]) -> Array:
    """||x - x_d|| per step over all feature points (V), from the true image coordinates."""
    acc = np.zeros_like(table['t'])
    for i in range(feature_count(table)):
        sfx = '' if i == 0 else f'_{i + 1}'
        acc += (table[f'x_h{sfx}'] - table[f'x_dh{sfx}']) ** 2 + (table[f'x_v{sfx}'] - table[f'x_dv{sfx}']) ** 2
    return np.asarray(np.sqrt(acc))


def compute_metrics(table: Mapping[str, Array], meta: Mapping[str, Any]) -> dict[str, Any]:
    """The metrics of the module docstring (JSON-ready: floats, lists, None for 'never')."""
    t = table['t']
    n = sum(1 for k in table if k.startswith('tau') and k[3:].isdigit())
    n_theta = sum(1 for k in table if k.startswith('theta_hat'))
    tau = np.column_stack([table[f'tau{j + 1}'] for j in range(n)])
    err = image_error_norm(table)
    last = t >= t[-1] - LAST_WINDOW + 1e-9
    V = table['V']
    dV = np.diff(V)
    running = table['running']
    events = np.flatnonzero(running[1:] != running[:-1])
    normal = np.ones(dV.shape, dtype=bool)
    normal[events] = False
    finite_dV = np.where(np.isfinite(dV), dV, -np.inf)
    theta_hat = [float(table[f'theta_hat{j + 1}'][-1]) for j in range(n_theta)]
    out: dict[str, Any] = {
        'scenario': meta.get('scenario'),
        'duration': float(t[-1] - t[0]),
        'steps': int(t.shape[0]),
        't_v': _first_time(t, table['in_image']),
        # t_r exists only where there is a Cartesian region (the dual-space law)
        't_r': _first_time(t, table['in_cartesian']) if meta.get('controller_type', 'dual_space') == 'dual_space'
        else None,
        'reached_cartesian_region': bool((table['in_cartesian'] > 0.5).any()),
        'entered_image_region': bool((table['in_image'] > 0.5).any()),
        'image_error_rms_last_2s': float(np.sqrt(np.mean(err[last] ** 2))),
        'image_error_max_last_2s': float(np.max(err[last])),
        'image_error_final': float(err[-1]),
        'tau_peak': [float(x) for x in np.max(np.abs(tau), axis=0)],
        'tau_jump_max': float(np.max(np.abs(np.diff(tau, axis=0)))) if t.shape[0] > 1 else 0.0,
        'tau_jump_time': float(t[1 + int(np.argmax(np.abs(np.diff(tau, axis=0)).max(axis=1)))])
        if t.shape[0] > 1 else None,
        'theta_hat_final': theta_hat,
        'theta_true': [float(x) for x in meta.get('theta_true', [])],
        'V_initial': float(V[0]),
        'V_final': float(V[-1]),
        'v_max_rise': float(max(0.0, np.max(finite_dV[normal]))) if normal.any() else 0.0,
        'v_rise_at_clock_events': float(max(0.0, np.max(finite_dV[events]))) if events.size else 0.0,
        'clock_event_times': [float(t[i + 1]) for i in events[:20]],
        'theta_hat_bounded': bool(np.all(np.isfinite(theta_hat))),
        'theta_held_steps': int(np.sum(table['theta_held'] > 0.5)) if 'theta_held' in table else None,
        'singularity_guard_steps': int(np.sum(table['damping'] > 0.0)) if 'damping' in table else None,
    }
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


def controller_meta(controller: Mapping[str, Any]) -> dict[str, Any]:
    """The controller's part of :func:`run_meta` (from its flat parameters alone: no world, no files)."""
    c = controller
    return {
        'controller_type': c['controller_type'],
        'trajectory': c['trajectory.type'],
        'dt': c['control_period'],
        'parameterization': c['adaptation.parameterization'],
        'image_region': {k: list(c[f'image_region.{k}']) for k in ('x_hL', 'x_hR', 'x_vB', 'x_vT')},
        'cartesian_region': {'center': list(c['cartesian_region.center']),
                             'half_width': list(c['cartesian_region.half_width'])},
        'theta_hat0': list(c['adaptation.theta_hat0']),
    }


def world_meta(camera: Mapping[str, Any]) -> dict[str, Any]:
    """The simulated world's part of :func:`run_meta`: field of view and true camera (the camera's parameters)."""
    cam = camera
    return {
        'fov': {k: list(cam[f'fov.{k}']) for k in ('h_min', 'h_max', 'v_min', 'v_max')},
        'true_camera': {k: list(cam[k]) for k in ('model', 'beta', 'phi', 'r_o', 'x_o', 'focal',
                                                   'principal_point', 'position', 'rpy', 'marker_height')},
    }


def run_meta(scn: Any, theta_true: Array) -> dict[str, Any]:
    """What a report needs besides the time series: regions, field of view, true camera, θ_true."""
    c = controller_meta(scn.controller)
    theta_hat0 = c.pop('theta_hat0')
    return {'scenario': scn.name, 'files': [str(f) for f in scn.files], **c, **world_meta(scn.camera),
            'theta_true': [float(x) for x in theta_true], 'theta_hat0': theta_hat0}
