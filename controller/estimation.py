"""Estimation of what a rig does not measure: the arm's rate and acceleration (issue 10).

A rig reads q from an absolute encoder and P1, P2 (Ps) from transducers; dq and ddq arrive
as NaN. The ARC law needs both (ddq enters alpha1_ddot and alpha2_dot), and differencing
is hopeless: at 2 kHz one 20-bit count (6.0e-6 rad) is 0.012 rad/s of dq and 24 rad/s^2
of ddq. An :class:`Estimator` turns (t, raw sample, last command) into the law's
:class:`~controller.types.Measurement`, filling only the NaN channels;
:class:`EstimatingController` puts one in front of any law, and
:func:`controller.registry.make_controller` does so when the scenario's ``[estimation]``
table names a method (default "none": the paper, unchanged). Pure like the laws: time is
an argument, the state is explicit, every step is plain floats (numpy and scipy only in
the gain design, once, at construction).

Methods (``[estimation] method``, ``acceleration_model``, ``ddq_from``):

* ``difference``: backward differences (the reference that fails).
* ``savgol``: causal Savitzky-Golay derivatives (least-squares polynomial over a window).
* ``levant``: Levant's second-order robust exact differentiator, Euler.
* ``kalman``: fixed-gain Kalman filter on [q, dq, r]; gains from the discrete Riccati
  equation (:func:`kalman_gains`) with the noise the scenario states: q's error from the
  encoder resolution (step / sqrt 12, plus ``angle_noise_rad``), the process noise
  ``jerk_rms_rad_s3``, the model's input noise from ``pressure_noise_pa``.
* ``eso``: linear extended state observer, the same structure with a triple pole at the
  Kalman filter's equivalent bandwidth (:func:`eso_gains`).
* ``acceleration_model`` "nominal" or "adaptive": the Kalman filter, ESO and Levant take
  the model acceleration of eq. (5) from the measured pressures as a known input, and r is
  only what it leaves out (the disturbance d1, friction errors), with theta_hat(0) and a
  LuGre bristle observer ("nominal") or the wrapped ARC's current theta_hat, z_hat
  ("adaptive"; PID has none, so it gets the nominal model). "none": kinematic, r = ddq.
* ``ddq_from = "model"``: the law gets the model acceleration alone as ddq (Yao's
  treatment, below); dq still comes from the estimator.

Comparison (``python tools/compare_estimators.py``, 20 s per run, 2 workers, about 2.5 min;
paper scenario and gains, eps = 1e-5 m backlash, q rounded to 20 bits, dq and ddq absent,
pressures ideal; e = q_true - q_d in deg; "sat" the share of saturated commands; the
kinematic methods at their best setting of the tool's sweep, the model-based ones at the
chosen noise statement, 1 rad/s^3, their sweeps also in the tool's output):

=================  ======  ==========  ==========  ====  ==========  ==========  ===========
method             case    ARCBF RMS   ARCBF max   sat   PID RMS     dq err RMS  ddq err RMS
=================  ======  ==========  ==========  ====  ==========  ==========  ===========
ideal (paper)      1       4.80e-4     7.66e-4     0     6.23e-3     -           -
difference         1       diverged    (3.6 s)     75%   6.17e-3     5.4e-3      20
savgol 10 ms, p=2  1       1.83e-3     7.03e-3     44%   6.23e-3     7.6e-4      0.31
levant L=300       1       5.30e-3     1.49e-2     58%   6.30e-3     1.1e-3      0.39
kalman kinematic   1       1.63e-3     7.45e-3     34%   6.23e-3     6.4e-4      0.23
levant nominal     1       5.38e-4     1.36e-3     0     6.23e-3     6.2e-5      3.0e-3
eso nominal        1       4.88e-4     7.90e-4     0     6.23e-3     4.6e-5      1.5e-3
kalman nominal     1       4.83e-4     8.96e-4     0     6.23e-3     4.2e-5      1.7e-3
kalman adaptive    1       4.81e-4     8.51e-4     0     6.23e-3     4.1e-5      1.7e-3
yao nominal        1       1.65e-3     3.09e-3     0     6.23e-3     4.3e-5      2.9e-2
ideal (paper)      2       5.23e-4     1.04e-3     0     2.29e-2     -           -
kalman nominal     2       5.09e-4     9.33e-4     0     2.29e-2     3.8e-5      1.9e-3
eso nominal        2       5.18e-4     8.76e-4     0     2.29e-2     4.4e-5      2.3e-3
yao nominal        2       1.69e-3     3.19e-3     0     2.29e-2     3.8e-5      2.9e-2
=================  ======  ==========  ==========  ====  ==========  ==========  ===========

(dq err, ddq err: rad/s and rad/s^2 in the ARCBF loop; the truth's RMS is 1.9e-2 rad/s and
1.05e-2 rad/s^2 on Case 1, 2.4e-2 and 7.5e-2 on Case 2. Case 2 of every method and the open
loop on the same recorded data are in the tool's output.) PID uses dq only and is
indifferent to everything but differencing; ARCBF is not: its loop (k1 = 200 1/s) needs ddq
without lag, which no estimator from q alone gives at 20 bits. Every kinematic estimator
either lags (the loop saturates a third of the time or more) or passes the counts through.
The pressures carry the acceleration without lag (eq. 5); what the model leaves out is
small and slow, and a filter on it needs only 83 rad/s.

Choice: ``method = "kalman"``, ``acceleration_model = "nominal"``, ``jerk_rms_rad_s3 = 1``
(K = (0.0799, 6.66 1/s, 277 1/s^2) at 20 bits and 0.5 ms; 83 rad/s). It matches the
ideal sensors (4.83e-4 against 4.80e-4 deg on Case 1, 5.09e-4 against 5.23e-4 on Case 2:
1/13 and 1/45 of the PID), never saturates, and its gains follow from stated noise levels.
The ESO is as good in the loop (it is the same observer with placed poles) but needs its
bandwidth from somewhere; the Kalman filter's comes from the noise. "adaptive" is 0.4 %
better on Case 1, within noise on Case 2, and couples the estimator to the adaptation
law, so the nominal model, the same for every law, is the choice. The tracking RMS is flat
for jerk_rms_rad_s3 from 0.3 to 10 (4.9e-4 .. 4.8e-4); below 0.1 the filter lags (6.7e-4 at
0.03); 1 sits inside the plateau. A 17-bit encoder gives 5.4e-4, pressure noise of 100 kPa
(std) 5.0e-4.

Cost per step (median, Case 1 closed loop, this 2-core machine, two runs of the tool): the
Kalman estimator's update 5.5-5.7 us, estimator + ARCBF 31-32 us = 6.2-6.4 % of the 0.5 ms
period (ARCBF alone 24 us, 4.8-4.9 %). Most of the 5.7 us is the model (geometry, N(dq)) and the Measurement it builds.

Yao's treatment (Yao, Bu, Reedy, Chiu, IEEE/ASME TMech 5(1):79-91, 2000): split
alpha2_dot = alpha2_dot_c + alpha2_dot_u, where alpha2_dot_c uses the model's acceleration
(computable from the pressures and theta_hat) and alpha2_dot_u = d(alpha2)/d(x2)
(x2_dot - x2_dot_model) is left to the robust feedback of the next step, so the law
needs no measured ddq. Evaluated by feeding the model acceleration as ddq
(``ddq_from = "model"``): with the paper's gains 1.65e-3 deg on Case 1 (3.4x the ideal),
1.69e-3 on Case 2, no saturation. The part left out is 0.029 rad/s^2 RMS (d1 = 5000 sin t
over J, and friction errors), more than ddq itself on Case 1, and it reaches e3 through
d(alpha2_dot)/d(ddq) = -(J k1 - theta3)/(A1 dx_p/dq) - k2 = -8e8 Pa s^2/rad; k3 = 80 leaves
a load-pressure error worth 1e4 N m. Raising the robust gain works as the theory says: 8.3e-4
at k3 = 320, 6.3e-4 at k3 = 1280, within 15 % of the ideal sensors at the same k3
(5.5e-4); but the larger k3 costs the ideal loop 14 %. Estimating the residual r instead
(the Kalman filter) keeps the paper's gains and the paper's accuracy.
"""

