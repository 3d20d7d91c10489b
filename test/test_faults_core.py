"""Fault handling in the controller core and the offline loop: camera latency (with and without
compensation), dropouts, stale measurements, the singularity guard, the θ_hat projection."""

from __future__ import annotations

import numpy as np
import pytest

from dual_space_controller.core.config import build_config
from dual_space_controller.core.controller import DualSpaceController, planar_inertia_positive
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.tools.offline import run_offline
from dual_space_controller.tools.scenario import load_scenario


def _ellipse(camera=None, controller=None, duration=12.0):
    scn = load_scenario('ellipse', overrides={'psd_camera': camera or {}, 'controller': controller or {}})
    return run_offline(scn, duration)


def test_latency_20ms_with_and_without_compensation():
    """Injected: 20 ms camera latency on the ellipse. Holds: it still converges without compensation, but
    compensation from the encoder history (x += J_I (h(q_now) - h(q_capture))) brings the error back near
    the latency-free figure (the ellipse moves at ~0.3 V/s, so 20 ms is ~6e-3 V of lag)."""
    base = _ellipse()
    lag = _ellipse({'latency': 0.02})
    comp = _ellipse({'latency': 0.02}, {'latency_compensation': True})
    e0, e1, e2 = (r.metrics['image_error_rms_last_2s'] for r in (base, lag, comp))
    assert lag.metrics['entered_image_region'] and comp.metrics['entered_image_region']
    assert e1 > 3 * e0            # latency hurts ...
    assert e2 < 0.5 * e1          # ... and compensation recovers most of it
    assert comp.metrics['tau_peak'][0] < 20.0


def test_stale_measurement_counts_as_not_visible():
    ctrl = DualSpaceController(build_config({'image_timeout': 0.05}))
    st = ctrl.initial_state()
    q = np.array([0.49, 1.78])
    x = ctrl.cfg.cameras.project(ctrl.kin.position(q))
    _, _, fresh = ctrl.step(st, 1.0, q, np.zeros(2), x, x_stamp=0.97)
    _, _, stale = ctrl.step(st, 1.0, q, np.zeros(2), x, x_stamp=0.9)
    assert fresh.visible and not stale.visible
    assert not stale.dxi_h.any() and not stale.running


@pytest.mark.parametrize('dropout', [0.1, 0.5])
def test_camera_dropout_during_tracking_recovers(dropout):
    """Injected: no image for `dropout` s at t = 6 s while tracking the line. Holds: the region errors go to
    zero and the clock freezes (no jump of x_d), the error stays bounded, tracking recovers afterwards."""
    scn = load_scenario('line')
    from sim_plant.camera import PsdCamera

    orig_latest = PsdCamera.latest

    def latest(self, t):
        f = orig_latest(self, t)
        if f is not None and 6.0 <= t < 6.0 + dropout:
            return type(f)(f.capture_time, np.full_like(f.values, np.nan), np.zeros_like(f.visible))
        return f

    PsdCamera.latest = latest
    try:
        res = run_offline(scn, 12.0)
    finally:
        PsdCamera.latest = orig_latest
    tb, m = res.table, res.metrics
    during = (tb['t'] >= 6.0) & (tb['t'] < 6.0 + dropout)
    assert np.all(tb['running'][during] == 0.0)
    err = np.hypot(tb['x_h'] - tb['x_dh'], tb['x_v'] - tb['x_dv'])
    assert err[during].max() < 5e-3        # bound: the arm coasts on damping only for <= 0.5 s
    assert m['image_error_rms_last_2s'] < 1e-4
    assert max(m['tau_peak']) < 10.0


def test_singularity_guard_bounds_the_reference_velocity():
    """Near q2 = 0 (arm stretched) J_m^-1 blows up; the damped inverse keeps q_dot_r bounded."""
    q = np.array([0.2, 1e-5])
    x = np.array([np.nan, np.nan])
    guarded = DualSpaceController(build_config({}))
    bare = DualSpaceController(build_config({'singularity.sigma_threshold': 0.0}))
    _, _, og = guarded.step(guarded.initial_state(), 0.0, q, np.zeros(2), x)
    _, _, ob = bare.step(bare.initial_state(), 0.0, q, np.zeros(2), x)
    assert og.damping > 0.0 and ob.damping == 0.0
    assert np.all(np.isfinite(og.tau)) and np.linalg.norm(og.q_dot_r) < 50.0
    assert np.linalg.norm(ob.q_dot_r) > 100 * np.linalg.norm(og.q_dot_r)
    # away from singular configurations the guard is inactive (the experiments are unchanged)
    _, _, far = guarded.step(guarded.initial_state(), 0.0, np.array([0.2, 1.5]), np.zeros(2), x)
    assert far.damping == 0.0


