"""The truth plant's arithmetic as compiled kernels: eqs. (5)-(9) and (14)-(19), RK4 sub-steps.

:class:`plant_emulator.plant.HydraulicArmPlant` keeps the model's parameters and state and
calls these functions for every number it integrates. They are plain scalar Python written
so that numba can compile them (``@njit``: about 20 times faster than the interpreter on this
model, measured by ``hil benchmark``); without numba they run as they are, the same source.
numba compiles without ``fastmath``, so each operation rounds as in Python (IEEE 754 double,
no contraction to fused multiply-adds).

The parameters travel as one tuple (:func:`pack_parameters`, indices ``P_*``); the state as
separate floats. Every function returns plain floats or tuples of them.
"""

from __future__ import annotations

import math

from controller.jit import COMPILED, compiled  # numba, or plain Python with NUMBA_DISABLE_JIT=1

# Indices of the parameter tuple (pack_parameters).
(P_J, P_MGL, P_B0, P_Q0, P_L13, P_LSQ, P_L2, P_A1, P_A2, P_V01, P_V02, P_PS, P_PR, P_KQ, P_EPS,
 P_S0, P_S1, P_S2, P_BETA, P_CT, P_DAMP, P_DW, P_FS, P_FC, P_C1, P_C2, P_C3, P_NRAD, P_G1,
 P_G3) = range(30)


def pack_parameters(scenario, supply_pressure_pa: float) -> tuple[float, ...]:
    """The kernels' parameter tuple of ``scenario``'s truth, at ``supply_pressure_pa``."""
    arm, cyl, valve, tr, fr = (scenario.arm, scenario.cylinder, scenario.valve, scenario.truth,
                               scenario.friction)
    d = fr.fs_rad - fr.fc_rad
    g1 = d * (fr.c1_s_per_rad - fr.c2_s_per_rad) + fr.fc_rad * fr.c3_s_per_rad
    g3 = -(d * (fr.c1_s_per_rad ** 3 - fr.c2_s_per_rad ** 3) + fr.fc_rad * fr.c3_s_per_rad ** 3) / 3.0
    values = (arm.inertia_kg_m2, arm.mass_kg * arm.gravity_m_s2 * arm.l4_m, arm.beta0_rad, arm.q0_rad,
              arm.l1_m * arm.l3_m, arm.l1_m ** 2 + arm.l3_m ** 2, arm.l2_m,
              cyl.area1_m2, cyl.area2_m2, cyl.v01_m3, cyl.v02_m3,
              supply_pressure_pa, scenario.supply.return_pressure_pa,
              valve.flow_gain_m2_per_s_sqrt_pa, valve.signed_eps_m,
              tr.sigma0_nm_per_rad, tr.sigma1_nm_s_per_rad, tr.sigma2_nm_s_per_rad,
              tr.bulk_modulus_pa, tr.leakage_m3_per_s_pa,
              scenario.disturbance.amplitude_nm, scenario.disturbance.angular_frequency_rad_s,
              fr.fs_rad, fr.fc_rad, fr.c1_s_per_rad, fr.c2_s_per_rad, fr.c3_s_per_rad,
              1e-4 / max(fr.c1_s_per_rad, fr.c3_s_per_rad), g1, g3)
    return tuple(float(v) for v in values)


@compiled
def signed_sqrt(x):
    """sqrt(|x|) sgn(x) (eqs. 10, 12, 18)."""
    return math.sqrt(x) if x >= 0.0 else -math.sqrt(-x)


@compiled
def friction_n(x2, P):
    """N(x2) of eq. (8) with its series at x2 -> 0 (as :func:`controller.model.friction_n`)."""
    if abs(x2) < P[P_NRAD]:
        g1 = P[P_G1]
        return 1.0 / g1 - P[P_G3] * x2 * x2 / (g1 * g1)
    return x2 / ((P[P_FS] - P[P_FC]) * (math.tanh(P[P_C1] * x2) - math.tanh(P[P_C2] * x2))
                 + P[P_FC] * math.tanh(P[P_C3] * x2))


@compiled
def bristle_filter(t, dq, z, dz, decay, P):
    """Eq. (7), dz/dt = dq - N(dq) z, driven by a recorded rate: each step solved exactly with
    dq held, z <- g + (z - g) exp(-N h), g = dq / N(dq). Fills ``z``, ``dz`` and ``decay`` (the
    integral of N dt since the first sample: how far the unknown start has decayed), from
    z(0) = g(dq(0)). For ``hil identify`` (hil.identification.fit), where N's shape is fitted."""
    n = t.shape[0]
    nk = friction_n(dq[0], P)
    zk = dq[0] / nk
    decayed = 0.0
    for k in range(n):
        v = dq[k]
        nk = friction_n(v, P)
        z[k] = zk
        dz[k] = v - nk * zk
        decay[k] = decayed
        if k + 1 < n:
            h = t[k + 1] - t[k]
            steady = v / nk
            zk = steady + (zk - steady) * math.exp(-nk * h)
            decayed += nk * h


