"""``hil identify``: the arm's inertia, gravity term, friction, flow gain, bulk modulus and leakage
from recorded runs, by least squares on the model's own equations.

From each run's recording only what a rig measures is used: the encoder angle q, the chamber
pressures P1 and P2, the valve command u and, where the valve reports it, the spool position
(CiA 408's spool actual value; else x_v = k_i u). dq and ddq come from a local polynomial of
degree 5 through q, dP1 and dP2 the same through the pressures (Savitzky-Golay filters of
degree 5 over :data:`DIFFERENTIATION_WINDOW_S`: offline, so centred, without lag). Known (the
catalogue side of the scenario): the geometry, the supply, the spool gain, eps and mode,
sigma1, the disturbance d1, the friction shape's starting values, and the sensors' dynamics:
the encoder's latency is undone by Taylor's series (:func:`_angle_now`), the transducers'
first-order lag by p = y + tau y' (:func:`_unlagged`).

* **Mechanics, eq. (5), linear in (J, m, sigma0, sigma2).** The bristle state z follows eq. (7)
  driven by the measured rate (:func:`_bristle_state`), and
  D(q)(P1 A1 - P2 A2) + d1(t) - sigma1 dz = J ddq + m g L4 cos(q + beta0) + sigma0 z + sigma2 dq,
  every term low-passed alike below :data:`MECHANICS_BAND_HZ` (:func:`_band_limited`).
* **The friction's static shape** (fs, fc, c1, c2, c3 of eq. 8, :func:`fit_friction_shape`):
  nonlinear least squares on the same balance, the four above solved for each candidate.
* **Hydraulics, eq. (9), linear in (beta, beta C_t, beta k_q).** V1 dP1 = beta (-A1 D dq) -
  beta C_t (P1 - P2) + beta k_q f1 and V2 dP2 = beta A2 D dq + beta C_t (P1 - P2) - beta k_q f2,
  with f1, f2 the flows of eqs. (14)-(19) per unit k_q at the spool position.
* **Refinement** (:func:`refine`): beta, C_t and k_q by simulation error.

Each value's standard deviation is the fit's (sigma^2 (A^T A)^-1 with the residual variance
scaled for the residual's correlation, :func:`correlation_factor`; through the ratios by the
delta method). It measures the noise, not the sensors' static errors: on the rig scenario the
transducers' offsets leave the leakage 12 % off at a 1.7 % standard deviation (draw 3). A parameter whose
relative standard deviation exceeds :data:`IDENTIFIED_REL_STD`, or that came out negative, is
reported as not identified; so is sigma0 when the runs hold fewer than :data:`MIN_REVERSALS`
velocity reversals, and sigma1 always (the bristle damping acts within a reversal, faster than
a recording at the control rate resolves; the scenario's value is kept).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller.errors import ConfigError
from controller.params import Scenario
from hil.node.rundir import read_recording

#: A parameter with a larger relative standard deviation is not identified.
IDENTIFIED_REL_STD = 0.05
#: Seconds left out at each end of a run (the splines' ends, the start-up).
EDGE_S = 1.0
#: Samples per second the fit uses (the splines are evaluated on this grid).
FIT_RATE_HZ = 200.0
#: Fewest seconds of a run the fit accepts.
MIN_RUN_S = 4.0
#: Window of the Savitzky-Golay differentiation of q, P1 and P2 [s].
DIFFERENTIATION_WINDOW_S = 0.05


class IdentificationError(ConfigError):
    """The runs cannot give the parameters (too short, no recording, nothing moved)."""


@dataclass(frozen=True)
class Estimate:
    """One identified value: its scenario key, value, standard deviation and whether the
    excitation was enough for it."""

    key: str
    value: float
    std: float
    identified: bool
    note: str = ""

    @property
    def rel_std(self) -> float:
        return abs(self.std / self.value) if self.value else math.inf


@dataclass
class Identification:
    estimates: list[Estimate]
    sources: list[str]
    """Each run directory with the time range used."""
    rms_torque_residual_nm: float = math.nan
    rms_pressure_residual: float = math.nan
    notes: list[str] = field(default_factory=list)

    def estimate(self, key: str) -> Estimate:
        return next(e for e in self.estimates if e.key == key)


@dataclass(frozen=True)
class _Record:
    """A run's recording at its own rate: what the simulation-error refinement replays."""

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    x_v: np.ndarray
    """The spool position over each period (row i -> [t_i, t_i+1])."""
    p1_sensed: np.ndarray
    p2_sensed: np.ndarray
    """The smoothed measured pressures: the transducers' lag state a window starts from."""
    p1_chamber: np.ndarray
    p2_chamber: np.ndarray
    """The chamber pressures under the transducers' lag (:func:`_unlagged`): a window's start."""
    q_now: np.ndarray
    """The smoothed angle at the sample instants (:func:`_angle_now`): a window's start."""
    ddq: np.ndarray
    idx: np.ndarray
    """The samples the linear fits use (the edges left out, decimated to FIT_RATE_HZ)."""


