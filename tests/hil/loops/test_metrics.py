"""The run's metrics: tracking (degrees) and the command's chatter (hil/loops/metrics.py)."""

import math

import numpy as np
import pytest

from hil.loops.metrics import CommandAccumulator, command_metrics

T = 1e-3


def test_chatter_of_a_known_command():
    t = np.arange(20000) * T
    slow = np.sin(0.5 * t)                              # the trajectory's own content
    fast = 0.05 * np.sin(2 * math.pi * 40.0 * t)        # chatter at 40 Hz
    m = command_metrics(slow + fast, T, 1e-4 * (slow + fast))
    assert m["u_power_above_20hz"] == pytest.approx(0.5 * 0.05 ** 2 / np.var(slow + fast), rel=0.03)
    du = np.mean(np.abs(np.diff(slow + fast))) * 1e3
    assert m["du_mean_abs_mv"] == pytest.approx(du)
    assert m["spool_travel_mm_per_s"] == pytest.approx(0.1 * du, rel=1e-9)
    assert command_metrics(slow, T)["u_power_above_20hz"] < 1e-6


def test_chunks_give_the_same_numbers_as_the_whole_run():
    rng = np.random.default_rng(2)
    u = np.cumsum(rng.normal(0.0, 0.01, 7777))
    x = 1e-4 * u
    acc = CommandAccumulator(T)
    for i in range(0, len(u), 1000):
        acc.add(u[i:i + 1000], x[i:i + 1000])
    whole = command_metrics(u, T, x)
    assert acc.metrics() == pytest.approx(whole, rel=1e-12)


def test_a_non_finite_command_makes_every_metric_nan_and_no_spool_gives_no_travel():
    assert all(math.isnan(v) for v in command_metrics(np.array([0.0, math.nan, 1.0]), T).values())
    assert math.isnan(command_metrics(np.ones(10), T)["spool_travel_mm_per_s"])
