"""The control step: analytic q_ddot_r, the float evaluators against the reference formulas, (24)-(25)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dual_space_controller.core.config import build_config
from dual_space_controller.core.controller import DualSpaceController, Phase
from dual_space_controller.core.errors import MeasurementError
from dual_space_controller.core.regions import (
    cartesian_potential,
    cartesian_region,
    cartesian_region_error,
    cartesian_region_error_rate,
    cartesian_terms,
    image_geometry,
    image_potential,
    image_terms,
    reference_acceleration,
    reference_velocity,
    region_error,
    region_error_rate,
    region_function,
    u_rate,
)
from dual_space_controller.core.trajectory import TrajectoryClock

LOWER = np.array([-0.635, 0.625, -0.64, 0.62])
UPPER = np.array([-0.505, 0.755, -0.50, 0.76])

# The float evaluator and the array functions compute the same expressions in a different order: they agree
# to a few ulps of the largest term (the N = 20 gradient reaches ~1e3 near the boundary).
EVAL_RTOL = 1e-12


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-0.70, 0.80), min_size=4, max_size=4),
       st.lists(st.floats(-0.3, 0.3), min_size=12, max_size=12))
def test_image_terms_equal_the_reference_formulas(xs, vs):
    x = np.array([-0.57, 0.69, -0.57, 0.69]) + (np.array(xs) - 0.05) * 0.1
    x_d = np.array([-0.55, 0.71, -0.58, 0.68])
    x_d_dot, x_d_ddot, x_dot = np.array(vs[:4]), np.array(vs[4:8]) * 10, np.array(vs[8:])
    it = image_terms(x, x_d, x_d_dot, x_d_ddot, x_dot, LOWER, UPPER, 20, 2, 0.002, 0.1)
    geo = image_geometry(x, x_d, LOWER, UPPER)
    ref = {}
    for N, a, key in ((20, 0.002, 'h'), (2, 0.1, 'l')):
        f, g = region_function(geo, N)
        ref[key] = (f, region_error(f, g, a), image_potential(f, a))
    x_a_dot = reference_velocity(x_d_dot, geo)
    u_dot = u_rate(x_dot, x_a_dot, geo)
    xi_dot = sum(region_error_rate(*region_function(geo, N), geo, u_dot, x_d_dot, N, a)
                 for N, a in ((20, 0.002), (2, 0.1)))
    np.testing.assert_allclose(it.dxi_h, ref['h'][1], rtol=EVAL_RTOL, atol=1e-15)
    np.testing.assert_allclose(it.dxi_l, ref['l'][1], rtol=EVAL_RTOL, atol=1e-15)
    np.testing.assert_allclose(it.xi_dot, xi_dot, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(it.x_a_dot, x_a_dot, rtol=EVAL_RTOL, atol=1e-15)
    np.testing.assert_allclose(it.x_a_ddot, reference_acceleration(x_d_dot, x_d_ddot, geo, u_dot),
                               rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(it.f_h, ref['h'][0], rtol=EVAL_RTOL, atol=1e-15)
    assert it.potential == pytest.approx(ref['h'][2] + ref['l'][2], rel=EVAL_RTOL)
    assert it.inside == bool((ref['h'][0] < 0).all())


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-0.3, 0.3), min_size=4, max_size=4))
def test_cartesian_terms_equal_the_reference_formulas(vals):
    c, w = np.array([0.42, 0.18]), np.array([0.045, 0.045])
    r, r_dot = c + np.array(vals[:2]) * 0.5, np.array(vals[2:])
    ct = cartesian_terms(r, r_dot, c, w)
    f, g = cartesian_region(r, c, w)
    np.testing.assert_allclose(ct.deps_r, cartesian_region_error(f, g), rtol=EVAL_RTOL)
    np.testing.assert_allclose(ct.deps_r_dot, cartesian_region_error_rate(f, g, r_dot, w), rtol=1e-10)
    assert ct.potential == pytest.approx(cartesian_potential(f), rel=EVAL_RTOL)
    assert ct.inside == bool((f <= 0).all())


def _controller(**over):
    return DualSpaceController(build_config(over))


def _path(t, q0, a):
    """A smooth joint path q(t) and its velocity."""
    q = q0 + a[0] * np.sin(1.1 * t) + a[1] * t
    q_dot = a[0] * 1.1 * np.cos(1.1 * t) + a[1]
    return q, q_dot


# q_dot_r along the path is a smooth function of time away from region boundaries and the x = x_d switch:
# a central difference with h = 1e-6 s agrees with the analytic q_ddot_r to ~1e-6 relative (truncation
# h^2 * d3 q_dot_r and rounding 1e-16 * |q_dot_r| / h).
QDD_H = 1e-6
QDD_RTOL = 1e-5


@pytest.mark.parametrize('where, q0, moving', [
    ('reaching (outside both regions)', np.array([0.0, np.deg2rad(100.0)]), False),
    ('tracking (inside both, x_d moving)', None, True),
    ('transition band', None, False),
])
def test_q_ddot_r_is_the_time_derivative_of_q_dot_r(where, q0, moving):
    ctrl = _controller(**{'trajectory.type': 'ellipse'})
    cam = ctrl.cfg.camera
    if q0 is None:
        # find q with the end effector inside the Cartesian region (tracking) or just outside it (transition)
        target = np.array([0.42, 0.18]) + (np.array([0.0, 0.0]) if moving else np.array([0.052, 0.0]))
        q0 = _ik(ctrl, target)
    a = (np.array([0.02, -0.015]), np.array([0.004, 0.003]))
    tau0 = 0.7  # clock time (s) of the ellipse at the path's t = 0

    def qdr(t):
        q, q_dot = _path(t, q0, a)
        x = cam.project(ctrl.kin.position(q))
        state = ctrl.initial_state()
        state = type(state)(theta_hat=state.theta_hat, clock=TrajectoryClock(tau0 + (t if moving else 0.0), 0.0))
        # (22): x_d moves with the clock only while it runs
        _, _, out = ctrl.step(state, 0.0, q, q_dot, x)
        return out

    out = qdr(0.0)
    if moving:
        assert out.phase == Phase.TRACKING and out.running and np.any(out.x_d_dot != 0)
    elif where.startswith('transition'):
        assert out.phase == Phase.TRANSITION and np.any(out.deps_r != 0) and np.any(out.dxi_l != 0)
    else:
        assert out.phase == Phase.REACHING
    fd = (qdr(QDD_H).q_dot_r - qdr(-QDD_H).q_dot_r) / (2 * QDD_H)
    np.testing.assert_allclose(out.q_ddot_r, fd, rtol=QDD_RTOL, atol=1e-7 * max(1.0, np.abs(fd).max()))


def _ik(ctrl, target):
    """Elbow-up inverse kinematics of the default SCARA by Newton steps on the controller's own model."""
    q = np.array([0.0, 1.2])
    for _ in range(50):
        r, J, _ = ctrl.kin.update(q, np.zeros(2))
        q = q + np.linalg.solve(J, target - r)
    return q


