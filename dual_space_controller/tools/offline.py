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
from dual_space_controller.tools.scenario import Scenario

Array = NDArray[np.float64]


def timeseries_columns(n: int, m: int, n_theta: int) -> list[str]:
    """Column names of the time series (one row per control step)."""
    cols = ['t']
    cols += [f'q{j + 1}' for j in range(n)] + [f'dq{j + 1}' for j in range(n)]
    for i in range(m):
        sfx = '' if i == 0 else f'_{i + 1}'
        cols += [f'x_h{sfx}', f'x_v{sfx}', f'x_meas_h{sfx}', f'x_meas_v{sfx}', f'x_dh{sfx}', f'x_dv{sfx}']
    cols += ['r_x', 'r_y', 'r_hat_x', 'r_hat_y']
    cols += [f'tau{j + 1}' for j in range(n)] + [f'effort{j + 1}' for j in range(n)]
    cols += [f's{j + 1}' for j in range(n)]
    cols += [f'theta_hat{j + 1}' for j in range(n_theta)]
    cols += ['deps_r_x', 'deps_r_y', 'V', 'V_hat', 'P_c', 'P_r', 'phase', 'in_image', 'in_cartesian',
             'running', 'visible', 'image_error', 'theta_held', 'damping']
    return cols


@dataclass
class RunResult:
    """A finished run: the time series (columns), its metrics and what a report needs to draw it."""

    table: dict[str, Array]
    metrics: dict[str, Any]
    meta: dict[str, Any]


def row_from_step(t: float, q: Array, q_dot: Array, x_true: Array, x_meas: Array, r_true: Array,
                  effort: Array, theta_hat: Array, out: StepOutput, V: float) -> list[float]:
    """One time-series row in the order of :func:`timeseries_columns` (shared by the offline loop and ROS)."""
    row = [t, *q.tolist(), *q_dot.tolist()]
    xt, xm, xd = x_true.tolist(), x_meas.tolist(), out.x_d.tolist()
    if len(xd) == 2:
        row += [xt[0], xt[1], xm[0], xm[1], xd[0], xd[1]]
    else:
        for i in range(0, len(xd), 2):
            row += [xt[i], xt[i + 1], xm[i], xm[i + 1], xd[i], xd[i + 1]]
    eps = out.deps_r.tolist()
    row += [*r_true.tolist()[:2], *out.r.tolist()[:2], *out.tau.tolist(), *effort.tolist(), *out.s.tolist(),
            *theta_hat.tolist(), eps[0], eps[1], V, out.V_hat, out.P_c, out.P_r, float(out.phase),
            float(out.in_image_region), float(not any(eps)), float(out.running), float(out.visible),
            out.image_error, float(out.theta_held), out.damping]
    return row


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
    try:
        theta_true = ctrl.reg.base_from_inertial(plant.true_inertial_parameters())
    except ValueError:
        theta_true = np.full(ctrl.n_theta, np.nan)
    steps = round(T / dt) + 1
    cols = timeseries_columns(cfg.n, cfg.m, ctrl.n_theta)
    rows: list[list[float]] = []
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
        rows.append(row_from_step(t, q, q_dot, project(r_true), x, r_true, plant.applied_effort, state.theta_hat,
                                  out, V))
        if on_step is not None:
            on_step(k, out)
        state = new_state
    data = np.array(rows, dtype=np.float64)
    table = {c: data[:, j] for j, c in enumerate(cols)}
    meta = run_meta(scn, theta_true)
    return RunResult(table=table, metrics=compute_metrics(table, meta), meta=meta)
