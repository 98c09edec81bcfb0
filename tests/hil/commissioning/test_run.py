"""``hil commission`` end to end against the emulator in process, over both protocols."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from controller.params import load_scenario, paper_scenario_path
from hil.can.canopen.rig import load_rig, shipped_rig_path
from hil.cli import main
from hil.commissioning.fixes import _set_key

RIG_SCENARIO = paper_scenario_path().with_name("rig.toml")


def _run_dir(out: Path) -> Path:
    [run] = [p for p in out.iterdir() if p.is_dir()]
    return run


@pytest.mark.slow
def test_canopen_names_swapped_transducers_and_fixes_the_rig_file(tmp_path, capsys):
    faults = tmp_path / "swap.toml"
    faults.write_text('[[fault]]\nstart_s = 0.0\nkind = "swapped"\nchannel = "p1"\nother = "p2"\n')
    fixed = tmp_path / "fixed-rig.toml"
    status = main(["commission", "--emulate", "--rig", "--faults", str(faults), "--out", str(tmp_path / "runs"),
                   "--fix", str(fixed)])
    out = capsys.readouterr().out
    assert status == 1
    assert "channels  PROBLEM P1/P2 swapped" in out and "swap the P1/P2 node IDs in the rig file" in out
    assert out.count("PROBLEM") == 2                   # the line and the summary: nothing else
    run = _run_dir(tmp_path / "runs")
    report = json.loads((run / "commission.json").read_text())
    assert report["problems"] == ["channels"] and report["protocol"] == "canopen"
    assert (run / "commission.png").stat().st_size > 10_000
    assert (run / "can.blf").exists()
    before, after = load_rig(shipped_rig_path()), load_rig(fixed)
    assert (after.node("p1").node_id, after.node("p2").node_id) == (before.node("p2").node_id,
                                                                    before.node("p1").node_id)


@pytest.mark.slow
def test_native_names_a_slower_spool_and_writes_the_corrected_scenario(tmp_path, capsys):
    truth = tmp_path / "slow-valve.toml"
    truth.write_text(_set_key(RIG_SCENARIO.read_text(), "spool", "natural_frequency_hz", 35.0))
    fixed = tmp_path / "fixed-scenario.toml"
    status = main(["commission", "--emulate", "--truth", str(truth), "--seed", "5",
                   "--out", str(tmp_path / "runs"), "--fix", str(fixed)])
    out = capsys.readouterr().out
    assert status == 1
    assert "over the native protocol" in out and "spool     PROBLEM f_n 35.0 Hz (-30 %)" in out
    scenario = load_scenario(fixed)
    assert scenario.spool.natural_frequency_hz == 35.0 == scenario.arc.valve.natural_frequency_hz


@pytest.mark.slow
def test_the_shipped_rig_passes_natively_in_real_time(tmp_path, capsys):
    """Real time, as on a rig: the samples judged on the period's grid, the spool's delay
    with the loop's own (1.5-2.7 periods where the scenario says 1, five runs here). A host
    that starved the run (the emulated rig shares this process) leaves the timing checks
    unjudged and says so with its figures: never a false PROBLEM."""
    status = main(["commission", "--emulate", "--mode", "realtime", "--seed", "9",
                   "--out", str(tmp_path / "runs")])
    out = capsys.readouterr().out
    assert status == 0, out
    assert "hil commission: no problem" in out and "PROBLEM" not in out
    for check in ("latency", "spool"):
        line = next(x for x in out.splitlines() if x.startswith(check))
        assert " OK " in line or ("SKIP" in line and "not judged" in line and "the host" in line), line


def test_the_checks_left_unjudged_are_named_from_the_host_timing_not_from_wording():
    from hil.commissioning.checks import Check
    from hil.commissioning.run import CommissionResult

    why = "the loop missed 40 % of its deadlines"
    checks = [Check("latency", True, f"not judged: {why}", skipped=True),
              Check("spool", True, "the valve does not report its spool (0x6301)", skipped=True),
              Check("wiring", True, "P1 rises with a positive command")]
    starved = CommissionResult(checks=checks, node=None, report_path=Path("r"), figure_path=None, fixes=[],
                               host_timing=why)
    assert starved.not_judged == ["latency"]          # the spool's SKIP is the valve's, not the host's
    calm = CommissionResult(checks=checks, node=None, report_path=Path("r"), figure_path=None, fixes=[])
    assert calm.not_judged == []
