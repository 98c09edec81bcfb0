"""The compiled offline loop (issue 22): sensors, estimator, law, watches and plant of a whole
run in one kernel call, for the runs that need no telemetry (campaigns, ``hil margins``,
``hil tune``, the study's sweep, and with their recordings the study's runs).

:func:`closed_loop` (the paper's run) and :func:`rig_loop` (everything else it runs: the rig's)
are :func:`hil.loops.lockstep.run_lockstep` over the in-process link
(:class:`hil.loops.inprocess.InProcessLink`) with its controller stack
(:func:`hil.loops.residuals.monitored` over :func:`hil.loops.guard.guarded` over the law, the
estimator in front of it where the scenario has one), period after period, in the same order
and with the same kernels the Python loop calls:

1. the sample: the ideal sensor set (the plant's state, the acceleration of eq. (5) under the
   held input, :func:`plant_emulator.kernels.derivatives`, the supply pressure) or the rig's
   (:func:`sensor_measure`, :class:`plant_emulator.sensors.SensorModel` line by line: the
   encoder's latency and sample instants on the plant's sub-step history, the gyro's latency
   and bias, the transducers' lag, calibration, white noise and steps), and the valve's spool
   position where it reports it;
2. the residual monitor's update on it (``watch``; :class:`hil.loops.residuals.ResidualMonitor`,
   its force balance of eq. (5) and its chamber-1 flow balance of eq. (9) line by line);
3. the estimator (:func:`controller.kernels.estimator_update`: the Kalman filter or the ESO,
   the pressure observer on its spool model), then the law: :func:`controller.kernels.arc_law`
   (eqs. 24-45), the valve-aware law (:func:`controller.kernels.valve_aware_step`, with
   :meth:`controller.valve_aware.ValveAwareArc.step`'s own checks and spool advance) or
   :func:`controller.kernels.pid_step`;
4. the guard's watch (``watch``; :class:`hil.loops.guard.ControllerWatch` line by line);
5. what the metrics need (t, e = q - q_d on the true and on the measured angle, u, saturated,
   x_v), kept in arrays, and with a recording the period's row
   (:meth:`hil.loops.recording.Recorder.record`'s 40 columns, :func:`record_period`, into one
   (periods, columns) float64 array allocated before the run);
6. the plant over the period: the paper's RK4 (:func:`plant_emulator.kernels.rk4_substeps`) or,
   with a spool, a transport delay or a sub-step history, :func:`plant_advance_extended`
   (:meth:`~plant_emulator.plant.HydraulicArmPlant._advance_extended` line by line); its time
   put back on the control grid.

The sensors' white noise comes from the model's own ``random.Random``: every sample's draws are
made before the run in the order :meth:`~plant_emulator.sensors.SensorModel.measure` makes
them (``rng.gauss(0.0, sigma)`` channel by channel; its uniforms by the same ``rng.random()``
calls, the normals from them by random.Random.gauss's own arithmetic, compiled:
:func:`gauss_draws`), so they are the same numbers, and the stream is left where the Python
loop leaves it (its cached normal included; redrawn from its saved state up to the sample a run
stopped at). Python's ``round`` of the steps is np.rint (both round
half to even, exactly). The metrics are then computed from the arrays by the same functions as
the Python loop's (:func:`hil.loops.metrics.tracking_metrics`,
:func:`~hil.loops.metrics.command_metrics`), and a watch's first trip or alarm and a refusal of
the estimator or the law get their message from the Python classes' own code; so a run gives
its metrics, its recording (every column, bit for bit), its guard trip, its residual alarm and
its MeasurementError to the last digit either way (tests/hil/loops/test_offline_compiled.py holds
them equal, and the states the run leaves: plant, history, sensors' lag and random stream,
estimator, law). With a recording the metrics come from its columns, as the Python loop's do. numba compiles
without ``fastmath`` (:mod:`controller.jit`).

What it runs (:func:`eligible` says why not, and :func:`hil.loops.offline.run_offline` then
runs the Python loop): the paper's law (ARCBF, ARCF, ARCB), the valve-aware law and the PID,
with the Kalman filter or the ESO in front or no estimator, the paper's sine as the reference
(blended or not), any :class:`~plant_emulator.sensors.SensorModel` set, the ideal valve or the
spool with its rate limit and transport delay, no fault schedule, the guard ``watch``,
``fault`` (the run stops at the trip, and its ControllerGuardTrip is raised) or ``off``, the
residual monitor ``watch`` or ``off``, with a recording or without. Not: telemetry, a fault schedule, a
fallback that takes over (``pid``, ``hold``), the residual monitor's ``fault`` policy, the other
estimators (difference, savgol, levant), the motion references (hold, move, table, sequence).

Speed (rig.toml at 1 kHz, 20 s of Case 1, the residual monitor watching, real time per core,
both loops one after the other in each of nine rounds on a shared 2-core host; docs/measurements.md):
ARCBF 91-164x compiled against 7.5-10.2x by the Python loop, PID 84-184x against 9.7-14.5x.
Issue 22's aim, 150x, is met in the quietest rounds only (ARCBF two of nine, PID three). About half of a period's work is the
plant's 7-state RK4 (8 sub-steps, 32 evaluations of eqs. 5-9: 4.9 of ARCBF's 8.3 us, loaded),
most of the rest the estimator, the sensors and the law. Recording on (``hil benchmark``, two runs
on a loaded host, paper and rig, ARCBF and PID): 73-192x compiled against 5.1-9.9x by the Python
loop (issue 22's aim: 40x); the recording costs the compiled loop 1-5 % (medians of five). The
first run after an install compiles :func:`rig_loop` in about 10 s.
"""

from __future__ import annotations

import math
import random
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from controller import kernels as ck
from controller.arc import AdaptiveRobustController
from controller.errors import ArcHilError, MeasurementError
from controller.estimation import EstimatingController, KalmanEstimator, LinearEso
from controller.jit import COMPILED, compiled
from controller.pid import PidController
from controller.trajectory import start_from
from controller.types import Measurement, ValveCommand
from controller.valve_aware import ValveAwareArc
from hil.loops.guard import (
    LIMIT_CYCLE_SWINGS,
    PINNED_TRAVEL,
    ControllerGuardTrip,
    GuardedController,
    GuardTrip,
)
from hil.loops.recording import ARC_COLUMNS, BASE_COLUMNS, COLUMNS, RIG_COLUMNS, Recording
from hil.loops.residuals import MAX_GAP_PERIODS, MonitoredController
from plant_emulator import kernels as pk
from plant_emulator import sensors as sensor_models
from plant_emulator.sensors import _INSTANT_SLACK as INSTANT_SLACK
from plant_emulator.sensors import SensorModel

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
 M_KI, M_KQ, M_CT, M_INVBETA, M_UFLOW, M_DINVBETA, M_DCT, M_SNOISE, M_CNOISE, M_FLOWOK,
 M_COUNT) = range(36)
(MS_HAS_T, MS_TLAST, MS_HHEAD, MS_HLEN, MS_WHEAD, MS_WLEN, MS_FLOW, MS_ABS, MS_LEAK, MS_NF, MS_NV,
 MS_ALARM, MS_ALARM_T, MS_F0, MS_F1, MS_F2, MS_F3, MS_F4, MS_F5, MS_F6, MS_F7,
 MS_STROKE, MS_FLOWSTROKE, MS_V1, MS_COUNT) = range(25)

#: What the kernel returns first: 0 (the run finished) or the law's code at the step it refused.
DONE = 0


def _drop_stale_cache(cache: Path) -> None:
    """numba's cache checks only the source file of a cached function, not the files of the
    kernels it calls (controller/kernels.py, plant_emulator/kernels.py, whose code and
    constants it compiles in): this module's cached kernels in ``cache`` (numba's cache
    directory of this module) are dropped when those change."""
    import hashlib

    here = Path(__file__).resolve()
    digest = hashlib.sha256(b"".join(Path(m.__file__).read_bytes()
                                     for m in (ck, pk, sensor_models))).hexdigest()
    stamp = cache / f"{here.stem}.kernels-digest"
    try:
        if stamp.read_text() == digest:
            return
    except OSError:
        pass
    try:
        for f in cache.glob(f"{here.stem}.*.nb[ic]"):
            f.unlink()
        cache.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest)
    except OSError:                                   # a read-only install: numba caches elsewhere
        pass