@compiled
def valve_flows(x_v, p1, p2, P):
    """(Q1, Q2) of eqs. (14)-(19) at spool position ``x_v`` [m]."""
    eps = P[P_EPS]
    kq = P[P_KQ]
    ps = P[P_PS]
    pr = P[P_PR]
    q1 = 0.0
    q2 = 0.0
    if x_v + eps >= 0.0:
        q1 += kq * (x_v + eps) * signed_sqrt(ps - p1)
        q2 += kq * (x_v + eps) * signed_sqrt(p2 - pr)
    if -x_v + eps >= 0.0:
        q1 -= kq * (-x_v + eps) * signed_sqrt(p1 - pr)
        q2 -= kq * (-x_v + eps) * signed_sqrt(ps - p2)
    return q1, q2


@compiled
def derivatives(t, q, dq, p1, p2, z, x_v, P):
    """d(q, dq, P1, P2, z)/dt at spool position ``x_v``: eqs. (3), (5)-(9), (19)."""
    phi = q + P[P_Q0]
    l13 = P[P_L13]
    length = math.sqrt(P[P_LSQ] - 2.0 * l13 * math.cos(phi))
    lever = l13 * math.sin(phi) / length                                 # eq. (3)
    xp = length - P[P_L2]
    a1 = P[P_A1]
    a2 = P[P_A2]
    v1 = P[P_V01] + a1 * xp
    v2 = P[P_V02] - a2 * xp
    dz = dq - friction_n(dq, P) * z                                      # eq. (7)
    friction = P[P_S0] * z + P[P_S1] * dz + P[P_S2] * dq                 # eq. (6)
    d1 = P[P_DAMP] * math.sin(P[P_DW] * t)
    ddq = (lever * (p1 * a1 - p2 * a2) - P[P_MGL] * math.cos(q + P[P_B0])
           - friction + d1) / P[P_J]                                     # eq. (5)
    q1, q2 = valve_flows(x_v, p1, p2, P)
    leak = P[P_CT] * (p1 - p2)
    beta = P[P_BETA]
    dp1 = beta / v1 * (-a1 * lever * dq - leak + q1)                     # eq. (9)
    dp2 = beta / v2 * (a2 * lever * dq + leak - q2)
    return dq, ddq, dp1, dp2, dz


@compiled
def _clamped(p, P):
    """(p within [Pr, Ps], 1 if it had to be moved else 0)."""
    if p < P[P_PR]:
        return P[P_PR], 1
    if p > P[P_PS]:
        return P[P_PS], 1
    return p, 0


@compiled
def rk4_combine(q, dq, p1, p2, z, a, b, c, d, h, P):
    """The RK4 update from the stage derivatives a..d; pressures clamped into [Pr, Ps].

    Returns (q, dq, P1, P2, z, clamps of P1, clamps of P2)."""
    w = h / 6.0
    q = q + w * (a[0] + 2.0 * (b[0] + c[0]) + d[0])
    dq = dq + w * (a[1] + 2.0 * (b[1] + c[1]) + d[1])
    p1 = p1 + w * (a[2] + 2.0 * (b[2] + c[2]) + d[2])
    p2 = p2 + w * (a[3] + 2.0 * (b[3] + c[3]) + d[3])
    z = z + w * (a[4] + 2.0 * (b[4] + c[4]) + d[4])
    p1, n1 = _clamped(p1, P)
    p2, n2 = _clamped(p2, P)
    return q, dq, p1, p2, z, n1, n2


@compiled
def rk4_substeps(t, q, dq, p1, p2, z, x_v, h, n, P):
    """``n`` RK4 sub-steps of ``h`` with the spool held at ``x_v``.

    Returns (t, q, dq, P1, P2, z, clamps of P1, clamps of P2)."""
    half = 0.5 * h
    n1 = 0
    n2 = 0
    for _ in range(n):
        a = derivatives(t, q, dq, p1, p2, z, x_v, P)
        b = derivatives(t + half, q + half * a[0], dq + half * a[1], p1 + half * a[2],
                        p2 + half * a[3], z + half * a[4], x_v, P)
        c = derivatives(t + half, q + half * b[0], dq + half * b[1], p1 + half * b[2],
                        p2 + half * b[3], z + half * b[4], x_v, P)
        d = derivatives(t + h, q + h * c[0], dq + h * c[1], p1 + h * c[2], p2 + h * c[3],
                        z + h * c[4], x_v, P)
        q, dq, p1, p2, z, c1, c2 = rk4_combine(q, dq, p1, p2, z, a, b, c, d, h, P)
        n1 += c1
        n2 += c2
        t += h
    return t, q, dq, p1, p2, z, n1, n2


