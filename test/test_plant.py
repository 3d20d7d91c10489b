"""Tests of the simulated plant: URDF, kinematics, dynamics identities, RK4 accuracy, saturation, friction."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dual_space_controller.core.errors import ConfigError, MeasurementError
from dual_space_controller.core.params import read_param_file, resolve_config_path
from sim_plant.params import PLANT_PARAMS
from sim_plant.plant import ScaraPlant

CONFIG = Path(__file__).resolve().parent.parent / 'config'
URDF = CONFIG / 'scara.urdf'

# The default world (DESIGN.md section 3).
L1, L2 = 0.35, 0.30  # m
M1, M2 = 3.0, 2.0  # kg
IZZ1, IZZ2 = M1 * L1**2 / 12, M2 * L2**2 / 12  # kg m^2 about the COM

# Tolerances.
# Kinematics and closed-form M(q): a handful of trig and products of O(1) numbers, so a few ulps of 1.
EXACT_TOL = 1e-12
# ABA vs M^-1 (tau - C v - g): two different algorithms; the difference is rounding, amplified by the
# condition number of M (<= ~60 for this arm), on terms of size |M^-1| (|tau| + |C v|) <= ~5e3 rad/s^2:
# ~1e-11 absolute at most. A modelling difference (a wrong inertia term) would be >= 1e-3 relative.
ABA_RTOL = 1e-10
ABA_ATOL = 1e-9  # rad/s^2
# Energy drift over 2 s at 1 kHz with RK4 (h = 1 ms), v0 = (3, -4) rad/s, tau = 0: RK4's energy error grows
# like C h^4 t; measured ~1.6e-10 relative. 1e-8 leaves margin for libm differences and still fails for any
# scheme of order <= 2 (the explicit midpoint rule drifts by ~8e-6 here) or a wrong sign in the stages.
ENERGY_RTOL = 1e-8
# Error ratio when halving h for a 4th-order method: 2^4 = 16 asymptotically; measured 15.7-16.2 on the
# cases below (pre-asymptotic terms of a few percent), so a [14, 18] band (order 3.8-4.2).
RK4_RATIO_MIN, RK4_RATIO_MAX = 14.0, 18.0
# Friction energy balance by the trapezoid rule at 1 ms: quadrature error ~ dt^2 |P''| T / 12 relative to a
# loss of order |P| T, with P'' / P ~ (10 / s)^2 here -> ~1e-5 (measured 1e-6); 1e-4 allows for that, while
# a wrong sign or factor (friction applied twice, or at only one RK4 stage) is off by >= 10 %.
FRICTION_BALANCE_RTOL = 1e-4

angles = st.floats(-math.pi, math.pi, allow_nan=False)
rates = st.floats(-5.0, 5.0, allow_nan=False)
torques = st.floats(-30.0, 30.0, allow_nan=False)


def default_plant(**over: object) -> ScaraPlant:
    return ScaraPlant.from_params(PLANT_PARAMS.validate(over))


@pytest.fixture(scope='module')
def plant() -> ScaraPlant:
    return default_plant()


# ---------------------------------------------------------------------------------------------------------
# URDF and kinematics


def test_urdf_loads_with_the_default_world() -> None:
    model = pin.buildModelFromUrdf(str(URDF))
    assert (model.nq, model.nv) == (2, 2)
    assert list(model.names) == ['universe', 'joint1', 'joint2']
    for name in ('base_link', 'link1', 'link2', 'tool'):
        assert model.existFrame(name), name
    np.testing.assert_allclose(model.effortLimit, [20.0, 10.0])
    assert np.all(model.velocityLimit >= 10.0)
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.zeros(2))
    np.testing.assert_allclose(data.oMf[model.getFrameId('tool')].translation, [0.65, 0.0, 0.0],
                               atol=EXACT_TOL)
    # Joint axes are z: the arm moves in the x-y plane, so gravity (along -z) gives no joint torque.
    for q in ([0.3, -1.2], [2.0, 1.0]):
        np.testing.assert_allclose(pin.computeGeneralizedGravity(model, data, np.array(q)), 0.0,
                                   atol=EXACT_TOL)


def test_link_inertias_are_physically_consistent() -> None:
    model = pin.buildModelFromUrdf(str(URDF))
    for j in (1, 2):
        I_c = model.inertias[j].inertia  # about the COM, kg m^2
        S = 0.5 * np.trace(I_c) * np.eye(3) - I_c  # second moments of the mass distribution
        assert np.all(np.linalg.eigvalsh(S) > 0.0)


def test_default_params_resolve_to_the_urdf() -> None:
    assert resolve_config_path(PLANT_PARAMS.defaults()['urdf_file']) == URDF


@given(q1=angles, q2=angles)
def test_forward_kinematics_closed_form(plant: ScaraPlant, q1: float, q2: float) -> None:
    plant.reset(q=[q1, q2])
    r = plant.marker_position()
    expected = [L1 * math.cos(q1) + L2 * math.cos(q1 + q2), L1 * math.sin(q1) + L2 * math.sin(q1 + q2)]
    np.testing.assert_allclose(r, expected, atol=EXACT_TOL)
    np.testing.assert_allclose(plant.marker_position_3d(), [*expected, 0.0], atol=EXACT_TOL)


def test_forward_kinematics_known_points(plant: ScaraPlant) -> None:
    for q, r in (([0.0, 0.0], [0.65, 0.0]), ([math.pi / 2, 0.0], [0.0, 0.65]),
                 ([0.0, math.pi / 2], [0.35, 0.30]), ([math.pi, math.pi], [-0.05, 0.0])):
        plant.reset(q=q)
        np.testing.assert_allclose(plant.marker_position(), r, atol=EXACT_TOL)


@given(q2=angles)
def test_mass_matrix_closed_form(plant: ScaraPlant, q2: float) -> None:
    # Two-link planar arm, COM at mid-link (Spong, Robot Modeling and Control, 2nd ed., eq. 6.84).
    c1, c2 = L1 / 2, L2 / 2
    a = IZZ1 + M1 * c1**2 + IZZ2 + M2 * (L1**2 + c2**2)
    b = M2 * L1 * c2
    d = IZZ2 + M2 * c2**2
    expected = np.array([[a + 2 * b * math.cos(q2), d + b * math.cos(q2)], [d + b * math.cos(q2), d]])
    M = plant.mass_matrix(np.array([0.7, q2]))
    np.testing.assert_allclose(M, expected, atol=EXACT_TOL)
    np.testing.assert_array_equal(M, M.T)


def test_true_inertial_parameters(plant: ScaraPlant) -> None:
    theta = plant.true_inertial_parameters()
    assert theta.shape == (20,)
    # [m, m c_x, m c_y, m c_z, Ixx, Ixy, Iyy, Ixz, Iyz, Izz] about the joint origin (parallel axis theorem).
    np.testing.assert_allclose(theta[[0, 1, 9]], [M1, M1 * L1 / 2, IZZ1 + M1 * (L1 / 2) ** 2], atol=EXACT_TOL)
    np.testing.assert_allclose(theta[[10, 11, 19]], [M2, M2 * L2 / 2, IZZ2 + M2 * (L2 / 2) ** 2],
                               atol=EXACT_TOL)
    # It is the theta of pinocchio's regressor: Y(q, v, a) theta = rnea(q, v, a).
    rng = np.random.default_rng(1)
    q, v, a = rng.normal(size=(3, 2))
    Y = pin.computeJointTorqueRegressor(plant.model, plant.data, q, v, a)
    np.testing.assert_allclose(Y @ theta, pin.rnea(plant.model, plant.data, q, v, a), atol=EXACT_TOL)


# ---------------------------------------------------------------------------------------------------------
# Dynamics


@settings(max_examples=200)
@given(q1=angles, q2=angles, v1=rates, v2=rates, t1=torques, t2=torques)
def test_aba_agrees_with_lagrangian_form(plant: ScaraPlant, q1: float, q2: float, v1: float, v2: float,
                                         t1: float, t2: float) -> None:
    model, data = plant.model, plant.data
    q, v, tau = np.array([q1, q2]), np.array([v1, v2]), np.array([t1, t2])
    M = plant.mass_matrix(q)
    C = pin.computeCoriolisMatrix(model, data, q, v).copy()
    g = pin.computeGeneralizedGravity(model, data, q).copy()
    expected = np.linalg.solve(M, tau - C @ v - g)
    got = plant.acceleration(q, v, tau)
    np.testing.assert_allclose(got, expected, rtol=ABA_RTOL, atol=ABA_ATOL)


def test_energy_is_conserved_without_torque_and_friction() -> None:
    p = default_plant(initial_velocity=[3.0, -4.0])
    E0 = p.kinetic_energy() + p.potential_energy()
    zero = np.zeros(2)
    drift = 0.0
    for _ in range(2000):  # 2 s at 1 kHz, one RK4 step each
        p.step(zero)
        drift = max(drift, abs(p.kinetic_energy() + p.potential_energy() - E0))
    assert p.t == pytest.approx(2.0)
    assert drift <= ENERGY_RTOL * E0, drift / E0


def _final_state(p: ScaraPlant, tau: np.ndarray, T: float, dt: float, substeps: int = 1) -> np.ndarray:
    p.reset()
    n = round(T / dt)
    assert abs(n * dt - T) < 1e-12  # dt must divide T
    for _ in range(n):
        p.step(tau, dt, substeps)
    return np.concatenate([p.q, p.v])


@pytest.mark.parametrize(('v0', 'tau', 'T'), [([3.0, -4.0], [0.0, 0.0], 0.2),
                                              ([1.0, -1.0], [2.0, -1.0], 0.4)])
def test_rk4_converges_with_fourth_order(v0: list[float], tau: list[float], T: float) -> None:
    p = default_plant(initial_velocity=v0)
    tq = np.array(tau)
    ref = _final_state(p, tq, T, 1e-3, substeps=200)  # h = 5 us: error ~1e-8 of the coarsest one below
    errors = [float(np.abs(_final_state(p, tq, T, h) - ref).max()) for h in (0.004, 0.002, 0.001)]
    ratios = [errors[i] / errors[i + 1] for i in range(2)]
    for r in ratios:
        assert RK4_RATIO_MIN <= r <= RK4_RATIO_MAX, (errors, ratios)


def test_substeps_equal_shorter_steps() -> None:
    a, b = default_plant(initial_velocity=[1.0, 2.0]), default_plant(initial_velocity=[1.0, 2.0])
    tau = np.array([3.0, -2.0])
    for _ in range(10):
        a.step(tau, 0.004, substeps=4)
        for _ in range(4):
            b.step(tau, 0.001)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.v, b.v)


def test_deterministic() -> None:
    rng = np.random.default_rng(7)
    taus = rng.uniform(-25, 25, size=(300, 2))
    runs = []
    for _ in range(2):
        p = default_plant(viscous_friction=[0.1, 0.05], integrator_substeps=2)
        for tau in taus:
            p.step(tau)
        runs.append(np.concatenate([p.q, p.v, p.applied_effort]))
    np.testing.assert_array_equal(runs[0], runs[1])


@given(t1=st.floats(-100, 100), t2=st.floats(-100, 100))
def test_torque_saturation(plant: ScaraPlant, t1: float, t2: float) -> None:
    plant.reset()
    plant.step(np.array([t1, t2]))
    expected = [min(max(t1, -20.0), 20.0), min(max(t2, -10.0), 10.0)]
    np.testing.assert_array_equal(plant.applied_effort, expected)


def test_saturated_torque_drives_the_dynamics() -> None:
    a, b = default_plant(), default_plant()
    for _ in range(50):
        a.step(np.array([100.0, -100.0]))
        b.step(np.array([20.0, -10.0]))
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.v, b.v)
    c = default_plant(torque_limit=[5.0, 5.0])
    c.step(np.array([100.0, -100.0]))
    np.testing.assert_array_equal(c.applied_effort, [5.0, -5.0])


def test_torque_limit_defaults_to_urdf_effort_limits() -> None:
    p = ScaraPlant.from_urdf(URDF)
    np.testing.assert_array_equal(p.torque_limit, [20.0, 10.0])


def test_bad_torque_is_rejected_and_state_kept(plant: ScaraPlant) -> None:
    plant.reset(v=[0.5, 0.5])
    q, v = plant.q.copy(), plant.v.copy()
    with pytest.raises(MeasurementError):
        plant.step(np.array([math.nan, 0.0]))
    with pytest.raises(MeasurementError):
        plant.step(np.array([1.0, 2.0, 3.0]))
    with pytest.raises(ValueError):
        plant.step(np.zeros(2), 0.0)
    with pytest.raises(ValueError):
        plant.step(np.zeros(2), math.nan)
    np.testing.assert_array_equal(plant.q, q)
    np.testing.assert_array_equal(plant.v, v)


def test_viscous_friction_dissipates_energy() -> None:
    b = np.array([0.5, 0.2])  # N m s/rad
    p = default_plant(initial_velocity=[3.0, -4.0], viscous_friction=b.tolist())
    zero = np.zeros(2)
    dt = 0.001
    T = [p.kinetic_energy()]
    powers = []
    for _ in range(1000):
        powers.append(-float(p.v @ (b * p.v)))  # dT/dt = -v^T B v (W)
        p.step(zero, dt)
        T.append(p.kinetic_energy())
    dT = np.diff(T)
    assert np.all(dT < 0.0)
    # Energy balance: T(t) - T(0) = integral of -v^T B v dt, by the trapezoid rule over the 1 ms samples;
    # its error is O(dt^2) relative to the loss, FRICTION_BALANCE_RTOL.
    powers.append(-float(p.v @ (b * p.v)))
    loss = 0.5 * dt * float(np.sum(np.array(powers[:-1]) + np.array(powers[1:])))  # trapezoid rule, J
    assert T[-1] - T[0] == pytest.approx(loss, rel=FRICTION_BALANCE_RTOL)
    assert T[-1] < 0.5 * T[0]


# ---------------------------------------------------------------------------------------------------------
# Any serial arm


ARM3 = """<?xml version="1.0"?>
<robot name="arm3">
  <link name="base"/>
  {joints}
  <link name="tip"/>
  <joint name="tip_joint" type="fixed"><parent link="l3"/><child link="tip"/>
    <origin xyz="0.2 0 0"/></joint>
