"""Tests for hil/commands/compare.py (``hil compare``): the table and the recording of two runs at
different sample rates, one-line errors, and the comparison served to a headless browser.
"""

from __future__ import annotations

import shutil

import pytest

from hil.cli import main as hil_main
from hil.telemetry import blueprint as layout
from hil.telemetry import read_rrd
from hil.telemetry.compare import RUN_COLORS
from tests.hil.telemetry.browser import ServedCommand
from tests.hil.telemetry.support import offline_run_dir


@pytest.fixture(scope="module")
def pid_run(paper, tmp_path_factory):
    """PID on Case 1 for 1 s, its series at half ARCBF's rate (every 2nd period)."""
    return offline_run_dir(tmp_path_factory.mktemp("runs") / "pid", paper, "PID", 1.0, every=2)


def test_compare_prints_the_metrics_with_ratios_and_writes_the_overlay(arcbf_run, pid_run, tmp_path,
                                                                      capsys):
    arcbf = arcbf_run[0].parent
    out = tmp_path / "cmp" / "compare.rrd"
    assert hil_main(["compare", str(arcbf), str(pid_run), "--out", str(out),
                     "--label", "ARCBF", "--label", "PID"]) == 0
    text = capsys.readouterr().out
    lines = {line.split()[0]: line.split() for line in text.splitlines() if line.strip()}
    a = arcbf_run[1].metrics["rms_deg"]
    rms = lines["rms_deg"]
    assert float(rms[1]) == pytest.approx(a, rel=1e-3) and float(rms[3]) == pytest.approx(
        float(rms[2]) / float(rms[1]), rel=1e-2)
    assert float(rms[3]) > 1.0                            # PID tracks worse than ARCBF
    assert "different rates" in text and f"wrote {out}" in text
    data = read_rrd(out)
    assert {"/ARCBF" + layout.E, "/PID" + layout.E, "/ARCBF" + layout.PRESSURE,
            "/PID" + layout.CONTROL, "/ARCBF" + f"{layout.THETA[0]}/hat"} <= set(data)
    assert out.with_suffix(".rbl").exists()


def test_compare_refuses_what_is_not_a_comparison_in_one_line(arcbf_run, tmp_path, capsys):
    arcbf = arcbf_run[0].parent
    no_rrd = tmp_path / "no-rrd"
    no_rrd.mkdir()
    shutil.copy(arcbf / "metrics.json", no_rrd)
    cases = [
        ([str(arcbf)], "needs two runs or more"),
        ([str(arcbf), str(tmp_path)], "is not a run directory"),
        ([str(arcbf), str(no_rrd)], "the run has no recording"),
        ([str(arcbf), str(arcbf), "--label", "x"], "--label given 1 time(s) for 2 runs"),
    ]
    for argv, message in cases:
        assert hil_main(["compare", *argv, "--out", str(tmp_path / "c.rrd")]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "c.rrd").exists()


@pytest.mark.slow
def test_compare_web_shows_both_runs_in_a_headless_browser(arcbf_run, pid_run, tmp_path):
    """``hil compare A B --web``: the page draws a series of each run, in each run's colour."""
    from tests.hil.telemetry.browser import Browser, chromium_or_skip, wait_for_colors

    chromium_or_skip()
    argv = ["compare", str(arcbf_run[0].parent), str(pid_run), "--out", str(tmp_path / "compare.rrd"),
            "--web", "--port", "0"]
    with Browser() as browser, ServedCommand(argv) as served:
        _, counts = wait_for_colors(browser, served.url, list(RUN_COLORS[:2]))
        assert min(counts) >= 150, f"not both runs drawn: {counts} pixels of their colours"
        assert served.interrupt() == 0
    assert any("B/A" in line for line in served.lines)
