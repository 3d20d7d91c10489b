"""The control step: analytic q_ddot_r, the float evaluators against the reference formulas, (24)-(25)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from dual_space_controller.core.config import build_config
from dual_space_controller.core.controller import DualSpaceController, Phase, lyapunov, lyapunov_rows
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
from dual_space_controller.tools.offline import run_offline
from dual_space_controller.tools.scenario import load_scenario

LOWER = np.array([-0.635, 0.625, -0.64, 0.62])
UPPER = np.array([-0.505, 0.755, -0.50, 0.76])

# The float evaluator and the array functions compute the same expressions in a different order: they agree
# to a few ulps of the largest term (the N = 20 gradient reaches ~1e3 near the boundary).
EVAL_RTOL = 1e-12


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-0.70, 0.80), min_size=4, max_size=4),
       st.lists(st.floats(-0.3, 0.3), min_size=12, max_size=12), st.sampled_from([1, 2]))
def test_image_terms_equal_the_reference_formulas(xs, vs, m):
    """m = 2 runs the general loop, m = 1 its unrolled form."""
    k = 2 * m
    x = (np.array([-0.57, 0.69, -0.57, 0.69]) + (np.array(xs) - 0.05) * 0.1)[:k]
    x_d = np.array([-0.55, 0.71, -0.58, 0.68])[:k]
    x_d_dot, x_d_ddot, x_dot = np.array(vs[:4])[:k], (np.array(vs[4:8]) * 10)[:k], np.array(vs[8:])[:k]
    lower, upper = LOWER[:k], UPPER[:k]
    it = image_terms(x, x_d, x_d_dot, x_d_ddot, x_dot, lower, upper, 20, 2, 0.002, 0.1)
    geo = image_geometry(x, x_d, lower, upper)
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
@given(st.lists(st.floats(-0.3, 0.3), min_size=6, max_size=6), st.sampled_from([2, 3]))
def test_cartesian_terms_equal_the_reference_formulas(vals, p):
    """p = 3 runs the general loop, p = 2 its unrolled form."""
    c, w = np.array([0.42, 0.18, 0.1])[:p], np.array([0.045, 0.045, 0.03])[:p]
    r, r_dot = c + np.array(vals[:p]) * 0.5, np.array(vals[3:3 + p])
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
    cam = ctrl.cfg.cameras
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
    x = ctrl.cfg.cameras.project(ctrl.kin.position(q))
    st0 = ctrl.initial_state()
    tau, st1, out = ctrl.step(st0, 0.0, q, q_dot, x)
    cfg = ctrl.cfg
    g = cfg.gains
    _, J_m, _ = ctrl.kin.update(q, q_dot)
    J_I = cfg.cameras.jacobian(out.r)
    xi = out.dxi_h + out.dxi_l
    expected = (g.k_p * g.alpha_x * J_m.T @ J_I.T @ xi - g.k_p * g.alpha_r * J_m.T @ out.deps_r
                - g.K_v * out.s + out.Y_d @ st0.theta_hat)
    np.testing.assert_allclose(tau, expected, rtol=1e-12)
    np.testing.assert_allclose(st1.theta_hat, st0.theta_hat - cfg.control_period * cfg.adaptation.L_d
                               * (out.Y_d.T @ out.s), rtol=1e-12)
    # (23): s = q_dot - J_m^+ (J_I^+ x_a_dot + α_x J_I^T ξ - α_r ε)
    w = np.linalg.solve(J_I, out.x_a_dot) + g.alpha_x * J_I.T @ xi - g.alpha_r * out.deps_r
    np.testing.assert_allclose(out.s, q_dot - np.linalg.solve(J_m, w), rtol=1e-10)


def test_invisible_feature_is_outside_the_image_region_and_freezes_the_clock():
    ctrl = _controller()
    q = _ik(ctrl, np.array([0.42, 0.18]))
    st0 = ctrl.initial_state()
    _, st1, out = ctrl.step(st0, 0.0, q, np.zeros(2), np.array([np.nan, np.nan]))
    assert not out.visible and not out.in_image_region and not out.running
    assert not out.dxi_h.any() and not out.dxi_l.any()
    assert st1.clock.tau == 0.0 and st1.clock.t_r is None
    _, st2, out2 = ctrl.step(st0, 0.0, q, np.zeros(2), ctrl.cfg.cameras.project(ctrl.kin.position(q)))
    assert out2.running and st2.clock.tau == pytest.approx(ctrl.cfg.control_period) and st2.clock.t_r == 0.0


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
    fast, general = _PAIRS['ellipse']
    assert fast.fused_path and not general.fast_path
    r = np.array([0.42 + dx, 0.18 + dy])
    # On the Cartesian region's boundary the rate of Δε_r (18)-(21) jumps (f = (r-c)²/w² - 1 changes sign: the
    # rate is g² v outside, 0 inside), so the last bit of r -- closed form against pinocchio's kinematics -- can
    # put the two paths on different sides and give q_ddot_r an O(1) difference (hypothesis found r_y exactly
    # on it). Such states are not a comparison of the two paths: stay 1e-9 away from the boundary.
    reg = fast.cfg.cartesian_region
    assume(bool(np.all(np.abs((r - reg.center) ** 2 / reg.half_width ** 2 - 1.0) > 1e-9)))
    q = _ik(fast, r)
    q_dot = np.array([v0, v1])
    x = fast.cfg.cameras.project(fast.kin.position(q)) if visible else np.array([np.nan, np.nan])
    st0 = fast.initial_state()
    st0 = type(st0)(theta_hat=st0.theta_hat, clock=TrajectoryClock(tau, 0.0))
    _, s_fast, o_fast = fast.step(st0, 0.0, q, q_dot, x)
    _, s_gen, o_gen = general.step(st0, 0.0, q, q_dot, x)
    _assert_outputs_equal(o_fast, o_gen, s_fast, s_gen)


# ---------------------------------------------------------------------------------------------------------
# The fast path against the general one (and pinocchio) over states of real runs

# Both paths evaluate the same expressions, in closed form or through pinocchio's algorithms: they agree to
# rounding, amplified by the high-order region terms (|∂²f/∂Δx²| up to ~1e5) in q_ddot_r and the torque.
# 1e-12 relative to each quantity's scale (at least 1) is the issue's figure and leaves three orders of
# magnitude above the differences measured (a few 1e-15).
FAST_TOL = 1e-12
VECTOR_FIELDS = ('tau', 'tau_raw', 'r', 'x_d', 'x_d_dot', 'x_a_dot', 'dxi_h', 'dxi_l', 'deps_r', 'f_h', 's',
                 'q_dot_r', 'q_ddot_r', 'Y_d', 'theta_dot', 'x_used')
SCALAR_FIELDS = ('P_c', 'P_r', 'V_hat', 'image_error', 'damping')
FLAG_FIELDS = ('phase', 'visible', 'in_image_region', 'running', 'theta_held')


# In the damped zone of the singularity guard (never entered by the real runs above) B = J_m J_m^T + λ² I is
# ill-conditioned: just below σ_0 = 0.02 m, λ is still ~0 and cond(B) ~ (0.65 / 0.02)² ~ 1e3. q_ddot_r holds
# the inverse twice, so the two closed forms (and pinocchio's J_m against the planar one) differ by rounding
# amplified by up to cond(B)² ~ 1e6, i.e. ~1e-10 relative (measured up to 3e-11 at random states). Deep in the
# zone, with the arm along q1 ~ -0.98 rad, it is more: 1.6e-9 at the example below (hypothesis found it in a run
# of the suite on a fresh clone, 2026-12-21, and failed it at the earlier 1e-9), and at most 6.8e-9 over a grid of
# the test's domain (129 q1 x 5 q2 from 1e-6 to 1e-4 x 9 speeds x visible or not) and a local search around its
# worst point (4,000 states); 2e-8 there.
GUARD_TOL = 2e-8

#: (fast, general) controllers per trajectory: the step is a function of its arguments, so one pair serves
#: every example.
_PAIRS = {name: (DualSpaceController(build_config({'trajectory.type': name})),
                 DualSpaceController(build_config({'trajectory.type': name}), fast=False))
          for name in ('line', 'ellipse')}


def _close(a, b, what, tol=FAST_TOL):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    finite = np.abs(b[np.isfinite(b)])
    scale = max(1.0, float(finite.max(initial=0.0)))
    np.testing.assert_allclose(a, b, rtol=0, atol=tol * scale, err_msg=what)


def _assert_outputs_equal(o_fast, o_gen, s_fast, s_gen, where='', tol=FAST_TOL):
    for name in VECTOR_FIELDS + SCALAR_FIELDS:
        _close(getattr(o_fast, name), getattr(o_gen, name), f'{name} {where}', tol)
    for name in FLAG_FIELDS:
        assert getattr(o_fast, name) == getattr(o_gen, name), f'{name} {where}'
    _close(s_fast.theta_hat, s_gen.theta_hat, f'theta_hat {where}', tol)
    assert s_fast.clock == s_gen.clock and s_fast.t_v == s_gen.t_v


@pytest.fixture(scope='module')
def run_states():
    """(scenario, controller parameters, [(k, state before step k, t, q, q_dot, x, x_stamp)]) of real runs.

    Each scenario runs 6 s in the offline loop (reaching, transition, tracking); the controller is then
    replayed on the recorded inputs to get the state before each step; every 40th step is kept, plus the
    steps around the phase changes.
    """
    out = []
    for name in ('line', 'ellipse'):
        scn = load_scenario(name)
        tb = run_offline(scn, 6.0).table
        ctrl = DualSpaceController(build_config(scn.controller))
        state = ctrl.initial_state()
        q = np.column_stack([tb['q1'], tb['q2']])
        v = np.column_stack([tb['dq1'], tb['dq2']])
        x = np.column_stack([tb['x_meas_h'], tb['x_meas_v']])
        changes = set(np.flatnonzero(np.diff(tb['phase'])).tolist())
        keep = set(range(0, len(tb['t']), 40)) | {k + d for k in changes for d in (-1, 0, 1, 2)}
        states = []
        for k, t in enumerate(tb['t'].tolist()):
            if k in keep:
                states.append((k, state, t, q[k], v[k], x[k], t))
            _, state, out_k = ctrl.step(state, t, q[k], v[k], x[k], t)
            np.testing.assert_array_equal(out_k.tau, [tb['tau1'][k], tb['tau2'][k]])   # the run's own commands
        out.append((name, dict(scn.controller), states))
    return out


def test_fast_path_equals_the_general_path_over_states_of_real_runs(run_states):
    """Fast (closed-form kinematics and regressor, float law) and general (pinocchio, numpy) steps agree."""
    for name, params, states in run_states:
        fast = DualSpaceController(build_config(params))
        general = DualSpaceController(build_config(params), fast=False)
        assert fast.fast_path and fast.fused_path and not general.fast_path and not general.fused_path
        phases = set()
        for k, state, t, q, v, x, stamp in states:
            _, s_fast, o_fast = fast.step(state, t, q, v, x, stamp)
            _, s_gen, o_gen = general.step(state, t, q, v, x, stamp)
            _assert_outputs_equal(o_fast, o_gen, s_fast, s_gen, f'{name} step {k}')
            phases.add(int(o_fast.phase))
        assert phases == {0, 1, 2}, f'{name}: the sample must cover reaching, transition and tracking'


def test_fast_models_equal_pinocchio_over_states_of_real_runs(run_states):
    """Closed-form kinematics, regressor and kinetic-energy row against pinocchio's at the same states."""
    from dual_space_controller.core.models import GeneralModel, PinocchioDynamics

    for _name, params, states in run_states:
        ctrl = DualSpaceController(build_config(params))
        general, pdyn = GeneralModel(ctrl.kin, ctrl.cfg.cameras), PinocchioDynamics(ctrl.reg)
        rng = np.random.default_rng(0)
        for _k, state, _t, q, v, _x, _s in states:
            ql, vl = q.tolist(), v.tolist()
            a, b = ctrl.model.evaluate(ql, vl), general.evaluate(ql, vl)
            for f in ('r', 'r_dot', 'J_m', 'J_m_dot', 'J_I', 'J_I_pinv', 'x_dot', 'sigma'):
                _close(np.reshape(getattr(a, f), np.shape(getattr(b, f))), getattr(b, f), f)
            from dual_space_controller.core.laws import Reference
            ref = Reference(*(rng.uniform(-3, 3, 2).tolist() for _ in range(4)))
            theta = state.theta_hat.tolist()
            Ya, ta, Ta = ctrl.dyn.torque(ql, vl, ref, theta, [8.0, 3.0])
            Yb, tb_, Tb = pdyn.torque(ql, vl, ref, theta, [8.0, 3.0])
            _close(ctrl.dyn.matrix(Ya), pdyn.matrix(Yb), 'Y_d')
            _close(ta, tb_, 'tau')
            _close(Ta, Tb, 'kinetic')
            _close(ctrl.dyn.theta_rate(Ya, ref.s, [0.5, 0.2, 0.1]), pdyn.theta_rate(Yb, ref.s, [0.5, 0.2, 0.1]),
                   'theta_dot')


