"""Design model of the lifting hydraulic arm: geometry, valve flow, friction and f1..f8.

Plain scalar functions of floats (this runs in the 1 kHz loop). The truth plant in
``plant_emulator`` uses the same equations with the truth parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from controller.params import ArmParams, CylinderParams, FrictionShape, Scenario, SupplyParams, ValveParams

# --------------------------------------------------------------------------- geometry, eqs. (2)-(3)


def cylinder_length_m(q_rad: float, arm: ArmParams) -> float:
    """L(q), eq. (2): distance between the cylinder ears by the cosine law."""
    return math.sqrt(arm.l1_m ** 2 + arm.l3_m ** 2
                     - 2.0 * arm.l1_m * arm.l3_m * math.cos(q_rad + arm.q0_rad))


def piston_position_m(q_rad: float, arm: ArmParams) -> float:
    """x_p = L(q) - L2, the cylinder displacement (below eq. 2)."""
    return cylinder_length_m(q_rad, arm) - arm.l2_m


def dxp_dq_m_per_rad(q_rad: float, arm: ArmParams) -> float:
    """dx_p/dq, eq. (3): the arm's lever (m of cylinder travel per rad)."""
    phi = q_rad + arm.q0_rad
    return arm.l1_m * arm.l3_m * math.sin(phi) / cylinder_length_m(q_rad, arm)


def d2xp_dq2_m_per_rad2(q_rad: float, arm: ArmParams) -> float:
    """d^2 x_p / dq^2, the derivative of eq. (3), needed by alpha_2_dot."""
    phi = q_rad + arm.q0_rad
    length = cylinder_length_m(q_rad, arm)
    lever = arm.l1_m * arm.l3_m * math.sin(phi) / length
    return (arm.l1_m * arm.l3_m * math.cos(phi) - lever * lever) / length


def arm_geometry(q_rad: float, arm: ArmParams, cyl: CylinderParams) -> tuple[float, float, float, float]:
    """(dx_p/dq, d^2x_p/dq^2, V1, V2) at q from one cosine law: what the law needs of eqs.
    (2)-(3) and (9) each period, the same numbers as :func:`dxp_dq_m_per_rad`,
    :func:`d2xp_dq2_m_per_rad2` and :func:`chamber_volumes_m3`."""
    phi = q_rad + arm.q0_rad
    l13 = arm.l1_m * arm.l3_m
    length = math.sqrt(arm.l1_m ** 2 + arm.l3_m ** 2 - 2.0 * l13 * math.cos(phi))
    lever = l13 * math.sin(phi) / length
    xp = length - arm.l2_m
    return ((lever, (l13 * math.cos(phi) - lever * lever) / length,
             cyl.v01_m3 + cyl.area1_m2 * xp, cyl.v02_m3 - cyl.area2_m2 * xp))


def chamber_volumes_m3(q_rad: float, arm: ArmParams, cyl: CylinderParams) -> tuple[float, float]:
    """V1(q) = V01 + A1 x_p, V2(q) = V02 - A2 x_p (below eq. 9)."""
    xp = piston_position_m(q_rad, arm)
    return cyl.v01_m3 + cyl.area1_m2 * xp, cyl.v02_m3 - cyl.area2_m2 * xp


# --------------------------------------------------------------------------- valve flow, eqs. (10)-(19)


def full_opening_flow_m3_s(valve: ValveParams, supply: SupplyParams) -> float:
    """The most a valve passes: k_q (k_i u_max + |eps|) sqrt(Ps - Pr), the whole opening (the
    band eps included) and the whole supply drop across one orifice. The one source of the
    arm's rate bounds (plausibility, estimation, the motion's feasibility)."""
    return (valve.flow_gain_m2_per_s_sqrt_pa * (valve.spool_gain_m_per_v * valve.u_max_v + abs(valve.eps_m))
            * math.sqrt(supply.supply_pressure_pa - supply.return_pressure_pa))


