"""Sensor models: what the encoder, gyro, accelerometer and pressure transducers report.

Each channel adds seeded Gaussian noise and rounds to its quantisation step (0 = ideal).
The paper's simulation uses ideal sensors; the CAN protocol's resolution is a step. The
default :class:`~controller.params.SensorParams` is that ideal set, and with it
:meth:`SensorModel.measure` gives today's numbers exactly.

A rig's sensor set (``[sensors]`` and its sub-tables, issue 10), channel by channel:

* ``q``, the absolute encoder: q at the encoder's sample instant s (the latest
  k * ``encoder.sample_period_s`` at or before t - ``encoder.latency_s``; s = t - latency if
  the sample period is 0), plus ``angle_noise_rad``, rounded to 2 pi / 2**``resolution_bits``
  (or ``angle_step_rad``). q(s) is the cubic Hermite interpolation of the plant's own
  RK4 sub-step states (q and dq at both ends of the sub-step holding s), error at most
  h^4/384 max|q''''| for the sub-step h. Measured against the plant integrated to s itself
  (tests/plant_emulator/test_sensors.py, paper arm, 1 s of 2 V steps and a 5 Hz sine):
  at most 3e-11 rad, the level of the RK4's own error, where linear interpolation is off by
  6e-9 rad and one count of a 20-bit encoder is 6e-6 rad. Before t = 0 the arm rests at q(0).
* ``dq``, the gyro: dq at t - ``gyro.latency_s`` (linear interpolation between sub-steps,
  error at most h^2/8 max|dddq|), plus a constant bias drawn per run (standard deviation
  ``gyro.bias_sigma_rad_s``), plus ``rate_noise_rad_s``, rounded to ``rate_step_rad_s``.
* ``ddq``, the accelerometer: the plant's ddq now, plus noise, rounded (as before).
* ``p1``, ``p2``, ``ps``, the transducers: the sensing element's first-order lag
  tau y' = p - y (tau = ``pressure.rise_time_s`` / ln 9), integrated exactly over every
  RK4 sub-step with the pressure linear between sub-steps (so the result does not depend on
  how often :meth:`SensorModel.measure` is called; started settled at the first sample),
  then the per-run static error offset + (1 + gain_error) y (offset and gain error drawn
  per transducer, uniform within half the accuracy class each, see
  :class:`~controller.params.PressureTransducerParams`), plus ``pressure_noise_pa``,
  rounded to ``pressure_step_pa``. The supply pressure is constant in the plant, so the
  Ps transducer only adds its static error, noise and step.
* A channel not in ``channels`` is NaN: the rig has no such sensor; an estimator fills it.

Random draws: the white noise comes from ``random.Random(seed)`` in the order q, dq, ddq, P1,
P2, Ps (present channels with noise only: as before); the per-run calibration (the three
transducers' offsets and gain errors, then the gyro bias) from a second stream seeded by
``seed``, always drawn in full so that one key never shifts another's draw.

The model is a function of the plant (its state and sub-step history,
:attr:`~plant_emulator.plant.HydraulicArmPlant.history`) and of its own seeded state, called
once per sample by whichever transport runs the plant.
"""

from __future__ import annotations

import math
import random
from itertools import islice

from controller.params import SensorParams
from controller.types import Measurement
from plant_emulator.plant import HydraulicArmPlant

#: Relative slack for float rounding: flooring t / sample_period to an encoder sample instant,
#: and snapping an instant within this fraction of a sub-step onto the sub-step's own state.
_INSTANT_SLACK = 1e-9


def _channel(value: float, noise: float, step: float, rng: random.Random) -> float:
    if noise > 0.0:
        value += rng.gauss(0.0, noise)
    if step > 0.0:
        value = round(value / step) * step
    return value


def calibration_rng(seed: int) -> random.Random:
    """The stream of the per-run calibration draws (independent of the white-noise stream)."""
    return random.Random(f"arcbf-hil sensor calibration {seed}")