</robot>
"""
JOINT = """<joint name="j{i}" type="{kind}"><parent link="{parent}"/><child link="l{i}"/>
    <origin xyz="{x} 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="50" velocity="10"/></joint>
  <link name="l{i}"><inertial><origin xyz="0.1 0 0"/><mass value="1.0"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.004" iyz="0" izz="0.004"/></inertial></link>
"""


def _arm3(tmp_path: Path, kind: str = 'revolute') -> Path:
    joints = ''.join(JOINT.format(i=i, kind=kind if i == 2 else 'revolute',
                                  parent='base' if i == 1 else f'l{i - 1}', x=0.0 if i == 1 else 0.2)
                     for i in (1, 2, 3))
    path = tmp_path / 'arm3.urdf'
    path.write_text(ARM3.format(joints=joints))
    return path


def test_vertical_three_link_arm_conserves_total_energy(tmp_path: Path) -> None:
    # Axes along y, gravity along -z: gravity acts, so T + U is the conserved quantity.
    p = ScaraPlant.from_urdf(_arm3(tmp_path), end_effector_frame='tip', initial_position=[0.3, -0.5, 0.8])
    assert p.n == 3
    assert p.potential_energy() != 0.0
    E0 = p.kinetic_energy() + p.potential_energy()
    zero = np.zeros(3)
    for _ in range(500):
        p.step(zero)
    E = p.kinetic_energy() + p.potential_energy()
    assert np.abs(p.v).max() > 1.0  # it fell
    assert abs(E - E0) <= ENERGY_RTOL * max(abs(E0), p.kinetic_energy())


def test_continuous_joint_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as e:
        ScaraPlant.from_urdf(_arm3(tmp_path, kind='continuous'), end_effector_frame='tip')
    assert e.value.name == 'urdf_file'


# ---------------------------------------------------------------------------------------------------------
# Parameters


@pytest.mark.parametrize(('name', 'value'), [
    ('joint_names', ['joint1', 'elbow']),
    ('joint_names', ['joint2', 'joint1']),
    ('joint_names', ['joint1']),
    ('initial_position', [0.0]),
    ('initial_velocity', [0.0, 0.0, 0.0]),
    ('torque_limit', [20.0]),
    ('viscous_friction', [0.1, 0.1, 0.1]),
    ('end_effector_frame', 'gripper'),
    ('urdf_file', 'no_such_robot.urdf'),
])
def test_from_params_errors_name_the_parameter(name: str, value: object) -> None:
    flat = PLANT_PARAMS.validate({name: value})
    with pytest.raises(ConfigError) as e:
        ScaraPlant.from_params(flat)
    assert e.value.name == name
    assert name in str(e.value)


@pytest.mark.parametrize(('name', 'value'), [
    ('control_period', 0.0),
    ('integrator_substeps', 0),
    ('torque_limit', [20.0, -1.0]),
    ('viscous_friction', [-0.1, 0.0]),
    ('initial_position', [0.0, math.inf]),
])
def test_validation_errors_name_the_parameter(name: str, value: object) -> None:
    with pytest.raises(ConfigError) as e:
        PLANT_PARAMS.validate({name: value})
    assert e.value.name == name


def test_param_file_lists_every_parameter_at_its_default() -> None:
    params = read_param_file(CONFIG / 'scara_plant.yaml')['scara_plant']
    assert set(params) == set(PLANT_PARAMS.specs)
    assert PLANT_PARAMS.validate(params) == PLANT_PARAMS.defaults()
    for name, spec in PLANT_PARAMS.specs.items():
        if spec.type.startswith('double'):
            values = params[name] if isinstance(params[name], list) else [params[name]]
            assert all(isinstance(x, float) for x in values), name  # written as 50.0, not 50


def test_structural_parameters_are_read_only() -> None:
    for name in ('urdf_file', 'joint_names', 'end_effector_frame'):
        assert PLANT_PARAMS.specs[name].read_only


# ---------------------------------------------------------------------------------------------------------
# The closed-form fast path against pinocchio (ABA and kinematics), over states of real runs

# Closed-form M^-1 (tau - C v) and ABA are two algorithms for the same numbers: they differ by rounding
# (a few 1e-15 measured); the 1e-12 relative to each quantity's scale (at least 1) leaves margin.
FAST_TOL = 1e-12


def _scale_close(a: np.ndarray, b: np.ndarray, what: str) -> None:
    np.testing.assert_allclose(a, b, rtol=0, atol=FAST_TOL * max(1.0, float(np.abs(b).max())), err_msg=what)


@pytest.fixture(scope='module')
def run_states() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(q, v, commanded tau) every 25th step of 6 s of the line and the ellipse in the offline loop."""
    from dual_space_controller.tools.offline import run_offline
    from dual_space_controller.tools.scenario import load_scenario

    out = []
    for name in ('line', 'ellipse'):
        tb = run_offline(load_scenario(name), 6.0).table
        for k in range(0, len(tb['t']), 25):
            out.append((np.array([tb['q1'][k], tb['q2'][k]]), np.array([tb['dq1'][k], tb['dq2'][k]]),
                        np.array([tb['tau1'][k], tb['tau2'][k]])))
    return out


