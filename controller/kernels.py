"""The ARC law's arithmetic as compiled kernels: eqs. (24)-(45), the valve-aware predictor
(VA5), the compensated errors (VA4) and the chambers' rates (O1).

:class:`controller.arc.AdaptiveRobustController` and :class:`controller.valve_aware.ValveAwareArc`
keep their parameters in one float array (:func:`pack_arc_parameters`, indices ``A_*``) and
their state in another (indices ``S_*``), built at construction, and call these functions
for every number of the law; the signals of a step land in a third array (indices ``O_*``).
The functions are plain scalar Python written so that numba compiles them (``@njit``, cached
on disk beside this module, as :mod:`plant_emulator.kernels`); with ``NUMBA_DISABLE_JIT=1``
they run as they are, the same source. numba compiles without ``fastmath``, so each operation
rounds as in Python (IEEE 754 double, no fused multiply-adds), and the operations keep the
order of the readable law held in ``tests/controller/reference_arc.py``, which the tests hold
these kernels to bit for bit. Two places need care for that:

* ``x ** 2`` in Python is the C library's ``pow(x, 2.0)``, which differs from ``x * x`` in
  about one case in a thousand; numba folds a constant exponent into ``x * x``. The square of
  the law is therefore ``x ** P[A_TWO]`` with 2.0 read from the parameter array (:func:`_sq`),
  which calls the same ``pow``.
* Python's ``min(a, b)`` keeps ``a`` unless ``b < a`` (and ``max`` unless ``b > a``), NaN
  included; :func:`_pymin` and :func:`_pymax` say so.

The classes keep their arrays as views into one backing array each and step through the
packed wrappers (:func:`pid_step_packed`, :func:`arc_step_packed`,
:func:`valve_aware_step_packed`, :func:`estimator_update_packed`), which call the kernels above
unchanged with fewer arguments: a numba call's cost is mostly its arguments' (section "the
packed steps"). Those four hold the GIL (:func:`controller.jit.compiled_step`) and the classes
call their compiled code without numba's dispatch (:func:`controller.jit.direct`).

Pure computation: no clock, no I/O. numpy only for the arrays, allocated once.
"""

from __future__ import annotations

import math

import numpy as np

# numba, or plain Python with NUMBA_DISABLE_JIT=1
from controller.jit import COMPILED, compiled, compiled_step, direct  # noqa: F401 (direct: the classes')

# --------------------------------------------------------------------------- the parameter array

(A_TWO, A_J, A_MGL, A_B0, A_Q0, A_L13, A_LSQ, A_L2, A_A1, A_A2, A_V01, A_V02, A_AC,
 A_QMIN, A_QMAX, A_PLO, A_PHI, A_PS, A_PR, A_KQ, A_SEPS, A_UBAND, A_UMAX, A_KI,
 A_FRIC, A_GAMMA1, A_GAMMA2, A_K1, A_K2, A_K3,
 A_TH_MIN, _A1, _A2, _A3, _A4, _A5, A_TH_MAX, _B1, _B2, _B3, _B4, _B5,
 A_GAM, _C1, _C2, _C3, _C4, _C5,
 A_ZMIN, A_ZMAX, A_ROBUST, A_DELTA1, A_DELTA2, A_EPS2, A_EPS3, A_TMN, A_T1M, A_T2M, A_ZM,
 A_D1N_ON, A_D2N_ON, A_GD1N, A_GD2N, A_D1N_MAX, A_D2N_MAX,
 A_FS, A_FC, A_C1, A_C2, A_C3, A_NRAD, A_G1, A_G3,
 # the valve-aware law (0 for the paper's)
 A_PERIOD, A_K3C, A_DELAY, A_SUBSTEPS,
 A_COUNT) = range(78)

# --------------------------------------------------------------------------- the state array

(S_TH, _S1, _S2, _S3, _S4, _S5, S_Z1, S_Z2, S_RTH, _R1, _R2, _R3, _R4, _R5, S_RZ1, S_RZ2,
 S_D1N, S_D2N, S_RD1N, S_RD2N, S_DSTARTED, S_XI1, S_XI2, S_XI3, S_TPREV, S_HAS_T, S_LEVER,
 S_HAS_MODEL, S_MODEL, _M1, _M2, _M3, _M4, _M5, _M6, _M7, _M8,
 S_SIDE, _N1, _N2, _N3, _N4, _N5, _N6, _N7, _N8,
 S_COUNT) = range(47)

#: Offsets within a region model (S_MODEL + M_*, S_SIDE + M_*): the pieces of the law that
#: depend on the spool region (controller.arc._RegionModel's fields, in its order).
M_REGION, M_F6, M_F7, M_F8, M_SLOPE, M_OFFSET, M_TARGET, M_F6_UA, M_US = range(9)

# --------------------------------------------------------------------------- the signals array

(O_T, O_QD, O_E1, O_E2, O_E3, O_ALPHA2, O_ALPHA2_DOT, O_TH, _O1, _O2, _O3, _O4, _O5,
 O_Z1, O_Z2, O_UA, O_US, O_UUNSAT, O_U, O_SAT, O_REGION, O_D1N, O_D2N,
 O_COUNT) = range(24)

#: What the law's kernel returns besides the command: 0 for a step taken, else what was wrong.
OK, NOT_FINITE, ANGLE_OUT, P1_OUT, P2_OUT, TIME_BACKWARDS = range(6)

REGION_NEG, REGION_BAND, REGION_POS = -1, 0, 1


def pack_arc_parameters(*, arm, cylinder, supply, friction, valve, gains, controller_eps_m: float,
                        controller_valve_mode: str, friction_compensation: bool,
                        valve_model=None, period_s: float = 0.0) -> np.ndarray:
    """The law's parameter array (indices ``A_*``) from its design model and gains.

    Every derived constant is computed here, once, in the same operations as the readable law
    computes it (the reference in tests/controller/reference_arc.py), so the kernels see the
    same doubles. ``valve_model`` and ``period_s``: the valve-aware law's ([arc.valve]).
    """
    from controller.model import _n_series, _series_radius

    P = np.zeros(A_COUNT)
    signed_eps = controller_eps_m if controller_valve_mode == "backlash" else -controller_eps_m
    theta_m = [hi - lo for lo, hi in zip(gains.theta_min, gains.theta_max)]
    p_margin = 0.5 * supply.supply_pressure_pa
    rb, dist = gains.robust, gains.disturbance
    g1, g3 = _n_series(friction)
    values = {
        A_TWO: 2.0, A_J: arm.inertia_kg_m2, A_MGL: arm.mass_kg * arm.gravity_m_s2 * arm.l4_m,
        A_B0: arm.beta0_rad, A_Q0: arm.q0_rad, A_L13: arm.l1_m * arm.l3_m,
        A_LSQ: arm.l1_m ** 2 + arm.l3_m ** 2, A_L2: arm.l2_m,
        A_A1: cylinder.area1_m2, A_A2: cylinder.area2_m2, A_V01: cylinder.v01_m3,
        A_V02: cylinder.v02_m3, A_AC: cylinder.area2_m2 / cylinder.area1_m2,
        A_QMIN: arm.q_min_rad, A_QMAX: arm.q_max_rad,
        A_PLO: supply.return_pressure_pa - p_margin, A_PHI: supply.supply_pressure_pa + p_margin,
        A_PS: supply.supply_pressure_pa, A_PR: supply.return_pressure_pa,
        A_KQ: gains.nominal_flow_gain_m2_per_s_sqrt_pa, A_SEPS: signed_eps,
        A_UBAND: controller_eps_m / valve.spool_gain_m_per_v, A_UMAX: valve.u_max_v,
        A_KI: valve.spool_gain_m_per_v, A_FRIC: 1.0 if friction_compensation else 0.0,
        A_GAMMA1: gains.gamma1 if friction_compensation else 0.0,
        A_GAMMA2: gains.gamma2 if friction_compensation else 0.0,
        A_K1: gains.k1_per_s, A_K2: gains.k2_pa_s_per_rad, A_K3: gains.k3_per_s,
        A_ZMIN: gains.z_min_rad, A_ZMAX: gains.z_max_rad,
        A_ROBUST: 1.0 if rb.enabled else 0.0, A_DELTA1: rb.delta1, A_DELTA2: rb.delta2,
        A_EPS2: rb.eps2, A_EPS3: rb.eps3, A_TMN: math.sqrt(sum(d * d for d in theta_m)),
        A_T1M: theta_m[0], A_T2M: theta_m[1], A_ZM: gains.z_max_rad - gains.z_min_rad,
        A_D1N_ON: 1.0 if dist.gamma_d1n_pa_per_rad > 0.0 else 0.0,
        A_D2N_ON: 1.0 if dist.gamma_d2n_per_s2 > 0.0 else 0.0,
        A_GD1N: dist.gamma_d1n_pa_per_rad, A_GD2N: dist.gamma_d2n_per_s2,
        A_D1N_MAX: dist.d1n_max_pa, A_D2N_MAX: dist.d2n_max_pa_per_s,
        A_FS: friction.fs_rad, A_FC: friction.fc_rad, A_C1: friction.c1_s_per_rad,
        A_C2: friction.c2_s_per_rad, A_C3: friction.c3_s_per_rad,
        A_NRAD: _series_radius(friction), A_G1: g1, A_G3: g3,
        A_PERIOD: period_s,
    }
    for i in range(6):
        values[A_TH_MIN + i] = gains.theta_min[i]
        values[A_TH_MAX + i] = gains.theta_max[i]
        values[A_GAM + i] = gains.gamma_rates[i]
    if valve_model is not None:
        values[A_K3C] = gains.k3_per_s / gains.theta_min[3]
        values[A_DELAY] = float(valve_model.transport_delay_periods)
        values[A_SUBSTEPS] = float(valve_model.prediction_substeps)
    for i, v in values.items():
        P[i] = float(v)
    return P


