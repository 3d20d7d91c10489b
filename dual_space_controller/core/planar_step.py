"""The control step of the default world's case fused into one function on Python floats.

The case: the planar 2R arm (:class:`~.planar.PlanarKinematics`), one affine camera (constant J_I), the
paper's law or its image_only variant on floats (:class:`~.laws.DualSpaceLaw2x2`) and the planar_2link
regressor in closed form (:class:`~.models.Planar2LinkDynamics`). Through the seams of
:class:`~.controller.DualSpaceController` one step of it makes about fifteen Python calls and builds a dozen
lists and NamedTuples between them; that call overhead, not the arithmetic, was most of the step's time. Here the
same equations run in one function, on local floats:

    kinematics (1)-(2), J_I (3)             r = h(q), J_m, J_m_dot, σ_min(J_m), x_dot = J_I r_dot
    singularity guard                        λ = 0 above σ_0, else the damping of :func:`~.kinematics.damping`
    Cartesian region (18)-(21)               Δε_r, its rate, P_r
    trajectory and its clock (22)            x_d(τ), frozen outside the Cartesian region or without vision
    image region (8)-(17), reference vector  Δξ_h, Δξ_l, their rates, x_a_dot, x_a_ddot, f_h, P_c
    (23)                                     q_dot_r = J_m^+ w, s = q_dot - q_dot_r, analytic q_ddot_r
    (24)                                     τ = k_p J_m^T (α_x J_I^T ξ - α_r ε) - K_v s + Y_d θ_hat, the limit
    (25)                                     θ_hat' = -L_d Y_d^T s, Euler, the box, the positive-inertia hold

Every expression is the one of the seam it replaces (:mod:`.planar`, :mod:`.models`, :mod:`.regions`,
:mod:`.laws`, :mod:`.controller`), written in the same order, so the fused step gives the seams' results bit
for bit: ``test_core.py`` holds it to them exactly (``fused=False``) and to the general path (pinocchio,
numpy) to 1e-12, over states of real runs and at random states in and out of every region and in the
singularity guard's damped zone. :meth:`DualSpaceController.step` chooses it automatically
(``DualSpaceController.fused_path``); everything else (any URDF arm, m points, the pinhole camera, the
baselines, other parameterizations) takes the seams.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.core.errors import MeasurementError
from dual_space_controller.core.kinematics import damping
from dual_space_controller.core.planar import PlanarKinematics
from dual_space_controller.core.step_types import (
    ControllerState,
    EncoderHistory,
    Phase,
    StepConstants,
    StepOutput,
)
from dual_space_controller.core.trajectory import TrajectoryClock

Array = NDArray[np.float64]

#: ``(t, r, x, x_stamp, history) -> (x_used, x_used as floats)``: latency compensation (the controller's).
Compensate = Callable[[float, list[float], Array, float, EncoderHistory], tuple[Array, list[float]]]

_REACHING, _TRANSITION, _TRACKING = Phase.REACHING, Phase.TRANSITION, Phase.TRACKING
_fromiter, _FLOAT = np.fromiter, np.float64


class PlanarAffineStep:
    """The fused step (see the module) for one configuration; ``step`` has the signature of the controller's."""

    def __init__(self, c: StepConstants, kin: PlanarKinematics, J_I: tuple[float, float, float, float],
                 J_I_pinv: tuple[float, float, float, float], gains: tuple[float, float, float], *,
                 use_cartesian: bool, compensate: Compensate) -> None:
        """``gains`` = (k_p, α_x, α_r); ``compensate`` moves a late measurement to the present."""
        if c.m2 != 2 or len(c.K_v) != 2 or len(c.L_d) != 3:
            raise ValueError('the fused step is for n = 2 joints, m = 1 point and the planar_2link set')
        g = kin.geometry
        self._c = c
        self._x_d_of = c.x_d_of
        self._compensate = compensate
        self._cart = use_cartesian
        self._fs = c.field_slices
        if self._fs[-1].stop != 31:
            raise ValueError('the fused step writes 31 output values (n = 2, m = 1, p = 2, n_theta = 3)')
        self._nan_x = c.nan_x_arr
        self._geo = (g.psi1, g.psi2, *g.t1, *g.t2, *g.t_f)
        self._cam = (*J_I, *J_I_pinv)
        self._law = gains
        self._regions = (*c.lower, *c.upper, c.N_h, c.N_l, c.a_h, c.a_l, *c.r_c,
                         c.r_w[0] * c.r_w[0], c.r_w[1] * c.r_w[1], c.k_pa_x, c.k_pa_r, c.P_c_plateau)
        self._guard = (c.sigma0, c.lambda_max)
        self._dyn = (*c.K_v, *c.L_d, c.dt)

    def step(self, state: ControllerState, t: float, q: Array, q_dot: Array, x: Array,
             x_stamp: float | None = None) -> tuple[Array, ControllerState, StepOutput]:
        """One control step at time ``t`` (s): :meth:`DualSpaceController.step` for this case."""
        c = self._c
        if q.shape != (2,) or q_dot.shape != (2,):
            raise MeasurementError(f'q and q_dot must have shape (2,), got {q.shape} and {q_dot.shape}')
        if x.shape != (2,):
            raise MeasurementError(f'x must have shape (2,), got {x.shape}')
        q1, q2 = q.tolist()
        v1, v2 = q_dot.tolist()
        th1, th2, th3 = state.theta_hat.tolist()

        # -- the controller's models (1)-(3): PlanarKinematics.floats, PlanarAffineModel.evaluate
        psi1, psi2, t1x, t1y, t2x, t2y, tfx, tfy = self._geo
        i00, i01, i10, i11, p00, p01, p10, p11 = self._cam
        a1 = psi1 + q1
        a12 = a1 + psi2 + q2
        c1, s1 = math.cos(a1), math.sin(a1)
        c12, s12 = math.cos(a12), math.sin(a12)
        ex, ey = c12 * tfx - s12 * tfy, s12 * tfx + c12 * tfy
        dx = c1 * t2x - s1 * t2y + ex
        dy = s1 * t2x + c1 * t2y + ey
        rdx = -dy * v1 - ey * v2
        rdy = dx * v1 + ex * v2
        w = v1 + v2
        det = ey * dx - dy * ex
        tr = dy * dy + ey * ey + dx * dx + ex * ex
        smax = math.sqrt(0.5 * (tr + math.sqrt(max(0.0, tr * tr - 4.0 * det * det))))
        rx, ry = t1x + dx, t1y + dy
        j00, j01, j10, j11 = -dy, -ey, dx, ex                   # J_m
        d00, d01, d10, d11 = -rdy, -w * ex, rdx, -w * ey         # J_m_dot
        sigma = abs(det) / smax if smax > 0.0 else 0.0
        xv0, xv1 = i00 * rdx + i01 * rdy, i10 * rdx + i11 * rdy  # x_dot = J_I r_dot
        sigma0, lambda_max = self._guard
        lam = 0.0 if sigma >= sigma0 else damping(sigma, sigma0, lambda_max)
        history = state.history.record(t, [rx, ry], c.history) if c.latency_comp else state.history

        # -- the measurement: stale -> not visible; latency compensation (DualSpaceController._measurement)
        x_used = x
        if x_stamp is None:
            x0, x1 = x.tolist()
        else:
            age = t - x_stamp
            if c.image_timeout > 0.0 and age > c.image_timeout + 1e-12:
                x_used = self._nan_x
                x0 = x1 = math.nan
            elif not c.latency_comp or age <= 0.0:
                x0, x1 = x.tolist()
            else:
                x_used, (x0, x1) = self._compensate(t, [rx, ry], x, x_stamp, history)

        # -- regions (8)-(22): DualSpaceController._regions with cartesian_terms_floats, _image_terms_1
        (lo0, lo1, up0, up1, N_h, N_l, a_h, a_l, rc0, rc1, w20, w21, k_pa_x, k_pa_r,
         P_c_plateau) = self._regions
        e0 = ed0 = e1 = ed1 = 0.0
        if self._cart:
            p0 = p1 = 0.0
            d = rx - rc0
            f0 = d * d / w20 - 1.0
            if f0 > 0.0:
                g = 2.0 * d / w20
                e0, ed0, p0 = f0 * g, g * rdx * g + f0 * 2.0 * rdx / w20, 0.5 * f0 * f0
            d = ry - rc1
            f1 = d * d / w21 - 1.0
            if f1 > 0.0:
                g = 2.0 * d / w21
                e1, ed1, p1 = f1 * g, g * rdy * g + f1 * 2.0 * rdy / w21, 0.5 * f1 * f1
            in_cartesian, P_r = not (f0 > 0.0 or f1 > 0.0), k_pa_r * (0.0 + p0 + p1)
        else:
            in_cartesian, P_r = True, 0.0
        visible = math.isfinite(x0) and math.isfinite(x1)
        running = in_cartesian and visible
        (xd0, xd1), (vd0, vd1), (ad0, ad1) = self._x_d_of(state.clock.tau)
        if not running:   # frozen outside the Cartesian region or without vision
            vd0 = vd1 = ad0 = ad1 = 0.0
        if not visible:   # outside the image region: region errors zero, P_c at its plateau
            g0 = g1 = gd0 = gd1 = xa0 = xa1 = xaa0 = xaa1 = h0 = h1 = l0 = l1 = 0.0
            fh, P_c, in_image, image_error = math.inf, P_c_plateau, False, math.nan
        else:
            Nh1, Nl1 = N_h * (N_h - 1), N_l * (N_l - 1)
            # coordinate h
            d = x0 - xd0
            den = (lo0 if d <= 0.0 else up0) - xd0
            u = d / den
            xa0 = vd0 * (1.0 - u)
            ud = (xv0 - xa0) / den
            xaa0 = ad0 * (1.0 - u) - vd0 * ud
            den2 = den * den
            uN2 = u ** (N_h - 2)
            uN1 = uN2 * u
            fh = 0.0 + uN1 * u
            fhd = 0.0 + N_h * uN1 * ud
            gh0 = N_h * uN1 / den
            ghd0 = Nh1 * uN2 * ud / den + N_h * uN1 * vd0 / den2
            uN2 = u ** (N_l - 2)
            uN1 = uN2 * u
            fl = 0.0 + uN1 * u
            fld = 0.0 + N_l * uN1 * ud
            gl0 = N_l * uN1 / den
            gld0 = Nl1 * uN2 * ud / den + N_l * uN1 * vd0 / den2
            # coordinate v
            d = x1 - xd1
            den = (lo1 if d <= 0.0 else up1) - xd1
            u = d / den
            xa1 = vd1 * (1.0 - u)
            ud = (xv1 - xa1) / den
            xaa1 = ad1 * (1.0 - u) - vd1 * ud
            den2 = den * den
            uN2 = u ** (N_h - 2)
            uN1 = uN2 * u
            fh += uN1 * u
            fhd += N_h * uN1 * ud
            gh1 = N_h * uN1 / den
            ghd1 = Nh1 * uN2 * ud / den + N_h * uN1 * vd1 / den2
            uN2 = u ** (N_l - 2)
            uN1 = uN2 * u
            fl += uN1 * u
            fld += N_l * uN1 * ud
            gl1 = N_l * uN1 / den
            gld1 = Nl1 * uN2 * ud / den + N_l * uN1 * vd1 / den2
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
            g0, g1, gd0, gd1 = h0 + l0, h1 + l1, hd0 + ld0, hd1 + ld1        # ξ, ξ_dot
            P_c, in_image, image_error = k_pa_x * pot, inh, math.dist((x0, x1), (xd0, xd1))

        # -- (23): DualSpaceLaw2x2.reference
        kp, ax, ar = self._law
        f0 = ax * (i00 * g0 + i10 * g1) - ar * e0          # α_x J_I^T ξ - α_r ε
        f1 = ax * (i01 * g0 + i11 * g1) - ar * e1
        w0 = p00 * xa0 + p01 * xa1 + f0
        w1 = p10 * xa0 + p11 * xa1 + f1
        wd0 = p00 * xaa0 + p01 * xaa1 + ax * (i00 * gd0 + i10 * gd1) - ar * ed0
        wd1 = p10 * xaa0 + p11 * xaa1 + ax * (i01 * gd0 + i11 * gd1) - ar * ed1
        if lam == 0.0:   # J_m^+ = J_m^-1, q_ddot_r = J_m^-1 (w_dot - J_m_dot q_dot_r)
            det = j00 * j11 - j01 * j10
            qr0 = (j11 * w0 - j01 * w1) / det
            qr1 = (j00 * w1 - j10 * w0) / det
            b0 = wd0 - (d00 * qr0 + d01 * qr1)
            b1 = wd1 - (d10 * qr0 + d11 * qr1)
            qa0, qa1 = (j11 * b0 - j01 * b1) / det, (j00 * b1 - j10 * b0) / det
        else:            # the damped inverse, its rate at constant λ (see laws.DualSpaceLaw2x2)
            l2 = lam * lam
            b00 = j00 * j00 + j01 * j01 + l2
            b01 = j00 * j10 + j01 * j11
            b11 = j10 * j10 + j11 * j11 + l2
            bdet = b00 * b11 - b01 * b01
            u0, u1 = (b11 * w0 - b01 * w1) / bdet, (b00 * w1 - b01 * w0) / bdet
            qr0, qr1 = j00 * u0 + j10 * u1, j01 * u0 + j11 * u1
            z0, z1 = d00 * u0 + d10 * u1, d01 * u0 + d11 * u1               # J_dot^T u
            b0 = wd0 - (d00 * qr0 + d01 * qr1) - (j00 * z0 + j01 * z1)
            b1 = wd1 - (d10 * qr0 + d11 * qr1) - (j10 * z0 + j11 * z1)
            y0, y1 = (b11 * b0 - b01 * b1) / bdet, (b00 * b1 - b01 * b0) / bdet
            qa0, qa1 = z0 + j00 * y0 + j10 * y1, z1 + j01 * y0 + j11 * y1
        s0, s1 = v1 - qr0, v2 - qr1
        F0, F1 = kp * (j00 * f0 + j10 * f1), kp * (j01 * f0 + j11 * f1)

        # -- (24): Planar2LinkDynamics.torque (planar_2link_regressor, planar_2link_kinetic_row), the limit
        K0, K1, L1, L2, L3, dt = self._dyn
        cq, sq = math.cos(q2), math.sin(q2)
        y0, y1, y2 = qa0, qa1, cq * (2.0 * qa0 + qa1) - sq * (v2 * qr0 + (v1 + v2) * qr1)
        y3, y4, y5 = 0.0, qa0 + qa1, cq * qa0 + sq * v1 * qr0
        T_hat = 0.5 * s0 * s0 * th1 + (s0 * s1 + 0.5 * s1 * s1) * th2 + cq * (s0 * s0 + s0 * s1) * th3   # 1/2 s^T M s
        tr0 = F0 - K0 * s0 + (y0 * th1 + y1 * th2 + y2 * th3)
        tr1 = F1 - K1 * s1 + (y3 * th1 + y4 * th2 + y5 * th3)
        if c.tau_max is None:
            tu0, tu1 = tr0, tr1
        else:
            lim0, lim1 = c.tau_max
            tu0, tu1 = min(max(tr0, -lim0), lim0), min(max(tr1, -lim1), lim1)

        # -- (25): DualSpaceController._adapt with Planar2LinkDynamics.theta_rate
        held = False
        if not c.adapt:
            td1 = td2 = td3 = 0.0
            n1, n2, n3 = th1, th2, th3
        else:
            td1, td2, td3 = -L1 * (y0 * s0 + y3 * s1), -L2 * (y1 * s0 + y4 * s1), -L3 * (y2 * s0 + y5 * s1)
            n1, n2, n3 = th1 + dt * td1, th2 + dt * td2, th3 + dt * td3
            if c.theta_min is not None:
                lo_1, lo_2, lo_3 = c.theta_min
                n1, n2, n3 = max(n1, lo_1), max(n2, lo_2), max(n3, lo_3)
            if c.theta_max is not None:
                hi_1, hi_2, hi_3 = c.theta_max
                n1, n2, n3 = min(n1, hi_1), min(n2, hi_2), min(n3, hi_3)
            if c.hold and not (n2 > 0.0 and n2 * (n1 - n2) > n3 * n3):   # config.planar_inertia_positive
                n1, n2, n3 = th1, th2, th3
                held = True

        # -- the output, as DualSpaceController.step builds it: one array, views in the order of the fields
        flat = _fromiter((tu0, tu1, tr0, tr1, rx, ry, xd0, xd1, vd0, vd1, xa0, xa1, h0, h1, l0, l1, e0, e1, fh,
                          s0, s1, qr0, qr1, qa0, qa1, td1, td2, td3, n1, n2, n3, y0, y1, y2, y3, y4, y5),
                         _FLOAT, 37)   # (np.fromiter: the same float64 array, a quarter cheaper than np.array)
        o0, o1, o2, o3, o4, o5, o6, o7, o8, o9, o10, o11, o12, o13, o14 = self._fs
        tau_arr = flat[o0]
        clock, t_v = state.clock, state.t_v
        if running:     # TrajectoryClock.advance
            clock = TrajectoryClock(clock.tau + dt, clock.t_r if clock.t_r is not None else t)
        new_state = ControllerState(flat[o14], clock, t_v if t_v is not None or not in_image else t,
                                    state.steps + 1, history)
        phase = (_TRACKING if in_cartesian else _TRANSITION) if in_image else _REACHING
        out = StepOutput(
            tau_arr, tau_arr if c.tau_max is None else flat[o1], phase, visible, in_image, running, flat[o2],
            flat[o3], flat[o4], flat[o5], flat[o6], flat[o7], flat[o8], flat[o9], flat[o10], flat[o11], flat[o12],
            flat[31:37].reshape(2, 3), flat[o13], P_c, P_r, T_hat + P_c + P_r, image_error, lam, held, x_used)
        return tau_arr, new_state, out
