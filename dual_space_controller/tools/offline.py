"""The offline closed loop: simulated plant + PSD camera + controller, no middleware.

Step k at ``t = k dt``: the plant's state (q_k, q_dot_k) and the camera's latest frame are the controller's
inputs; its torque is held over [t_k, t_k+1) (zero-order hold) while the plant integrates. This is exactly
the order of the ROS 2 graph in lockstep mode, so both hosts produce the same numbers.

The loop knows the truth and the controller does not: the true Lyapunov function (28) is computed here from
the plant's M(q) and the true parameters mapped into the controller's parameterization.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from dual_space_controller.core.config import build_config
from dual_space_controller.core.controller import DualSpaceController, StepOutput, lyapunov
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.tools.metrics import compute_metrics, run_meta
from dual_space_controller.tools.run_table import row_from_step, timeseries_columns, true_theta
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
    project = camera.cameras.project
    truth_model, truth_data = plant.model, plant.model.createData()   # the loop's own data for the true V
    kinetic_energy = pin.computeKineticEnergy
    L_d = cfg.adaptation.L_d.tolist()
    theta_true_l = theta_true.tolist()
    state = ctrl.initial_state()
    for k in range(steps):
        t = k * dt
        q, q_dot = plant.q, plant.v
        r_true = plant.marker_position()
        camera.update(t, r_true)
        frame = camera.latest(t)
        x = nan_x if frame is None else frame.values
        tau, new_state, out = ctrl.step(state, t, q, q_dot, x, None if frame is None else frame.capture_time)
        kinetic = kinetic_energy(truth_model, truth_data, q, out.s)   # 1/2 s^T M(q) s, true M
        dtheta = [a - b for a, b in zip(state.theta_hat.tolist(), theta_true_l, strict=True)]
        V = lyapunov(kinetic, out.P_c, out.P_r, dtheta, L_d)
        plant.step(tau)
        data[k] = row_from_step(t, q, q_dot, project(r_true), x, r_true, plant.applied_effort, state.theta_hat,
                                out, V)
        if on_step is not None:
            on_step(k, out)
        state = new_state
    table = {c: data[:, j] for j, c in enumerate(cols)}
    meta = run_meta(scn, theta_true)
    return RunResult(table=table, metrics=compute_metrics(table, meta), meta=meta)
