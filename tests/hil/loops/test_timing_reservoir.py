"""A long real-time run's timing statistics stay in bounded memory (hil/loops/timing.py Reservoir)."""

from __future__ import annotations

import numpy as np
import pytest

from hil.loops.timing import Reservoir, TimingStats, quantiles


def test_a_reservoir_stops_growing_keeps_exact_max_and_mean_and_a_uniform_sample():
    values = np.random.default_rng(1).exponential(1e-4, 400_000)
    values[123_456] = 5e-3                                        # one long stall, late in the run
    r = Reservoir(capacity=20_000)
    for v in values:
        r.append(float(v))
    assert len(r) == 20_000 and r.n == 400_000
    q = quantiles(r)
    assert q["max"] == 5e-3                                        # exact, though maybe not sampled
    assert q["mean"] == pytest.approx(values.mean(), rel=1e-9)
    assert q["p50"] == pytest.approx(np.percentile(values, 50), rel=0.05)
    assert q["p99"] == pytest.approx(np.percentile(values, 99), rel=0.08)


def test_series_appended_together_stay_aligned():
    ticks, values = Reservoir(capacity=1000), Reservoir(capacity=1000)
    for k in range(50_000):
        ticks.append(k)
        values.append(k * 2.0)
    assert len(ticks) == len(values) == 1000
    assert all(v == 2.0 * t for t, v in zip(ticks, values))
    assert max(ticks) > 40_000                                     # late periods are sampled too


def test_a_short_run_keeps_every_value():
    stats = TimingStats(period_s=1e-3)
    for k in range(500):
        stats.jitter_s.append(k * 1e-6)
    assert list(stats.jitter_s) == [k * 1e-6 for k in range(500)]
    assert quantiles(stats.jitter_s)["max"] == pytest.approx(499e-6)


def test_the_longest_stall_is_named_by_what_explains_it():
    from hil.loops.timing import name_longest_stall

    p = 1e-3
    assert name_longest_stall(0.052, 0.050, 0.001, p)["where"] == "emulator"   # it did not send
    assert name_longest_stall(0.052, 0.002, 0.050, p)["where"] == "loop"       # it did not run
    assert name_longest_stall(0.052, 0.002, 0.001, p)["where"] == "hub"        # sent on time, came late
    quiet = name_longest_stall(0.0012, 0.0011, 0.0003, p)
    assert quiet["where"] == "none" and quiet["s"] == 0.0012


def test_the_append_that_fills_a_reservoir_does_not_walk_it():
    # it once did (max, sum and count taken over the full list): 12 series of 50,000 values
    # stalled one period of every long real-time run by 146 ms, and the valve's watchdog faulted
    import time

    def fill_then_time_last(capacity: int) -> float:
        r = Reservoir(capacity=capacity)
        for k in range(capacity - 1):
            r.append(float(k))
        t0 = time.perf_counter()
        r.append(float(capacity))
        return time.perf_counter() - t0

    small = min(fill_then_time_last(1_000) for _ in range(5))
    large = min(fill_then_time_last(300_000) for _ in range(5))
    assert large < 50 * max(small, 1e-7)          # O(1), not O(capacity): the list is 300x longer


def test_max_sum_and_count_hold_before_and_after_the_reservoir_fills():
    r = Reservoir(capacity=100)
    values = [float(k % 37) for k in range(250)] + [float("nan"), 99.0]
    for i, v in enumerate(values):
        r.append(v)
        seen = [x for x in values[: i + 1] if x == x]
        assert r.max_value == max(seen) and r.n_finite == len(seen)
        assert r.sum_value == pytest.approx(sum(seen))