def _numba_cache_dir(dispatcher: Any) -> Path:
    """Where numba caches this module's kernels: ``NUMBA_CACHE_DIR``'s tree when it is set, else
    ``__pycache__`` beside this file (or the user-wide cache of a read-only install)."""
    try:
        return Path(dispatcher._cache._cache_path)
    except AttributeError:                # numba's internals moved: its default place
        return Path(__file__).resolve().parent / "__pycache__"


def rig_loop_uncached() -> bool:
    """Whether numba's cache holds no fresh copy of :func:`rig_loop` (the first run after an
    install or a change of the kernels: it will compile). False where that cannot be told."""
    if not COMPILED:
        return False
    try:                     # numba's own index of the kernel's cache: empty if absent or stale
        return not rig_loop._cache._cache_file._load_index()
    except Exception:        # noqa: BLE001 - numba's internals moved: say nothing is known
        return False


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
    """:func:`monitor_update_at` with the valve's spool unreported (x_v = k_i u of the command
    that acted)."""
    return monitor_update_at(t, q, p1, p2, ps, math.nan, u_prev, M, PD, MS, H, WB)


@compiled
def monitor_update_at(t, q, p1, p2, ps, x_v_m, u_prev, M, PD, MS, H, WB):
    """One period of the residual monitor (ResidualMonitor.update): the sample (q, P1, P2, Ps as
    measured, NaN channels not used; ``x_v_m`` the valve's reported spool position, NaN: none,
    then k_i u of the command that acted where the design has no spool, else no flow balance);
    returns the first alarm's code or 0. ``H``: the angles' ring (t, q, P1, P2, dx_p/dq),
    ``WB``: the flow window's ring."""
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
    x_v = x_v_m
    if x_v != x_v:
        if M[M_FLOWOK] == 0.0:
            return ALARM_NONE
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


#: The law's kind in :func:`rig_loop` besides LAW_ARC and LAW_PID: the valve-aware law.
LAW_VALVE_AWARE = 2
#: Where each block of the recording's row starts (:data:`hil.loops.recording.COLUMNS`: its
#: BASE_COLUMNS, ARC_COLUMNS, RIG_COLUMNS, in their order; :func:`record_period` writes them).
REC_ARC, REC_RIG, REC_COUNT = len(BASE_COLUMNS), len(BASE_COLUMNS) + len(ARC_COLUMNS), len(COLUMNS)
if (len(BASE_COLUMNS), len(ARC_COLUMNS), len(RIG_COLUMNS)) != (12, 21, 7):   # pragma: no cover
    raise ImportError("hil.loops.recording's columns changed: record_period writes 12 + 21 + 7")


@compiled
def record_period(row, t, q, dq, ddq, p1, p2, u, saturated, z, law_dq, law_ddq, q_true, dq_true,
                  ddq_true, x_v, law, O, V, Q):
    """One period's row of the recording (``row``: one row of the (periods, columns) array), as
    :meth:`hil.loops.recording.Recorder.record` makes it from the sample (t, the measured q..P2,
    the truth z, q, dq, ddq and the spool position ``x_v``), the command (u, saturated), the law's
    input (its dq, ddq: the estimator's where one is in front) and the law's signals (the ARC's
    ``O``, the valve-aware law's ``V`` beside it, the PID's ``Q``: ArcSignals and PidSignals read
    from the same arrays; NaN where a law has no such term)."""
    nan = math.nan
    if law == LAW_PID:
        q_d = Q[ck.Q_QD]
        u_unsat = Q[ck.Q_UUNSAT]
    elif law == LAW_VALVE_AWARE:
        q_d = V[ck.V_QD]
        u_unsat = V[ck.V_UUNSAT]
    else:
        q_d = O[ck.O_QD]
        u_unsat = O[ck.O_UUNSAT]
    row[0] = t                                 # BASE_COLUMNS
    row[1] = q
    row[2] = q_d
    row[3] = q - q_d
    row[4] = dq
    row[5] = ddq
    row[6] = p1
    row[7] = p2
    row[8] = u
    row[9] = u_unsat
    row[10] = 1.0 if saturated else 0.0
    row[11] = z
    a = REC_ARC                                # ARC_COLUMNS: e1 .. z_hat2, u_a, u_s; region; D1n, D2n; x_vd, x_c, x_v_hat
    if law == LAW_PID:
        for j in range(REC_RIG - REC_ARC):
            row[a + j] = nan
    else:
        for j in range(ck.O_UUNSAT - ck.O_E1):
            row[a + j] = O[ck.O_E1 + j]
        row[a + 15] = float(int(O[ck.O_REGION]))
        row[a + 16] = O[ck.O_D1N]
        row[a + 17] = O[ck.O_D2N]
        if law == LAW_VALVE_AWARE:
            row[a + 18] = V[ck.V_XVD]
            row[a + 19] = V[ck.V_XC]
            row[a + 20] = V[ck.V_XVHAT]
        else:
            row[a + 18] = nan
            row[a + 19] = nan
            row[a + 20] = nan
    r = REC_RIG                                # RIG_COLUMNS
    row[r] = law_dq
    row[r + 1] = law_ddq
    row[r + 2] = q_true
    row[r + 3] = q_true - q_d
    row[r + 4] = dq_true
    row[r + 5] = ddq_true
    row[r + 6] = x_v


