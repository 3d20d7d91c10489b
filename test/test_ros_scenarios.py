"""Issue 6 on the ROS graph: the redundant 3-joint arm converges through the nodes (equal to the offline loop),
and a sweep's best parameter set is what the controller node runs with.

Each test has its own ROS_DOMAIN_ID (``ros_domain``), DDS on loopback, and leaves no process behind.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from conftest import REPO, ros_env
from rcl_interfaces.srv import GetParameters
from rclpy.context import Context
from rclpy.node import Node
from rclpy.utilities import try_shutdown

from dual_space_controller.core.params import read_param_file
from dual_space_controller.ros import process as ros_process
from dual_space_controller.tools.experiment import run_experiment
from dual_space_controller.tools.offline import run_offline
from dual_space_controller.tools.scenario import load_scenario

pytestmark = pytest.mark.ros

#: Simulated seconds of the 3R run: t_v = 1.15 s, t_r = 1.54 s, image error 2.4e-7 V at 4 s (offline loop).
PLANAR3_DURATION = 4.0
#: "Converged": the controller's image error at the end (V): 1e-4 % of the 0.13 V view.
PLANAR3_FINAL_ERROR = 1e-5
#: The 3R arm's initial estimate comes from its URDF through the numerical base-parameter map, which samples
#: pinocchio's global random generator (``pin.randomConfiguration`` in ``regressor.base_parameter_map``): every
#: construction of a controller in one process draws other samples, so the node's θ_hat0 and the offline
#: loop's differ in the last bits (measured 1e-16). Those differences are all the graph adds (the SCARA's
#: planar set is analytic: exactly equal, test_ros_graph.py). Bounds of what they grow to over 4 s, with
#: margin: θ_hat0 and q to rounding, the torque through the regressor and the region Hessian (measured 1.8e-13).
THETA0_TOL = 1e-14
Q_TOL = 1e-13           # rad, rad/s
TAU_TOL = 1e-10         # N m, also theta_hat, V_hat


def test_three_joint_arm_converges_through_the_ros_graph_equal_to_the_offline_loop(ros_domain,
                                                                                   no_leftover_processes, tmp_path):
    """config/scenarios/planar3.yaml (config/planar3.urdf, 3 joints, a 2-D image point: J_m^+ a right
    pseudo-inverse, 7 base parameters from the URDF) in lockstep, the three nodes in one process: every joint
    state, applied effort, command and controller_state value equals the offline loop's for the same YAML
    (compared from the recorded messages) up to the last-bit difference of θ_hat0 (see THETA0_TOL), and the
    arm reaches, sees and converges."""
    scn = load_scenario('planar3')
    res = run_experiment(scn, 'lockstep', PLANAR3_DURATION, tmp_path, in_process=True)
    assert res.status == 0, res.errors
    off = run_offline(scn, PLANAR3_DURATION).table
    rec = res.recording
    steps = off['t'].shape[0]
    # the plant publishes states 0..K+1 (the last carries the final torque) and the controller answers each
    assert len(rec.joint_states) == len(rec.states) == len(rec.commands) == steps + 1
    q = np.array([j[1] for j in rec.joint_states])
    v = np.array([j[2] for j in rec.joint_states])
    effort = np.array([j[3] for j in rec.joint_states])
    n = 3
    names = rec.state_names
    assert names is not None
    vec = np.array([s[1] for s in rec.states[:steps]])

    def col(name: str) -> np.ndarray:
        return vec[:, names.index(name)]

    n_theta = sum(1 for x in names if x.startswith('theta_hat['))
    assert n_theta == 7
    np.testing.assert_allclose([col(f'theta_hat[{i}]')[0] for i in range(n_theta)],
                               [off[f'theta_hat{i + 1}'][0] for i in range(n_theta)], rtol=0, atol=THETA0_TOL)
    for j in range(n):
        np.testing.assert_allclose(q[:steps, j], off[f'q{j + 1}'], rtol=0, atol=Q_TOL)
        np.testing.assert_allclose(v[:steps, j], off[f'dq{j + 1}'], rtol=0, atol=Q_TOL)
        np.testing.assert_allclose(effort[1:, j], off[f'effort{j + 1}'], rtol=0, atol=TAU_TOL)  # state k+1: torque k
        np.testing.assert_allclose([c[j] for c in rec.commands[:steps]], off[f'tau{j + 1}'], rtol=0, atol=TAU_TOL)
    for i in range(n_theta):
        np.testing.assert_allclose(col(f'theta_hat[{i}]'), off[f'theta_hat{i + 1}'], rtol=0, atol=TAU_TOL)
    np.testing.assert_array_equal(col('phase'), off['phase'])
    for name, other in (('image_error', 'image_error'), ('x_d[0]', 'x_dh'), ('x_d[1]', 'x_dv'), ('V_hat', 'V_hat')):
        np.testing.assert_allclose(col(name), off[other], rtol=0, atol=TAU_TOL, err_msg=name)
    t = col('t')
    assert np.isfinite(col('t_v')[-1]) and np.isfinite(col('t_r')[-1])
    dq = max(float(np.max(np.abs(q[:steps, j] - off[f'q{j + 1}']))) for j in range(n))
    dtau = max(float(np.max(np.abs(np.array([c[j] for c in rec.commands[:steps]]) - off[f'tau{j + 1}'])))
               for j in range(n))
    print(f"planar3 through the graph: {steps} steps, largest difference to the offline loop {dq:.2g} rad, "
          f"{dtau:.2g} N m; t_v = {col('t_v')[-1]:.3f} s, t_r = {col('t_r')[-1]:.3f} s, final image error "
          f"{col('image_error')[-1]:.3g} V")
    assert 0 < col('t_v')[-1] <= col('t_r')[-1] < t[-1]
    assert col('phase')[-1] == 2.0 and col('image_error')[-1] < PLANAR3_FINAL_ERROR


def _stop(proc: subprocess.Popen) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    _out, err = proc.communicate()
    return proc.returncode, err


def test_sweep_best_parameter_file_is_loaded_by_the_controller_node(ros_domain, no_leftover_processes, tmp_path):
    """A 3 x 3 sweep (k_p 30/50/80, alpha_x 0.1/0.2/0.3, 3 s each) writes best.yaml; a controller node process
    started with ``--params-file best.yaml`` reports exactly those values through its get_parameters service
    (and the defaults for the rest); it stops cleanly on SIGINT."""
    out = tmp_path / 'sweep'
    # the sweep as its own process (its spawn pool's resource tracker lives as long as its parent)
    args = ['--set', 'gains.k_p=30,50,80', '--set', 'gains.alpha_x=0.1:0.3:3', '--duration', '3', '--out', str(out),
            '--processes', '2']
    r = subprocess.run([sys.executable, '-c', 'import sys; from dual_space_controller.tools.study.sweep import '
                        f'sweep_main; sys.exit(sweep_main({args!r}))'], cwd=REPO, env=ros_env(ros_domain),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    print(r.stdout.strip().splitlines()[-1])
    best = read_param_file(out / 'best.yaml')['controller']
    assert set(best) == {'gains.k_p', 'gains.alpha_x'}
    proc = subprocess.Popen([sys.executable, '-m', 'dual_space_controller.ros.controller_node', '--ros-args',
                             '--params-file', str(out / 'best.yaml')], cwd=REPO, env=ros_env(ros_domain),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ctx = Context()
    node = None
    try:
        rclpy.init(args=['test'], context=ctx)
        node = Node('probe', context=ctx)
        ex = ros_process.make_executor('single', context=ctx)
        ex.add_node(node)
        client = node.create_client(GetParameters, '/controller/get_parameters')
        assert client.wait_for_service(timeout_sec=60.0), 'the controller node did not come up'
        fut = client.call_async(GetParameters.Request(names=['gains.k_p', 'gains.alpha_x', 'gains.K_v']))
        end = time.monotonic() + 10.0
        while not fut.done():
            assert time.monotonic() < end, 'get_parameters timed out'
            ex.spin_once(timeout_sec=0.05)
        k_p, alpha_x, K_v = fut.result().values
        print(f"best.yaml: {best}; the node reports gains.k_p = {k_p.double_value}, "
              f"gains.alpha_x = {alpha_x.double_value}")
        assert k_p.double_value == best['gains.k_p'] and alpha_x.double_value == best['gains.alpha_x']
        assert list(K_v.double_array_value) == [8.0, 3.0]
        ex.remove_node(node)
        ex.shutdown()
    finally:
        if node is not None:
            node.destroy_node()
        try_shutdown(context=ctx)
        status, err = _stop(proc)
    assert status == 0 and 'Traceback' not in err, err[-2000:]
