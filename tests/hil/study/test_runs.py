"""The paper's study: every run finite and bounded; the orderings the paper claims."""

import json
import math

import pytest

from hil.cli import main as hil_main
from hil.study.runs import RUN_KEYS, run_all, study_specs


@pytest.fixture(scope="module")
def study(paper):
    """The 12 runs of the paper's study, 20 s each, on all cores."""
    return run_all(paper, study_specs(paper))


@pytest.mark.slow
def test_every_study_run_is_finite_and_bounded(study, paper):
    assert len(study) == 12
    for o in study:
        assert o.error is None, o.spec
        m = o.metrics
        assert all(math.isfinite(v) for v in m.values()), o.spec
        peak_deg = math.degrees(2.0 * paper.case(o.spec.case).trajectory.amplitude_rad)
        share = 0.05 if o.spec.controller == "PID" else 0.001    # of the reference's peak
        assert m["max_abs_deg"] < share * peak_deg, (o.spec, m)
        rec = o.recording
        assert rec["p1_pa"].min() >= paper.supply.return_pressure_pa
        assert rec["p1_pa"].max() <= paper.supply.supply_pressure_pa
        assert abs(rec["u_v"]).max() <= paper.valve.u_max_v


@pytest.mark.slow
@pytest.mark.parametrize("case", ["case1", "case2"])
def test_arcbf_has_the_lowest_rms_of_the_arc_variants_at_eps_1e5(study, case):
    rms = {o.spec.controller: o.metrics["rms_deg"] for o in study
           if o.spec.case == case and o.spec.eps_m == 1e-5}
    assert rms["ARCBF"] < rms["ARCF"] and rms["ARCBF"] < rms["ARCB"], rms


@pytest.mark.slow
def test_arc_variants_beat_the_pid_baseline(study):
    for o in study:
        if o.spec.controller != "PID":
            continue
        pid = o.metrics["rms_deg"]
        arcbf = next(x for x in study if x.spec.controller == "ARCBF" and x.spec.case == o.spec.case
                     and x.spec.eps_m == o.spec.eps_m)
        assert arcbf.metrics["rms_deg"] < pid


@pytest.mark.slow
def test_reproduce_paper_writes_the_metrics_interface_and_figures(tmp_path):
    out = tmp_path / "paper"
    status = hil_main(["reproduce-paper", "--out", str(out), "--duration", "0.5", "--jobs", "2"])
    assert status == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert len(doc["runs"]) == 12 and len(doc["sweep"]) == 36
    for run in doc["runs"]:
        assert set(RUN_KEYS) <= set(run)
        assert run["valve_mode"] in ("backlash", "deadzone")
        assert run["controller"] in ("ARCBF", "ARCF", "ARCB", "PID")
    assert {(r["case"], r["eps_m"]) for r in doc["runs"]} == {("case1", 1e-6), ("case1", 1e-5),
                                                               ("case2", 1e-5)}
    assert {r["valve_mode"] for r in doc["sweep"]} == {"backlash", "deadzone"}
    figures = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert len(figures) == 9 and "sweep_rms_vs_eps.png" in figures
    assert (out / "table.txt").read_text().count("ARCBF") == 3


def test_a_bad_scenario_file_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario]\nname = 'x'\n")
    assert hil_main(["reproduce-paper", "--scenario", str(bad), "--out", str(tmp_path)]) == 2
    assert "missing table(s)" in capsys.readouterr().err


def test_a_run_outside_the_workspace_is_a_failed_result_not_a_crash(paper):
    """The arm starts below the workspace: ARCBF refuses the measurement, the run reports it."""
    import dataclasses

    from hil.study.runs import RunSpec, execute

    initial = dataclasses.replace(paper.initial, q_rad=paper.arm.q_min_rad - 0.1)
    scenario = dataclasses.replace(paper, initial=initial)
    outcome = execute(scenario, RunSpec("study", "case1", "backlash", 1e-5, "ARCBF", 1.0))
    assert outcome.error is not None and "workspace" in outcome.error
    assert math.isnan(outcome.metrics["rms_deg"])
    assert outcome.as_json()["rms_deg"] is None