#: Angles over the workspace at which the shortest lever dx_p/dq is sought.
LEVER_SAMPLES = 257


def valve_rate_bound_rad_s(scenario: Scenario) -> float:
    """The fastest the arm can move on its valve: full opening, whole supply drop, one orifice.

    k_q (k_i u_max + |eps|) sqrt(Ps - Pr) / (min(A1, A2) min over the workspace of dx_p/dq).
    """
    arm, cyl = scenario.arm, scenario.cylinder
    flow = full_opening_flow_m3_s(scenario.valve, scenario.supply)
    span = arm.q_max_rad - arm.q_min_rad
    lever = min(abs(dxp_dq_m_per_rad(arm.q_min_rad + span * i / (LEVER_SAMPLES - 1), arm))
                for i in range(LEVER_SAMPLES))
    return flow / (min(cyl.area1_m2, cyl.area2_m2) * lever)


def signed_sqrt(x: float) -> float:
    """sqrt(|x|) sgn(x), the orifice pressure term of eqs. (10), (12), (18)."""
    return math.sqrt(x) if x >= 0.0 else -math.sqrt(-x)


def boolean_s(x: float) -> float:
    """The Boolean function s(*) of eq. (13): 1 if * >= 0 else 0."""
    return 1.0 if x >= 0.0 else 0.0


class FlowTerms(NamedTuple):
    """W1..W4 of eqs. (15) and (18) at one spool position and chamber pressures."""

    w1: float
    w2: float
    w3: float
    w4: float


def flow_terms(x_v_m: float, p1_pa: float, p2_pa: float, signed_eps_m: float, kq: float,
               supply: SupplyParams) -> FlowTerms:
    """W1..W4 of eqs. (15), (18) with R1..R4 of eqs. (12), (18) and s() of eq. (13).

    ``signed_eps_m`` is +eps for a backlash valve and -eps for a deadzone valve
    (Section 2.4); ``kq`` is the flow gain k_q of eq. (11).
    """
    s_pos = 1.0 if x_v_m + signed_eps_m >= 0.0 else 0.0
    s_neg = 1.0 if -x_v_m + signed_eps_m >= 0.0 else 0.0
    return flow_terms_from_roots(orifice_roots(p1_pa, p2_pa, supply), s_pos, s_neg, signed_eps_m, kq)


def orifice_roots(p1_pa: float, p2_pa: float, supply: SupplyParams) -> tuple[float, float, float, float]:
    """(R1, R2, R3, R4) of eqs. (12) and (18)."""
    ps, pr = supply.supply_pressure_pa, supply.return_pressure_pa
    return (signed_sqrt(ps - p1_pa), signed_sqrt(p1_pa - pr),
            signed_sqrt(p2_pa - pr), signed_sqrt(ps - p2_pa))


def flow_terms_from_roots(roots: tuple[float, float, float, float], s_pos: float, s_neg: float,
                          signed_eps_m: float, kq: float) -> FlowTerms:
    """W1..W4 of eqs. (15), (18) given R1..R4 and the Booleans s(x_v + eps), s(-x_v + eps)."""
    r1, r2, r3, r4 = roots
    return FlowTerms(
        w1=r1 * s_pos + r2 * s_neg,
        w2=kq * signed_eps_m * (r1 * s_pos - r2 * s_neg),
        w3=r3 * s_pos + r4 * s_neg,
        w4=kq * signed_eps_m * (r3 * s_pos - r4 * s_neg),
    )


def valve_flows_m3_s(x_v_m: float, p1_pa: float, p2_pa: float, signed_eps_m: float, kq: float,
                     supply: SupplyParams) -> tuple[float, float]:
    """(Q1, Q2) of eqs. (16)-(17): Q1 into the forward chamber, Q2 out of the return chamber."""
    w = flow_terms(x_v_m, p1_pa, p2_pa, signed_eps_m, kq, supply)
    return kq * w.w1 * x_v_m + w.w2, kq * w.w3 * x_v_m + w.w4


