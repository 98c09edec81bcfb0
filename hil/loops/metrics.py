"""Tracking metrics of a run, in degrees (the paper's figures and tables use degrees)."""

from __future__ import annotations

import math

import numpy as np

from controller.jit import COMPILED, compiled


def tracking_metrics(t_s: np.ndarray, e_rad: np.ndarray, last_window_s: float = 10.0) -> dict[str, float]:
    """max|e|, mean|e|, RMS e over the run and over its last ``last_window_s`` seconds, in deg.

    Non-finite errors make every metric NaN rather than hiding the failure.
    """
    e_deg = np.degrees(np.asarray(e_rad, dtype=float))
    t_s = np.asarray(t_s, dtype=float)
    if e_deg.size == 0:
        raise ValueError("no samples to compute tracking metrics from")
    last = e_deg[t_s >= t_s[-1] - last_window_s + 1e-12]

    def stats(x: np.ndarray) -> tuple[float, float, float]:
        if not np.all(np.isfinite(x)):
            return math.nan, math.nan, math.nan
        a = np.abs(x)
        return float(a.max()), float(a.mean()), float(np.sqrt(np.mean(x * x)))

    mx, mean, rms = stats(e_deg)
    mx10, mean10, rms10 = stats(last)
    return {"max_abs_deg": mx, "mean_abs_deg": mean, "rms_deg": rms,
            "max_last10s_deg": mx10, "mean_abs_last10s_deg": mean10, "rms_last10s_deg": rms10}


#: The band above which command power counts as chatter (Hz): above the arm's and the
#: hydraulics' own frequencies (3.8-9 Hz for the paper's arm), where a valve only wears.
CHATTER_BAND_HZ = 20.0
#: Keys of :func:`command_metrics`.
COMMAND_METRIC_KEYS = ("du_mean_abs_mv", "u_power_above_20hz", "spool_travel_mm_per_s")


class CommandAccumulator:
    """How much the command chatters, over a run that arrives in chunks (issue 19):

    * ``du_mean_abs_mv``: the mean |u(k) - u(k-1)| per control period, in mV;
    * ``u_power_above_20hz``: the share (0..1) of u's power about its mean that lies above
      ``band_hz``: the energy of u through a 4th-order Butterworth high-pass at ``band_hz``
      (:func:`butterworth_highpass_sections`, two biquads, their state carried from chunk to
      chunk) over sum (u - mean u)^2;
    * ``spool_travel_mm_per_s``: the spool's path length per second, sum |dx_v| over the
      run's length, in mm/s (NaN without a spool position).

    Bounded memory; a run in one chunk or in many gives the same numbers. Non-finite
    commands make every metric NaN.
    """

    def __init__(self, period_s: float, band_hz: float = CHATTER_BAND_HZ) -> None:
        self.period_s = period_s
        self._sections = butterworth_highpass_sections(band_hz, period_s)
        self._zi: list[list[float]] | None = None
        self.n = 0
        self._sum = self._sum_sq = self._sum_hp = self._sum_du = 0.0
        self._travel = 0.0
        self._spool_known = True
        self._finite = True
        self._last_u = math.nan
        self._last_x = math.nan

    def add(self, u_v: np.ndarray, x_v_m: np.ndarray | None = None) -> None:
        u = np.ascontiguousarray(u_v, dtype=float)   # a strided column sums differently
        if u.size == 0:
            return
        if not np.all(np.isfinite(u)):
            self._finite = False
            return
        if self._zi is None:                      # the filter at rest on the first command
            b0, _b1, b2 = self._sections[0][0]
            u0 = float(u[0])
            self._zi = [[-b0 * u0, b2 * u0], [0.0, 0.0]]
            self._last_u = u[0]
        self._sum_hp += _highpass_energy(u, self._sections, self._zi)
        self._sum += float(u.sum())
        self._sum_sq += float(np.dot(u, u))
        self._sum_du += float(np.abs(np.diff(u, prepend=self._last_u)).sum())
        self._last_u = float(u[-1])
        if x_v_m is None:
            self._spool_known = False
        else:
            x = np.ascontiguousarray(x_v_m, dtype=float)
            if x.size != u.size or not np.all(np.isfinite(x)):
                self._spool_known = False
            else:
                first = x[0] if math.isnan(self._last_x) else self._last_x
                self._travel += float(np.abs(np.diff(x, prepend=first)).sum())
                self._last_x = float(x[-1])
        self.n += u.size

    def metrics(self) -> dict[str, float]:
        nan = math.nan
        n = self.n
        if n < 2 or not self._finite:
            return dict.fromkeys(COMMAND_METRIC_KEYS, nan)
        var = self._sum_sq - self._sum * self._sum / n
        duration = (n - 1) * self.period_s
        return {"du_mean_abs_mv": self._sum_du / (n - 1) * 1e3,
                "u_power_above_20hz": min(1.0, self._sum_hp / var) if var > 0.0 else 0.0,
                "spool_travel_mm_per_s": self._travel / duration * 1e3 if self._spool_known else nan}


