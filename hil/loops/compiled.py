"""The compiled offline loop (issue 22): sensor, law, watches and plant of a whole run in one
kernel call, for the runs that need no telemetry and no recording rows (campaigns, ``hil
margins``, ``hil tune``, the study's sweep).

:func:`closed_loop` is :func:`hil.loops.lockstep.run_lockstep` over the in-process link
(:class:`hil.loops.inprocess.InProcessLink`) with its controller stack
(:func:`hil.loops.residuals.monitored` over :func:`hil.loops.guard.guarded` over the law),
period after period, in the same order and with the same kernels the Python loop calls:

1. the sample: the plant's state, the acceleration of eq. (5) under the held input
   (:func:`plant_emulator.kernels.derivatives`), the supply pressure (the ideal sensor set);
2. the residual monitor's update on it (``watch``; :class:`hil.loops.residuals.ResidualMonitor`,
   its force balance of eq. (5) and its chamber-1 flow balance of eq. (9) line by line);
3. the law: :func:`controller.kernels.arc_law` (eqs. 24-45) or :func:`controller.kernels.pid_step`;
4. the guard's watch (``watch``; :class:`hil.loops.guard.ControllerWatch` line by line);
5. what the metrics need (t, e = q - q_d, u, saturated, x_v), kept in arrays;
6. the plant's RK4 over the period (:func:`plant_emulator.kernels.rk4_substeps`), its time put
   back on the control grid.

The metrics are then computed from those arrays by the same functions as the Python loop's
(:func:`hil.loops.metrics.tracking_metrics`, :func:`~hil.loops.metrics.command_metrics`), and a
watch's first trip or alarm gets its message from the Python classes' own code; so a run gives
its metrics, its guard trip and its residual alarm to the last digit either way
(tests/hil/loops/test_offline_compiled.py holds them equal). numba compiles without
``fastmath`` (:mod:`controller.jit`).

What it runs (:func:`eligible` says why not, and :func:`hil.loops.offline.run_offline` then
runs the Python loop): the paper's law or the PID without an estimator in front, the paper's
sine as the reference (blended or not), the ideal sensor set, the ideal valve (no spool, no
delay), no fault schedule, the guard ``watch``, ``fault`` (raised after the run, at its trip's
instant and with its message) or ``off``, the residual monitor ``watch`` or ``off``. The rig scenario (estimator, spool, valve-aware law, transducers) runs the Python loop.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from controller import kernels as ck
from controller.arc import AdaptiveRobustController
from controller.jit import COMPILED, compiled
from controller.params import SensorParams
from controller.pid import PidController
from controller.trajectory import start_from
from controller.types import Measurement
from hil.loops.guard import (
    LIMIT_CYCLE_SWINGS,
    PINNED_TRAVEL,
    ControllerGuardTrip,
    GuardedController,
    GuardTrip,
)
from hil.loops.residuals import MAX_GAP_PERIODS, MonitoredController
from plant_emulator import kernels as pk

#: The law's kind in the kernel.
LAW_ARC, LAW_PID = 0, 1
#: The guard's trip reasons in the kernel (0: none), in :data:`hil.loops.guard.REASONS`' order.
TRIP_NONE, TRIP_SATURATION, TRIP_LIMIT_CYCLE, TRIP_PINNED = range(4)
#: The residual monitor's alarms in the kernel (0: none).
ALARM_NONE, ALARM_FORCE, ALARM_FLOW = range(3)

# the guard's parameters (W_*) and state (WS_*)
(W_ON, W_A, W_A_MEAN, W_B0, W_B1, W_B2, W_A1, W_A2, W_LIMIT, W_WINDOW, W_SAT, W_PINNED_S,
 W_N, W_COUNT) = range(14)
(WS_SHARE, WS_STARTED, WS_Z1, WS_Z2, WS_MS, WS_SIGN, WS_HEAD, WS_LEN, WS_FIRST, WS_UMEAN,
 WS_TRIP, WS_TRIP_T, WS_TRIP_SHARE, WS_TRIP_RMS, WS_TRIP_I, WS_TRIP_VALUE, WS_TRIP_SINCE,
 WS_TRIP_UMEAN, WS_COUNT) = range(19)
#: Columns of the guard's estimates table: the state index (0-5 theta_hat, 6 D1n, 7 D2n), its
#: box, whether it has been far from each end, since when it is pinned (NaN: not).
E_INDEX, E_LO, E_HI, E_FAR_LO, E_FAR_HI, E_SINCE, E_COUNT = range(7)

# the residual monitor's parameters (M_*) and state (MS_*)
(M_ON, M_PERIOD, M_NDIFF, M_NWINDOW, M_NHOLD, M_Q0, M_L13, M_LSQ, M_L2, M_V01, M_V02, M_A1, M_A2,
 M_MGL, M_J, M_B0, M_SIGMA0, M_SIGMA2, M_ULOAD, M_DVISC, M_FIXED, M_FNOISE, M_PS, M_PR, M_EPS,
 M_KI, M_KQ, M_CT, M_INVBETA, M_UFLOW, M_DINVBETA, M_DCT, M_SNOISE, M_CNOISE, M_COUNT) = range(35)
(MS_HAS_T, MS_TLAST, MS_HHEAD, MS_HLEN, MS_WHEAD, MS_WLEN, MS_FLOW, MS_ABS, MS_LEAK, MS_NF, MS_NV,
 MS_ALARM, MS_ALARM_T, MS_F0, MS_F1, MS_F2, MS_F3, MS_F4, MS_F5, MS_F6, MS_F7,
 MS_STROKE, MS_FLOWSTROKE, MS_V1, MS_COUNT) = range(25)

#: What the kernel returns first: 0 (the run finished) or the law's code at the step it refused.
DONE = 0


def _drop_stale_cache() -> None:
    """numba's cache checks only the source file of a cached function, not the files of the
    kernels it calls (controller/kernels.py, plant_emulator/kernels.py, whose code and
    constants it compiles in): this module's cached kernels are dropped when those change."""
    import hashlib
    from pathlib import Path

    here = Path(__file__).resolve()
    digest = hashlib.sha256(b"".join(Path(m.__file__).read_bytes() for m in (ck, pk))).hexdigest()
    cache = here.parent / "__pycache__"
    stamp = cache / f"{here.stem}.kernels-digest"
    try:
        if stamp.read_text() == digest:
            return
    except OSError:
        pass
    try:
        for f in cache.glob(f"{here.stem}.*.nb[ic]"):
            f.unlink()
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:                                   # a read-only install: numba caches elsewhere
        pass