@compiled
def closed_loop(n_steps, period, substeps, law, PP, X, P, S, O, R, G, I, Q,
                W, WS, E, C, M, PD, MS, H, WB, out_t, out_e, out_u, out_sat, out_x, REC):
    """``n_steps`` periods of the offline loop (the module docstring's six steps).

    ``X`` is the plant's (t, q, dq, P1, P2, z, u, k_i, Ps, P1's clamps, ddq, P2's clamps), updated
    in place;
    ``P, S, O, R`` the ARC's arrays (``law`` LAW_ARC) or ``G, I, Q, R`` the PID's (LAW_PID);
    ``W, WS, E, C`` the guard's watch, ``M, PD, MS, H, WB`` the residual monitor's (each off
    where its ``*_ON`` is 0); ``REC`` the recording, a row a period (:func:`record_period`), or
    none (0 rows). Returns (0, n_steps) for a finished run, or the law's code and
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
    recording = REC.shape[0] > 0
    u_prev = 0.0
    code = DONE
    steps = n_steps
    for k in range(n_steps):
        acc = pk.derivatives(t, q, dq, p1, p2, z, ki * u_held, PP)[1]
        if monitor_on and MS[MS_ALARM] == ALARM_NONE:
            monitor_update(t, q, p1, p2, ps, u_prev, M, PD, MS, H, WB)
        if law == LAW_ARC:
            # bool(), int(): a plain argument, not a literal one, so that a kernel called with a
            # constant compiles once for every caller (not once per constant: issue 22)
            code, u, saturated, _u_unsat = ck.arc_law(t, q, dq, acc, p1, p2, 0.0, 0.0, 0.0, 0.0,
                                                     bool(True), P, S, O, R)
            q_d = O[ck.O_QD]
        else:
            code, u, saturated = ck.pid_step(t, q, dq, 0.0, 0.0, G, I, Q, R)
            q_d = Q[ck.Q_QD]
        if code != 0:
            X[10] = acc
            steps = k
            break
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
        if recording:                   # the ideal sensors: the sample is the truth
            record_period(REC[k], t, q, dq, acc, p1, p2, u, saturated, z, dq, acc, q, dq, acc,
                          ki * u_held, law, O, O, Q)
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
    return code, steps


# --------------------------------------------------------------------------- the rig's loop

#: Where :func:`rig_loop` stopped (its first return value): the run finished, a sensor's value
#: could not be rounded (Python's round raises), the estimator refused the sample, the law
#: refused it, the guard tripped with the ``fault`` policy, the valve's command queue overflowed.
(STOP_DONE, STOP_SENSOR, STOP_ESTIMATOR, STOP_LAW, STOP_TRIP, STOP_QUEUE) = range(6)
#: The valve-aware law's own refusal (its step's "time went backwards", before its kernel).
VA_TIME_BACKWARDS = 20

# the plant beyond the paper's valve (XP_*: parameters, XS_*: state) and its rings
(XP_EXT, XP_SPOOL, XP_WN2, XP_CDAMP, XP_VMAX, XP_DELAY, XP_HIST, XP_KI, XP_REPORTED,
 XP_COUNT) = range(10)
(XS_XV, XS_VV, XS_UA, XS_QHEAD, XS_QLEN, XS_HHEAD, XS_HLEN, XS_HCOUNT, XS_COUNT) = range(9)
#: Columns of the plant's sub-step history (:data:`plant_emulator.plant.HISTORY_FIELDS`).
HB_T, HB_Q, HB_DQ, HB_P1, HB_P2, HB_XV = range(6)

# the sensor model (SN_*: parameters, SS_*: state; D: the noise draws, one row a sample)
(SN_IDEAL, SN_HAS_DQ, SN_HAS_DDQ, SN_HAS_PS, SN_QSTEP, SN_QLAT, SN_QPER, SN_QNOW, SN_DQLAT,
 SN_TAU, SN_HISTORY, SN_CAL, SN_OFF1, SN_OFF2, SN_OFFS, SN_GAIN1, SN_GAIN2, SN_GAINS, SN_BIAS,
 SN_DRAW_Q, SN_DRAW_DQ, SN_DRAW_DDQ, SN_DRAW_P, SN_DRAW_PS, SN_RSTEP, SN_ASTEP, SN_PSTEP,
 SN_COUNT) = range(28)
(SS_STARTED, SS_SEEN, SS_T0, SS_U1, SS_U2, SS_Y1, SS_Y2, SS_DT, SS_A, SS_C, SS_GAPS, SS_ERR,
 SS_COUNT) = range(13)
#: The sensor channels in the order the white noise is drawn (D's columns).
CH_Q, CH_DQ, CH_DDQ, CH_P1, CH_P2, CH_PS = range(6)

# the valve-aware law's step beyond its arrays (LV_*) and the loop's carried values (LX_*)
(LV_INVERT, LV_FEEDBACK, LV_CKI, LV_CKQ, LV_CSEPS, LV_DELAY, LV_PERIOD, LV_HAS_T, LV_T,
 LV_HAS_CMD, LV_U, LV_SAT, LV_TLAW, LV_COUNT) = range(14)
#: LX_RAW, LX_LAW, LX_LAST: 7 values each, (q, dq, ddq, P1, P2, Ps, x_v) of the sample, of the
#: law's input at the step that stopped, and of the last law input it stepped with.
(LX_UEST, LX_UMON, LX_STOP_TRIP, LX_T, LX_TEST) = range(5)
LX_RAW, LX_LAW, LX_LAST = 5, 12, 19
LX_COUNT = 26


@compiled
def _round_to(value, step):
    """``round(value / step) * step`` as Python computes it (round half to even; an exact
    operation, so np.rint gives the same integer; + 0.0: Python's int 0 has no sign). Returns
    (value, whether it was finite: Python's round raises on NaN and infinity)."""
    x = value / step
    if not math.isfinite(x):
        return value, False
    return (np.rint(x) + 0.0) * step, True


#: random.Random.gauss's 2 pi (random.TWOPI).
TWOPI = random.TWOPI


@compiled
def gauss_draws(U, pending, sigmas, out):
    """``out[i] = rng.gauss(0.0, sigmas[i % len(sigmas)])`` for a ``random.Random`` whose next
    uniforms ``rng.random()`` are ``U`` and whose cached normal (``gauss_next``) is ``pending``
    (NaN: none), as random.Random.gauss computes it: a pair of normals from each pair of
    uniforms, cos(2 pi x) sqrt(-2 log(1 - y)) first, the sin one kept for the next call (the
    same libm functions). Returns the normal left cached at the end (NaN: none)."""
    total = out.shape[0]
    m = sigmas.shape[0]
    i = 0
    if pending == pending and total > 0:
        out[0] = 0.0 + pending * sigmas[0]
        i = 1
    j = 0
    left = math.nan
    while i < total:
        x2pi = U[j] * TWOPI
        g2rad = math.sqrt(-2.0 * math.log(1.0 - U[j + 1]))
        j += 2
        out[i] = 0.0 + (math.cos(x2pi) * g2rad) * sigmas[i % m]
        i += 1
        second = math.sin(x2pi) * g2rad
        if i < total:
            out[i] = 0.0 + second * sigmas[i % m]
            i += 1
        else:
            left = second
    return left


@compiled
def _history_at(HB, head, n, s, col, SS):
    """SensorModel._at on the ring ``HB`` (oldest at ``head``, ``n`` entries): q (``col``
    HB_Q, cubic Hermite with dq) or dq (HB_DQ, linear) at plant time ``s``."""
    cap = HB.shape[0]
    last = (head + n - 1) % cap
    if s >= HB[last, HB_T]:
        return HB[last, col]
    i = -1
    while -i < n and HB[(head + n + i - 1) % cap, HB_T] > s:
        i -= 1
    if -i >= n:                                   # s is at or before the oldest entry
        if s < HB[head, HB_T] and HB[head, HB_T] > 0.0:
            SS[SS_GAPS] += 1.0
        return HB[head, col]
    e0 = (head + n + i - 1) % cap
    e1 = (head + n + i) % cap
    dt = HB[e1, HB_T] - HB[e0, HB_T]
    th = (s - HB[e0, HB_T]) / dt
    if th < INSTANT_SLACK:
        return HB[e0, col]
    if th > 1.0 - INSTANT_SLACK:
        return HB[e1, col]
    if col == HB_DQ:
        return HB[e0, HB_DQ] + th * (HB[e1, HB_DQ] - HB[e0, HB_DQ])
    one = 1.0 - th
    return ((1.0 + 2.0 * th) * one * one * HB[e0, HB_Q] + th * one * one * dt * HB[e0, HB_DQ]
            + th * th * (3.0 - 2.0 * th) * HB[e1, HB_Q] - th * th * one * dt * HB[e1, HB_DQ])


@compiled
def _lagged(HB, head, n, count, SN, SS):
    """SensorModel._lagged on the ring: (P1, P2) through the transducers' first-order lag,
    brought up to the newest sub-step."""
    cap = HB.shape[0]
    if SS[SS_STARTED] == 0.0:                     # the first sample of this plant: settled
        SS[SS_STARTED] = 1.0
        SS[SS_SEEN] = count - n + 1
        SS[SS_T0] = HB[head, HB_T]
        SS[SS_U1] = HB[head, HB_P1]
        SS[SS_U2] = HB[head, HB_P2]
        SS[SS_Y1] = HB[head, HB_P1]
        SS[SS_Y2] = HB[head, HB_P2]
    new = int(count - SS[SS_SEEN])
    if new > n:
        SS[SS_GAPS] += 1.0
        new = n
    if new > 0:
        tau = SN[SN_TAU]
        t0 = SS[SS_T0]
        u1 = SS[SS_U1]
        u2 = SS[SS_U2]
        y1 = SS[SS_Y1]
        y2 = SS[SS_Y2]
        for p in range(n - new, n):
            e = (head + p) % cap
            t1 = HB[e, HB_T]
            v1 = HB[e, HB_P1]
            v2 = HB[e, HB_P2]
            dt = t1 - t0
            if dt <= 0.0:
                t0 = t1
                u1 = v1
                u2 = v2
                continue
            if dt != SS[SS_DT]:
                a = math.exp(-dt / tau)
                SS[SS_DT] = dt
                SS[SS_A] = a
                SS[SS_C] = tau / dt * (1.0 - a)
            a = SS[SS_A]
            c = SS[SS_C]
            y1 = v1 + (y1 - u1) * a - (v1 - u1) * c
            y2 = v2 + (y2 - u2) * a - (v2 - u2) * c
            t0 = t1
            u1 = v1
            u2 = v2
        SS[SS_T0] = t0
        SS[SS_U1] = u1
        SS[SS_U2] = u2
        SS[SS_Y1] = y1
        SS[SS_Y2] = y2
        SS[SS_SEEN] = count
    return SS[SS_Y1], SS[SS_Y2]


@compiled
def _channel(value, draw, noisy, step, SS):
    """plant_emulator.sensors._channel on one channel: its white noise ``draw`` added where the
    channel is ``noisy``, then ``round(value / step) * step`` where ``step`` > 0 (:func:`_round_to`).
    Returns (the value, whether Python's round takes it; where not, the value in SS_ERR)."""
    if noisy:
        value += draw
    if step > 0.0:
        value, ok = _round_to(value, step)
        if not ok:
            SS[SS_ERR] = value
        return value, ok
    return value, True


@compiled
def sensor_measure(t, q, dq, acc, p1, p2, ps, draws, HB, head, n, count, SN, SS):
    """SensorModel.measure: the sample (q, dq, ddq, P1, P2, Ps) of the plant at grid time ``t``
    (its state q..P2, its acceleration ``acc``, supply Ps, its sub-step history in ``HB``),
    ``draws`` this sample's white noise (D's row: drawn beforehand from the model's own
    ``random.Random``, in its order). Returns (0 or 1 + the channel whose rounding Python's
    round refuses, its value in SS_ERR; then the six values)."""
    nan = math.nan
    if SN[SN_IDEAL] != 0.0:
        return 0, q, dq, acc, p1, p2, ps
    if SN[SN_HISTORY] != 0.0:
        if SN[SN_QNOW] == 0.0:
            s = t - SN[SN_QLAT]
            if SN[SN_QPER] > 0.0:
                s = math.floor(s / SN[SN_QPER] + INSTANT_SLACK) * SN[SN_QPER]
            q = _history_at(HB, head, n, s, int(HB_Q), SS)
        if SN[SN_DQLAT] > 0.0:
            dq = _history_at(HB, head, n, t - SN[SN_DQLAT], int(HB_DQ), SS)
        if SN[SN_TAU] > 0.0:
            p1, p2 = _lagged(HB, head, n, count, SN, SS)
    if SN[SN_HAS_DQ] != 0.0 and SN[SN_BIAS] != 0.0:
        dq += SN[SN_BIAS]
    if SN[SN_CAL] != 0.0:
        p1 = SN[SN_OFF1] + (1.0 + SN[SN_GAIN1]) * p1
        p2 = SN[SN_OFF2] + (1.0 + SN[SN_GAIN2]) * p2
        ps = SN[SN_OFFS] + (1.0 + SN[SN_GAINS]) * ps
    # the channels in the order the noise is drawn (q, dq, ddq, P1, P2, Ps)
    q, ok = _channel(q, draws[CH_Q], SN[SN_DRAW_Q] != 0.0, SN[SN_QSTEP], SS)
    if not ok:
        return 1 + CH_Q, q, dq, acc, p1, p2, ps
    m_dq = nan
    if SN[SN_HAS_DQ] != 0.0:
        m_dq, ok = _channel(dq, draws[CH_DQ], SN[SN_DRAW_DQ] != 0.0, SN[SN_RSTEP], SS)
        if not ok:
            return 1 + CH_DQ, q, m_dq, acc, p1, p2, ps
    m_ddq = nan
    if SN[SN_HAS_DDQ] != 0.0:
        m_ddq, ok = _channel(acc, draws[CH_DDQ], SN[SN_DRAW_DDQ] != 0.0, SN[SN_ASTEP], SS)
        if not ok:
            return 1 + CH_DDQ, q, m_dq, m_ddq, p1, p2, ps
    p1, ok = _channel(p1, draws[CH_P1], SN[SN_DRAW_P] != 0.0, SN[SN_PSTEP], SS)
    if not ok:
        return 1 + CH_P1, q, m_dq, m_ddq, p1, p2, ps
    p2, ok = _channel(p2, draws[CH_P2], SN[SN_DRAW_P] != 0.0, SN[SN_PSTEP], SS)
    if not ok:
        return 1 + CH_P2, q, m_dq, m_ddq, p1, p2, ps
    m_ps = nan
    if SN[SN_HAS_PS] != 0.0:
        m_ps, ok = _channel(ps, draws[CH_PS], SN[SN_DRAW_PS] != 0.0, SN[SN_PSTEP], SS)
        if not ok:
            return 1 + CH_PS, q, m_dq, m_ddq, p1, p2, m_ps
    return 0, q, m_dq, m_ddq, p1, p2, m_ps


@compiled
def _history_append(HB, XS, t, q, dq, p1, p2, xv):
    cap = HB.shape[0]
    head = int(XS[XS_HHEAD])
    n = int(XS[XS_HLEN])
    if n < cap:
        pos = (head + n) % cap
        XS[XS_HLEN] = n + 1
    else:
        pos = head
        XS[XS_HHEAD] = (head + 1) % cap
    HB[pos, HB_T] = t
    HB[pos, HB_Q] = q
    HB[pos, HB_DQ] = dq
    HB[pos, HB_P1] = p1
    HB[pos, HB_P2] = p2
    HB[pos, HB_XV] = xv
    XS[XS_HCOUNT] += 1.0


@compiled
def plant_advance_extended(t, q, dq, p1, p2, z, u, h, substeps, XP, XS, PQ, HB, PP):
    """HydraulicArmPlant._advance_extended over one period from grid time ``t`` with ``u``
    given: the transport delay's queue (``PQ``: (plant time to apply it, u), a ring), the
    spool's 7-state RK4 or the arm's 5 at x_v = k_i u_applied, the sub-step history. Returns
    (q, dq, P1, P2, z, clamps of P1, clamps of P2, whether the queue had room)."""
    half = 0.5 * h
    qcap = PQ.shape[0]
    qhead = int(XS[XS_QHEAD])
    qlen = int(XS[XS_QLEN])
    if XP[XP_DELAY] > 0.0:
        last = PQ[(qhead + qlen - 1) % qcap, 1] if qlen > 0 else XS[XS_UA]
        if u != last:
            if qlen >= qcap:
                return q, dq, p1, p2, z, 0, 0, False
            pos = (qhead + qlen) % qcap
            PQ[pos, 0] = t + XP[XP_DELAY]
            PQ[pos, 1] = u
            qlen += 1
        ua = XS[XS_UA]
    else:
        ua = u
    ki = XP[XP_KI]
    spool_on = XP[XP_SPOOL] != 0.0
    history = XP[XP_HIST] != 0.0
    wn2 = XP[XP_WN2]
    c_damp = XP[XP_CDAMP]
    vmax = XP[XP_VMAX]
    xv = XS[XS_XV]
    vv = XS[XS_VV]
    n1 = 0
    n2 = 0
    for _ in range(substeps):
        while qlen > 0 and PQ[qhead, 0] <= t + half:
            ua = PQ[qhead, 1]
            qhead = (qhead + 1) % qcap
            qlen -= 1
        xc = ki * ua
        if spool_on:
            q, dq, p1, p2, z, xv, vv, c1, c2 = pk.rk4_spool_substep(t, q, dq, p1, p2, z, xv, vv, xc, h,
                                                                    wn2, c_damp, vmax, PP)
            t += h
        else:
            xv = xc
            t, q, dq, p1, p2, z, c1, c2 = pk.rk4_substeps(t, q, dq, p1, p2, z, xv, h, int(1), PP)
        n1 += c1
        n2 += c2
        if history:
            _history_append(HB, XS, t, q, dq, p1, p2, xv)
    XS[XS_QHEAD] = qhead
    XS[XS_QLEN] = qlen
    XS[XS_UA] = ua
    XS[XS_XV] = xv
    XS[XS_VV] = vv
    return q, dq, p1, p2, z, n1, n2, True


@compiled
def _spool_position(u_held, XP, XS):
    """HydraulicArmPlant.spool_position_m: the spool's state, k_i times the applied command
    (a delay, a history), or k_i u."""
    if XP[XP_SPOOL] != 0.0:
        return XS[XS_XV]
    if XP[XP_EXT] != 0.0:
        return XP[XP_KI] * XS[XS_UA]
    return XP[XP_KI] * u_held


@compiled
def rig_loop(n_steps, period, substeps, law, estimate, PP, X, XP, XS, PQ, HB, SN, SS, D,
             P, S, O, R, SPL, CF, PX, PV, V, LV, G, I, Q,
             EP, ES, CP, OB, SPE, LS, LX,
             W, WS, E, C, M, PD, MS, H, WB,
             out_t, out_e, out_em, out_u, out_sat, out_x, REC):
    """``n_steps`` periods of the offline loop on any plant, sensor set and estimator of the
    compiled kinds (the module docstring's steps, with the sensor model's sample, the estimator
    in front of the law and the valve-aware law).

    ``X`` the plant's (t, q, dq, P1, P2, z, u, k_i, Ps, P1's clamps, -, P2's clamps), ``XP, XS,
    PQ, HB`` its spool, delay queue and history; ``SN, SS, D`` the sensor model and its noise;
    ``P, S, O, R`` the ARC's arrays (and ``SPL, CF, PX, PV, V, LV`` the valve-aware law's) or
    ``G, I, Q, R`` the PID's; ``EP, ES, CP, OB, SPE, LS`` the estimator's (``estimate`` 1) and
    ``LX`` what the loop carries between periods (the commands each wrapper holds, the failing
    sample); ``REC`` the recording, a row a period (:func:`record_period`), or none (0 rows).
    Returns (STOP_*, the law's or the estimator's code, the step)."""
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
    extended = XP[XP_EXT] != 0.0
    reported = XP[XP_REPORTED] != 0.0
    recording = REC.shape[0] > 0
    # the acceleration: the ideal set's and an accelerometer's sample, a recording's truth
    need_acc = SN[SN_IDEAL] != 0.0 or SN[SN_HAS_DDQ] != 0.0 or recording
    stop = STOP_DONE
    code = 0
    steps = n_steps
    for k in range(n_steps):
        # the sample (InProcessLink.read)
        x_pos = _spool_position(u_held, XP, XS)
        acc = 0.0
        if need_acc:
            acc = pk.derivatives(t, q, dq, p1, p2, z, x_pos if extended else ki * u_held, PP)[1]
        sc, mq, mdq, mddq, mp1, mp2, mps = sensor_measure(
            t, q, dq, acc, p1, p2, ps, D[k], HB, int(XS[XS_HHEAD]), int(XS[XS_HLEN]), XS[XS_HCOUNT], SN, SS)
        x_v_m = x_pos if reported else math.nan
        LX[LX_T] = t
        LX[LX_RAW] = mq
        LX[LX_RAW + 1] = mdq
        LX[LX_RAW + 2] = mddq
        LX[LX_RAW + 3] = mp1
        LX[LX_RAW + 4] = mp2
        LX[LX_RAW + 5] = mps
        LX[LX_RAW + 6] = x_v_m
        if sc != 0:
            stop = STOP_SENSOR
            code = sc
            steps = k
            break
        # the residual monitor, on the sample as measured
        if monitor_on and MS[MS_ALARM] == ALARM_NONE:
            monitor_update_at(t, mq, mp1, mp2, mps, x_v_m, LX[LX_UMON], M, PD, MS, H, WB)
        # the estimator in front of the law
        lq = mq
        ldq = mdq
        lddq = mddq
        lp1 = mp1
        lp2 = mp2
        lps = mps
        if estimate != 0:
            ec = ck.estimator_update(t, mq, mdq, mddq, mp1, mp2, mps, x_v_m, LX[LX_UEST], EP, ES, CP, OB,
                                     SPE, LS)
            if ec != 0:
                stop = STOP_ESTIMATOR
                code = ec
                steps = k
                break
            ldq = ES[ck.ES_OUT_DQ]
            lddq = ES[ck.ES_OUT_DDQ]
            lp1 = ES[ck.ES_OUT_P1]
            lp2 = ES[ck.ES_OUT_P2]
            lps = ES[ck.ES_OUT_PS]
        LX[LX_TEST] = t
        LX[LX_LAW] = lq
        LX[LX_LAW + 1] = ldq
        LX[LX_LAW + 2] = lddq
        LX[LX_LAW + 3] = lp1
        LX[LX_LAW + 4] = lp2
        LX[LX_LAW + 5] = lps
        LX[LX_LAW + 6] = x_v_m
        # the law
        saturated = False
        u = 0.0
        if law == LAW_ARC:
            code, u, saturated, _u_unsat = ck.arc_law(t, lq, ldq, lddq, lp1, lp2, 0.0, 0.0, 0.0, 0.0,
                                                     bool(True), P, S, O, R)
            q_d = O[ck.O_QD]
        elif law == LAW_PID:
            code, u, saturated = ck.pid_step(t, lq, ldq, 0.0, 0.0, G, I, Q, R)
            q_d = Q[ck.Q_QD]
        else:                                       # ValveAwareArc.step
            code = ck.check_measurement(lq, ldq, lddq, lp1, lp2, P)
            held = False
            advance = 0
            if code == 0 and LV[LV_HAS_T] != 0.0:
                dt = t - LV[LV_T]
                if dt < 0.0:
                    code = VA_TIME_BACKWARDS
                elif dt == 0.0 and LV[LV_HAS_CMD] != 0.0:
                    held = True
                    u = LV[LV_U]
                    saturated = LV[LV_SAT] != 0.0
                elif dt > 0.0:
                    advance = ck._round_half_even(dt / LV[LV_PERIOD])
                    if advance < 1:
                        advance = 1
            if code == 0 and not held:
                LV[LV_HAS_T] = 1.0
                LV[LV_T] = t
                d = int(LV[LV_DELAY])
                t_law = t + d * LV[LV_PERIOD] if d else t
                LV[LV_TLAW] = t_law
                code, u, saturated = ck.valve_aware_step(
                    advance, t, t_law, lq, ldq, lddq, lp1, lp2, x_v_m, 0.0, 0.0, 0.0, 0.0, 0.0,
                    LV[LV_INVERT] != 0.0, LV[LV_FEEDBACK], LV[LV_CKI], LV[LV_CKQ], LV[LV_CSEPS],
                    P, S, O, SPL, CF, PX, PV, V, R)
                if code == 0:
                    LV[LV_HAS_CMD] = 1.0
                    LV[LV_U] = u
                    LV[LV_SAT] = 1.0 if saturated else 0.0
            q_d = V[ck.V_QD]
        if code != 0:
            stop = STOP_LAW
            steps = k
            break
        LX[LX_UEST] = u
        for j in range(7):
            LX[LX_LAST + j] = LX[LX_LAW + j]
        if guard_on and WS[WS_TRIP] == TRIP_NONE:
            found = watch_update(t, u, saturated, W, WS, E, C, S)
            if found != TRIP_NONE:
                WS[WS_TRIP] = found
                WS[WS_TRIP_T] = t
                WS[WS_TRIP_SHARE] = WS[WS_SHARE]
                WS[WS_TRIP_UMEAN] = WS[WS_UMEAN]
                if LX[LX_STOP_TRIP] != 0.0:     # the fault policy: the guard raises here
                    stop = STOP_TRIP
                    steps = k
                    break
        LX[LX_UMON] = u
        out_t[k] = t
        out_e[k] = q - q_d
        out_em[k] = mq - q_d
        out_u[k] = u
        out_sat[k] = 1.0 if saturated else 0.0
        out_x[k] = x_pos
        if recording:
            record_period(REC[k], t, mq, mdq, mddq, mp1, mp2, u, saturated, z, ldq, lddq, q, dq, acc,
                          x_pos, law, O, V, Q)
        # the plant over the period (InProcessLink.write)
        u_held = u
        if extended:
            q, dq, p1, p2, z, n1, n2, room = plant_advance_extended(t, q, dq, p1, p2, z, u, h, substeps,
                                                                   XP, XS, PQ, HB, PP)
            if not room:
                stop = STOP_QUEUE
                steps = k
                break
        else:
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
    return stop, code, steps


# --------------------------------------------------------------------------- Python side


def _unwrap(controller: Any):
    """(the law, its guard, the residual monitor, the estimator's wrapper), None where absent."""
    monitor = controller if isinstance(controller, MonitoredController) else None
    inner = monitor.inner if monitor is not None else controller
    guard = inner if isinstance(inner, GuardedController) else None
    primary = guard.primary if guard is not None else inner
    estimating = primary if isinstance(primary, EstimatingController) else None
    law = estimating.controller if estimating is not None else primary
    return law, guard, monitor, estimating


def eligible(controller: Any, link: Any, *, telemetry: Any = None) -> str | None:
    """None when :func:`run` can run this controller on this link, else why not (a sentence)."""
    if telemetry is not None:
        return "telemetry is on"
    law, guard, monitor, estimating = _unwrap(controller)
    if type(law) not in (AdaptiveRobustController, ValveAwareArc, PidController):
        return f"the law is a {type(law).__name__}"
    if estimating is not None and type(estimating.estimator) not in (KalmanEstimator, LinearEso):
        return (f"the estimator is {estimating.estimator.name!r} (compiled: the Kalman filter and "
                f"the ESO)")
    if guard is not None and guard.policy not in ("watch", "fault"):
        return f"the guard's policy is {guard.policy!r} (a fallback takes over)"
    if monitor is not None and monitor.policy != "watch":
        return f"the residual monitor's policy is {monitor.policy!r}"
    if getattr(link, "injector", None) is not None:
        return "a fault schedule"
    plant = link.plant
    sensors = link.sensors
    if type(sensors) is not SensorModel:
        return f"the sensor model is a {type(sensors).__name__}"
    if sensors._needs_history and (plant.history is None or plant.history_window_s < sensors._history_s):
        return "the plant keeps less sub-step history than its sensors read"
    if sensors._lag_plant is not None and sensors._lag_plant is not plant:
        return "the sensor model follows another plant"
    if plant.t != 0.0 or law._reference is not None:
        return "the run does not start at t = 0"
    q0 = plant.state[0]
    R = ck.reference_parameters(start_from(law.trajectory, 0.0, q0, law.start_blend_s))
    if R[ck.R_KIND] == ck.R_PYTHON:
        return "the reference is not the paper's sine"
    return None


def _paper_like(law: Any, estimating: Any, link: Any) -> bool:
    """Whether :func:`closed_loop` (the paper's: ideal sensors, valve and plant, no estimator)
    runs it; else :func:`rig_loop`."""
    return (estimating is None and type(law) is not ValveAwareArc and not link.plant._extended
            and link.sensors._ideal)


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
    M[M_FLOWOK] = 1.0 if m._flow_usable else 0.0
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
    """What :func:`run` leaves: the arrays the metrics are computed from and, when asked for,
    the recording (the Python loop's :class:`~hil.loops.recording.Recording`, every column)."""

    def __init__(self, t_s, e_rad, u_v, saturated, spool_position_m, recording=None):
        self.t_s, self.e_rad, self.u_v = t_s, e_rad, u_v
        self.saturated, self.spool_position_m = saturated, spool_position_m
        self.recording: Recording | None = recording


def _recording_array(n_steps: int, record: bool) -> np.ndarray:
    """The kernels' ``REC``: (periods, columns) float64 allocated once, as the Python loop's
    Recording holds it (40 columns x 8 B a period: 12.8 MB for 20 s at 2 kHz); no rows without
    a recording."""
    return np.empty((int(n_steps) if record else 0, REC_COUNT))


def run(controller: Any, link: Any, n_steps: int, scenario: Any, *, record: bool = False) -> CompiledRun:
    """``n_steps`` periods of ``controller`` on ``link`` (an :class:`InProcessLink` at t = 0) in
    one kernel call (``scenario``: the controller's, its design model): :func:`closed_loop` for
    the paper's run, :func:`rig_loop` for the rest; afterwards the controller, its estimator,
    guard and monitor, the sensor model and the plant are where the Python loop leaves them
    (the law's and the estimator's state, the trip, the alarm, the plant's state, spool, delay
    queue, history and clamp count, the sensors' lag and their random stream). ``record``: the
    run's :class:`~hil.loops.recording.Recording` too, every row the Python loop's
    :class:`~hil.loops.recording.Recorder` records (:func:`record_period`).

    Raises:
        ValueError: :func:`eligible` says no.
        MeasurementError: what the estimator or the law raises at the step it refuses (as their
            ``update`` and ``step`` would); what Python's ``round`` raises on a sensor value that
            is not finite.
        ControllerGuardTrip: the guard tripped with the ``fault`` policy.
    """
    why = eligible(controller, link)
    if why is not None:
        raise ValueError(f"the compiled loop cannot run this: {why}")
    law, guard, monitor, estimating = _unwrap(controller)
    REC = _recording_array(n_steps, record)
    if _paper_like(law, estimating, link):
        out = _run_paper(law, guard, monitor, link, n_steps, scenario, REC)
    else:
        out = _run_rig(law, guard, monitor, estimating, link, n_steps, scenario, REC)
    if record:
        out.recording = Recording(REC)
    return out


def _run_paper(law, guard, monitor, link, n_steps: int, scenario, REC) -> CompiledRun:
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
                          P, S, O, R, G, I, Q, W, WS, E, C, M, PD, MS, H, WB, *out, REC)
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
        if code == ck.NOT_FINITE:
            raise MeasurementError(f"PID: measurement is not finite: {m}")
        raise MeasurementError(f"PID: time went backwards ({float(I[ck.I_TPREV])} -> {t})")
    return CompiledRun(*out)


def _plant_arrays(plant, link):
    """The plant beyond the paper's valve: (XP, XS, PQ, HB) of :func:`rig_loop`."""
    XP = np.zeros(XP_COUNT)
    XS = np.zeros(XS_COUNT)
    XP[XP_EXT] = 1.0 if plant._extended else 0.0
    XP[XP_SPOOL] = 1.0 if plant._spool_on else 0.0
    XP[XP_WN2], XP[XP_CDAMP], XP[XP_VMAX] = plant._wn2, plant._c_damp, plant._vmax
    XP[XP_DELAY], XP[XP_KI] = plant._delay_s, plant._ki
    XP[XP_HIST] = 1.0 if plant.history is not None else 0.0
    XP[XP_REPORTED] = 1.0 if link._spool_reported else 0.0
    XS[XS_XV], XS[XS_VV] = plant.spool_state
    XS[XS_UA] = plant.applied_u_v
    pending = list(plant._pending)
    PQ = np.zeros((len(pending) + plant.scenario.spool.transport_delay_periods + 8, 2))
    for i, entry in enumerate(pending):
        PQ[i] = entry
    XS[XS_QLEN] = len(pending)
    if plant.history is not None:
        HB = np.zeros((plant.history.maxlen, 6))
        entries = list(plant.history)
        if entries:
            HB[:len(entries)] = entries
        XS[XS_HLEN] = len(entries)
        XS[XS_HCOUNT] = plant.history_count
    else:
        HB = np.zeros((1, 6))
    return XP, XS, PQ, HB


def _plant_back(plant, XP, XS, PQ, HB) -> None:
    """The plant's spool, delay queue and history where the kernel left them."""
    plant.applied_u_v = float(XS[XS_UA])
    plant.spool_state = [float(XS[XS_XV]), float(XS[XS_VV])]
    head, n, cap = int(XS[XS_QHEAD]), int(XS[XS_QLEN]), PQ.shape[0]
    plant._pending = deque((float(PQ[(head + i) % cap, 0]), float(PQ[(head + i) % cap, 1]))
                           for i in range(n))
    if plant.history is not None:
        head, n, cap = int(XS[XS_HHEAD]), int(XS[XS_HLEN]), HB.shape[0]
        rows = HB[(head + np.arange(n)) % cap].tolist()
        plant.history = deque((tuple(r) for r in rows), maxlen=plant.history.maxlen)
        plant.history_count = int(XS[XS_HCOUNT])


def _noise_columns(sensors: SensorModel) -> list[tuple[int, float]]:
    """(channel, standard deviation) of every white-noise draw of a sample, in the order
    SensorModel.measure draws them (none for the ideal set)."""
    if sensors._ideal:
        return []
    p = sensors.params
    out = []
    if p.angle_noise_rad > 0.0:
        out.append((CH_Q, p.angle_noise_rad))
    if sensors._has_dq and p.rate_noise_rad_s > 0.0:
        out.append((CH_DQ, p.rate_noise_rad_s))
    if sensors._has_ddq and p.accel_noise_rad_s2 > 0.0:
        out.append((CH_DDQ, p.accel_noise_rad_s2))
    if p.pressure_noise_pa > 0.0:
        out += [(CH_P1, p.pressure_noise_pa), (CH_P2, p.pressure_noise_pa)]
    if sensors._has_ps and p.pressure_noise_pa > 0.0:
        out.append((CH_PS, p.pressure_noise_pa))
    return out


def _steps_of(sensors: SensorModel) -> tuple[float, ...]:
    p = sensors.params
    return (sensors._q_step, p.rate_step_rad_s, p.accel_step_rad_s2, p.pressure_step_pa,
            p.pressure_step_pa, p.pressure_step_pa)


def _sensor_arrays(sensors: SensorModel, plant):
    """The sensor model's (SN, SS) of :func:`rig_loop`, its state as the Python model holds it."""
    p = sensors.params
    SN = np.zeros(SN_COUNT)
    SN[SN_IDEAL] = 1.0 if sensors._ideal else 0.0
    SN[SN_HAS_DQ], SN[SN_HAS_DDQ], SN[SN_HAS_PS] = sensors._has_dq, sensors._has_ddq, sensors._has_ps
    SN[SN_QSTEP], SN[SN_QLAT], SN[SN_QPER] = sensors._q_step, sensors._q_latency, sensors._q_period
    SN[SN_QNOW], SN[SN_DQLAT], SN[SN_TAU] = sensors._q_now, sensors._dq_latency, sensors._tau
    SN[SN_HISTORY], SN[SN_CAL] = sensors._needs_history, sensors._calibrated
    SN[SN_OFF1], SN[SN_OFF2], SN[SN_OFFS] = sensors.pressure_offsets_pa
    SN[SN_GAIN1], SN[SN_GAIN2], SN[SN_GAINS] = sensors.pressure_gain_errors
    SN[SN_BIAS] = sensors.gyro_bias_rad_s
    SN[SN_RSTEP], SN[SN_ASTEP], SN[SN_PSTEP] = p.rate_step_rad_s, p.accel_step_rad_s2, p.pressure_step_pa
    for ch, _sigma in _noise_columns(sensors):
        SN[SN_DRAW_Q + (ch if ch <= CH_DDQ else (3 if ch in (CH_P1, CH_P2) else 4))] = 1.0
    SS = np.zeros(SS_COUNT)
    if sensors._lag_plant is plant and sensors._lag_epoch == plant.history_epoch:
        SS[SS_STARTED] = 1.0
        SS[SS_SEEN] = sensors._lag_seen
        SS[SS_T0], SS[SS_U1], SS[SS_U2] = sensors._lag_prev
        SS[SS_Y1], SS[SS_Y2] = sensors._lag_y
    SS[SS_DT], SS[SS_A], SS[SS_C] = sensors._lag_dt, sensors._lag_a, sensors._lag_c
    SS[SS_GAPS] = sensors.history_gaps
    return SN, SS


def _sensors_back(sensors: SensorModel, plant, SS) -> None:
    if SS[SS_STARTED] != 0.0:
        sensors._lag_plant, sensors._lag_epoch = plant, plant.history_epoch
        sensors._lag_seen = int(SS[SS_SEEN])
        sensors._lag_prev = (float(SS[SS_T0]), float(SS[SS_U1]), float(SS[SS_U2]))
        sensors._lag_y = (float(SS[SS_Y1]), float(SS[SS_Y2]))
    sensors._lag_dt, sensors._lag_a, sensors._lag_c = float(SS[SS_DT]), float(SS[SS_A]), float(SS[SS_C])
    sensors.history_gaps = int(SS[SS_GAPS])


def _draw_noise(sensors: SensorModel, n_steps: int):
    """Every sample's white noise, drawn now from the sensor model's own ``random.Random`` in
    the order :meth:`SensorModel.measure` draws it (``rng.gauss(0.0, sigma)``: its uniforms by
    the same ``rng.random()`` calls, the normals from them by :func:`gauss_draws`, gauss's own
    arithmetic, so the same numbers and the stream left in the same state): an (n_steps, 6)
    array (zero where a channel draws none), the stream's state before, and the columns."""
    columns = _noise_columns(sensors)
    D = np.zeros((max(1, n_steps), 6))
    rng = sensors._rng
    state = rng.getstate()
    if columns and n_steps > 0:
        sigmas = [sigma for _ch, sigma in columns]
        total = n_steps * len(columns)
        if COMPILED and type(rng) is random.Random:
            # the uniforms from the stream itself, the normals from them as gauss computes them
            pending = rng.gauss_next
            need = total - (pending is not None)
            uniform = rng.random
            count = 2 * ((need + 1) // 2)
            U = np.fromiter((uniform() for _ in range(count)), float, count)
            draws = np.empty(total)
            left = gauss_draws(U, math.nan if pending is None else pending, np.array(sigmas), draws)
            rng.gauss_next = None if left != left else float(left)
        else:
            gauss = rng.gauss
            draws = np.array([gauss(0.0, sigma) for _ in range(n_steps) for sigma in sigmas])
        D[:n_steps, [ch for ch, _sigma in columns]] = draws.reshape(n_steps, len(columns))
    return D, state, columns


def _law_arrays(law):
    """(kind, P, S, O, R, SPL, CF, PX, PV, V, LV, G, I, Q) of :func:`rig_loop` for ``law``
    (already anchored)."""
    none = np.zeros(1)
    LV = np.zeros(LV_COUNT)
    if isinstance(law, PidController):
        P = S = O = np.zeros(ck.S_COUNT)
        return (LAW_PID, P, S, O, law._R, none, none, none, none, np.zeros(ck.V_COUNT), LV,
                law._G, law._I, law._Q)
    G = I = Q = none
    if type(law) is AdaptiveRobustController:
        return (LAW_ARC, law._P, law._S, law._O, law._R, none, none, none, none, np.zeros(ck.V_COUNT), LV,
                G, I, Q)
    LV[LV_INVERT] = 1.0 if law._invert else 0.0
    LV[LV_FEEDBACK] = law.valve_model.spool_feedback
    LV[LV_CKI], LV[LV_CKQ], LV[LV_CSEPS] = law._chamber
    LV[LV_DELAY], LV[LV_PERIOD] = law.delay_periods, law.period_s
    if law._t_sample is not None:
        LV[LV_HAS_T], LV[LV_T] = 1.0, law._t_sample
    if law._command is not None:
        LV[LV_HAS_CMD], LV[LV_U], LV[LV_SAT] = 1.0, law._command.u_v, law._command.saturated
    return (LAW_VALVE_AWARE, law._P, law._S, law._O, law._R, law.spool._SP, law.command_filter._CF,
            law._path_x, law._path_v, law._V, LV, G, I, Q)


def _measurement(values) -> Measurement:
    v = [float(x) for x in values]
    return Measurement(v[0], v[1], v[2], v[3], v[4], v[5], v[6])


def _run_rig(law, guard, monitor, estimating, link, n_steps: int, scenario, REC) -> CompiledRun:
    plant, sensors = link.plant, link.sensors
    period = link.period_s
    n_steps = int(n_steps)
    XP, XS, PQ, HB = _plant_arrays(plant, link)
    SN, SS = _sensor_arrays(sensors, plant)
    D, rng_state, columns = _draw_noise(sensors, n_steps)
    q, dq, p1, p2, z = plant.state
    ps = plant.supply_pressure_pa
    u_held = plant.u
    X = np.array([plant.t, q, dq, p1, p2, z, u_held, plant._ki, ps, 0.0, math.nan, 0.0])
    # the law anchors its reference at the first sample's angle (the sensors' q): measured here
    # on copies, as the kernel will measure it
    x_pos = float(_spool_position(u_held, XP, XS))
    acc = pk.derivatives(plant.t, q, dq, p1, p2, z, x_pos if plant._extended else plant._ki * u_held,
                         plant._params)[1]
    first = sensor_measure(plant.t, q, dq, acc, p1, p2, ps, D[0].copy(), HB, int(XS[XS_HHEAD]),
                           int(XS[XS_HLEN]), XS[XS_HCOUNT], SN, SS.copy())
    law._anchor(0.0, float(first[1]))
    (kind, P, S, O, R, SPL, CF, PX, PV, V, LV, G, I, Q) = _law_arrays(law)
    if estimating is not None:
        est = estimating.estimator
        po, spool = est.pressure_observer, est._spool_model
        EP, ES, CP = est._EP, est._ES, est._CP
        OB = po._OB if po is not None else ck.new_array(ck.OB_COUNT, 0.0)
        SPE = spool._SP if spool is not None else ck.new_array(ck.SP_QUEUE + 1, 0.0)
        LS = est._law_state()
    else:
        est = None
        EP = ES = CP = OB = SPE = LS = np.zeros(1)
    LX = np.zeros(LX_COUNT)
    LX[LX_UEST] = estimating._u_prev if estimating is not None else 0.0
    LX[LX_UMON] = monitor._u_prev if monitor is not None else 0.0
    LX[LX_STOP_TRIP] = 1.0 if guard is not None and guard.policy == "fault" else 0.0
    W, WS, E, C = _guard_arrays(guard, period)
    M, PD, MS, H, WB = _monitor_arrays(monitor, scenario)
    out = [np.empty(n_steps) for _ in range(6)]
    stop, code, k = rig_loop(n_steps, float(period), int(link.substeps), kind, 1 if est is not None else 0,
                             plant._params, X, XP, XS, PQ, HB, SN, SS, D,
                             P, S, O, R, SPL, CF, PX, PV, V, LV, G, I, Q,
                             EP, ES, CP, OB, SPE, LS, LX,
                             W, WS, E, C, M, PD, MS, H, WB, *out, REC)
    stop, code, k = int(stop), int(code), int(k)
    if stop == STOP_QUEUE:                                 # pragma: no cover - the ring has room
        raise RuntimeError("the compiled loop's transport-delay queue overflowed")
    # the plant, the sensors and their random stream where the Python loop leaves them
    plant.state = [float(v) for v in X[1:6]]
    plant.t, plant.u = float(X[0]), float(X[6])
    link._steps = k
    n1, n2 = int(X[9]), int(X[11])
    if n1 or n2:
        plant._count_clamps(n1, n2)
    _plant_back(plant, XP, XS, PQ, HB)
    _sensors_back(sensors, plant, SS)
    if stop != STOP_DONE and columns:
        drawn = k * len(columns)
        if stop == STOP_SENSOR:                            # the channels up to the one refused
            drawn += sum(1 for ch, _sigma in columns if ch <= code - 1)
        else:
            drawn += len(columns)
        rng = sensors._rng
        rng.setstate(rng_state)
        gauss = rng.gauss
        for i in range(drawn):
            gauss(0.0, columns[i % len(columns)][1])
    # how many steps the law took (a trip's step included) and what it stepped with last
    stepped = k + 1 if stop == STOP_TRIP else (k if stop != STOP_DONE else n_steps)
    last = _measurement(LX[LX_LAST:LX_LAST + 7]) if stepped else None
    if stepped == 0 and stop != STOP_DONE:                 # refused before the law anchored
        law._reference = None
        law._R = ck.reference_parameters(None)
        law._python_reference = True
    law._stepped = law._stepped or stepped > 0
    law._signals = None
    if kind == LAW_VALVE_AWARE:
        law._t_sample = float(LV[LV_T]) if LV[LV_HAS_T] != 0.0 else None
        if LV[LV_HAS_CMD] != 0.0:
            law._command = ValveCommand(float(LV[LV_U]), bool(LV[LV_SAT] != 0.0))
        law._va_stepped = law._va_stepped or stepped > 0
        law._prediction = None
        if last is not None:
            law._measurement = last
    if estimating is not None:
        estimating._u_prev = float(LX[LX_UEST])
        if last is not None:
            estimating._last = last
        if stepped or stop in (STOP_LAW, STOP_TRIP):
            est._signals = None
            est._signal_values = float(LX[LX_TEST])
    if monitor is not None:
        monitor._u_prev = float(LX[LX_UMON])
        if MS[MS_ALARM] != ALARM_NONE:
            _monitor_alarm(monitor, MS, WB)
    if guard is not None:
        guard._last_u = float(LX[LX_UEST])
        if WS[WS_TRIP] != TRIP_NONE:
            reason, message = _guard_message(guard, int(WS[WS_TRIP]), WS, E)
            trip_t = float(WS[WS_TRIP_T])
            guard.trip = GuardTrip(trip_t, reason, message, float(WS[WS_TRIP_UMEAN]), guard.policy)
            text = f"{guard.name} guard ({reason}): {message}"
            if guard.policy == "fault":
                guard._last_u = guard.trip.u_in_force_v
                guard._notify(trip_t, reason, text)
                raise ControllerGuardTrip(text)
            guard._notify(trip_t, reason, f"{text}; watched only")
    if stop == STOP_SENSOR:
        value, step = float(SS[SS_ERR]), _steps_of(sensors)[code - 1]
        round(value / step)                                # raises as SensorModel.measure does
        raise AssertionError("a sensor value the kernel could not round was rounded")  # pragma: no cover
    if stop == STOP_ESTIMATOR:
        est._raise(code, float(LX[LX_T]), _measurement(LX[LX_RAW:LX_RAW + 7]))
    if stop == STOP_LAW:
        t = float(LX[LX_T])
        m = _measurement(LX[LX_LAW:LX_LAW + 7])
        if kind == LAW_PID:
            if code == ck.NOT_FINITE:
                raise MeasurementError(f"PID: measurement is not finite: {m}")
            raise MeasurementError(f"PID: time went backwards ({float(I[ck.I_TPREV])} -> {t})")
        if kind == LAW_VALVE_AWARE:
            if code == VA_TIME_BACKWARDS:
                raise MeasurementError(f"{law.name}: time went backwards ({law._t_sample} -> {t})")
            if code == ck.QUEUE_FULL:
                raise ArcHilError(f"{law.name}: the spool observer's command queue is full")
            law._raise(code, float(LV[LV_TLAW]), m)
        law._raise(code, t, m)
    t_s, e_true, e_meas, u_v, saturated, x_v = out
    e_rad = e_true if len(e_true) and np.isfinite(e_true).all() else e_meas
    return CompiledRun(t_s, e_rad, u_v, saturated, x_v)


if COMPILED:                              # after the kernels: numba's cache of this module is theirs
    _drop_stale_cache(_numba_cache_dir(rig_loop))