@settings(max_examples=60, deadline=None)
@given(st.floats(1e-6, 0.02), st.floats(-1.0, 1.0), st.floats(-0.5, 0.5), st.floats(-1.0, 1.0),
       st.booleans())
@example(q2=1e-6, q1=-0.96875, v0=0.5, v1=0.0, visible=False)     # the example that failed at 1e-9
@example(q2=1e-6, q1=-0.984375, v0=-0.5, v1=0.0, visible=False)   # the largest difference found: 6.8e-9
def test_fast_path_equals_the_general_path_under_the_singularity_guard(q2, q1, v0, v1, visible):
    """Near the stretched arm (q2 -> 0) the damped inverse is used; the float law's closed form agrees."""
    fast, general = _PAIRS['line']
    q, q_dot = np.array([q1, q2]), np.array([v0, v1])
    x = fast.cfg.cameras.project(fast.kin.position(q)) if visible else np.array([np.nan, np.nan])
    st0 = fast.initial_state()
    _, s_fast, o_fast = fast.step(st0, 0.0, q, q_dot, x)
    _, s_gen, o_gen = general.step(st0, 0.0, q, q_dot, x)
    assert o_fast.damping > 0.0
    _assert_outputs_equal(o_fast, o_gen, s_fast, s_gen, tol=GUARD_TOL)


