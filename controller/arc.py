"""The adaptive robust backstepping controller of Section 3 (eqs. 24-45) and its ablations.

One class, three configurations (Section 4):

* ARCBF: backlash/deadzone compensation (eps of the valve) and the dual friction observer;
* ARCF:  the same with eps = 0 in the controller;
* ARCB:  no friction compensation (z1_hat = z2_hat = 0, gamma1 = gamma2 = 0).

The controller is pure: :meth:`AdaptiveRobustController.step` takes the time and a
measurement and returns a command; it reads no clock, bus or file. Its state (theta_hat,
z_hat, the previous time and rates) is explicit; :attr:`signals` is a read-only view of
the terms of the law for telemetry.

Discretisation: at each step the estimates are first advanced over the elapsed time with
the rates computed at the previous step (explicit Euler) and clipped into their boxes
(the discrete form of the projections (24), (28)); then the law is evaluated.

The law's arithmetic is compiled (:mod:`controller.kernels`: :func:`~controller.kernels.arc_law`
is the implementation, eqs. 24-45 line by line); this class packs the design model and the
gains into the kernel's parameter array once, keeps the state in its state array, evaluates
the reference (a Python callable) and turns the kernel's codes into MeasurementError. The
parameter, state, signal and reference arrays are views into one backing array, which the
step's kernel (:func:`~controller.kernels.arc_step_packed`) takes. The readable law the kernel
is held to, bit for bit, is tests/controller/reference_arc.py.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from controller import kernels
from controller.errors import MeasurementError
from controller.model import arm_geometry
from controller.params import (
    ArcParams,
    ArmParams,
    CylinderParams,
    FrictionShape,
    SupplyParams,
    ValveParams,
)
from controller.trajectory import Reference, ReferenceSample, start_from
from controller.types import Measurement, ValveCommand

#: Spool region of the flow model: -1 (x_v < -eps), 0 (within the band), +1 (x_v > eps).
REGION_NEG, REGION_BAND, REGION_POS = -1, 0, 1


#: Discontinuous projection of eqs. (24) and (28): no rate pushing out of [lo, hi] (compiled).
project_rate = kernels.project_rate


class ArcSignals(NamedTuple):
    """Terms of the law at the last step (SI units), for telemetry and tests."""

    t: float
    q_d: float
    e1: float
    e2: float
    e3: float
    alpha2: float
    alpha2_dot: float
    theta_hat: tuple[float, ...]
    z_hat1: float
    z_hat2: float
    u_a: float
    u_s: float
    u_unsat: float
    u: float
    saturated: bool
    region: int
    d1n_hat: float = 0.0
    """Beyond the paper: the adapted lumped disturbance of the mechanical channel (Pa, [arc.disturbance])."""
    d2n_hat: float = 0.0
    """... and of the pressure channel (Pa/s)."""
    x_vd: float = math.nan
    """The valve-aware law ([arc.valve]): the spool position the flow law asks for (m)."""
    x_c: float = math.nan
    """... the command filter's x_c, the spool position commanded (m)."""
    x_v_hat: float = math.nan
    """... the spool observer's x_v at the sample's time (m)."""


class _RegionModel(NamedTuple):
    """The law's pieces that depend on the spool region: f6, f7 and the affine map u -> rate."""

    region: int
    f6: float
    f7: float
    f8: float
    slope: float       # theta4_hat f6: d(load-pressure rate)/du within the region
    offset: float      # theta5_hat f7
    target: float      # alpha2_dot + theta6_hat f8 + theta4_hat / theta4min (u_s1 + u_s2)
    f6_ua: float       # f6 u_a = (alpha2_dot - theta5_hat f7 + theta6_hat f8) / theta4_hat
    us_total: float    # u_s1 + u_s2 (Pa/s)

    def residual(self, u: float) -> float:
        return self.slope * u + self.offset - self.target


_arc_law = kernels.arc_law
_make_signals = ArcSignals._make
#: A named tuple from a tuple of its fields without its ``__new__`` (a Python call): the same
#: type, fields and equality.
_tuple_new = tuple.__new__
#: The valve-aware fields of the paper's law's signals (x_vd, x_c, x_v_hat).
_NO_VALVE = (math.nan, math.nan, math.nan)
#: The sample passed where the kernel evaluates the reference itself.
_NO_SAMPLE = ReferenceSample(0.0, 0.0, 0.0, 0.0)
_check_measurement = kernels.check_measurement