@compiled
def spool_rates(x_v, v_v, x_c, wn2, c_damp, vmax):
    """(dx_v/dt, dv_v/dt): x_v'' = omega_n^2 (x_c - x_v) - 2 zeta omega_n x_v', the stroke rate
    clipped to +-vmax and not winding up at the limit."""
    v = vmax if v_v > vmax else (-vmax if v_v < -vmax else v_v)
    acc = wn2 * (x_c - x_v) - c_damp * v
    if (v >= vmax and acc > 0.0) or (v <= -vmax and acc < 0.0):
        acc = 0.0
    return v, acc


@compiled
def rk4_spool_substep(t, q, dq, p1, p2, z, x_v, v_v, x_c, h, wn2, c_damp, vmax, P):
    """One RK4 sub-step of the 7 states (arm and spool) towards the commanded x_c.

    Returns (q, dq, P1, P2, z, x_v, v_v, clamps of P1, clamps of P2)."""
    half = 0.5 * h
    a = derivatives(t, q, dq, p1, p2, z, x_v, P)
    ax, av = spool_rates(x_v, v_v, x_c, wn2, c_damp, vmax)
    xv_b = x_v + half * ax
    vv_b = v_v + half * av
    b = derivatives(t + half, q + half * a[0], dq + half * a[1], p1 + half * a[2],
                    p2 + half * a[3], z + half * a[4], xv_b, P)
    bx, bv = spool_rates(xv_b, vv_b, x_c, wn2, c_damp, vmax)
    xv_c = x_v + half * bx
    vv_c = v_v + half * bv
    c = derivatives(t + half, q + half * b[0], dq + half * b[1], p1 + half * b[2],
                    p2 + half * b[3], z + half * b[4], xv_c, P)
    cx, cv = spool_rates(xv_c, vv_c, x_c, wn2, c_damp, vmax)
    xv_d = x_v + h * cx
    vv_d = v_v + h * cv
    d = derivatives(t + h, q + h * c[0], dq + h * c[1], p1 + h * c[2], p2 + h * c[3],
                    z + h * c[4], xv_d, P)
    dx, dv = spool_rates(xv_d, vv_d, x_c, wn2, c_damp, vmax)
    w = h / 6.0
    # Each stage's x_v' is within +-vmax, so |x_v step| <= vmax h.
    x_v = x_v + w * (ax + 2.0 * (bx + cx) + dx)
    v_v = v_v + w * (av + 2.0 * (bv + cv) + dv)
    if v_v > vmax:
        v_v = vmax
    elif v_v < -vmax:
        v_v = -vmax
    q, dq, p1, p2, z, n1, n2 = rk4_combine(q, dq, p1, p2, z, a, b, c, d, h, P)
    return q, dq, p1, p2, z, x_v, v_v, n1, n2


_warm = False


def warm_up() -> None:
    """Compile every kernel for the argument types the plant passes, or load it from numba's
    cache (about 0.3 s; a few seconds the first time after an install), so that it never
    happens inside a running loop. Called by every plant's constructor; idempotent."""
    global _warm
    if _warm or not COMPILED:
        return
    from types import SimpleNamespace

    s = SimpleNamespace
    scenario = s(arm=s(inertia_kg_m2=1.0, mass_kg=1.0, gravity_m_s2=1.0, l4_m=1.0, beta0_rad=0.0,
                       q0_rad=0.5, l1_m=1.6, l3_m=3.5, l2_m=2.0),
                 cylinder=s(area1_m2=1e-2, area2_m2=1e-2, v01_m3=1e-3, v02_m3=1e-2),
                 valve=s(flow_gain_m2_per_s_sqrt_pa=1e-3, signed_eps_m=1e-5),
                 truth=s(sigma0_nm_per_rad=1.0, sigma1_nm_s_per_rad=1.0, sigma2_nm_s_per_rad=1.0,
                         bulk_modulus_pa=1e9, leakage_m3_per_s_pa=0.0),
                 friction=s(fs_rad=5e-3, fc_rad=3e-3, c1_s_per_rad=15.0, c2_s_per_rad=1.5,
                            c3_s_per_rad=900.0),
                 supply=s(return_pressure_pa=0.0), disturbance=s(amplitude_nm=0.0, angular_frequency_rad_s=1.0))
    P = pack_parameters(scenario, 2e7)
    rk4_substeps(0.0, 0.0, 0.0, 1e7, 1e7, 0.0, 0.0, 1e-4, 1, P)
    rk4_spool_substep(0.0, 0.0, 0.0, 1e7, 1e7, 0.0, 0.0, 0.0, 0.0, 1e-4, 1.0, 1.0, math.inf, P)
    derivatives(0.0, 0.0, 0.0, 1e7, 1e7, 0.0, 0.0, P)
    valve_flows(0.0, 1e7, 1e7, P)
    friction_n(0.0, P)
    _warm = True
