"""Plausibility: a sample that passed its frame's checks (CRC, counter, range) but cannot be
physical is not used.

:class:`PlausibilityMonitor` checks each sample before the controller sees it, with limits
derived from the scenario (:func:`limits_for`), and raises :class:`ImplausibleSample`
naming the supervisor reason:

* ``angle_step``: q moved more since the last sample than the valve can move the arm: the
  rate at full stroke and supply pressure (Q = k_q (k_i u_max + |eps|) sqrt(Ps - Pr),
  :func:`controller.model.full_opening_flow_m3_s`, the cylinder's smaller area, the
  workspace's shortest lever dx_p/dq), times the time between the two
  samples (at least one period; in real time plus the oldest a sample may be, the sensor
  timeout, since a backlog after a stall can arrive in a burst) and a margin of 1.5, plus
  the sensor's noise (6 sigma twice) and two resolution steps.
* ``rate_range``: |dq| beyond 1.5 times that rate (plus the rate sensor's noise).
* ``pressure_range``: P1 or P2 outside [Pr, Ps] widened by 5 % of Ps (and the noise).
* ``supply_collapse``: Ps below 70 % of the scenario's supply pressure.
* ``frozen_channel``: a channel whose noise makes a repeat unlikely gave exactly the same
  value for N periods in a row, N such that a working sensor does so with probability
  below 1e-9 (the chance of a repeat is about step / (sigma sqrt(4 pi)) for a noise sigma
  read at a resolution ``step``); channels without noise (the paper's ideal sensors, an
  encoder at rest) are not checked.
* ``tracking_limit``: |q - q_d| beyond ``tracking_limit_rad`` (2 deg by default): the arm
  does not follow (a stuck spool, a lost load), whatever the sensors say.

A NaN channel (one the sensor set lacks) is not checked.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from controller.errors import ArcHilError
from controller.model import valve_rate_bound_rad_s
from controller.params import Scenario
from controller.types import Measurement

#: Resolution floors of the channels as a protocol carries them (the native DBC's: 1e-6 rad,
#: 1 kPa; CANopen's are finer), used where the scenario's sensors do not quantise.
RESOLUTION_FLOOR = {"q": 1e-6, "dq": 1e-5, "ddq": 1e-5, "p1": 1e3, "p2": 1e3, "ps": 1e3}
#: Probability below which N identical values in a row count as a frozen sensor.
FROZEN_PROBABILITY = 1e-9


class ImplausibleSample(ArcHilError):
    """A sample that cannot be physical; ``reason`` is the supervisor's fault reason."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason

    def __reduce__(self):                 # pickles across processes like every project error
        return (type(self), (self.reason, str(self)))


@dataclass(frozen=True)
class PlausibilityLimits:
    """What a physical sample stays within (see the module docstring); from :func:`limits_for`."""

    max_rate_rad_s: float
    """The fastest the valve can move the arm [rad/s]."""
    max_step_rad: float
    """The largest plausible change of q in one period [rad]."""
    step_margin_rad: float
    """Of which the sensor's noise and resolution [rad]; over a longer time between two
    samples (a real-time loop's late frame) the rate part grows with it."""
    period_s: float
    pressure_min_pa: float
    pressure_max_pa: float
    supply_min_pa: float
    frozen_periods: Mapping[str, int]
    """channel -> identical values in a row that mean frozen (channels without noise absent)."""
    tracking_limit_rad: float = math.radians(2.0)
    max_rate_limit_rad_s: float = math.inf
    """The largest plausible |dq| [rad/s]: 1.5 x the valve's maximum rate plus the rate noise."""
    sample_age_s: float = 0.0
    """How old a sample may be when used (real time: the sensor timeout; lockstep: 0). Two
    samples received close together may have been measured up to this much further apart (a
    backlog delivered in a burst after a stall), so the angle step allows for it."""


def max_rate_rad_s(scenario: Scenario) -> float:
    """The joint rate at full valve opening and supply pressure, at the workspace's shortest
    lever (:func:`controller.model.valve_rate_bound_rad_s`, the estimator's bound too)."""
    return valve_rate_bound_rad_s(scenario)


def _frozen_periods(noise: float, step: float) -> int | None:
    if not noise > 0.0:
        return None
    p_repeat = min(1.0, step / (noise * math.sqrt(4.0 * math.pi))) if step > 0 else 0.0
    if p_repeat >= 0.5:
        return None
    if p_repeat <= 0.0:
        return 3
    return max(3, math.ceil(math.log(FROZEN_PROBABILITY) / math.log(p_repeat)) + 1)


