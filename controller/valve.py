"""The valve spool as the valve-aware law models it: its lag, its delay, its observer, and
the command filter of the spool step (beyond the paper, whose eq. 19 has x_v = k_i u).

The spool of a proportional valve with on-board electronics answers its command as a
second-order lag, late by a transport delay (CiA 301: a synchronous RPDO received after SYNC
k acts at SYNC k + 1)::

    x_v'' = omega_n^2 (k_i u(t - tau) - x_v) - 2 zeta omega_n x_v'         (S1)

Over one control period T with the command held (zero-order hold), (S1) is exact in discrete
time: s(k + 1) = Phi s(k) + Gamma k_i u, s = (x_v, x_v'), Phi = exp(A T) and Gamma from the
matrix exponential of the augmented system (computed once, :func:`discrete_second_order`).

* :class:`SpoolObserver` runs (S1) on the commands the law sent, through the delay line, and
  corrects it by the spool position where the valve reports it (CiA 408 0x6301, the native
  ValveSpool frame): the model's position plus an offset that follows the measured one's
  difference at a bandwidth f_o (a valve's null shift or a gain error; zero error for a
  constant one). It predicts the spool over the delay from the commands already sent.
* :class:`CommandFilter` is the command filter of command-filtered backstepping (Farrell,
  Polycarpou, Sharma, Dong, IEEE TAC 54(6), 2009): x_c'' = omega_f^2 (x_vd - x_c) - 2 zeta_f
  omega_f x_c', magnitude- and rate-limited to what the spool can do; it gives x_c and its
  first two derivatives without differentiating the flow law's x_vd.
* :func:`spool_command` inverts (S1) for the command that makes the spool follow x_c.

Pure: no clock, no I/O; plain floats per step (numpy and scipy only in the design, once).
The arithmetic per step is compiled (:mod:`controller.kernels`: ``spool_*``,
``command_filter_update``, ``spool_command``); the classes keep their state in the kernels'
arrays, and :class:`controller.valve_aware.ValveAwareArc` steps those arrays inside its own
kernel. The readable Python they are held to, bit for bit, is tests/controller/reference_arc.py.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from controller import kernels
from controller.errors import ArcHilError, ConfigError

#: Commands a spool observer holds in flight beyond its delay (a period without a fresh
#: sample adds none; only a step failing again and again after its push could add more).
QUEUE_SLACK = 64


def discrete_second_order(omega_rad_s: float, zeta: float,
                          period_s: float) -> tuple[tuple[float, float, float, float], tuple[float, float]]:
    """(Phi, Gamma) of x'' = omega^2 (r - x) - 2 zeta omega x' over ``period_s`` with r held.

    Phi is (phi11, phi12, phi21, phi22) and Gamma (gamma1, gamma2): s(k+1) = Phi s(k) + Gamma r.
    Exact (matrix exponential of the system augmented by the held input), computed once.

    Raises:
        ConfigError: a frequency, damping or period that is not positive and finite.
    """
    if not (omega_rad_s > 0.0 and zeta > 0.0 and period_s > 0.0
            and math.isfinite(omega_rad_s * zeta * period_s)):
        raise ConfigError(f"second-order model: omega {omega_rad_s!r}, zeta {zeta!r} and period "
                          f"{period_s!r} must be positive and finite")
    import numpy as np
    from scipy.linalg import expm

    aug = np.zeros((3, 3))
    aug[0, 1] = 1.0
    aug[1, 0] = -omega_rad_s ** 2
    aug[1, 1] = -2.0 * zeta * omega_rad_s
    aug[1, 2] = omega_rad_s ** 2
    e = expm(aug * period_s)
    return ((float(e[0, 0]), float(e[0, 1]), float(e[1, 0]), float(e[1, 1])),
            (float(e[0, 2]), float(e[1, 2])))


class SpoolObserver:
    """The spool (S1) run on the commands sent, corrected by a measured spool position.

    Args:
        spool_gain_m_per_v: k_i.
        natural_frequency_hz, damping_ratio: the law's spool model.
        delay_periods: whole control periods between a command and the valve acting on it.
        period_s: the control period T.
        correction_hz: bandwidth of the offset's correction by a measured x_v (0: the model alone).

    The command u(k) given at step k acts over [t(k + d), t(k + d + 1)). At each step the
    observer first advances over the period that ended (:meth:`advance`), then takes the
    measurement (:meth:`correct`); :meth:`predicted` gives the spool at t(k), ..., t(k + d)
    from the commands already sent, and :meth:`push` queues the new command.
    """

    def __init__(self, spool_gain_m_per_v: float, natural_frequency_hz: float, damping_ratio: float,
                 delay_periods: int, period_s: float, correction_hz: float = 0.0):
        self.k_i = spool_gain_m_per_v
        self.omega_rad_s = 2.0 * math.pi * natural_frequency_hz
        self.zeta = damping_ratio
        self.delay_periods = int(delay_periods)
        self.period_s = period_s
        self.phi, self.gamma = discrete_second_order(self.omega_rad_s, damping_ratio, period_s)
        self.correction_hz = correction_hz
        self._l_bias = 1.0 - math.exp(-2.0 * math.pi * correction_hz * period_s) if correction_hz > 0.0 else 0.0
        self._capacity = self.delay_periods + 1 + QUEUE_SLACK
        self._path_x = kernels.new_array(self.delay_periods + 1)
        self._path_v = kernels.new_array(self.delay_periods + 1)
        self.reset()

    def reset(self) -> None:
        """The spool at rest in neutral, no command in flight (the valve holds 0 V)."""
        K = kernels
        SP = K.new_array(K.SP_QUEUE + self._capacity, 0.0)
        (SP[K.SP_P11], SP[K.SP_P12], SP[K.SP_P21], SP[K.SP_P22]), (SP[K.SP_G1], SP[K.SP_G2]) = (
            self.phi, self.gamma)
        SP[K.SP_KI], SP[K.SP_LBIAS], SP[K.SP_DELAY] = self.k_i, self._l_bias, self.delay_periods
        SP[K.SP_OMEGA], SP[K.SP_ZETA], SP[K.SP_CAPACITY] = self.omega_rad_s, self.zeta, self._capacity
        SP[K.SP_QLEN] = self.delay_periods         # d zeros in flight: the valve held 0 V
        K.refill(self, "_SP", SP)                  # in place: a law's step may hold it packed
        if not K._warm_spool:
            self._warm()

    def _warm(self) -> None:
        """Compile (or load) the spool's kernels now, on a copy, never inside a loop."""
        K = kernels
        SP, self._SP = self._SP, self._SP.copy()
        self.advance()
        self.correct(0.0)
        self.correct(math.nan)
        self.predicted()
        self.push(0.0)
        K.spool_command(0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0)
        K._warm_spool = True
        self._SP = SP

    @property
    def x_model_m(self) -> float:
        """The model's spool position (m), without the measured offset."""
        return float(self._SP[kernels.SP_X])

    @property
    def v_m_s(self) -> float:
        """The model's spool velocity (m/s)."""
        return float(self._SP[kernels.SP_V])

    @property
    def bias_m(self) -> float:
        """The measured offset (m) the model's position is corrected by."""
        return float(self._SP[kernels.SP_BIAS])

    @property
    def measured(self) -> bool:
        """Whether the last :meth:`correct` took a measured position."""
        return self._SP[kernels.SP_MEASURED] != 0.0

    @property
    def queue(self) -> list[float]:
        """The commands in flight, oldest first (V)."""
        n = int(self._SP[kernels.SP_QLEN])
        return self._SP[kernels.SP_QUEUE:kernels.SP_QUEUE + n].tolist()

    @property
    def x_m(self) -> float:
        """The spool's estimated position now (m): the model's plus the measured offset."""
        return float(self._SP[kernels.SP_X] + self._SP[kernels.SP_BIAS])

    def advance(self, periods: int = 1) -> None:
        """Over the ``periods`` that ended, each under the command that acted over it (out of
        the queue; a period without a new command in flight holds the last one, as a valve does)."""
        kernels.spool_advance(self._SP, int(periods))

    def correct(self, x_v_m: float) -> None:
        """Take a measured spool position (NaN: none; the model goes on alone)."""
        kernels.spool_correct(self._SP, float(x_v_m))

    def predicted(self) -> list[tuple[float, float]]:
        """(x_v, x_v') at t(k), t(k + 1), ..., t(k + d): the commands in flight played out
        (the last one held where fewer than d are in flight, after a skipped period)."""
        kernels.spool_predicted(self._SP, self._path_x, self._path_v)
        return list(zip(self._path_x.tolist(), self._path_v.tolist()))

    def push(self, u_v: float) -> None:
        """Queue the command just sent (it acts d periods from now).

        Raises:
            ArcHilError: more than :data:`QUEUE_SLACK` commands beyond the delay in flight.
        """
        if not kernels.spool_push(self._SP, float(u_v)):
            raise ArcHilError(f"spool observer: more than {self._capacity} commands in flight")


