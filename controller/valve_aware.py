"""ARC through the valve: the paper's law with the spool's lag and the transport delay in the
design (``[arc.valve] model = "second_order"``; beyond the paper, whose eq. 19 and Remark 2
take x_v = k_i u).

The paper's backstepping ends at step 2: the input u makes the load-pressure rate of eq. (38)
what e3's dynamics (40) need, through x_v = k_i u. On a rig the spool (S1) of
:mod:`controller.valve` lags its command and acts d periods late. The law gets one more step:

* **Step 2'**: eq. (39) solved in its own region gives the spool position the flow law needs,
  the virtual control x_vd = k_i u_39 (eq. VA1), with e4 = x_v - x_vd its deviation:
  e3' = (40) + theta4 f6 / k_i e4.
* **Command filter** (Farrell, Polycarpou, Sharma, Dong, IEEE TAC 2009): x_vd through
  :class:`controller.valve.CommandFilter` gives x_c, x_c', x_c'' (VA2), limited to the
  spool's stroke and rate, without differentiating x_vd.
* **Step 3, the spool loop**: the command that makes the spool follow x_c, the inverse of (S1)
  (:func:`controller.valve.spool_command`, VA3). With the filter at the spool's own dynamics
  (``filter_frequency_hz = 0``, the default) the inverse is the identity, u = x_vd / k_i, and x_c
  is where the spool will be: the law then knows its spool's lag (in the compensated errors and
  the prediction) without boosting the command. A faster filter inverts the spool up to it:
  measured on the rig scenario, at 100 Hz the same RMS and three times the mean |du|.
* **Compensated errors** (VA4): xi1' = -k1 xi1 + xi2, f1 xi2' = -k2 xi2 + xi3,
  xi3' = -k3 (theta4_hat / theta4min) xi3 + theta4_hat f6 / k_i (x_c - x_vd). The adaptation
  and the friction observer run on v2 = e2 - xi2, v3 = e3 - xi3, so that the filter's lag is
  not learnt as a parameter error.
* **Delay compensation** (VA5, predictor feedback: Krstic, Delay Compensation for Nonlinear,
  Adaptive, and PDE Systems, 2009): the command given now acts d periods from now, so the law
  is evaluated on the state predicted d periods ahead from the commands already sent. The
  spool's path over the delay is exact in the model (:meth:`SpoolObserver.predicted`); the
  chambers follow :class:`controller.pressure_observer.ChamberModel` with theta_hat and
  D2n_hat, the arm its rate and acceleration.
* **Spool observer** (VA6): where the valve reports its spool position (CiA 408 0x6301, the
  native ValveSpool frame: ``Measurement.x_v_m``), it corrects the model's offset; elsewhere
  the model runs alone on the commands sent.

Stability (a sketch; see the README): with the spool model exact, the spool follows x_c
(e4 = x_c - x_vd + x_v - x_c, the second part decaying with the spool's own error poles); with
the compensated errors v = e - xi the derivative of V = v1^2/2 + f1 v2^2/2 + v3^2/2 + the
paper's parameter and observer terms is the paper's (A3)-(A7) with e -> v, plus
theta4 f6/k_i v3 (x_v - x_c), a cascade term of an exponentially decaying input; xi is a
stable linear filter of x_c - x_vd, bounded while x_vd is, and small while the filter is fast
against x_vd. The predictor makes the loop after the first d periods the delay-free one when
the delay and the model are right (Krstic 2009). The robustness to a valve that is not the
model's is what ``hil margins`` measures.

Everything else is the paper's law (:class:`controller.arc.AdaptiveRobustController`), with
its ablations ARCF and ARCB as they are.

The whole step is compiled (:func:`controller.kernels.valve_aware_step`: the spool observer,
the prediction, the law, the command filter, the spool loop and the compensated errors in one
call; :func:`controller.kernels.valve_aware_step_packed` around it checks the measurement and
takes the sample's time); the spool observer and the command filter keep their state in the
arrays of :mod:`controller.valve`'s classes, which the step's kernel advances: views, as the
law's own arrays, into one backing array. The readable law the kernels are held to, bit for
bit, is tests/controller/reference_arc.py.
"""

from __future__ import annotations

import math

from controller import kernels
from controller.arc import _NO_SAMPLE, AdaptiveRobustController, ArcSignals

_make_signals = ArcSignals._make
_step_packed = kernels.valve_aware_step_packed
_tuple_new = tuple.__new__
from controller.errors import ArcHilError, MeasurementError
from controller.params import ValveModelParams
from controller.pressure_observer import ChamberModel
from controller.types import Measurement, ValveCommand
from controller.valve import CommandFilter, SpoolObserver