def pack_chamber_parameters(arm, cylinder, supply) -> np.ndarray:
    """The parameter array :func:`chamber_rates` and :func:`pressure_observer_update` read (the
    geometry of eqs. 2-3 and 9, A1, A2, Ps, Pr; the rest 0)."""
    P = np.zeros(A_COUNT)
    P[A_TWO] = 2.0
    P[A_Q0], P[A_L13], P[A_LSQ], P[A_L2] = (arm.q0_rad, arm.l1_m * arm.l3_m,
                                            arm.l1_m ** 2 + arm.l3_m ** 2, arm.l2_m)
    P[A_V01], P[A_V02] = cylinder.v01_m3, cylinder.v02_m3
    P[A_A1], P[A_A2] = cylinder.area1_m2, cylinder.area2_m2
    P[A_PS], P[A_PR] = supply.supply_pressure_pa, supply.return_pressure_pa
    return P


def new_array(n: int, fill: float = math.nan) -> np.ndarray:
    """A float array of ``n`` (the signals, the spool's path), allocated once."""
    return np.full(n, fill)


def initial_state(gains, friction_compensation: bool) -> np.ndarray:
    """The state array at theta_hat(0), z_hat(0), no step taken (indices ``S_*``)."""
    S = np.zeros(S_COUNT)
    for i in range(6):
        S[S_TH + i] = gains.theta_hat0[i]
    z0 = gains.z_hat0_rad if friction_compensation else 0.0
    S[S_Z1] = S[S_Z2] = z0
    S[S_LEVER] = math.nan
    return S


# --------------------------------------------------------------------------- scalar helpers


@compiled
def _sq(x, P):
    """x ** 2 as Python computes it (the C library's pow; see the module docstring)."""
    return x ** P[A_TWO]


@compiled
def _pymin(a, b):
    """Python's min(a, b)."""
    return b if b < a else a


@compiled
def _pymax(a, b):
    """Python's max(a, b)."""
    return b if b > a else a


@compiled
def _clip(v, lo, hi):
    return lo if v < lo else hi if v > hi else v


@compiled
def signed_sqrt(x):
    """sqrt(|x|) sgn(x) (eqs. 10, 12, 18)."""
    return math.sqrt(x) if x >= 0.0 else -math.sqrt(-x)


@compiled
def project_rate(value, rate, lo, hi):
    """Discontinuous projection of eqs. (24) and (28): no rate pushing out of [lo, hi]."""
    if value >= hi and rate > 0.0:
        return 0.0
    if value <= lo and rate < 0.0:
        return 0.0
    return rate


@compiled
def geometry(x1, P):
    """(dx_p/dq, d^2x_p/dq^2, V1, V2) at q = ``x1``: eqs. (2)-(3) and (9) from one cosine law
    (:func:`controller.model.arm_geometry`)."""
    phi = x1 + P[A_Q0]
    l13 = P[A_L13]
    length = math.sqrt(P[A_LSQ] - 2.0 * l13 * math.cos(phi))
    lever = l13 * math.sin(phi) / length
    xp = length - P[A_L2]
    return (lever, (l13 * math.cos(phi) - lever * lever) / length,
            P[A_V01] + P[A_A1] * xp, P[A_V02] - P[A_A2] * xp)


@compiled
def friction_n_and_derivative(x2, P):
    """(N(x2), dN/dx2) of eq. (8), the series at x2 -> 0 (note 3;
    :func:`controller.model.friction_n_and_derivative`)."""
    if abs(x2) < P[A_NRAD]:
        g1 = P[A_G1]
        g3 = P[A_G3]
        return 1.0 / g1 - g3 * x2 * x2 / (g1 * g1), -2.0 * g3 * x2 / (g1 * g1)
    d = P[A_FS] - P[A_FC]
    c1 = P[A_C1]
    c2 = P[A_C2]
    c3 = P[A_C3]
    t1 = math.tanh(c1 * x2)
    t2 = math.tanh(c2 * x2)
    t3 = math.tanh(c3 * x2)
    g = d * (t1 - t2) + P[A_FC] * t3
    dg = d * (c1 * (1.0 - _sq(t1, P)) - c2 * (1.0 - _sq(t2, P))) + P[A_FC] * c3 * (1.0 - _sq(t3, P))
    return x2 / g, (g - x2 * dg) / (g * g)


# --------------------------------------------------------------------------- the reference x_1d(t)

#: The reference's array (:func:`reference_parameters`): which kind the kernels evaluate
#: themselves (R_PYTHON: none, the caller passes the sample), 3.0 for the cubes (see ``_sq``),
#: the paper's sine and the bumpless start's blend.
R_PYTHON, R_PAPER, R_PAPER_BLENDED = 0, 1, 2
(R_KIND, R_THREE, R_AMP, R_W, R_LAM, R_OFFSET, R_T0, R_BLEND, R_COUNT) = range(9)


@compiled
def paper_sample(t, amp, w, lam, three):
    """x_1d = A (1 - cos(omega t)) (1 - exp(-lambda t)) and its first three derivatives at
    ``t`` (zero for t <= 0; :class:`controller.trajectory.PaperTrajectory`). ``three`` is 3.0
    (the cubes as Python's pow computes them)."""
    if t <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    c = math.cos(w * t)
    s = math.sin(w * t)
    ex = math.exp(-lam * t)
    # q_d = a(t) b(t) with a = A (1 - cos wt), b = 1 - exp(-lam t); Leibniz's rule.
    a0 = amp * (1.0 - c)
    a1 = amp * w * s
    a2 = amp * w * w * c
    a3 = -amp * w ** three * s
    b0 = 1.0 - ex
    b1 = lam * ex
    b2 = -lam * lam * ex
    b3 = lam ** three * ex
    return (a0 * b0, a1 * b0 + a0 * b1, a2 * b0 + 2.0 * a1 * b1 + a0 * b2,
            a3 * b0 + 3.0 * a2 * b1 + 3.0 * a1 * b2 + a0 * b3)


@compiled
def smoothstep7(tau):
    """s(tau) = 1 - (35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7) on [0, 1] and its first three
    derivatives (:func:`controller.trajectory.smoothstep7`)."""
    if tau >= 1.0:
        return 0.0, 0.0, 0.0, 0.0
    t2 = tau * tau
    t3 = t2 * tau
    t4 = t3 * tau
    return (1.0 - (35.0 * t4 - 84.0 * t4 * tau + 70.0 * t4 * t2 - 20.0 * t4 * t3),
            -(140.0 * t3 - 420.0 * t4 + 420.0 * t4 * tau - 140.0 * t4 * t2),
            -(420.0 * t2 - 1680.0 * t3 + 2100.0 * t4 - 840.0 * t4 * tau),
            -(840.0 * tau - 5040.0 * t2 + 8400.0 * t3 - 4200.0 * t4))


@compiled
def blend(t, q, dq, ddq, dddq, offset, t0, blend_s):
    """A reference sample (q..dddq at ``t``) shifted by ``offset`` at ``t0``, the shift blended
    out over ``blend_s`` (:class:`controller.trajectory.BlendedStart`)."""
    tau = (t - t0) / blend_s
    if tau >= 1.0:
        return q, dq, ddq, dddq
    s0, s1, s2, s3 = smoothstep7(_pymax(0.0, tau))
    d = offset
    T = blend_s
    return q + d * s0, dq + d * s1 / T, ddq + d * s2 / (T * T), dddq + d * s3 / (T * T * T)


@compiled
def reference_sample(t, R):
    """The reference the array ``R`` describes at ``t`` (R_PAPER or R_PAPER_BLENDED)."""
    q, dq, ddq, dddq = paper_sample(t, R[R_AMP], R[R_W], R[R_LAM], R[R_THREE])
    if R[R_KIND] == R_PAPER_BLENDED:
        return blend(t, q, dq, ddq, dddq, R[R_OFFSET], R[R_T0], R[R_BLEND])
    return q, dq, ddq, dddq


def warm_references() -> None:
    """The references' kernels compiled (or loaded) now: :mod:`controller.trajectory` calls this
    at import, so that a first reference sample never compiles inside a loop."""
    if COMPILED:
        paper_sample(0.5, 1.0, 1.0, 1.0, 3.0)
        smoothstep7(0.5)
        blend(0.5, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0)


def reference_parameters(reference) -> np.ndarray:
    """The reference's array: the paper's sine, or it with the bumpless start's blend, are
    evaluated inside the law's kernel; any other reference (R_PYTHON) by the caller."""
    from controller.trajectory import BlendedStart, PaperTrajectory

    R = np.zeros(R_COUNT)
    R[R_THREE] = 3.0
    inner = reference.reference if type(reference) is BlendedStart else reference
    if type(inner) is not PaperTrajectory:
        return R
    R[R_AMP], R[R_W], R[R_LAM] = inner._a, inner._w, inner._lam
    if inner is reference:
        R[R_KIND] = R_PAPER
    else:
        R[R_KIND] = R_PAPER_BLENDED
        R[R_OFFSET], R[R_T0], R[R_BLEND] = reference.offset_rad, reference.t0_s, reference.blend_s
    return R


@compiled
def motion_first_violation(R, t0, duration, n, q_min, q_max, P, rod_speed, force_down, force_up,
                           mgl, b0, inertia):
    """The first of ``n`` samples of the reference ``R`` over [t0, t0 + duration] that
    :func:`controller.motion.check_motion` refuses (not finite, outside the workspace, a chamber
    volume not positive, a rate or an acceleration the arm cannot give), -1 for none; the same
    operations in the same order as its loop. ``P`` holds the geometry (A_Q0, A_L13, A_LSQ, A_L2,
    A_V01, A_A1, A_V02, A_A2)."""
    for i in range(n):
        t = t0 + duration * i / (n - 1)
        q, dq, ddq, dddq = reference_sample(t, R)
        if not math.isfinite(q + dq + ddq + dddq):
            return i
        if not q_min <= q <= q_max:
            return i
        lever, _slope, v1, v2 = geometry(q, P)
        if v1 <= 0.0 or v2 <= 0.0:
            return i
        m = abs(lever)
        if 1e-12 > m:
            m = 1e-12
        if abs(dq) > rod_speed / m:
            return i
        gravity = mgl * math.cos(q + b0)
        a = (lever * force_down - gravity) / inertia
        b = (lever * force_up - gravity) / inertia
        if a <= b:
            lo, hi = a, b
        else:
            lo, hi = b, a
        if not lo <= ddq <= hi:
            return i
    return -1


# --------------------------------------------------------------------------- the law, eqs. (24)-(45)


