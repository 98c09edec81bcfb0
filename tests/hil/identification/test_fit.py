"""``hil excite`` and ``hil identify`` on the emulator with an arm 20-50 % away from the paper's."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from controller.params import load_scenario, load_scenario_mapping, paper_scenario_path
from hil.cli import main
from hil.identification.bench import drawn_truth_mapping
from hil.identification.excite import run_excitation
from hil.identification.fit import Estimate, Identification, IdentificationError, apply, fragment, identify
from hil.loops.offline import run_offline
from hil.node.rundir import RecordingWriter, RunDirectory, read_recording


def _truth_mapping(seed: int) -> dict:
    return drawn_truth_mapping(tomllib.loads(paper_scenario_path().read_text()), seed)


@pytest.fixture(scope="module")
def excited(tmp_path_factory, paper):
    truth = load_scenario_mapping(_truth_mapping(5), "truth")
    run = run_excitation(paper, tmp_path_factory.mktemp("excite"), truth=truth)
    return run, truth, identify([run], paper)


@pytest.mark.slow
def test_identification_recovers_the_drawn_arm(excited):
    _run, truth, ident = excited
    true = {"arm.inertia_kg_m2": truth.arm.inertia_kg_m2, "arm.mass_kg": truth.arm.mass_kg,
            "truth.bulk_modulus_pa": truth.truth.bulk_modulus_pa,
            "valve.flow_gain_m2_per_s_sqrt_pa": truth.valve.flow_gain_m2_per_s_sqrt_pa,
            "truth.sigma2_nm_s_per_rad": truth.truth.sigma2_nm_s_per_rad,
            "truth.leakage_m3_per_s_pa": truth.truth.leakage_m3_per_s_pa}
    tolerance = {"truth.sigma2_nm_s_per_rad": 0.10}               # the viscous friction: 10 %
    for key, value in true.items():
        e = ident.estimate(key)
        assert e.identified, e
        assert e.value == pytest.approx(value, rel=tolerance.get(key, 0.05)), key
        assert 0.0 < e.std < 0.05 * e.value
    assert not ident.estimate("truth.sigma1_nm_s_per_rad").identified
    sigma0 = ident.estimate("truth.sigma0_nm_per_rad")          # the excitation reverses often
    assert sigma0.identified and sigma0.value == pytest.approx(truth.truth.sigma0_nm_per_rad, rel=0.05)


@pytest.mark.slow
def test_arcbf_with_the_identified_scenario_tracks_as_with_the_true_one(excited, paper):
    """Within 1.2 times the RMS of ARCBF given the true arm (the issue's aim); the paper's
    scenario on this arm is far worse."""
    _run, truth, ident = excited
    base = tomllib.loads(paper_scenario_path().read_text())
    identified = load_scenario_mapping(apply(base, ident, paper), "identified")
    exact = Identification([Estimate(k, v, 0.0, True) for k, v in (
        ("arm.inertia_kg_m2", truth.arm.inertia_kg_m2), ("arm.mass_kg", truth.arm.mass_kg),
        ("truth.sigma0_nm_per_rad", truth.truth.sigma0_nm_per_rad),
        ("truth.sigma2_nm_s_per_rad", truth.truth.sigma2_nm_s_per_rad),
        ("truth.bulk_modulus_pa", truth.truth.bulk_modulus_pa),
        ("truth.leakage_m3_per_s_pa", truth.truth.leakage_m3_per_s_pa),
        ("valve.flow_gain_m2_per_s_sqrt_pa", truth.valve.flow_gain_m2_per_s_sqrt_pa))], [])
    true_design = load_scenario_mapping(apply(base, exact, paper), "true design")

    def rms(design):
        return run_offline(design, design.case("case1"), "ARCBF", 10.0, truth=truth).metrics["rms_deg"]

    with_identified, with_true, with_paper = rms(identified), rms(true_design), rms(paper)
    assert with_identified <= 1.2 * with_true
    assert with_paper > 5.0 * with_true


@pytest.mark.slow
def test_a_short_run_says_what_it_cannot_give(excited, paper, tmp_path):
    run, _truth, _ident = excited
    rec = read_recording(run)
    first = rec.data[rec["t_s"] <= 8.0]                    # the move to the middle only
    short = RunDirectory.create(tmp_path, "ARCBF", "excite")
    writer = RecordingWriter(short.recording_path)
    writer(first.T.copy())
    writer.close()
    ident = identify([short.path], paper)
    missing = [e.key for e in ident.estimates if not e.identified]
    # one move reverses nothing: the bristle stiffness is one with the Coulomb level there
    assert set(missing) == {"truth.sigma0_nm_per_rad", "truth.sigma1_nm_s_per_rad",
                            "friction.fs_rad", "friction.fc_rad", "friction.c1_s_per_rad",
                            "friction.c2_s_per_rad", "friction.c3_s_per_rad"}
    assert "reverse the arm's motion 0 times" in ident.estimate("truth.sigma0_nm_per_rad").note
    assert all(key in "\n".join(ident.notes) for key in missing)
    text = fragment(ident, paper)
    for key in missing:
        assert f"# {key.split('.')[1]}: not" in text


@pytest.mark.slow                 # the module's excitation run: 12 s
def test_too_short_or_still_runs_are_refused(excited, paper, tmp_path):
    run, _truth, _ident = excited
    rec = read_recording(run)
    tiny = RunDirectory.create(tmp_path, "ARCBF", "excite")
    writer = RecordingWriter(tiny.recording_path)
    writer(rec.data[rec["t_s"] <= 3.0].T.copy())
    writer.close()
    with pytest.raises(IdentificationError, match="identification needs at least 6 s"):
        identify([tiny.path], paper)
    with pytest.raises(IdentificationError, match="no run directories"):
        identify([], paper)


@pytest.mark.slow
def test_the_command_line_writes_the_fragment_and_a_whole_scenario(excited, tmp_path, capsys):
    run, truth, _ident = excited
    out, whole = tmp_path / "identified.toml", tmp_path / "scenario.toml"
    assert main(["identify", str(run), "--out", str(out), "--scenario-out", str(whole)]) == 0
    text = out.read_text()
    assert "[arm]" in text and "# std" in text and f"{run}: t = " in text
    scenario = load_scenario(whole)
    assert scenario.arm.inertia_kg_m2 == pytest.approx(truth.arm.inertia_kg_m2, rel=0.05)
    assert scenario.arc.nominal_flow_gain_m2_per_s_sqrt_pa == pytest.approx(
        truth.valve.flow_gain_m2_per_s_sqrt_pa, rel=0.05)
    assert main(["identify", str(tmp_path), "--out", str(out)]) == 2
    assert "no recording" in capsys.readouterr().err


@pytest.mark.slow                 # the module's excitation run: 12 s
def test_the_excitation_stays_within_the_limits_it_was_made_for(excited, paper):
    from controller.motion import check_motion, excitation_for

    motion = excitation_for(paper).anchored(0.0, paper.initial.q_rad)
    check_motion(motion, 0.0, motion.end_s, paper, "excitation")
    run, _truth, _ident = excited
    rec = read_recording(run)
    assert np.ptp(rec["q_rad"]) > 0.3 and rec["saturated"].mean() < 0.001     # the first periods


@pytest.mark.slow
def test_the_friction_shape_is_fitted_from_a_catalogue_off_by_20_to_40_percent(excited):
    """The known side's eq. (8) shape off per parameter; the fit finds fc and c3 within 1 %, fs and
    c1 within 5 %, and says c2 (a knee at 0.67 rad/s, beyond the excitation's rates) is not
    identified. The other parameters stay within the issue's aims."""
    import copy

    run, truth, _ident = excited
    known = copy.deepcopy(tomllib.loads(paper_scenario_path().read_text()))
    for key, factor in (("fs_rad", 1.25), ("fc_rad", 0.8), ("c1_s_per_rad", 1.3),
                        ("c2_s_per_rad", 0.7), ("c3_s_per_rad", 1.4)):
        known["friction"][key] *= factor
    ident = identify([run], load_scenario_mapping(known, "off catalogue"))
    fr = truth.friction
    for key, true, tolerance in (("fc_rad", fr.fc_rad, 0.01), ("c3_s_per_rad", fr.c3_s_per_rad, 0.01),
                                 ("fs_rad", fr.fs_rad, 0.05), ("c1_s_per_rad", fr.c1_s_per_rad, 0.05)):
        e = ident.estimate(f"friction.{key}")
        assert e.identified and e.value == pytest.approx(true, rel=tolerance), e
    assert not ident.estimate("friction.c2_s_per_rad").identified
    assert "stay under its knee 1/c2" in ident.estimate("friction.c2_s_per_rad").note
    for key, true in (("arm.inertia_kg_m2", truth.arm.inertia_kg_m2), ("arm.mass_kg", truth.arm.mass_kg),
                      ("truth.sigma2_nm_s_per_rad", truth.truth.sigma2_nm_s_per_rad)):
        assert ident.estimate(key).value == pytest.approx(true, rel=0.05), key
