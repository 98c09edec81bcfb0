"""The ARC laws in plain Python: the readable reference the compiled kernels are held to.

:class:`ReferenceArc` is the paper's law (eqs. 24-45, ARCBF/ARCF/ARCB), :class:`ReferenceValveAwareArc`
the valve-aware law ([arc.valve]) and :class:`ReferenceChamberModel` eq. (O1) of the predictor (and of
:class:`ReferencePressureObserver`, the estimators' pressure observer),
as they were written before the arithmetic moved to :mod:`controller.kernels` (issue 22). The
production classes (:class:`controller.arc.AdaptiveRobustController`,
:class:`controller.valve_aware.ValveAwareArc`, :class:`controller.pressure_observer.ChamberModel`)
must give the same numbers, bit for bit (tests/controller/test_kernels.py); this module is the
specification of the operations and their order, not a second implementation to maintain:
change the law here and in the kernels together.

:class:`ReferencePaperTrajectory`, :func:`reference_smoothstep7`, :class:`ReferenceBlendedStart` and
:class:`ReferencePid` is :mod:`controller.pid`'s baseline;
:func:`reference_start_from` are :mod:`controller.trajectory`'s (the paper's sine and the bumpless
start), :class:`ReferenceSpoolObserver`, :class:`ReferenceCommandFilter` and
:func:`reference_spool_command` are :mod:`controller.valve`'s spool model and command filter as
they were written in plain Python. The model functions are :mod:`controller.model`'s (one
implementation, plain Python).
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

from controller.arc import ArcSignals
from controller.pid import PidSignals
from controller.errors import MeasurementError
from controller.model import (
    FlowTerms,
    arm_geometry,
    dxp_dq_m_per_rad,
    flow_terms,
    flow_terms_from_roots,
    friction_n,
    friction_n_and_derivative,
    orifice_roots,
)
from controller.params import (
    ArcParams,
    ArmParams,
    PidParams,
    CylinderParams,
    FrictionShape,
    Scenario,
    SupplyParams,
    TrajectoryParams,
    ValveModelParams,
    ValveParams,
)
from controller.trajectory import Reference, ReferenceSample
from controller.types import Measurement, ValveCommand
from controller.valve import discrete_second_order


# ---------------------------------------------------------------- the references (controller/trajectory.py)


class ReferencePaperTrajectory:
    """q_d(t) = A (1 - cos(omega t)) (1 - exp(-lambda t)), zero for t < 0."""

    def __init__(self, params: TrajectoryParams):
        self.params = params
        self._a = params.amplitude_rad
        self._w = params.omega_rad_s
        self._lam = params.ramp_rate_per_s

    def __call__(self, t: float) -> ReferenceSample:
        """The reference and its derivatives at time ``t`` (s)."""
        if t <= 0.0:
            return ReferenceSample(0.0, 0.0, 0.0, 0.0)
        amp, w, lam = self._a, self._w, self._lam
        c, s = math.cos(w * t), math.sin(w * t)
        ex = math.exp(-lam * t)
        # q_d = a(t) b(t) with a = A (1 - cos wt), b = 1 - exp(-lam t); Leibniz's rule.
        a0, a1, a2, a3 = amp * (1.0 - c), amp * w * s, amp * w * w * c, -amp * w ** 3 * s
        b0, b1, b2, b3 = 1.0 - ex, lam * ex, -lam * lam * ex, lam ** 3 * ex
        return ReferenceSample(
            q=a0 * b0,
            dq=a1 * b0 + a0 * b1,
            ddq=a2 * b0 + 2.0 * a1 * b1 + a0 * b2,
            dddq=a3 * b0 + 3.0 * a2 * b1 + 3.0 * a1 * b2 + a0 * b3,
        )


def reference_smoothstep7(tau: float) -> tuple[float, float, float, float]:
    """s(tau) = 1 - (35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7) on [0, 1] and its first three
    derivatives in tau: s(0) = 1, s(1) = 0, and the three derivatives are zero at both ends."""
    if tau >= 1.0:
        return 0.0, 0.0, 0.0, 0.0
    t2 = tau * tau
    t3 = t2 * tau
    t4 = t3 * tau
    return (1.0 - (35.0 * t4 - 84.0 * t4 * tau + 70.0 * t4 * t2 - 20.0 * t4 * t3),
            -(140.0 * t3 - 420.0 * t4 + 420.0 * t4 * tau - 140.0 * t4 * t2),
            -(420.0 * t2 - 1680.0 * t3 + 2100.0 * t4 - 840.0 * t4 * tau),
            -(840.0 * tau - 5040.0 * t2 + 8400.0 * t3 - 4200.0 * t4))


class ReferenceBlendedStart:
    """``reference`` shifted by ``offset_rad`` at ``t0_s``, the shift blended to zero over
    ``blend_s``: x_r(t) = x_d(t) + offset s((t - t0) / blend_s), s of :func:`smoothstep7`.

    The shift and its derivatives (offset s^(k) / blend_s^k) vanish with s, so x_r is C^3
    and equals x_d from t0 + blend_s on; it lies between x_d(t) and x_d(t) + offset.
    """

    def __init__(self, reference: Reference, offset_rad: float, t0_s: float, blend_s: float):
        if not blend_s > 0.0:
            raise ValueError("blend_s must be > 0")
        self.reference, self.offset_rad = reference, offset_rad
        self.t0_s, self.blend_s = t0_s, blend_s

    def __call__(self, t: float) -> ReferenceSample:
        ref = self.reference(t)
        tau = (t - self.t0_s) / self.blend_s
        if tau >= 1.0:
            return ref
        s0, s1, s2, s3 = reference_smoothstep7(max(0.0, tau))
        d, T = self.offset_rad, self.blend_s
        return ReferenceSample(q=ref.q + d * s0, dq=ref.dq + d * s1 / T,
                               ddq=ref.ddq + d * s2 / (T * T), dddq=ref.dddq + d * s3 / (T * T * T))


def reference_start_from(reference: Reference, t0_s: float, q_rad: float, blend_s: float) -> Reference:
    """The reference a controller activated at ``t0_s`` with the arm at ``q_rad`` tracks.

    A reference that starts wherever the arm is (it has ``anchored(t0_s, q_rad)``: hold,
    move-to, a motion sequence, :mod:`controller.motion`) is anchored there. Otherwise:
    ``reference`` itself when the arm is on it (or ``blend_s`` is 0), else a
    :class:`BlendedStart` from the measured angle (bumpless start)."""
    anchored = getattr(reference, "anchored", None)
    if anchored is not None:
        return anchored(t0_s, q_rad)
    offset = q_rad - reference(t0_s).q
    if blend_s <= 0.0 or offset == 0.0 or not math.isfinite(offset):
        return reference
    return ReferenceBlendedStart(reference, offset, t0_s, blend_s)


# ---------------------------------------------------------------- the laws


#: Spool region of the flow model: -1 (x_v < -eps), 0 (within the band), +1 (x_v > eps).
REGION_NEG, REGION_BAND, REGION_POS = -1, 0, 1


def project_rate(value: float, rate: float, lo: float, hi: float) -> float:
    """Discontinuous projection of eqs. (24) and (28): no rate pushing out of [lo, hi]."""
    if value >= hi and rate > 0.0:
        return 0.0
    if value <= lo and rate < 0.0:
        return 0.0
    return rate


class _RegionModel(NamedTuple):
    """The law's pieces that depend on the spool region: f6, f7 and the affine map u -> rate."""

    region: int
    f6: float
    f7: float
    f8: float
    slope: float       # theta4_hat f6: d(load-pressure rate)/du within the region
    offset: float      # theta5_hat f7
    target: float      # alpha2_dot + theta6_hat f8 + theta4_hat / theta4min (u_s1 + u_s2)
    f6_ua: float       # f6 u_a = (alpha2_dot - theta5_hat f7 + theta6_hat f8) / theta4_hat
    us_total: float    # u_s1 + u_s2 (Pa/s)

    def residual(self, u: float) -> float:
        return self.slope * u + self.offset - self.target