# ---------------------------------------------------------------------------------------------------------
# The fused step (planar_step.py) against the seams it fuses: the same expressions in the same order, so the
# same bits -- what keeps the reference bags and the lockstep graph (which step through it) reproducible.

_STEP_FIELDS = VECTOR_FIELDS + SCALAR_FIELDS + FLAG_FIELDS


def _assert_identical(o_a, o_b, s_a, s_b, where=''):
    """Every output field and the new state equal bit for bit (signs of zeros and NaNs included)."""
    for name in _STEP_FIELDS:
        a, b = getattr(o_a, name), getattr(o_b, name)
        if isinstance(a, np.ndarray):
            assert a.shape == b.shape and a.tobytes() == b.tobytes(), f'{name} {where}: {a} != {b}'
        else:
            assert type(a) is type(b) and (a == b or (a != a and b != b)), f'{name} {where}: {a!r} != {b!r}'
    assert (o_a.tau_raw is o_a.tau) == (o_b.tau_raw is o_b.tau), where
    assert s_a.theta_hat.tobytes() == s_b.theta_hat.tobytes(), f'theta_hat {where}'
    assert (s_a.clock, s_a.t_v, s_a.steps, s_a.history) == (s_b.clock, s_b.t_v, s_b.steps, s_b.history), where