def test_torque_and_adaptation_follow_24_and_25():
    ctrl = _controller()
    q, q_dot = _ik(ctrl, np.array([0.43, 0.19])), np.array([0.1, -0.2])
    x = ctrl.cfg.camera.project(ctrl.kin.position(q))
    st0 = ctrl.initial_state()
    tau, st1, out = ctrl.step(st0, 0.0, q, q_dot, x)
    cfg = ctrl.cfg
    _, J_m, _ = ctrl.kin.update(q, q_dot)
    J_I = cfg.camera.jacobian(out.r)
    xi = out.dxi_h + out.dxi_l
    expected = (cfg.k_p * cfg.alpha_x * J_m.T @ J_I.T @ xi - cfg.k_p * cfg.alpha_r * J_m.T @ out.deps_r
                - cfg.K_v * out.s + out.Y_d @ st0.theta_hat)
    np.testing.assert_allclose(tau, expected, rtol=1e-12)
    np.testing.assert_allclose(st1.theta_hat, st0.theta_hat - cfg.dt * cfg.L_d * (out.Y_d.T @ out.s), rtol=1e-12)
    # (23): s = q_dot - J_m^+ (J_I^+ x_a_dot + α_x J_I^T ξ - α_r ε)
    w = np.linalg.solve(J_I, out.x_a_dot) + cfg.alpha_x * J_I.T @ xi - cfg.alpha_r * out.deps_r
    np.testing.assert_allclose(out.s, q_dot - np.linalg.solve(J_m, w), rtol=1e-10)