def valve_flows_piecewise_m3_s(x_v_m: float, p1_pa: float, p2_pa: float, eps_m: float, mode: str,
                               kq: float, supply: SupplyParams) -> tuple[float, float]:
    """(Q1, Q2) written region by region, as eq. (10) prints them; the reference for tests.

    Backlash (underlap eps): both orifices of a port are open for |x_v| <= eps.
    Deadzone (overlap eps): no flow for |x_v| < eps, openings x_v - eps outside.
    """
    ps, pr = supply.supply_pressure_pa, supply.return_pressure_pa
    r1, r2 = signed_sqrt(ps - p1_pa), signed_sqrt(p1_pa - pr)
    r3, r4 = signed_sqrt(p2_pa - pr), signed_sqrt(ps - p2_pa)
    if mode == "backlash":
        if x_v_m > eps_m:
            return kq * (x_v_m + eps_m) * r1, kq * (x_v_m + eps_m) * r3
        if x_v_m < -eps_m:
            return -kq * (-x_v_m + eps_m) * r2, -kq * (-x_v_m + eps_m) * r4
        q1 = kq * (x_v_m + eps_m) * r1 - kq * (-x_v_m + eps_m) * r2
        q2 = kq * (x_v_m + eps_m) * r3 - kq * (-x_v_m + eps_m) * r4
        return q1, q2
    if x_v_m >= eps_m:
        return kq * (x_v_m - eps_m) * r1, kq * (x_v_m - eps_m) * r3
    if x_v_m <= -eps_m:
        return -kq * (-x_v_m - eps_m) * r2, -kq * (-x_v_m - eps_m) * r4
    return 0.0, 0.0


# --------------------------------------------------------------------------- friction, eqs. (6)-(8)


def _n_denominator(x2: float, fr: FrictionShape) -> float:
    return ((fr.fs_rad - fr.fc_rad) * (math.tanh(fr.c1_s_per_rad * x2) - math.tanh(fr.c2_s_per_rad * x2))
            + fr.fc_rad * math.tanh(fr.c3_s_per_rad * x2))


def _n_series(fr: FrictionShape) -> tuple[float, float]:
    """Taylor coefficients g1, g3 of the denominator g(x) = g1 x + g3 x^3 + O(x^5)."""
    d = fr.fs_rad - fr.fc_rad
    g1 = d * (fr.c1_s_per_rad - fr.c2_s_per_rad) + fr.fc_rad * fr.c3_s_per_rad
    g3 = -(d * (fr.c1_s_per_rad ** 3 - fr.c2_s_per_rad ** 3) + fr.fc_rad * fr.c3_s_per_rad ** 3) / 3.0
    return g1, g3


def _series_radius(fr: FrictionShape) -> float:
    # Below this |x2| the x^2 series of N is exact to double precision (c x < 1e-4).
    return 1e-4 / max(fr.c1_s_per_rad, fr.c3_s_per_rad)


def friction_n(x2: float, fr: FrictionShape) -> float:
    """N(x2) of eq. (8), with its limit 1 / ((fs - fc)(c1 - c2) + fc c3) at x2 -> 0 (note 3).

    N is even in x2 and positive, so the bristle state decays (eq. 7).
    """
    if abs(x2) < _series_radius(fr):
        g1, g3 = _n_series(fr)
        return 1.0 / g1 - g3 * x2 * x2 / (g1 * g1)
    return x2 / _n_denominator(x2, fr)