@compiled
def check_measurement(q, dq, ddq, p1, p2, P):
    """0 for a measurement the law can take, else NOT_FINITE, ANGLE_OUT, P1_OUT or P2_OUT."""
    if not math.isfinite(q + dq + ddq + p1 + p2):
        return NOT_FINITE
    if not P[A_QMIN] <= q <= P[A_QMAX]:
        return ANGLE_OUT
    if not P[A_PLO] <= p1 <= P[A_PHI]:
        return P1_OUT
    if not P[A_PLO] <= p2 <= P[A_PHI]:
        return P2_OUT
    return OK


@compiled
def alpha2_robust(x1, x2, z1, z2, e2, P):
    """alpha_2s2 of eq. (36)."""
    inv = 1.0 / (P[A_A1] * geometry(x1, P)[0])
    f3 = inv
    f4 = friction_n_and_derivative(x2, P)[0] * inv
    f5 = x2 * inv
    phi2_norm = math.sqrt(_sq(z1 * f3, P) + _sq(z2 * f4, P) + f5 * f5)
    h = (P[A_TMN] * phi2_norm + P[A_T1M] * P[A_ZM] * abs(f3)
         + P[A_T2M] * P[A_ZM] * abs(f4) + P[A_DELTA1])
    return -h * h / (4.0 * P[A_EPS2]) * e2


@compiled
def region_model(region, r1, r2, r3, r4, v1, v2, motion, f8, alpha2_dot, e3, th4, th5, th6, P):
    """The law's pieces in one spool region: (region, f6, f7, f8, slope, offset, target, f6_ua,
    u_s1 + u_s2), eqs. (15), (18), (38), (39), (42)."""
    if region == REGION_POS:
        s_pos = 1.0
        s_neg = 0.0
    elif region == REGION_NEG:
        s_pos = 0.0
        s_neg = 1.0
    else:                        # x_v = 0: s(eps) for both (0 for a deadzone's -eps)
        s_pos = s_neg = 1.0 if P[A_SEPS] >= 0.0 else 0.0
    kq = P[A_KQ]
    seps = P[A_SEPS]
    w1 = r1 * s_pos + r2 * s_neg
    w2 = kq * seps * (r1 * s_pos - r2 * s_neg)
    w3 = r3 * s_pos + r4 * s_neg
    w4 = kq * seps * (r3 * s_pos - r4 * s_neg)
    ac = P[A_AC]
    f6 = w1 / v1 + ac * w3 / v2
    f7 = (w2 / v1 + ac * w4 / v2) - motion
    th4min = P[A_TH_MIN + 3]
    f6_ua = (alpha2_dot - th5 * f7 + th6 * f8) / th4
    us = -P[A_K3] * e3                                              # u_s1, eq. (39)
    if P[A_ROBUST] != 0.0:                                          # u_s2, eq. (42)
        phi3_norm = math.sqrt(f6_ua * f6_ua + f7 * f7 + f8 * f8)
        h = P[A_TMN] * phi3_norm + P[A_DELTA2]
        us += -h * h / (4.0 * P[A_EPS3]) * e3
    return (float(region), f6, f7, f8, th4 * f6, th5 * f7,
            alpha2_dot + th6 * f8 + th4 / th4min * us, f6_ua, us)


@compiled
def _residual(model, u):
    return model[M_SLOPE] * u + model[M_OFFSET] - model[M_TARGET]


@compiled
def solve_input(x1, x2, p1, p2, alpha2_dot, e3, lever, v1, v2, th4, th5, th6, P):
    """The unsaturated input of the law (39), the model of its region and the model of the side
    the target lies on: (u, model, side) (:meth:`controller.arc.AdaptiveRobustController.solve_input`)."""
    ac = P[A_AC]
    motion = (P[A_A1] / v1 + ac * P[A_A2] / v2) * lever * x2
    f8 = (1.0 / v1 + ac / v2) * (p1 - p2)
    ps = P[A_PS]
    pr = P[A_PR]
    r1 = signed_sqrt(ps - p1)
    r2 = signed_sqrt(p1 - pr)
    r3 = signed_sqrt(p2 - pr)
    r4 = signed_sqrt(ps - p2)
    # int(): a plain int64 region, not a literal one each (one compile of region_model, not three)
    band = region_model(int(REGION_BAND), r1, r2, r3, r4, v1, v2, motion, f8, alpha2_dot, e3,
                        th4, th5, th6, P)
    ub = P[A_UBAND]
    if _residual(band, 0.0) <= 0.0:      # target at or above the rate at u = 0: u >= 0
        side = region_model(int(REGION_POS), r1, r2, r3, r4, v1, v2, motion, f8, alpha2_dot, e3,
                            th4, th5, th6, P)
        sign = 1.0
    else:
        side = region_model(int(REGION_NEG), r1, r2, r3, r4, v1, v2, motion, f8, alpha2_dot, e3,
                            th4, th5, th6, P)
        sign = -1.0
    # the pieces (0, sign ub, band) and (sign ub, sign inf, side)
    if 0.0 != sign * ub:
        if sign * _residual(band, 0.0) >= 0.0:
            return 0.0, band, side
        if band[M_SLOPE] > 0.0:
            u = (band[M_TARGET] - band[M_OFFSET]) / band[M_SLOPE]
            if sign * u <= sign * (sign * ub):
                return u, band, side
    start = sign * ub
    if start != sign * math.inf:
        if sign * _residual(side, start) >= 0.0:
            return start, side, side
        if side[M_SLOPE] > 0.0:
            u = (side[M_TARGET] - side[M_OFFSET]) / side[M_SLOPE]
            if sign * u <= sign * (sign * math.inf):
                return u, side, side
    return sign * math.inf, side, side


@compiled
def _store_model(S, at, model):
    for i in range(9):
        S[at + i] = model[i]


