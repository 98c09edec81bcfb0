"""Tests for hil/benchmarks/offline.py (``hil benchmark``): telemetry on against off, as ratios."""

from __future__ import annotations

import math


def test_benchmark_reports_telemetry_on_off(tmp_path, paper):
    from hil.benchmarks.offline import measure_telemetry

    r = measure_telemetry(paper, 0.25)
    assert r["periods_each"] == 500
    for key in ("off_median_us", "on_median_us", "median_ratio", "mean_ratio", "push_us"):
        assert math.isfinite(r[key]) and r[key] > 0, key
    assert r["push_us"] < 50.0          # an append, not a Rerun call (a loose, load-proof bound)


def test_benchmark_times_the_law_behind_its_estimator_and_the_campaign_loop(paper, rig):
    from hil.benchmarks.offline import measure, measure_offline_loop

    r = measure(rig, "ARCBF", 0.05)
    assert r["steps"] == 50 and 0.0 < r["law_median_us"] < r["step_median_us"]
    assert math.isnan(measure(paper, "PID", 0.01)["law_median_us"])      # no estimator there
    loop = measure_offline_loop(paper, "ARCBF", 0.05)
    assert loop["rtf_recording_off"] > 0.0 and loop["rtf_recording_on"] > 0.0
    assert loop["rtf_compiled"] > 0.0 and loop["rtf_recording_on_compiled"] > 0.0
    rig_loop = measure_offline_loop(rig, "PID", 0.02)           # estimator, spool, sensors: compiled too
    assert rig_loop["rtf_compiled"] > 0.0 and rig_loop["rtf_recording_off"] > 0.0


def test_benchmark_times_a_campaigns_runs_by_both_loops():
    from hil.benchmarks.offline import measure_campaign

    c = measure_campaign(1)
    assert c["rows_identical"] and c["runs_per_min_compiled"] > 0.0 and c["runs_per_min_python"] > 0.0
