"""``hil identify-bench``: the issue's aims on the rig scenario (encoder, lagging transducers
with offsets, a lagging and delayed spool, the estimator in front of ARCBF)."""

from __future__ import annotations

import math
import tomllib

import pytest

from controller.params import load_scenario_mapping, paper_scenario_path
from hil.cli import main
from hil.identification.bench import DRAWN, DRAWN_SPREAD, drawn_truth_mapping, true_values

RIG_SCENARIO = paper_scenario_path().with_name("rig.toml")


def test_the_drawn_arm_is_20_to_50_percent_off_per_parameter():
    base = tomllib.loads(RIG_SCENARIO.read_text())
    drawn = load_scenario_mapping(drawn_truth_mapping(base, 5), "drawn")
    shipped = true_values(load_scenario_mapping(base, "rig"))
    for key, value in true_values(drawn).items():
        assert DRAWN_SPREAD[0] <= abs(value / shipped[key] - 1.0) <= DRAWN_SPREAD[1], key
    assert drawn_truth_mapping(base, 5) == drawn_truth_mapping(base, 5)
    assert drawn_truth_mapping(base, 5) != drawn_truth_mapping(base, 6)
    assert set(DRAWN) == set(shipped)


@pytest.mark.slow
def test_identify_bench_meets_the_aims_on_the_rig_scenario(capsys):
    """Inertia, mass, k_q, beta within 5 %, sigma2 within 10 %, ARCBF identified / true <= 2.
    Before the fit took the transducers' lag and the encoder's latency from the scenario, this
    draw gave inertia +10 %, mass -6.8 % and 2.71 times the RMS."""
    assert main(["identify-bench", "--scenario", str(RIG_SCENARIO), "--seed", "5"]) == 0
    out = capsys.readouterr().out
    print(out)
    assert "all aims met" in out
    ratio = float(out.split("identified / true")[1].split()[0])
    assert math.isfinite(ratio) and ratio <= 2.0
    rows = {line.split()[0]: line for line in out.splitlines() if line.startswith(("arm.", "truth.", "valve."))}
    assert set(rows) == set(DRAWN) | {"truth.sigma1_nm_s_per_rad"}
    for key in ("arm.inertia_kg_m2", "arm.mass_kg", "truth.bulk_modulus_pa",
                "valve.flow_gain_m2_per_s_sqrt_pa"):
        error = float(rows[key].split()[4].rstrip("%")) / 100.0
        assert abs(error) <= 0.05, rows[key]
    assert "(not identified)" in rows["truth.sigma1_nm_s_per_rad"]


def test_identify_bench_names_a_scenario_it_cannot_read(tmp_path, capsys):
    assert main(["identify-bench", "--scenario", str(tmp_path / "missing.toml")]) == 2
    assert "cannot read scenario file" in capsys.readouterr().err