def test_fused_step_equals_the_seams_bit_for_bit_over_states_of_real_runs(run_states):
    for name, params, states in run_states:
        fused = DualSpaceController(build_config(params))
        seams = DualSpaceController(build_config(params), fused=False)
        assert fused.fused_path and seams.fast_path and not seams.fused_path
        for k, state, t, q, v, x, stamp in states:
            tau_a, s_a, o_a = fused.step(state, t, q, v, x, stamp)
            tau_b, s_b, o_b = seams.step(state, t, q, v, x, stamp)
            assert tau_a.tobytes() == tau_b.tobytes()
            _assert_identical(o_a, o_b, s_a, s_b, f'{name} step {k}')


#: Configurations that take other branches of the fused step (each still fused).
_FUSED_VARIANTS = {
    'default': {},
    'image_only': {'controller_type': 'image_only'},
    'torque_limit': {'torque_limit': [2.0, 1.0]},
    'theta_box': {'adaptation.theta_min': [0.2, 0.05, 0.05], 'adaptation.theta_max': [0.3, 0.1, 0.07]},
    'no_hold': {'adaptation.keep_inertia_positive': False},
    'adaptation_off': {'adaptation.enabled': False},
    'latency': {'latency_compensation': True, 'image_timeout': 0.004},
    'line_N_l_4': {'trajectory.type': 'line', 'image_region.N_l': 4},
}
_VARIANT_PAIRS = {k: (DualSpaceController(build_config(v)), DualSpaceController(build_config(v), fused=False))
                  for k, v in _FUSED_VARIANTS.items()}


@settings(max_examples=250, deadline=None)
@given(st.sampled_from(sorted(_FUSED_VARIANTS)), st.floats(-0.08, 0.08), st.floats(-0.08, 0.08),
       st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(0.0, 3.0), st.sampled_from(['seen', 'nan', 'stale']),
       st.floats(-1e-3, 1e-3), st.floats(-0.3, 0.3), st.integers(0, 8))