class SensorModel:
    """Turns the plant's state into a :class:`Measurement` (deterministic for a given seed).

    Attributes:
        pressure_offsets_pa: (P1, P2, Ps) transducers' offsets of this run [Pa].
        pressure_gain_errors: (P1, P2, Ps) transducers' relative gain errors of this run.
        gyro_bias_rad_s: the gyro's bias of this run [rad/s].
        history_gaps: samples that needed plant history older than the plant kept (each
            used the oldest entry it had); 0 in a healthy run.
    """

    def __init__(self, params: SensorParams):
        self.params = params
        chans = params.channels
        self._has_dq, self._has_ddq, self._has_ps = "dq" in chans, "ddq" in chans, "ps" in chans
        self._q_step = params.encoder.step_rad or params.angle_step_rad
        enc = params.encoder
        self._q_latency, self._q_period = enc.latency_s, enc.sample_period_s
        self._q_now = self._q_latency == 0.0 and self._q_period == 0.0
        self._dq_latency = params.gyro.latency_s
        self._tau = params.pressure.time_constant_s
        self._needs_history = params.needs_history
        self._history_s = params.history_s
        self._calibrated = params.pressure.accuracy_fs > 0.0
        #: The paper's ideal set (every channel, no noise, quantisation, latency, lag or bias):
        #: a sample is the plant's state as it is.
        self._ideal = params == SensorParams(seed=params.seed)
        self.reset()

    def reset(self) -> None:
        """Restart the noise sequence from the seed, redraw this run's calibration, drop lag state."""
        p = self.params
        self._rng = random.Random(p.seed)
        cal = calibration_rng(p.seed)
        draws = [cal.uniform(-1.0, 1.0) for _ in range(6)]
        half = 0.5 * p.pressure.accuracy_fs
        fs = p.pressure.full_scale_pa
        self.pressure_offsets_pa = (draws[0] * half * fs, draws[2] * half * fs, draws[4] * half * fs)
        self.pressure_gain_errors = (draws[1] * half, draws[3] * half, draws[5] * half)
        self.gyro_bias_rad_s = cal.gauss(0.0, 1.0) * p.gyro.bias_sigma_rad_s
        self.history_gaps = 0
        self._lag_plant: HydraulicArmPlant | None = None  # the plant whose history it follows
        self._lag_epoch = -1                            # and that history's epoch
        self._lag_seen = 0
        self._lag_prev = (0.0, 0.0, 0.0)                # (t, P1, P2) of the last input
        self._lag_y = (0.0, 0.0)                        # lagged (P1, P2)
        self._lag_dt = math.nan
        self._lag_a = self._lag_c = 0.0

    def measure(self, plant: HydraulicArmPlant) -> Measurement:
        """Sample the plant now (see the module docstring for each channel)."""
        q, dq, p1, p2, _z = plant.state
        if self._ideal:
            return Measurement(q, dq, plant.acceleration(), p1, p2, plant.supply_pressure_pa)
        p, rng = self.params, self._rng
        ps = plant.supply_pressure_pa
        if self._needs_history:
            if plant.history is None or plant.history_window_s < self._history_s:
                plant.require_history(self._history_s)
            hist = plant.history
            t = plant.t
            if not self._q_now:
                s = t - self._q_latency
                if self._q_period > 0.0:
                    s = math.floor(s / self._q_period + _INSTANT_SLACK) * self._q_period
                q = self._at(hist, s, 1)
            if self._dq_latency > 0.0:
                dq = self._at(hist, t - self._dq_latency, 2)
            if self._tau > 0.0:
                p1, p2 = self._lagged(plant, hist)
        if self._has_dq and self.gyro_bias_rad_s:
            dq += self.gyro_bias_rad_s
        if self._calibrated:
            off, gain = self.pressure_offsets_pa, self.pressure_gain_errors
            p1 = off[0] + (1.0 + gain[0]) * p1
            p2 = off[1] + (1.0 + gain[1]) * p2
            ps = off[2] + (1.0 + gain[2]) * ps
        nan = math.nan
        return Measurement(
            q_rad=_channel(q, p.angle_noise_rad, self._q_step, rng),
            dq_rad_s=_channel(dq, p.rate_noise_rad_s, p.rate_step_rad_s, rng) if self._has_dq else nan,
            ddq_rad_s2=(_channel(plant.acceleration(), p.accel_noise_rad_s2, p.accel_step_rad_s2, rng)
                        if self._has_ddq else nan),
            p1_pa=_channel(p1, p.pressure_noise_pa, p.pressure_step_pa, rng),
            p2_pa=_channel(p2, p.pressure_noise_pa, p.pressure_step_pa, rng),
            ps_pa=_channel(ps, p.pressure_noise_pa, p.pressure_step_pa, rng) if self._has_ps else nan,
        )

    # ------------------------------------------------------------------ history

    def _at(self, hist, s: float, index: int) -> float:
        """q (``index`` 1, cubic Hermite with dq) or dq (``index`` 2, linear) at plant time ``s``."""
        last = hist[-1]
        if s >= last[0]:
            return last[index]
        i = -1
        n = len(hist)
        while -i < n and hist[i - 1][0] > s:
            i -= 1
        if -i >= n:  # s is at or before the oldest entry
            first = hist[0]
            if s < first[0] and first[0] > 0.0:
                self.history_gaps += 1  # history lost: not the arm resting before t = 0
            return first[index]
        e0, e1 = hist[i - 1], hist[i]
        dt = e1[0] - e0[0]
        th = (s - e0[0]) / dt
        if th < _INSTANT_SLACK:          # on a sub-step instant (to float rounding): its state
            return e0[index]
        if th > 1.0 - _INSTANT_SLACK:
            return e1[index]
        if index == 2:
            return e0[2] + th * (e1[2] - e0[2])
        one = 1.0 - th
        return ((1.0 + 2.0 * th) * one * one * e0[1] + th * one * one * dt * e0[2]
                + th * th * (3.0 - 2.0 * th) * e1[1] - th * th * one * dt * e1[2])

    def _lagged(self, plant: HydraulicArmPlant, hist) -> tuple[float, float]:
        """(P1, P2) through the transducers' first-order lag, brought up to the newest sub-step.

        Over a sub-step of length dt with the input p linear from p0 to p1 the exact update of
        tau y' = p - y is y <- p1 + (y - p0) a - (p1 - p0) c, a = exp(-dt/tau),
        c = tau/dt (1 - a).
        """
        count = plant.history_count
        if plant is not self._lag_plant or plant.history_epoch != self._lag_epoch:
            first = hist[0]  # first sample of this plant (or since its reset): settled
            self._lag_plant, self._lag_epoch = plant, plant.history_epoch
            self._lag_seen = count - len(hist) + 1
            self._lag_prev = (first[0], first[3], first[4])
            self._lag_y = (first[3], first[4])
        new = count - self._lag_seen
        if new > len(hist):  # entries dropped before they were read: bridge the gap
            self.history_gaps += 1
            new = len(hist)
        if new > 0:
            entries = list(islice(reversed(hist), new))
            entries.reverse()
            tau = self._tau
            t0, u1, u2 = self._lag_prev
            y1, y2 = self._lag_y
            for e in entries:
                t1, v1, v2 = e[0], e[3], e[4]
                dt = t1 - t0
                if dt <= 0.0:  # a zero-length advance: nothing elapsed
                    t0, u1, u2 = t1, v1, v2
                    continue
                if dt != self._lag_dt:
                    a = math.exp(-dt / tau)
                    self._lag_dt, self._lag_a, self._lag_c = dt, a, tau / dt * (1.0 - a)
                a, c = self._lag_a, self._lag_c
                y1 = v1 + (y1 - u1) * a - (v1 - u1) * c
                y2 = v2 + (y2 - u2) * a - (v2 - u2) * c
                t0, u1, u2 = t1, v1, v2
            self._lag_prev = (t0, u1, u2)
            self._lag_y = (y1, y2)
            self._lag_seen = count
        return self._lag_y