@compiled
def arc_law(t, x1, x2, acc, p1, p2, rq, rdq, rddq, rdddq, check, P, S, O, R):
    """One step of the law (39) at time ``t`` for the measurement (x1, x2, acc, p1, p2) and the
    reference sample (rq, rdq, rddq, rdddq; or the reference of ``R`` where it describes one,
    :func:`reference_parameters`): the estimates advanced over the elapsed time
    (explicit Euler, clipped into their boxes: the discrete projections (24), (28)), then the
    law evaluated; the rates for the next step and the terms of the law (``O``) stored.

    ``check``: the measurement checked first (:func:`check_measurement`). Returns (code, u,
    saturated, u_unsat): code 0, or what was wrong (nothing of ``S`` changed then).
    """
    if check:
        code = check_measurement(x1, x2, acc, p1, p2, P)
        if code != OK:
            return code, 0.0, False, 0.0
    # the estimates over the elapsed time
    if S[S_HAS_T] == 0.0:
        S[S_TPREV] = t
        S[S_HAS_T] = 1.0
    else:
        dt = t - S[S_TPREV]
        if dt < 0.0:
            return TIME_BACKWARDS, 0.0, False, 0.0
        S[S_TPREV] = t
        if dt != 0.0:
            for i in range(6):
                v = S[S_TH + i] + dt * S[S_RTH + i]
                S[S_TH + i] = _clip(v, P[A_TH_MIN + i], P[A_TH_MAX + i])
            if P[A_FRIC] != 0.0:
                for i in range(2):
                    v = S[S_Z1 + i] + dt * S[S_RZ1 + i]
                    S[S_Z1 + i] = _clip(v, P[A_ZMIN], P[A_ZMAX])
            if P[A_D1N_ON] != 0.0 or P[A_D2N_ON] != 0.0:
                for i in range(2):
                    bound = P[A_D1N_MAX + i]
                    v = S[S_D1N + i] + dt * S[S_RD1N + i]
                    S[S_D1N + i] = -bound if v < -bound else bound if v > bound else v
    if R[R_KIND] != R_PYTHON:
        rq, rdq, rddq, rdddq = reference_sample(t, R)
    th1 = S[S_TH]
    th2 = S[S_TH + 1]
    th3 = S[S_TH + 2]
    th4 = S[S_TH + 3]
    th5 = S[S_TH + 4]
    th6 = S[S_TH + 5]
    z1 = S[S_Z1]
    z2 = S[S_Z2]
    k1 = P[A_K1]
    k2 = P[A_K2]

    # Step 1, eq. (31): e1, alpha1, e2 and the known rates of alpha1.
    e1 = x1 - rq
    alpha1 = rdq - k1 * e1
    e2 = x2 - alpha1
    alpha1_dot = rddq - k1 * (x2 - rdq)
    alpha1_ddot = rdddq - k1 * (acc - rddq)

    # f1..f5 of eq. (20) through D = A1 dx_p/dq; N(x2) of eq. (8) and its slope.
    lever, lever_slope, v1, v2 = geometry(x1, P)
    S[S_LEVER] = lever
    a1 = P[A_A1]
    inv = 1.0 / (a1 * lever)
    n, n_slope = friction_n_and_derivative(x2, P)
    f3 = inv
    f4 = n * inv
    f5 = x2 * inv

    # The adaptation's error: e2 less the command filter's share (xi2, valve-aware law).
    e2a = e2 - S[S_XI2]

    # Dual observer (27) with learning functions (45), plus sign on eta_2 (erratum 1).
    if P[A_FRIC] != 0.0:
        eta1 = x2 - n * z1 - P[A_GAMMA1] * f3 * e2a
        eta2 = x2 - n * z2 + P[A_GAMMA2] * f4 * e2a
        z1_dot = project_rate(z1, eta1, P[A_ZMIN], P[A_ZMAX])
        z2_dot = project_rate(z2, eta2, P[A_ZMIN], P[A_ZMAX])
    else:
        z1_dot = 0.0
        z2_dot = 0.0

    # theta_1..3 adapt on tau = phi2 e2, phi2 of eq. (35); eq. (25).
    g = A_GAM
    lo = A_TH_MIN
    hi = A_TH_MAX
    th1_dot = project_rate(th1, P[g] * (-z1 * f3) * e2a, P[lo], P[hi])
    th2_dot = project_rate(th2, P[g + 1] * (z2 * f4) * e2a, P[lo + 1], P[hi + 1])
    th3_dot = project_rate(th3, P[g + 2] * (-f5) * e2a, P[lo + 2], P[hi + 2])

    # alpha_2 of eq. (33) as G / D - k2 e2 with G = J alpha1_dot + m g L4 cos + friction model.
    phi = x1 + P[A_B0]
    J = P[A_J]
    mgl = P[A_MGL]
    big_g = (J * alpha1_dot + mgl * math.cos(phi)
             + th1 * z1 - th2 * n * z2 + th3 * x2)
    alpha2 = big_g * inv - k2 * e2
    # alpha_2_dot exactly along the known flow (reading note 7): chain rule.
    big_g_dot = (J * alpha1_ddot - mgl * math.sin(phi) * x2
                 + th1_dot * z1 + th1 * z1_dot
                 - th2_dot * n * z2 - th2 * n_slope * acc * z2
                 - th2 * n * z2_dot
                 + th3_dot * x2 + th3 * acc)
    d_dot = a1 * lever_slope * x2
    alpha2_dot = (big_g_dot - big_g * d_dot * inv) * inv - k2 * (acc - alpha1_dot)
    if P[A_ROBUST] != 0.0:
        # alpha_2s2 of eq. (36); its rate by a central difference along the same flow.
        alpha2 += alpha2_robust(x1, x2, z1, z2, e2, P)
        h = 1e-6
        e2_dot = acc - alpha1_dot
        fwd = alpha2_robust(x1 + h * x2, x2 + h * acc, z1 + h * z1_dot, z2 + h * z2_dot,
                            e2 + h * e2_dot, P)
        bwd = alpha2_robust(x1 - h * x2, x2 - h * acc, z1 - h * z1_dot, z2 - h * z2_dot,
                            e2 - h * e2_dot, P)
        alpha2_dot += (fwd - bwd) / (2.0 * h)
    ac = P[A_AC]
    d1n_on = P[A_D1N_ON] != 0.0
    if d1n_on and S[S_DSTARTED] == 0.0:
        # A bumpless start: D1n_hat(0) makes e3(0) = 0 (within its box).
        bound = P[A_D1N_MAX]
        S[S_D1N] = _pymax(-bound, _pymin(bound, alpha2 - (p1 - ac * p2)))
    S[S_DSTARTED] = 1.0
    d1n = S[S_D1N]
    d2n = S[S_D2N]
    if d1n_on:
        # Beyond the paper: alpha_2 less the adapted lumped disturbance of eq. (34).
        d1n_dot = project_rate(d1n, P[A_GD1N] * e2, -P[A_D1N_MAX], P[A_D1N_MAX])
        alpha2 -= d1n
        alpha2_dot -= d1n_dot
    else:
        d1n_dot = 0.0

    # Step 2: e3 = P_L - alpha_2 and the law (39), solved in its own spool region.
    e3 = (p1 - ac * p2) - alpha2
    e3a = e3 - S[S_XI3]
    if P[A_D2N_ON] != 0.0:
        # Beyond the paper: less the adapted lumped disturbance of eq. (40).
        d2n_dot = project_rate(d2n, P[A_GD2N] * e3, -P[A_D2N_MAX], P[A_D2N_MAX])
        u_unsat, model, side = solve_input(x1, x2, p1, p2, alpha2_dot - d2n, e3, lever, v1, v2,
                                           th4, th5, th6, P)
    else:
        d2n_dot = 0.0
        u_unsat, model, side = solve_input(x1, x2, p1, p2, alpha2_dot, e3, lever, v1, v2,
                                           th4, th5, th6, P)
    u_max = P[A_UMAX]
    u = _pymax(-u_max, _pymin(u_max, u_unsat))
    saturated = u != u_unsat
    if saturated:                        # clipped on the side the target lies on
        model = side
    _store_model(S, int(S_MODEL), model)          # int(), bool(): not literals (one compile each)
    _store_model(S, int(S_SIDE), side)
    S[S_HAS_MODEL] = 1.0
    f6 = model[M_F6]
    th4min = P[A_TH_MIN + 3]
    if f6 > 0.0:
        u_a = model[M_F6_UA] / f6
        u_s = model[M_US] / (th4min * f6)
    else:
        u_a = 0.0
        u_s = 0.0

    # theta_4..6 adapt on tau = phi3 e3, phi3 of eq. (41).
    th4_dot = project_rate(th4, P[g + 3] * model[M_F6_UA] * e3a, P[lo + 3], P[hi + 3])
    th5_dot = project_rate(th5, P[g + 4] * model[M_F7] * e3a, P[lo + 4], P[hi + 4])
    th6_dot = project_rate(th6, P[g + 5] * (-model[M_F8]) * e3a, P[lo + 5], P[hi + 5])
    S[S_RTH] = th1_dot
    S[S_RTH + 1] = th2_dot
    S[S_RTH + 2] = th3_dot
    S[S_RTH + 3] = th4_dot
    S[S_RTH + 4] = th5_dot
    S[S_RTH + 5] = th6_dot
    S[S_RZ1] = z1_dot
    S[S_RZ2] = z2_dot
    S[S_RD1N] = d1n_dot
    S[S_RD2N] = d2n_dot

    O[O_T] = t
    O[O_QD] = rq
    O[O_E1] = e1
    O[O_E2] = e2
    O[O_E3] = e3
    O[O_ALPHA2] = alpha2
    O[O_ALPHA2_DOT] = alpha2_dot
    for i in range(6):
        O[O_TH + i] = S[S_TH + i]
    O[O_Z1] = z1
    O[O_Z2] = z2
    O[O_UA] = u_a
    O[O_US] = u_s
    O[O_UUNSAT] = u_unsat
    O[O_U] = u
    O[O_SAT] = 1.0 if saturated else 0.0
    O[O_REGION] = model[M_REGION]
    O[O_D1N] = d1n
    O[O_D2N] = d2n
    return OK, u, saturated, u_unsat


# --------------------------------------------------------------------------- the valve-aware law


@compiled
def chamber_rates(lever, v1, v2, dq, p1, p2, x_v, th4, th5, th6, ki, kq, seps, P):
    """(P1', P2') of (O1) in Pa/s at the arm's geometry (lever, V1, V2) and rate ``dq``, the
    spool at ``x_v``, with theta_4..6 (:meth:`controller.pressure_observer.ChamberModel.rates`).
    ``P`` gives A1, A2, Ps, Pr and 2.0; ``ki``, ``kq``, ``seps``: k_i, k_q and +-eps."""
    ps = P[A_PS]
    pr = P[A_PR]
    s_pos = 1.0 if x_v + seps >= 0.0 else 0.0
    s_neg = 1.0 if -x_v + seps >= 0.0 else 0.0
    r1 = signed_sqrt(ps - p1)
    r2 = signed_sqrt(p1 - pr)
    r3 = signed_sqrt(p2 - pr)
    r4 = signed_sqrt(ps - p2)
    w1 = r1 * s_pos + r2 * s_neg
    w2 = kq * seps * (r1 * s_pos - r2 * s_neg)
    w3 = r3 * s_pos + r4 * s_neg
    w4 = kq * seps * (r3 * s_pos - r4 * s_neg)
    spool = th4 / ki * x_v
    motion = th5 * lever * dq
    leak = th6 * (p1 - p2)
    return ((spool * w1 + th5 * w2 - motion * P[A_A1] - leak) / v1,
            (-spool * w3 - th5 * w4 + motion * P[A_A2] + leak) / v2)


#: The pressure observer's state (:class:`controller.pressure_observer.PressureObserver`).
(OB_P1, OB_P2, OB_D1, OB_D2, OB_STARTED, OB_COUNT) = range(6)
#: The most control periods the pressure observer's prediction sub-steps over one gap.
OB_MAX_GAP_PERIODS = 1000


@compiled
def pressure_observer_update(dt, q, dq, x_v0, x_v1, p1_meas, p2_meas, th4, th5, th6, ki, kq, seps,
                             substeps, period, l1, l2, P, OB):
    """The pressure observer over ``dt`` (predict by (O1) with the extended states, ``substeps``
    Euler steps a control ``period``, round(dt / period) periods (at least one, at most
    :data:`OB_MAX_GAP_PERIODS`), the spool from ``x_v0`` to ``x_v1``; correct by the measured
    pressures with the fixed gains l1, l2): (P1_hat, P2_hat)
    (:meth:`controller.pressure_observer.PressureObserver.update`). One Euler step over a gap
    of 60-80 ms (a starved real-time loop) took P1_hat past 1.5 Ps while the chamber sat at Ps."""
    if OB[OB_STARTED] == 0.0:
        OB[OB_P1] = p1_meas
        OB[OB_P2] = p2_meas
        OB[OB_STARTED] = 1.0
        return p1_meas, p2_meas
    p1 = OB[OB_P1]
    p2 = OB[OB_P2]
    d1 = OB[OB_D1]
    d2 = OB[OB_D2]
    if dt > 0.0:
        periods = (_round_half_even(dt / period) if dt < OB_MAX_GAP_PERIODS * period
                   else OB_MAX_GAP_PERIODS)
        n = substeps * _pymax(periods, 1)
        h = dt / n
        lever, _slope, v1, v2 = geometry(q, P)
        for j in range(n):
            x_v = x_v0 + (x_v1 - x_v0) * (j + 0.5) / n
            r1, r2 = chamber_rates(lever, v1, v2, dq, p1, p2, x_v, th4, th5, th6, ki, kq, seps, P)
            p1 += h * (r1 + d1)
            p2 += h * (r2 + d2)
        e1 = p1_meas - p1
        e2 = p2_meas - p2
        p1 += l1 * e1
        p2 += l1 * e2
        d1 += l2 * e1
        d2 += l2 * e2
    OB[OB_P1] = p1
    OB[OB_P2] = p2
    OB[OB_D1] = d1
    OB[OB_D2] = d2
    return p1, p2


