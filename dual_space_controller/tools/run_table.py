"""The run table: one row per control step, the same columns from every source.

A run's time series (``timeseries.csv``, what :func:`~dual_space_controller.tools.metrics.compute_metrics` and
:func:`~dual_space_controller.tools.report.write_report` read) has the columns of :func:`timeseries_columns`;
:func:`row_from_step` writes one row. Three sources fill it:

* the offline loop (:func:`~dual_space_controller.tools.offline.run_offline`), one row per step it computes;
* the ROS graph's messages, from the experiment's collector, and
* a bag's messages: both are a :class:`~dual_space_controller.tools.recording.Recording`, turned into the table
  by :func:`build_table` (one code path, whatever truth is known).

θ_true (the plant's true dynamic parameters in the controller's parameterization, for V of (28)) comes from
:func:`true_theta` everywhere.

What :func:`build_table` does with what is known
    Row k is controller_state k (its stamp = the stamp of the joint state answered), the joint state of that
    stamp (q, q_dot) and the effort of the next joint state (the torque applied over [t_k, t_k+1)), and, when
    markers were recorded, the marker of that stamp (rows without one are skipped). Sizes (n joints, m points,
    n_theta parameters) come from the state vector's layout (:mod:`~dual_space_controller.core.state_vector`),
    so no controller is needed to read a recording. Without the true camera or the markers, ``x_h``, ``x_v``
    (the "true" image point) are the **measured** image point; without the marker ``r_x``, ``r_y`` are NaN;
    ``V`` (28) needs the plant's parameters (else NaN) and θ_true is NaN unless the plant is known. The control
    period is the controller's parameter, else the median spacing of the joint-state stamps. The time of row
    k: lockstep ``k dt`` (k from the joint state's stamp, as the controller computes it), realtime the time
    since the first joint state. With the simulator's whole truth the rows equal the offline loop's bit for
    bit (test/test_bag_experiment.py).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from dual_space_controller.core.camera_model import StackedCameras, camera_from_params
from dual_space_controller.core.controller import StepOutput, lyapunov_rows
from dual_space_controller.core.errors import DscError
from dual_space_controller.core.kinematics import load_urdf_model, scale_link_lengths
from dual_space_controller.core.params import resolve_config_path
from dual_space_controller.core.regressor import Regressor
from dual_space_controller.core.state_vector import StateLayoutError
from dual_space_controller.tools.metrics import run_meta
from dual_space_controller.tools.progress import Progress
from dual_space_controller.tools.scenario import Scenario
from sim_plant.plant import ScaraPlant

if TYPE_CHECKING:       # typing only: recording imports rclpy, the offline loop (which imports this) must not
    from dual_space_controller.tools.recording import Recording

Array = NDArray[np.float64]


#: Progress units per controller state tabulated by :func:`build_table` (decoding a message: 2, reading it: 1).
TABLE_UNITS = 3


class RunTableError(DscError, ValueError):
    """A recording cannot be turned into a run table (no controller state, no complete control step)."""


# ---------------------------------------------------------------------------------------------------------
# Columns and rows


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


def row_from_step(t: float, q: Array, q_dot: Array, x_true: Array, x_meas: Array, r_true: Array,
                  effort: Array, theta_hat: Array, out: StepOutput, V: float) -> list[float]:
    """One time-series row in the order of :func:`timeseries_columns` (every source writes it)."""
    xt, xm, xd = x_true.tolist(), x_meas.tolist(), out.x_d.tolist()
    points = [xt[0], xt[1], xm[0], xm[1], xd[0], xd[1]]
    for i in range(2, len(xd), 2):
        points += [xt[i], xt[i + 1], xm[i], xm[i + 1], xd[i], xd[i + 1]]
    rt, rh, eps = r_true.tolist(), out.r.tolist(), out.deps_r.tolist()
    return [t, *q.tolist(), *q_dot.tolist(), *points, rt[0], rt[1], rh[0], rh[1], *out.tau.tolist(),
            *effort.tolist(), *out.s.tolist(), *theta_hat.tolist(), eps[0], eps[1], V, out.V_hat, out.P_c, out.P_r,
            float(out.phase), float(out.in_image_region), float(not any(eps)), float(out.running),
            float(out.visible), out.image_error, float(out.theta_held), out.damping]


def fill_truth_columns(table: dict[str, Array], n: int, m: int, n_theta: int, *,
                       cameras: StackedCameras | None, model: Any | None, truth: Array, L_d: Array | list[float]
                       ) -> None:
    """The columns that need the simulator's truth, from the table's other columns (in place, every row at once).

    ``x_h``, ``x_v`` (the true image points) = h_I(r_x, r_y) of the true ``cameras`` (left as written when
    None), and ``V`` (28) = 1/2 s^T M(q) s (true M: pinocchio's kinetic energy of ``model``) + P_c + P_r +
    1/2 (θ_hat - θ_true)^T L_d^-1 (θ_hat - θ_true) (left as written when ``model`` is None). Every source of a
    run table calls it (the offline loop, a recording), so their rows agree bit for bit; per step it would
    cost the offline loop a tenth of its time.
    """
    rows = table['t'].shape[0]
    if cameras is not None:
        x_true = cameras.project_rows(np.column_stack((table['r_x'], table['r_y'])))
        for i in range(m):
            sfx = '' if i == 0 else f'_{i + 1}'
            table[f'x_h{sfx}'], table[f'x_v{sfx}'] = x_true[:, 2 * i].copy(), x_true[:, 2 * i + 1].copy()
    if model is not None:
        q = np.column_stack([table[f'q{j + 1}'] for j in range(n)])
        s = np.column_stack([table[f's{j + 1}'] for j in range(n)])
        theta_hat = np.column_stack([table[f'theta_hat{j + 1}'] for j in range(n_theta)]).reshape(rows, n_theta)
        data = model.createData()
        kinetic = np.array([pin.computeKineticEnergy(model, data, qk, sk) for qk, sk in zip(q, s, strict=True)],
                           dtype=np.float64).reshape(rows)
        table['V'] = lyapunov_rows(kinetic, table['P_c'], table['P_r'], theta_hat - truth, L_d)


# ---------------------------------------------------------------------------------------------------------
# θ_true


def controller_regressor(controller_params: Mapping[str, Any]) -> Regressor:
    """The controller's regressor, without the rest of a controller.

    Its parameterization over its own URDF model (link lengths scaled by ``kinematic_scale``), as
    :class:`~dual_space_controller.core.controller.DualSpaceController` builds it.
    """
    v = controller_params
    model = load_urdf_model(resolve_config_path(v['urdf_file']), v['joint_names'])
    if v['kinematic_scale'] != 1.0:
        scale_link_lengths(model, float(v['kinematic_scale']))
    return Regressor(model, v['adaptation.parameterization'])


def true_theta(reg: Regressor, plant: ScaraPlant) -> Array:
    """θ_true = K π_true: the plant's true inertial parameters in the controller's parameterization.

    NaN (``reg.size`` of them) when the map does not apply (the plant has other joints than the controller).
    """
    try:
        return np.asarray(reg.base_from_inertial(plant.true_inertial_parameters()), dtype=np.float64)
    except ValueError:
        return np.full(reg.size, math.nan)


# ---------------------------------------------------------------------------------------------------------
# From a recording


def _dt_from_stamps(stamps: Sequence[int]) -> float:
    """The control period (s) as the median spacing of the joint-state stamps, rounded to whole ns."""
    if len(stamps) < 2:
        raise RunTableError('cannot derive the control period: fewer than two joint states')
    d = np.diff(np.asarray(sorted(stamps), dtype=np.int64))
    d = d[d > 0]
    if d.size == 0:
        raise RunTableError('cannot derive the control period: every joint state has the same stamp')
    return float(round(float(np.median(d)))) * 1e-9


def build_table(rec: Recording, mode: str, *, controller_params: Mapping[str, Any] | None = None,
                plant_params: Mapping[str, Any] | None = None, true_camera: Mapping[str, Any] | None = None,
                progress: Progress | None = None) -> tuple[dict[str, Array], Array]:
    """The time series of a decoded recording with whatever truth is known; returns (table, θ_true).

    ``controller_params``, ``plant_params``: validated flat parameters; ``true_camera``: the simulator's camera
    parameters (those of :func:`~dual_space_controller.core.camera_model.camera_from_params`); see the module
    docstring for what each missing piece does. ``progress`` counts :data:`TABLE_UNITS` per controller state.
    Raises RunTableError when nothing can be tabulated.
    """
    from dual_space_controller.ros.messages import period_ns  # rclpy stays off the offline loop's import path

    layout = rec.layout
    if layout is None or not rec.states:
        raise RunTableError('no controller_state messages were recorded: nothing to report')
    try:
        n, m, n_theta = layout.size('tau'), layout.size('x') // 2, layout.size('theta_hat')
    except StateLayoutError as e:
        raise RunTableError(str(e)) from e
    if n == 0 or m == 0:
        raise RunTableError(f'controller_state has no tau[..] or x[..] entries (it has {len(layout)} fields)')
    js = {s: (q, v, e) for s, q, v, e in rec.joint_states}
    if not js:
        raise RunTableError("no joint states with the controller's joints were recorded")
    js_stamps = sorted(js)
    next_stamp = dict(itertools.pairwise(js_stamps))
    t0 = js_stamps[0]
    dt = float(controller_params['control_period']) if controller_params else _dt_from_stamps(js_stamps)
    dt_ns = period_ns(dt)

    truth = np.full(n_theta, math.nan)
    model = None
    L_d = np.full(n_theta, math.nan)
    if controller_params is not None and plant_params is not None:
        plant = ScaraPlant.from_params(plant_params)
        truth = true_theta(controller_regressor(controller_params), plant)
        L_d = np.asarray(controller_params['adaptation.L_d'], dtype=np.float64)
        model = plant.model
    have_markers = bool(rec.markers)
    cams = camera_from_params(dict(true_camera), '') if true_camera and have_markers else None
    nan_r = np.full(2, math.nan)
    x_at, th_at = layout.slice('x'), layout.slice('theta_hat')
    cols = timeseries_columns(n, m, n_theta)
    rows: list[list[float]] = []
    for stamp, vec in rec.states:
        if progress is not None:
            progress.advance(TABLE_UNITS)
        nxt = next_stamp.get(stamp)
        if stamp not in js or nxt is None or (have_markers and stamp not in rec.markers):
            continue
        q, v, _ = js[stamp]
        effort = js[nxt][2]
        out = layout.step_output(vec)
        theta_hat = np.asarray(vec[th_at], dtype=np.float64)
        x_meas = np.asarray(vec[x_at], dtype=np.float64)
        r_true = rec.markers[stamp] if have_markers else nan_r
        t = round(stamp / dt_ns) * dt if mode == 'lockstep' else (stamp - t0) * 1e-9
        # x_true is x_meas until fill_truth_columns projects the markers; V is filled there too
        rows.append(row_from_step(t, q, v, x_meas, x_meas, r_true, effort, theta_hat, out, math.nan))
    if not rows:
        raise RunTableError('no complete control step was recorded (a controller_state with its joint state and '
                            'the next joint state' + (' and the marker' if have_markers else '') + ')')
    arr = np.array(rows, dtype=np.float64)
    table = {c: arr[:, j] for j, c in enumerate(cols)}
    fill_truth_columns(table, n, m, n_theta, cameras=cams, model=model, truth=truth, L_d=L_d)
    return table, truth


def scenario_table(rec: Recording, scn: Scenario, mode: str, progress: Progress | None = None
                   ) -> tuple[dict[str, Array], dict[str, Any]]:
    """:func:`build_table` with the scenario's whole truth (plant, camera), and the run's meta (``run_meta``)."""
    table, truth = build_table(rec, mode, controller_params=scn.controller, plant_params=scn.plant,
                               true_camera=scn.camera, progress=progress)
    return table, run_meta(scn, truth)
