"""The controller guard: a watch on a model-based law that hands the valve over to a fallback
when the law has gone wrong (issue 19).

A law whose model is far from the rig (a valve slower than designed for, an arm far from its
scenario) fails in a few recognisable ways before the arm goes far:

* **sustained saturation**: the command at its rail for more than
  :attr:`GuardParams.saturated_share` of a window (an exponential average of time constant
  :attr:`GuardParams.window_s`);
* **a limit cycle**: u's RMS above :attr:`GuardParams.band_hz` (a 2nd-order Butterworth
  high-pass in plain floats) over the same window beyond :attr:`GuardParams.band_rms_share`
  of the valve's range (a healthy law's chatter is tens of mV there), plus, for a law that
  inverts a deadzone, its band eps / k_i (the inverse jumps across it at every reversal),
  swinging both ways :data:`LIMIT_CYCLE_SWINGS` times in the window (a step of the command
  swings once);
* **an adaptation pinned at a bound**: an estimate (theta_hat of eq. 25, the lumped
  disturbances of ``[arc.disturbance]``) that travelled to a bound from :data:`PINNED_TRAVEL`
  of its box away and stayed there for :attr:`GuardParams.pinned_s`: the model cannot explain
  what the rig does.

:class:`GuardedController` wraps a controller (the law, with its estimator in front) and acts
on the first trip by its policy (:data:`FALLBACKS`):

* ``pid``: the PID of the scenario takes over **bumplessly**: its integrator is set so that
  its output equals the command in force (Astrom, Hagglund, Advanced PID Control, ch. 3),
  averaged over :data:`MEAN_WINDOWS` windows (in a limit cycle the command swings rail to rail;
  what the arm was being given is its mean), it tracks the law's own reference, and the
  estimator in front stays. It stays on until the controller is reset (a new run);
* ``hold``: the spool is commanded to neutral (0 V) from then on: the valve holds the arm;
* ``fault``: :class:`ControllerGuardTrip` is raised: the supervisor's FAULT
  (``controller_guard``), the safe command;
* ``watch``: the trip is recorded (:attr:`GuardedController.trip`), nothing else.

``on_switch(t, reason, message)`` is called once at the trip (the node logs it as an event).
Pure like the laws: time comes in as an argument, plain floats per period.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

from controller.errors import ArcHilError
from controller.params import Scenario
from controller.pid import PidController, PidSignals
from controller.types import Measurement, ValveCommand

#: What the guard does at a trip (``off``: no guard).
FALLBACKS = ("pid", "hold", "fault", "watch")
POLICIES = FALLBACKS + ("off",)
#: The kinds of trip.
REASONS = ("saturation", "limit_cycle", "adaptation_pinned")
#: An estimate counts as pinned at a bound only after it was this share of its box away from it
#: (theta6_hat starts at its bound 0 and stays within 1e-12 of it: not pinned).
PINNED_TRAVEL = 0.1
#: A limit cycle swings its band's sign at least this often within a window (30 Hz: 6 times).
LIMIT_CYCLE_SWINGS = 4
#: The command in force at a trip: its exponential average over this many watch windows.
MEAN_WINDOWS = 5.0


class ControllerGuardTrip(ArcHilError):
    """The guard found the law gone wrong and its policy is ``fault``."""


@dataclass(frozen=True)
class GuardParams:
    """The watches' windows and thresholds."""

    window_s: float = 0.1
    """Time constant of the saturation share and of the band RMS (s)."""
    saturated_share: float = 0.3
    """Sustained saturation: the window's saturated share beyond this."""
    band_hz: float = 10.0
    """The limit cycle's band: u above this frequency (Hz)."""
    band_rms_share: float = 0.1
    """A limit cycle: u's RMS in the band beyond this share of the valve's range u_max."""
    pinned_s: float = 5.0
    """An adaptation pinned: at its bound this long after it had moved (s). A truth close to its
    bound holds the estimate there for a while in a healthy run: the robustness campaign's
    sample 52 (LuGre sigma0 at 91 % of its box) keeps theta1_hat at its bound 1.6 s of 20 s in
    stretches up to a second, tracking twice as well as the PID; 1 s had tripped there."""