@compiled
def predict(q, dq, acc, p1, p2, path_x, inertia, ki, kq, seps, P, S):
    """The law's input d periods ahead (VA5): (q, dq, ddq, P1, P2) advanced over the delay on
    the spool's path ``path_x`` (x_v at t(k), ..., t(k + d)), the chambers by (O1) with
    theta_hat and D2n_hat, the arm by its rate and acceleration (jerk from the pressures' rates).
    The arm's geometry is held at q's over the delay (it moves 1e-5 rad)."""
    th4 = S[S_TH + 3]
    th5 = S[S_TH + 4]
    th6 = S[S_TH + 5]
    d2n = S[S_D2N]
    lever, _slope, v1, v2 = geometry(q, P)
    jerk_per_pa = lever / inertia
    a1 = P[A_A1]
    a2 = P[A_A2]
    n = int(P[A_SUBSTEPS])
    h = P[A_PERIOD] / n
    for k in range(int(P[A_DELAY])):
        x0 = path_x[k]
        x1 = path_x[k + 1]
        for j in range(n):
            x_v = x0 + (x1 - x0) * (j + 0.5) / n
            r1, r2 = chamber_rates(lever, v1, v2, dq, p1, p2, x_v, th4, th5, th6, ki, kq, seps, P)
            r1 += d2n                              # the load pressure's share is P1's
            jerk = jerk_per_pa * (a1 * r1 - a2 * r2)
            q += h * dq + 0.5 * h * h * acc
            dq += h * acc
            acc += h * jerk
            p1 += h * r1
            p2 += h * r2
    return q, dq, acc, p1, p2


@compiled
def advance_xi(filter_error_m, P, S):
    """The compensated errors xi of (VA4) over one period (explicit Euler), at the lever where
    the law was and theta4_hat f6 of the region its input lies in."""
    xi1 = S[S_XI1]
    xi2 = S[S_XI2]
    xi3 = S[S_XI3]
    f1 = P[A_J] / (P[A_A1] * S[S_LEVER])
    h = P[A_PERIOD]
    slope = S[S_MODEL + M_SLOPE] if S[S_HAS_MODEL] != 0.0 else 0.0
    dxi1 = -P[A_K1] * xi1 + xi2
    dxi2 = (-P[A_K2] * xi2 + xi3) / f1
    dxi3 = (-P[A_K3C] * S[S_TH + 3] * xi3 + slope / P[A_KI] * filter_error_m)
    S[S_XI1] = xi1 + h * dxi1
    S[S_XI2] = xi2 + h * dxi2
    S[S_XI3] = xi3 + h * dxi3


# --------------------------------------------------------------------------- the spool (S1) and the command filter

#: The spool observer's array (:class:`controller.valve.SpoolObserver`): its constants, its
#: state, then the commands in flight, oldest first (SP_QUEUE on, SP_QLEN of them).
(SP_P11, SP_P12, SP_P21, SP_P22, SP_G1, SP_G2, SP_KI, SP_LBIAS, SP_DELAY, SP_OMEGA, SP_ZETA,
 SP_CAPACITY, SP_X, SP_V, SP_BIAS, SP_ACTING, SP_MEASURED, SP_QLEN, SP_QUEUE) = range(19)

#: The command filter's array (:class:`controller.valve.CommandFilter`).
(CF_P11, CF_P12, CF_P21, CF_P22, CF_G1, CF_G2, CF_PERIOD, CF_STROKE, CF_RATE, CF_STARTED,
 CF_X, CF_V, CF_COUNT) = range(13)


@compiled
def spool_step(x, v, u, SP):
    """(S1) over one period with ``u`` held: s(k + 1) = Phi s(k) + Gamma k_i u."""
    c = SP[SP_KI] * u
    return (SP[SP_P11] * x + SP[SP_P12] * v + SP[SP_G1] * c,
            SP[SP_P21] * x + SP[SP_P22] * v + SP[SP_G2] * c)


@compiled
def spool_advance(SP, periods):
    """Over the ``periods`` that ended, each under the command that acted over it (out of the
    queue; a period without a new command in flight holds the last one)."""
    for _ in range(periods):
        n = int(SP[SP_QLEN])
        if n > SP[SP_DELAY]:                      # the oldest command came due
            SP[SP_ACTING] = SP[SP_QUEUE]
            for i in range(n - 1):
                SP[SP_QUEUE + i] = SP[SP_QUEUE + i + 1]
            SP[SP_QLEN] = n - 1
        SP[SP_X], SP[SP_V] = spool_step(SP[SP_X], SP[SP_V], SP[SP_ACTING], SP)


@compiled
def spool_correct(SP, x_v_m):
    """Take a measured spool position (NaN: none; the model goes on alone)."""
    if not math.isfinite(x_v_m) or SP[SP_LBIAS] <= 0.0:
        SP[SP_MEASURED] = 0.0
        return
    SP[SP_BIAS] += SP[SP_LBIAS] * (x_v_m - SP[SP_X] - SP[SP_BIAS])
    SP[SP_MEASURED] = 1.0


@compiled
def spool_predicted(SP, path_x, path_v):
    """(x_v, x_v') at t(k), ..., t(k + d) into ``path_x``, ``path_v``: the commands in flight
    played out (the last one held where fewer than d are in flight)."""
    x = SP[SP_X]
    v = SP[SP_V]
    bias = SP[SP_BIAS]
    path_x[0] = x + bias
    path_v[0] = v
    u = SP[SP_ACTING]
    n = int(SP[SP_QLEN])
    for i in range(int(SP[SP_DELAY])):
        if i < n:
            u = SP[SP_QUEUE + i]
        x, v = spool_step(x, v, u, SP)
        path_x[i + 1] = x + bias
        path_v[i + 1] = v


@compiled
def spool_push(SP, u_v):
    """Queue the command just sent; False (nothing queued) when the queue is full."""
    n = int(SP[SP_QLEN])
    if n >= SP[SP_CAPACITY]:
        return False
    SP[SP_QUEUE + n] = u_v
    SP[SP_QLEN] = n + 1
    return True


@compiled
def command_filter_update(CF, x_vd_m):
    """The command filter one period toward ``x_vd_m``: (x_c, x_c', x_c''), x_c'' the mean
    acceleration over the period (:meth:`controller.valve.CommandFilter.update`)."""
    lim = CF[CF_STROKE]
    r = lim if x_vd_m > lim else -lim if x_vd_m < -lim else x_vd_m
    if CF[CF_STARTED] == 0.0:
        CF[CF_STARTED] = 1.0
        CF[CF_X] = r
        CF[CF_V] = 0.0
        return r, 0.0, 0.0
    x = CF[CF_X]
    v0 = CF[CF_V]
    x, v = (CF[CF_P11] * x + CF[CF_P12] * v0 + CF[CF_G1] * r,
            CF[CF_P21] * x + CF[CF_P22] * v0 + CF[CF_G2] * r)
    rate = CF[CF_RATE]
    v = rate if v > rate else -rate if v < -rate else v
    CF[CF_X] = x
    CF[CF_V] = v
    return x, v, (v - v0) / CF[CF_PERIOD]


@compiled
def spool_command(x, v, a, omega, zeta, ki, x_pred_m, v_pred_m_s, feedback, lead_s):
    """The command u (V) that makes the spool of (S1) follow x_c, its inverse
    (:func:`controller.valve.spool_command`)."""
    w = omega
    z = zeta
    if lead_s != 0.0:
        x, v = x + lead_s * (v + 0.5 * lead_s * a), v + lead_s * a
    c = x + 2.0 * z / w * v + a / (w * w)
    if feedback != 0.0:
        c += feedback * ((x - x_pred_m) + 2.0 * z / w * (v - v_pred_m_s))
    return c / ki


# --------------------------------------------------------------------------- the valve-aware step

#: What the valve-aware step returns besides the law's codes: the last command held.
HOLD = 10
#: ... the spool's command queue is full (a step that failed again and again; never in a run).
QUEUE_FULL = 11

#: The valve-aware step's own outputs (its array VA_*): the prediction (t and the state), the
#: spool law's terms.
(V_T, V_Q, V_DQ, V_ACC, V_P1, V_P2, V_XV, V_QD, V_UUNSAT, V_U, V_SAT, V_XVD, V_XC, V_XVHAT,
 V_COUNT) = range(15)


@compiled
def valve_aware_step(advance, t, t_law, q, dq, acc, p1, p2, x_v_m, rq, rdq, rddq, rdddq,
                     q_d_now, invert, feedback, chamber_ki, chamber_kq, chamber_seps,
                     P, S, O, SP, CF, path_x, path_v, V, R):
    """One period of the valve-aware law on a checked measurement, after the sample's time was
    taken (``advance`` periods of the spool since the last sample, 0 at the first): observe
    (VA6), predict (VA5) to ``t_law`` = t + d T, the law (39) there with the reference sample
    (rq..rdddq, and x_1d(t) = ``q_d_now``; or the reference of ``R``), Step 2' (VA1), the command filter (VA2), the spool loop (VA3), the compensated
    errors (VA4). Returns (code, u, saturated); the rest lands in ``V`` (indices V_*)."""
    if advance > 0:
        spool_advance(SP, advance)
    spool_correct(SP, x_v_m)
    x_v_now = SP[SP_X] + SP[SP_BIAS]
    spool_predicted(SP, path_x, path_v)
    d = int(P[A_DELAY])
    if d > 0:
        q, dq, acc, p1, p2 = predict(q, dq, acc, p1, p2, path_x, P[A_J], chamber_ki, chamber_kq,
                                     chamber_seps, P, S)
    V[V_T] = t_law
    V[V_Q] = q
    V[V_DQ] = dq
    V[V_ACC] = acc
    V[V_P1] = p1
    V[V_P2] = p2
    V[V_XV] = path_x[d]
    code, _u, law_saturated, u39 = arc_law(t_law, q, dq, acc, p1, p2, rq, rdq, rddq, rdddq,
                                            bool(False), P, S, O, R)
    if code != OK:
        return code, 0.0, False
    # Step 2' (VA1) and the command filter (VA2).
    u_max = P[A_UMAX]
    ki = P[A_KI]
    x_vd = ki * (u_max if u39 > u_max else -u_max if u39 < -u_max else u39)
    x_c, v_c, a_c = command_filter_update(CF, x_vd)
    # Step 3 (VA3): the spool loop, where the command will act.
    if invert:
        u_unsat = spool_command(x_c, v_c, a_c, SP[SP_OMEGA], SP[SP_ZETA], SP[SP_KI], path_x[d],
                                path_v[d], feedback, 0.5 * P[A_PERIOD])
    else:
        u_unsat = x_vd / ki
    u = u_max if u_unsat > u_max else -u_max if u_unsat < -u_max else u_unsat
    saturated = law_saturated or u != u_unsat
    # Compensated errors (VA4), one period on.
    advance_xi(x_c - x_vd, P, S)
    if not spool_push(SP, u):
        return QUEUE_FULL, 0.0, False
    V[V_QD] = q_d_now if R[R_KIND] == R_PYTHON else reference_sample(t, R)[0]
    V[V_UUNSAT] = u_unsat
    V[V_U] = u
    V[V_SAT] = 1.0 if saturated else 0.0
    V[V_XVD] = x_vd
    V[V_XC] = x_c
    V[V_XVHAT] = x_v_now
    return OK, u, saturated