if COMPILED:
    _drop_stale_cache()


@compiled
def _q1(x_v, p1, ps, M):
    """Q1 of eqs. (14)-(19) at the spool position (ResidualMonitor._q1)."""
    eps = M[M_EPS]
    kq = M[M_KQ]
    pr = M[M_PR]
    q1 = 0.0
    if x_v + eps >= 0.0:
        q1 += kq * (x_v + eps) * pk.signed_sqrt(ps - p1)
    if -x_v + eps >= 0.0:
        q1 -= kq * (-x_v + eps) * pk.signed_sqrt(p1 - pr)
    return q1


@compiled
def _force(q, dq, ddq, p1, p2, lever, M, PD):
    """(r_F, its bound) in N at the rod (ResidualMonitor._force, eq. 5)."""
    n = pk.friction_n(dq, PD)
    z_ss = dq / n if n != 0.0 else 0.0
    gravity = M[M_MGL] * math.cos(q + M[M_B0])
    j_ddq = M[M_J] * ddq
    torque = j_ddq + gravity + M[M_SIGMA2] * dq + M[M_SIGMA0] * z_ss
    r = p1 * M[M_A1] - p2 * M[M_A2] - torque / lever
    model = M[M_ULOAD] * (abs(gravity) + abs(j_ddq)) + M[M_DVISC] * abs(dq) + M[M_FIXED]
    return r, model / abs(lever) + M[M_FNOISE]