@dataclass(frozen=True)
class _Samples:
    q: np.ndarray
    dq: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    dp1: np.ndarray
    dp2: np.ndarray
    x_v: np.ndarray
    reversals: int
    """Velocity reversals among the samples of the torque balance."""
    mech_columns: np.ndarray
    mech_torque: np.ndarray
    """Eq. (5)'s regressors (ddq, g L4 cos(q + beta0), z, dq) and its left side, each
    band-limited (:func:`_band_limited`) over the whole run before the samples were taken."""


def _smoothed(t: np.ndarray, y: np.ndarray, window_s: float, derivatives: int = 2
              ) -> tuple[np.ndarray, ...]:
    """(y, dy/dt, ..., d^n y/dt^n), n = ``derivatives``, by a Savitzky-Golay filter of degree 5
    over ``window_s`` (the recording's samples are equally spaced: one control period)."""
    from scipy.signal import savgol_filter

    dt = float(np.median(np.diff(t)))
    n = max(7, int(round(window_s / dt)) | 1)
    return tuple(savgol_filter(y, n, 5, deriv=k, delta=dt) for k in range(derivatives + 1))


def _angle_now(smoothed: tuple[np.ndarray, ...], scenario: Scenario) -> tuple[np.ndarray, ...]:
    """(q, dq, ddq) at the sample instants from the encoder's smoothed y and its first three
    derivatives.

    The encoder reports q at t - latency (``[sensors.encoder] latency_s``, known like the
    geometry), so q(t) = y(t + latency), by Taylor's series to the third derivative. Left in,
    the rig scenario's 0.1 ms would shift J ddq by J latency omega^2 dq in the torque balance,
    a viscous-like term: at the 27 Hz the rig's valve oscillated with, of the size of sigma2 dq
    itself (computed, not measured alone).
    """
    y, dy, ddy, dddy = smoothed
    d = scenario.sensors.encoder.latency_s
    if d == 0.0:
        return y, dy, ddy
    return y + d * dy + 0.5 * d * d * ddy, dy + d * ddy + 0.5 * d * d * dddy, ddy + d * dddy


def _samples(path: Path, scenario: Scenario, window_s: float = DIFFERENTIATION_WINDOW_S
             ) -> tuple[_Samples, str, _Record]:
    rec = read_recording(path)
    t = np.asarray(rec["t_s"], dtype=float)
    if len(t) < 10 or t[-1] - t[0] < MIN_RUN_S + 2 * EDGE_S:
        raise IdentificationError(
            f"{path}: {t[-1] - t[0] if len(t) else 0:.1f} s of recording; identification needs at "
            f"least {MIN_RUN_S + 2 * EDGE_S:g} s (an excitation from hil excite)")
    q, p1, p2 = (np.asarray(rec[k], dtype=float) for k in ("q_rad", "p1_pa", "p2_pa"))
    u = np.asarray(rec["u_v"], dtype=float)
    spool = np.asarray(rec["spool_position_m"], dtype=float)
    x_v = spool if np.isfinite(spool).all() else scenario.valve.spool_gain_m_per_v * u
    finite = np.isfinite(q) & np.isfinite(p1) & np.isfinite(p2) & np.isfinite(x_v)
    if not finite.all():
        raise IdentificationError(f"{path}: {int((~finite).sum())} periods without q, P1, P2 or u")
    qs, dq, ddq = _angle_now(_smoothed(t, q, window_s, 3), scenario)
    p1m, p2m = _smoothed(t, p1, window_s), _smoothed(t, p2, window_s)
    (p1s, dp1), (p2s, dp2) = (_unlagged(sm, scenario) for sm in (p1m, p2m))
    keep = (t >= t[0] + EDGE_S) & (t <= t[-1] - EDGE_S)
    step = max(1, int(round(1.0 / (FIT_RATE_HZ * float(np.median(np.diff(t)))))))
    idx = np.flatnonzero(keep)[::step]
    # the spool over [t_i, t_i+1]: the position reported at t_i+1 (the command of period i)
    held = np.append(spool[1:], spool[-1]) if np.isfinite(spool).all() \
        else scenario.valve.spool_gain_m_per_v * u
    record = _Record(t, q, dq, p1, p2, held, p1m[0], p2m[0], p1s, p2s, qs, ddq, idx)
    columns, torque, reversals = _mechanics_rows(record, scenario)
    return (_Samples(qs[idx], dq[idx], p1s[idx], p2s[idx], dp1[idx], dp2[idx],
                     x_v[idx], reversals, columns, torque),
            f"{path}: t = {t[idx[0]]:.2f} .. {t[idx[-1]]:.2f} s", record)


def _mechanics_rows(rec: _Record, scenario: Scenario) -> tuple[np.ndarray, np.ndarray, int]:
    """Eq. (5)'s rows of one run with ``scenario``'s friction shape: (regressors, left side,
    velocity reversals), band-limited over the whole run, at the kept samples where the
    bristle state has settled."""
    z, dz, settled = _bristle_state(rec.t, rec.dq, scenario)
    columns, torque = _mechanics(rec.t, rec.q_now, rec.dq, rec.ddq, rec.p1_chamber, rec.p2_chamber,
                                 z, dz, scenario)
    rate_hz = 1.0 / float(np.median(np.diff(rec.t)))
    columns, torque = _band_limited(columns, rate_hz), _band_limited(torque, rate_hz)
    mech = rec.idx[settled[rec.idx]]
    return columns[mech], torque[mech], _reversals(rec.dq[mech])