from __future__ import annotations

import math
from collections import deque
from operator import mul
from typing import TYPE_CHECKING, Any, Callable, NamedTuple

from controller import kernels
from controller.errors import ArcHilError, ConfigError, MeasurementError
from controller.model import dxp_dq_m_per_rad, friction_n, valve_rate_bound_rad_s
from controller.params import EstimationParams, Scenario
from controller.pressure_observer import PressureObserver
from controller.types import Measurement, ValveCommand
from controller.valve import SpoolObserver

if TYPE_CHECKING:
    from controller.registry import Controller

# --------------------------------------------------------------------------- signals


class EstimatorSignals(NamedTuple):
    """What the estimator computed at the last step (SI units), for telemetry and tests.

    Attributes:
        t: time of the sample (s).
        q_hat: the estimator's angle (rad); the law gets the measured q.
        dq_hat: estimated rate (rad/s); the law gets it when dq arrives as NaN.
        ddq_hat: estimated acceleration (rad/s^2); the law gets it when ddq arrives as NaN.
        a_model: model acceleration of eq. (5) from the measured pressures (NaN without model).
        residual: estimated ddq - a_model, what the model leaves out (NaN without model).
        innovation: measured q minus the estimator's prediction of it (rad).
        dq_filled, ddq_filled: whether the law got the estimate (the channel arrived as NaN).
    """

    t: float
    q_hat: float
    dq_hat: float
    ddq_hat: float
    a_model: float
    residual: float
    innovation: float
    dq_filled: bool
    ddq_filled: bool


# --------------------------------------------------------------------------- gain design (once)