class ReferenceArc:
    """Adaptive robust backstepping controller, eqs. (24)-(45), with the errata of the notes.

    Args:
        arm, cylinder, supply, friction: the design model (known to the controller).
        valve: the valve as the controller believes it (k_i, range); ``controller_eps_m`` and
            ``controller_valve_mode`` override its eps (ARCF uses 0).
        gains: gains, bounds and adaptation rates.
        trajectory: the reference x_1d(t).
        friction_compensation: False gives ARCB (z_hat = 0, gamma = 0).
        name: label for telemetry ("ARCBF", "ARCF", "ARCB").
        start_blend_s: bumpless start: activated away from x_1d, the controller tracks a
            reference from the measured angle blended into x_1d over this long
            (:func:`controller.trajectory.start_from`; 0: x_1d from the first step).
    """

    def __init__(self, *, arm: ArmParams, cylinder: CylinderParams, supply: SupplyParams,
                 friction: FrictionShape, valve: ValveParams, gains: ArcParams,
                 trajectory: Reference, controller_eps_m: float, controller_valve_mode: str,
                 friction_compensation: bool = True, name: str = "ARC", start_blend_s: float = 0.0):
        self.name = name
        self.arm, self.cylinder, self.supply, self.friction = arm, cylinder, supply, friction
        self.valve, self.gains, self.trajectory = valve, gains, trajectory
        self.start_blend_s = start_blend_s
        self.friction_compensation = friction_compensation
        self.eps_m = controller_eps_m
        self.valve_mode = controller_valve_mode
        self._signed_eps = controller_eps_m if controller_valve_mode == "backlash" else -controller_eps_m
        self._kq = gains.nominal_flow_gain_m2_per_s_sqrt_pa
        self._ki = valve.spool_gain_m_per_v
        self._u_band = controller_eps_m / valve.spool_gain_m_per_v   # eps in volts (note 5)
        self._u_max = valve.u_max_v
        self._ac = cylinder.area2_m2 / cylinder.area1_m2
        self._mgl = arm.mass_kg * arm.gravity_m_s2 * arm.l4_m
        self._gamma1 = gains.gamma1 if friction_compensation else 0.0
        self._gamma2 = gains.gamma2 if friction_compensation else 0.0
        theta_m = [hi - lo for lo, hi in zip(gains.theta_min, gains.theta_max)]
        self._theta_m_norm = math.sqrt(sum(d * d for d in theta_m))
        self._theta1_m, self._theta2_m = theta_m[0], theta_m[1]
        self._z_m = gains.z_max_rad - gains.z_min_rad
        p_margin = 0.5 * supply.supply_pressure_pa
        self._p_lo = supply.return_pressure_pa - p_margin
        self._p_hi = supply.supply_pressure_pa + p_margin
        dist = gains.disturbance
        self._d1n_on = dist.gamma_d1n_pa_per_rad > 0.0
        self._d2n_on = dist.gamma_d2n_per_s2 > 0.0
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Back to the initial estimates theta_hat(0), z_hat(0)."""
        g = self.gains
        self.theta_hat = list(g.theta_hat0)
        z0 = g.z_hat0_rad if self.friction_compensation else 0.0
        self.z_hat = [z0, z0]
        self._rates_theta = [0.0] * 6
        self._rates_z = [0.0, 0.0]
        #: Beyond the paper: the adapted lumped disturbances (D1n_hat Pa, D2n_hat Pa/s).
        self.d_hat = [0.0, 0.0]
        self._rates_d = [0.0, 0.0]
        self._d_started = False
        #: Compensating signals of the valve-aware law's command filter (0 in the paper's law):
        #: the adaptation runs on the compensated errors e2 - xi2, e3 - xi3.
        self._xi2 = 0.0
        self._xi3 = 0.0
        self._t_prev: float | None = None
        self._reference: Reference | None = None     # set at the first step (bumpless start)
        self._signals: ArcSignals | None = None
        self._side_model: _RegionModel | None = None
        self._last_model: _RegionModel | None = None   # the region model of the last input
        self._lever = math.nan                          # dx_p/dq where the law last was

    @property
    def signals(self) -> ArcSignals | None:
        """The terms of the law at the last step (None before the first step)."""
        return self._signals

    @property
    def reference(self) -> Reference | None:
        """The reference tracked since the first step (anchored there; None before it)."""
        return self._reference

    # ------------------------------------------------------------------ law

    def _advance_estimates(self, t: float) -> None:
        if self._t_prev is None:
            self._t_prev = t
            return
        dt = t - self._t_prev
        if dt < 0.0:
            raise MeasurementError(f"{self.name}: time went backwards ({self._t_prev} -> {t})")
        self._t_prev = t
        if dt == 0.0:
            return
        g = self.gains
        th = self.theta_hat
        for i in range(6):
            v = th[i] + dt * self._rates_theta[i]
            lo, hi = g.theta_min[i], g.theta_max[i]
            th[i] = lo if v < lo else hi if v > hi else v
        if self.friction_compensation:
            lo, hi = g.z_min_rad, g.z_max_rad
            for i in range(2):
                v = self.z_hat[i] + dt * self._rates_z[i]
                self.z_hat[i] = lo if v < lo else hi if v > hi else v
        if self._d1n_on or self._d2n_on:
            dist = g.disturbance
            for i, bound in enumerate((dist.d1n_max_pa, dist.d2n_max_pa_per_s)):
                v = self.d_hat[i] + dt * self._rates_d[i]
                self.d_hat[i] = -bound if v < -bound else bound if v > bound else v

    def _check(self, m: Measurement) -> None:
        # the sum is finite only if every value is (and none is absurdly large)
        if not math.isfinite(m.q_rad + m.dq_rad_s + m.ddq_rad_s2 + m.p1_pa + m.p2_pa):
            raise MeasurementError(f"{self.name}: measurement is not finite: {m}")
        if not self.arm.q_min_rad <= m.q_rad <= self.arm.q_max_rad:
            raise MeasurementError(
                f"{self.name}: arm angle {math.degrees(m.q_rad):.3f} deg is outside the workspace "
                f"{math.degrees(self.arm.q_min_rad):.1f} .. {math.degrees(self.arm.q_max_rad):.1f} deg")
        for label, p in (("P1", m.p1_pa), ("P2", m.p2_pa)):
            if not self._p_lo <= p <= self._p_hi:
                raise MeasurementError(f"{self.name}: {label} = {p:.0f} Pa is outside the physical "
                                       f"range {self._p_lo:.0f} .. {self._p_hi:.0f} Pa")

    def _alpha2_robust(self, x1: float, x2: float, z1: float, z2: float, e2: float) -> float:
        """alpha_2s2 of eq. (36) (0 when the nonlinear robust terms are off)."""
        rb = self.gains.robust
        inv = 1.0 / (self.cylinder.area1_m2 * dxp_dq_m_per_rad(x1, self.arm))
        f3, f4, f5 = inv, friction_n(x2, self.friction) * inv, x2 * inv
        phi2_norm = math.sqrt((z1 * f3) ** 2 + (z2 * f4) ** 2 + f5 * f5)
        h = (self._theta_m_norm * phi2_norm + self._theta1_m * self._z_m * abs(f3)
             + self._theta2_m * self._z_m * abs(f4) + rb.delta1)
        return -h * h / (4.0 * rb.eps2) * e2

    def _region_model(self, region: int, roots: tuple[float, float, float, float], v1: float,
                      v2: float, motion: float, f8: float, alpha2_dot: float, e3: float) -> _RegionModel:
        if region == REGION_POS:
            s_pos, s_neg = 1.0, 0.0
        elif region == REGION_NEG:
            s_pos, s_neg = 0.0, 1.0
        else:                        # x_v = 0: s(eps) for both (0 for a deadzone's -eps)
            s_pos = s_neg = 1.0 if self._signed_eps >= 0.0 else 0.0
        w: FlowTerms = flow_terms_from_roots(roots, s_pos, s_neg, self._signed_eps, self._kq)
        ac = self._ac
        f6 = w.w1 / v1 + ac * w.w3 / v2
        f7 = (w.w2 / v1 + ac * w.w4 / v2) - motion
        th = self.theta_hat
        th4min = self.gains.theta_min[3]
        f6_ua = (alpha2_dot - th[4] * f7 + th[5] * f8) / th[3]
        us = -self.gains.k3_per_s * e3                                  # u_s1, eq. (39)
        rb = self.gains.robust
        if rb.enabled:                                                  # u_s2, eq. (42)
            phi3_norm = math.sqrt(f6_ua * f6_ua + f7 * f7 + f8 * f8)
            h = self._theta_m_norm * phi3_norm + rb.delta2
            us += -h * h / (4.0 * rb.eps3) * e3
        return _RegionModel(region=region, f6=f6, f7=f7, f8=f8, slope=th[3] * f6, offset=th[4] * f7,
                            target=alpha2_dot + th[5] * f8 + th[3] / th4min * us,
                            f6_ua=f6_ua, us_total=us)

    def solve_input(self, x1: float, x2: float, p1: float, p2: float, alpha2_dot: float,
                    e3: float, geometry: tuple[float, float, float, float] | None = None,
                    ) -> tuple[float, _RegionModel]:
        """The unsaturated input of the law (39) and the model of the region it lies in.

        The flow terms W1..W4 (so f6, f7) depend on the sign region of x_v +- eps, i.e.
        on u itself (reading note 6). Within each region the modelled load-pressure rate
        theta4_hat f6 u + theta5_hat f7 is affine in u. Starting from u = 0 towards the side
        where the law's target lies, the first u that reaches the target is taken: inside a
        region by division by its (positive) slope, at a region's edge when the target
        falls in a jump between regions (the estimates make the pieces meet imperfectly),
        and never dividing by a zero slope (the deadzone band, where f6 = 0). The result
        is monotone in the target. u is +-inf when no region reaches the target.
        ``geometry`` is :func:`controller.model.arm_geometry` at ``x1`` if the caller has it.
        """
        cyl = self.cylinder
        lever, _slope, v1, v2 = geometry or arm_geometry(x1, self.arm, cyl)
        motion = (cyl.area1_m2 / v1 + self._ac * cyl.area2_m2 / v2) * lever * x2
        f8 = (1.0 / v1 + self._ac / v2) * (p1 - p2)
        roots = orifice_roots(p1, p2, self.supply)
        band = self._region_model(REGION_BAND, roots, v1, v2, motion, f8, alpha2_dot, e3)
        ub = self._u_band
        if band.residual(0.0) <= 0.0:        # target at or above the rate at u = 0: u >= 0
            side = self._region_model(REGION_POS, roots, v1, v2, motion, f8, alpha2_dot, e3)
            pieces = ((0.0, ub, band), (ub, math.inf, side))
            sign = 1.0
        else:
            side = self._region_model(REGION_NEG, roots, v1, v2, motion, f8, alpha2_dot, e3)
            pieces = ((0.0, -ub, band), (-ub, -math.inf, side))
            sign = -1.0
        self._side_model = side
        for start, end, model in pieces:
            if start == end:
                continue
            if sign * model.residual(start) >= 0.0:
                return start, model
            if model.slope > 0.0:
                u = (model.target - model.offset) / model.slope
                if sign * u <= sign * end:
                    return u, model
        return sign * math.inf, side

    def step(self, t: float, measurement: Measurement) -> ValveCommand:
        """One control period: the law (39) at time ``t`` (s) for ``measurement``.

        Raises:
            MeasurementError: the measurement is not finite, the arm is outside its
                workspace, a pressure is far outside [Pr, Ps], or time went backwards.
        """
        self._check(measurement)
        return self._law(t, measurement)

    def _law(self, t: float, measurement: Measurement) -> ValveCommand:
        """The law of :meth:`step` on a measurement already checked."""
        if self._reference is None:
            self._reference = reference_start_from(self.trajectory, t, measurement.q_rad, self.start_blend_s)
        self._advance_estimates(t)
        g, arm, cyl = self.gains, self.arm, self.cylinder
        x1, x2, acc = measurement.q_rad, measurement.dq_rad_s, measurement.ddq_rad_s2
        p1, p2 = measurement.p1_pa, measurement.p2_pa
        th = self.theta_hat
        z1, z2 = self.z_hat
        k1, k2 = g.k1_per_s, g.k2_pa_s_per_rad
        ref = self._reference(t)

        # Step 1, eq. (31): e1, alpha1, e2 and the known rates of alpha1.
        e1 = x1 - ref.q
        alpha1 = ref.dq - k1 * e1
        e2 = x2 - alpha1
        alpha1_dot = ref.ddq - k1 * (x2 - ref.dq)
        alpha1_ddot = ref.dddq - k1 * (acc - ref.ddq)

        # f1..f5 of eq. (20) through D = A1 dx_p/dq; N(x2) of eq. (8) and its slope.
        geometry = arm_geometry(x1, arm, cyl)
        lever, lever_slope = geometry[0], geometry[1]
        self._lever = lever
        a1 = cyl.area1_m2
        inv = 1.0 / (a1 * lever)
        n, n_slope = friction_n_and_derivative(x2, self.friction)
        f3, f4, f5 = inv, n * inv, x2 * inv

        # The adaptation's error: e2 (the paper), less the command filter's share (xi2) in the
        # valve-aware law (Farrell et al. 2009: compensated tracking errors).
        e2a = e2 - self._xi2

        # Dual observer (27) with learning functions (45), plus sign on eta_2 (erratum 1).
        if self.friction_compensation:
            eta1 = x2 - n * z1 - self._gamma1 * f3 * e2a
            eta2 = x2 - n * z2 + self._gamma2 * f4 * e2a
            z1_dot = project_rate(z1, eta1, g.z_min_rad, g.z_max_rad)
            z2_dot = project_rate(z2, eta2, g.z_min_rad, g.z_max_rad)
        else:
            z1_dot = z2_dot = 0.0

        # theta_1..3 adapt on tau = phi2 e2 (phi3 is 0 there), phi2 of eq. (35); eq. (25).
        gam = g.gamma_rates
        th1_dot = project_rate(th[0], gam[0] * (-z1 * f3) * e2a, g.theta_min[0], g.theta_max[0])
        th2_dot = project_rate(th[1], gam[1] * (z2 * f4) * e2a, g.theta_min[1], g.theta_max[1])
        th3_dot = project_rate(th[2], gam[2] * (-f5) * e2a, g.theta_min[2], g.theta_max[2])

        # alpha_2 of eq. (33) as G / D - k2 e2 with G = J alpha1_dot + m g L4 cos + friction model.
        phi = x1 + arm.beta0_rad
        big_g = (arm.inertia_kg_m2 * alpha1_dot + self._mgl * math.cos(phi)
                 + th[0] * z1 - th[1] * n * z2 + th[2] * x2)
        alpha2 = big_g * inv - k2 * e2
        # alpha_2_dot exactly along the known flow (reading note 7): chain rule.
        big_g_dot = (arm.inertia_kg_m2 * alpha1_ddot - self._mgl * math.sin(phi) * x2
                     + th1_dot * z1 + th[0] * z1_dot
                     - th2_dot * n * z2 - th[1] * n_slope * acc * z2
                     - th[1] * n * z2_dot
                     + th3_dot * x2 + th[2] * acc)
        d_dot = a1 * lever_slope * x2
        alpha2_dot = (big_g_dot - big_g * d_dot * inv) * inv - k2 * (acc - alpha1_dot)
        if g.robust.enabled:
            # alpha_2s2 of eq. (36); its rate by a central difference along the same flow.
            alpha2 += self._alpha2_robust(x1, x2, z1, z2, e2)
            h = 1e-6
            e2_dot = acc - alpha1_dot
            fwd = self._alpha2_robust(x1 + h * x2, x2 + h * acc, z1 + h * z1_dot, z2 + h * z2_dot,
                                      e2 + h * e2_dot)
            bwd = self._alpha2_robust(x1 - h * x2, x2 - h * acc, z1 - h * z1_dot, z2 - h * z2_dot,
                                      e2 - h * e2_dot)
            alpha2_dot += (fwd - bwd) / (2.0 * h)
        dist = g.disturbance
        if self._d1n_on and self._d_started is False:
            # A bumpless start: the arm is held by the load pressure in force, so D1n_hat(0)
            # is what makes e3(0) = 0 (within its box); the paper's theta_hat(0) is a guess
            # too. On an arm heavier or lighter than the design's the first command then does
            # not kick (measured: 4.8 V at t = 0 on identify-bench's draw 5 without it).
            bound = dist.d1n_max_pa
            self.d_hat[0] = max(-bound, min(bound, alpha2 - (p1 - self._ac * p2)))
        self._d_started = True
        d1n, d2n = self.d_hat
        if self._d1n_on:
            # Beyond the paper: alpha_2 less the adapted lumped disturbance of eq. (34), its rate
            # the adaptation's own (theta7_hat' = gamma_d1n e2, projected).
            d1n_dot = project_rate(d1n, dist.gamma_d1n_pa_per_rad * e2, -dist.d1n_max_pa, dist.d1n_max_pa)
            alpha2 -= d1n
            alpha2_dot -= d1n_dot
        else:
            d1n_dot = 0.0

        # Step 2: e3 = P_L - alpha_2 and the law (39), solved in its own spool region.
        e3 = (p1 - self._ac * p2) - alpha2
        e3a = e3 - self._xi3
        if self._d2n_on:
            # Beyond the paper: the pressure rate the law asks for, less the adapted lumped
            # disturbance of eq. (40) (theta8_hat' = gamma_d2n e3, projected).
            d2n_dot = project_rate(d2n, dist.gamma_d2n_per_s2 * e3, -dist.d2n_max_pa_per_s,
                                   dist.d2n_max_pa_per_s)
            u_unsat, model = self.solve_input(x1, x2, p1, p2, alpha2_dot - d2n, e3, geometry)
        else:
            d2n_dot = 0.0
            u_unsat, model = self.solve_input(x1, x2, p1, p2, alpha2_dot, e3, geometry)
        u = max(-self._u_max, min(self._u_max, u_unsat))
        saturated = u != u_unsat
        if saturated:                        # clipped on the side the target lies on
            model = self._side_model
        self._last_model = model
        if model.f6 > 0.0:
            u_a = model.f6_ua / model.f6
            u_s = model.us_total / (g.theta_min[3] * model.f6)
        else:
            u_a, u_s = 0.0, 0.0

        # theta_4..6 adapt on tau = phi3 e3, phi3 of eq. (41).
        th4_dot = project_rate(th[3], gam[3] * model.f6_ua * e3a, g.theta_min[3], g.theta_max[3])
        th5_dot = project_rate(th[4], gam[4] * model.f7 * e3a, g.theta_min[4], g.theta_max[4])
        th6_dot = project_rate(th[5], gam[5] * (-model.f8) * e3a, g.theta_min[5], g.theta_max[5])
        self._rates_theta = [th1_dot, th2_dot, th3_dot, th4_dot, th5_dot, th6_dot]
        self._rates_z = [z1_dot, z2_dot]
        self._rates_d = [d1n_dot, d2n_dot]

        self._signals = ArcSignals(
            t=t, q_d=ref.q, e1=e1, e2=e2, e3=e3, alpha2=alpha2, alpha2_dot=alpha2_dot,
            theta_hat=tuple(th), z_hat1=z1, z_hat2=z2, u_a=u_a, u_s=u_s,
            u_unsat=u_unsat, u=u, saturated=saturated, region=model.region,
            d1n_hat=d1n, d2n_hat=d2n)
        return ValveCommand(u_v=u, saturated=saturated)


class ReferenceSpoolObserver:
    """The spool (S1) run on the commands sent, corrected by a measured spool position.

    Args:
        spool_gain_m_per_v: k_i.
        natural_frequency_hz, damping_ratio: the law's spool model.
        delay_periods: whole control periods between a command and the valve acting on it.
        period_s: the control period T.
        correction_hz: bandwidth of the offset's correction by a measured x_v (0: the model alone).

    The command u(k) given at step k acts over [t(k + d), t(k + d + 1)). At each step the
    observer first advances over the period that ended (:meth:`advance`), then takes the
    measurement (:meth:`correct`); :meth:`predicted` gives the spool at t(k), ..., t(k + d)
    from the commands already sent, and :meth:`push` queues the new command.
    """

    def __init__(self, spool_gain_m_per_v: float, natural_frequency_hz: float, damping_ratio: float,
                 delay_periods: int, period_s: float, correction_hz: float = 0.0):
        self.k_i = spool_gain_m_per_v
        self.omega_rad_s = 2.0 * math.pi * natural_frequency_hz
        self.zeta = damping_ratio
        self.delay_periods = int(delay_periods)
        self.period_s = period_s
        self.phi, self.gamma = discrete_second_order(self.omega_rad_s, damping_ratio, period_s)
        self.correction_hz = correction_hz
        self._l_bias = 1.0 - math.exp(-2.0 * math.pi * correction_hz * period_s) if correction_hz > 0.0 else 0.0
        self.reset()

    def reset(self) -> None:
        """The spool at rest in neutral, no command in flight (the valve holds 0 V)."""
        self.x_model_m = 0.0
        self.v_m_s = 0.0
        self.bias_m = 0.0
        #: commands in flight, oldest first: the next period's command is the oldest
        self._queue: deque[float] = deque([0.0] * self.delay_periods)
        self._acting = 0.0
        self.measured = False

    @property
    def x_m(self) -> float:
        """The spool's estimated position now (m): the model's plus the measured offset."""
        return self.x_model_m + self.bias_m

    def _step(self, x: float, v: float, u: float) -> tuple[float, float]:
        p11, p12, p21, p22 = self.phi
        g1, g2 = self.gamma
        c = self.k_i * u
        return p11 * x + p12 * v + g1 * c, p21 * x + p22 * v + g2 * c

    def advance(self, periods: int = 1) -> None:
        """Over the ``periods`` that ended, each under the command that acted over it (out of
        the queue; a period without a new command in flight holds the last one, as a valve does)."""
        for _ in range(periods):
            if len(self._queue) > self.delay_periods:       # the oldest command came due
                self._acting = self._queue.popleft()
            self.x_model_m, self.v_m_s = self._step(self.x_model_m, self.v_m_s, self._acting)

    def correct(self, x_v_m: float) -> None:
        """Take a measured spool position (NaN: none; the model goes on alone)."""
        if not math.isfinite(x_v_m) or self._l_bias <= 0.0:
            self.measured = False
            return
        self.bias_m += self._l_bias * (x_v_m - self.x_model_m - self.bias_m)
        self.measured = True

    def predicted(self) -> list[tuple[float, float]]:
        """(x_v, x_v') at t(k), t(k + 1), ..., t(k + d): the commands in flight played out
        (the last one held where fewer than d are in flight, after a skipped period)."""
        x, v = self.x_model_m, self.v_m_s
        bias = self.bias_m
        out = [(x + bias, v)]
        u = self._acting
        queue = self._queue
        for i in range(self.delay_periods):
            if i < len(queue):
                u = queue[i]
            x, v = self._step(x, v, u)
            out.append((x + bias, v))
        return out

    def push(self, u_v: float) -> None:
        """Queue the command just sent (it acts d periods from now)."""
        self._queue.append(u_v)


class _ReferenceFilteredCommand(NamedTuple):
    """The command filter's output: x_c and its first two derivatives (m, m/s, m/s^2)."""

    x: float
    v: float
    a: float


class ReferenceCommandFilter:
    """x_c'' = omega_f^2 (sat(x_vd) - x_c) - 2 zeta_f omega_f x_c', |x_c'| <= rate (Farrell 2009).

    Exact over a period for the held input (:func:`discrete_second_order`); the magnitude limit
    clips the input to the stroke, the rate limit the filter's velocity. The first call starts
    the filter at rest on its input.
    """

    def __init__(self, natural_frequency_hz: float, damping: float, period_s: float,
                 stroke_m: float, rate_m_s: float = 0.0):
        self.omega_rad_s = 2.0 * math.pi * natural_frequency_hz
        self.zeta = damping
        self.phi, self.gamma = discrete_second_order(self.omega_rad_s, damping, period_s)
        self.period_s = period_s
        self.stroke_m = stroke_m
        self.rate_m_s = rate_m_s if rate_m_s > 0.0 else math.inf
        self.reset()

    def reset(self) -> None:
        self._state: tuple[float, float] | None = None

    def update(self, x_vd_m: float) -> _ReferenceFilteredCommand:
        """Advance one period toward ``x_vd_m``; returns (x_c, x_c', x_c'').

        x_c'' is the filter's mean acceleration over the period, (x_c'(k) - x_c'(k-1)) / T: the
        instantaneous one of the held input, omega_f^2 (x_vd - x_c) - 2 zeta_f omega_f x_c', is
        the difference of two terms ten times larger than it, each off by the hold.
        """
        lim = self.stroke_m
        r = lim if x_vd_m > lim else -lim if x_vd_m < -lim else x_vd_m
        if self._state is None:
            self._state = (r, 0.0)
            return _ReferenceFilteredCommand(r, 0.0, 0.0)
        x, v0 = self._state
        p11, p12, p21, p22 = self.phi
        g1, g2 = self.gamma
        x, v = p11 * x + p12 * v0 + g1 * r, p21 * x + p22 * v0 + g2 * r
        rate = self.rate_m_s
        v = rate if v > rate else -rate if v < -rate else v
        self._state = (x, v)
        return _ReferenceFilteredCommand(x, v, (v - v0) / self.period_s)


def reference_spool_command(cmd, observer, x_pred_m: float, v_pred_m_s: float,
                  feedback: float = 0.0, lead_s: float = 0.0) -> float:
    """The command u (V) that makes the spool of (S1) follow x_c: its inverse,

    k_i u = x_c + 2 zeta / omega_n x_c' + x_c'' / omega_n^2 + kappa ((x_c - x_v) + 2 zeta / omega_n (x_c' - x_v'))

    with (x_v, x_v') the spool predicted where the command will act, kappa = ``feedback``
    (0: the inverse alone), and x_c taken ``lead_s`` ahead (half a period: the command is held
    over the period it acts in). With the model exact, the spool then follows x_c.
    """
    w, z = observer.omega_rad_s, observer.zeta
    x, v, a = cmd.x, cmd.v, cmd.a
    if lead_s:
        x, v = x + lead_s * (v + 0.5 * lead_s * a), v + lead_s * a
    c = x + 2.0 * z / w * v + a / (w * w)
    if feedback:
        c += feedback * ((x - x_pred_m) + 2.0 * z / w * (v - v_pred_m_s))
    return c / observer.k_i


class ReferenceChamberModel:
    """The chambers' pressure rates of (O1) at one state, with a given theta: eq. (9) with the
    flows of eqs. (14)-(19) at the spool position, as eq. (20) writes them.

    Args:
        scenario: the design model (geometry, supply, k_i).
        kq: the flow gain k_q of W2, W4 (the law's nominal one).
        signed_eps: the valve's +eps (backlash) or -eps (deadzone) as the model takes it.
    """

    def __init__(self, scenario: Scenario, kq: float, signed_eps: float):
        self.arm, self.cyl, self.supply = scenario.arm, scenario.cylinder, scenario.supply
        self.k_i = scenario.valve.spool_gain_m_per_v
        self.kq, self.signed_eps = kq, signed_eps

    def geometry(self, q: float) -> tuple[float, float, float, float]:
        """:func:`controller.model.arm_geometry` at ``q``: what :meth:`rates` takes."""
        return arm_geometry(q, self.arm, self.cyl)

    def rates(self, geometry: tuple[float, float, float, float], dq: float, p1: float, p2: float,
              x_v: float, theta: tuple[float, ...] | list[float]) -> tuple[float, float]:
        """(P1', P2') in Pa/s at the arm's ``geometry`` (:meth:`geometry`, the same over a
        period to 1e-5 of a radian) and rate ``dq``, without the extended states."""
        cyl = self.cyl
        lever, _slope, v1, v2 = geometry
        w = flow_terms(x_v, p1, p2, self.signed_eps, self.kq, self.supply)
        th5 = theta[4]
        spool = theta[3] / self.k_i * x_v
        motion = th5 * lever * dq
        leak = theta[5] * (p1 - p2)
        return ((spool * w.w1 + th5 * w.w2 - motion * cyl.area1_m2 - leak) / v1,
                (-spool * w.w3 - th5 * w.w4 + motion * cyl.area2_m2 + leak) / v2)


class ReferencePressureObserver:
    """(P1_hat, P2_hat) from (O1) and the transducers; see the module docstring.

    Args:
        scenario: the design model (geometry, supply, valve, k_q) and the control period.
        bandwidth_hz: f_o, where both error poles of each chamber sit.
        substeps: Euler sub-steps of (O1) per period; a gap of several periods is sub-stepped
            period by period (at most 1000).
    """

    def __init__(self, scenario: Scenario, bandwidth_hz: float, substeps: int = 1):
        self.period_s = scenario.timing.control_period_s
        self.bandwidth_hz = bandwidth_hz
        pole = math.exp(-2.0 * math.pi * bandwidth_hz * self.period_s)
        self.l1 = 1.0 - pole * pole
        self.l2 = (1.0 - pole) ** 2 / self.period_s
        self.substeps = substeps
        self.model = ReferenceChamberModel(scenario, scenario.arc.nominal_flow_gain_m2_per_s_sqrt_pa,
                                  scenario.valve.signed_eps_m)
        self.reset()

    def reset(self) -> None:
        """The next sample starts the observer on the measured pressures."""
        self.p1 = self.p2 = math.nan
        self.d1 = self.d2 = 0.0
        self.started = False

    def update(self, dt: float, q: float, dq: float, x_v0: float, x_v1: float, p1_meas: float,
               p2_meas: float, theta: tuple[float, ...] | list[float]) -> tuple[float, float]:
        """Advance over ``dt`` (s) with the arm at (q, dq) and the spool from ``x_v0`` to ``x_v1``
        (m), then correct by the measured pressures; returns (P1_hat, P2_hat) in Pa."""
        if not self.started:
            self.p1, self.p2 = p1_meas, p2_meas
            self.started = True
            return self.p1, self.p2
        p1, p2, d1, d2 = self.p1, self.p2, self.d1, self.d2
        if dt > 0.0:
            gap = 1000                                # periods at most (OB_MAX_GAP_PERIODS)
            periods = round(dt / self.period_s) if dt < gap * self.period_s else gap
            n = self.substeps * max(periods, 1)
            h = dt / n
            rates = self.model.rates
            geometry = self.model.geometry(q)
            for j in range(n):
                x_v = x_v0 + (x_v1 - x_v0) * (j + 0.5) / n
                r1, r2 = rates(geometry, dq, p1, p2, x_v, theta)
                p1 += h * (r1 + d1)
                p2 += h * (r2 + d2)
            e1, e2 = p1_meas - p1, p2_meas - p2
            l1, l2 = self.l1, self.l2                 # fixed gains, as the Kalman filter's
            p1 += l1 * e1
            p2 += l1 * e2
            d1 += l2 * e1
            d2 += l2 * e2
        self.p1, self.p2, self.d1, self.d2 = p1, p2, d1, d2
        return p1, p2


class ReferenceValveAwareArc(ReferenceArc):
    """The valve-aware law as it was written in plain Python (controller/valve_aware.py's docstring).

    Args (besides the base class's, all keyword):
        valve_model: the law's valve ([arc.valve]).
        period_s: the control period T (the spool model and the delay are in periods).
        chamber_model: eq. (9) for the predictor (the law's k_q and eps).

    ``step`` keeps the base contract. Its signals are the base's at the predicted state, with
    ``q_d`` the reference at the sample's time (so e = q - q_d is the tracking error now),
    ``u_unsat`` and ``u`` the spool law's command, and ``x_vd``, ``x_c``, ``x_v_hat``.
    """

    def __init__(self, *, valve_model: ValveModelParams, period_s: float,
                 chamber_model: ReferenceChamberModel, **kwargs):
        super().__init__(**kwargs)
        vm = valve_model
        self.valve_model = vm
        self.period_s = period_s
        self.delay_periods = vm.transport_delay_periods
        self.spool = ReferenceSpoolObserver(self._ki, vm.natural_frequency_hz, vm.damping_ratio,
                                   vm.transport_delay_periods, period_s, vm.spool_observer_hz)
        #: The command filter at the spool's own dynamics makes its inverse the identity: the
        #: command is then x_vd / k_i itself (the filter still gives x_c, where the spool will be).
        self._invert = vm.filter_frequency_hz > 0.0
        if self._invert:
            f_hz, zeta = vm.filter_frequency_hz, vm.filter_damping
        else:
            f_hz, zeta = vm.natural_frequency_hz, vm.damping_ratio
        self.command_filter = ReferenceCommandFilter(f_hz, zeta, period_s, self._ki * self._u_max, vm.max_rate_m_s)
        self.chambers = chamber_model
        self._k3_closed = self.gains.k3_per_s / self.gains.theta_min[3]   # times theta4_hat
        self._substeps = vm.prediction_substeps

    def reset(self) -> None:
        super().reset()
        if hasattr(self, "spool"):
            self.spool.reset()
            self.command_filter.reset()
        self.xi = [0.0, 0.0, 0.0]
        self._t_sample: float | None = None
        self._command: ValveCommand | None = None
        self.prediction: tuple[float, Measurement] | None = None

    # ------------------------------------------------------------------ prediction (VA5)

    def _predict(self, t: float, m: Measurement,
                 path: list[tuple[float, float]]) -> tuple[float, Measurement]:
        """The law's input d periods ahead: (t + d T, the predicted Measurement)."""
        q, dq, acc, p1, p2 = m.q_rad, m.dq_rad_s, m.ddq_rad_s2, m.p1_pa, m.p2_pa
        theta = self.theta_hat
        d2n = self.d_hat[1]
        rates = self.chambers.rates
        cyl = self.cylinder
        geometry = self.chambers.geometry(q)           # over d periods q moves 1e-5 rad
        lever = geometry[0]
        jerk_per_pa = lever / self.arm.inertia_kg_m2
        a1, a2 = cyl.area1_m2, cyl.area2_m2
        n = self._substeps
        h = self.period_s / n
        for k in range(self.delay_periods):
            x0, x1 = path[k][0], path[k + 1][0]
            for j in range(n):
                x_v = x0 + (x1 - x0) * (j + 0.5) / n
                r1, r2 = rates(geometry, dq, p1, p2, x_v, theta)
                r1 += d2n                              # the load pressure's share is P1's
                jerk = jerk_per_pa * (a1 * r1 - a2 * r2)
                q += h * dq + 0.5 * h * h * acc
                dq += h * acc
                acc += h * jerk
                p1 += h * r1
                p2 += h * r2
        return (t + self.delay_periods * self.period_s,
                Measurement(q, dq, acc, p1, p2, m.ps_pa, path[-1][0]))

    # ------------------------------------------------------------------ the step

    def step(self, t: float, measurement: Measurement) -> ValveCommand:
        """One control period at time ``t`` (s): observe, predict, the law, the spool loop.

        A repeated instant (the sample the last step had: a real-time loop's period without a
        fresh one) holds the last command and changes nothing: the spool model and the
        compensated errors advance by the sample times, one command per sample (the valve
        holds it until the next).

        Raises:
            MeasurementError: as the base class (the measurement is checked before it is
                predicted), or time went backwards.
        """
        self._check(measurement)
        spool = self.spool
        if self._t_sample is not None:
            dt = t - self._t_sample
            if dt < 0.0:
                raise MeasurementError(f"{self.name}: time went backwards ({self._t_sample} -> {t})")
            if dt == 0.0 and self._command is not None:
                return self._command
            if dt > 0.0:
                spool.advance(max(1, round(dt / self.period_s)))
        self._t_sample = t
        spool.correct(measurement.x_v_m)
        x_v_now = spool.x_m
        path = spool.predicted()
        if self._reference is None:               # anchored at the sample, not the prediction
            self._reference = reference_start_from(self.trajectory, t, measurement.q_rad, self.start_blend_s)
        self._xi2, self._xi3 = self.xi[1], self.xi[2]
        t_law, m_law = self._predict(t, measurement, path) if self.delay_periods else (t, measurement)
        #: What the law stepped with: the time and the state predicted d periods ahead.
        self.prediction = (t_law, m_law)
        self._law(t_law, m_law)
        law = self._signals
        # Step 2' (VA1) and the command filter (VA2).
        u_max = self._u_max
        u39 = law.u_unsat
        x_vd = self._ki * (u_max if u39 > u_max else -u_max if u39 < -u_max else u39)
        cmd = self.command_filter.update(x_vd)
        # Step 3 (VA3): the spool loop, where the command will act.
        x_p, v_p = path[-1]
        if self._invert:
            u_unsat = reference_spool_command(cmd, spool, x_p, v_p, self.valve_model.spool_feedback,
                                    lead_s=0.5 * self.period_s)
        else:
            u_unsat = x_vd / self._ki
        u = u_max if u_unsat > u_max else -u_max if u_unsat < -u_max else u_unsat
        saturated = law.saturated or u != u_unsat
        # Compensated errors (VA4), one period on.
        self._advance_xi(self._lever, self._side_slope(), cmd.x - x_vd)
        spool.push(u)
        self._signals = law._replace(q_d=self._reference(t).q, u_unsat=u_unsat, u=u,
                                     saturated=saturated, x_vd=x_vd, x_c=cmd.x, x_v_hat=x_v_now)
        self._command = ValveCommand(u_v=u, saturated=saturated)
        return self._command

    def _side_slope(self) -> float:
        """theta4_hat f6 of the region the law's input lies in (Pa/s per V)."""
        model = self._last_model
        return model.slope if model is not None else 0.0

    def _advance_xi(self, lever: float, slope_pa_s_per_v: float, filter_error_m: float) -> None:
        """xi of (VA4) over one period (explicit Euler); ``lever`` dx_p/dq where the law was."""
        g = self.gains
        xi1, xi2, xi3 = self.xi
        f1 = self.arm.inertia_kg_m2 / (self.cylinder.area1_m2 * lever)
        h = self.period_s
        dxi1 = -g.k1_per_s * xi1 + xi2
        dxi2 = (-g.k2_pa_s_per_rad * xi2 + xi3) / f1
        dxi3 = (-self._k3_closed * self.theta_hat[3] * xi3
                + slope_pa_s_per_v / self._ki * filter_error_m)
        self.xi = [xi1 + h * dxi1, xi2 + h * dxi2, xi3 + h * dxi3]

    @property
    def spool_estimate_m(self) -> float:
        """The spool observer's x_v at the last sample (m)."""
        return self.spool.x_m


# ---------------------------------------------------------------- the PID baseline


class ReferencePid:
    """The PID baseline as it was written in plain Python (controller/pid.py)."""

    name = "PID"

    def __init__(self, gains: PidParams, valve: ValveParams, trajectory: Reference,
                 start_blend_s: float = 0.0):
        self.gains, self.valve, self.trajectory = gains, valve, trajectory
        #: Bumpless start, as the ARC's (:func:`controller.trajectory.start_from`).
        self.start_blend_s = start_blend_s
        self.reset()

    def reset(self) -> None:
        """Clear the integrator and the time base."""
        self._integral = 0.0
        self._t_prev: float | None = None
        self._reference: Reference | None = None     # set at the first step (bumpless start)
        self._e_prev = 0.0
        self._saturated_sign = 0.0
        self._signals: PidSignals | None = None

    @property
    def reference(self) -> Reference | None:
        """The reference tracked since the first step (anchored there; None before it)."""
        return self._reference

    @property
    def signals(self) -> PidSignals | None:
        """The terms of the law at the last step (None before the first step)."""
        return self._signals

    def initialise_bumpless(self, t: float, measurement: Measurement, u_in_force_v: float) -> None:
        """Take over at ``t`` from another controller whose command in force is ``u_in_force_v``:
        the integrator is set so that the output at ``t`` equals it (Astrom and Hagglund,
        Advanced PID Control, ch. 3: bumpless transfer), within the integrator's clamp; the
        reference is anchored where the arm is unless it is already set.

        Raises:
            MeasurementError: the angle or rate is not finite.
        """
        g = self.gains
        ref, e = self._error(t, measurement)
        others = (g.kp_v_per_rad * e + g.kd_v_s_per_rad * (ref.dq - measurement.dq_rad_s)
                  + g.kff_v_s_per_rad * ref.dq)
        i_term = u_in_force_v - others
        i_term = max(-g.integrator_limit_v, min(g.integrator_limit_v, i_term))
        self._integral = i_term / g.ki_v_per_rad_s if g.ki_v_per_rad_s > 0.0 else 0.0
        self._t_prev, self._e_prev = t, e

    def _error(self, t: float, measurement: Measurement):
        """(the reference at ``t``, q_d - q), the reference anchored where the arm is at the
        first call. Raises MeasurementError on a non-finite angle or rate."""
        if not (math.isfinite(measurement.q_rad) and math.isfinite(measurement.dq_rad_s)):
            raise MeasurementError(f"PID: measurement is not finite: {measurement}")
        if self._reference is None:
            self._reference = reference_start_from(self.trajectory, t, measurement.q_rad, self.start_blend_s)
        ref = self._reference(t)
        return ref, ref.q - measurement.q_rad

    def step(self, t: float, measurement: Measurement) -> ValveCommand:
        """One control period at time ``t`` (s).

        Raises:
            MeasurementError: the angle or rate is not finite, or time went backwards.
        """
        g = self.gains
        ref, e = self._error(t, measurement)
        if self._t_prev is not None:
            dt = t - self._t_prev
            if dt < 0.0:
                raise MeasurementError(f"PID: time went backwards ({self._t_prev} -> {t})")
            # Trapezoidal integration, frozen while saturated in the error's direction.
            increment = 0.5 * (e + self._e_prev) * dt
            if not (self._saturated_sign != 0.0 and increment * self._saturated_sign > 0.0):
                self._integral += increment
        self._t_prev, self._e_prev = t, e
        i_term = g.ki_v_per_rad_s * self._integral
        if abs(i_term) > g.integrator_limit_v and g.ki_v_per_rad_s > 0.0:
            i_term = math.copysign(g.integrator_limit_v, i_term)
            self._integral = i_term / g.ki_v_per_rad_s
        p_term = g.kp_v_per_rad * e
        d_term = g.kd_v_s_per_rad * (ref.dq - measurement.dq_rad_s)
        ff_term = g.kff_v_s_per_rad * ref.dq
        u_unsat = p_term + i_term + d_term + ff_term
        u_max = self.valve.u_max_v
        u = max(-u_max, min(u_max, u_unsat))
        saturated = u != u_unsat
        self._saturated_sign = math.copysign(1.0, u_unsat) if saturated else 0.0
        self._signals = PidSignals(t=t, q_d=ref.q, e=e, p_term=p_term, i_term=i_term,
                                   d_term=d_term, ff_term=ff_term, u_unsat=u_unsat, u=u,
                                   saturated=saturated)
        return ValveCommand(u_v=u, saturated=saturated)