def test_fused_step_equals_the_seams_bit_for_bit_everywhere(variant, dx, dy, v0, v1, tau, seen, noise, dth,
                                                            history):
    """Random states in and out of both regions, visible or not, stale or late frames, every variant's branch."""
    fused, seams = _VARIANT_PAIRS[variant]
    assert fused.fused_path and not seams.fused_path
    q = _ik(fused, np.array([0.42 + dx, 0.18 + dy]))
    q_dot = np.array([v0, v1])
    x = fused.cfg.cameras.project(fused.kin.position(q)) + noise
    if seen == 'nan':
        x = np.array([np.nan, np.nan])
    st0 = fused.initial_state()
    st0 = st0._replace(theta_hat=st0.theta_hat * (1.0 + dth), clock=TrajectoryClock(tau, 0.0))
    t = 0.01
    for k in range(history):   # an encoder history (latency compensation) and a few steps' worth of state
        _, st0, _ = seams.step(st0, k * 1e-3, q - 1e-3 * (history - k), q_dot, x, k * 1e-3)
    stamp = t - (0.02 if seen == 'stale' else 0.002)
    _, s_a, o_a = fused.step(st0, t, q, q_dot, x, stamp)
    _, s_b, o_b = seams.step(st0, t, q, q_dot, x, stamp)
    _assert_identical(o_a, o_b, s_a, s_b, variant)
    _, s_a, o_a = fused.step(st0, t, q, q_dot, x)          # no stamp
    _, s_b, o_b = seams.step(st0, t, q, q_dot, x)
    _assert_identical(o_a, o_b, s_a, s_b, f'{variant} without a stamp')


@settings(max_examples=40, deadline=None)
@given(st.floats(1e-6, 0.02), st.floats(-1.0, 1.0), st.floats(-0.5, 0.5), st.floats(-1.0, 1.0), st.booleans())
def test_fused_step_equals_the_seams_under_the_singularity_guard(q2, q1, v0, v1, visible):
    fused, seams = _PAIRS['line'][0], DualSpaceController(_PAIRS['line'][0].cfg, fused=False)
    q, q_dot = np.array([q1, q2]), np.array([v0, v1])
    x = fused.cfg.cameras.project(fused.kin.position(q)) if visible else np.array([np.nan, np.nan])
    st0 = fused.initial_state()
    _, s_a, o_a = fused.step(st0, 0.0, q, q_dot, x)
    _, s_b, o_b = seams.step(st0, 0.0, q, q_dot, x)
    assert o_a.damping > 0.0
    _assert_identical(o_a, o_b, s_a, s_b)


def test_set_config_rebuilds_the_fused_step_with_the_new_gains():
    """A run-time gain change (the node's set_config) reaches the fused step: it steps as a fresh controller."""
    ctrl = _controller()
    q = _ik(ctrl, np.array([0.43, 0.19]))
    q_dot, x = np.array([0.2, -0.1]), ctrl.cfg.cameras.project(ctrl.kin.position(q)) + 1e-3
    st0 = ctrl.initial_state()
    _, _, before = ctrl.step(st0, 0.0, q, q_dot, x)
    new = build_config({'gains.k_p': 35.0, 'gains.K_v': [6.0, 2.0], 'adaptation.L_d': [0.2, 0.3, 0.4]})
    ctrl.set_config(new)
    assert ctrl.fused_path
    _, s_a, o_a = ctrl.step(st0, 0.0, q, q_dot, x)
    _, s_b, o_b = DualSpaceController(new, fused=False).step(st0, 0.0, q, q_dot, x)
    _assert_identical(o_a, o_b, s_a, s_b)
    assert not np.array_equal(o_a.tau, before.tau) and not np.array_equal(o_a.theta_dot, before.theta_dot)


def test_fused_step_rejects_bad_measurements_as_the_seams_do():
    fused, seams = _PAIRS['line'][0], DualSpaceController(_PAIRS['line'][0].cfg, fused=False)
    st0 = fused.initial_state()
    for q, v, x in ((np.zeros(3), np.zeros(2), np.zeros(2)), (np.zeros(2), np.zeros(2), np.zeros(4))):
        for ctrl in (fused, seams):
            with pytest.raises(MeasurementError):
                ctrl.step(st0, 0.0, q, v, x)