def kalman_gains(period_s: float, angle_std_rad: float, jerk_rms_rad_s3: float,
                 accel_std_rad_s2: float = 0.0) -> tuple[float, float, float]:
    """Steady-state Kalman gains (K_q, K_v, K_a) for x = [q, dq, a] observed through q.

    Model per period T (discrete white-noise jerk): the third state (the acceleration, or
    the residual acceleration the model leaves out) changes by ``jerk_rms_rad_s3 * T`` per
    period (std), held constant over the period; the model acceleration fed as input has
    white noise ``accel_std_rad_s2``; q is read with noise ``angle_std_rad`` (quantisation:
    step / sqrt(12)). The a-priori covariance solves the discrete algebraic Riccati equation
    (``scipy.linalg.solve_discrete_are``); K = P H^T (H P H^T + R)^-1. The problem is solved
    in units of (sigma_q, sigma_q / T, sigma_q / T^2), where it is well conditioned for any
    resolution, and checked.

    Computed once, at construction (numpy and scipy never run per step).

    Raises:
        ConfigError: the noise levels give no stable filter (the Riccati solution fails).
    """
    import numpy as np
    from scipy.linalg import solve_discrete_are

    if not (angle_std_rad > 0.0 and jerk_rms_rad_s3 > 0.0 and period_s > 0.0):
        raise ConfigError(f"estimation: the Kalman filter needs positive noise levels and period, "
                          f"got angle std {angle_std_rad}, jerk {jerk_rms_rad_s3}, T {period_s}")
    t, sigma = period_s, angle_std_rad
    f = np.array([[1.0, 1.0, 0.5], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    h = np.array([[1.0, 0.0, 0.0]])
    g_jerk = np.array([[1.0 / 6.0], [0.5], [1.0]]) * (jerk_rms_rad_s3 * t ** 3 / sigma)
    g_acc = np.array([[0.5], [1.0], [0.0]]) * (accel_std_rad_s2 * t * t / sigma)
    q = g_jerk @ g_jerk.T + g_acc @ g_acc.T
    r = np.array([[1.0]])
    try:
        p = solve_discrete_are(f.T, h.T, q, r)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ConfigError(f"estimation: no Kalman filter for these noise levels ({exc})") from exc
    k = (p @ h.T / (h @ p @ h.T + r)[0, 0]).ravel()
    poles = np.linalg.eigvals((np.eye(3) - np.outer(k, h)) @ f)
    residual = f @ (p - np.outer(p @ h.T, h @ p) / (h @ p @ h.T + r)[0, 0]) @ f.T + q - p
    if not (np.all(np.isfinite(k)) and np.max(np.abs(poles)) < 1.0
            and np.max(np.abs(residual)) <= 1e-8 * max(1.0, np.max(np.abs(p)))):
        raise ConfigError("estimation: the Riccati solution for these noise levels is not accurate "
                          "enough to give a stable filter")
    return float(k[0]), float(k[1] / t), float(k[2] / (t * t))


def closed_loop_poles(period_s: float, gains: tuple[float, float, float]) -> list[complex]:
    """Eigenvalues of (I - K H) F, the error dynamics of the predict-correct observer."""
    import numpy as np

    t = period_s
    f = np.array([[1.0, t, 0.5 * t * t], [0.0, 1.0, t], [0.0, 0.0, 1.0]])
    k = np.array(gains).reshape(3, 1)
    h = np.array([[1.0, 0.0, 0.0]])
    return [complex(v) for v in np.linalg.eigvals((np.eye(3) - k @ h) @ f)]


def equivalent_bandwidth_rad_s(period_s: float, gains: tuple[float, float, float]) -> float:
    """Geometric mean of the natural frequencies |ln z| / T of the observer's poles (rad/s)."""
    poles = closed_loop_poles(period_s, gains)
    product = 1.0
    for z in poles:
        product *= abs(complex(math.log(abs(z)), math.atan2(z.imag, z.real))) / period_s
    return product ** (1.0 / len(poles))


def eso_gains(period_s: float, bandwidth_rad_s: float) -> tuple[float, float, float]:
    """Gains of the linear ESO (Gao's bandwidth parametrisation, discretised).

    The predict-correct observer's error dynamics (I - L H) F get a triple pole at
    z = exp(-bandwidth T), the discrete image of (s + omega_0)^3; by Ackermann's formula on
    the pair (F, H F). Computed once, at construction.
    """
    import numpy as np

    t = period_s
    f = np.array([[1.0, t, 0.5 * t * t], [0.0, 1.0, t], [0.0, 0.0, 1.0]])
    c = np.array([[1.0, 0.0, 0.0]]) @ f
    obs = np.vstack([c, c @ f, c @ f @ f])
    p = math.exp(-bandwidth_rad_s * t)
    eye = np.eye(3)
    phi = (f - p * eye) @ (f - p * eye) @ (f - p * eye)
    # L such that eig(F - L C) = {p, p, p}; for (I - L H) F = F - L H F this is the same L.
    gain = phi @ np.linalg.solve(obs, np.array([[0.0], [0.0], [1.0]]))
    return float(gain[0, 0]), float(gain[1, 0]), float(gain[2, 0])


def savgol_coefficients(window: int, order: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Causal Savitzky-Golay weights (oldest sample first) of dq and ddq at the newest sample.

    Least-squares polynomial of degree ``order`` through the last ``window`` samples at
    tau_i = -(window - 1 - i) periods; returns the weights of its first and second
    derivative at tau = 0 per unit period (divide by T and T^2).
    """
    import numpy as np

    tau = np.arange(-(window - 1), 1, dtype=float)
    vander = np.vander(tau, order + 1, increasing=True)
    pinv = np.linalg.pinv(vander)
    return tuple(float(c) for c in pinv[1]), tuple(float(2.0 * c) for c in pinv[2])


# --------------------------------------------------------------------------- the model, eq. (5)


class AccelerationModel:
    """ddq from eq. (5) with the measured pressures and the controller's friction model.

    J ddq = dx_p/dq (P1 A1 - P2 A2) - m g L4 cos(q + beta0) - f,
    f = theta1 z1 - theta2 N(dq) z2 + theta3 dq (eqs. 6-7 as in eq. 20, with the dual
    friction states of eq. 27); the disturbance d1 is unknown and left out.
    """

    def __init__(self, scenario: Scenario):
        arm, cyl = scenario.arm, scenario.cylinder
        self._arm, self._fr = arm, scenario.friction
        self._a1, self._a2 = cyl.area1_m2, cyl.area2_m2
        self._mgl = arm.mass_kg * arm.gravity_m_s2 * arm.l4_m
        self._b0 = arm.beta0_rad
        self._inv_j = 1.0 / arm.inertia_kg_m2

    def __call__(self, q: float, dq: float, n: float, p1: float, p2: float, th1: float,
                 th2: float, th3: float, z1: float, z2: float) -> float:
        """ddq (rad/s^2) at angle q, rate dq with N(dq) = ``n`` (eq. 8), pressures P1, P2."""
        lever = dxp_dq_m_per_rad(q, self._arm)
        friction = th1 * z1 - th2 * n * z2 + th3 * dq
        return (lever * (p1 * self._a1 - p2 * self._a2) - self._mgl * math.cos(q + self._b0)
                - friction) * self._inv_j


# --------------------------------------------------------------------------- the estimators


class Estimator:
    """Base of the estimators: checks, the model acceleration, and filling the Measurement.

    Contract: :meth:`update` takes the time (s), the raw sample (channels the rig does not
    have arrive as NaN) and the last command (V), and returns the Measurement the law gets:
    q, P1, P2 as measured, dq and ddq as measured where finite and estimated where NaN, Ps
    as measured or, if NaN, the design supply pressure. State explicit; plain floats per step.
    The last command is part of the contract for estimators that model the valve; the ones
    here do not need it: the measured pressures already carry the valve's effect (eq. 5).

    The first sample starts the estimator at rest (dq = 0 and ddq = 0: the residual takes what
    the model's acceleration at the first pressures leaves out), as the paper's arm starts; a
    repeated instant (dt = 0) changes nothing. Periods other than the scenario's
    (a skipped cycle) are predicted over their true length with the fixed gains.

    A subclass implements ``_start(q, a)`` and ``_advance(dt, q, a_prev, a_now)`` and keeps
    ``_q``, ``_v``, ``_acc`` (its ddq estimate: a_model + residual with a model) and
    ``_innovation``.

    Raises (from :meth:`update`):
        MeasurementError: q, P1 or P2 is NaN or infinite; a pressure is far outside
            [Pr, Ps]; q jumped more than the valve's full flow allows in the elapsed time;
            time went backwards.
    """

    name = "estimator"
    #: Whether the observer itself takes the model acceleration as input.
    model_input = True

    def __init__(self, scenario: Scenario, params: EstimationParams):
        self.scenario, self.params = scenario, params
        self.period_s = scenario.timing.control_period_s
        self.count_rad = 2.0 * math.pi / 2 ** params.encoder_bits
        #: Standard deviation of q's error: quantisation (uniform, step / sqrt 12) and noise.
        self.angle_std_rad = math.sqrt(self.count_rad ** 2 / 12.0 + params.angle_noise_rad ** 2)
        self.max_rate_rad_s = params.rate_margin * valve_rate_bound_rad_s(scenario)
        self._jump_counts_rad = params.jump_margin_counts * self.count_rad
        #: How old a sample may be when it arrives [s] (0 offline and in lockstep): see
        #: :meth:`allow_sample_age`.
        self.sample_age_allowance_s = 0.0
        self._model = AccelerationModel(scenario) if params.acceleration_model != "none" else None
        self._ddq_model = params.ddq_from == "model"
        self._theta0 = tuple(scenario.arc.theta_hat0[:3])
        self._estimates: Any = None
        supply = scenario.supply
        margin = 0.5 * supply.supply_pressure_pa
        self._p_lo = supply.return_pressure_pa - margin
        self._p_hi = supply.supply_pressure_pa + margin
        self._ps = supply.supply_pressure_pa
        self._fr = scenario.friction
        #: The model-based pressure observer ([estimation] pressure_observer_hz; None: off) and
        #: the spool model it runs on where the valve does not report x_v: the law's own
        #: ([arc.valve]), or the static valve x_v = k_i u of eq. (19).
        self.pressure_observer = (PressureObserver(scenario, params.pressure_observer_hz)
                                  if params.pressure_observer_hz > 0.0 else None)
        valve = scenario.arc.valve
        self._spool_model = (SpoolObserver(scenario.valve.spool_gain_m_per_v, valve.natural_frequency_hz,
                                           valve.damping_ratio, valve.transport_delay_periods,
                                           self.period_s)
                             if self.pressure_observer is not None and valve.dynamic else None)
        self._law: Any = None                # whose theta_hat the pressure observer takes
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget the past: the next sample starts the estimator (at rest, dq = 0)."""
        self._t_prev: float | None = None
        self._q_raw_prev = 0.0
        self._q = self._v = self._acc = 0.0
        self._a_prev = 0.0
        self._z_bristle = 0.0
        self._innovation = 0.0
        self._signal_values: tuple | None = None       # built into EstimatorSignals on demand
        self._signals: EstimatorSignals | None = None
        self._x_v_prev = math.nan
        if self.pressure_observer is not None:
            self.pressure_observer.reset()
        if self._spool_model is not None:
            self._spool_model.reset()

    def use_estimates_of(self, controller: Any) -> bool:
        """Take theta_hat and z_hat from ``controller`` (an ARC) for the 'adaptive' model.

        Returns whether it has them; without (PID), the nominal model stays in use. The
        pressure observer takes the controller's theta_hat wherever it has one.
        """
        self._law = controller if hasattr(controller, "theta_hat") else None
        if (self.params.acceleration_model == "adaptive" and hasattr(controller, "theta_hat")
                and hasattr(controller, "z_hat")):
            self._estimates = controller
            return True
        return False

    @property
    def signals(self) -> EstimatorSignals | None:
        """The estimator's terms at the last step (None before the first)."""
        if self._signals is None and self._signal_values is not None:
            self._signals = EstimatorSignals(*self._signal_values)
        return self._signals

    # ------------------------------------------------------------------ step

    def _check(self, t: float, q: float, p1: float, p2: float) -> float | None:
        """Validate a sample; returns the elapsed time (None at the first sample)."""
        t_prev = self._t_prev
        problem = self._sample_problem(t, t_prev, q, p1, p2)
        if problem is not None:
            raise MeasurementError(problem)
        if t_prev is None:
            return None
        dt = t - t_prev
        jump = abs(q - self._q_raw_prev)
        limit = self.max_rate_rad_s * dt + self._jump_limit_rad()
        if jump > limit:
            raise MeasurementError(self._jump_message(jump, dt, limit))
        return dt

    def _sample_problem(self, t: float, t_prev: float | None, q: float, p1: float, p2: float) -> str | None:
        """What is wrong with a sample before the jump check (None: nothing): the messages of
        every estimator, the compiled ones' error codes included."""
        if not math.isfinite(q):
            return f"estimator {self.name}: arm angle q is not finite ({q})"
        if not (math.isfinite(p1) and math.isfinite(p2)):
            return f"estimator {self.name}: a chamber pressure is not finite (P1 = {p1}, P2 = {p2})"
        lo, hi = self._p_lo, self._p_hi
        if not (lo <= p1 <= hi and lo <= p2 <= hi):
            return (f"estimator {self.name}: P1 = {p1:.0f} Pa or P2 = {p2:.0f} Pa "
                    f"is outside the physical range {lo:.0f} .. {hi:.0f} Pa")
        if t_prev is None:
            return None if math.isfinite(t) else f"estimator {self.name}: time is not finite ({t})"
        if not t - t_prev >= 0.0:                        # NaN fails too
            return f"estimator {self.name}: time went backwards or is not finite ({t_prev} -> {t} s)"
        return None

    def allow_sample_age(self, age_s: float) -> None:
        """Let the jump check allow for samples up to ``age_s`` old when they arrive.

        In real time a sample's time is its frame's arrival. A frame that went out late (a
        sender stalled between its sample and its frame, a hub) arrives just before the next
        one: two samples taken tens of milliseconds apart look 0.2 ms apart (a 30-minute soak
        faulted so: "q jumped 2.3e-4 rad in 1.6e-4 s" after a 68 ms stall). The limit then
        grows by full flow over ``age_s``, as the plausibility monitor's angle step does
        (:mod:`hil.loops.plausibility`); the node passes its sensor timeout. 0 (the default,
        offline and in lockstep) is the check as it was.

        Raises:
            ValueError: ``age_s`` negative or not finite.
        """
        if not (math.isfinite(age_s) and age_s >= 0.0):
            raise ValueError(f"sample age allowance must be finite and >= 0 s, got {age_s!r}")
        self.sample_age_allowance_s = float(age_s)
        self._on_allowance()

    def _on_allowance(self) -> None:
        """A subclass that keeps the limit elsewhere (a kernel's parameters) updates it."""

    def _jump_limit_rad(self) -> float:
        """The jump check's allowance beyond full flow over dt: the counts, and full flow
        over the sample age allowed (exactly the counts where none is)."""
        if self.sample_age_allowance_s == 0.0:
            return self._jump_counts_rad
        return self._jump_counts_rad + self.max_rate_rad_s * self.sample_age_allowance_s

    def _jump_message(self, jump: float, dt: float, limit: float) -> str:
        age = self.sample_age_allowance_s
        return (f"estimator {self.name}: q jumped {jump:.3e} rad in {dt:.3e} s, more than the "
                f"{limit:.3e} rad the valve's full flow allows ({self.max_rate_rad_s:.3f} rad/s "
                f"x dt + {self.params.jump_margin_counts:g} counts"
                + (f", a sample up to {age:g} s old allowed" if age else "") + ")")

    def _model_acceleration(self, q: float, dq: float, n: float, p1: float, p2: float) -> float:
        src = self._estimates
        if src is not None:
            th, zh = src.theta_hat, src.z_hat
            return self._model(q, dq, n, p1, p2, th[0], th[1], th[2], zh[0], zh[1])
        th1, th2, th3 = self._theta0
        z = self._z_bristle
        return self._model(q, dq, n, p1, p2, th1, th2, th3, z, z)

    def update(self, t: float, raw: Measurement, u_prev_v: float = 0.0) -> Measurement:
        """One sample in, the law's Measurement out (see the class docstring)."""
        q, p1, p2 = raw.q_rad, raw.p1_pa, raw.p2_pa
        dt = self._check(t, q, p1, p2)
        if self.pressure_observer is not None:
            p1, p2 = self._observe_pressures(dt, q, raw, u_prev_v)
        model = self._model
        if dt is None:                                   # first sample: start at rest
            a_now = (self._model_acceleration(q, 0.0, friction_n(0.0, self._fr), p1, p2)
                     if model is not None else math.nan)
            self._start(q, a_now if model is not None and self.model_input else 0.0)
        elif dt > 0.0:
            if model is not None:
                # The friction at the rate of the step before (N(dq) evaluated once).
                v_prev = self._v
                n = friction_n(v_prev, self._fr)
                if self._estimates is None:             # LuGre bristle observer, eq. (7), Euler
                    z = self._z_bristle
                    self._z_bristle = z + dt * (v_prev - n * z)
                a_now = self._model_acceleration(q, v_prev + dt * self._acc, n, p1, p2)
            else:
                a_now = math.nan
            if self.model_input and model is not None:
                self._advance(dt, q, self._a_prev, a_now)
            else:
                self._advance(dt, q, 0.0, 0.0)
        else:                                            # same instant again: nothing new
            a_now = self._a_prev
        self._t_prev, self._q_raw_prev, self._a_prev = t, q, a_now

        dq_hat = self._v
        ddq_hat = a_now if self._ddq_model else self._acc
        dq_meas, ddq_meas, ps = raw.dq_rad_s, raw.ddq_rad_s2, raw.ps_pa
        dq_fill, ddq_fill = not math.isfinite(dq_meas), not math.isfinite(ddq_meas)
        self._signals = None
        self._signal_values = (t, self._q, dq_hat, ddq_hat, a_now,
                               (self._acc - a_now) if model is not None else math.nan,
                               self._innovation, dq_fill, ddq_fill)
        return Measurement(q_rad=q, dq_rad_s=dq_hat if dq_fill else dq_meas,
                           ddq_rad_s2=ddq_hat if ddq_fill else ddq_meas, p1_pa=p1, p2_pa=p2,
                           ps_pa=ps if math.isfinite(ps) else self._ps, x_v_m=raw.x_v_m)

    def _observe_pressures(self, dt: float | None, q: float, raw: Measurement,
                           u_prev_v: float) -> tuple[float, float]:
        """(P1_hat, P2_hat) of the pressure observer, advanced over ``dt`` at the arm's last
        estimated state, with the spool measured where the valve reports it (else the spool
        model's, or k_i u)."""
        spool = self._spool_model
        if spool is not None:
            x0 = spool.x_m
            if dt is not None and dt > 0.0:
                spool.push(u_prev_v)
                spool.advance(max(1, round(dt / self.period_s)))
            x1 = spool.x_m
        else:
            x0 = x1 = self.scenario.valve.spool_gain_m_per_v * u_prev_v
        x_v = raw.x_v_m
        if math.isfinite(x_v):
            x0 = self._x_v_prev if math.isfinite(self._x_v_prev) else x_v
            x1 = x_v
        self._x_v_prev = x_v
        law = self._law
        theta = law.theta_hat if law is not None else self.scenario.arc.theta_hat0
        return self.pressure_observer.update(0.0 if dt is None else dt, self._q, self._v, x0, x1,
                                             raw.p1_pa, raw.p2_pa, theta)

    # ------------------------------------------------------------------ per method

    def _start(self, q: float, a: float) -> None:
        self._q, self._v, self._acc = q, 0.0, a

    def _advance(self, dt: float, q: float, a_prev: float, a_now: float) -> None:
        raise NotImplementedError


class BackwardDifference(Estimator):
    """dq and ddq by backward differences of q (the reference that fails: 6 rad/s^2 a count)."""

    name = "difference"
    model_input = False

    def _advance(self, dt, q, a_prev, a_now):
        v = (q - self._q) / dt
        self._acc = (v - self._v) / dt
        self._innovation = q - (self._q + dt * self._v)
        self._q, self._v = q, v


_estimator_update = kernels.estimator_update
_estimator_update_packed = kernels.estimator_update_packed
_tuple_new = tuple.__new__
#: The law's state where the estimator takes no estimates from a law (the PID).
_NO_LAW = kernels.initial_state(type("_G", (), {"theta_hat0": (0.0,) * 6, "z_hat0_rad": 0.0})(), True)
_NONE = kernels.new_array(kernels.SP_QUEUE + 1, 0.0)


class KalmanEstimator(Estimator):
    """Fixed-gain Kalman filter on x = [q, dq, r], r the residual acceleration.

    With a model (``acceleration_model`` 'nominal' or 'adaptive'): ddq = a_model + r, the
    model acceleration of eq. (5) from the pressures entering as a known input, linear over
    the period between its two samples (exact for a ramp: q gains dt^2 (a0/3 + a1/6), dq
    gains dt (a0 + a1)/2). Without: r is ddq itself (a white-jerk kinematic filter).
    Gains from :func:`kalman_gains`.

    The update is compiled (:func:`controller.kernels.estimator_update`: the checks, the
    pressure observer on its spool model, the bristle observer, the predict-correct); this
    class packs its parameters once, keeps its state in the kernel's array and words the
    kernel's codes as MeasurementError. Its arrays, the pressure observer's and its spool
    model's are views into one backing array, which the update's kernel
    (:func:`controller.kernels.estimator_update_packed`) takes. The readable Python the kernel
    is held to, bit for bit, is tests/controller/reference_estimation.py.
    """

    name = "kalman"

    def __init__(self, scenario: Scenario, params: EstimationParams):
        super().__init__(scenario, params)
        self.gains = self._design()
        self._EP = self._parameters()
        self._CP = kernels.pack_chamber_parameters(scenario.arm, scenario.cylinder, scenario.supply)
        self._pack()
        self._warm()
        self._packed_update = kernels.direct(_estimator_update_packed)

    def _pack(self) -> None:
        """The backing array of the update's kernel (EB_* of :mod:`controller.kernels`): this
        estimator's arrays, the pressure observer's and its spool model's become views into it
        (zeros where there is none)."""
        K = kernels
        po, spool = self.pressure_observer, self._spool_model
        if po is None:
            self._OB_none = K.new_array(K.OB_COUNT, 0.0)
        if spool is None:
            self._SP_none = K.new_array(K.SP_QUEUE + 1, 0.0)
        self._EB = K.pack_arrays([(self, "_EP"), (self, "_ES"), (self, "_CP"),
                                  (po, "_OB") if po is not None else (self, "_OB_none"),
                                  (spool, "_SP") if spool is not None else (self, "_SP_none")])

    def _accel_std(self) -> float:
        if self._model is None or not self.model_input:
            return 0.0
        s = self.scenario
        lever = dxp_dq_m_per_rad(s.initial.q_rad, s.arm)
        cyl = s.cylinder
        return (lever * math.hypot(cyl.area1_m2, cyl.area2_m2) * self.params.pressure_noise_pa
                / s.arm.inertia_kg_m2)

    def _design(self) -> tuple[float, float, float]:
        return kalman_gains(self.period_s, self.angle_std_rad, self.params.jerk_rms_rad_s3,
                            self._accel_std())

    def _parameters(self):
        """The kernel's parameter array (indices ``EP_*``), every constant as the Python
        estimator computes it."""
        from controller.model import _n_series, _series_radius

        K = kernels
        s, fr = self.scenario, self.scenario.friction
        EP = K.new_array(K.EP_COUNT, 0.0)
        EP[K.EP_KQ], EP[K.EP_KV], EP[K.EP_KR] = self.gains
        EP[K.EP_PLO], EP[K.EP_PHI], EP[K.EP_PS] = self._p_lo, self._p_hi, self._ps
        EP[K.EP_MAXRATE], EP[K.EP_JUMP] = self.max_rate_rad_s, self._jump_limit_rad()
        EP[K.EP_MODEL] = 1.0 if self._model is not None else 0.0
        EP[K.EP_MODEL_INPUT] = 1.0 if self.model_input else 0.0
        EP[K.EP_DDQ_MODEL] = 1.0 if self._ddq_model else 0.0
        EP[K.EP_TH1], EP[K.EP_TH2], EP[K.EP_TH3] = self._theta0
        if self._model is not None:
            m = self._model
            EP[K.EP_A1], EP[K.EP_A2], EP[K.EP_MGL], EP[K.EP_B0], EP[K.EP_INVJ] = (
                m._a1, m._a2, m._mgl, m._b0, m._inv_j)
        g1, g3 = _n_series(fr)
        EP[K.EP_FS], EP[K.EP_FC], EP[K.EP_C1], EP[K.EP_C2], EP[K.EP_C3] = (
            fr.fs_rad, fr.fc_rad, fr.c1_s_per_rad, fr.c2_s_per_rad, fr.c3_s_per_rad)
        EP[K.EP_NRAD], EP[K.EP_G1], EP[K.EP_G3] = _series_radius(fr), g1, g3
        observer = self.pressure_observer
        EP[K.EP_PO] = 1.0 if observer is not None else 0.0
        EP[K.EP_SPOOL] = 1.0 if self._spool_model is not None else 0.0
        EP[K.EP_KI], EP[K.EP_PERIOD] = s.valve.spool_gain_m_per_v, self.period_s
        if observer is not None:
            om = observer.model
            EP[K.EP_OL1], EP[K.EP_OL2], EP[K.EP_OSUB] = observer.l1, observer.l2, observer.substeps
            EP[K.EP_OKI], EP[K.EP_OKQ], EP[K.EP_OSEPS] = om.k_i, om.kq, om.signed_eps
        th0 = s.arc.theta_hat0
        EP[K.EP_TH04], EP[K.EP_TH05], EP[K.EP_TH06] = th0[3], th0[4], th0[5]
        return EP

    @property
    def pressure_observer(self) -> PressureObserver | None:
        """The pressure observer the kernel runs (its state array); replacing it re-packs the
        parameters (its bandwidth, its sub-steps)."""
        return self._pressure_observer

    @pressure_observer.setter
    def pressure_observer(self, observer: PressureObserver | None) -> None:
        self._pressure_observer = observer
        EP = getattr(self, "_EP", None)
        if EP is not None:
            K = kernels
            flags = EP[K.EP_ADAPTIVE], EP[K.EP_HAS_LAW]
            self._EP = self._parameters()
            self._EP[K.EP_ADAPTIVE], self._EP[K.EP_HAS_LAW] = flags
            if getattr(self, "_EB", None) is not None:
                self._pack()                     # the new observer's array into a new backing

    def _warm(self) -> None:
        """The kernel compiled (or loaded) now, on copies, never inside a loop."""
        if not kernels.COMPILED or kernels._warm_estimator:
            return
        ES, OB, SP = self._ES.copy(), self._OB().copy(), self._SP().copy()
        for t in (0.0, self.period_s):
            _estimator_update(t, 0.0, math.nan, math.nan, self._ps, self._ps, math.nan, math.nan, 0.0,
                              self._EP, ES, self._CP, OB, SP, _NO_LAW)
        EB = self._EB.copy()
        for t in (0.0, self.period_s):
            _estimator_update_packed(t, 0.0, math.nan, math.nan, self._ps, self._ps, math.nan, math.nan,
                                     0.0, EB, _NO_LAW)
        kernels._warm_estimator = True

    def _on_allowance(self) -> None:
        self._EP[kernels.EP_JUMP] = self._jump_limit_rad()

    def reset(self) -> None:
        super().reset()
        ES = kernels.new_array(kernels.ES_COUNT, 0.0)
        ES[kernels.ES_XVPREV] = math.nan
        kernels.refill(self, "_ES", ES)          # in place: the update's kernel holds it packed

    def use_estimates_of(self, controller: Any) -> bool:
        adaptive = super().use_estimates_of(controller)
        self._EP[kernels.EP_ADAPTIVE] = 1.0 if adaptive else 0.0
        self._EP[kernels.EP_HAS_LAW] = 1.0 if self._law is not None else 0.0
        return adaptive

    def _OB(self):
        return self.pressure_observer._OB if self.pressure_observer is not None else _NONE

    def _SP(self):
        return self._spool_model._SP if self._spool_model is not None else _NONE

    def _law_state(self):
        law = self._law
        if law is None:
            return _NO_LAW
        S = getattr(law, "_S", None)
        if S is not None:
            return S
        S = _NO_LAW.copy()                          # a law whose state is not a kernel's
        K = kernels
        S[K.S_TH:K.S_TH + 6] = [float(v) for v in law.theta_hat]
        z = getattr(law, "z_hat", (0.0, 0.0))
        S[K.S_Z1], S[K.S_Z2] = float(z[0]), float(z[1])
        return S

    def update(self, t: float, raw: Measurement, u_prev_v: float = 0.0) -> Measurement:
        """One sample in, the law's Measurement out (see :class:`Estimator`;
        :func:`controller.kernels.estimator_update_packed`)."""
        law = self._law
        if law is None:
            LS = _NO_LAW
        else:
            LS = getattr(law, "_S", None)
            if LS is None:
                LS = self._law_state()
        q, x_v = raw.q_rad, raw.x_v_m
        code, dq, ddq, p1, p2, ps = self._packed_update(     # converts t and u_prev_v to floats
            t, q, raw.dq_rad_s, raw.ddq_rad_s2, raw.p1_pa, raw.p2_pa, raw.ps_pa, x_v,
            u_prev_v, self._EB, LS)
        if code:
            self._raise(code, t, raw)
        self._signals = None
        self._signal_values = t
        return _tuple_new(Measurement, (q, dq, ddq, p1, p2, ps, x_v))

    def _python_update(self, t: float, raw: Measurement, u_prev_v: float = 0.0) -> Measurement:
        """:meth:`update` through :func:`controller.kernels.estimator_update` with the arrays
        one by one (the update as it was before the packed kernel; every update with numba off)."""
        ES = self._ES
        po, spool = self.pressure_observer, self._spool_model
        code = _estimator_update(float(t), raw.q_rad, raw.dq_rad_s, raw.ddq_rad_s2, raw.p1_pa, raw.p2_pa,
                                 raw.ps_pa, raw.x_v_m, float(u_prev_v), self._EP, ES, self._CP,
                                 po._OB if po is not None else _NONE,
                                 spool._SP if spool is not None else _NONE, self._law_state())
        if code:
            self._raise(code, t, raw)
        self._signals = None
        self._signal_values = t
        dq, ddq, p1, p2, ps = ES[kernels.ES_OUT_DQ:kernels.ES_OUT_PS + 1].tolist()
        return Measurement(q_rad=raw.q_rad, dq_rad_s=dq, ddq_rad_s2=ddq, p1_pa=p1, p2_pa=p2, ps_pa=ps,
                           x_v_m=raw.x_v_m)

    if not kernels.COMPILED:                     # plain Python: numpy scalars, not floats
        update = _python_update

    def _raise(self, code: int, t: float, raw: Measurement) -> None:
        K, ES = kernels, self._ES
        if code in (K.EST_Q_NOT_FINITE, K.EST_P_NOT_FINITE, K.EST_P_OUT, K.EST_T_NOT_FINITE,
                    K.EST_T_BACKWARDS):
            t_prev = float(ES[K.ES_TPREV]) if code == K.EST_T_BACKWARDS else None
            problem = self._sample_problem(t, t_prev, raw.q_rad, raw.p1_pa, raw.p2_pa)
            raise MeasurementError(problem or f"estimator {self.name}: sample rejected (code {code})")
        if code == K.EST_JUMP:
            jump, dt, limit = float(ES[K.ES_ERR_A]), float(ES[K.ES_ERR_B]), float(ES[K.ES_ERR_C])
            raise MeasurementError(self._jump_message(jump, dt, limit))
        raise ArcHilError(f"spool observer: more than {self._spool_model._capacity} commands in flight")

    @property
    def signals(self) -> EstimatorSignals | None:
        """The estimator's terms at the last step (None before the first)."""
        if self._signals is None and self._signal_values is not None:
            K, ES = kernels, self._ES
            a = float(ES[K.ES_SIG_A])
            self._signals = EstimatorSignals(
                self._signal_values, float(ES[K.ES_Q]), float(ES[K.ES_V]), float(ES[K.ES_SIG_DDQ]), a,
                (float(ES[K.ES_ACC]) - a) if self._model is not None else math.nan,
                float(ES[K.ES_INNOV]), ES[K.ES_DQ_FILL] != 0.0, ES[K.ES_DDQ_FILL] != 0.0)
        return self._signals


class LinearEso(KalmanEstimator):
    """Linear extended state observer: the Kalman filter's structure, Gao's pole placement.

    Triple pole at the Kalman filter's equivalent bandwidth (the geometric mean of its
    poles' natural frequencies), so both are designed from the same noise statement.
    """

    name = "eso"

    def _design(self) -> tuple[float, float, float]:
        kalman = super()._design()
        self.bandwidth_rad_s = equivalent_bandwidth_rad_s(self.period_s, kalman)
        return eso_gains(self.period_s, self.bandwidth_rad_s)


class LevantDifferentiator(Estimator):
    """Second-order robust exact differentiator (Levant 2003), recursive form, explicit Euler.

    z0' = v0 = -l2 L^(1/3) |z0 - q|^(2/3) sgn(z0 - q) + z1
    z1' = v1 = -l1 L^(1/2) |z1 - v0|^(1/2) sgn(z1 - v0) + z2 + a_model
    z2' = -l0 L sgn(z1 - v0),       (l0, l1, l2) = (1.1, 1.5, 2),
    with L = ``jerk_max_rad_s3`` the bound of |d(residual)/dt| (of the jerk without model).
    """

    name = "levant"
    _LAMBDA = (1.1, 1.5, 2.0)

    def __init__(self, scenario: Scenario, params: EstimationParams):
        super().__init__(scenario, params)
        big_l = params.jerk_max_rad_s3
        l0, l1, l2 = self._LAMBDA
        self._k0, self._k1, self._k2 = l0 * big_l, l1 * math.sqrt(big_l), l2 * big_l ** (1.0 / 3.0)

    def _start(self, q, a):
        # at rest: dq = 0 and ddq = 0, so the residual is what the model's acceleration at the
        # first pressures leaves out (on an arm heavier or lighter than the design's, -a)
        self._q, self._v, self._r = q, 0.0, -a
        self._acc = 0.0

    def _advance(self, dt, q, a_prev, a_now):
        e0 = self._q - q
        v0 = self._v - self._k2 * abs(e0) ** (2.0 / 3.0) * (1.0 if e0 > 0.0 else -1.0 if e0 < 0.0 else 0.0)
        e1 = self._v - v0
        s1 = 1.0 if e1 > 0.0 else -1.0 if e1 < 0.0 else 0.0
        a_mid = 0.5 * (a_prev + a_now)
        v1 = self._r + a_mid - self._k1 * math.sqrt(abs(e1)) * s1
        self._q += dt * v0
        self._v += dt * v1
        self._r -= dt * self._k0 * s1
        self._acc = a_now + self._r
        self._innovation = -e0


class SavitzkyGolayDifferentiator(Estimator):
    """Causal Savitzky-Golay derivatives: a polynomial fit to the last samples, at the newest.

    Window ``savgol_window_s`` (rounded to periods, plus one), order ``savgol_order``;
    weights from :func:`savgol_coefficients` at construction, a deque and two dot products
    per step. Assumes the nominal period between samples.
    """

    name = "savgol"
    model_input = False

    def __init__(self, scenario: Scenario, params: EstimationParams):
        period = scenario.timing.control_period_s
        self.window = max(params.savgol_order + 2, int(round(params.savgol_window_s / period)) + 1)
        c1, c2 = savgol_coefficients(self.window, params.savgol_order)
        self._c1 = tuple(c / period for c in c1)
        self._c2 = tuple(c / (period * period) for c in c2)
        super().__init__(scenario, params)

    def _start(self, q, a):
        self._buf = deque([q] * self.window, maxlen=self.window)
        self._q, self._v, self._acc = q, 0.0, 0.0

    def _advance(self, dt, q, a_prev, a_now):
        self._innovation = q - (self._q + dt * self._v)
        buf = self._buf
        buf.append(q)
        self._q = q
        self._v = sum(map(mul, self._c1, buf))
        self._acc = sum(map(mul, self._c2, buf))


#: name -> estimator class (``[estimation] method``); "none" builds no estimator.
ESTIMATORS: dict[str, type[Estimator]] = {
    "difference": BackwardDifference,
    "kalman": KalmanEstimator,
    "eso": LinearEso,
    "levant": LevantDifferentiator,
    "savgol": SavitzkyGolayDifferentiator,
}


def make_estimator(scenario: Scenario, params: EstimationParams | None = None) -> Estimator | None:
    """The estimator the scenario's ``[estimation]`` table asks for (None for 'none').

    Raises:
        ConfigError: an unknown method, or settings that do not go together.
    """
    params = scenario.estimation if params is None else params
    if params.method == "none":
        return None
    try:
        cls = ESTIMATORS[params.method]
    except KeyError:
        raise ConfigError(f"estimation.method: unknown {params.method!r}; choose one of "
                          f"{['none', *sorted(ESTIMATORS)]}") from None
    if params.encoder_bits == 0:
        raise ConfigError(f"estimation.encoder_bits: required when method is {params.method!r}")
    if params.ddq_from == "model" and params.acceleration_model == "none":
        raise ConfigError("estimation.ddq_from: 'model' needs acceleration_model 'nominal' or 'adaptive'")
    return cls(scenario, params)


# --------------------------------------------------------------------------- composition


class EstimatingController:
    """An estimator in front of any controller; honours the ``Controller`` protocol.

    ``step`` hands the estimator's Measurement to the wrapped law and returns the law's
    command unchanged. ``name`` and ``signals`` are the wrapped law's (so recordings and
    telemetry see the law as before); ``estimator_signals`` are the estimator's.

    A Kalman estimator (or ESO) in front of the valve-aware law that takes its estimates (the
    rig's pair, as :func:`wrap` builds it) steps in one compiled call once the law's reference
    is anchored (:func:`controller.kernels.estimate_then_valve_aware_step_packed`): the same
    results, bit for bit, as the estimator's update and the law's step one after the other
    (tests/controller/test_packed.py), about 0.5 us less a period here (3.6 -> 3.1 us in one
    process, the signals read).
    """

    def __init__(self, estimator: Estimator, controller: "Controller"):
        self._estimator, self._controller = estimator, controller
        self.name = controller.name
        self._u_prev = 0.0
        self._last: Measurement | None = None
        self._pair_step = _one_call_step(estimator, controller)

    @property
    def estimator(self) -> Estimator:
        """The estimator in front (replacing it, e.g. by a wrapper that times it, makes the two
        step one after the other)."""
        return self._estimator

    @estimator.setter
    def estimator(self, estimator: Estimator) -> None:
        self._estimator = estimator
        self._pair_step = _one_call_step(estimator, self._controller)

    @property
    def controller(self) -> "Controller":
        """The law behind the estimator."""
        return self._controller

    @controller.setter
    def controller(self, controller: "Controller") -> None:
        self._controller = controller
        self._pair_step = _one_call_step(self._estimator, controller)

    def step(self, t: float, measurement: Measurement) -> ValveCommand:
        """Estimate, then the law. Raises MeasurementError from either."""
        law = self._controller
        pair = self._pair_step
        if pair is None or law._reference is None or law._python_reference:
            estimated = self._estimator.update(t, measurement, self._u_prev)
            command = law.step(t, estimated)
        else:           # KalmanEstimator.update, then ValveAwareArc.step, in one kernel call
            estimator = self._estimator
            q, dq, ddq, p1, p2, ps, x_v = measurement
            t_sample = law._t_sample
            code, dq, ddq, p1, p2, ps, law_code, command, signals = pair(
                t, q, dq, ddq, p1, p2, ps, x_v, self._u_prev, estimator._EB, law._S,
                t_sample is not None, 0.0 if t_sample is None else t_sample,
                law._command is not None, law._B)
            if code:
                estimator._raise(code, t, measurement)
            estimator._signals = None
            estimator._signal_values = t
            estimated = _tuple_new(Measurement, (q, dq, ddq, p1, p2, ps, x_v))
            if law_code:
                command = law._packed_refusal(law_code, t, estimated)
            else:       # ValveAwareArc.step's bookkeeping, written out: a method call is 70 ns
                law._t_sample = t
                law._stepped = law._va_stepped = True
                law._signals = signals
                law._prediction = None
                law._measurement = estimated
                command = law._command = _tuple_new(ValveCommand, command)
        self._u_prev = command.u_v
        self._last = estimated
        return command

    def reset(self) -> None:
        """Reset the law and the estimator."""
        self._controller.reset()
        self._estimator.reset()
        self._u_prev = 0.0
        self._last = None

    @property
    def signals(self) -> object:
        """The wrapped law's signals (ArcSignals, PidSignals)."""
        return self._controller.signals

    @property
    def reference(self) -> object:
        """The wrapped law's reference (anchored at its first step; None before it)."""
        return self._controller.reference

    @property
    def estimator_signals(self) -> EstimatorSignals | None:
        """The estimator's signals at the last step."""
        return self._estimator.signals

    @property
    def estimated_measurement(self) -> Measurement | None:
        """The Measurement the law got at the last step."""
        return self._last


def _one_call_step(estimator: Estimator, controller: "Controller"):
    """The compiled step of ``estimator`` then ``controller`` in one call
    (:func:`controller.kernels.estimate_then_valve_aware_step_packed`, compiled or loaded
    now), where they are a Kalman estimator (or ESO) taking its estimates from the valve-aware
    law, neither with its step replaced; None for any other pair, or interpreted."""
    from controller.valve_aware import ValveAwareArc

    if not (kernels.COMPILED and isinstance(estimator, KalmanEstimator)
            and type(estimator).update is KalmanEstimator.update
            and isinstance(controller, ValveAwareArc) and type(controller).step is ValveAwareArc.step
            and estimator._law is controller and "update" not in vars(estimator)
            and "step" not in vars(controller)):
        return None
    kernels.warm_up_estimate_then_valve_aware(estimator._EB, controller._B, estimator._ps)
    return kernels.direct(kernels.estimate_then_valve_aware_step_packed)


def wrap(controller: "Controller", scenario: Scenario,
         factory: Callable[[Scenario], Estimator | None] = make_estimator) -> "Controller":
    """``controller`` behind the scenario's estimator, or unchanged for method 'none'."""
    estimator = factory(scenario)
    if estimator is None:
        return controller
    estimator.use_estimates_of(controller)
    return EstimatingController(estimator, controller)