def friction_n_derivative(x2: float, fr: FrictionShape) -> float:
    """dN/dx2, used by alpha_2_dot; 0 at x2 = 0 (N is even)."""
    if abs(x2) < _series_radius(fr):
        g1, g3 = _n_series(fr)
        return -2.0 * g3 * x2 / (g1 * g1)
    d = fr.fs_rad - fr.fc_rad
    g = _n_denominator(x2, fr)
    c1, c2, c3 = fr.c1_s_per_rad, fr.c2_s_per_rad, fr.c3_s_per_rad
    # sech^2 as 1 - tanh^2: cosh overflows for the large c3 x2 of fast motion.
    dg = (d * (c1 * (1.0 - math.tanh(c1 * x2) ** 2) - c2 * (1.0 - math.tanh(c2 * x2) ** 2))
          + fr.fc_rad * c3 * (1.0 - math.tanh(c3 * x2) ** 2))
    return (g - x2 * dg) / (g * g)


def friction_n_and_derivative(x2: float, fr: FrictionShape) -> tuple[float, float]:
    """(N(x2), dN/dx2) together, from one evaluation of the three tanh: the same numbers as
    :func:`friction_n` and :func:`friction_n_derivative`."""
    if abs(x2) < _series_radius(fr):
        g1, g3 = _n_series(fr)
        return 1.0 / g1 - g3 * x2 * x2 / (g1 * g1), -2.0 * g3 * x2 / (g1 * g1)
    d = fr.fs_rad - fr.fc_rad
    c1, c2, c3 = fr.c1_s_per_rad, fr.c2_s_per_rad, fr.c3_s_per_rad
    t1, t2, t3 = math.tanh(c1 * x2), math.tanh(c2 * x2), math.tanh(c3 * x2)
    g = d * (t1 - t2) + fr.fc_rad * t3
    dg = d * (c1 * (1.0 - t1 ** 2) - c2 * (1.0 - t2 ** 2)) + fr.fc_rad * c3 * (1.0 - t3 ** 2)
    return x2 / g, (g - x2 * dg) / (g * g)


def bristle_rate(x2: float, z: float, fr: FrictionShape) -> float:
    """z_dot = x2 - N(x2) z, eq. (7)."""
    return x2 - friction_n(x2, fr) * z


# --------------------------------------------------------------------------- f1..f8, eqs. (20), (38)


@dataclass(frozen=True, slots=True)
class MechanicalTerms:
    """f1..f5 of eq. (20) at (x1, x2)."""

    f1: float
    f2: float
    f3: float
    f4: float
    f5: float


def mechanical_terms(x1: float, x2: float, arm: ArmParams, cyl: CylinderParams,
                     fr: FrictionShape) -> MechanicalTerms:
    """f1..f5 of eq. (20): f1 = J / (A1 dx_p/dq), f2 = m g L4 cos(q + beta0) / (A1 dx_p/dq), ..."""
    inv = 1.0 / (cyl.area1_m2 * dxp_dq_m_per_rad(x1, arm))
    return MechanicalTerms(
        f1=arm.inertia_kg_m2 * inv,
        f2=arm.mass_kg * arm.gravity_m_s2 * arm.l4_m * math.cos(x1 + arm.beta0_rad) * inv,
        f3=inv,
        f4=friction_n(x2, fr) * inv,
        f5=x2 * inv,
    )


@dataclass(frozen=True, slots=True)
class PressureTerms:
    """f6, f7, f8 of eq. (38) at one spool region."""

    f6: float
    f7: float
    f8: float


def pressure_terms(x1: float, x2: float, p1: float, p2: float, w: FlowTerms, arm: ArmParams,
                   cyl: CylinderParams) -> PressureTerms:
    """f6, f7, f8 of eq. (38) given W1..W4 of the spool's region."""
    v1, v2 = chamber_volumes_m3(x1, arm, cyl)
    ac = cyl.area2_m2 / cyl.area1_m2
    lever = dxp_dq_m_per_rad(x1, arm)
    return PressureTerms(
        f6=w.w1 / v1 + ac * w.w3 / v2,
        f7=(w.w2 / v1 + ac * w.w4 / v2) - (cyl.area1_m2 / v1 + ac * cyl.area2_m2 / v2) * lever * x2,
        f8=(1.0 / v1 + ac / v2) * (p1 - p2),
    )
