"""Regions, potentials and region errors (8)-(21) against finite differences, at random points (hypothesis)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from dual_space_controller.core.regions import (
    cartesian_potential,
    cartesian_region,
    cartesian_region_error,
    cartesian_region_error_rate,
    image_geometry,
    image_potential,
    reference_acceleration,
    reference_velocity,
    region_error,
    region_error_rate,
    region_function,
    u_rate,
)
from dual_space_controller.core.trajectory import EllipseTrajectory

LOWER = np.array([-0.635, 0.625])
UPPER = np.array([-0.505, 0.755])
A_H, A_L = 0.002, 0.1

# Central differences of a smooth function with step h have truncation error ~ h^2 f''' and rounding error
# ~ eps |f| / h. With h = 1e-7 V on functions of magnitude <= ~1e3 in the image region, both stay below
# ~1e-6 relative; the high-order (N = 20) terms are largest near the boundary, hence the relative tolerance.
H = 1e-7
REL_TOL = 2e-5
ABS_TOL = 1e-8

coord_h = st.floats(-0.70, -0.44)
coord_v = st.floats(0.56, 0.82)
xd_h = st.floats(-0.62, -0.52)
xd_v = st.floats(0.64, 0.74)


def _potential(x: np.ndarray, x_d: np.ndarray, N: int, a: float) -> float:
    geo = image_geometry(x, x_d, np.tile(LOWER, len(x) // 2), np.tile(UPPER, len(x) // 2))
    f, _ = region_function(geo, N)
    return image_potential(f, a)


def _fd_grad(fun, x: np.ndarray) -> np.ndarray:
    g = np.zeros_like(x)
    for k in range(len(x)):
        e = np.zeros_like(x)
        e[k] = H
        g[k] = (fun(x + e) - fun(x - e)) / (2 * H)
    return g


def _away_from_xd(x: np.ndarray, x_d: np.ndarray) -> bool:
    # The boundary switch (9)-(10) at x = x_d makes the N_l = 2 Hessian one-sided there; keep the stencil
    # on one side (the gradient itself is continuous).
    return bool(np.all(np.abs(x - x_d) > 10 * H))


@settings(max_examples=300, deadline=None)
@given(coord_h, coord_v, coord_h, coord_v, xd_h, xd_v, xd_h, xd_v, st.sampled_from([(20, 2), (30, 4), (2, 2)]))
def test_image_region_errors_are_negative_gradients(xh1, xv1, xh2, xv2, dh1, dv1, dh2, dv2, orders):
    """Δξ of (16)-(17) equals -∂P/∂Δx of (11) (without k_p α_x), for m = 2 points, inside and outside."""
    x = np.array([xh1, xv1, xh2, xv2])
    x_d = np.array([dh1, dv1, dh2, dv2])
    if not _away_from_xd(x, x_d):
        return
    lower, upper = np.tile(LOWER, 2), np.tile(UPPER, 2)
    for N, a in zip(orders, (A_H, A_L), strict=True):
        geo = image_geometry(x, x_d, lower, upper)
        f, grad = region_function(geo, N)
        dxi = region_error(f, grad, a)
        if np.any(np.abs(f) < 1e-3):
            continue  # on the region boundary the stencil straddles the kink of P's second derivative
        fd = _fd_grad(lambda y, N=N, a=a: _potential(y, x_d, N, a), x)
        np.testing.assert_allclose(dxi, -fd, rtol=REL_TOL, atol=ABS_TOL * max(1.0, float(np.abs(fd).max())))
        # zero outside the region, non-zero inside (away from x_d)
        for i in range(2):
            if f[i] > 0:
                assert np.all(dxi[2 * i:2 * i + 2] == 0.0)


def test_region_function_values_and_boundaries():
    """(8)-(10): f = -1 at x_d, f = 0 on each of the four boundaries, f > 0 outside, for any x_d inside."""
    x_d = np.array([-0.55, 0.71])
    for N in (2, 20):
        f, _ = region_function(image_geometry(x_d, x_d, LOWER, UPPER), N)
        assert f[0] == -1.0
        for x in ([-0.635, 0.71], [-0.505, 0.71], [-0.55, 0.625], [-0.55, 0.755]):
            f, _ = region_function(image_geometry(np.array(x), x_d, LOWER, UPPER), N)
            assert abs(f[0]) < 1e-12
        f, _ = region_function(image_geometry(np.array([-0.64, 0.71]), x_d, LOWER, UPPER), N)
        assert f[0] > 0


@settings(max_examples=200, deadline=None)
@given(st.floats(0.2, 0.7), st.floats(-0.1, 0.45), st.floats(0.0, 3.0))
def test_cartesian_region_error_is_gradient(r1, r2, _):
    """Δε_r of (21) equals +∂/∂r of (19) without k_p α_r; zero inside the region."""
    c, w = np.array([0.42, 0.18]), np.array([0.045, 0.045])
    r = np.array([r1, r2])
    f, g = cartesian_region(r, c, w)
    eps = cartesian_region_error(f, g)
    fd = _fd_grad(lambda y: cartesian_potential(cartesian_region(y, c, w)[0]), r)
    np.testing.assert_allclose(eps, fd, rtol=REL_TOL, atol=1e-6)
    if np.all(np.abs(r - c) < w):
        assert not eps.any()


def _moving_point(t: float) -> tuple[np.ndarray, np.ndarray]:
    """A smooth image path x(t) and its velocity (crossing x_d and the region boundary)."""
    x = np.array([-0.57 + 0.05 * np.sin(1.3 * t + 0.2), 0.69 + 0.04 * np.cos(0.7 * t)])
    xd = np.array([0.05 * 1.3 * np.cos(1.3 * t + 0.2), -0.04 * 0.7 * np.sin(0.7 * t)])
    return x, xd


TRAJ = EllipseTrajectory(np.array([-0.57, 0.69]), np.array([0.026, 0.028]), 12.0, np.pi, 1.0)
# Time step of the central difference in time: the ellipse moves at ~0.3 V/s, N = 20 terms have large third
# derivatives near the boundary; 1e-6 s keeps the truncation error ~1e-7 relative.
HT = 1e-6


@settings(max_examples=150, deadline=None)
@given(st.floats(0.05, 5.0), st.sampled_from([2, 20]))
def test_df_dt_equals_gradient_times_x_dot_minus_x_a_dot(t, N):
    """d f/dt = (∂f/∂Δx)(x_dot - x_a_dot) for a moving x_d (the step of (29)); also d/dt Δξ analytic."""
    def state(tt):
        x, x_dot = _moving_point(tt)
        x_d, x_d_dot, x_d_ddot = TRAJ.evaluate(tt)
        geo = image_geometry(x, x_d, LOWER, UPPER)
        f, grad = region_function(geo, N)
        return x, x_dot, x_d, x_d_dot, x_d_ddot, geo, f, grad

    x, x_dot, x_d, x_d_dot, x_d_ddot, geo, f, grad = state(t)
    if not _away_from_xd(x, x_d) or np.any(np.abs(x - x_d) < 1e-4):
        return
    fp, fm = state(t + HT)[6], state(t - HT)[6]
    df_dt = (fp - fm) / (2 * HT)
    x_a_dot = reference_velocity(x_d_dot, geo)
    analytic = float(grad @ (x_dot - x_a_dot))
    np.testing.assert_allclose(df_dt[0], analytic, rtol=1e-5, atol=1e-8)

    # d/dt of the region error and of the reference vector, analytically, against the same difference
    u_dot = u_rate(x_dot, x_a_dot, geo)
    dxi_dot = region_error_rate(f, grad, geo, u_dot, x_d_dot, N, A_L)
    sp, sm = state(t + HT), state(t - HT)
    dxi_p = region_error(sp[6], sp[7], A_L)
    dxi_m = region_error(sm[6], sm[7], A_L)
    np.testing.assert_allclose(dxi_dot, (dxi_p - dxi_m) / (2 * HT), rtol=1e-4, atol=1e-7)
    xa_p = reference_velocity(sp[3], sp[5])
    xa_m = reference_velocity(sm[3], sm[5])
    x_a_ddot = reference_acceleration(x_d_dot, x_d_ddot, geo, u_dot)
    np.testing.assert_allclose(x_a_ddot, (xa_p - xa_m) / (2 * HT), rtol=1e-4, atol=1e-7)


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 6.0))
def test_cartesian_error_rate(t):
    c, w = np.array([0.42, 0.18]), np.array([0.045, 0.045])

    def r_of(tt):
        return np.array([0.42 + 0.1 * np.sin(tt), 0.18 + 0.08 * np.cos(1.7 * tt)])

    r = r_of(t)
    r_dot = np.array([0.1 * np.cos(t), -0.08 * 1.7 * np.sin(1.7 * t)])
    f, g = cartesian_region(r, c, w)
    if np.any(np.abs(np.abs(r - c) - w) < 1e-5):
        return  # at the boundary the error is C1 but its rate switches
    analytic = cartesian_region_error_rate(f, g, r_dot, w)
    ep = cartesian_region_error(*cartesian_region(r_of(t + HT), c, w))
    em = cartesian_region_error(*cartesian_region(r_of(t - HT), c, w))
    np.testing.assert_allclose(analytic, (ep - em) / (2 * HT), rtol=1e-5, atol=1e-6)


def test_signs_of_high_and_low_errors_agree():
    """The proof's step after (31): Δξ_h and Δξ_l have the same sign per coordinate (odd N - 1)."""
    rng = np.random.default_rng(3)
    x_d = np.array([-0.55, 0.71])
    for _ in range(500):
        x = x_d + rng.uniform(-0.06, 0.06, 2)
        geo = image_geometry(x, x_d, LOWER, UPPER)
        dh = region_error(*region_function(geo, 20), A_H)
        dl = region_error(*region_function(geo, 2), A_L)
        assert np.all(dh * dl >= 0.0)