@compiled
def monitor_update(t, q, p1, p2, ps, u_prev, M, PD, MS, H, WB):
    """One period of the residual monitor (ResidualMonitor.update with the valve's spool
    unreported, x_v = k_i u of the command that acted); returns the first alarm's code or 0.
    ``H``: the angles' ring (t, q, P1, P2, dx_p/dq), ``WB``: the flow window's ring."""
    if not math.isfinite(q + p1 + p2):
        return ALARM_NONE
    if MS[MS_HAS_T] != 0.0 and t <= MS[MS_TLAST]:
        return ALARM_NONE
    period = M[M_PERIOD]
    if MS[MS_HAS_T] == 0.0:
        dt = period
    else:
        dt = t - MS[MS_TLAST]
    MS[MS_HAS_T] = 1.0
    MS[MS_TLAST] = t
    if dt > MAX_GAP_PERIODS * period:               # the loop stood still: start again
        MS[MS_HLEN] = MS[MS_HHEAD] = MS[MS_WLEN] = MS[MS_WHEAD] = 0.0
        MS[MS_FLOW] = MS[MS_ABS] = MS[MS_LEAK] = 0.0
        MS[MS_NF] = MS[MS_NV] = 0.0
        dt = period
    phi = q + M[M_Q0]
    l13 = M[M_L13]
    length = math.sqrt(M[M_LSQ] - 2.0 * l13 * math.cos(phi))
    lever = l13 * math.sin(phi) / length                                  # eq. (3)
    xp = length - M[M_L2]
    v1 = M[M_V01] + M[M_A1] * xp
    n_diff = int(M[M_NDIFF])
    cap = 2 * n_diff + 1
    head = int(MS[MS_HHEAD])
    count = int(MS[MS_HLEN])
    if count < cap:
        pos = (head + count) % cap
        count += 1
    else:
        pos = head
        head = (head + 1) % cap
    H[pos, 0] = t
    H[pos, 1] = q
    H[pos, 2] = p1
    H[pos, 3] = p2
    H[pos, 4] = lever
    MS[MS_HHEAD] = head
    MS[MS_HLEN] = count
    if count <= 2 * n_diff:
        return ALARM_NONE
    t_old = H[head, 0]
    q_old = H[head, 1]
    mid = (head + n_diff) % cap
    t_mid = H[mid, 0]
    q_mid = H[mid, 1]
    p1_mid = H[mid, 2]
    p2_mid = H[mid, 3]
    lever_mid = H[mid, 4]
    h1 = t_mid - t_old
    h2 = t - t_mid
    dq = (q - q_old) / (h1 + h2)
    ddq = 2.0 * ((q - q_mid) / h2 - (q_mid - q_old) / h1) / (h1 + h2)
    r_f, bound_f = _force(q_mid, dq, ddq, p1_mid, p2_mid, lever_mid, M, PD)
    MS[MS_F0] = q_mid
    MS[MS_F1] = dq
    MS[MS_F2] = ddq
    MS[MS_F3] = p1_mid
    MS[MS_F4] = p2_mid
    MS[MS_F5] = lever_mid
    MS[MS_F6] = r_f
    MS[MS_F7] = bound_f
    ratio = abs(r_f) / bound_f
    nf = MS[MS_NF] + 1.0 if ratio > 1.0 else 0.0
    MS[MS_NF] = nf
    if nf >= M[M_NHOLD]:
        MS[MS_ALARM] = ALARM_FORCE
        MS[MS_ALARM_T] = t
        return ALARM_FORCE
    # the flow balance of chamber 1 over the window (the spool unreported: k_i u)
    x_v = M[M_KI] * u_prev
    a1 = M[M_A1]
    x_p = (v1 - M[M_V01]) / a1
    if ps != ps:
        ps = M[M_PS]
    flow = _q1(x_v, p1, ps, M) * dt
    dp = p1 - p2
    net = flow - M[M_CT] * dp * dt
    abs_flow = flow if flow >= 0.0 else -flow
    dp_h = (dp if dp >= 0.0 else -dp) * dt
    n_window = int(M[M_NWINDOW])
    wcap = n_window + 1
    whead = int(MS[MS_WHEAD])
    wlen = int(MS[MS_WLEN])
    wpos = (whead + wlen) % wcap
    WB[wpos, 0] = x_p
    WB[wpos, 1] = p1
    WB[wpos, 2] = net
    WB[wpos, 3] = abs_flow
    WB[wpos, 4] = dp_h
    wlen += 1
    MS[MS_FLOW] += net
    MS[MS_ABS] += abs_flow
    MS[MS_LEAK] += dp_h
    if wlen <= n_window:
        MS[MS_WLEN] = wlen
        return ALARM_NONE
    x0 = WB[whead, 0]
    p0 = WB[whead, 1]
    MS[MS_FLOW] -= WB[whead, 2]
    rest = MS[MS_ABS] - WB[whead, 3]
    MS[MS_ABS] = rest if rest > 0.0 else 0.0          # max(0.0, rest)
    rest = MS[MS_LEAK] - WB[whead, 4]
    MS[MS_LEAK] = rest if rest > 0.0 else 0.0
    MS[MS_WHEAD] = (whead + 1) % wcap
    MS[MS_WLEN] = wlen - 1
    stroke = a1 * (x_p - x0)
    dp1 = p1 - p0
    compress = v1 * M[M_INVBETA] * dp1
    r_v = stroke + compress - MS[MS_FLOW]
    bound_v = (M[M_UFLOW] * MS[MS_ABS] + v1 * M[M_DINVBETA] * (dp1 if dp1 >= 0.0 else -dp1)
               + M[M_DCT] * MS[MS_LEAK]
               + M[M_SNOISE] * (lever if lever >= 0.0 else -lever) + v1 * M[M_CNOISE])
    ratio = (r_v if r_v >= 0.0 else -r_v) / bound_v
    nv = MS[MS_NV] + 1.0 if ratio > 1.0 else 0.0
    MS[MS_NV] = nv
    if nv >= M[M_NHOLD]:
        MS[MS_ALARM] = ALARM_FLOW
        MS[MS_ALARM_T] = t
        MS[MS_STROKE] = stroke
        MS[MS_FLOWSTROKE] = MS[MS_FLOW] - compress
        MS[MS_V1] = v1
        return ALARM_FLOW
    return ALARM_NONE


