"""PID baseline as an integrator would deploy it on a proportional-valve axis.

u = K_ff dq_d + K_p e + K_i int(e) + K_d de/dt, with e = q_d - q. The derivative acts on
the measured rate error (dq_d - dq), so no noisy differentiation is needed; the integral
is clamped and frozen while the output is saturated in the direction of the error
(conditional integration, the usual anti-windup). The tuning is documented in the README.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from controller.errors import MeasurementError
from controller.params import PidParams, ValveParams
from controller.trajectory import Reference, start_from
from controller.types import Measurement, ValveCommand


class PidSignals(NamedTuple):
    """Terms of the PID law at the last step (volts, radians)."""

    t: float
    q_d: float
    e: float
    p_term: float
    i_term: float
    d_term: float
    ff_term: float
    u_unsat: float
    u: float
    saturated: bool


class PidController:
    """PID with velocity feed-forward and anti-windup; same ``step`` contract as the ARC."""

    name = "PID"

    def __init__(self, gains: PidParams, valve: ValveParams, trajectory: Reference,
                 start_blend_s: float = 0.0):
        self.gains, self.valve, self.trajectory = gains, valve, trajectory
        #: Bumpless start, as the ARC's (:func:`controller.trajectory.start_from`).
        self.start_blend_s = start_blend_s
        self.reset()

    def reset(self) -> None:
        """Clear the integrator and the time base."""
        self._integral = 0.0
        self._t_prev: float | None = None
        self._reference: Reference | None = None     # set at the first step (bumpless start)
        self._e_prev = 0.0
        self._saturated_sign = 0.0
        self._signals: PidSignals | None = None

    @property
    def reference(self) -> Reference | None:
        """The reference tracked since the first step (anchored there; None before it)."""
        return self._reference

    @property
    def signals(self) -> PidSignals | None:
        """The terms of the law at the last step (None before the first step)."""
        return self._signals

    def initialise_bumpless(self, t: float, measurement: Measurement, u_in_force_v: float) -> None:
        """Take over at ``t`` from another controller whose command in force is ``u_in_force_v``:
        the integrator is set so that the output at ``t`` equals it (Astrom and Hagglund,
        Advanced PID Control, ch. 3: bumpless transfer), within the integrator's clamp; the
        reference is anchored where the arm is unless it is already set.

        Raises:
            MeasurementError: the angle or rate is not finite.
        """
        g = self.gains
        ref, e = self._error(t, measurement)
        others = (g.kp_v_per_rad * e + g.kd_v_s_per_rad * (ref.dq - measurement.dq_rad_s)
                  + g.kff_v_s_per_rad * ref.dq)
        i_term = u_in_force_v - others
        i_term = max(-g.integrator_limit_v, min(g.integrator_limit_v, i_term))
        self._integral = i_term / g.ki_v_per_rad_s if g.ki_v_per_rad_s > 0.0 else 0.0
        self._t_prev, self._e_prev = t, e

    def _error(self, t: float, measurement: Measurement):
        """(the reference at ``t``, q_d - q), the reference anchored where the arm is at the
        first call. Raises MeasurementError on a non-finite angle or rate."""
        if not (math.isfinite(measurement.q_rad) and math.isfinite(measurement.dq_rad_s)):
            raise MeasurementError(f"PID: measurement is not finite: {measurement}")
        if self._reference is None:
            self._reference = start_from(self.trajectory, t, measurement.q_rad, self.start_blend_s)
        ref = self._reference(t)
        return ref, ref.q - measurement.q_rad

    def step(self, t: float, measurement: Measurement) -> ValveCommand:
        """One control period at time ``t`` (s).

        Raises:
            MeasurementError: the angle or rate is not finite, or time went backwards.
        """
        g = self.gains
        ref, e = self._error(t, measurement)
        if self._t_prev is not None:
            dt = t - self._t_prev
            if dt < 0.0:
                raise MeasurementError(f"PID: time went backwards ({self._t_prev} -> {t})")
            # Trapezoidal integration, frozen while saturated in the error's direction.
            increment = 0.5 * (e + self._e_prev) * dt
            if not (self._saturated_sign != 0.0 and increment * self._saturated_sign > 0.0):
                self._integral += increment
        self._t_prev, self._e_prev = t, e
        i_term = g.ki_v_per_rad_s * self._integral
        if abs(i_term) > g.integrator_limit_v and g.ki_v_per_rad_s > 0.0:
            i_term = math.copysign(g.integrator_limit_v, i_term)
            self._integral = i_term / g.ki_v_per_rad_s
        p_term = g.kp_v_per_rad * e
        d_term = g.kd_v_s_per_rad * (ref.dq - measurement.dq_rad_s)
        ff_term = g.kff_v_s_per_rad * ref.dq
        u_unsat = p_term + i_term + d_term + ff_term
        u_max = self.valve.u_max_v
        u = max(-u_max, min(u_max, u_unsat))
        saturated = u != u_unsat
        self._saturated_sign = math.copysign(1.0, u_unsat) if saturated else 0.0
        self._signals = PidSignals(t=t, q_d=ref.q, e=e, p_term=p_term, i_term=i_term,
                                   d_term=d_term, ff_term=ff_term, u_unsat=u_unsat, u=u,
                                   saturated=saturated)
        return ValveCommand(u_v=u, saturated=saturated)
