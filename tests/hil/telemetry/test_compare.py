"""Tests for hil/telemetry/compare.py: runs read back and overlaid on controller time, one series
per run and view, the metrics table's ratios, and the errors for what is not a comparison.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import rerun.blueprint as rrb

from hil.telemetry import blueprint as layout
from hil.telemetry import read_rrd, rrd_stores
from hil.telemetry.compare import (
    SIGNAL_GROUPS,
    CompareError,
    compare_blueprint,
    load_run,
    load_runs,
    metrics_table,
    read_metrics,
    table_rows,
    unique_labels,
    write_compare_rrd,
)
from tests.hil.telemetry.support import offline_run_dir, static_component, static_entities


@pytest.fixture(scope="module")
def pid_run(paper, tmp_path_factory):
    """PID on Case 1 for 1 s, its series every 2nd period (1 kHz against ARCBF's 2 kHz)."""
    return offline_run_dir(tmp_path_factory.mktemp("runs") / "pid-1khz", paper, "PID", 1.0, every=2)


@pytest.fixture(scope="module")
def runs(arcbf_run, pid_run):
    return load_runs([arcbf_run[0].parent, pid_run])


def test_runs_are_read_with_their_rate_and_metrics(runs, arcbf_run, paper):
    arcbf, pid = runs
    period = paper.timing.control_period_s
    assert arcbf.label == arcbf_run[0].parent.name and pid.label == "pid-1khz"
    assert arcbf.period_s == pytest.approx(period) and pid.period_s == pytest.approx(2 * period)
    assert arcbf.metrics["rms_deg"] == arcbf_run[1].metrics["rms_deg"]
    assert pid.metrics["controller"] == "PID"
    # PID has no adaptation: its theta_hat is simply absent
    assert f"{layout.THETA[0]}/hat" in arcbf.signals and f"{layout.THETA[0]}/hat" not in pid.signals


def test_the_recording_overlays_the_runs_on_controller_time(runs, tmp_path, paper):
    period = paper.timing.control_period_s
    out = write_compare_rrd(runs, tmp_path / "cmp" / "compare.rrd")
    assert rrd_stores(out) == (1, 1) and out.with_suffix(".rbl").stat().st_size > 0
    data = read_rrd(out)
    arcbf, pid = (f"/{r.label}" for r in runs)
    e_a, e_b = data[arcbf + layout.E], data[pid + layout.E]
    # aligned: both start at controller time 0, each at its own rate
    assert e_a.time_s[0] == 0.0 and e_b.time_s[0] == 0.0
    assert np.median(np.diff(e_a.time_s)) == pytest.approx(period)
    assert np.median(np.diff(e_b.time_s)) == pytest.approx(2 * period)
    assert e_b.time_s[-1] == pytest.approx(1.0, abs=2e-3)
    # the values are the runs' own, unchanged
    source = read_rrd(runs[0].rrd)[layout.E]
    np.testing.assert_array_equal(e_a.values, source.values)
    assert data[arcbf + layout.PRESSURE].values.shape[1] == 2
    assert arcbf + f"{layout.THETA[4]}/hat" in data and pid + f"{layout.THETA[4]}/hat" not in data
    # series named by run; the table as a document
    assert static_component(out, arcbf + layout.E, "SeriesLines:names") == [runs[0].label]
    assert static_component(out, pid + layout.PRESSURE, "SeriesLines:names") == [
        f"{runs[1].label} P1", f"{runs[1].label} P2"]
    colors = [static_component(out, f"/{r.label}{layout.E}", "SeriesLines:colors")[0] for r in runs]
    assert colors[0] != colors[1]
    assert "/compare" in static_entities(out)


def _time_series_views(container) -> list:
    views = []
    for child in container.contents:
        if isinstance(child, rrb.TimeSeriesView):
            views.append(child)
        elif isinstance(child, rrb.Container):
            views += _time_series_views(child)
    return views


def test_the_blueprint_has_a_view_per_group_with_every_run(runs):
    views = _time_series_views(compare_blueprint(runs).root_container)
    assert [v.name for v in views] == [g.title for g in SIGNAL_GROUPS]
    for view, group in zip(views, SIGNAL_GROUPS):
        assert view.contents == [f"/{r.label}{s.source}" for s in group.signals for r in runs]


def test_the_table_gives_ratios_against_the_first_run(runs):
    header, rows = table_rows(runs)
    assert header == ["", "A", "B", "B/A"]
    by = {r[0]: r for r in rows}
    a, b = runs[0].metrics["rms_deg"], runs[1].metrics["rms_deg"]
    assert float(by["rms_deg"][3]) == pytest.approx(b / a, rel=1e-2)
    assert by["controller"][2] == "PID"
    assert by["sample_ms"][1:] == ["0.5", "1", "2"]
    text = metrics_table(runs)
    assert "different rates" in text and "aligned on controller time" in text
    assert runs[0].label in text and runs[1].label in text


def test_metrics_files_of_node_runs_and_campaign_reruns_read_flat(tmp_path):
    node = tmp_path / "node.json"
    node.write_text(json.dumps({"rms_deg": 1.0, "controller": "ARCBF",
                                "tracking": {"rms_deg": 9.0, "du_mean_abs_mv": 2.0}, "timing": {"x": 1}}))
    assert read_metrics(node) == {"rms_deg": 1.0, "controller": "ARCBF", "du_mean_abs_mv": 2.0}
    rerun = tmp_path / "rerun.json"
    rerun.write_text(json.dumps({"run_id": "r1", "metrics": {"rms_deg": 3.0, "max_abs_deg": None}}))
    assert read_metrics(rerun) == {"run_id": "r1", "rms_deg": 3.0, "max_abs_deg": None}
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    with pytest.raises(CompareError, match="not a metrics file"):
        read_metrics(bad)


def test_what_is_not_a_comparison_is_refused_clearly(arcbf_run, tmp_path):
    run_dir = arcbf_run[0].parent
    with pytest.raises(CompareError, match="two runs or more"):
        load_runs([run_dir])
    with pytest.raises(CompareError, match="not a run directory"):
        load_run(tmp_path)
    with pytest.raises(CompareError, match="no such run"):
        load_run(tmp_path / "missing")
    no_rrd = tmp_path / "no-rrd"
    no_rrd.mkdir()
    shutil.copy(run_dir / "metrics.json", no_rrd / "metrics.json")
    with pytest.raises(CompareError, match="has no recording"):
        load_run(no_rrd)
    other = tmp_path / "other.rrd"                            # an .rrd, not a run's
    import rerun as rr
    rec = rr.RecordingStream("other")
    rec.save(str(other))
    rec.log("/x", rr.Scalars(1.0))
    rec.disconnect()
    with pytest.raises(CompareError, match="not the recording of a run"):
        load_run(other)
    runs = load_runs([run_dir, run_dir])
    with pytest.raises(CompareError, match="is the recording of a run compared"):
        write_compare_rrd(runs, run_dir / "telemetry.rrd")


def test_labels_are_made_distinct():
    assert unique_labels(["a", "a", "b", "a"]) == ["a", "a-2", "b", "a-3"]
    assert unique_labels(["x y", "x_y"]) == ["x y", "x_y-2"]      # the same entity path