@compiled
def watch_update(t, u, saturated, W, WS, E, C, S):
    """One period of the guard's watch (ControllerWatch.update); the estimates' values are
    read from the law's state ``S``; ``C`` the crossings' ring. Returns the trip's code or 0."""
    a = W[W_A]
    WS[WS_SHARE] += a * ((1.0 if saturated else 0.0) - WS[WS_SHARE])
    b0 = W[W_B0]
    b1 = W[W_B1]
    b2 = W[W_B2]
    a1 = W[W_A1]
    a2 = W[W_A2]
    if WS[WS_STARTED] == 0.0:                   # the filter at rest on the first command
        WS[WS_STARTED] = 1.0
        WS[WS_Z1] = (1.0 - b0) * u
        WS[WS_Z2] = (b2 - a2) * u
    y = b0 * u + WS[WS_Z1]
    WS[WS_Z1] = b1 * u - a1 * y + WS[WS_Z2]
    WS[WS_Z2] = b2 * u - a2 * y
    WS[WS_MS] += a * (y * y - WS[WS_MS])
    small = 0.1 * W[W_LIMIT]
    cap = C.shape[0]
    head = int(WS[WS_HEAD])
    count = int(WS[WS_LEN])
    if y > small or y < -small:
        sign = 1.0 if y > 0.0 else -1.0
        if sign != WS[WS_SIGN]:
            WS[WS_SIGN] = sign
            C[(head + count) % cap] = t
            count += 1
    window = W[W_WINDOW]
    while count > 0 and C[head] < t - window:
        head = (head + 1) % cap
        count -= 1
    WS[WS_HEAD] = head
    WS[WS_LEN] = count
    if WS[WS_FIRST] != 0.0:
        WS[WS_FIRST] = 0.0
        WS[WS_UMEAN] = u
    else:
        WS[WS_UMEAN] += W[W_A_MEAN] * (u - WS[WS_UMEAN])
    if WS[WS_SHARE] > W[W_SAT]:
        return TRIP_SATURATION
    rms = math.sqrt(WS[WS_MS])
    if rms > W[W_LIMIT] and count >= LIMIT_CYCLE_SWINGS:
        WS[WS_TRIP_RMS] = rms
        return TRIP_LIMIT_CYCLE
    for i in range(int(W[W_N])):
        j = int(E[i, E_INDEX])
        if j < 6:
            value = S[ck.S_TH + j]
        elif j == 6:
            value = S[ck.S_D1N]
        else:
            value = S[ck.S_D2N]
        lo = E[i, E_LO]
        hi = E[i, E_HI]
        width = hi - lo
        if value - lo >= PINNED_TRAVEL * width:
            E[i, E_FAR_LO] = 1.0
        if hi - value >= PINNED_TRAVEL * width:
            E[i, E_FAR_HI] = 1.0
        at_low = value <= lo
        at_high = value >= hi
        if not (at_low and E[i, E_FAR_LO] != 0.0 or at_high and E[i, E_FAR_HI] != 0.0):
            E[i, E_SINCE] = math.nan
            continue
        if E[i, E_SINCE] != E[i, E_SINCE]:
            E[i, E_SINCE] = t
        since = E[i, E_SINCE]
        if t - since >= W[W_PINNED_S]:
            WS[WS_TRIP_I] = i
            WS[WS_TRIP_VALUE] = value
            WS[WS_TRIP_SINCE] = since
            return TRIP_PINNED
    return TRIP_NONE