def butterworth_highpass_sections(band_hz: float, period_s: float
                                  ) -> tuple[tuple[tuple[float, float, float], tuple[float, float]], ...]:
    """The 4th-order Butterworth high-pass at ``band_hz`` as two biquads ((b0, b1, b2), (a1, a2)),
    by the bilinear transform with the corner prewarped (what scipy's ``butter`` gives, without
    importing scipy.signal, a second on this host and forty in the vcan tier's VM, into every
    controller process). The corner is kept below 0.49 of the sampling rate."""
    k = math.tan(math.pi * min(band_hz * period_s, 0.49))
    sections = []
    for angle in (math.pi / 8.0, 3.0 * math.pi / 8.0):       # the poles' angles of order 4
        q = 1.0 / (2.0 * math.cos(angle))
        norm = 1.0 / (1.0 + k / q + k * k)
        sections.append(((norm, -2.0 * norm, norm), (2.0 * (k * k - 1.0) * norm, (1.0 - k / q + k * k) * norm)))
    return tuple(sections)


def _highpass_energy(u: np.ndarray, sections, state: list[list[float]]) -> float:
    """sum y^2 of ``u`` through ``sections`` (direct form II transposed), ``state`` carried
    (compiled: :func:`_highpass_kernel`, each operation as in plain floats)."""
    (b0, b1, b2), (a1, a2) = sections[0]
    (c0, c1, c2), (d1, d2) = sections[1]
    z = np.array([state[0][0], state[0][1], state[1][0], state[1][1]])
    energy = _highpass_kernel(u, b0, b1, b2, a1, a2, c0, c1, c2, d1, d2, z)
    state[0][0], state[0][1], state[1][0], state[1][1] = (float(v) for v in z)
    return float(energy)


@compiled
def _highpass_kernel(u, b0, b1, b2, a1, a2, c0, c1, c2, d1, d2, z):
    z1 = z[0]
    z2 = z[1]
    w1 = z[2]
    w2 = z[3]
    energy = 0.0
    for i in range(u.shape[0]):
        x = u[i]
        y = b0 * x + z1
        z1 = b1 * x - a1 * y + z2
        z2 = b2 * x - a2 * y
        v = c0 * y + w1
        w1 = c1 * y - d1 * v + w2
        w2 = c2 * y - d2 * v
        energy += v * v
    z[0] = z1
    z[1] = z2
    z[2] = w1
    z[3] = w2
    return energy


def command_metrics(u_v: np.ndarray, period_s: float, x_v_m: np.ndarray | None = None,
                    band_hz: float = CHATTER_BAND_HZ) -> dict[str, float]:
    """:class:`CommandAccumulator`'s metrics of a whole run."""
    acc = CommandAccumulator(period_s, band_hz)
    acc.add(u_v, x_v_m)
    return acc.metrics()


class TrackingAccumulator:
    """:func:`tracking_metrics` over a run that arrives in chunks, in bounded memory: the sums
    over the whole run, and the chunks of the last ``last_window_s`` (the window's rows)."""

    def __init__(self, last_window_s: float = 10.0) -> None:
        self.last_window_s = last_window_s
        self.n = 0
        self._max = 0.0
        self._sum_abs = 0.0
        self._sum_sq = 0.0
        self._finite = True
        self._tail: list[tuple[np.ndarray, np.ndarray]] = []
        self.last_t_s = math.nan

    def add(self, t_s: np.ndarray, e_rad: np.ndarray) -> None:
        t = np.array(t_s, dtype=float)                 # a copy: the caller may reuse its buffer
        e = np.degrees(np.asarray(e_rad, dtype=float))
        if e.size == 0:
            return
        if not np.all(np.isfinite(e)):
            self._finite = False
        else:
            a = np.abs(e)
            self._max = max(self._max, float(a.max()))
            self._sum_abs += float(a.sum())
            self._sum_sq += float(np.dot(e, e))
        self.n += e.size
        self.last_t_s = float(t[-1])
        self._tail.append((t, e))
        cut = self.last_t_s - self.last_window_s - 1.0
        while len(self._tail) > 1 and self._tail[0][0][-1] < cut:
            self._tail.pop(0)

    def metrics(self) -> dict[str, float]:
        """The same keys as :func:`tracking_metrics`.

        Raises:
            ValueError: no samples.
        """
        if self.n == 0:
            raise ValueError("no samples to compute tracking metrics from")
        t = np.concatenate([c[0] for c in self._tail])
        e = np.concatenate([c[1] for c in self._tail])
        last = tracking_metrics(t, np.radians(e), self.last_window_s)
        if self._finite:
            whole = {"max_abs_deg": self._max, "mean_abs_deg": self._sum_abs / self.n,
                     "rms_deg": math.sqrt(self._sum_sq / self.n)}
        else:
            whole = dict.fromkeys(("max_abs_deg", "mean_abs_deg", "rms_deg"), math.nan)
        return {**whole, "max_last10s_deg": last["max_last10s_deg"],
                "mean_abs_last10s_deg": last["mean_abs_last10s_deg"], "rms_last10s_deg": last["rms_last10s_deg"]}


if COMPILED:     # compiled (or loaded from numba's cache) now, never inside a loop that streams
    _highpass_kernel(np.zeros(1), 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, np.zeros(4))