class AdaptiveRobustController:
    """Adaptive robust backstepping controller, eqs. (24)-(45), with the errata of the notes.

    Args:
        arm, cylinder, supply, friction: the design model (known to the controller).
        valve: the valve as the controller believes it (k_i, range); ``controller_eps_m`` and
            ``controller_valve_mode`` override its eps (ARCF uses 0).
        gains: gains, bounds and adaptation rates.
        trajectory: the reference x_1d(t).
        friction_compensation: False gives ARCB (z_hat = 0, gamma = 0).
        name: label for telemetry ("ARCBF", "ARCF", "ARCB").
        start_blend_s: bumpless start: activated away from x_1d, the controller tracks a
            reference from the measured angle blended into x_1d over this long
            (:func:`controller.trajectory.start_from`; 0: x_1d from the first step).

    The state lives in the kernel's array; :attr:`theta_hat`, :attr:`z_hat` and :attr:`d_hat`
    read it as lists of floats (and set it, for tests and replays).
    """

    def __init__(self, *, arm: ArmParams, cylinder: CylinderParams, supply: SupplyParams,
                 friction: FrictionShape, valve: ValveParams, gains: ArcParams,
                 trajectory: Reference, controller_eps_m: float, controller_valve_mode: str,
                 friction_compensation: bool = True, name: str = "ARC", start_blend_s: float = 0.0):
        self.name = name
        self.arm, self.cylinder, self.supply, self.friction = arm, cylinder, supply, friction
        self.valve, self.gains, self.trajectory = valve, gains, trajectory
        self.start_blend_s = start_blend_s
        self.friction_compensation = friction_compensation
        self.eps_m = controller_eps_m
        self.valve_mode = controller_valve_mode
        self._signed_eps = controller_eps_m if controller_valve_mode == "backlash" else -controller_eps_m
        self._kq = gains.nominal_flow_gain_m2_per_s_sqrt_pa
        self._ki = valve.spool_gain_m_per_v
        self._u_band = controller_eps_m / valve.spool_gain_m_per_v   # eps in volts (note 5)
        self._u_max = valve.u_max_v
        self._P = self._parameters()
        self._O = kernels.new_array(kernels.O_COUNT)
        self.reset()
        self._B = self._pack()
        kernels.warm_up(self._P, self._S)        # compiled or loaded now, never inside a loop
        self._packed_step = kernels.direct(kernels.arc_step_packed)

    def _pack(self):
        """The backing array the step's kernel takes (AB_* of :mod:`controller.kernels`); the
        arrays become views into it."""
        return kernels.pack_arrays([(self, "_P"), (self, "_S"), (self, "_O"), (self, "_Rv")],
                                   kernels.AB_COUNT)

    @property
    def _R(self):
        """The reference's array (:func:`controller.kernels.reference_parameters`); set, it is
        written into the backing array."""
        return self._Rv

    @_R.setter
    def _R(self, values) -> None:
        kernels.refill(self, "_Rv", values)

    def _parameters(self, **valve_aware):
        """The kernel's parameter array (:func:`controller.kernels.pack_arc_parameters`)."""
        return kernels.pack_arc_parameters(
            arm=self.arm, cylinder=self.cylinder, supply=self.supply, friction=self.friction,
            valve=self.valve, gains=self.gains, controller_eps_m=self.eps_m,
            controller_valve_mode=self.valve_mode,
            friction_compensation=self.friction_compensation, **valve_aware)

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Back to the initial estimates theta_hat(0), z_hat(0)."""
        kernels.refill(self, "_S", kernels.initial_state(self.gains, self.friction_compensation))
        self._reference: Reference | None = None     # set at the first step (bumpless start)
        self._R = kernels.reference_parameters(None)
        self._python_reference = True
        self._stepped = False
        self._signals: ArcSignals | None = None

    @property
    def theta_hat(self) -> list[float]:
        """theta_hat (eq. 20's six parameters) now."""
        return self._S[kernels.S_TH:kernels.S_TH + 6].tolist()

    @theta_hat.setter
    def theta_hat(self, values) -> None:
        self._S[kernels.S_TH:kernels.S_TH + 6] = [float(v) for v in values]

    @property
    def z_hat(self) -> list[float]:
        """The dual friction observer's (z1_hat, z2_hat) of eq. (27) now (rad)."""
        return self._S[kernels.S_Z1:kernels.S_Z2 + 1].tolist()

    @z_hat.setter
    def z_hat(self, values) -> None:
        self._S[kernels.S_Z1:kernels.S_Z2 + 1] = [float(v) for v in values]

    @property
    def d_hat(self) -> list[float]:
        """Beyond the paper: the adapted lumped disturbances (D1n_hat Pa, D2n_hat Pa/s)."""
        return self._S[kernels.S_D1N:kernels.S_D2N + 1].tolist()

    @property
    def signals(self) -> ArcSignals | None:
        """The terms of the law at the last step (None before the first step)."""
        s = self._signals
        if type(s) is tuple:                     # the packed step's values, named on a read
            s = self._signals = _tuple_new(ArcSignals, s + _NO_VALVE)
        elif s is None and self._stepped:
            s = self._signals = self._law_signals()
        return s

    def _law_signals(self) -> ArcSignals:
        o = self._O.tolist()
        return _make_signals((o[0], o[1], o[2], o[3], o[4], o[5], o[6], tuple(o[7:13]), o[13], o[14],
                              o[15], o[16], o[17], o[18], o[19] != 0.0, int(o[20]), o[21], o[22],
                              math.nan, math.nan, math.nan))

    @property
    def reference(self) -> Reference | None:
        """The reference tracked since the first step (anchored there; None before it)."""
        return self._reference

    # ------------------------------------------------------------------ law

    def _anchor(self, t: float, q_rad: float) -> None:
        """The reference from the first step on (:func:`controller.trajectory.start_from`); the
        paper's sine (blended or not) is evaluated inside the law's kernel, any other by Python."""
        self._reference = start_from(self.trajectory, t, q_rad, self.start_blend_s)
        self._R = kernels.reference_parameters(self._reference)
        self._python_reference = self._R[kernels.R_KIND] == kernels.R_PYTHON

    def _raise(self, code: int, t: float, m: Measurement) -> None:
        if code == kernels.TIME_BACKWARDS:
            raise MeasurementError(f"{self.name}: time went backwards "
                                   f"({float(self._S[kernels.S_TPREV])} -> {t})")
        if code == kernels.NOT_FINITE:
            raise MeasurementError(f"{self.name}: measurement is not finite: {m}")
        if code == kernels.ANGLE_OUT:
            raise MeasurementError(
                f"{self.name}: arm angle {math.degrees(m.q_rad):.3f} deg is outside the workspace "
                f"{math.degrees(self.arm.q_min_rad):.1f} .. {math.degrees(self.arm.q_max_rad):.1f} deg")
        label, p = ("P1", m.p1_pa) if code == kernels.P1_OUT else ("P2", m.p2_pa)
        lo, hi = float(self._P[kernels.A_PLO]), float(self._P[kernels.A_PHI])
        raise MeasurementError(f"{self.name}: {label} = {p:.0f} Pa is outside the physical "
                               f"range {lo:.0f} .. {hi:.0f} Pa")

    def _check(self, m: Measurement) -> None:
        code = _check_measurement(m.q_rad, m.dq_rad_s, m.ddq_rad_s2, m.p1_pa, m.p2_pa, self._P)
        if code:
            self._raise(code, math.nan, m)

    def _alpha2_robust(self, x1: float, x2: float, z1: float, z2: float, e2: float) -> float:
        """alpha_2s2 of eq. (36) (0 when the nonlinear robust terms are off)."""
        return kernels.alpha2_robust(x1, x2, z1, z2, e2, self._P)

    def solve_input(self, x1: float, x2: float, p1: float, p2: float, alpha2_dot: float,
                    e3: float, geometry: tuple[float, float, float, float] | None = None,
                    ) -> tuple[float, _RegionModel]:
        """The unsaturated input of the law (39) and the model of the region it lies in.

        The flow terms W1..W4 (so f6, f7) depend on the sign region of x_v +- eps, i.e.
        on u itself (reading note 6). Within each region the modelled load-pressure rate
        theta4_hat f6 u + theta5_hat f7 is affine in u. Starting from u = 0 towards the side
        where the law's target lies, the first u that reaches the target is taken: inside a
        region by division by its (positive) slope, at a region's edge when the target
        falls in a jump between regions (the estimates make the pieces meet imperfectly),
        and never dividing by a zero slope (the deadzone band, where f6 = 0). The result
        is monotone in the target. u is +-inf when no region reaches the target.
        ``geometry`` is :func:`controller.model.arm_geometry` at ``x1`` if the caller has it.
        With the current theta_hat; the kernel :func:`controller.kernels.solve_input` is the law's.
        """
        lever, _slope, v1, v2 = geometry or arm_geometry(x1, self.arm, self.cylinder)
        th = self.theta_hat
        u, model, _side = kernels.solve_input(x1, x2, p1, p2, alpha2_dot, e3, lever, v1, v2,
                                              th[3], th[4], th[5], self._P)
        return u, _RegionModel(int(model[0]), *model[1:])

    def step(self, t: float, measurement: Measurement) -> ValveCommand:
        """One control period: the law (39) at time ``t`` (s) for ``measurement``
        (:func:`controller.kernels.arc_step_packed`; the first step, which anchors the
        reference, and a refused one by :meth:`_python_step`).

        Raises:
            MeasurementError: the measurement is not finite, the arm is outside its
                workspace, a pressure is far outside [Pr, Ps], or time went backwards.
        """
        reference = self._reference
        if reference is None:
            return self._python_step(t, measurement)
        m = measurement
        if self._python_reference:
            r = reference(t)
            rq, rdq, rddq, rdddq = r.q, r.dq, r.ddq, r.dddq
        else:                                    # the kernel evaluates the reference
            rq = rdq = rddq = rdddq = 0.0
        code, command, signals = self._packed_step(t, m.q_rad, m.dq_rad_s, m.ddq_rad_s2, m.p1_pa,
                                                   m.p2_pa, rq, rdq, rddq, rdddq, self._B)
        if code:                                 # nothing changed: the Python step raises
            return self._python_step(t, m)
        self._stepped = True
        self._signals = signals
        return _tuple_new(ValveCommand, command)

    def _python_step(self, t: float, measurement: Measurement) -> ValveCommand:
        """:meth:`step` through :func:`controller.kernels.arc_law` with the arrays one by one
        (the step as it was before the packed kernel: the first step, the refused ones, and
        every step with numba off)."""
        m = measurement
        if self._reference is None:
            self._check(m)
            self._anchor(t, m.q_rad)
        r = self._reference(t) if self._python_reference else _NO_SAMPLE
        code, u, saturated, _u_unsat = _arc_law(
            t, m.q_rad, m.dq_rad_s, m.ddq_rad_s2, m.p1_pa, m.p2_pa, r.q, r.dq, r.ddq, r.dddq,
            True, self._P, self._S, self._O, self._R)
        if code:
            self._raise(code, t, m)
        self._stepped = True
        self._signals = None
        return ValveCommand(u_v=u, saturated=saturated)

    if not kernels.COMPILED:                     # plain Python: numpy scalars, not floats
        step = _python_step

    def _law(self, t: float, m: Measurement) -> tuple[float, bool]:
        """The law of :meth:`step` on a measurement already checked: (u_unsat, saturated)."""
        if self._reference is None:
            self._anchor(t, m.q_rad)
        r = self._reference(t) if self._python_reference else _NO_SAMPLE
        code, _u, saturated, u_unsat = _arc_law(
            t, m.q_rad, m.dq_rad_s, m.ddq_rad_s2, m.p1_pa, m.p2_pa, r.q, r.dq, r.ddq, r.dddq,
            False, self._P, self._S, self._O, self._R)
        if code:
            self._raise(code, t, m)
        self._stepped = True
        self._signals = None
        return u_unsat, saturated