def test_the_planar_fast_path_is_chosen_for_the_scara_only(tmp_path: Path) -> None:
    assert default_plant().fast_path and not ScaraPlant.from_params(PLANT_PARAMS.validate({}), fast=False).fast_path
    three = ScaraPlant.from_urdf(CONFIG / 'planar3.urdf', joint_names=['joint1', 'joint2', 'joint3'])
    assert not three.fast_path
    vertical = ScaraPlant.from_urdf(_arm3(tmp_path), end_effector_frame='tip')
    assert not vertical.fast_path


@pytest.mark.parametrize('friction', [[0.0, 0.0], [0.3, 0.1]])
def test_fast_dynamics_equal_aba_over_states_of_real_runs(run_states: list[Any], friction: list[float]) -> None:
    fast = default_plant(viscous_friction=friction)
    general = ScaraPlant.from_params(PLANT_PARAMS.validate({'viscous_friction': friction}), fast=False)
    for q, v, tau in run_states:
        _scale_close(fast.acceleration(q, v, tau), general.acceleration(q, v, tau), 'acceleration')
        # pinocchio's ABA itself, at the same state
        ref = pin.aba(general.model, general.data, q, v, tau - np.array(friction) * v)
        _scale_close(fast.acceleration(q, v, tau), ref, 'aba')
        fast.reset(q, v)
        general.reset(q, v)
        fast.step(tau)
        general.step(tau)
        _scale_close(fast.q, general.q, 'q after one RK4 step')
        _scale_close(fast.v, general.v, 'v after one RK4 step')
        np.testing.assert_array_equal(fast.applied_effort, general.applied_effort)
        _scale_close(fast.marker_position_3d(), general.marker_position_3d(), 'marker position')
        _scale_close(fast.marker_position(), general.marker_position(), 'marker position (2-D)')


