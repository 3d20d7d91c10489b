"""The offline closed loop: simulated plant + PSD camera + controller, no middleware.

Step k at ``t = k dt``: the plant's state (q_k, q_dot_k) and the camera's latest frame are the controller's
inputs; its torque is held over [t_k, t_k+1) (zero-order hold) while the plant integrates. This is exactly
the order of the ROS 2 graph in lockstep mode, so both hosts produce the same numbers.

The loop knows the truth and the controller does not: the true Lyapunov function (28), from the plant's M(q)
and the true parameters mapped into the controller's parameterization, and the true image point are computed
after the loop for every row at once (:func:`~dual_space_controller.tools.run_table.fill_truth_columns`, as
for a recording).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.core.config import build_config
from dual_space_controller.core.controller import DualSpaceController, StepOutput
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.tools.metrics import compute_metrics, run_meta
from dual_space_controller.tools.run_table import fill_truth_columns, row_from_step, timeseries_columns, true_theta
from dual_space_controller.tools.scenario import Scenario

Array = NDArray[np.float64]


@dataclass
class RunResult:
    """A finished run: the time series (columns), its metrics and what a report needs to draw it."""

    table: dict[str, Array]
    metrics: dict[str, Any]
    meta: dict[str, Any]


def run_offline(scn: Scenario, duration: float | None = None,
                on_step: Callable[[int, StepOutput], None] | None = None) -> RunResult:
    """Run a scenario for ``duration`` s (default: the scenario's ``experiment.duration``)."""
    from sim_plant.camera import PsdCamera  # the true world: only experiment tools import sim_plant
    from sim_plant.plant import ScaraPlant

    T = float(scn.experiment['duration'] if duration is None else duration)
    if not (math.isfinite(T) and T > 0):
        raise ConfigError('duration', T, 'must be > 0 (s)')
    plant = ScaraPlant.from_params(scn.plant)
    camera = PsdCamera.from_params(scn.camera)
    ctrl = DualSpaceController(build_config(scn.controller))
    cfg = ctrl.cfg
    dt = cfg.control_period
    if abs(plant.control_period - dt) > 1e-12:
        raise ConfigError('control_period', plant.control_period,
                          f'the plant and the controller must share one control period (controller: {dt})')
    if camera.m != cfg.m:
        raise ConfigError('camera.model', list(cfg.camera.model),
                          f'the controller expects m = {cfg.m} feature points, the camera gives {camera.m}')
    if plant.n != cfg.n:
        raise ConfigError('joint_names', list(cfg.joint_names),
                          f'the plant has {plant.n} joints, the controller {cfg.n}')
    theta_true = true_theta(ctrl.reg, plant)
    steps = round(T / dt) + 1
    cols = timeseries_columns(cfg.n, cfg.m, ctrl.n_theta)
    data = np.empty((steps, len(cols)))      # row k written in place (no list of rows for the GC to walk)
    nan_x = np.full(2 * cfg.m, np.nan)
    state = ctrl.initial_state()
    for k in range(steps):
        t = k * dt
        q, q_dot = plant.q, plant.v
        r_true = plant.marker_position()
        camera.update(t, r_true)
        frame = camera.latest(t)
        x = nan_x if frame is None else frame.values
        tau, new_state, out = ctrl.step(state, t, q, q_dot, x, None if frame is None else frame.capture_time)
        plant.step(tau)
        # the true image point and V: filled below for every row at once (fill_truth_columns)
        data[k] = row_from_step(t, q, q_dot, nan_x, x, r_true, plant.applied_effort, state.theta_hat, out, math.nan)
        if on_step is not None:
            on_step(k, out)
        state = new_state
    table = {c: data[:, j] for j, c in enumerate(cols)}
    fill_truth_columns(table, cfg.n, cfg.m, ctrl.n_theta, cameras=camera.cameras, model=plant.model,
                       truth=theta_true, L_d=cfg.adaptation.L_d)
    meta = run_meta(scn, theta_true)
    return RunResult(table=table, metrics=compute_metrics(table, meta), meta=meta)