#: Velocity reversals the runs must hold for sigma0 (see :func:`_reversals`).
MIN_REVERSALS = 4
#: A reversal is a change of sign between rates of at least this size [rad/s].
REVERSAL_RATE_RAD_S = 1e-3


def _reversals(dq: np.ndarray) -> int:
    """Changes of the rate's sign, counting only rates beyond +-REVERSAL_RATE_RAD_S (a rest
    with noise on it reverses nothing)."""
    signs = np.sign(dq[np.abs(dq) >= REVERSAL_RATE_RAD_S])
    return int(np.count_nonzero(np.diff(signs)))


def _mechanics(t, q, dq, ddq, p1, p2, z, dz, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (5) linear in (J, m, sigma0, sigma2):
    D (P1 A1 - P2 A2) + d1 - sigma1 dz = J ddq + m g L4 cos(q + beta0) + sigma0 z + sigma2 dq,
    with z from eq. (7) driven by the measured rate and sigma1 the scenario's (see
    :func:`identify`). Returns (regressors, left side)."""
    arm, cyl, d = scenario.arm, scenario.cylinder, scenario.disturbance
    lever, _v1, _v2 = _geometry(q, scenario)
    torque = lever * (p1 * cyl.area1_m2 - p2 * cyl.area2_m2) \
        + d.amplitude_nm * np.sin(d.angular_frequency_rad_s * t) - scenario.truth.sigma1_nm_s_per_rad * dz
    return np.column_stack([ddq, arm.gravity_m_s2 * arm.l4_m * np.cos(q + arm.beta0_rad), z, dq]), torque


#: The bristle state is taken as known once its initial error has decayed this many times
#: e (exp(-5): 0.7 %): the state at rest is a history nobody measured.
BRISTLE_SETTLING = 5.0


def _bristle_state(t: np.ndarray, dq: np.ndarray, scenario: Scenario
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z, dz/dt, settled) of eq. (7), dz/dt = dq - N(dq) z, driven by the measured rate ``dq``.

    The friction's shape N is known (the catalogue side), so the bristle state is a known
    filter of the rate: each period solved exactly with dq held, z <- g + (z - g) exp(-N h),
    g = dq / N(dq) its steady state. Taking z at that steady state instead (as the fit did)
    misses its lag behind the rate, 1 / N = 0.06 .. 2.7 s against the excitation's 0.8 .. 20 s
    periods: on the paper's scenario, draws 1-3, sigma2 came out 24-52 % off and the inertia
    15-20 % (measured with everything else as it is now).

    Its start is not known (at rest z keeps whatever the last motion left), so ``settled``
    marks the samples after the integral of N dt since the start reached
    :data:`BRISTLE_SETTLING`: a second of motion, or a quarter of a minute at rest. Only those
    enter the torque balance (with the first ones in, sigma0 came out 17 % off on a run of one
    move).
    """
    from plant_emulator import kernels

    z, dz, decay = np.empty_like(dq), np.empty_like(dq), np.empty_like(dq)
    kernels.bristle_filter(np.ascontiguousarray(t, dtype=float), np.ascontiguousarray(dq, dtype=float),
                           z, dz, decay, kernels.pack_parameters(scenario, scenario.supply.supply_pressure_pa))
    return z, dz, decay >= BRISTLE_SETTLING


def _unlagged(smoothed: tuple[np.ndarray, np.ndarray, np.ndarray], scenario: Scenario
              ) -> tuple[np.ndarray, np.ndarray]:
    """(p, dp/dt) of a chamber from its transducer's smoothed (y, dy/dt, d2y/dt2).

    The transducers' sensing element is a first-order lag tau y' = p - y, tau from the data
    sheet's rise time (``[sensors.pressure] rise_time_s``, known like the geometry), so
    p = y + tau y' and p' = y' + tau y''. Left in, the 0.68 ms of the rig scenario's class put
    the inertia 10 % and the mass 7 % off (the valve's spool makes the pressures fast).
    """
    y, dy, ddy = smoothed
    tau = scenario.sensors.pressure.time_constant_s
    return (y + tau * dy, dy + tau * ddy) if tau > 0.0 else (y, dy)


