"""The model-residual monitor (issue 20): what the rig does against what the model the
controller carries says it must, every period.

A rig's commissioning mistakes (a swapped cable, a wrong scale, a reversed encoder, a
buffering gateway) give frames that are well-formed, fresh, in range and plausible from one
period to the next: :mod:`.plausibility` passes them. The model does not. Two residuals:

* **the force balance, eq. (5)** at the rod, per period::

      r_F = P1 A1 - P2 A2 - [J ddq + m g L4 cos(q + beta0) + sigma2 dq + sigma0 z_ss] / (dx_p/dq)

  at the middle of the last 2 x ``diff_s``, with dq and ddq the angle's central differences
  over it (an estimator's acceleration is eq. 5 from the same pressures: the balance would
  close on itself), the design's nominal mass and theta_hat(0)'s friction, z_ss = dq / N(dq)
  the bristles' steady state. What the model may
  leave out bounds it: the load known to ``load_uncertainty`` of m g L4 (a payload within it
  rides through), viscous friction anywhere in theta3's box, sigma0 z anywhere in theta1's
  box with |z| at most the bristles' Stribeck deflection, the scenario's disturbance
  amplitude, the inertia to ``load_uncertainty``; plus the transducers' noise;
* **the chamber-1 flow balance, eq. (9)** integrated over ``window_s`` (no derivative of a
  sensor: differences over the window)::

      r_V = A1 [x_p(q(t)) - x_p(q(t - W))] + V1 / beta [P1(t) - P1(t - W)]
            - sum T [Q1(x_v, P1, Ps) - C_t (P1 - P2)]

  with the valve's flow of eqs. (14)-(19) at the spool position: the valve's own report
  (CiA 408 0x6301, ValveSpool) where it has one, else k_i u of the command that acted (the
  static valve of eq. 19; not where the scenario has spool dynamics and no report). Its
  bound: the flow gain to ``flow_gain_uncertainty``, the bulk modulus within theta5's box,
  the leakage within theta6's, the encoder's and the transducers' resolution and noise.

Each bound's noise part is k sigma with k set from the stated false-alarm rate
(``false_alarms_per_hour``, one per 100 h by default): the chance that Gaussian noise
exceeds k sigma in one window of ``window_s`` is the rate times the window. A residual is
beyond its bound when |r| > bound; the monitor alarms when a residual stays beyond its bound
for ``hold_s`` (a single period that does is noise outside the model, a wrong value for
longer is a mistake). The message says what the residual points at: P1/P2 swapped (the
force balance closes with them exchanged), the angle moving against the valve's flow (a
reversed encoder or valve), a scale (the measured stroke over the flow's), and, from the
window, the lag at which the angle's stroke matches the flow's best (a buffering
gateway).

Pure: time comes in as an argument, plain floats per period (numpy only for the lag, at an
alarm).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from controller.model import arm_geometry, friction_n, signed_sqrt
from controller.params import Scenario
from controller.types import Measurement
from hil.loops.plausibility import RESOLUTION_FLOOR, ImplausibleSample

#: A lag is named when the best fit is at least this many periods late ...
LAG_PERIODS = 5
#: ... and its error is below this share of the error without a lag.
LAG_FIT = 0.5
#: A gap between two samples longer than this many periods empties the windows.
MAX_GAP_PERIODS = 20
#: The reasons, as the supervisor names them.
REASONS = ("model_residual", "flow_residual")


@dataclass(frozen=True)
class ResidualParams:
    """What the monitor assumes it knows, and how rarely it may be wrong."""

    false_alarms_per_hour: float = 0.01
    """The stated false-alarm rate (1/h) the noise parts of the bounds are set from."""
    window_s: float = 0.15
    """The flow balance's window (s): longer, a slow stroke stands out of the fixed terms (the
    leakage's, the noise's); shorter, an alarm comes sooner."""
    hold_s: float = 0.02
    """A residual beyond its bound this long alarms (s)."""
    load_uncertainty: float = 0.25
    """The arm's gravity load and inertia known to this share (a payload within it rides through)."""
    flow_gain_uncertainty: float = 0.25
    """The valve's flow gain known to this share (a catalogue's tolerance)."""
    bulk_modulus_range: tuple[float, float] = (0.6, 3.0)
    """The oil's bulk modulus within these factors of the scenario's (air in the oil lowers it;
    the shipped campaign draws 0.64 .. 2.9 times the paper's)."""
    leakage_uncertainty_m3_per_s_pa: float = 5.0e-12
    """The cylinder's internal leakage C_t known to this (the shipped campaign's range 0 .. 5e-12;
    a leak beyond it is a fault)."""
    diff_s: float = 0.01
    """dq and ddq of the force balance: the angle's central differences over 2 x this (s)."""
    max_lag_s: float = 0.05
    """The longest lag looked for (s)."""


