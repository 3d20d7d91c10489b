"""Image-space and Cartesian-space regions, their potentials and region errors: the paper's (8)-(21).

Image features are stacked as ``x = [x_h1, x_v1, x_h2, x_v2, ...]`` (V, length 2m). The four fixed boundaries
of each point's region are given as two arrays of length 2m: ``lower = [x_hL1, x_vB1, ...]`` and
``upper = [x_hR1, x_vT1, ...]``.

With ``Δx = x - x_d`` and the boundary chosen by the side of ``x_d`` (9)-(10), every coordinate k has the
normalised distance ``u_k = Δx_k / (x_bk - x_dk) >= 0``, and the region function (8) of point i is

    f_i = u_hi^N + u_vi^N - 1                                                        (8)

so ``∂f_i/∂Δx_k = N u_k^(N-1) / (x_bk - x_dk)`` for the two coordinates k of point i (zero for the others).
The reference vector (unnumbered, before (23)) is ``x_a_dot_k = x_d_dot_k (1 - u_k)``; it is exactly the rate
that makes ``df_i/dt = ∂f_i/∂Δx (x_dot - x_a_dot)`` for a moving ``x_d``, the step of (29).

Reference: C. C. Cheah et al., "Reach then see: a new adaptive controller for robot manipulator based on
dual task-space information" (the equation numbers are the paper's).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ImageRegionGeometry:
    """Per-coordinate quantities shared by the high- and low-order functions at one (x, x_d).

    ``den`` is ``x_b - x_d`` (V, with the boundary picked by (9)-(10)), ``u`` is ``(x - x_d) / den`` (>= 0).
    """

    u: Array
    den: Array


def image_geometry(x: Array, x_d: Array, lower: Array, upper: Array) -> ImageRegionGeometry:
    """Boundary selection (9)-(10) and normalised distances for all 2m coordinates.

    Example: x = [-0.60, 0.70], x_d = [-0.57, 0.69], lower = [-0.635, 0.625], upper = [-0.505, 0.755]
    gives den = [-0.065, 0.065] and u = [0.4615..., 0.1538...].
    """
    d = x - x_d
    den = np.where(d <= 0.0, lower, upper) - x_d
    return ImageRegionGeometry(u=d / den, den=den)


def region_function(geo: ImageRegionGeometry, N: int) -> tuple[Array, Array]:
    """Region function (8) of every point and its gradient with respect to Δx.

    Returns ``f`` (m,) and ``grad`` (2m,) where ``grad[2i:2i+2]`` is ``(∂f_i/∂Δx_i)^T`` (the gradient of f_i
    with respect to the other points' coordinates is zero).
    """
    uN1 = geo.u ** (N - 1)
    f = (uN1 * geo.u).reshape(-1, 2).sum(axis=1) - 1.0
    grad = N * uN1 / geo.den
    return f, grad


def region_error(f: Array, grad: Array, a: float) -> Array:
    """Image region error (16)/(17): ``Δξ = Σ_i a min(0, f_i) (∂f_i/∂Δx)^T`` (2m,); zero outside the region."""
    return a * np.repeat(np.minimum(0.0, f), 2) * grad


def image_potential(f: Array, a: float) -> float:
    """One order's image potential (11) summed over the points, without the factor k_p α_x of (13).

    ``Σ_i a/2 (1 - min(0, f_i)^2)``; its gradient with respect to Δx is ``-Δξ`` of :func:`region_error`.
    """
    fm = np.minimum(0.0, f)
    return float(0.5 * a * np.sum(1.0 - fm * fm))


def reference_velocity(x_d_dot: Array, geo: ImageRegionGeometry) -> Array:
    """Reference vector x_a_dot (before (23)): ``x_d_dot - x_d_dot (x - x_d) / (x_b - x_d)`` per coordinate."""
    return x_d_dot * (1.0 - geo.u)


def reference_acceleration(x_d_dot: Array, x_d_ddot: Array, geo: ImageRegionGeometry, u_dot: Array) -> Array:
    """Time derivative of x_a_dot: ``x_d_ddot (1 - u) - x_d_dot u_dot``."""
    return x_d_ddot * (1.0 - geo.u) - x_d_dot * u_dot


def u_rate(x_dot: Array, x_a_dot: Array, geo: ImageRegionGeometry) -> Array:
    """``du/dt = (x_dot - x_a_dot) / (x_b - x_d)`` (V/s / V): the identity behind (29)."""
    return (x_dot - x_a_dot) / geo.den


def region_error_rate(f: Array, grad: Array, geo: ImageRegionGeometry, u_dot: Array, x_d_dot: Array,
                      N: int, a: float) -> Array:
    """Time derivative of the region error (16)/(17), analytically (needed for q_ddot_r).

    ``d/dt Δξ = a [1(f<0) f_dot ∂f/∂Δx + min(0, f) d/dt ∂f/∂Δx]`` with ``f_dot_i = Σ_k N u_k^(N-1) u_dot_k``
    and ``d/dt ∂f/∂Δx_k = N (N-1) u_k^(N-2) u_dot_k / den_k + N u_k^(N-1) x_d_dot_k / den_k^2``.
    """
    u = geo.u
    uN2 = u ** (N - 2) if N > 2 else np.ones_like(u)
    f_dot = (N * uN2 * u * u_dot).reshape(-1, 2).sum(axis=1)
    grad_dot = N * (N - 1) * uN2 * u_dot / geo.den + N * uN2 * u * x_d_dot / (geo.den * geo.den)
    inside = np.repeat((f < 0.0).astype(np.float64), 2)
    rate: Array = a * (inside * np.repeat(f_dot, 2) * grad + np.repeat(np.minimum(0.0, f), 2) * grad_dot)
    return rate


# ---------------------------------------------------------------------------------------------------------
# Cartesian region (18)-(21)


def cartesian_region(r: Array, center: Array, half_width: Array) -> tuple[Array, Array]:
    """Cartesian region functions (18) and their gradients.

    ``f_i = (r_i - r_ci)^2 / (r_bi - r_ci)^2 - 1`` with half-width ``w_i = |r_bi - r_ci|`` (m); each f_i
    depends only on r_i, so its gradient is the scalar ``2 (r_i - r_ci) / w_i^2`` on coordinate i.
    """
    d = r - center
    w2 = half_width * half_width
    return d * d / w2 - 1.0, 2.0 * d / w2


def cartesian_region_error(f: Array, grad: Array) -> Array:
    """Cartesian region error (21): ``Δε_r = Σ_i max(0, f_i) (∂f_i/∂r)^T`` (p,); zero inside the region."""
    return np.maximum(0.0, f) * grad


def cartesian_potential(f: Array) -> float:
    """Cartesian potential (19) without the factor k_p α_r: ``Σ_i 1/2 max(0, f_i)^2``.

    Its gradient with respect to r is ``Δε_r`` of :func:`cartesian_region_error`, the bracket of (20).
    """
    fp = np.maximum(0.0, f)
    return float(0.5 * np.sum(fp * fp))


def cartesian_region_error_rate(f: Array, grad: Array, r_dot: Array, half_width: Array) -> Array:
    """Time derivative of (21): ``1(f>0) (grad r_dot) grad + max(0, f) 2 r_dot / w^2`` per coordinate."""
    f_dot = grad * r_dot
    return np.where(f > 0.0, f_dot * grad, 0.0) + np.maximum(0.0, f) * 2.0 * r_dot / (half_width * half_width)


# ---------------------------------------------------------------------------------------------------------
# The control step's evaluator: the same equations on Python floats, one pass over the 2m coordinates.
# For m = 1 this is about ten times faster than the array functions above (numpy's per-call overhead of
# ~1 us dominates 2-vectors); the tests check that both agree. Inputs are sequences of floats (arrays are
# converted); outputs are lists.

Floats = Sequence[float] | Array


def _floats(v: Floats) -> list[float]:
    if type(v) is list:
        return v
    if isinstance(v, np.ndarray):
        out: list[float] = v.tolist()
        return out
    return list(v)


class ImageTerms(NamedTuple):
    """Image-side quantities of one control step (V-based; see the module docstring)."""

    dxi_h: list[float]      #: (16)
    dxi_l: list[float]      #: (17)
    xi: list[float]         #: Δξ_h + Δξ_l
    xi_dot: list[float]     #: d/dt (Δξ_h + Δξ_l)
    x_a_dot: list[float]    #: reference vector
    x_a_ddot: list[float]   #: its time derivative
    f_h: list[float]        #: (m,) high-order region function per point
    potential: float        #: Σ_i P_hi + P_li of (11) without k_p α_x
    inside: bool            #: every point inside its high-order region (f_h < 0)


def image_terms(x: Floats, x_d: Floats, x_d_dot: Floats, x_d_ddot: Floats, x_dot: Floats,
                lower: Sequence[float], upper: Sequence[float], N_h: int, N_l: int, a_h: float, a_l: float
                ) -> ImageTerms:
    """(8)-(17), the reference vector and their time derivatives in one pass on floats."""
    return image_terms_floats(_floats(x), _floats(x_d), _floats(x_d_dot), _floats(x_d_ddot), _floats(x_dot),
                              lower, upper, N_h, N_l, a_h, a_l)


def image_terms_floats(xl: list[float], dl: list[float], vl: list[float], al: list[float], xdl: list[float],
                       lower: Sequence[float], upper: Sequence[float], N_h: int, N_l: int, a_h: float, a_l: float
                       ) -> ImageTerms:
    """:func:`image_terms` of lists of floats (the control step's entry)."""
    n2 = len(xl)
    if n2 == 2:
        return _image_terms_1(xl, dl, vl, al, xdl, lower, upper, N_h, N_l, a_h, a_l)
    dh, dlo, dhd, dld, xa, xaa = [0.0] * n2, [0.0] * n2, [0.0] * n2, [0.0] * n2, [0.0] * n2, [0.0] * n2
    xi, xi_dot = [0.0] * n2, [0.0] * n2
    fh_out: list[float] = []
    pot = 0.0
    inside = True
    gh, gl, ghd, gld = [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]
    Nh1, Nl1 = N_h * (N_h - 1), N_l * (N_l - 1)
    for i in range(0, n2, 2):
        fh = fl = fhd = fld = 0.0
        for j in (0, 1):
            k = i + j
            d = xl[k] - dl[k]
            den = (lower[k] if d <= 0.0 else upper[k]) - dl[k]
            u = d / den
            vd = vl[k]
            xa_k = vd * (1.0 - u)
            ud = (xdl[k] - xa_k) / den
            xa[k] = xa_k
            xaa[k] = al[k] * (1.0 - u) - vd * ud
            den2 = den * den
            uN2 = u ** (N_h - 2)
            uN1 = uN2 * u
            fh += uN1 * u
            fhd += N_h * uN1 * ud
            gh[j] = N_h * uN1 / den
            ghd[j] = Nh1 * uN2 * ud / den + N_h * uN1 * vd / den2
            uN2 = u ** (N_l - 2)
            uN1 = uN2 * u
            fl += uN1 * u
            fld += N_l * uN1 * ud
            gl[j] = N_l * uN1 / den
            gld[j] = Nl1 * uN2 * ud / den + N_l * uN1 * vd / den2
        fh -= 1.0
        fl -= 1.0
        mh = fh if fh < 0.0 else 0.0
        ml = fl if fl < 0.0 else 0.0
        fh_out.append(fh)
        inside = inside and fh < 0.0
        pot += 0.5 * a_h * (1.0 - mh * mh) + 0.5 * a_l * (1.0 - ml * ml)
        for j in (0, 1):
            k = i + j
            h, lo = a_h * mh * gh[j], a_l * ml * gl[j]
            hd = a_h * ((fhd * gh[j] if fh < 0.0 else 0.0) + mh * ghd[j])
            ld = a_l * ((fld * gl[j] if fl < 0.0 else 0.0) + ml * gld[j])
            dh[k], dlo[k], dhd[k], dld[k] = h, lo, hd, ld
            xi[k], xi_dot[k] = h + lo, hd + ld
    return ImageTerms(dh, dlo, xi, xi_dot, xa, xaa, fh_out, pot, inside)


def _image_terms_1(xl: list[float], dl: list[float], vl: list[float], al: list[float], xdl: list[float],
                   lower: Sequence[float], upper: Sequence[float], N_h: int, N_l: int, a_h: float, a_l: float
                   ) -> ImageTerms:
    """:func:`image_terms` for one point (m = 1), unrolled: the same operations in the same order."""
    Nh1, Nl1 = N_h * (N_h - 1), N_l * (N_l - 1)
    # coordinate h
    d = xl[0] - dl[0]
    den = (lower[0] if d <= 0.0 else upper[0]) - dl[0]
    u = d / den
    v = vl[0]
    xa0 = v * (1.0 - u)
    ud = (xdl[0] - xa0) / den
    xaa0 = al[0] * (1.0 - u) - v * ud
    den2 = den * den
    uN2 = u ** (N_h - 2)
    uN1 = uN2 * u
    fh = 0.0 + uN1 * u
    fhd = 0.0 + N_h * uN1 * ud
    gh0 = N_h * uN1 / den
    ghd0 = Nh1 * uN2 * ud / den + N_h * uN1 * v / den2
    uN2 = u ** (N_l - 2)
    uN1 = uN2 * u
    fl = 0.0 + uN1 * u
    fld = 0.0 + N_l * uN1 * ud
    gl0 = N_l * uN1 / den
    gld0 = Nl1 * uN2 * ud / den + N_l * uN1 * v / den2
    # coordinate v
    d = xl[1] - dl[1]
    den = (lower[1] if d <= 0.0 else upper[1]) - dl[1]
    u = d / den
    v = vl[1]
    xa1 = v * (1.0 - u)
    ud = (xdl[1] - xa1) / den
    xaa1 = al[1] * (1.0 - u) - v * ud
    den2 = den * den
    uN2 = u ** (N_h - 2)
    uN1 = uN2 * u
    fh += uN1 * u
    fhd += N_h * uN1 * ud
    gh1 = N_h * uN1 / den
    ghd1 = Nh1 * uN2 * ud / den + N_h * uN1 * v / den2
    uN2 = u ** (N_l - 2)
    uN1 = uN2 * u
    fl += uN1 * u
    fld += N_l * uN1 * ud
    gl1 = N_l * uN1 / den
    gld1 = Nl1 * uN2 * ud / den + N_l * uN1 * v / den2
    fh -= 1.0
    fl -= 1.0
    inh, inl = fh < 0.0, fl < 0.0
    mh = fh if inh else 0.0
    ml = fl if inl else 0.0
    pot = 0.0 + (0.5 * a_h * (1.0 - mh * mh) + 0.5 * a_l * (1.0 - ml * ml))
    h0, h1, l0, l1 = a_h * mh * gh0, a_h * mh * gh1, a_l * ml * gl0, a_l * ml * gl1
    hd0 = a_h * ((fhd * gh0 if inh else 0.0) + mh * ghd0)
    hd1 = a_h * ((fhd * gh1 if inh else 0.0) + mh * ghd1)
    ld0 = a_l * ((fld * gl0 if inl else 0.0) + ml * gld0)
    ld1 = a_l * ((fld * gl1 if inl else 0.0) + ml * gld1)
    return ImageTerms([h0, h1], [l0, l1], [h0 + l0, h1 + l1], [hd0 + ld0, hd1 + ld1], [xa0, xa1], [xaa0, xaa1],
                      [fh], pot, inh)


class CartesianTerms(NamedTuple):
    """Cartesian-side quantities of one control step."""

    deps_r: list[float]        #: (21)
    deps_r_dot: list[float]    #: its time derivative
    potential: float           #: (19) without k_p α_r
    inside: bool               #: Δε_r == 0


def cartesian_terms(r: Floats, r_dot: Floats, center: Sequence[float], half_width: Sequence[float]
                    ) -> CartesianTerms:
    """(18)-(21) and the rate of (21) in one pass on floats."""
    return cartesian_terms_floats(_floats(r), _floats(r_dot), center, half_width)


def cartesian_terms_floats(rl: list[float], vl: list[float], center: Sequence[float], half_width: Sequence[float]
                           ) -> CartesianTerms:
    """:func:`cartesian_terms` of lists of floats (the control step's entry)."""
    if len(rl) == 2:   # p = 2, unrolled: the same operations in the same order
        e0 = ed0 = p0 = e1 = ed1 = p1 = 0.0
        d = rl[0] - center[0]
        w2 = half_width[0] * half_width[0]
        f0 = d * d / w2 - 1.0
        if f0 > 0.0:
            g = 2.0 * d / w2
            e0, ed0, p0 = f0 * g, g * vl[0] * g + f0 * 2.0 * vl[0] / w2, 0.5 * f0 * f0
        d = rl[1] - center[1]
        w2 = half_width[1] * half_width[1]
        f1 = d * d / w2 - 1.0
        if f1 > 0.0:
            g = 2.0 * d / w2
            e1, ed1, p1 = f1 * g, g * vl[1] * g + f1 * 2.0 * vl[1] / w2, 0.5 * f1 * f1
        return CartesianTerms([e0, e1], [ed0, ed1], 0.0 + p0 + p1, not (f0 > 0.0 or f1 > 0.0))
    eps: list[float] = []
    eps_dot: list[float] = []
    pot = 0.0
    outside = False
    for ri, vi, ci, wi in zip(rl, vl, center, half_width, strict=True):
        d = ri - ci
        w2 = wi * wi
        f = d * d / w2 - 1.0
        if f > 0.0:
            outside = True
            g = 2.0 * d / w2
            eps.append(f * g)
            eps_dot.append(g * vi * g + f * 2.0 * vi / w2)
            pot += 0.5 * f * f
        else:
            eps.append(0.0)
            eps_dot.append(0.0)
    return CartesianTerms(eps, eps_dot, pot, not outside)
