"""The paper's two experiments in the offline closed loop, the vision-only variant, and parameter errors."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO, two_point_world

from dual_space_controller.core.config import build_config
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.core.params import write_param_file
from dual_space_controller.tools.offline import run_offline
from dual_space_controller.tools.scenario import load_scenario

# The convergence figure: RMS of ||x - x_d|| over the last 2 s of a 20 s run.
RMS_TARGET = 1e-4   # V
# V of (28) never rises in continuous time; with a zero-order hold at 1 kHz it may rise by O(dt^2) per
# step. Measured: 0 (line) and 8e-8 (ellipse); the bound leaves an order of magnitude and stays far below
# the values of V itself (~1e-2 .. 1).
V_RISE_TOL = 1e-6
# theta_hat stays bounded: within a factor of 3 of the true parameters' scale.
THETA_BOUND = 3.0


@pytest.fixture(scope='module', params=['line', 'ellipse'])
def experiment(request):
    scn = load_scenario(request.param)
    return request.param, run_offline(scn)


def test_starts_outside_the_view_reaches_then_sees_and_converges(experiment):
    _, res = experiment
    m, tb = res.metrics, res.table
    assert tb['visible'][0] == 0.0 and tb['phase'][0] == 0, 'the start must be outside the field of view'
    assert m['reached_cartesian_region'] and m['entered_image_region']
    assert 0 < m['t_v'] <= m['t_r'], 'the feature enters the image region before the Cartesian region is reached'
    assert m['image_error_rms_last_2s'] < RMS_TARGET, m['image_error_rms_last_2s']
    # phases appear in order reaching -> transition -> tracking
    ph = tb['phase']
    first = [int(np.flatnonzero(ph == p)[0]) for p in (0, 1, 2)]
    assert first == sorted(first)


def test_theta_hat_stays_bounded(experiment):
    _, res = experiment
    theta = np.column_stack([res.table[f'theta_hat{j}'] for j in (1, 2, 3)])
    scale = np.max(np.abs(res.metrics['theta_true']))
    assert np.all(np.isfinite(theta)) and np.max(np.abs(theta)) < THETA_BOUND * scale


def test_lyapunov_function_does_not_rise(experiment):
    """V (28) does not rise between control steps beyond the sampling tolerance.

    The only exception is a trajectory-clock event: for the ellipse x_d_dot jumps from 0 to -A_h k at t_r,
    so s and V may jump there; those steps are reported separately and excluded.
    """
    name, res = experiment
    m = res.metrics
    assert m['v_max_rise'] <= V_RISE_TOL, m['v_max_rise']
    assert m['V_final'] < 0.1 * m['V_initial']
    if name == 'line':
        assert m['v_rise_at_clock_events'] <= V_RISE_TOL   # the line's x_d_dot is continuous at t_r


def test_vision_only_variant_from_outside_the_view_makes_no_progress():
    """Without the Cartesian region (image-only), nothing pulls the arm toward the view: it stays put."""
    scn = load_scenario('line', overrides={'controller': {'controller_type': 'image_only'}})
    res = run_offline(scn, 3.0)
    tb = res.table
    assert not res.metrics['entered_image_region']
    assert np.all(tb['visible'] == 0.0)
    moved = np.hypot(tb['r_x'] - tb['r_x'][0], tb['r_y'] - tb['r_y'][0]).max()
    assert moved < 1e-9, moved
    # the dual-space controller from the same start gets there
    assert run_offline(load_scenario('line'), 3.0).metrics['entered_image_region']


def test_vision_only_variant_converges_when_started_in_view():
    q0 = _ik(np.array([0.45, 0.20]))  # in view, outside the Cartesian region's centre
    scn = load_scenario('line', overrides={'controller': {'controller_type': 'image_only'},
                                           'scara_plant': {'initial_position': q0.tolist()}})
    res = run_offline(scn, 8.0)
    assert res.table['visible'][0] == 1.0
    assert res.metrics['image_error_rms_last_2s'] < RMS_TARGET


def _ik(target):
    from dual_space_controller.core.kinematics import ArmKinematics, load_urdf_model

    kin = ArmKinematics(load_urdf_model(REPO / 'config' / 'scara.urdf', ['joint1', 'joint2']), 'tool')
    q = np.array([0.0, 1.2])
    for _ in range(50):
        r, J, _ = kin.update(q, np.zeros(2))
        q = q + np.linalg.solve(J, target - r)
    return q


@pytest.mark.parametrize('param, value, name', [
    ('image_region.N_h', 21, 'image_region.N_h'),
    ('image_region.N_l', 3, 'image_region.N_l'),
    ('gains.k_p', -1.0, 'gains.k_p'),
    ('gains.alpha_x', 0.0, 'gains.alpha_x'),
    ('gains.K_v', [8.0, -3.0], 'gains.K_v'),
    ('adaptation.L_d', [0.5, 0.0, 0.5], 'adaptation.L_d'),
    ('image_region.x_hR', [-0.56], 'image_region.x_hR'),      # x_d starts at -0.55: not contained
    ('image_region.x_vB', [0.72], 'image_region.x_vB'),
    ('cartesian_region.half_width', [0.07, 0.07], 'cartesian_region.half_width'),  # pokes out of the view
    ('cartesian_region.center', [0.30, 0.18], 'cartesian_region.half_width'),
    ('trajectory.origin', [-0.55, 0.71, 0.0], 'trajectory.origin'),
    ('trajectory.type', 'spiral', 'trajectory.type'),
    ('gains.k_pp', 1.0, 'gains.k_pp'),
    ('gains.k_p', 'fast', 'gains.k_p'),
    ('adaptation.theta_hat0', [0.1, 0.2], 'adaptation.theta_hat0'),   # 3 values for planar_2link
    ('adaptation.L_d', [0.5, 0.5], 'adaptation.L_d'),                  # one value or 3
    ('gains.k_p', 1e9, 'gains.k_p'),                                    # beyond its range
    ('torque_limit', [30.0, 10.0], 'torque_limit'),                     # above the URDF effort limit
])
def test_invalid_parameter_files_name_the_parameter(tmp_path, param, value, name):
    f = tmp_path / 'bad.yaml'
    write_param_file(f, {'controller': {param: value}})
    with pytest.raises(ConfigError) as e:
        scn = load_scenario('line', [f])
        build_config(scn.controller)
    assert e.value.name == name and name in str(e.value)


def test_ellipse_trajectory_leaving_the_boundaries_is_refused():
    with pytest.raises(ConfigError, match=r'image_region\.x_hL'):
        build_config({'trajectory.type': 'ellipse', 'trajectory.amplitude': [0.07, 0.028]})


def test_garbage_parameter_file(tmp_path):
    f = tmp_path / 'garbage.yaml'
    f.write_text('controller: [this is: not: a mapping\n')
    with pytest.raises(ConfigError, match='params_file'):
        load_scenario('line', [f])
    f.write_text('controller:\n  gains: {k_p: 1.0}\n')
    with pytest.raises(ConfigError, match='ros__parameters'):
        load_scenario('line', [f])


def test_simulate_cli_writes_the_interface_files(tmp_path):
    out = tmp_path / 'run'
    r = subprocess.run([sys.executable, '-m', 'dual_space_controller.tools.simulate', '--scenario', 'ellipse',
                        '--duration', '2.5', '--out', str(out)], cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / 'metrics.json').read_text())
    for k in ('t_v', 't_r', 'image_error_rms_last_2s', 'image_error_max_last_2s', 'tau_peak', 'tau_jump_max',
              'theta_hat_final', 'v_max_rise'):
        assert k in m
    with open(out / 'timeseries.csv') as fh:
        header = next(csv.reader(fh))
        rows = sum(1 for _ in fh)
    for c in ('t', 'q1', 'q2', 'dq1', 'dq2', 'x_h', 'x_v', 'x_dh', 'x_dv', 'tau1', 'tau2', 'V', 'phase'):
        assert c in header
    assert rows == 2501
    for png in ('cartesian_path', 'image_path', 'tracking_errors', 'torque', 'theta_hat', 'lyapunov'):
        assert (out / f'{png}.png').stat().st_size > 10_000


def test_simulate_cli_fails_with_the_parameter_on_stderr(tmp_path):
    f = tmp_path / 'bad.yaml'
    write_param_file(f, {'controller': {'image_region.N_h': 19}})
    r = subprocess.run([sys.executable, '-m', 'dual_space_controller.tools.simulate', '--params-file', str(f),
                        '--out', str(tmp_path / 'o')], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and 'image_region.N_h' in r.stderr
    r = subprocess.run([sys.executable, '-m', 'dual_space_controller.tools.simulate', '--params-file',
                        str(tmp_path / 'missing.yaml')], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and 'missing.yaml' in r.stderr


def _pinhole_overrides():
    """A tilted pinhole camera (depth varies over the plane, so J_I depends on r and J_I_dot != 0)."""
    import math

    from dual_space_controller.core.camera_model import PinholeCamera

    rpy = [math.pi + 0.03, -0.02, -math.radians(20.0)]
    cam = PinholeCamera([1.0, -1.0], [-0.57, 0.69], [0.42, 0.18, 1.0], rpy)
    shift = cam.project(np.array([0.42, 0.18])) - np.array([-0.57, 0.69])
    pp = (np.array([-0.57, 0.69]) - shift).tolist()   # r_o still maps to x_o
    return {'model': ['pinhole'], 'rpy': rpy, 'principal_point': pp}


@pytest.mark.parametrize('name', ['line', 'ellipse'])
def test_tilted_pinhole_camera_converges(name):
    ov = _pinhole_overrides()
    scn = load_scenario(name, overrides={'psd_camera': ov,
                                         'controller': {f'camera.{k}': v for k, v in ov.items()}})
    ctrl_cam = build_config(scn.controller).cameras
    r = np.array([0.44, 0.2])
    assert np.abs(ctrl_cam.jacobian_dot(r, np.array([0.1, 0.05]))).max() > 1e-3   # exercised: J_I varies
    res = run_offline(scn)
    assert res.metrics['image_error_rms_last_2s'] < RMS_TARGET
    assert res.metrics['v_max_rise'] <= V_RISE_TOL


def test_two_feature_points_from_two_cameras_converge():
    """m = 2: two cameras of the same marker; x_d of the second is the first's mapped through the plane."""
    scn = load_scenario('line', overrides=two_point_world())
    res = run_offline(scn, 12.0)
    m = res.metrics
    assert m['reached_cartesian_region'] and m['entered_image_region']
    assert m['image_error_rms_last_2s'] < RMS_TARGET   # over both points
    assert 'x_h_2' in res.table and np.isfinite(res.table['x_meas_h_2'][-1])