def noise_factor(false_alarms_per_hour: float, window_s: float) -> float:
    """k such that |N(0, 1)| > k has the probability of a false alarm in one window."""
    p = false_alarms_per_hour * window_s / 3600.0
    return NormalDist().inv_cdf(1.0 - 0.5 * min(max(p, 1e-300), 0.5))


class ResidualMonitor:
    """The two residuals of the module docstring, one period at a time (:meth:`update`).

    Args:
        scenario: the design model (the controller's scenario) and its sensors.
        params: the monitor's assumptions and false-alarm rate.
    """

    def __init__(self, scenario: Scenario, params: ResidualParams = ResidualParams()):
        self.params = params
        self.period_s = period = scenario.timing.control_period_s
        self._arm, self._cyl = scenario.arm, scenario.cylinder
        arm = scenario.arm
        self._mgl = arm.mass_kg * arm.gravity_m_s2 * arm.l4_m
        self._j = arm.inertia_kg_m2
        self._b0 = arm.beta0_rad
        self._fr = scenario.friction
        g = scenario.arc
        self._sigma0, self._sigma2 = g.theta_hat0[0], g.theta_hat0[2]
        self._d_sigma0 = max(g.theta_max[0] - g.theta_hat0[0], g.theta_hat0[0] - g.theta_min[0])
        self._d_sigma2 = max(g.theta_max[2] - g.theta_hat0[2], g.theta_hat0[2] - g.theta_min[2])
        self._z_max = abs(scenario.friction.fs_rad)                 # the bristles' largest deflection
        self._sigma1_max = g.theta_max[1]
        self._d_max = abs(scenario.disturbance.amplitude_nm)
        self._ps, self._pr = scenario.supply.supply_pressure_pa, scenario.supply.return_pressure_pa
        self._eps = scenario.valve.signed_eps_m
        self._ki = scenario.valve.spool_gain_m_per_v
        self._kq = scenario.valve.flow_gain_m2_per_s_sqrt_pa
        tr = scenario.truth
        self._beta = tr.bulk_modulus_pa
        self._ct = tr.leakage_m3_per_s_pa
        lo, hi = params.bulk_modulus_range
        self._d_inv_beta = max(abs(1.0 / (lo * self._beta) - 1.0 / self._beta),
                               abs(1.0 / (hi * self._beta) - 1.0 / self._beta))
        self._d_ct = params.leakage_uncertainty_m3_per_s_pa
        sensors = scenario.sensors
        # the sensors' noise and resolution, at least what a protocol carries (plausibility's floors)
        step_p = max(sensors.pressure_step_pa, RESOLUTION_FLOOR["p1"])
        self._sigma_p = math.sqrt(sensors.pressure_noise_pa ** 2 + step_p ** 2 / 12.0)
        count = (2.0 * math.pi / 2 ** sensors.encoder.resolution_bits
                 if sensors.encoder.resolution_bits > 0 else sensors.angle_step_rad)
        count = max(count, RESOLUTION_FLOOR["q"])
        self._sigma_q = math.sqrt(sensors.angle_noise_rad ** 2 + count ** 2 / 12.0)
        self._k = noise_factor(params.false_alarms_per_hour, params.window_s)
        # the force bound's terms that do not change from period to period
        self._a1, self._a2 = scenario.cylinder.area1_m2, scenario.cylinder.area2_m2
        self._u_load = params.load_uncertainty
        self._d_viscous = self._d_sigma2 + 2.0 * self._sigma1_max        # |sigma1 dz| <= 2 sigma1 |dq|
        self._fixed_torque = self._d_sigma0 * self._z_max + self._d_max
        self._force_noise = self._k * self._sigma_p * math.hypot(self._a1, self._a2) * 2.0
        # ... and the flow bound's
        self._v01 = scenario.cylinder.v01_m3
        self._inv_beta = 1.0 / self._beta
        self._u_flow = params.flow_gain_uncertainty
        self._stroke_noise = self._k * self._a1 * self._sigma_q * 2.0          # times dx_p/dq
        self._compress_noise = self._k * self._sigma_p * 2.0 / self._beta      # times V1
        self._flow_usable = not scenario.spool.active
        self._n_window = max(1, int(round(params.window_s / period)))
        self._n_diff = max(1, int(round(params.diff_s / period)))
        self._n_hold = max(1, int(round(params.hold_s / period)))
        self._max_lag = max(1, int(round(params.max_lag_s / period)))
        self.reset()

    def reset(self) -> None:
        self._t_last: float | None = None
        self._restart()
        self.force_ratio = 0.0
        """The last |r_F| over its bound (beyond 1: beyond it)."""
        self.flow_ratio = 0.0
        """The last |r_V| over its bound."""
        self._last_force: tuple[float, ...] | None = None
        self.alarm: tuple[float, str, str] | None = None
        """The first alarm: (t, reason, message)."""
        self.structural_alarm: tuple[float, str, str] | None = None
        """The first alarm no parameter of the model could explain (P1/P2 exchanged, the angle
        against the valve's flow): what the ``fault`` policy faults on."""
        self.structural = False
        """Whether the alarm just reported is structural."""
        self._structural = False

    def _restart(self) -> None:
        """The windows empty (at the start, and after a gap of more than MAX_GAP_PERIODS)."""
        self._angles: deque[tuple[float, ...]] = deque()   # (t, q, P1, P2, dx_p/dq) of the last 2 x diff_s
        self._samples: deque[tuple[float, float, float, float, float]] = deque()
        self._flow_sum = 0.0                                          # sum of the window's flow volumes
        self._abs_flow_sum = 0.0
        self._leak_sum = 0.0
        self._beyond = {"model_residual": 0, "flow_residual": 0}

    # ------------------------------------------------------------------ the residuals

    def _force(self, q: float, dq: float, ddq: float, p1: float, p2: float, lever: float) -> tuple[float, float]:
        """(r_F, its bound) in N at the rod."""
        n = friction_n(dq, self._fr)
        z_ss = dq / n if n != 0.0 else 0.0
        gravity = self._mgl * math.cos(q + self._b0)
        j_ddq = self._j * ddq
        torque = j_ddq + gravity + self._sigma2 * dq + self._sigma0 * z_ss
        r = p1 * self._a1 - p2 * self._a2 - torque / lever
        model = (self._u_load * (abs(gravity) + abs(j_ddq)) + self._d_viscous * abs(dq) + self._fixed_torque)
        return r, model / abs(lever) + self._force_noise

    def update(self, t: float, raw: Measurement, u_prev_v: float) -> tuple[str, str] | None:
        """One period: the sample ``raw`` (what the sensors said; NaN channels are not used) and
        ``u_prev_v``, the command that acted over the period that ended. Returns (reason,
        message) at the first alarm and at the first structural one (:attr:`structural`), else
        None; after a structural alarm, None ever after."""
        if self.structural_alarm is not None:
            return None
        q, p1, p2 = raw.q_rad, raw.p1_pa, raw.p2_pa
        if not math.isfinite(q + p1 + p2):
            return None
        t_last = self._t_last
        if t_last is not None and t <= t_last:          # a repeated sample (real time): nothing new
            return None
        self._t_last = t
        dt = self.period_s if t_last is None else t - t_last
        if dt > MAX_GAP_PERIODS * self.period_s:       # the loop stood still: start again
            self._restart()
            dt = self.period_s
        lever, _slope, v1, _v2 = arm_geometry(q, self._arm, self._cyl)
        history = self._angles
        history.append((t, q, p1, p2, lever))
        if len(history) <= 2 * self._n_diff:
            return None
        if len(history) > 2 * self._n_diff + 1:
            history.popleft()
        # The force balance at the middle of the last 2 x diff_s, with dq and ddq from the
        # angle alone (central differences): an estimator's, eq. (5) from the same pressures,
        # would close the balance on itself.
        t_old, q_old = history[0][0], history[0][1]
        t_mid, q_mid, p1_mid, p2_mid, lever_mid = history[self._n_diff]
        h1, h2 = t_mid - t_old, t - t_mid
        dq = (q - q_old) / (h1 + h2)
        ddq = 2.0 * ((q - q_mid) / h2 - (q_mid - q_old) / h1) / (h1 + h2)
        r_f, bound_f = self._force(q_mid, dq, ddq, p1_mid, p2_mid, lever_mid)
        self._last_force = (q_mid, dq, ddq, p1_mid, p2_mid, lever_mid, r_f, bound_f)
        self.force_ratio = ratio = abs(r_f) / bound_f
        beyond = self._beyond
        n = beyond["model_residual"] + 1 if ratio > 1.0 else 0
        beyond["model_residual"] = n
        if n >= self._n_hold:
            return self._raise(t, "model_residual",
                               self._force_message(q_mid, dq, ddq, p1_mid, p2_mid, lever_mid, r_f, bound_f))
        # the flow balance of chamber 1 over the window
        x_v = raw.x_v_m
        if x_v != x_v:                                  # NaN: no report
            if not self._flow_usable:
                return None
            x_v = self._ki * u_prev_v
        a1 = self._a1
        x_p = (v1 - self._v01) / a1
        ps = raw.ps_pa
        if ps != ps:
            ps = self._ps
        flow = self._q1(x_v, p1, ps) * dt               # the command held over the time since the last sample
        dp = p1 - p2
        net = flow - self._ct * dp * dt
        abs_flow = flow if flow >= 0.0 else -flow
        dp_h = (dp if dp >= 0.0 else -dp) * dt
        samples = self._samples
        samples.append((x_p, p1, net, abs_flow, dp_h))
        self._flow_sum += net
        self._abs_flow_sum += abs_flow
        self._leak_sum += dp_h
        if len(samples) <= self._n_window:
            return None
        # the oldest sample starts the window; its flow is the period before it
        x0, p0, net_old, abs_old, dp_old = samples.popleft()
        self._flow_sum -= net_old
        self._abs_flow_sum = max(0.0, self._abs_flow_sum - abs_old)
        self._leak_sum = max(0.0, self._leak_sum - dp_old)
        stroke = a1 * (x_p - x0)
        dp1 = p1 - p0
        compress = v1 * self._inv_beta * dp1
        r_v = stroke + compress - self._flow_sum
        bound_v = (self._u_flow * self._abs_flow_sum + v1 * self._d_inv_beta * (dp1 if dp1 >= 0.0 else -dp1)
                   + self._d_ct * self._leak_sum
                   + self._stroke_noise * (lever if lever >= 0.0 else -lever) + v1 * self._compress_noise)
        self.flow_ratio = ratio = (r_v if r_v >= 0.0 else -r_v) / bound_v
        n = beyond["flow_residual"] + 1 if ratio > 1.0 else 0
        beyond["flow_residual"] = n
        if n >= self._n_hold:
            return self._raise(t, "flow_residual", self._flow_message(stroke, self._flow_sum - compress, v1))
        return None

    def _q1(self, x_v: float, p1: float, ps: float) -> float:
        """Q1 of eqs. (14)-(19) at the spool position (the plant's valve_flows, plain floats)."""
        eps, kq, pr = self._eps, self._kq, self._pr
        q1 = 0.0
        if x_v + eps >= 0.0:
            q1 += kq * (x_v + eps) * signed_sqrt(ps - p1)
        if -x_v + eps >= 0.0:
            q1 -= kq * (-x_v + eps) * signed_sqrt(p1 - pr)
        return q1

    def _raise(self, t: float, reason: str, message: str) -> tuple[str, str] | None:
        """An alarm: the first of any kind and the first structural one are reported."""
        self._beyond[reason] = 0
        structural = self._structural
        first = self.alarm is None
        if first:
            self.alarm = (t, reason, message)
        if structural:
            self.structural_alarm = (t, reason, message)
        self.structural = structural
        return (reason, message) if first or structural else None

    # ------------------------------------------------------------------ what it points at

    def _swap_fits(self) -> bool:
        """The force balance is well off with P1, P2 as they come and closes with them exchanged."""
        if self._last_force is None:
            return False
        q, dq, ddq, p1, p2, lever, r_f, bound_f = self._last_force
        swapped, bound_s = self._force(q, dq, ddq, p2, p1, lever)
        return abs(swapped) <= 0.3 * bound_s and abs(r_f) > 0.8 * bound_f

    def _force_message(self, q, dq, ddq, p1, p2, lever, r_f, bound_f) -> str:
        self._structural = swapped = self._swap_fits()
        hint = ("P1 and P2 look swapped: the balance closes with them exchanged" if swapped
                else "P1/P2 swapped, a leak, a wrong area or mass, an angle that is not the arm's?")
        return (f"pressure/acceleration inconsistent: P1 A1 - P2 A2 is {r_f / 1e3:+.1f} kN off eq. (5) "
                f"(the model allows {bound_f / 1e3:.1f} kN at this angle and rate) for "
                f"{self.params.hold_s * 1e3:.0f} ms: {hint}")

    def _flow_message(self, stroke: float, flow_stroke: float, v1: float) -> str:
        ratio = stroke / flow_stroke if flow_stroke != 0.0 else math.inf
        lag = self.best_lag_s(v1)
        lagging = lag is not None and lag[0] >= LAG_PERIODS * self.period_s and lag[1] < LAG_FIT
        self._structural = self._swap_fits() or ratio < 0.0     # a lag is a hint (best_lag_s)
        if self._swap_fits():
            hint = "P1 and P2 look swapped: the force balance closes with them exchanged"
        elif lagging:
            hint = (f"the angle lags the valve's flow by ~{lag[0] * 1e3:.0f} ms (the strokes fit "
                    f"{1 / max(lag[1], 1e-9):.1f}x better so): a buffering gateway?")
        elif ratio < 0.0:
            hint = "the angle moves against the valve's flow: an encoder (or the valve) reversed?"
        else:
            hint = (f"the angle moves {ratio:.2f}x what the valve's flow says: a wrong encoder scale, "
                    f"or a valve that does not follow its command?")
        return (f"the stroke over the last {self.params.window_s * 1e3:.0f} ms is {ratio:+.2f}x the "
                f"valve's flow (beyond its bound for {self.params.hold_s * 1e3:.0f} ms): {hint}")

    def best_lag_s(self, v1: float) -> tuple[float, float] | None:
        """(the lag in s at which the measured strokes of the window match the valve's best,
        least squares over 0 .. ``max_lag_s``; that fit's mean squared error over the one at no
        lag), None with too short a window; ``v1`` the chamber's volume now. A hint, not
        evidence: on an arm whose flow gain is 40 % off the scenario's, an excitation's strokes
        fit 2x better some 40 ms late too."""
        if len(self._samples) < 2 * self._max_lag + 2:
            return None
        data = np.array(self._samples)
        x_p, p1, net = data[:, 0], data[:, 1], data[:, 2]
        measured = self._a1 * np.diff(x_p)
        flow = net[1:] - v1 * self._inv_beta * np.diff(p1)
        n = len(measured)
        errors = [float(np.sum((measured[lag:] - flow[:n - lag]) ** 2)) / (n - lag)
                  for lag in range(self._max_lag + 1)]
        best = int(np.argmin(errors))
        return best * self.period_s, errors[best] / errors[0] if errors[0] > 0.0 else 1.0


