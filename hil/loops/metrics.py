"""Tracking metrics of a run, in degrees (the paper's figures and tables use degrees)."""

from __future__ import annotations

import math

import numpy as np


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
