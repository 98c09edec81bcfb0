"""PID baseline as an integrator would deploy it on a proportional-valve axis.

u = K_ff dq_d + K_p e + K_i int(e) + K_d de/dt, with e = q_d - q. The derivative acts on
the measured rate error (dq_d - dq), so no noisy differentiation is needed; the integral
is clamped and frozen while the output is saturated in the direction of the error
(conditional integration, the usual anti-windup). The tuning is documented in the README.

The step's arithmetic is compiled (:func:`controller.kernels.pid_step`, the paper's reference
evaluated inside it as for the ARC laws), called through :func:`controller.kernels.pid_step_packed`
on one backing array that holds the gains, the state, the signals and the reference; the readable
PID it is held to, bit for bit, is tests/controller/reference_arc.py's :class:`ReferencePid`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from controller import kernels
from controller.errors import MeasurementError
from controller.params import PidParams, ValveParams
from controller.trajectory import Reference, ReferenceSample, start_from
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


_make_signals = PidSignals._make
_pid_step = kernels.pid_step
#: A named tuple from a tuple of its fields without its ``__new__`` (a Python call): the same
#: type, fields and equality.
_tuple_new = tuple.__new__
_NO_SAMPLE = ReferenceSample(0.0, 0.0, 0.0, 0.0)


class PidController:
    """PID with velocity feed-forward and anti-windup; same ``step`` contract as the ARC."""

    name = "PID"

    def __init__(self, gains: PidParams, valve: ValveParams, trajectory: Reference,
                 start_blend_s: float = 0.0):
        self.gains, self.valve, self.trajectory = gains, valve, trajectory
        #: Bumpless start, as the ARC's (:func:`controller.trajectory.start_from`).
        self.start_blend_s = start_blend_s
        G = self._G = kernels.new_array(kernels.G_COUNT)
        G[kernels.G_KP], G[kernels.G_KI] = gains.kp_v_per_rad, gains.ki_v_per_rad_s
        G[kernels.G_KD], G[kernels.G_KFF] = gains.kd_v_s_per_rad, gains.kff_v_s_per_rad
        G[kernels.G_ILIM], G[kernels.G_UMAX] = gains.integrator_limit_v, valve.u_max_v
        self._Q = kernels.new_array(kernels.Q_COUNT)
        self.reset()
        #: _G, _I, _Q and _R are views into this one array, which the step's kernel takes.
        self._B = kernels.pack_arrays([(self, "_G"), (self, "_I"), (self, "_Q"), (self, "_Rv")],
                                      kernels.PB_COUNT)
        kernels.warm_pid()                       # compiled or loaded now, never inside a loop
        self._packed_step = kernels.direct(kernels.pid_step_packed)

    @property
    def _R(self):
        """The reference's array (:func:`controller.kernels.reference_parameters`); set, it is
        written into the backing array."""
        return self._Rv

    @_R.setter
    def _R(self, values) -> None:
        kernels.refill(self, "_Rv", values)

    def reset(self) -> None:
        """Clear the integrator and the time base."""
        kernels.refill(self, "_I", kernels.new_array(kernels.I_COUNT, 0.0))
        self._reference: Reference | None = None     # set at the first step (bumpless start)
        self._R = kernels.reference_parameters(None)
        self._python_reference = True
        self._stepped = False
        self._signals: PidSignals | None = None

    @property
    def reference(self) -> Reference | None:
        """The reference tracked since the first step (anchored there; None before it)."""
        return self._reference

    @property
    def signals(self) -> PidSignals | None:
        """The terms of the law at the last step (None before the first step)."""
        s = self._signals
        if type(s) is tuple:                     # the packed step's values, named on a read
            s = self._signals = _tuple_new(PidSignals, s)
        elif s is None and self._stepped:
            o = self._Q.tolist()
            s = self._signals = _make_signals((o[0], o[1], o[2], o[3], o[4], o[5], o[6], o[7], o[8],
                                               o[9] != 0.0))
        return s

    @property
    def integral(self) -> float:
        """The integrator's state, int(e) dt (rad s)."""
        return float(self._I[kernels.I_INTEGRAL])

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
        I = self._I
        I[kernels.I_INTEGRAL] = i_term / g.ki_v_per_rad_s if g.ki_v_per_rad_s > 0.0 else 0.0
        I[kernels.I_TPREV], I[kernels.I_HAS_T], I[kernels.I_EPREV] = t, 1.0, e

    def _anchor(self, t: float, q_rad: float) -> None:
        self._reference = start_from(self.trajectory, t, q_rad, self.start_blend_s)
        self._R = kernels.reference_parameters(self._reference)
        self._python_reference = self._R[kernels.R_KIND] == kernels.R_PYTHON

    def _error(self, t: float, measurement: Measurement):
        """(the reference at ``t``, q_d - q), the reference anchored where the arm is at the
        first call. Raises MeasurementError on a non-finite angle or rate."""
        if not (math.isfinite(measurement.q_rad) and math.isfinite(measurement.dq_rad_s)):
            raise MeasurementError(f"PID: measurement is not finite: {measurement}")
        if self._reference is None:
            self._anchor(t, measurement.q_rad)
        ref = self._reference(t)
        return ref, ref.q - measurement.q_rad

    def step(self, t: float, measurement: Measurement) -> ValveCommand:
        """One control period at time ``t`` (s) (:func:`controller.kernels.pid_step_packed`;
        the first step, which anchors the reference, and a refused one by :meth:`_python_step`).

        Raises:
            MeasurementError: the angle or rate is not finite, or time went backwards.
        """
        m = measurement
        if self._python_reference:               # before the first step too: no reference yet
            reference = self._reference
            if reference is None:
                return self._python_step(t, m)
            r = reference(t)
            code, command, signals = self._packed_step(t, m.q_rad, m.dq_rad_s, r.q, r.dq, self._B)
        else:                                    # the kernel evaluates the reference
            code, command, signals = self._packed_step(t, m.q_rad, m.dq_rad_s, 0.0, 0.0, self._B)
        if code:                                 # nothing changed: the Python step raises
            return self._python_step(t, m)
        self._stepped = True
        self._signals = signals
        return _tuple_new(ValveCommand, command)

    def _python_step(self, t: float, measurement: Measurement) -> ValveCommand:
        """:meth:`step` through :func:`controller.kernels.pid_step` with the arrays one by one
        (the step as it was before the packed kernel: the first step, the refused ones, and
        every step with numba off)."""
        m = measurement
        if self._reference is None:
            if not (math.isfinite(m.q_rad) and math.isfinite(m.dq_rad_s)):
                raise MeasurementError(f"PID: measurement is not finite: {m}")
            self._anchor(t, m.q_rad)
        r = self._reference(t) if self._python_reference else _NO_SAMPLE
        code, u, saturated = _pid_step(t, m.q_rad, m.dq_rad_s, r.q, r.dq, self._G, self._I,
                                       self._Q, self._R)
        if code == kernels.NOT_FINITE:
            raise MeasurementError(f"PID: measurement is not finite: {m}")
        if code == kernels.TIME_BACKWARDS:
            raise MeasurementError(f"PID: time went backwards ({float(self._I[kernels.I_TPREV])} -> {t})")
        self._stepped = True
        self._signals = None
        return ValveCommand(u_v=u, saturated=saturated)

    if not kernels.COMPILED:                     # plain Python: numpy scalars, not floats
        step = _python_step
