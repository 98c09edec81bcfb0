"""hil bench-hil's series: each real-time run against the lockstep RMS of the same case,
and the aims over the runs (a fresh sample in 99 % of the periods and the RMS within 2x,
both in 4 of 5 runs)."""

from __future__ import annotations

import math

from hil import cli
from hil.benchmarks import realtime as bench
from hil.loops.offline import run_offline
from hil.node.options import NodeOptions, node_scenario


def _run(repeated: float | None, rms_deg: float, outcome: str = "completed") -> dict:
    return {"repeated_sample_fraction": repeated, "rms_deg": rms_deg, "outcome": outcome,
            "deadline_miss_rate": 0.004, "longest_stall_s": 0.003, "longest_stall_where": "emulator"}


def test_a_series_meets_its_aim_with_four_good_runs_of_five():
    runs = [_run(0.002, 3.0e-4)] * 4 + [_run(0.2, 9.0e-3)]
    s = bench.series(runs, 2.8e-4)
    assert (s["fresh_ok"], s["rms_ok"], s["both_ok"], s["needed"], s["met"]) == (4, 4, 4, 4, True)
    text = bench.format_series("canopen", s)
    assert "run 5: fresh 80.0%, RMS 32.14x lockstep" in text and "both in 4 of 5: MET" in text


def test_a_run_counts_only_when_both_hold_and_it_completed():
    runs = [_run(0.002, 3.0e-4), _run(0.002, 3.0e-4, "fault"),      # a FAULT: its RMS does not count
            _run(0.05, 3.0e-4), _run(0.002, 6.0e-4), _run(None, 3.0e-4)]
    s = bench.series(runs, 2.8e-4)
    assert [r["fresh_ok"] for r in s["runs"]] == [True, True, False, True, False]
    assert [r["rms_ok"] for r in s["runs"]] == [True, False, True, False, True]
    assert s["both_ok"] == 1 and not s["met"]
    assert math.isnan(s["runs"][4]["fresh"])
    assert "NOT MET" in bench.format_series("native", s)


def test_the_lockstep_reference_is_the_offline_run_of_the_same_case():
    options = NodeOptions(mode="realtime", duration_s=0.5, scenario=None, case="case2", controller="PID")
    scenario = node_scenario(options)
    expected = run_offline(scenario, scenario.case("case2"), "PID", duration_s=0.5, record=False)
    assert bench.lockstep_rms_deg(options) == expected.metrics["rms_deg"]


def test_bench_hil_refuses_no_runs():
    assert cli.main(["bench-hil", "--runs", "0"]) == 2