#: What the monitor does at an alarm (``off``: no monitor).
RESIDUAL_POLICIES = ("fault", "watch", "off")


class ResidualAlarm(ImplausibleSample):
    """The residual monitor's alarm with the ``fault`` policy: the supervisor's FAULT with the
    reason (``model_residual`` or ``flow_residual``) and the safe command."""


class MonitoredController:
    """``inner`` (any controller: a law, its estimator in front, under the guard) with the
    residual monitor checking each sample before the law steps with it. Every attribute but
    ``step``, ``reset`` and the monitor's is the inner controller's.

    Args:
        inner: the controller.
        scenario: its design model (:class:`ResidualMonitor`).
        policy: ``fault`` (at a structural alarm, :attr:`ResidualMonitor.structural`, raise
            :class:`ResidualAlarm`: no command from this sample; another alarm, which an arm's
            numbers far from the scenario's could explain before identification, is reported
            and the law goes on) or ``watch`` (:attr:`residual_alarm` records it, the law goes on).
        on_alarm: called at each reported alarm with (t, reason, message, faults).
    """

    def __init__(self, inner, scenario: Scenario, policy: str = "fault",
                 params: ResidualParams = ResidualParams(), on_alarm=None):
        if policy not in ("fault", "watch"):
            raise ValueError(f"residual policy {policy!r}: choose one of {RESIDUAL_POLICIES}")
        self.inner, self.policy, self.on_alarm = inner, policy, on_alarm
        self.monitor = ResidualMonitor(scenario, params)
        self._u_prev = 0.0
        self._peaks = [0.0, 0.0]

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    @property
    def residual_alarm(self) -> tuple[float, str, str] | None:
        """(t, reason, message) of the monitor's first alarm, None if none."""
        return self.monitor.alarm

    def reset(self) -> None:
        self.inner.reset()
        self.monitor.reset()
        self._u_prev = 0.0
        self._peaks = [0.0, 0.0]

    def take_supervision(self) -> dict[str, float]:
        """Each residual's largest ratio to its bound since the last call (an alarm above 1),
        for telemetry's ``/supervision`` (a peak, so a plot at a lower rate hides no excursion)."""
        force, flow = self._peaks
        self._peaks = [0.0, 0.0]
        return {"residual/force_balance": force, "residual/flow_balance": flow, "residual/alarm_at": 1.0}

    def step(self, t: float, measurement: Measurement):
        """The monitor on the sample, then the inner controller's step.

        Raises:
            ResidualAlarm: at the alarm with the ``fault`` policy (and what the inner step raises).
        """
        monitor = self.monitor
        found = monitor.update(t, measurement, self._u_prev)
        peaks = self._peaks
        if monitor.force_ratio > peaks[0]:
            peaks[0] = monitor.force_ratio
        if monitor.flow_ratio > peaks[1]:
            peaks[1] = monitor.flow_ratio
        if found is not None:
            reason, message = found
            fault = self.policy == "fault" and monitor.structural
            if self.on_alarm is not None:
                self.on_alarm(t, reason, message, fault)
            if fault:
                raise ResidualAlarm(reason, f"{reason}: {message}")
        command = self.inner.step(t, measurement)
        self._u_prev = command.u_v
        return command


def monitored(controller, scenario: Scenario, policy: str, params: ResidualParams = ResidualParams(),
              on_alarm=None):
    """``controller`` with the residual monitor, or as it is with the policy ``off``."""
    if policy == "off":
        return controller
    return MonitoredController(controller, scenario, policy, params, on_alarm)