@compiled
def closed_loop(n_steps, period, substeps, law, PP, X, P, S, O, R, G, I, Q,
                W, WS, E, C, M, PD, MS, H, WB, out_t, out_e, out_u, out_sat, out_x):
    """``n_steps`` periods of the offline loop (the module docstring's six steps).

    ``X`` is the plant's (t, q, dq, P1, P2, z, u, k_i, Ps, P1's clamps, ddq, P2's clamps), updated
    in place;
    ``P, S, O, R`` the ARC's arrays (``law`` LAW_ARC) or ``G, I, Q, R`` the PID's (LAW_PID);
    ``W, WS, E, C`` the guard's watch, ``M, PD, MS, H, WB`` the residual monitor's (each off
    where its ``*_ON`` is 0). Returns (0, n_steps) for a finished run, or the law's code and
    the step it refused (the sample of that step left in ``X``)."""
    t = X[0]
    q = X[1]
    dq = X[2]
    p1 = X[3]
    p2 = X[4]
    z = X[5]
    u_held = X[6]
    ki = X[7]
    ps = X[8]
    clamps1 = 0
    clamps2 = 0
    h = period / substeps
    guard_on = W[W_ON] != 0.0
    monitor_on = M[M_ON] != 0.0
    u_prev = 0.0
    for k in range(n_steps):
        acc = pk.derivatives(t, q, dq, p1, p2, z, ki * u_held, PP)[1]
        if monitor_on and MS[MS_ALARM] == ALARM_NONE:
            monitor_update(t, q, p1, p2, ps, u_prev, M, PD, MS, H, WB)
        if law == LAW_ARC:
            code, u, saturated, _u_unsat = ck.arc_law(t, q, dq, acc, p1, p2, 0.0, 0.0, 0.0, 0.0,
                                                     True, P, S, O, R)
            q_d = O[ck.O_QD]
        else:
            code, u, saturated = ck.pid_step(t, q, dq, 0.0, 0.0, G, I, Q, R)
            q_d = Q[ck.Q_QD]
        if code != 0:
            X[0] = t
            X[1] = q
            X[2] = dq
            X[3] = p1
            X[4] = p2
            X[5] = z
            X[6] = u_held
            X[9] = clamps1
            X[10] = acc
            X[11] = clamps2
            return code, k
        if guard_on and WS[WS_TRIP] == TRIP_NONE:
            found = watch_update(t, u, saturated, W, WS, E, C, S)
            if found != TRIP_NONE:
                WS[WS_TRIP] = found
                WS[WS_TRIP_T] = t
                WS[WS_TRIP_SHARE] = WS[WS_SHARE]
                WS[WS_TRIP_UMEAN] = WS[WS_UMEAN]
        out_t[k] = t
        out_e[k] = q - q_d
        out_u[k] = u
        out_sat[k] = 1.0 if saturated else 0.0
        out_x[k] = ki * u_held
        u_prev = u
        u_held = u
        _t, q, dq, p1, p2, z, n1, n2 = pk.rk4_substeps(t, q, dq, p1, p2, z, ki * u, h, substeps, PP)
        clamps1 += n1
        clamps2 += n2
        t = (k + 1) * period            # plant time on the control grid (InProcessLink.write)
    X[0] = t
    X[1] = q
    X[2] = dq
    X[3] = p1
    X[4] = p2
    X[5] = z
    X[6] = u_held
    X[9] = clamps1
    X[11] = clamps2
    return DONE, n_steps