# --------------------------------------------------------------------------- the PID baseline

#: The PID's gains (G_*), its state (I_*) and its signals (the fields of
#: :class:`controller.pid.PidSignals`, in their order: Q_*).
(G_KP, G_KI, G_KD, G_KFF, G_ILIM, G_UMAX, G_COUNT) = range(7)
(I_INTEGRAL, I_TPREV, I_HAS_T, I_EPREV, I_SATSIGN, I_COUNT) = range(6)
(Q_T, Q_QD, Q_E, Q_P, Q_I, Q_D, Q_FF, Q_UUNSAT, Q_U, Q_SAT, Q_COUNT) = range(11)


@compiled
def pid_step(t, q, dq, rq, rdq, G, I, Q, R):
    """One period of the PID (:meth:`controller.pid.PidController.step`) at ``t`` with the
    reference sample (rq, rdq; or the reference of ``R``): trapezoidal integration frozen while
    saturated in the error's direction, the integrator clamped. Returns (code, u, saturated)."""
    if not (math.isfinite(q) and math.isfinite(dq)):
        return NOT_FINITE, 0.0, False
    if R[R_KIND] != R_PYTHON:
        rq, rdq, _ddq, _dddq = reference_sample(t, R)
    e = rq - q
    if I[I_HAS_T] != 0.0:
        dt = t - I[I_TPREV]
        if dt < 0.0:
            return TIME_BACKWARDS, 0.0, False
        # Trapezoidal integration, frozen while saturated in the error's direction.
        increment = 0.5 * (e + I[I_EPREV]) * dt
        if not (I[I_SATSIGN] != 0.0 and increment * I[I_SATSIGN] > 0.0):
            I[I_INTEGRAL] += increment
    I[I_TPREV] = t
    I[I_HAS_T] = 1.0
    I[I_EPREV] = e
    ki = G[G_KI]
    i_term = ki * I[I_INTEGRAL]
    if abs(i_term) > G[G_ILIM] and ki > 0.0:
        i_term = math.copysign(G[G_ILIM], i_term)
        I[I_INTEGRAL] = i_term / ki
    p_term = G[G_KP] * e
    d_term = G[G_KD] * (rdq - dq)
    ff_term = G[G_KFF] * rdq
    u_unsat = p_term + i_term + d_term + ff_term
    u_max = G[G_UMAX]
    u = _pymax(-u_max, _pymin(u_max, u_unsat))
    saturated = u != u_unsat
    I[I_SATSIGN] = math.copysign(1.0, u_unsat) if saturated else 0.0
    Q[Q_T] = t
    Q[Q_QD] = rq
    Q[Q_E] = e
    Q[Q_P] = p_term
    Q[Q_I] = i_term
    Q[Q_D] = d_term
    Q[Q_FF] = ff_term
    Q[Q_UUNSAT] = u_unsat
    Q[Q_U] = u
    Q[Q_SAT] = 1.0 if saturated else 0.0
    return OK, u, saturated


# --------------------------------------------------------------------------- the estimator (issue 10)

#: The Kalman filter's and the ESO's parameters (:class:`controller.estimation.KalmanEstimator`).
(EP_KQ, EP_KV, EP_KR, EP_PLO, EP_PHI, EP_PS, EP_MAXRATE, EP_JUMP, EP_MODEL, EP_ADAPTIVE,
 EP_MODEL_INPUT, EP_DDQ_MODEL, EP_TH1, EP_TH2, EP_TH3, EP_A1, EP_A2, EP_MGL, EP_B0, EP_INVJ,
 EP_FS, EP_FC, EP_C1, EP_C2, EP_C3, EP_NRAD, EP_G1, EP_G3,
 EP_PO, EP_SPOOL, EP_KI, EP_PERIOD, EP_OL1, EP_OL2, EP_OSUB, EP_OKI, EP_OKQ, EP_OSEPS, EP_HAS_LAW,
 EP_TH04, EP_TH05, EP_TH06, EP_COUNT) = range(43)
#: Its state, and what the last update gave (ES_OUT_* the law's Measurement, ES_SIG_* the signals).
(ES_HAS_T, ES_TPREV, ES_QRAW, ES_Q, ES_V, ES_ACC, ES_R, ES_APREV, ES_ZB, ES_INNOV, ES_XVPREV,
 ES_OUT_DQ, ES_OUT_DDQ, ES_OUT_P1, ES_OUT_P2, ES_OUT_PS, ES_SIG_DDQ, ES_SIG_A, ES_DQ_FILL, ES_DDQ_FILL,
 ES_ERR_A, ES_ERR_B, ES_ERR_C, ES_COUNT) = range(24)
#: What the estimator's kernel returns: 0, or what was wrong (the class words it).
(EST_OK, EST_Q_NOT_FINITE, EST_P_NOT_FINITE, EST_P_OUT, EST_T_NOT_FINITE, EST_T_BACKWARDS, EST_JUMP,
 EST_QUEUE_FULL) = range(8)


@compiled
def _friction_n_est(x2, EP):
    """N(x2) of eq. (8) with its series at x2 -> 0 (:func:`controller.model.friction_n`)."""
    if abs(x2) < EP[EP_NRAD]:
        g1 = EP[EP_G1]
        return 1.0 / g1 - EP[EP_G3] * x2 * x2 / (g1 * g1)
    return x2 / ((EP[EP_FS] - EP[EP_FC]) * (math.tanh(EP[EP_C1] * x2) - math.tanh(EP[EP_C2] * x2))
                 + EP[EP_FC] * math.tanh(EP[EP_C3] * x2))


@compiled
def _model_acceleration(q, dq, n, p1, p2, th1, th2, th3, z1, z2, EP, CP):
    """ddq of eq. (5) from the pressures (controller.estimation.AccelerationModel)."""
    lever = geometry(q, CP)[0]
    friction = th1 * z1 - th2 * n * z2 + th3 * dq
    return (lever * (p1 * EP[EP_A1] - p2 * EP[EP_A2]) - EP[EP_MGL] * math.cos(q + EP[EP_B0])
            - friction) * EP[EP_INVJ]


@compiled
def _model_at(q, dq, n, p1, p2, EP, ES, CP, LS):
    if EP[EP_ADAPTIVE] != 0.0:
        return _model_acceleration(q, dq, n, p1, p2, LS[S_TH], LS[S_TH + 1], LS[S_TH + 2], LS[S_Z1],
                                   LS[S_Z2], EP, CP)
    z = ES[ES_ZB]
    return _model_acceleration(q, dq, n, p1, p2, EP[EP_TH1], EP[EP_TH2], EP[EP_TH3], z, z, EP, CP)


@compiled
def _round_half_even(x):
    """Python's round(x) of a float, as an int."""
    r = math.floor(x)
    d = x - r
    if d > 0.5 or (d == 0.5 and r % 2.0 != 0.0):
        r += 1.0
    return int(r)


@compiled
def estimator_update(t, q, dq_meas, ddq_meas, p1, p2, ps, x_v, u_prev, EP, ES, CP, OB, SP, LS):
    """One sample of the fixed-gain Kalman filter (or the ESO, its structure with placed poles)
    on x = [q, dq, r], r the residual of the model acceleration of eq. (5)
    (:meth:`controller.estimation.KalmanEstimator.update`): the checks, the pressure observer
    (O1) on its spool model, the LuGre bristle observer of eq. (7) for the nominal model, the
    predict-correct over the elapsed time; the law's Measurement in ES_OUT_*. Returns 0 or an
    ``EST_*`` code (its numbers in ES_ERR_*). ``LS``: the law's state (theta_hat, z_hat)."""
    if not math.isfinite(q):
        return EST_Q_NOT_FINITE
    if not (math.isfinite(p1) and math.isfinite(p2)):
        return EST_P_NOT_FINITE
    lo = EP[EP_PLO]
    hi = EP[EP_PHI]
    if not (lo <= p1 <= hi and lo <= p2 <= hi):
        return EST_P_OUT
    first = ES[ES_HAS_T] == 0.0
    dt = 0.0
    if first:
        if not math.isfinite(t):
            return EST_T_NOT_FINITE
    else:
        dt = t - ES[ES_TPREV]
        if not dt >= 0.0:
            ES[ES_ERR_A] = t
            return EST_T_BACKWARDS
        jump = abs(q - ES[ES_QRAW])
        limit = EP[EP_MAXRATE] * dt + EP[EP_JUMP]
        if jump > limit:
            ES[ES_ERR_A] = jump
            ES[ES_ERR_B] = dt
            ES[ES_ERR_C] = limit
            return EST_JUMP
    p1_raw = p1
    p2_raw = p2
    if EP[EP_PO] != 0.0:                       # the pressure observer (O1)
        if EP[EP_SPOOL] != 0.0:
            x0 = SP[SP_X] + SP[SP_BIAS]
            if not first and dt > 0.0:
                if not spool_push(SP, u_prev):
                    return EST_QUEUE_FULL
                periods = _round_half_even(dt / EP[EP_PERIOD])
                spool_advance(SP, periods if periods > 1 else 1)
            x1 = SP[SP_X] + SP[SP_BIAS]
        else:
            x0 = EP[EP_KI] * u_prev
            x1 = x0
        if math.isfinite(x_v):
            x_prev = ES[ES_XVPREV]
            x0 = x_prev if math.isfinite(x_prev) else x_v
            x1 = x_v
        ES[ES_XVPREV] = x_v
        if EP[EP_HAS_LAW] != 0.0:
            th4 = LS[S_TH + 3]
            th5 = LS[S_TH + 4]
            th6 = LS[S_TH + 5]
        else:
            th4 = EP[EP_TH04]
            th5 = EP[EP_TH05]
            th6 = EP[EP_TH06]
        p1, p2 = pressure_observer_update(dt, ES[ES_Q], ES[ES_V], x0, x1, p1_raw, p2_raw, th4, th5, th6,
                                          EP[EP_OKI], EP[EP_OKQ], EP[EP_OSEPS], int(EP[EP_OSUB]),
                                          EP[EP_PERIOD], EP[EP_OL1], EP[EP_OL2], CP, OB)
    model = EP[EP_MODEL] != 0.0
    model_input = EP[EP_MODEL_INPUT] != 0.0
    if first:                                   # the first sample: start at rest
        a_now = (_model_at(q, 0.0, _friction_n_est(0.0, EP), p1, p2, EP, ES, CP, LS) if model
                 else math.nan)
        a = a_now if model and model_input else 0.0
        ES[ES_Q] = q
        ES[ES_V] = 0.0
        ES[ES_R] = -a
        ES[ES_ACC] = 0.0
    elif dt > 0.0:
        if model:
            v_prev = ES[ES_V]
            n = _friction_n_est(v_prev, EP)
            if EP[EP_ADAPTIVE] == 0.0:          # LuGre bristle observer, eq. (7), Euler
                z = ES[ES_ZB]
                ES[ES_ZB] = z + dt * (v_prev - n * z)
            a_now = _model_at(q, v_prev + dt * ES[ES_ACC], n, p1, p2, EP, ES, CP, LS)
        else:
            a_now = math.nan
        if model_input and model:
            a_prev = ES[ES_APREV]
            a_in = a_now
        else:
            a_prev = 0.0
            a_in = 0.0
        r = ES[ES_R]
        qp = ES[ES_Q] + dt * ES[ES_V] + dt * dt * (a_prev / 3.0 + a_in / 6.0 + 0.5 * r)
        vp = ES[ES_V] + dt * (0.5 * (a_prev + a_in) + r)
        e = q - qp
        ES[ES_Q] = qp + EP[EP_KQ] * e
        ES[ES_V] = vp + EP[EP_KV] * e
        r = r + EP[EP_KR] * e
        ES[ES_R] = r
        ES[ES_ACC] = a_in + r
        ES[ES_INNOV] = e
    else:                                       # the same instant again: nothing new
        a_now = ES[ES_APREV]
    ES[ES_HAS_T] = 1.0
    ES[ES_TPREV] = t
    ES[ES_QRAW] = q
    ES[ES_APREV] = a_now
    dq_hat = ES[ES_V]
    ddq_hat = a_now if EP[EP_DDQ_MODEL] != 0.0 else ES[ES_ACC]
    dq_fill = not math.isfinite(dq_meas)
    ddq_fill = not math.isfinite(ddq_meas)
    ES[ES_OUT_DQ] = dq_hat if dq_fill else dq_meas
    ES[ES_OUT_DDQ] = ddq_hat if ddq_fill else ddq_meas
    ES[ES_OUT_P1] = p1
    ES[ES_OUT_P2] = p2
    ES[ES_OUT_PS] = ps if math.isfinite(ps) else EP[EP_PS]
    ES[ES_SIG_DDQ] = ddq_hat
    ES[ES_SIG_A] = a_now
    ES[ES_DQ_FILL] = 1.0 if dq_fill else 0.0
    ES[ES_DDQ_FILL] = 1.0 if ddq_fill else 0.0
    return EST_OK