def _geometry(q: np.ndarray, scenario: Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    arm, cyl = scenario.arm, scenario.cylinder
    phi = q + arm.q0_rad
    l13 = arm.l1_m * arm.l3_m
    length = np.sqrt(arm.l1_m ** 2 + arm.l3_m ** 2 - 2.0 * l13 * np.cos(phi))
    lever = l13 * np.sin(phi) / length                                   # eq. (3)
    xp = length - arm.l2_m
    return lever, cyl.v01_m3 + cyl.area1_m2 * xp, cyl.v02_m3 - cyl.area2_m2 * xp


def _unit_flows(x_v: np.ndarray, p1: np.ndarray, p2: np.ndarray, scenario: Scenario):
    """(f1, f2): Q1, Q2 of eqs. (14)-(19) per unit k_q."""
    eps = scenario.valve.signed_eps_m
    ps, pr = scenario.supply.supply_pressure_pa, scenario.supply.return_pressure_pa
    ssqrt = lambda v: np.sign(v) * np.sqrt(np.abs(v))        # noqa: E731
    pos = (x_v + eps >= 0.0) * (x_v + eps)
    neg = (-x_v + eps >= 0.0) * (-x_v + eps)
    return pos * ssqrt(ps - p1) - neg * ssqrt(p1 - pr), pos * ssqrt(p2 - pr) - neg * ssqrt(ps - p2)


#: The mechanics' regression is fitted below this frequency [Hz] (the excitation's five lie
#: under 1.5 Hz), every term filtered alike (zero phase), so the equation still holds.
MECHANICS_BAND_HZ = 5.0


def _band_limited(columns: np.ndarray, rate_hz: float, cutoff_hz: float = MECHANICS_BAND_HZ
                  ) -> np.ndarray:
    """``columns`` (one run, sampled at ``rate_hz``) low-passed along time (a zero-phase
    4th-order Butterworth), over the whole run so that its ends' transients fall in the edges
    the fit leaves out.

    Above the excitation the torque balance holds less well than below it: ddq and dq there
    come from the edge of a 50 ms filter's band, and every sensor's own dynamics weigh more.
    Filtering each term alike keeps the equation (it is linear in the parameters) and drops
    those frequencies (on the rig scenario, seed 5, before the bristle state and the
    disturbance's sign were right, it took sigma2 from +13.9 % to +5.4 %).
    """
    from scipy.signal import butter, sosfiltfilt

    sos = butter(4, cutoff_hz, fs=rate_hz, output="sos")
    return sosfiltfilt(sos, columns, axis=0)


def _least_squares(a: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """x, its covariance and the residual RMS of y ~ a x, columns scaled for conditioning."""
    scale = np.linalg.norm(a, axis=0)
    scale[scale == 0.0] = 1.0
    x_s, *_ = np.linalg.lstsq(a / scale, y, rcond=None)
    x = x_s / scale
    r = y - a @ x
    dof = max(1, len(y) - a.shape[1])
    s2 = float(r @ r) / dof * correlation_factor(r)
    cov_s = s2 * np.linalg.pinv((a / scale).T @ (a / scale))
    return x, cov_s / np.outer(scale, scale), math.sqrt(float(r @ r) / len(y))


def _identified(value: float, variance: float) -> bool:
    """Positive, and its standard deviation within :data:`IDENTIFIED_REL_STD` of it."""
    return value > 0.0 and math.sqrt(max(variance, 0.0)) <= IDENTIFIED_REL_STD * value


def correlation_factor(residual: np.ndarray, max_lag: int = 400) -> float:
    """N / N_eff for a residual whose samples are correlated: 1 + 2 sum_k rho_k, over the lags
    up to the first at which its autocorrelation rho_k stops being positive.

    sigma^2 (A^T A)^-1 takes the residual as white. A filtered regression's residual (or a
    simulation error, smooth by nature) is not, and without this factor the standard
    deviations came out tens of times smaller than the errors (sigma1 "identified" at 4 %,
    60 % off).
    """
    r = residual - residual.mean()
    c0 = float(r @ r)
    if c0 == 0.0:
        return 1.0
    factor = 1.0
    for k in range(1, min(max_lag, len(r) - 1)):
        rho = float(r[:-k] @ r[k:]) / c0
        if rho <= 0.0:
            break
        factor += 2.0 * rho
    return factor


#: The LuGre static shape of eq. (8), fitted by :func:`fit_friction_shape`.
SHAPE_KEYS = ("friction.fs_rad", "friction.fc_rad", "friction.c1_s_per_rad",
              "friction.c2_s_per_rad", "friction.c3_s_per_rad")
#: Torque residual scale of the shape fit [N m] (conditioning only).
SHAPE_TORQUE_SCALE_NM = 1e3


#: A tanh(c v) term of eq. (8) needs the runs' rates toward its knee, c v_99 >= this (v_99 the
#: 99th percentile of |dq|; tanh(0.5) is 8 % below 0.5): below it the term is linear in v, one
#: with the viscous sigma2 v. (c2 = 1.5 s/rad came out "identified" 53 % off before this.)
KNEE_REACH = 0.5
#: The shape's values are identified within this relative standard deviation (not
#: IDENTIFIED_REL_STD): their deviations come from a linearisation of a nonlinear fit and hold
#: no sensor's static error. On the rig scenario fc came out 15 % off at 4.7 % (draw 5).
SHAPE_IDENTIFIED_REL_STD = 0.01


def _rate_reach(records: list[_Record]) -> float:
    """The 99th percentile of |dq| over the samples the fits use [rad/s]."""
    return float(np.percentile(np.abs(np.concatenate([rec.dq[rec.idx] for rec in records])), 99.0))


class _ShapeCoordinates:
    """The shape's free coordinates: log fc, log(fs - fc), then log c2, log(c1 - c2), log c3 for
    each of c2, c1, c3 the runs reach (:data:`KNEE_REACH`); the others stay the scenario's.
    So fs > fc > 0 and c1 > c2 > 0, as eq. (8)'s Stribeck hump needs."""

    def __init__(self, scenario: Scenario, free_rates: set[str]) -> None:
        self.fr, self.free = scenario.friction, free_rates

    def start(self) -> np.ndarray:
        fr = self.fr
        x = [math.log(fr.fc_rad), math.log(fr.fs_rad - fr.fc_rad)]
        if "c2" in self.free:
            x.append(math.log(fr.c2_s_per_rad))
        if "c1" in self.free:
            x.append(math.log(fr.c1_s_per_rad - fr.c2_s_per_rad))
        if "c3" in self.free:
            x.append(math.log(fr.c3_s_per_rad))
        return np.array(x)

    def values(self, x: np.ndarray) -> dict[str, float]:
        it = iter(x[2:])
        fc = math.exp(x[0])
        c2 = math.exp(next(it)) if "c2" in self.free else self.fr.c2_s_per_rad
        c1 = c2 + math.exp(next(it)) if "c1" in self.free else self.fr.c1_s_per_rad
        c3 = math.exp(next(it)) if "c3" in self.free else self.fr.c3_s_per_rad
        return {"friction.fs_rad": fc + math.exp(x[1]), "friction.fc_rad": fc,
                "friction.c1_s_per_rad": c1, "friction.c2_s_per_rad": c2, "friction.c3_s_per_rad": c3}


def fit_friction_shape(records: list[_Record], scenario: Scenario
                       ) -> tuple[dict[str, float], dict[str, float], float, float, dict[str, str]]:
    """The LuGre static shape (fs, fc, c1, c2, c3 of eq. 8) by nonlinear least squares on the
    torque balance, the linear parameters (J, m, sigma0, sigma2) solved for each candidate
    shape (variable projection), the bristle state refiltered for each. A rate constant whose
    knee the runs do not reach (:data:`KNEE_REACH`) stays the scenario's.

    Returns (values, standard deviations, RMS torque residual before, after [N m], the reason
    for each shape key left out)."""
    from scipy.optimize import least_squares

    fr = scenario.friction
    reach = _rate_reach(records)
    left_out = {}
    for name, c in (("c1", fr.c1_s_per_rad), ("c2", fr.c2_s_per_rad), ("c3", fr.c3_s_per_rad)):
        if c * reach < KNEE_REACH:
            left_out[name] = (f"not identified, the scenario's value kept: the runs' rates (99 % "
                              f"below {reach:.3g} rad/s) stay under its knee 1/{name} = {1.0 / c:.3g} "
                              "rad/s, where the term is one with the viscous friction")
    coords = _ShapeCoordinates(scenario, {"c1", "c2", "c3"} - set(left_out))
    x0 = coords.start()

    def fun(x: np.ndarray) -> np.ndarray:
        candidate = _with_values(scenario, coords.values(x))
        rows = [_mechanics_rows(rec, candidate) for rec in records]
        a = np.concatenate([r[0] for r in rows])
        a = a / np.linalg.norm(a, axis=0)
        y = np.concatenate([r[1] for r in rows])
        theta, *_ = np.linalg.lstsq(a, y, rcond=None)
        return (y - a @ theta) / SHAPE_TORQUE_SCALE_NM

    r0 = fun(x0)
    sol = least_squares(fun, x0, method="trf", x_scale="jac", max_nfev=80)
    r = sol.fun
    dof = max(1, r.size - len(x0))
    cov_x = (r @ r / dof) * correlation_factor(r) * np.linalg.pinv(sol.jac.T @ sol.jac)
    values = coords.values(sol.x)
    # the shape's standard deviations through the coordinates' Jacobian (central differences)
    keys = list(values)
    jac = np.empty((len(keys), len(x0)))
    for i in range(len(x0)):
        dx = np.zeros_like(sol.x)
        dx[i] = 1e-6
        up, down = coords.values(sol.x + dx), coords.values(sol.x - dx)
        jac[:, i] = [(up[k] - down[k]) / 2e-6 for k in keys]
    cov = jac @ cov_x @ jac.T
    stds = {k: math.sqrt(max(cov[i, i], 0.0)) for i, k in enumerate(keys)}
    reasons = {f"friction.{name}_s_per_rad": why for name, why in left_out.items()}
    return (values, stds, float(np.sqrt(np.mean(r0 ** 2))) * SHAPE_TORQUE_SCALE_NM,
            float(np.sqrt(np.mean(r ** 2))) * SHAPE_TORQUE_SCALE_NM, reasons)


#: The refinement's parameters: the hydraulics'. The mechanics stay the linear fit's, which
#: is within 0.3 % on the inertia on the rig scenario's draws 3-5 while the refinement, pulling
#: the simulated windows onto the transducers' offsets, took it to -11 %, -5.8 % and +0.2 %
#: (and ARCBF's RMS to 3.6 times on draw 3). The friction stays the linear fit's too (tried
#: with each window starting from the bristles' steady state: sigma0 went 39 % off).
REFINED = ("truth.bulk_modulus_pa", "truth.leakage_m3_per_s_pa", "valve.flow_gain_m2_per_s_sqrt_pa")
#: Windows of the simulation-error refinement: this long, this many per run at most.
WINDOW_S, WINDOWS_PER_RUN = 0.5, 24
#: Residual scales: an angle error of this many rad weighs as a pressure error of this many Pa.
ANGLE_SCALE_RAD, PRESSURE_SCALE_PA = 1e-5, 1e4


def _with_values(scenario: Scenario, values: dict[str, float]) -> Scenario:
    import dataclasses

    tables: dict[str, dict[str, float]] = {}
    for key, value in values.items():
        table, name = key.split(".")
        tables.setdefault(table, {})[name] = value
    return dataclasses.replace(scenario, **{t: dataclasses.replace(getattr(scenario, t), **kv)
                                            for t, kv in tables.items()})


def _windows(records: list[_Record], scenario: Scenario) -> list[tuple[_Record, int, int, float]]:
    """(record, first sample, samples, bristle state there) of each window; the bristle state
    follows ``scenario``'s friction shape (:func:`_bristle_state`)."""
    period = scenario.timing.control_period_s
    n = max(2, int(round(WINDOW_S / period)))
    out = []
    for rec in records:
        usable = np.flatnonzero((rec.t >= rec.t[0] + EDGE_S) & (rec.t <= rec.t[-1] - EDGE_S - WINDOW_S))
        if usable.size == 0:
            continue
        starts = usable[np.linspace(0, usable.size - 1, min(WINDOWS_PER_RUN, usable.size)).astype(int)]
        z = _bristle_state(rec.t, rec.dq, scenario)[0]
        out += [(rec, int(i0), n, float(z[i0])) for i0 in starts]
    return out


def _simulation_residuals(values: dict[str, float], scenario: Scenario,
                          windows: list[tuple[_Record, int, int, float]]) -> np.ndarray:
    """(q, P1, P2) simulated over each window from its measured start (the bristles from
    :func:`_bristle_state`), driven by the recorded spool, through the sensors' known latency and lag,
    less the recorded ones, scaled."""
    from plant_emulator import kernels

    candidate = _with_values(scenario, values)
    params = kernels.pack_parameters(candidate, candidate.supply.supply_pressure_pa)
    period = scenario.timing.control_period_s
    substeps = scenario.timing.plant_substeps
    h = period / substeps
    latency = scenario.sensors.encoder.latency_s
    tau = scenario.sensors.pressure.time_constant_s
    # the transducers' lag over one period, the pressure linear in it (as the emulator's sensors)
    a = math.exp(-period / tau) if tau > 0.0 else 0.0
    c = tau / period * (1.0 - a)
    out = []
    step = kernels.rk4_substeps
    for rec, i0, n, z in windows:
        t, q, dq = rec.t[i0], rec.q_now[i0], rec.dq[i0]
        p1, p2 = rec.p1_chamber[i0], rec.p2_chamber[i0]
        y1, y2 = rec.p1_sensed[i0], rec.p2_sensed[i0]
        sim = np.empty((n, 3))
        for j in range(n):
            p10, p20 = p1, p2
            t, q, dq, p1, p2, z, _n1, _n2 = step(t, q, dq, p1, p2, z, float(rec.x_v[i0 + j]), h,
                                                 substeps, params)
            y1 = p1 + (y1 - p10) * a - (p1 - p10) * c
            y2 = p2 + (y2 - p20) * a - (p2 - p20) * c
            sim[j] = (q - latency * dq, y1, y2)            # what the encoder reports
        k = slice(i0 + 1, i0 + 1 + n)
        out.append((sim[:, 0] - rec.q[k]) / ANGLE_SCALE_RAD)
        out.append((sim[:, 1] - rec.p1[k]) / PRESSURE_SCALE_PA)
        out.append((sim[:, 2] - rec.p2[k]) / PRESSURE_SCALE_PA)
    return np.concatenate(out)


def refine(linear: dict[str, float], scenario: Scenario, records: list[_Record]
           ) -> tuple[dict[str, float], dict[str, float], float, float]:
    """The simulation-error refinement (``scipy.optimize.least_squares``) from the linear fit:
    short windows of every run simulated from their measured start with the recorded spool,
    in the logarithms of the parameters (they stay positive).

    Returns (values, standard deviations, RMS scaled residual before, after)."""
    from scipy.optimize import least_squares

    keys = [k for k in REFINED if linear.get(k, 0.0) > 0.0]
    x0 = np.log([linear[k] for k in keys])
    fixed = {k: v for k, v in linear.items() if k not in keys}
    # the windows' bristles start from the state of the friction shape the fit found
    windows = _windows(records, _with_values(
        scenario, {k: v for k, v in fixed.items() if k.startswith("friction.")}))

    def fun(x: np.ndarray) -> np.ndarray:
        return _simulation_residuals({**fixed, **dict(zip(keys, np.exp(x)))}, scenario, windows)

    r0 = fun(x0)
    sol = least_squares(fun, x0, method="trf", x_scale="jac", max_nfev=60)
    r = sol.fun
    dof = max(1, r.size - len(keys))
    cov = (r @ r / dof) * correlation_factor(r) * np.linalg.pinv(sol.jac.T @ sol.jac)
    values = dict(zip(keys, np.exp(sol.x)))
    stds = {k: values[k] * math.sqrt(max(cov[i, i], 0.0)) for i, k in enumerate(keys)}
    return values, stds, float(np.sqrt(np.mean(r0 ** 2))), float(np.sqrt(np.mean(r ** 2)))


def identify(runs: list[str | Path], scenario: Scenario, *, refined: bool = True,
             friction_shape: bool = True) -> Identification:
    """Fit the parameters from the run directories ``runs`` (see the module docstring);
    ``scenario`` gives the known side (geometry, supply, valve spool, the friction shape to
    start from).
    ``refined``: follow the linear fit with the simulation-error refinement (:func:`refine`);
    ``friction_shape``: fit the LuGre static shape (:func:`fit_friction_shape`) first.

    Raises:
        IdentificationError: a run is too short, lacks a channel, or nothing moved.
    """
    if not runs:
        raise IdentificationError("no run directories given")
    parts = [_samples(Path(r), scenario) for r in runs]
    s = _Samples(**{f: (sum(getattr(p[0], f) for p in parts) if f == "reversals" else
                        np.concatenate([getattr(p[0], f) for p in parts]))
                    for f in _Samples.__dataclass_fields__})
    sources = [str(p[1]) for p in parts]
    cyl = scenario.cylinder
    lever, v1, v2 = _geometry(s.q, scenario)
    if np.ptp(s.q) < 1e-4:
        raise IdentificationError("the arm did not move in these runs: nothing to identify")

    records = [p[2] for p in parts]
    x_m, cov_m, rms_m = _least_squares(s.mech_columns, s.mech_torque)     # eq. (5)
    notes_for: dict[str, str] = {}
    shape: dict[str, tuple[float, float]] = {}
    notes = []
    if s.reversals < MIN_REVERSALS:
        reason = (f"not identified: the runs reverse the arm's motion {s.reversals} times; the "
                  f"friction's bristle side shows in the reversals, {MIN_REVERSALS} at least "
                  "(between them it is one with the Coulomb level)")
        for key in ("truth.sigma0_nm_per_rad", *SHAPE_KEYS):
            notes_for[key] = reason
        shape = {k: (float(getattr(scenario.friction, k.split(".")[1])), 0.0) for k in SHAPE_KEYS}
    elif friction_shape:
        values, stds, before, after, reasons = fit_friction_shape(records, scenario)
        notes.append(f"friction shape: torque residual RMS {before:.4g} -> {after:.4g} N m")
        shape = {k: (values[k], stds[k] ** 2) for k in values}
        notes_for.update(reasons)
        shaped = _with_values(scenario, values)
        rows = [_mechanics_rows(rec, shaped) for rec in records]
        x_m, cov_m, rms_m = _least_squares(np.concatenate([r[0] for r in rows]),
                                           np.concatenate([r[1] for r in rows]))

    # eq. (9): both chambers, linear in (beta, beta C_t, beta k_q)
    f1, f2 = _unit_flows(s.x_v, s.p1, s.p2, scenario)
    motion = lever * s.dq
    dp = s.p1 - s.p2
    a_hyd = np.vstack([np.column_stack([-cyl.area1_m2 * motion, -dp, f1]),
                       np.column_stack([cyl.area2_m2 * motion, dp, -f2])])
    y_hyd = np.concatenate([v1 * s.dp1, v2 * s.dp2])
    x_h, cov_h, rms_h = _least_squares(a_hyd, y_hyd)
    beta = x_h[0]
    jac = np.array([[1.0, 0.0, 0.0], [-x_h[1] / beta ** 2, 1.0 / beta, 0.0],
                    [-x_h[2] / beta ** 2, 0.0, 1.0 / beta]])
    cov_d = jac @ cov_h @ jac.T
    derived = (beta, x_h[1] / beta, x_h[2] / beta)

    def est(key: str, value: float, var: float, note: str = "") -> Estimate:
        std = math.sqrt(max(var, 0.0))
        if key in SHAPE_KEYS and not note and std > SHAPE_IDENTIFIED_REL_STD * abs(value):
            note = (f"not identified: its standard deviation is {std / abs(value):.1%} of it, above "
                    f"the {SHAPE_IDENTIFIED_REL_STD:.0%} a fitted shape value needs")
        ok = _identified(value, var) and not note
        if note or ok:
            pass
        elif value <= 0.0:
            note = (f"came out {value:.3g}, not positive: the model does not explain the runs "
                    "there (not excited enough, or a sensor's error larger than its effect)")
        else:
            note = f"not excited enough: its standard deviation is {std / value:.0%} of it"
        return Estimate(key, float(value), std, ok, note)

    linear = {"arm.inertia_kg_m2": (x_m[0], cov_m[0, 0]), "arm.mass_kg": (x_m[1], cov_m[1, 1]),
              "truth.sigma0_nm_per_rad": (x_m[2], cov_m[2, 2]),
              "truth.sigma2_nm_s_per_rad": (x_m[3], cov_m[3, 3]),
              "truth.bulk_modulus_pa": (derived[0], cov_d[0, 0]),
              "truth.leakage_m3_per_s_pa": (derived[1], cov_d[1, 1]),
              "valve.flow_gain_m2_per_s_sqrt_pa": (derived[2], cov_d[2, 2]), **shape}
    if refined:
        # what the linear fit did not identify stays the scenario's in the simulation
        usable = {k: v for k, (v, var) in linear.items()
                  if est(k, v, var, notes_for.get(k, "")).identified}
        values, stds, before, after = refine(usable, scenario, records)
        notes.append(f"simulation-error refinement: scaled residual RMS {before:.4g} -> {after:.4g}")
        if after <= before:
            linear.update({k: (values[k], stds[k] ** 2) for k in values})
        else:
            notes.append("the refinement did not improve on the linear fit; its values are kept")
    estimates = [est(k, v, var, notes_for.get(k, "")) for k, (v, var) in linear.items()] + [
        Estimate("truth.sigma1_nm_s_per_rad", scenario.truth.sigma1_nm_s_per_rad, math.nan, False,
                 "not identified, the scenario's value kept: the bristle damping acts within a "
                 "velocity reversal, faster than a recording at the control rate resolves"),
    ]
    ident = Identification(estimates, sources, rms_m, rms_h, notes)
    for e in estimates:
        if not e.identified:
            ident.notes.append(f"{e.key}: {e.note}")
    return ident


def fragment(ident: Identification, scenario: Scenario) -> str:
    """The scenario TOML fragment: each identified value with its standard deviation and the runs
    it came from, the controller's design values that follow ([arc]), and what was not
    identified."""
    by_table: dict[str, list[str]] = {}
    for e in ident.estimates:
        table, key = e.key.split(".")
        if e.identified:
            by_table.setdefault(table, []).append(
                f"{key} = {e.value!r}   # std {e.std:.3g} ({e.rel_std:.2%})")
        else:
            by_table.setdefault(table, []).append(f"# {key}: {e.note}")
    lines = ["# hil identify: least squares on eqs. (5) and (9)", "# from:"]
    lines += [f"#   {src}" for src in ident.sources]
    lines.append(f"# residuals: torque {ident.rms_torque_residual_nm:.4g} N m RMS, chamber balance "
                 f"V dP/dt {ident.rms_pressure_residual:.4g} Pa m^3/s RMS")
    for table in ("arm", "valve", "friction", "truth"):
        if table in by_table:
            lines += ["", f"[{table}]"] + by_table[table]
    arc = design_values(ident, scenario)
    if arc:
        lines += ["", "[arc]                            # the controller's design model from the above"]
        lines += [f"{k} = {v!r}" for k, v in arc.items()]
    return "\n".join(lines) + "\n"


def design_values(ident: Identification, scenario: Scenario) -> dict:
    """The [arc] keys that follow from the identified values: the catalogue k_q and theta_hat(0)
    (each within [theta_min, theta_max])."""
    got = {e.key: e.value for e in ident.estimates if e.identified}
    out: dict = {}
    kq = got.get("valve.flow_gain_m2_per_s_sqrt_pa")
    if kq is not None:
        out["nominal_flow_gain_m2_per_s_sqrt_pa"] = kq
    th = list(scenario.arc.theta_hat0)
    beta = got.get("truth.bulk_modulus_pa")
    values = {0: got.get("truth.sigma0_nm_per_rad"),
              2: (got.get("truth.sigma1_nm_s_per_rad", scenario.truth.sigma1_nm_s_per_rad)
                  + got["truth.sigma2_nm_s_per_rad"])
              if "truth.sigma2_nm_s_per_rad" in got else None,
              3: kq * scenario.valve.spool_gain_m_per_v * beta if kq and beta else None,
              4: beta,
              5: got["truth.leakage_m3_per_s_pa"] * beta if beta and "truth.leakage_m3_per_s_pa" in got else None}
    changed = False
    for i, v in values.items():
        if v is not None:
            th[i] = min(max(v, scenario.arc.theta_min[i]), scenario.arc.theta_max[i])
            changed = True
    if changed:
        out["theta_hat0"] = th
    return out


def apply(mapping: dict, ident: Identification, scenario: Scenario) -> dict:
    """``mapping`` (a parsed scenario) with the identified values and their design values set."""
    import copy

    out = copy.deepcopy(mapping)
    for e in ident.estimates:
        if e.identified:
            table, key = e.key.split(".")
            out.setdefault(table, {})[key] = e.value
    out.setdefault("arc", {}).update(design_values(ident, scenario))
    return out