class GuardTrip(NamedTuple):
    """The first trip: when, why, and what was in force."""

    t_s: float
    reason: str
    message: str
    u_in_force_v: float
    policy: str


class ControllerWatch:
    """The three watches of the module docstring, one period at a time."""

    def __init__(self, period_s: float, u_max_v: float, params: GuardParams = GuardParams(),
                 band_allowance_v: float = 0.0):
        self.params = params
        self.period_s = period_s
        self.u_max_v = u_max_v
        #: The limit cycle's threshold: the share of u_max plus what the law's own inverse puts
        #: there (a deadzone inverse jumps across its band at every reversal of the flow).
        self.band_limit_v = params.band_rms_share * u_max_v + band_allowance_v
        self._a = 1.0 - math.exp(-period_s / params.window_s)
        self._a_mean = 1.0 - math.exp(-period_s / (MEAN_WINDOWS * params.window_s))
        # 2nd-order Butterworth high-pass (bilinear, prewarped), direct form II transposed
        w = math.tan(math.pi * min(params.band_hz * period_s, 0.49))
        k = 1.0 / (1.0 + math.sqrt(2.0) * w + w * w)
        self._b = (k, -2.0 * k, k)
        self._a1 = 2.0 * (w * w - 1.0) * k
        self._a2 = (1.0 - math.sqrt(2.0) * w + w * w) * k
        self.reset()

    def reset(self) -> None:
        self._sign = 0
        self._crossings: deque[float] = deque()
        self.u_mean_v = 0.0
        self._first = True
        self.saturated_share = 0.0
        self.band_ms = 0.0
        self._z1 = self._z2 = 0.0
        self._started = False
        self._far: dict[int, list[bool]] = {}
        self._pinned_since: dict[int, float] = {}

    @property
    def band_rms_v(self) -> float:
        return math.sqrt(self.band_ms)

    def update(self, t: float, u: float, saturated: bool,
               estimates: tuple[tuple[float, float, float, float], ...] = ()) -> tuple[str, str] | None:
        """One period; ``estimates`` are (value, low, high, start) of each adapted estimate.
        Returns (reason, message) at a trip, else None."""
        a = self._a
        p = self.params
        self.saturated_share += a * ((1.0 if saturated else 0.0) - self.saturated_share)
        if not self._started:                      # the filter at rest on the first command
            self._started = True
            self._z1 = (1.0 - self._b[0]) * u
            self._z2 = (self._b[2] - self._a2) * u
        b0, b1, b2 = self._b
        y = b0 * u + self._z1
        self._z1 = b1 * u - self._a1 * y + self._z2
        self._z2 = b2 * u - self._a2 * y
        self.band_ms += a * (y * y - self.band_ms)
        # an oscillation swings both ways: the band's sign changes of some size in the window
        # (a step of the command excites the band too, but swings once)
        small = 0.1 * self.band_limit_v
        if y > small or y < -small:
            sign = 1 if y > 0.0 else -1
            if sign != self._sign:
                self._sign = sign
                self._crossings.append(t)
        while self._crossings and self._crossings[0] < t - p.window_s:
            self._crossings.popleft()
        # the command averaged over the last few windows: what the arm was being given, a limit
        # cycle's swings averaged out (the first command: the law's start, healthy by then)
        if self._first:
            self._first = False
            self.u_mean_v = u
        else:
            self.u_mean_v += self._a_mean * (u - self.u_mean_v)
        if self.saturated_share > p.saturated_share:
            return ("saturation", f"the command saturated {100 * self.saturated_share:.0f} % of the last "
                                  f"{p.window_s:g} s")
        limit = self.band_limit_v
        if self.band_rms_v > limit and len(self._crossings) >= LIMIT_CYCLE_SWINGS:
            return ("limit_cycle", f"u's RMS above {p.band_hz:g} Hz is {self.band_rms_v:.2f} V over the "
                                   f"last {p.window_s:g} s (limit {limit:.2f} V): a limit cycle")
        for i, (value, lo, hi, _start) in enumerate(estimates):
            width = hi - lo
            far = self._far.setdefault(i, [False, False])    # been well away from lo, from hi
            if value - lo >= PINNED_TRAVEL * width:
                far[0] = True
            if hi - value >= PINNED_TRAVEL * width:
                far[1] = True
            at_low, at_high = value <= lo, value >= hi
            if not (at_low and far[0] or at_high and far[1]):
                self._pinned_since.pop(i, None)
                continue
            since = self._pinned_since.setdefault(i, t)
            if t - since >= p.pinned_s:
                return ("adaptation_pinned", f"estimate {i + 1} has been at its bound "
                                             f"{'low' if value <= lo else 'high'} {value:g} for "
                                             f"{t - since:.2f} s: the model does not explain the rig")
        return None