def limits_for(scenario: Scenario, period_s: float, *,
               tracking_limit_rad: float = math.radians(2.0), sample_age_s: float = 0.0) -> PlausibilityLimits:
    """The limits of a run of ``scenario`` at ``period_s``."""
    s = scenario.sensors
    sup = scenario.supply
    rate = max_rate_rad_s(scenario)
    q_step = max(s.angle_step_rad, RESOLUTION_FLOOR["q"])
    p_step = max(s.pressure_step_pa, RESOLUTION_FLOOR["p1"])
    frozen = {}
    for channel, noise, step in (("q", s.angle_noise_rad, q_step),
                                 ("dq", s.rate_noise_rad_s, max(s.rate_step_rad_s, RESOLUTION_FLOOR["dq"])),
                                 ("ddq", s.accel_noise_rad_s2, max(s.accel_step_rad_s2, RESOLUTION_FLOOR["ddq"])),
                                 ("p1", s.pressure_noise_pa, p_step), ("p2", s.pressure_noise_pa, p_step),
                                 ("ps", s.pressure_noise_pa, p_step)):
        n = _frozen_periods(noise, step)
        if n is not None and channel in s.channels:
            frozen[channel] = n
    p_margin = max(0.05 * sup.supply_pressure_pa, 12.0 * s.pressure_noise_pa + 2.0 * p_step)
    return PlausibilityLimits(
        max_rate_rad_s=rate,
        max_step_rad=1.5 * rate * period_s + 12.0 * s.angle_noise_rad + 2.0 * q_step,
        step_margin_rad=12.0 * s.angle_noise_rad + 2.0 * q_step, period_s=period_s, sample_age_s=sample_age_s,
        pressure_min_pa=sup.return_pressure_pa - p_margin,
        pressure_max_pa=sup.supply_pressure_pa + p_margin,
        supply_min_pa=0.7 * sup.supply_pressure_pa,
        frozen_periods=frozen,
        tracking_limit_rad=tracking_limit_rad,
        max_rate_limit_rad_s=1.5 * rate + 12.0 * s.rate_noise_rad_s + 2.0 * max(s.rate_step_rad_s,
                                                                               RESOLUTION_FLOOR["dq"]))


class PlausibilityMonitor:
    """Checks each sample against :class:`PlausibilityLimits`; see the module docstring.

    Args:
        limits: the run's limits.
        reference: t -> q_d [rad] (the trajectory), for the tracking limit; None: not checked
            (nor a period where it gives NaN: a reference anchored at activation, not yet).
    """

    def __init__(self, limits: PlausibilityLimits, reference: Callable[[float], float] | None = None) -> None:
        self.limits = limits
        self.reference = reference
        self._last_q: float | None = None
        self._last_t = 0.0
        self._last: dict[str, float] = {}
        self._repeats: dict[str, int] = dict.fromkeys(limits.frozen_periods, 0)
        self.checked = 0

    def reset(self) -> None:
        """Forget the history (a new activation)."""
        self._last_q = None
        self._last.clear()
        self._repeats = dict.fromkeys(self.limits.frozen_periods, 0)

    def check(self, t_s: float, m: Measurement) -> None:
        """Raise :class:`ImplausibleSample` if ``m`` (taken at ``t_s``) cannot be physical."""
        lim = self.limits
        self.checked += 1
        q = m.q_rad
        if math.isfinite(q):
            last = self._last_q
            if last is not None:
                dt = max(t_s - self._last_t, lim.period_s) + lim.sample_age_s
                allowed = 1.5 * lim.max_rate_rad_s * dt + lim.step_margin_rad
                if abs(q - last) > allowed:
                    raise ImplausibleSample(
                        "angle_step", f"implausible angle: q moved {math.degrees(q - last):+.4f} deg in "
                        f"{dt * 1e3:.3g} ms (to {math.degrees(q):.4f} deg), more than the valve can move "
                        f"the arm ({math.degrees(allowed):.4f} deg at {lim.max_rate_rad_s:.3g} rad/s)")
            self._last_q, self._last_t = q, t_s
            if self.reference is not None:
                error = q - self.reference(t_s)            # NaN: no reference yet, not checked
                if abs(error) > lim.tracking_limit_rad:
                    raise ImplausibleSample(
                        "tracking_limit", f"tracking error {math.degrees(error):+.3f} deg (q "
                        f"{math.degrees(q):.4f} deg, q_d {math.degrees(q - error):.4f} deg) beyond the "
                        f"limit {math.degrees(lim.tracking_limit_rad):.3g} deg: the arm does not follow")
        dq = m.dq_rad_s
        if math.isfinite(dq) and abs(dq) > lim.max_rate_limit_rad_s:
            raise ImplausibleSample(
                "rate_range", f"implausible rate: dq = {dq:+.4g} rad/s, beyond what the valve can drive "
                f"({lim.max_rate_limit_rad_s:.3g} rad/s)")
        ps = m.ps_pa
        if math.isfinite(ps) and ps < lim.supply_min_pa:
            raise ImplausibleSample(
                "supply_collapse", f"supply pressure collapsed: Ps = {ps / 1e6:.3f} MPa, below "
                f"{lim.supply_min_pa / 1e6:.3f} MPa (70 % of the scenario's)")
        for name, p in (("P1", m.p1_pa), ("P2", m.p2_pa), ("Ps", ps)):
            if math.isfinite(p) and not lim.pressure_min_pa <= p <= lim.pressure_max_pa:
                raise ImplausibleSample(
                    "pressure_range", f"implausible pressure: {name} = {p / 1e6:.3f} MPa outside "
                    f"[{lim.pressure_min_pa / 1e6:.3f}, {lim.pressure_max_pa / 1e6:.3f}] MPa")
        if lim.frozen_periods:
            values = {"q": q, "dq": m.dq_rad_s, "ddq": m.ddq_rad_s2, "p1": m.p1_pa, "p2": m.p2_pa, "ps": ps}
            last_values, repeats = self._last, self._repeats
            for channel, n in lim.frozen_periods.items():
                v = values[channel]
                if not math.isfinite(v):
                    continue
                if last_values.get(channel) == v:
                    repeats[channel] += 1
                    if repeats[channel] + 1 >= n:
                        raise ImplausibleSample(
                            "frozen_channel", f"frozen sensor: {channel} = {v:.9g} in {n} periods in a row, "
                            f"which its noise makes less likely than {FROZEN_PROBABILITY:g}")
                else:
                    repeats[channel] = 0
                    last_values[channel] = v