def test_theta_projection_onto_a_box():
    cfg = build_config({'adaptation.theta_min': [0.2, 0.05, 0.0], 'adaptation.theta_max': [0.3, 0.1, 0.07],
                        'adaptation.L_d': [500.0, 500.0, 500.0]})
    ctrl = DualSpaceController(cfg)
    st = ctrl.initial_state()
    q, q_dot = np.array([0.3, 1.2]), np.array([2.0, -3.0])
    for k in range(200):
        _, st, _ = ctrl.step(st, k * 1e-3, q, q_dot, np.array([np.nan, np.nan]))
        assert np.all(st.theta_hat >= cfg.adaptation.theta_min) and np.all(st.theta_hat <= cfg.adaptation.theta_max)


def test_theta_update_that_would_make_the_inertia_indefinite_is_held():
    ctrl = DualSpaceController(build_config({'adaptation.theta_hat0': [0.2, 0.02, 0.06],
                                             'adaptation.L_d': [200.0, 200.0, 200.0]}))
    assert planar_inertia_positive(ctrl.initial_state().theta_hat)
    st = ctrl.initial_state()
    held = 0
    for k in range(300):
        _, st, out = ctrl.step(st, k * 1e-3, np.array([0.3, 1.2]), np.array([3.0, -4.0]),
                               np.array([np.nan, np.nan]))
        held += out.theta_held
        assert planar_inertia_positive(st.theta_hat)
    assert held > 0


@pytest.mark.parametrize('over, name', [
    ({'adaptation.theta_hat0': [0.1, 0.2, 0.1]}, 'adaptation.theta_hat0'),          # indefinite M, held
    ({'adaptation.theta_min': [0.3, 0.0, 0.0]}, 'adaptation.theta_hat0'),           # theta_hat0 outside
    ({'adaptation.theta_min': [0.1, 0.0]}, 'adaptation.theta_min'),
    ({'adaptation.theta_min': [0.3, 0.1, 0.1], 'adaptation.theta_max': [0.2, 0.2, 0.2]}, 'adaptation.theta_min'),
])
def test_inconsistent_estimates_are_refused(over, name):
    with pytest.raises(ConfigError) as e:
        DualSpaceController(build_config(over))
    assert e.value.name == name


INDEFINITE = [0.1, 0.2, 0.1]     # θ2 (θ1 - θ2) = -0.02 < θ3²: M(θ_hat, q) indefinite for every q


def test_indefinite_initial_inertia_is_refused_while_it_is_kept_positive():
    with pytest.raises(ConfigError) as e:
        build_config({'adaptation.theta_hat0': INDEFINITE, 'adaptation.keep_inertia_positive': True})
    assert e.value.name == 'adaptation.theta_hat0' and 'keep_inertia_positive is true' in str(e.value)


def test_indefinite_initial_inertia_is_accepted_with_a_warning_without_the_hold():
    """The law (23)-(25) needs the true M positive, not M(θ_hat): with the hold off such a θ_hat0 runs."""
    from dual_space_controller.core.errors import ConfigWarning

    cfg = build_config({'adaptation.theta_hat0': INDEFINITE, 'adaptation.keep_inertia_positive': False})
    assert len(cfg.warnings) == 1 and "'adaptation.theta_hat0'" in cfg.warnings[0]
    with pytest.warns(ConfigWarning, match='indefinite'):
        ctrl = DualSpaceController(cfg)
    st = ctrl.initial_state()
    np.testing.assert_array_equal(st.theta_hat, INDEFINITE)
    assert not planar_inertia_positive(st.theta_hat)
    for k in range(50):
        tau, st, out = ctrl.step(st, k * 1e-3, np.array([0.3, 1.2]), np.array([1.0, -1.0]), np.array([np.nan, np.nan]))
        assert np.all(np.isfinite(tau)) and not out.theta_held
    # a run-time switch of the hold on is refused by the same rule (θ_hat0 is part of the configuration)
    with pytest.raises(ConfigError, match='keep_inertia_positive'):
        cfg.with_updates({'adaptation.keep_inertia_positive': True})


@pytest.mark.parametrize('name, value, rule', [
    ('gains.k_p', 1e9, '<= 1000'),
    ('gains.alpha_x', 1e6, '<= 10'),
    ('adaptation.L_d', [1e9, 0.5, 0.5], '<= 1000'),
    ('gains.K_v', [1e-12, 3.0], '>= 0.001'),
    ('torque_limit', [1e300, 10.0], '<= 10000'),
    ('gains.alpha_r', 1.0, '<= 0.01'),
])
def test_absurd_gains_are_refused_with_the_rule(name, value, rule):
    with pytest.raises(ConfigError) as e:
        build_config({name: value})
    assert e.value.name == name and rule in str(e.value)


def test_controller_torque_limit_never_exceeds_the_urdf_effort_limits():
    build_config({'torque_limit': [20.0, 10.0]})          # the URDF's own limits: accepted
    with pytest.raises(ConfigError) as e:
        build_config({'torque_limit': [20.0, 10.5]})
    msg = str(e.value)
    assert e.value.name == 'torque_limit' and '[20.0, 10.5]' in msg and '[20.0, 10.0]' in msg and 'scara.urdf' in msg
    # also at run time (the on-set callback builds the configuration with with_updates)
    with pytest.raises(ConfigError, match='effort limits'):
        build_config({}).with_updates({'torque_limit': [25.0, 5.0]})