# --------------------------------------------------------------------------- Python side


def _unwrap(controller: Any) -> tuple[Any, GuardedController | None, MonitoredController | None]:
    monitor = controller if isinstance(controller, MonitoredController) else None
    inner = monitor.inner if monitor is not None else controller
    guard = inner if isinstance(inner, GuardedController) else None
    law = guard.primary if guard is not None else inner
    return law, guard, monitor


def eligible(controller: Any, link: Any, *, telemetry: Any = None, record: bool = False) -> str | None:
    """None when :func:`run` can run this controller on this link, else why not (a sentence)."""
    if telemetry is not None:
        return "telemetry is on"
    if record:
        return "a recording is asked for"
    law, guard, monitor = _unwrap(controller)
    if type(law) not in (AdaptiveRobustController, PidController):
        return f"the law is a {type(law).__name__} (an estimator, the valve-aware law)"
    if guard is not None and guard.policy not in ("watch", "fault"):
        return f"the guard's policy is {guard.policy!r} (a fallback takes over)"
    if monitor is not None and monitor.policy != "watch":
        return f"the residual monitor's policy is {monitor.policy!r}"
    if getattr(link, "injector", None) is not None:
        return "a fault schedule"
    plant = link.plant
    if plant._extended or plant.history is not None:
        return "the plant has a spool, a delay or a history"
    sensors = link.sensors
    if type(sensors).__name__ != "SensorModel" or sensors.params != SensorParams(seed=sensors.params.seed):
        return "the sensors are not the ideal set"
    if plant.t != 0.0 or law._reference is not None:
        return "the run does not start at t = 0"
    q0 = plant.state[0]
    R = ck.reference_parameters(start_from(law.trajectory, 0.0, q0, law.start_blend_s))
    if R[ck.R_KIND] == ck.R_PYTHON:
        return "the reference is not the paper's sine"
    return None


def _guard_arrays(guard: GuardedController | None, period_s: float):
    W = np.zeros(W_COUNT)
    WS = np.zeros(WS_COUNT)
    if guard is None:
        return W, WS, np.zeros((1, E_COUNT)), np.zeros(1)
    w = guard.watch
    p = w.params
    W[W_ON] = 1.0
    W[W_A], W[W_A_MEAN] = w._a, w._a_mean
    W[W_B0], W[W_B1], W[W_B2] = w._b
    W[W_A1], W[W_A2] = w._a1, w._a2
    W[W_LIMIT], W[W_WINDOW], W[W_SAT], W[W_PINNED_S] = (w.band_limit_v, p.window_s, p.saturated_share,
                                                         p.pinned_s)
    bounds = guard._bounds
    W[W_N] = len(bounds)
    E = np.zeros((max(1, len(bounds)), E_COUNT))
    for row, (i, lo, hi, _start) in enumerate(bounds):
        E[row, E_INDEX], E[row, E_LO], E[row, E_HI], E[row, E_SINCE] = i, lo, hi, math.nan
    WS[WS_FIRST] = 1.0
    C = np.zeros(int(p.window_s / period_s) + 4)        # crossings within a window, one a period
    return W, WS, E, C