# --------------------------------------------------------------------------- the packed steps
#
# A numba call costs per argument (on the 2-core host, ~0.19 us a call, ~0.07 us each array and
# ~0.02 us each float more: typing and unboxing), more than the law's arithmetic. Each class
# therefore keeps its arrays as views into one backing array (:func:`pack_arrays`; the indices
# below say where each lies) and steps through one of these wrappers, which slice the backing
# and call the kernels above as they are: the same arithmetic, bit for bit, fewer arguments.
# Each also hands back the command as a pair and the terms of the law as a tuple in the order
# of the class's signals (the class names them on a read), so no Python indexes an array.

#: The packed steps' own code: refused with nothing changed (the class takes its Python path,
#: which raises as it always did). :data:`HOLD`: the valve-aware law's repeated instant.
REDO = 20

#: The PID's backing array (:class:`controller.pid.PidController`): G_*, I_*, Q_*, R_*.
PB_G = 0
PB_I = PB_G + G_COUNT
PB_Q = PB_I + I_COUNT
PB_R = PB_Q + Q_COUNT
PB_COUNT = PB_R + R_COUNT
#: The ARC's (:class:`controller.arc.AdaptiveRobustController`): A_*, S_*, O_*, R_*; the
#: valve-aware law's (:class:`controller.valve_aware.ValveAwareArc`) goes on with V_*, the
#: command filter's CF_*, its constants (VC_*), the spool's path (x then x', d + 1 each) and
#: the spool observer's array to the end.
AB_P = 0
AB_S = AB_P + A_COUNT
AB_O = AB_S + S_COUNT
AB_R = AB_O + O_COUNT
AB_COUNT = AB_R + R_COUNT
VB_V = AB_COUNT
VB_CF = VB_V + V_COUNT
VB_C = VB_CF + CF_COUNT
(VC_INVERT, VC_FEEDBACK, VC_KI, VC_KQ, VC_SEPS, VC_COUNT) = range(6)
VB_PATH = VB_C + VC_COUNT
#: The Kalman filter's (:class:`controller.estimation.KalmanEstimator`): EP_*, ES_*, the
#: chamber parameters (A_*), the pressure observer's OB_* and its spool model's array to the end.
EB_EP = 0
EB_ES = EB_EP + EP_COUNT
EB_CP = EB_ES + ES_COUNT
EB_OB = EB_CP + A_COUNT
EB_SP = EB_OB + OB_COUNT


def pack_arrays(views, size: int | None = None) -> np.ndarray:
    """One backing array holding the arrays at ``views`` ((owner, attribute) pairs) in order,
    each attribute then bound to its slice of it (a view: what a kernel writes through the
    backing, the attribute shows, and the other way round). ``size``: the length the layout
    expects.

    Raises:
        ValueError: the arrays do not add up to ``size``.
    """
    arrays = [getattr(owner, name) for owner, name in views]
    B = np.concatenate(arrays).astype(np.float64, copy=False)
    if size is not None and B.size != size:
        raise ValueError(f"packed arrays hold {B.size} values, the layout {size}")
    at = 0
    for (owner, name), a in zip(views, arrays):
        setattr(owner, name, B[at:at + a.size])
        at += a.size
    return B


def refill(owner, name: str, values) -> None:
    """``owner.<name>`` set to ``values``: written into the array bound there (a packed view)
    where there is one, bound where there is none yet.

    Raises:
        ValueError: ``values`` is not the size of the array there.
    """
    current = getattr(owner, name, None)
    if current is None:
        setattr(owner, name, values)
    else:
        current[:] = values


@compiled_step
def pid_step_packed(t, q, dq, rq, rdq, B):
    """:func:`pid_step` on the backing array ``B`` (PB_*). Returns (code, (u, saturated), the
    fields of :class:`controller.pid.PidSignals`)."""
    Q = B[PB_Q:PB_R]
    code, u, saturated = pid_step(t, q, dq, rq, rdq, B[PB_G:PB_I], B[PB_I:PB_Q], Q, B[PB_R:PB_COUNT])
    return code, (u, saturated), (Q[Q_T], Q[Q_QD], Q[Q_E], Q[Q_P], Q[Q_I], Q[Q_D], Q[Q_FF],
                                  Q[Q_UUNSAT], Q[Q_U], Q[Q_SAT] != 0.0)


@compiled
def _arc_signals(O):
    """The paper's fields of :class:`controller.arc.ArcSignals` from the law's terms ``O``."""
    return (O[O_T], O[O_QD], O[O_E1], O[O_E2], O[O_E3], O[O_ALPHA2], O[O_ALPHA2_DOT],
            (O[O_TH], O[O_TH + 1], O[O_TH + 2], O[O_TH + 3], O[O_TH + 4], O[O_TH + 5]),
            O[O_Z1], O[O_Z2], O[O_UA], O[O_US], O[O_UUNSAT], O[O_U], O[O_SAT] != 0.0,
            int(O[O_REGION]), O[O_D1N], O[O_D2N])


@compiled_step
def arc_step_packed(t, x1, x2, acc, p1, p2, rq, rdq, rddq, rdddq, B):
    """:func:`arc_law` (the measurement checked) on the backing array ``B`` (AB_*). Returns
    (code, (u, saturated), the first 18 fields of :class:`controller.arc.ArcSignals`)."""
    O = B[AB_O:AB_R]
    code, u, saturated, _u_unsat = arc_law(t, x1, x2, acc, p1, p2, rq, rdq, rddq, rdddq, bool(True),
                                           B[AB_P:AB_S], B[AB_S:AB_O], O, B[AB_R:AB_COUNT])
    return code, (u, saturated), _arc_signals(O)


@compiled
def _va_signals(O, V):
    """The fields of :class:`controller.arc.ArcSignals` of the valve-aware law (its
    ``signals``): the law's terms ``O`` at the prediction, the spool law's ``V``."""
    return (O[O_T], V[V_QD], O[O_E1], O[O_E2], O[O_E3], O[O_ALPHA2], O[O_ALPHA2_DOT],
            (O[O_TH], O[O_TH + 1], O[O_TH + 2], O[O_TH + 3], O[O_TH + 4], O[O_TH + 5]),
            O[O_Z1], O[O_Z2], O[O_UA], O[O_US], V[V_UUNSAT], V[V_U], V[V_SAT] != 0.0,
            int(O[O_REGION]), O[O_D1N], O[O_D2N], V[V_XVD], V[V_XC], V[V_XVHAT])