def _law_of(controller: Any) -> Any:
    """The law behind an estimator (:class:`controller.estimation.EstimatingController`)."""
    return getattr(controller, "controller", controller)


def adapted_estimates(law: Any) -> list[tuple[int, str]]:
    """(index, name) of the law's estimates that adapt: theta_hat_i with a rate, the lumped
    disturbances where on."""
    g = getattr(law, "gains", None)
    if g is None or not hasattr(law, "theta_hat"):
        return []
    out = [(i, f"theta{i + 1}") for i, rate in enumerate(g.gamma_rates) if rate > 0.0]
    if g.disturbance.gamma_d1n_pa_per_rad > 0.0:
        out.append((6, "D1n"))
    if g.disturbance.gamma_d2n_per_s2 > 0.0:
        out.append((7, "D2n"))
    return out


class GuardedController:
    """``primary`` under the watch, with a fallback (module docstring). Keeps the ``Controller``
    contract (``step``, ``reset``, ``signals``, ``name``) and the estimator's attributes.

    Args:
        primary: the law (an ARC variant), its estimator in front or not.
        scenario: for the fallback PID's gains and the valve's range.
        policy: one of :data:`FALLBACKS`.
        on_switch: called once at the trip with (t, reason, message).
    """

    def __init__(self, primary: Any, scenario: Scenario, policy: str = "pid",
                 params: GuardParams = GuardParams(),
                 on_switch: Callable[[float, str, str], None] | None = None):
        if policy not in FALLBACKS:
            raise ValueError(f"fallback {policy!r}: choose one of {FALLBACKS}")
        self.primary, self.scenario, self.policy, self.on_switch = primary, scenario, policy, on_switch
        self.name = primary.name
        self.law = _law_of(primary)
        law = self.law
        band = (law.eps_m / law.valve.spool_gain_m_per_v
                if getattr(law, "valve_mode", None) == "deadzone" else 0.0)
        self.watch = ControllerWatch(scenario.timing.control_period_s, scenario.valve.u_max_v, params,
                                     band_allowance_v=band)
        self._estimated = adapted_estimates(self.law)
        g = getattr(self.law, "gains", None)
        if g is not None:
            dist = g.disturbance
            box = list(zip(g.theta_min, g.theta_max)) + [(-dist.d1n_max_pa, dist.d1n_max_pa),
                                                          (-dist.d2n_max_pa_per_s, dist.d2n_max_pa_per_s)]
            starts = list(g.theta_hat0) + [0.0, 0.0]
            self._bounds = [(i, box[i][0], box[i][1], starts[i]) for i, _ in self._estimated]
        else:
            self._bounds = []
        self.reset()

    def reset(self) -> None:
        """Back on the law, its watch and the fallback cleared."""
        self.primary.reset()
        self.watch.reset()
        self.trip: GuardTrip | None = None
        self.fallback: PidController | None = None
        self._hold = False
        self._last_u = 0.0
        self._fallback_signals = None
        self._used: Measurement | None = None     # what the fallback stepped with

    # ------------------------------------------------------------------ contract

    @property
    def signals(self) -> object:
        if self.fallback is not None or self._hold:
            return self._fallback_signals
        return self.primary.signals

    @property
    def reference(self) -> object:
        return self.primary.reference

    @property
    def estimated_measurement(self) -> Measurement | None:
        """The Measurement the law (or the fallback) stepped with last, if an estimator made it."""
        if self._used is not None:
            return self._used
        return getattr(self.primary, "estimated_measurement", None)

    @property
    def estimator_signals(self) -> object:
        return getattr(self.primary, "estimator_signals", None)

    @property
    def theta_hat(self):
        return self.law.theta_hat

    @property
    def z_hat(self):
        return self.law.z_hat

    @property
    def active(self) -> str:
        """Who commands the valve: the law's name, "PID" (fallback) or "hold"."""
        if self.fallback is not None:
            return "PID"
        return "hold" if self._hold else self.name

    def step(self, t: float, measurement: Measurement) -> ValveCommand:
        """The law's command while it is healthy; the fallback's after a trip.

        Raises:
            ControllerGuardTrip: at a trip with the ``fault`` policy (and what the law raises).
        """
        if self.fallback is not None or self._hold:
            return self._fallback_step(t, measurement)
        command = self.primary.step(t, measurement)
        law = self.law
        values = list(law.theta_hat) + list(getattr(law, "d_hat", (0.0, 0.0)))
        estimates = tuple((values[i], lo, hi, start) for i, lo, hi, start in self._bounds)
        found = self.watch.update(t, command.u_v, command.saturated, estimates)
        if found is None or self.trip is not None:
            self._last_u = command.u_v
            return command
        reason, message = found
        # the command in force, averaged over the last windows (a limit cycle's swings out)
        self._last_u = self.watch.u_mean_v
        self.trip = GuardTrip(t, reason, message, self._last_u, self.policy)
        text = f"{self.name} guard ({reason}): {message}"
        if self.policy == "watch":
            self._notify(t, reason, f"{text}; watched only")
            self._last_u = command.u_v
            return command
        if self.policy == "fault":
            self._notify(t, reason, text)
            raise ControllerGuardTrip(text)
        if self.policy == "hold":
            self._hold = True
            self._notify(t, reason, f"{text}; the spool held in neutral")
        else:
            self.fallback = self._make_fallback(t, measurement)
            self._notify(t, reason, f"{text}; the PID took over bumplessly from {self._last_u:+.3f} V")
        return self._fallback_step(t, measurement)

    def _notify(self, t: float, reason: str, message: str) -> None:
        if self.on_switch is not None:
            self.on_switch(t, reason, message)

    def _make_fallback(self, t: float, measurement: Measurement) -> PidController:
        pid = PidController(self.scenario.pid, self.scenario.valve, self.primary.reference,
                            start_blend_s=0.0)
        used = self.estimated_measurement or measurement
        pid.initialise_bumpless(t, used, self._last_u)
        return pid

    def _fallback_step(self, t: float, measurement: Measurement) -> ValveCommand:
        estimator = getattr(self.primary, "estimator", None)
        if estimator is not None:                # the estimator in front goes on
            used = estimator.update(t, measurement, self._last_u)
            self._used = used
        else:
            used = measurement
        if self._hold:
            command = ValveCommand(0.0, False)
            q_d = self.primary.reference(t).q
            self._fallback_signals = PidSignals(t=t, q_d=q_d, e=q_d - used.q_rad, p_term=0.0,
                                                i_term=0.0, d_term=0.0, ff_term=0.0, u_unsat=0.0,
                                                u=0.0, saturated=False)
        else:
            command = self.fallback.step(t, used)
            self._fallback_signals = self.fallback.signals
        self._last_u = command.u_v
        return command


def guarded(controller: Any, scenario: Scenario, policy: str,
            on_switch: Callable[[float, str, str], None] | None = None,
            params: GuardParams = GuardParams()) -> Any:
    """``controller`` under the guard, or as it is when there is nothing to guard: the PID (the
    fallback itself), or the policy ``off``."""
    if policy == "off" or not hasattr(_law_of(controller), "theta_hat"):
        return controller
    return GuardedController(controller, scenario, policy, params, on_switch)