def _monitor_arrays(monitor: MonitoredController | None, scenario):
    M = np.zeros(M_COUNT)
    MS = np.zeros(MS_COUNT)
    if monitor is None:
        return M, pk.pack_parameters(scenario, scenario.supply.supply_pressure_pa), MS, np.zeros((1, 5)), np.zeros((1, 5))
    m = monitor.monitor
    arm, cyl = m._arm, m._cyl
    M[M_ON], M[M_PERIOD] = 1.0, m.period_s
    M[M_NDIFF], M[M_NWINDOW], M[M_NHOLD] = m._n_diff, m._n_window, m._n_hold
    M[M_Q0], M[M_L13], M[M_LSQ], M[M_L2] = (arm.q0_rad, arm.l1_m * arm.l3_m, arm.l1_m ** 2 + arm.l3_m ** 2,
                                            arm.l2_m)
    M[M_V01], M[M_V02], M[M_A1], M[M_A2] = cyl.v01_m3, cyl.v02_m3, m._a1, m._a2
    M[M_MGL], M[M_J], M[M_B0], M[M_SIGMA0], M[M_SIGMA2] = m._mgl, m._j, m._b0, m._sigma0, m._sigma2
    M[M_ULOAD], M[M_DVISC], M[M_FIXED], M[M_FNOISE] = m._u_load, m._d_viscous, m._fixed_torque, m._force_noise
    M[M_PS], M[M_PR], M[M_EPS], M[M_KI], M[M_KQ], M[M_CT] = m._ps, m._pr, m._eps, m._ki, m._kq, m._ct
    M[M_INVBETA], M[M_UFLOW], M[M_DINVBETA], M[M_DCT] = m._inv_beta, m._u_flow, m._d_inv_beta, m._d_ct
    M[M_SNOISE], M[M_CNOISE] = m._stroke_noise, m._compress_noise
    # the design's friction shape as the plant's kernels take it (friction_n only reads it)
    PD = pk.pack_parameters(scenario, scenario.supply.supply_pressure_pa)
    return M, PD, MS, np.zeros((2 * m._n_diff + 1, 5)), np.zeros((m._n_window + 1, 5))


def _guard_message(guard: GuardedController, code: int, WS: np.ndarray, E: np.ndarray) -> tuple[str, str]:
    """The trip's (reason, message), worded as :meth:`ControllerWatch.update` words them."""
    p = guard.watch.params
    if code == TRIP_SATURATION:
        return ("saturation", f"the command saturated {100 * float(WS[WS_TRIP_SHARE]):.0f} % of the last "
                              f"{p.window_s:g} s")
    if code == TRIP_LIMIT_CYCLE:
        limit = guard.watch.band_limit_v
        return ("limit_cycle", f"u's RMS above {p.band_hz:g} Hz is {float(WS[WS_TRIP_RMS]):.2f} V over the "
                               f"last {p.window_s:g} s (limit {limit:.2f} V): a limit cycle")
    i = int(WS[WS_TRIP_I])
    value, since, t = float(WS[WS_TRIP_VALUE]), float(WS[WS_TRIP_SINCE]), float(WS[WS_TRIP_T])
    lo = float(E[i, E_LO])
    return ("adaptation_pinned", f"estimate {i + 1} has been at its bound "
                                 f"{'low' if value <= lo else 'high'} {value:g} for "
                                 f"{t - since:.2f} s: the model does not explain the rig")


def _monitor_alarm(monitor: MonitoredController, MS: np.ndarray, WB: np.ndarray) -> None:
    """The first alarm into the Python monitor (its message from its own code)."""
    m = monitor.monitor
    code = int(MS[MS_ALARM])
    t = float(MS[MS_ALARM_T])
    m._last_force = tuple(float(v) for v in MS[MS_F0:MS_F7 + 1])
    if code == ALARM_FORCE:
        reason = "model_residual"
        message = m._force_message(*m._last_force)
    else:
        reason = "flow_residual"
        head, n = int(MS[MS_WHEAD]), int(MS[MS_WLEN])
        cap = WB.shape[0]
        m._samples = deque(tuple(float(v) for v in WB[(head + j) % cap]) for j in range(n))
        message = m._flow_message(float(MS[MS_STROKE]), float(MS[MS_FLOWSTROKE]), float(MS[MS_V1]))
    m._t_last = t
    m._raise(t, reason, message)