@compiled_step
def valve_aware_step_packed(t, q, dq, acc, p1, p2, x_v_m, has_t, t_sample, has_command, B):
    """:meth:`controller.valve_aware.ValveAwareArc.step` for a reference of ``R`` on the backing
    array ``B`` (AB_*, VB_*): the measurement checked (:func:`check_measurement`), the sample's
    time against the last sample's (``t_sample`` where ``has_t``): earlier, or too far on for
    Python's round, gives REDO with nothing changed; the same instant with a command in force
    (``has_command``) HOLD; else the spool advanced by round(dt / T) periods, at least one, and
    :func:`valve_aware_step` at t_law = t + d T. Returns (code, (u, saturated), the fields of
    the law's :class:`controller.arc.ArcSignals`)."""
    P = B[AB_P:AB_S]
    S = B[AB_S:AB_O]
    O = B[AB_O:AB_R]
    R = B[AB_R:AB_COUNT]
    V = B[VB_V:VB_CF]
    CF = B[VB_CF:VB_C]
    d = int(P[A_DELAY])
    at = VB_PATH
    path_x = B[at:at + d + 1]
    path_v = B[at + d + 1:at + 2 * d + 2]
    SP = B[at + 2 * d + 2:]
    u = 0.0
    saturated = False
    code = REDO if check_measurement(q, dq, acc, p1, p2, P) != OK else OK
    advance = 0
    if code == OK and has_t:
        dt = t - t_sample
        if dt < 0.0:
            code = REDO
        elif dt == 0.0 and has_command:
            code = HOLD
        elif dt > 0.0:
            periods = dt / P[A_PERIOD]
            if periods < 4.0e18:
                advance = _round_half_even(periods)
                if advance < 1:
                    advance = 1
            else:                                 # Python's round overflows, or numba's int
                code = REDO
    if code == OK:
        t_law = t + P[A_DELAY] * P[A_PERIOD] if d != 0 else t
        C = B[VB_C:VB_PATH]
        code, u, saturated = valve_aware_step(
            advance, t, t_law, q, dq, acc, p1, p2, x_v_m, 0.0, 0.0, 0.0, 0.0, 0.0,
            C[VC_INVERT] != 0.0, C[VC_FEEDBACK], C[VC_KI], C[VC_KQ], C[VC_SEPS],
            P, S, O, SP, CF, path_x, path_v, V, R)
    return code, (u, saturated), _va_signals(O, V)


@compiled_step
def estimator_update_packed(t, q, dq_meas, ddq_meas, p1, p2, ps, x_v, u_prev, B, LS):
    """:func:`estimator_update` on the backing array ``B`` (EB_*) and the law's state ``LS``.
    Returns (code, dq, ddq, P1, P2, Ps): the law's Measurement besides q and x_v."""
    ES = B[EB_ES:EB_CP]
    code = estimator_update(t, q, dq_meas, ddq_meas, p1, p2, ps, x_v, u_prev, B[EB_EP:EB_ES], ES,
                            B[EB_CP:EB_OB], B[EB_OB:EB_SP], B[EB_SP:], LS)
    return (code, ES[ES_OUT_DQ], ES[ES_OUT_DDQ], ES[ES_OUT_P1], ES[ES_OUT_P2], ES[ES_OUT_PS])


@compiled_step
def estimate_then_valve_aware_step_packed(t, q, dq_meas, ddq_meas, p1, p2, ps, x_v, u_prev, EB, LS,
                                          has_t, t_sample, has_command, B):
    """:func:`estimator_update_packed` on ``EB`` and ``LS``, then, where it took the sample,
    :func:`valve_aware_step_packed` on ``B`` with the Measurement it made (q and x_v as they
    came): :class:`controller.estimation.EstimatingController`'s step of a Kalman estimator in
    front of the valve-aware law, in one call instead of two (the estimates not boxed into
    Python floats and back between them). Returns (the estimator's code, dq, ddq, P1, P2, Ps,
    the law's code, (u, saturated), the law's signals); where the estimator refused, the
    law's code is REDO and nothing of the law changed."""
    code, dq, ddq, P1, P2, PS = estimator_update_packed(t, q, dq_meas, ddq_meas, p1, p2, ps, x_v,
                                                         u_prev, EB, LS)
    if code != OK:
        return (code, dq, ddq, P1, P2, PS, REDO, (0.0, False),
                _va_signals(B[AB_O:AB_R], B[VB_V:VB_CF]))
    law_code, command, signals = valve_aware_step_packed(t, q, dq, ddq, P1, P2, x_v, has_t,
                                                         t_sample, has_command, B)
    return code, dq, ddq, P1, P2, PS, law_code, command, signals


# --------------------------------------------------------------------------- compiled before a loop

_warm = False
_warm_spool = False
_warm_filter = False
_warm_valve_aware = False
_warm_pressure_observer = False
_warm_estimator = False


_warm_pid = False


def warm_pid() -> None:
    """The PID's kernel compiled (or loaded) now (every law's constructor calls this)."""
    global _warm_pid
    if _warm_pid or not COMPILED:
        return
    G = new_array(G_COUNT, 1.0)
    I = new_array(I_COUNT, 0.0)
    R = np.zeros(R_COUNT)
    pid_step(0.0, 0.0, 0.0, 0.0, 0.0, G, I, new_array(Q_COUNT), R)
    pid_step_packed(0.0, 0.0, 0.0, 0.0, 0.0, np.concatenate([G, I, new_array(Q_COUNT), R]))
    _warm_pid = True


def warm_up(P: np.ndarray, S: np.ndarray) -> None:
    """Compile the paper's law's kernels for the argument types the laws pass, or load them
    from numba's cache (seconds the first time after an install, milliseconds after), so that
    it never happens inside a running loop. Called by every law's constructor with its own
    parameter and state arrays (copies are stepped, not these); idempotent. The valve-aware
    law's kernels are :func:`warm_up_valve_aware`'s (its constructor calls it; so does a
    campaign's warm-up, before its workers fork)."""
    global _warm
    if _warm or not COMPILED:
        return
    S = S.copy()
    O = new_array(O_COUNT)
    q = 0.5 * (P[A_QMIN] + P[A_QMAX])
    p = 0.5 * P[A_PS]
    check_measurement(q, 0.0, 0.0, p, p, P)
    R = np.zeros(R_COUNT)
    arc_law(0.0, q, 0.0, 0.0, p, p, q, 0.0, 0.0, 0.0, True, P, S, O, R)
    R[R_KIND], R[R_W], R[R_BLEND] = R_PAPER_BLENDED, 1.0, 1.0
    arc_law(1e-3, q, 0.0, 0.0, p, p, q, 0.0, 0.0, 0.0, False, P, S, O, R)
    arc_step_packed(2e-3, q, 0.0, 0.0, p, p, q, 0.0, 0.0, 0.0, np.concatenate([P, S, O, R]))
    solve_input(q, 0.0, p, p, 0.0, 0.0, 1.0, 1.0, 1.0, S[S_TH + 3], S[S_TH + 4], S[S_TH + 5], P)
    alpha2_robust(q, 0.0, 0.0, 0.0, 0.0, P)
    project_rate(0.0, 0.0, -1.0, 1.0)
    chamber_rates(1.0, 1.0, 1.0, 0.0, p, p, 0.0, 1.0, 1.0, 0.0, 1e-4, 1e-3, 0.0, P)
    warm_pid()
    _warm = True


def warm_up_valve_aware(P: np.ndarray, S: np.ndarray) -> None:
    """:func:`warm_up` for the valve-aware law: the step, the prediction, the compensated
    errors and the spool model's and command filter's kernels, on a made-up spool. Called by
    :class:`controller.valve_aware.ValveAwareArc`'s constructor and by a campaign's warm-up;
    idempotent."""
    global _warm_spool, _warm_filter, _warm_valve_aware
    if _warm_valve_aware or not COMPILED:
        return
    warm_up(P, S)
    S = S.copy()
    O = new_array(O_COUNT)
    q = 0.5 * (P[A_QMIN] + P[A_QMAX])
    p = 0.5 * P[A_PS]
    R = np.zeros(R_COUNT)
    Pv = P.copy()
    Pv[A_DELAY], Pv[A_SUBSTEPS], Pv[A_PERIOD] = 1.0, 1.0, 1e-3
    predict(q, 0.0, 0.0, p, p, new_array(2, 0.0), 1.0, 1e-4, 1e-3, 0.0, Pv, S)
    advance_xi(0.0, Pv, S)
    SP = new_array(SP_QUEUE + 4, 0.0)
    SP[SP_P11] = SP[SP_P22] = SP[SP_KI] = SP[SP_OMEGA] = SP[SP_ZETA] = SP[SP_DELAY] = 1.0
    SP[SP_CAPACITY] = 4.0
    CF = new_array(CF_COUNT, 0.0)
    CF[CF_P11] = CF[CF_P22] = CF[CF_PERIOD] = CF[CF_STROKE] = CF[CF_RATE] = 1.0
    path_x, path_v, V = new_array(2, 0.0), new_array(2, 0.0), new_array(V_COUNT)
    for advance in (0, 1):
        valve_aware_step(advance, 1e-3 * advance, 1e-3 * advance, q, 0.0, 0.0, p, p, math.nan,
                         q, 0.0, 0.0, 0.0, q, advance == 1, 0.0, 1e-4, 1e-3, 0.0, Pv, S, O, SP, CF,
                         path_x, path_v, V, R)
    C = np.array([1.0, 0.0, 1e-4, 1e-3, 0.0])
    B = np.concatenate([Pv, S, O, R, V, CF, C, path_x, path_v, SP])
    for has_t in (False, True):
        valve_aware_step_packed(2e-3, q, 0.0, 0.0, p, p, math.nan, has_t, 1e-3, has_t, B)
    spool_advance(SP, 1)
    spool_correct(SP, 0.0)
    spool_predicted(SP, path_x, path_v)
    spool_push(SP, 0.0)
    command_filter_update(CF, 0.0)
    spool_command(0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0)
    _warm_spool = _warm_filter = _warm_valve_aware = True


_warm_estimate_then_valve_aware = False


def warm_up_estimate_then_valve_aware(EB: np.ndarray, B: np.ndarray, ps_pa: float) -> None:
    """:func:`estimate_then_valve_aware_step_packed` compiled (or loaded) now, on copies of an
    estimator's backing array ``EB`` and a valve-aware law's ``B`` (its state the law's), at
    supply pressure ``ps_pa``: never inside a loop. Called by
    :class:`controller.estimation.EstimatingController`'s constructor for such a pair;
    idempotent."""
    global _warm_estimate_then_valve_aware
    if _warm_estimate_then_valve_aware or not COMPILED:
        return
    nan = math.nan
    for has_t in (False, True):
        EBc, Bc = EB.copy(), B.copy()
        estimate_then_valve_aware_step_packed(1e-3, 0.0, nan, nan, ps_pa, ps_pa, ps_pa, nan, 0.0, EBc,
                                              Bc[AB_S:AB_O], has_t, 0.0, has_t, Bc)
    _warm_estimate_then_valve_aware = True