class FilteredCommand(NamedTuple):
    """The command filter's output: x_c and its first two derivatives (m, m/s, m/s^2)."""

    x: float
    v: float
    a: float


class CommandFilter:
    """x_c'' = omega_f^2 (sat(x_vd) - x_c) - 2 zeta_f omega_f x_c', |x_c'| <= rate (Farrell 2009).

    Exact over a period for the held input (:func:`discrete_second_order`); the magnitude limit
    clips the input to the stroke, the rate limit the filter's velocity. The first call starts
    the filter at rest on its input.
    """

    def __init__(self, natural_frequency_hz: float, damping: float, period_s: float,
                 stroke_m: float, rate_m_s: float = 0.0):
        self.omega_rad_s = 2.0 * math.pi * natural_frequency_hz
        self.zeta = damping
        self.phi, self.gamma = discrete_second_order(self.omega_rad_s, damping, period_s)
        self.period_s = period_s
        self.stroke_m = stroke_m
        self.rate_m_s = rate_m_s if rate_m_s > 0.0 else math.inf
        self.reset()

    def reset(self) -> None:
        K = kernels
        CF = K.new_array(K.CF_COUNT, 0.0)
        (CF[K.CF_P11], CF[K.CF_P12], CF[K.CF_P21], CF[K.CF_P22]), (CF[K.CF_G1], CF[K.CF_G2]) = (
            self.phi, self.gamma)
        CF[K.CF_PERIOD], CF[K.CF_STROKE], CF[K.CF_RATE] = self.period_s, self.stroke_m, self.rate_m_s
        K.refill(self, "_CF", CF)                  # in place: a law's step may hold it packed
        if not K._warm_filter:
            copy = CF.copy()
            K.command_filter_update(copy, 0.0)
            K.command_filter_update(copy, 0.0)
            K._warm_filter = True

    def update(self, x_vd_m: float) -> FilteredCommand:
        """Advance one period toward ``x_vd_m``; returns (x_c, x_c', x_c'').

        x_c'' is the filter's mean acceleration over the period, (x_c'(k) - x_c'(k-1)) / T: the
        instantaneous one of the held input, omega_f^2 (x_vd - x_c) - 2 zeta_f omega_f x_c', is
        the difference of two terms ten times larger than it, each off by the hold.
        """
        return FilteredCommand(*kernels.command_filter_update(self._CF, float(x_vd_m)))


def spool_command(cmd: FilteredCommand, observer: SpoolObserver, x_pred_m: float, v_pred_m_s: float,
                  feedback: float = 0.0, lead_s: float = 0.0) -> float:
    """The command u (V) that makes the spool of (S1) follow x_c: its inverse,

    k_i u = x_c + 2 zeta / omega_n x_c' + x_c'' / omega_n^2 + kappa ((x_c - x_v) + 2 zeta / omega_n (x_c' - x_v'))

    with (x_v, x_v') the spool predicted where the command will act, kappa = ``feedback``
    (0: the inverse alone), and x_c taken ``lead_s`` ahead (half a period: the command is held
    over the period it acts in). With the model exact, the spool then follows x_c.
    """
    return kernels.spool_command(float(cmd.x), float(cmd.v), float(cmd.a), observer.omega_rad_s,
                                 observer.zeta, observer.k_i, float(x_pred_m), float(v_pred_m_s),
                                 float(feedback), float(lead_s))