class CompiledRun:
    """What :func:`run` leaves: the arrays the metrics are computed from."""

    def __init__(self, t_s, e_rad, u_v, saturated, spool_position_m):
        self.t_s, self.e_rad, self.u_v = t_s, e_rad, u_v
        self.saturated, self.spool_position_m = saturated, spool_position_m


def run(controller: Any, link: Any, n_steps: int, scenario: Any) -> CompiledRun:
    """``n_steps`` periods of ``controller`` on ``link`` (an :class:`InProcessLink` at t = 0) in
    one call of :func:`closed_loop` (``scenario``: the controller's, its design model); afterwards the controller, its guard and monitor and the
    plant are where the Python loop leaves them (the law's state, the trip, the alarm, the
    plant's state and clamp count).

    Raises:
        ValueError: :func:`eligible` says no.
        MeasurementError: what the law raises at the step it refuses (as its ``step`` would).
    """
    why = eligible(controller, link)
    if why is not None:
        raise ValueError(f"the compiled loop cannot run this: {why}")
    law, guard, monitor = _unwrap(controller)
    plant = link.plant
    q, dq, p1, p2, z = plant.state
    ps = plant.supply_pressure_pa
    first = Measurement(q, dq, plant.acceleration(), p1, p2, ps)
    # the first step's check and anchoring, as the law's step does them in Python
    if isinstance(law, AdaptiveRobustController):
        law._check(first)
        law._anchor(0.0, first.q_rad)
        kind, P, S, O, R = LAW_ARC, law._P, law._S, law._O, law._R
        G = I = Q = np.zeros(1)
    else:
        if not (math.isfinite(first.q_rad) and math.isfinite(first.dq_rad_s)):
            from controller.errors import MeasurementError
            raise MeasurementError(f"PID: measurement is not finite: {first}")
        law._anchor(0.0, first.q_rad)
        kind, G, I, Q, R = LAW_PID, law._G, law._I, law._Q, law._R
        P = S = O = np.zeros(ck.S_COUNT)
    period = link.period_s
    W, WS, E, C = _guard_arrays(guard, period)
    M, PD, MS, H, WB = _monitor_arrays(monitor, scenario)
    X = np.array([plant.t, q, dq, p1, p2, z, plant.u, plant._ki, ps, 0.0, math.nan, 0.0])
    out = [np.empty(n_steps) for _ in range(5)]
    code, k = closed_loop(int(n_steps), float(period), int(link.substeps), kind, plant._params, X,
                          P, S, O, R, G, I, Q, W, WS, E, C, M, PD, MS, H, WB, *out)
    plant.state = [float(v) for v in X[1:6]]
    plant.t, plant.u = float(X[0]), float(X[6])
    link._steps = int(k)
    n1, n2 = int(X[9]), int(X[11])
    if n1 or n2:
        plant._count_clamps(n1, n2)
    if monitor is not None and MS[MS_ALARM] != ALARM_NONE:
        _monitor_alarm(monitor, MS, WB)
    if guard is not None and WS[WS_TRIP] != TRIP_NONE:
        reason, message = _guard_message(guard, int(WS[WS_TRIP]), WS, E)
        trip_t = float(WS[WS_TRIP_T])
        guard.trip = GuardTrip(trip_t, reason, message, float(WS[WS_TRIP_UMEAN]), guard.policy)
        if guard.policy == "fault" and (code == DONE or trip_t < float(X[0])):
            # the Python loop raises at the trip; the run after it changes nothing of what it says
            guard._notify(trip_t, reason, f"{guard.name} guard ({reason}): {message}")
            raise ControllerGuardTrip(f"{guard.name} guard ({reason}): {message}")
    law._stepped = k > 0
    law._signals = None
    if code != DONE:
        t = float(X[0])
        m = Measurement(float(X[1]), float(X[2]), float(X[10]), float(X[3]), float(X[4]), ps)
        if kind == LAW_ARC:
            law._raise(int(code), t, m)
        from controller.errors import MeasurementError
        if code == ck.NOT_FINITE:
            raise MeasurementError(f"PID: measurement is not finite: {m}")
        raise MeasurementError(f"PID: time went backwards ({float(I[ck.I_TPREV])} -> {t})")
    return CompiledRun(*out)
