"""The readable Kalman filter and ESO the compiled estimator is held to, bit for bit
(tests/controller/test_estimation_kernel.py): :class:`controller.estimation.Estimator`'s
Python update (the checks, the pressure observer, the model of eq. 5, the bristle observer)
with the predict-correct of x = [q, dq, r] in plain floats, as
:class:`controller.estimation.KalmanEstimator` was before it was compiled (issue 22)."""

from __future__ import annotations

import math

from controller.estimation import Estimator, eso_gains, equivalent_bandwidth_rad_s, kalman_gains
from controller.model import dxp_dq_m_per_rad


class ReferenceKalman(Estimator):
    """Fixed-gain Kalman filter on x = [q, dq, r], r the residual acceleration."""

    name = "kalman"

    def __init__(self, scenario, params):
        super().__init__(scenario, params)
        self.gains = self._design()

    def _accel_std(self) -> float:
        if self._model is None or not self.model_input:
            return 0.0
        s = self.scenario
        lever = dxp_dq_m_per_rad(s.initial.q_rad, s.arm)
        cyl = s.cylinder
        return (lever * math.hypot(cyl.area1_m2, cyl.area2_m2) * self.params.pressure_noise_pa
                / s.arm.inertia_kg_m2)

    def _design(self):
        return kalman_gains(self.period_s, self.angle_std_rad, self.params.jerk_rms_rad_s3,
                            self._accel_std())

    def _start(self, q, a):
        self._q, self._v, self._r = q, 0.0, -a
        self._acc = 0.0

    def _advance(self, dt, q, a_prev, a_now):
        r = self._r
        qp = self._q + dt * self._v + dt * dt * (a_prev / 3.0 + a_now / 6.0 + 0.5 * r)
        vp = self._v + dt * (0.5 * (a_prev + a_now) + r)
        e = q - qp
        kq, kv, kr = self.gains
        self._q = qp + kq * e
        self._v = vp + kv * e
        self._r = r = r + kr * e
        self._acc = a_now + r
        self._innovation = e


class ReferenceEso(ReferenceKalman):
    """The Kalman filter's structure, a triple pole at its equivalent bandwidth."""

    name = "eso"

    def _design(self):
        kalman = super()._design()
        self.bandwidth_rad_s = equivalent_bandwidth_rad_s(self.period_s, kalman)
        return eso_gains(self.period_s, self.bandwidth_rad_s)
