"""A model-based observer of the chamber pressures (beyond the paper; ``[estimation]
pressure_observer_hz``).

A rig's transducers resolve 0.1 % of their range (40 kPa on a 40 MPa HYDAC HDA 4000) with
noise of a few kPa. The ARC law feeds the load pressure back with the gain of its pressure
loop, and the model acceleration of eq. (5) that the estimator gives the law carries the
same pressures into alpha_2_dot: each 40 kPa step of P1 moves the rig scenario's command by
tens of mV. The chambers' own dynamics, eq. (9) with the flows of eqs. (14)-(19) at the spool
position, predict the pressures between samples; this observer runs them and corrects them
by the transducers, each chamber with an extended state d_i for what the model leaves out
(flow-gain, bulk-modulus and leakage errors, d_21 and d_22 of eq. 9)::

    P1' = theta4 W1 x_v / (k_i V1) + theta5 W2 / V1 - theta5 A1 dx_p/dq dq / V1
          - theta6 (P1 - P2) / V1 + d1                                             (O1)
    P2' = -theta4 W3 x_v / (k_i V2) - theta5 W4 / V2 + theta5 A2 dx_p/dq dq / V2
          + theta6 (P1 - P2) / V2 + d2

with the law's theta_hat (eq. 20 with x_v = k_i u). Predict-correct, per chamber on
(P_i, d_i): both error poles at exp(-2 pi f_o T), so l1 = 1 - p^2 and l2 = (1 - p)^2 / T.
The spool position over the period is the measured one where the valve reports it
(interpolated between its two samples), else what the caller's spool model says.

Pure: plain floats per step, no clock, no I/O.
"""

from __future__ import annotations

import math

from controller import kernels
from controller.model import arm_geometry
from controller.params import Scenario

_chamber_rates = kernels.chamber_rates
_update = kernels.pressure_observer_update


class ChamberModel:
    """The chambers' pressure rates of (O1) at one state, with a given theta: eq. (9) with the
    flows of eqs. (14)-(19) at the spool position, as eq. (20) writes them.

    Args:
        scenario: the design model (geometry, supply, k_i).
        kq: the flow gain k_q of W2, W4 (the law's nominal one).
        signed_eps: the valve's +eps (backlash) or -eps (deadzone) as the model takes it.
    """

    def __init__(self, scenario: Scenario, kq: float, signed_eps: float):
        self.arm, self.cyl, self.supply = scenario.arm, scenario.cylinder, scenario.supply
        self.k_i = scenario.valve.spool_gain_m_per_v
        self.kq, self.signed_eps = float(kq), float(signed_eps)
        self._P = kernels.pack_chamber_parameters(self.arm, self.cyl, self.supply)
        # compiled or loaded now, never inside a loop
        _chamber_rates(1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, self.k_i, self.kq, self.signed_eps,
                       self._P)

    def geometry(self, q: float) -> tuple[float, float, float, float]:
        """:func:`controller.model.arm_geometry` at ``q``: what :meth:`rates` takes."""
        return arm_geometry(q, self.arm, self.cyl)

    def rates(self, geometry: tuple[float, float, float, float], dq: float, p1: float, p2: float,
              x_v: float, theta: tuple[float, ...] | list[float]) -> tuple[float, float]:
        """(P1', P2') in Pa/s at the arm's ``geometry`` (:meth:`geometry`, the same over a
        period to 1e-5 of a radian) and rate ``dq``, without the extended states
        (compiled: :func:`controller.kernels.chamber_rates`)."""
        lever, _slope, v1, v2 = geometry
        return _chamber_rates(lever, v1, v2, dq, p1, p2, x_v, theta[3], theta[4], theta[5],
                              self.k_i, self.kq, self.signed_eps, self._P)


class PressureObserver:
    """(P1_hat, P2_hat) from (O1) and the transducers; see the module docstring.

    Args:
        scenario: the design model (geometry, supply, valve, k_q) and the control period.
        bandwidth_hz: f_o, where both error poles of each chamber sit.
        substeps: Euler sub-steps of (O1) per period; a gap of several periods between two
            samples is sub-stepped period by period (at most
            :data:`controller.kernels.OB_MAX_GAP_PERIODS`).
    """

    def __init__(self, scenario: Scenario, bandwidth_hz: float, substeps: int = 1):
        self.period_s = scenario.timing.control_period_s
        self.bandwidth_hz = bandwidth_hz
        pole = math.exp(-2.0 * math.pi * bandwidth_hz * self.period_s)
        self.l1 = 1.0 - pole * pole
        self.l2 = (1.0 - pole) ** 2 / self.period_s
        self.substeps = int(substeps)
        self.model = ChamberModel(scenario, scenario.arc.nominal_flow_gain_m2_per_s_sqrt_pa,
                                  scenario.valve.signed_eps_m)
        self.reset()

    def reset(self) -> None:
        """The next sample starts the observer on the measured pressures."""
        OB = kernels.new_array(kernels.OB_COUNT, 0.0)
        OB[kernels.OB_P1] = OB[kernels.OB_P2] = math.nan
        kernels.refill(self, "_OB", OB)            # in place: an estimator may hold it packed
        if not kernels._warm_pressure_observer and kernels.COMPILED:
            m = self.model
            copy = OB.copy()
            for dt in (0.0, 1e-3):
                _update(dt, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, m.k_i, m.kq, m.signed_eps,
                        1, self.period_s, self.l1, self.l2, m._P, copy)
            kernels._warm_pressure_observer = True

    @property
    def p1(self) -> float:
        """P1_hat (Pa) after the last update (NaN before the first)."""
        return float(self._OB[kernels.OB_P1])

    @property
    def p2(self) -> float:
        """P2_hat (Pa)."""
        return float(self._OB[kernels.OB_P2])

    @property
    def d1(self) -> float:
        """The extended state of P1's rate, d1 (Pa/s): what (O1) leaves out."""
        return float(self._OB[kernels.OB_D1])

    @property
    def d2(self) -> float:
        """... and of P2's, d2 (Pa/s)."""
        return float(self._OB[kernels.OB_D2])

    @property
    def started(self) -> bool:
        return self._OB[kernels.OB_STARTED] != 0.0

    def update(self, dt: float, q: float, dq: float, x_v0: float, x_v1: float, p1_meas: float,
               p2_meas: float, theta: tuple[float, ...] | list[float]) -> tuple[float, float]:
        """Advance over ``dt`` (s) with the arm at (q, dq) and the spool from ``x_v0`` to ``x_v1``
        (m), then correct by the measured pressures; returns (P1_hat, P2_hat) in Pa (compiled:
        :func:`controller.kernels.pressure_observer_update`)."""
        m = self.model
        return _update(float(dt), float(q), float(dq), float(x_v0), float(x_v1), float(p1_meas),
                       float(p2_meas), float(theta[3]), float(theta[4]), float(theta[5]), m.k_i,
                       m.kq, m.signed_eps, self.substeps, self.period_s, self.l1, self.l2, m._P,
                       self._OB)
