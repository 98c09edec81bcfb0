"""``hil campaign bench``: its ratios and aims."""

from __future__ import annotations

from hil.campaign.bench import AIMS, BenchResult, bench_campaign, run_bench


def _result(bare, one, two, loop=1.0, simulated=30.0):
    return BenchResult(runs=4, simulated_s=simulated, bare_s=bare, loop_s=loop, one_worker_s=one,
                       two_workers_s=two, dask_two_workers_s=None)


def test_aims_are_judged_both_ways():
    good = _result(bare=10.0, one=10.5, two=5.5)
    assert abs(good.engine_overhead - 0.05) < 1e-12 and abs(good.two_worker_speedup - 10.5 / 5.5) < 1e-12
    assert all(good.aims_met().values())
    bad = _result(bare=10.0, one=12.0, two=8.0, loop=2.0)
    assert bad.aims_met() == {"engine_overhead": False, "two_worker_speedup": False,
                              "closed_loop_rtf_per_core": False}
    assert set(AIMS) == set(good.aims_met())


def test_bench_measures_each_engine_in_one_run():
    lines = []
    result = run_bench(bench_campaign(samples=2, duration_s=0.25), rounds=2, emit=lines.append)
    assert result.runs == 2 and result.simulated_s == 0.5
    assert result.bare_s > 0 and result.one_worker_s > 0 and result.two_workers_s > 0
    assert 0 < result.loop_s <= result.bare_s
    text = "\n".join(lines)
    assert "round 2:" in text
    for name in AIMS:
        assert name.replace("_", " ") in text