@pytest.mark.parametrize('over, fast, fused', [
    ({}, True, True),
    ({'controller_type': 'image_only'}, True, True),
    ({'controller_type': 'cartesian_only'}, False, False),      # the baseline law reads arrays
    ({'camera.model': ['pinhole']}, False, False),              # J_I depends on r
    ({'adaptation.parameterization': 'base', 'adaptation.theta_hat0': [],
      'adaptation.L_d': [0.5]}, True, False),                    # float law, pinocchio regressor
])
def test_the_fast_path_is_chosen_automatically(over, fast, fused):
    ctrl = _controller(**over)
    assert ctrl.fast_path == fast and ctrl.fused_path == fused
    assert not DualSpaceController(ctrl.cfg, fused=False).fused_path
    planar = over.get('adaptation.parameterization', 'planar_2link') == 'planar_2link'
    assert (type(ctrl.dyn).__name__ == 'Planar2LinkDynamics') == planar


def test_the_three_joint_arm_takes_the_general_path():
    scn = load_scenario('planar3')
    ctrl = DualSpaceController(build_config(scn.controller))
    assert not ctrl.fast_path and not ctrl.fused_path and type(ctrl.dyn).__name__ == 'PinocchioDynamics'
    res = run_offline(scn, 0.5)
    assert np.all(np.isfinite(res.table['tau1']))


def test_step_is_a_function_of_its_arguments():
    """The same state and inputs give the same outputs, whatever ran in between (the history included)."""
    ctrl = _controller(latency_compensation=True)
    q0 = _ik(ctrl, np.array([0.43, 0.19]))
    state = ctrl.initial_state()
    for k in range(30):    # build an encoder history
        q = q0 + 1e-3 * k
        _, state, _ = ctrl.step(state, k * 1e-3, q, np.full(2, 1.0), ctrl.cfg.cameras.project(ctrl.kin.position(q)),
                                k * 1e-3)
    x = ctrl.cfg.cameras.project(ctrl.kin.position(q0))
    args = (state, 0.03, q0 + 0.03, np.full(2, 1.0), x, 0.015)
    tau1, st1, o1 = ctrl.step(*args)
    for k in range(5):     # unrelated steps from another state
        ctrl.step(ctrl.initial_state(), k * 1e-3, q0, np.zeros(2), x, k * 1e-3)
    tau2, st2, o2 = ctrl.step(*args)
    np.testing.assert_array_equal(tau1, tau2)
    np.testing.assert_array_equal(o1.q_ddot_r, o2.q_ddot_r)
    np.testing.assert_array_equal(st1.theta_hat, st2.theta_hat)
    assert st1.clock == st2.clock and st1.history == st2.history and st1.steps == st2.steps
    assert len(st1.history.t) == 31 and not np.array_equal(o1.x_used, x), 'the measurement was compensated'


def test_lyapunov_rows_equals_lyapunov_row_by_row_bit_for_bit():
    """The run table's V comes from lyapunov_rows (one pass over the table): the same numbers as lyapunov."""
    rng = np.random.default_rng(5)
    K = 300
    kinetic, P_c, P_r = rng.uniform(0, 2, K), rng.uniform(0, 1e-3, K), rng.uniform(0, 1e-6, K)
    dtheta = rng.normal(0.0, 0.1, (K, 3))
    for L_d in ([0.5], [0.5, 0.2, 0.1], np.array([0.3, 0.3, 0.7])):
        V = lyapunov_rows(kinetic, P_c, P_r, dtheta, L_d)
        for k in range(K):
            assert V[k] == lyapunov(float(kinetic[k]), float(P_c[k]), float(P_r[k]), dtheta[k].tolist(), L_d)
    with pytest.raises(ValueError):
        lyapunov_rows(kinetic, P_c, P_r, dtheta, [0.5, 0.5])


def test_config_view_is_named_like_the_parameters():
    cfg = build_config({'gains.k_p': 40.0, 'adaptation.L_d': [0.3], 'image_region.N_h': 22,
                        'cartesian_tracking.lambda': 7.0})
    assert cfg.gains.k_p == 40.0 and cfg.adaptation.L_d.tolist() == [0.3] and cfg.image_region.N_h == 22
    assert cfg.cartesian_tracking.lambda_ == 7.0 and cfg.control_period == 0.001
    assert cfg.image_region.lower.tolist() == [-0.635, 0.625] and cfg.n_theta == 3 and cfg.p == 2
    with pytest.raises(ValueError):
        cfg.gains.K_v[0] = 1.0          # frozen, arrays included
    with pytest.raises(AttributeError):
        cfg.gains.k_p = 1.0             # type: ignore[misc]