class ValveAwareArc(AdaptiveRobustController):
    """:class:`~controller.arc.AdaptiveRobustController` through the valve (module docstring).

    Args (besides the base class's, all keyword):
        valve_model: the law's valve ([arc.valve]).
        period_s: the control period T (the spool model and the delay are in periods).
        chamber_model: eq. (9) for the predictor (the law's k_q and eps).

    ``step`` keeps the base contract. Its signals are the base's at the predicted state, with
    ``q_d`` the reference at the sample's time (so e = q - q_d is the tracking error now),
    ``u_unsat`` and ``u`` the spool law's command, and ``x_vd``, ``x_c``, ``x_v_hat``.
    """

    def __init__(self, *, valve_model: ValveModelParams, period_s: float,
                 chamber_model: ChamberModel, **kwargs):
        self.valve_model = vm = valve_model
        self.period_s = period_s
        self.delay_periods = vm.transport_delay_periods
        super().__init__(**kwargs)
        kernels.refill(self, "_P", self._parameters(valve_model=vm, period_s=period_s))
        self.spool = SpoolObserver(self._ki, vm.natural_frequency_hz, vm.damping_ratio,
                                   vm.transport_delay_periods, period_s, vm.spool_observer_hz)
        #: The command filter at the spool's own dynamics makes its inverse the identity: the
        #: command is then x_vd / k_i itself (the filter still gives x_c, where the spool will be).
        self._invert = vm.filter_frequency_hz > 0.0
        if self._invert:
            f_hz, zeta = vm.filter_frequency_hz, vm.filter_damping
        else:
            f_hz, zeta = vm.natural_frequency_hz, vm.damping_ratio
        self.command_filter = CommandFilter(f_hz, zeta, period_s, self._ki * self._u_max, vm.max_rate_m_s)
        self.chambers = chamber_model
        self._substeps = vm.prediction_substeps
        self._path_x = kernels.new_array(self.delay_periods + 1)
        self._path_v = kernels.new_array(self.delay_periods + 1)
        self._V = kernels.new_array(kernels.V_COUNT)
        self._chamber = (float(chamber_model.k_i), chamber_model.kq, chamber_model.signed_eps)
        C = self._constants = kernels.new_array(kernels.VC_COUNT, 0.0)
        C[kernels.VC_INVERT] = 1.0 if self._invert else 0.0
        C[kernels.VC_FEEDBACK] = vm.spool_feedback
        C[kernels.VC_KI], C[kernels.VC_KQ], C[kernels.VC_SEPS] = self._chamber
        self._B = self._pack()
        self._warm_step()
        self._va_packed_step = kernels.direct(_step_packed)

    def _pack(self):
        """The backing array of the step's kernel (AB_*, VB_* of :mod:`controller.kernels`):
        the law's arrays, the command filter's and the spool observer's become views into it
        (before the spool exists, the paper's law's)."""
        if not hasattr(self, "_constants"):
            return super()._pack()
        return kernels.pack_arrays([(self, "_P"), (self, "_S"), (self, "_O"), (self, "_Rv"),
                                    (self, "_V"), (self.command_filter, "_CF"), (self, "_constants"),
                                    (self, "_path_x"), (self, "_path_v"), (self.spool, "_SP")])

    def _warm_step(self) -> None:
        """The step's kernel compiled (or loaded) now, on copies of the state, never in a loop."""
        if kernels._warm_valve_aware or not kernels.COMPILED:
            return
        kernels.warm_up_valve_aware(self._P, self._S)
        P = self._P
        q = 0.5 * (self.arm.q_min_rad + self.arm.q_max_rad)
        p = 0.5 * self.supply.supply_pressure_pa
        R = kernels.reference_parameters(None)
        for advance in (0, 1):
            kernels.valve_aware_step(advance, 1e-3 * advance, 1e-3 * advance, q, 0.0, 0.0, p, p, math.nan, q, 0.0,
                                     0.0, 0.0, q, self._invert, 0.0, *self._chamber, P,
                                     self._S.copy(), self._O.copy(), self.spool._SP.copy(),
                                     self.command_filter._CF.copy(), self._path_x.copy(),
                                     self._path_v.copy(), self._V.copy(), R)
        for has_t in (False, True):
            _step_packed(1e-3, q, 0.0, 0.0, p, p, math.nan, has_t, 0.0, has_t, self._B.copy())
        kernels._warm_valve_aware = True

    def reset(self) -> None:
        super().reset()
        if hasattr(self, "spool"):
            self.spool.reset()
            self.command_filter.reset()
        self._t_sample: float | None = None
        self._command: ValveCommand | None = None
        self._va_stepped = False
        self._prediction: tuple[float, Measurement] | None = None

    @property
    def xi(self) -> list[float]:
        """The compensated errors' filter states (xi1, xi2, xi3) of (VA4)."""
        return self._S[kernels.S_XI1:kernels.S_XI3 + 1].tolist()

    @property
    def prediction(self) -> tuple[float, Measurement] | None:
        """What the law stepped with last: the time and the state predicted d periods ahead
        (the measurement itself without a delay)."""
        if self._prediction is None and self._va_stepped:
            if self.delay_periods:
                v = self._V.tolist()
                K = kernels
                self._prediction = (v[K.V_T], Measurement(v[K.V_Q], v[K.V_DQ], v[K.V_ACC], v[K.V_P1],
                                                          v[K.V_P2], self._measurement.ps_pa, v[K.V_XV]))
            else:
                self._prediction = (self._t_sample, self._measurement)
        return self._prediction

    @property
    def signals(self) -> ArcSignals | None:
        s = self._signals
        if type(s) is tuple:                     # the packed step's values, named on a read
            s = self._signals = _tuple_new(ArcSignals, s)
            return s
        if s is None and self._va_stepped:
            o, v = self._O.tolist(), self._V.tolist()
            self._signals = _make_signals((
                o[0], v[kernels.V_QD], o[2], o[3], o[4], o[5], o[6], tuple(o[7:13]), o[13], o[14],
                o[15], o[16], v[kernels.V_UUNSAT], v[kernels.V_U], v[kernels.V_SAT] != 0.0,
                int(o[20]), o[21], o[22], v[kernels.V_XVD], v[kernels.V_XC], v[kernels.V_XVHAT]))
        return self._signals

    # ------------------------------------------------------------------ the step

    def step(self, t: float, measurement: Measurement) -> ValveCommand:
        """One control period at time ``t`` (s): observe, predict, the law, the spool loop
        (:func:`controller.kernels.valve_aware_step_packed`; the first step, which anchors the
        reference, a reference the kernel does not evaluate, and a step refused before anything
        changed by :meth:`_python_step`).

        A repeated instant (the sample the last step had: a real-time loop's period without a
        fresh one) holds the last command and changes nothing: the spool model and the
        compensated errors advance by the sample times, one command per sample (the valve
        holds it until the next).

        Raises:
            MeasurementError: as the base class (the measurement is checked before it is
                predicted), or time went backwards.
        """
        if self._reference is None or self._python_reference:
            return self._python_step(t, measurement)
        m = measurement
        t_sample = self._t_sample
        code, command, signals = self._va_packed_step(
            t, m.q_rad, m.dq_rad_s, m.ddq_rad_s2, m.p1_pa, m.p2_pa, m.x_v_m, t_sample is not None,
            0.0 if t_sample is None else t_sample, self._command is not None, self._B)
        if code:
            return self._packed_refusal(code, t, m)
        self._t_sample = t                       # as EstimatingController.step's one-call pair
        self._stepped = self._va_stepped = True
        self._signals = signals
        self._prediction = None
        self._measurement = m
        command = self._command = _tuple_new(ValveCommand, command)
        return command

    def _packed_refusal(self, code: int, t: float, m: Measurement) -> ValveCommand:
        """What :meth:`step` does where its kernel (or
        :func:`controller.kernels.estimate_then_valve_aware_step_packed`) gave ``code`` for
        ``m`` at ``t``: HOLD returns the command in force, REDO (nothing changed) takes the
        Python step, which raises; the others raise here."""
        if code == kernels.HOLD:
            return self._command
        if code == kernels.REDO:                 # nothing changed: the Python step raises
            return self._python_step(t, m)
        self._t_sample = t
        if code == kernels.QUEUE_FULL:
            raise ArcHilError(f"{self.name}: the spool observer's command queue is full")
        self._raise(code, t + self.delay_periods * self.period_s if self.delay_periods else t, m)

    def _python_step(self, t: float, measurement: Measurement) -> ValveCommand:
        """:meth:`step` through :func:`controller.kernels.valve_aware_step` with the arrays one
        by one (the step as it was before the packed kernel; every step with numba off)."""
        m = measurement
        self._check(m)
        advance = 0
        if self._t_sample is not None:
            dt = t - self._t_sample
            if dt < 0.0:
                raise MeasurementError(f"{self.name}: time went backwards ({self._t_sample} -> {t})")
            if dt == 0.0 and self._command is not None:
                return self._command
            if dt > 0.0:
                advance = max(1, round(dt / self.period_s))
        self._t_sample = t
        if self._reference is None:               # anchored at the sample, not the prediction
            self._anchor(t, m.q_rad)
        t_law = t + self.delay_periods * self.period_s if self.delay_periods else t
        if self._python_reference:
            reference = self._reference
            r = reference(t_law)
            q_d = reference(t).q if self.delay_periods else r.q
        else:
            r, q_d = _NO_SAMPLE, 0.0
        code, u, saturated = kernels.valve_aware_step(
            advance, t, t_law, m.q_rad, m.dq_rad_s, m.ddq_rad_s2, m.p1_pa, m.p2_pa, m.x_v_m,
            r.q, r.dq, r.ddq, r.dddq, q_d, self._invert, self.valve_model.spool_feedback,
            *self._chamber, self._P, self._S, self._O, self.spool._SP, self.command_filter._CF,
            self._path_x, self._path_v, self._V, self._R)
        if code:
            if code == kernels.QUEUE_FULL:
                raise ArcHilError(f"{self.name}: the spool observer's command queue is full")
            self._raise(code, t_law, m)
        self._stepped = self._va_stepped = True
        self._signals = self._prediction = None
        self._measurement = m
        self._command = ValveCommand(u_v=u, saturated=saturated)
        return self._command

    if not kernels.COMPILED:                     # plain Python: numpy scalars, not floats
        step = _python_step

    @property
    def spool_estimate_m(self) -> float:
        """The spool observer's x_v at the last sample (m)."""
        return self.spool.x_m