def _rk4_over_planar_acceleration(plant: ScaraPlant, q: np.ndarray, v: np.ndarray, tau: np.ndarray, h: float
                                  ) -> tuple[list[float], list[float]]:
    """One RK4 step of h written with :meth:`PlanarInertia.acceleration` calls (the plant inlines them)."""
    acc = plant._planar.acceleration      # type: ignore[union-attr]
    b1, b2 = plant.viscous_friction.tolist()
    L1, L2 = plant.torque_limit.tolist()
    s1, s2 = min(max(float(tau[0]), -L1), L1), min(max(float(tau[1]), -L2), L2)
    (q1, q2), (v1, v2) = q.tolist(), v.tolist()
    fr = b1 > 0.0 or b2 > 0.0

    def f(p2: float, w1: float, w2: float) -> tuple[float, float]:
        return acc(p2, w1, w2, s1 - b1 * w1, s2 - b2 * w2) if fr else acc(p2, w1, w2, s1, s2)

    h2, h6 = 0.5 * h, h / 6.0
    a11, a12 = f(q2, v1, v2)
    w21, w22 = v1 + h2 * a11, v2 + h2 * a12
    a21, a22 = f(q2 + h2 * v2, w21, w22)
    w31, w32 = v1 + h2 * a21, v2 + h2 * a22
    a31, a32 = f(q2 + h2 * w22, w31, w32)
    w41, w42 = v1 + h * a31, v2 + h * a32
    a41, a42 = f(q2 + h * w32, w41, w42)
    return ([q1 + h6 * (v1 + 2.0 * (w21 + w31) + w41), q2 + h6 * (v2 + 2.0 * (w22 + w32) + w42)],
            [v1 + h6 * (a11 + 2.0 * (a21 + a31) + a41), v2 + h6 * (a12 + 2.0 * (a22 + a32) + a42)])


@pytest.mark.parametrize('friction', [[0.0, 0.0], [0.3, 0.1]])
def test_inlined_rk4_equals_rk4_over_the_closed_form_bit_for_bit(run_states: list[Any], friction: list[float]
                                                                  ) -> None:
    """The plant's RK4 stages write PlanarInertia.acceleration out in place: the same bits as calling it."""
    plant = default_plant(viscous_friction=friction)
    for q, v, tau in run_states:
        for t_scale in (1.0, 40.0):             # saturated torques too
            plant.reset(q, v)
            plant.step(tau * t_scale)
            q_ref, v_ref = _rk4_over_planar_acceleration(plant, q, v, tau * t_scale, plant.control_period)
            assert plant.q.tolist() == q_ref and plant.v.tolist() == v_ref


def test_fast_path_saturates_and_rejects_like_the_general_one() -> None:
    for fast in (True, False):
        p = ScaraPlant.from_params(PLANT_PARAMS.validate({}), fast=fast)
        p.step(np.array([math.inf, -100.0]))     # saturated, as the general path does
        np.testing.assert_array_equal(p.applied_effort, [20.0, -10.0])
        with pytest.raises(MeasurementError):
            p.step(np.array([0.0, math.nan]))
