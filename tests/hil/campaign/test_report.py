"""``hil campaign report`` and ``rerun``: the statistics from the table, the plots, an exact replay."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from hil.campaign.report import compare, controller_stats, make_report, worst_runs
from hil.campaign.rerun import rerun
from hil.campaign.spec import CampaignError
from hil.campaign.store import TABLE_NAME


def _row(sample, controller, rms, status="ok"):
    return {"run_id": f"{controller}{sample}", "sample": sample, "case": "case1",
            "controller": controller, "rms_deg": rms, "max_abs_deg": 2 * rms if rms else None,
            "status": status, "error": None if status == "ok" else "Boom"}


def test_statistics_and_comparisons_of_a_known_table():
    rows = [_row(0, "ARCBF", 1.0), _row(1, "ARCBF", 2.0), _row(2, "ARCBF", 3.0),
            _row(3, "ARCBF", math.nan, "failed"),
            _row(0, "PID", 4.0), _row(1, "PID", 1.0), _row(2, "PID", math.nan, "failed"),
            _row(3, "PID", 5.0)]
    s = controller_stats(rows, "ARCBF")
    assert (s.ok, s.failed, s.lost) == (3, 1, 0)
    assert s.rms_p50 == 2.0 and s.rms_worst == 3.0
    assert s.rms_p95 == pytest.approx(np.percentile([1.0, 2.0, 3.0], 95))
    c = compare(rows, "PID")
    # sample 0: 1 < 4 win; 1: 2 > 1 loss; 2: PID failed, win; 3: ARCBF failed, loss
    assert (c.pairs, c.wins, c.share) == (4, 2, 0.5)
    assert c.ratio_median == pytest.approx(np.median([4.0, 0.5])) and c.ratio_min == 0.5
    worst = worst_runs(rows, "ARCBF", 2)
    assert [r["sample"] for r in worst] == [3, 2]                   # the failed run first


def test_report_of_a_campaign_directory(small_campaign_dir):
    out, campaign = small_campaign_dir
    report = make_report(out)
    rows = pq.read_table(out / TABLE_NAME).to_pylist()
    arcbf = sorted(r["rms_deg"] for r in rows if r["controller"] == "ARCBF")
    stats = {s.controller: s for s in report.stats}
    assert stats["ARCBF"].rms_worst == arcbf[-1] and stats["ARCBF"].ok == campaign.samples
    (pid,) = report.comparisons
    assert pid.other == "PID" and pid.share == 1.0 and pid.ratio_min > 1.0
    assert [r["run_id"] for r in report.worst["ARCBF"]][0] == \
        max((r for r in rows if r["controller"] == "ARCBF"), key=lambda r: r["rms_deg"])["run_id"]
    names = {p.name for p in report.figures}
    assert names == {"distribution.png", "rms_vs_parameters.png"}
    assert all(p.stat().st_size > 10_000 for p in report.figures)
    text = (out / "report" / "report.txt").read_text()
    assert "ARCBF lower RMS in 4/4 (100.0%)" in text and report.worst["ARCBF"][0]["run_id"] in text
    doc = json.loads((out / "report" / "report.json").read_text())
    assert doc["runs"] == len(campaign.runs)


def test_report_of_a_directory_that_is_not_a_campaign(tmp_path):
    with pytest.raises(CampaignError, match="not a campaign directory"):
        make_report(tmp_path)


def test_rerun_replays_a_run_exactly_with_its_telemetry(small_campaign_dir, quiet):
    out, campaign = small_campaign_dir
    run = campaign.runs[2]
    result = rerun(out, run.run_id[:8], emit=quiet)
    assert result.run_id == run.run_id and result.matches is True
    assert result.rrd_path.stat().st_size > 0
    row = next(r for r in pq.read_table(out / TABLE_NAME).to_pylist() if r["run_id"] == run.run_id)
    assert result.metrics["rms_deg"] == row["rms_deg"]


def test_rerun_of_an_unknown_or_ambiguous_id(small_campaign_dir, quiet):
    out, _ = small_campaign_dir
    with pytest.raises(CampaignError, match="no run with ID 'zz'"):
        rerun(out, "zz", emit=quiet)
    with pytest.raises(CampaignError, match="runs with ID ''|no run with ID ''"):
        rerun(out, "", emit=quiet)