def test_invisible_feature_is_outside_the_image_region_and_freezes_the_clock():
    ctrl = _controller()
    q = _ik(ctrl, np.array([0.42, 0.18]))
    st0 = ctrl.initial_state()
    _, st1, out = ctrl.step(st0, 0.0, q, np.zeros(2), np.array([np.nan, np.nan]))
    assert not out.visible and not out.in_image_region and not out.running
    assert not out.dxi_h.any() and not out.dxi_l.any()
    assert st1.clock.tau == 0.0 and st1.clock.t_r is None
    _, st2, out2 = ctrl.step(st0, 0.0, q, np.zeros(2), ctrl.cfg.camera.project(ctrl.kin.position(q)))
    assert out2.running and st2.clock.tau == pytest.approx(ctrl.cfg.dt) and st2.clock.t_r == 0.0


def test_bad_measurements_are_rejected():
    ctrl = _controller()
    st0 = ctrl.initial_state()
    with pytest.raises(MeasurementError):
        ctrl.step(st0, 0.0, np.zeros(3), np.zeros(2), np.zeros(2))
    with pytest.raises(MeasurementError):
        ctrl.step(st0, 0.0, np.zeros(2), np.zeros(2), np.zeros(4))


def test_torque_limit_saturates():
    ctrl = _controller(torque_limit=[0.5, 0.25])
    tau, _, out = ctrl.step(ctrl.initial_state(), 0.0, np.array([0.0, np.deg2rad(100.0)]), np.zeros(2),
                            np.array([np.nan, np.nan]))
    assert np.all(np.abs(tau) <= [0.5, 0.25]) and np.any(np.abs(out.tau_raw) > [0.5, 0.25])


@settings(max_examples=150, deadline=None)
@given(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0),
       st.floats(0.0, 3.0), st.booleans())
def test_float_path_equals_the_array_path(dx, dy, v0, v1, tau, visible):
    """The float specialisation (2 joints, one affine camera) computes what the general array path does."""
    fast, general = _controller(**{'trajectory.type': 'ellipse'}), _controller(**{'trajectory.type': 'ellipse'})
    assert fast._fast
    general._fast = False
    q = _ik(fast, np.array([0.42 + dx, 0.18 + dy]))
    q_dot = np.array([v0, v1])
    x = fast.cfg.camera.project(fast.kin.position(q)) if visible else np.array([np.nan, np.nan])
    st0 = fast.initial_state()
    st0 = type(st0)(theta_hat=st0.theta_hat, clock=TrajectoryClock(tau, 0.0))
    _, s_fast, o_fast = fast.step(st0, 0.0, q, q_dot, x)
    _, s_gen, o_gen = general.step(st0, 0.0, q, q_dot, x)
    for name in ('tau', 'q_dot_r', 'q_ddot_r', 's', 'theta_dot'):
        np.testing.assert_allclose(getattr(o_fast, name), getattr(o_gen, name), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(s_fast.theta_hat, s_gen.theta_hat, rtol=1e-14)