def test_redundant_three_joint_arm_converges():
    """A planar 3R arm (n = 3 > p = 2): right pseudo-inverse, null-space motion damped through s."""
    res = run_offline(load_scenario('planar3'))
    m, tb = res.metrics, res.table
    assert tb['visible'][0] == 0.0
    assert m['reached_cartesian_region'] and m['entered_image_region']
    assert m['image_error_rms_last_2s'] < RMS_TARGET
    assert m['v_max_rise'] <= V_RISE_TOL
    assert len(m['theta_hat_final']) == 7 and np.all(np.isfinite(m['theta_hat_final']))
    # the null-space velocity is damped: joint speeds settle to what the slow line needs
    assert np.max(np.abs([tb[f'dq{j}'][-1] for j in (1, 2, 3)])) < 0.05


def test_unknown_scenario_lists_the_known_ones():
    with pytest.raises(ConfigError, match='ellipse'):
        load_scenario('spiral')


def test_controller_yaml_lists_every_parameter_at_its_default():
    from dual_space_controller.core.config import CONTROLLER_PARAMS
    from dual_space_controller.core.params import read_param_file

    listed = read_param_file(REPO / 'config' / 'controller.yaml')['controller']
    for spec in CONTROLLER_PARAMS:
        assert spec.name in listed, spec.name
        assert spec.validate(listed[spec.name]) == spec.validate(spec.default), spec.name
