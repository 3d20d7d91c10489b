"""The Slotine-Li regressor against pinocchio's dynamics (crba, computeCoriolisMatrix, rnea)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from conftest import CONFIG
from hypothesis import given, settings
from hypothesis import strategies as st

from dual_space_controller.core.errors import ConfigError
from dual_space_controller.core.kinematics import load_urdf_model
from dual_space_controller.core.regressor import Regressor

# Both sides are sums of a few products of O(1) numbers computed in double precision: agreement to 1e-9
# (the figure) leaves six orders of magnitude above rounding for states of size <= 10.
TOL = 1e-9
# M_dot by central differences with h = 1e-6 has truncation error ~h^2 and rounding ~1e-16/h = 1e-10.
SKEW_TOL = 1e-7

SCARA = load_urdf_model(CONFIG / 'scara.urdf', ['joint1', 'joint2'])
SAMPLE = pin.buildSampleModelManipulator()   # 6 joints, gravity acts: exercises g and the full set


def _dynamics(model, q, q_dot, q_dot_r, q_ddot_r):
    data = model.createData()
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    C = pin.computeCoriolisMatrix(model, data, q, q_dot)
    g = pin.rnea(model, data, q, np.zeros(model.nv), np.zeros(model.nv))
    return M @ q_ddot_r + C @ q_dot_r + g, M, C


def _pi(model):
    return np.concatenate([model.inertias[i].toDynamicParameters() for i in range(1, model.njoints)])


vec = st.lists(st.floats(-10, 10), min_size=4, max_size=4)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-np.pi, np.pi), min_size=2, max_size=2), vec, vec)
def test_planar_2link_regressor_matches_pinocchio(q, a, b):
    q = np.array(q)
    q_dot, q_dot_r, q_ddot_r = np.array(a[:2]), np.array(a[2:]), np.array(b[:2])
    reg = Regressor(SCARA, 'planar_2link')
    theta = reg.base_from_inertial(_pi(SCARA))
    ref, _, _ = _dynamics(SCARA, q, q_dot, q_dot_r, q_ddot_r)
    np.testing.assert_allclose(reg.slotine_li(q, q_dot, q_dot_r, q_ddot_r) @ theta, ref, atol=TOL, rtol=0)


def test_planar_2link_base_parameters_are_the_textbook_ones():
    reg = Regressor(SCARA, 'planar_2link')
    theta = reg.base_from_inertial(_pi(SCARA))
    l1, m2, lc2 = 0.35, 2.0, 0.15
    izz1 = 3.0 * 0.35**2 / 3  # m l^2 / 12 + m (l/2)^2 about joint 1
    izz2 = 2.0 * 0.30**2 / 3
    np.testing.assert_allclose(theta, [izz1 + izz2 + m2 * l1**2, izz2, m2 * l1 * lc2], rtol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 10_000))
def test_full_regressor_matches_pinocchio_with_gravity(seed):
    rng = np.random.default_rng(seed)
    q = pin.randomConfiguration(SAMPLE)
    q_dot, q_dot_r, q_ddot_r = rng.uniform(-3, 3, (3, SAMPLE.nv))
    reg = Regressor(SAMPLE, 'full')
    ref, _, _ = _dynamics(SAMPLE, q, q_dot, q_dot_r, q_ddot_r)
    np.testing.assert_allclose(reg.slotine_li(q, q_dot, q_dot_r, q_ddot_r) @ _pi(SAMPLE), ref, atol=TOL, rtol=0)


@pytest.mark.parametrize('model', [SCARA, SAMPLE], ids=['scara', 'sample6'])
def test_M_dot_minus_2C_is_skew(model):
    rng = np.random.default_rng(1)
    data = model.createData()
    for _ in range(20):
        q = pin.randomConfiguration(model) if model is SAMPLE else rng.uniform(-3, 3, 2)
        q_dot = rng.uniform(-2, 2, model.nv)
        h = 1e-6

        def M_at(qq):
            M = pin.crba(model, data, qq)
            return np.triu(M) + np.triu(M, 1).T

        M_dot = (M_at(pin.integrate(model, q, h * q_dot)) - M_at(pin.integrate(model, q, -h * q_dot))) / (2 * h)
        C = pin.computeCoriolisMatrix(model, data, q, q_dot)
        N = M_dot - 2 * C
        np.testing.assert_allclose(N + N.T, 0.0, atol=SKEW_TOL)
        y = rng.normal(size=model.nv)
        assert abs(y @ N @ y) < SKEW_TOL * 10


def test_kinetic_energy_row():
    reg = Regressor(SCARA, 'planar_2link')
    theta = reg.base_from_inertial(_pi(SCARA))
    data = SCARA.createData()
    q, v = np.array([0.3, 1.1]), np.array([0.7, -0.4])
    M = pin.crba(SCARA, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    assert abs(reg.kinetic_energy_row(q, v) @ theta - 0.5 * v @ M @ v) < TOL


def test_planar_parameterization_refuses_other_arms():
    with pytest.raises(ConfigError, match=r'adaptation\.parameterization'):
        Regressor(SAMPLE, 'planar_2link')
    with pytest.raises(ConfigError, match=r'adaptation\.parameterization'):
        Regressor(SCARA, 'nonsense')


@pytest.mark.parametrize('model', [SCARA, SAMPLE], ids=['scara', 'sample6'])
def test_numerical_base_parameters_are_minimal_and_exact(model):
    reg = Regressor(model, 'base')
    theta = reg.base_from_inertial(_pi(model))
    rng = np.random.default_rng(5)
    W = []
    for _ in range(30):
        q = pin.randomConfiguration(model) if model is SAMPLE else rng.uniform(-3, 3, 2)
        q_dot, q_dot_r, q_ddot_r = rng.uniform(-2, 2, (3, model.nv))
        ref, _, _ = _dynamics(model, q, q_dot, q_dot_r, q_ddot_r)
        Y = reg.slotine_li(q, q_dot, q_dot_r, q_ddot_r)
        np.testing.assert_allclose(Y @ theta, ref, atol=1e-8, rtol=0)
        W.append(Y)
    W = np.vstack(W)
    assert np.linalg.matrix_rank(W) == reg.size     # no redundant column left
    if model is SCARA:
        assert reg.size == 4     # the textbook three plus m2 c2y
