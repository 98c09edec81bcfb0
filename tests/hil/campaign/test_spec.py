"""Campaign files: distributions, Latin-hypercube samples, stable IDs, and errors at load time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.campaign.spec import (
    CampaignError,
    Choice,
    Integers,
    LogUniform,
    Normal,
    Uniform,
    load_campaign,
    load_campaign_mapping,
    parse_distribution,
    shipped_campaign_path,
)

from .conftest import write_small


def _campaign(parameters: dict, **head) -> dict:
    campaign = {"name": "t", "scenario": "paper", "cases": ["case1"], "controllers": ["ARCBF"],
                "samples": 5, "seed": 1, "duration_s": 1.0}
    campaign.update(head)
    return {"campaign": campaign, "parameters": parameters}


def _load(parameters: dict, **head):
    return load_campaign_mapping(_campaign(parameters, **head), "test.toml", __import__("pathlib").Path("."))


@pytest.mark.slow
def test_shipped_robustness_campaign_samples_inside_the_theta_box():
    campaign = load_campaign(shipped_campaign_path("robustness"))
    assert campaign.within_theta_bounds
    assert len(campaign.runs) == campaign.samples * 2 * 4
    assert len({r.run_id for r in campaign.runs}) == len(campaign.runs)
    from controller.params import load_scenario_mapping
    for run in campaign.runs[::8]:
        s = load_scenario_mapping(run.mapping)
        theta = s.truth.theta(s.valve)
        assert all(lo <= x <= hi for lo, x, hi in zip(s.arc.theta_min, theta, s.arc.theta_max))
        assert 0.8 * 1e4 <= s.arm.mass_kg <= 1.2 * 1e4
        assert 0.9 * 21e6 <= s.supply.supply_pressure_pa <= 1.1 * 21e6
        assert 0.0 <= s.valve.eps_m <= 1e-4


def test_latin_hypercube_puts_one_sample_in_each_stratum():
    n = 20
    c = _load({"arm.mass_kg": {"distribution": "uniform", "low": 9000.0, "high": 11000.0},
               "truth.sigma0_nm_per_rad": {"distribution": "uniform", "low": 0.0, "high": 1e6}},
              samples=n)
    for path, lo, hi in (("arm.mass_kg", 9000.0, 11000.0), ("truth.sigma0_nm_per_rad", 0.0, 1e6)):
        values = np.array([dict(r.values)[path] for r in c.runs])
        strata = np.floor((values - lo) / (hi - lo) * n).astype(int)
        assert sorted(strata) == list(range(n))


def test_same_file_same_ids_and_an_id_is_its_specification(tmp_path):
    a = load_campaign(write_small(tmp_path, name="a.toml"))
    b = load_campaign(write_small(tmp_path, name="b.toml"))
    assert [r.run_id for r in a.runs] == [r.run_id for r in b.runs]
    longer = load_campaign(write_small(tmp_path, duration=0.6, name="c.toml"))
    assert not {r.run_id for r in a.runs} & {r.run_id for r in longer.runs}
    # the run's scenario carries the sampled values
    run = a.runs[0]
    values = dict(run.values)
    assert run.mapping["arm"]["mass_kg"] == values["arm.mass_kg"]
    assert run.mapping["valve"]["mode"] == values["valve.mode"]
    assert a.base_mapping["arm"]["mass_kg"] == 1.0e4            # the base is not changed


def test_overrides_shrink_the_campaign(tmp_path):
    c = load_campaign(write_small(tmp_path, samples=10), samples=2, duration_s=0.25)
    assert c.samples == 2 and len(c.runs) == 4 and all(r.duration_s == 0.25 for r in c.runs)


def test_samples_drawing_the_same_specification_run_once():
    c = _load({"valve.mode": ["backlash", "deadzone"]}, samples=6)
    assert len(c.runs) == 2 and c.duplicate_samples == 4


@pytest.mark.parametrize("spec, cls", [
    ({"distribution": "uniform", "low": 1.0, "high": 2.0}, Uniform),
    ({"distribution": "loguniform", "low": 1.0, "high": 100.0}, LogUniform),
    ({"distribution": "normal", "mean": 0.0, "std": 1.0, "low": -1.0, "high": 2.0}, Normal),
    ({"distribution": "integers", "low": 3, "high": 7}, Integers),
    (["a", "b", "c"], Choice),
])
def test_distributions_map_quantiles_into_their_support(spec, cls):
    d = parse_distribution(spec, 1.0, "p")
    assert isinstance(d, cls)
    u = np.linspace(0.0, 0.999999, 101)
    values = d.ppf(u)
    if cls is Choice:
        assert set(values) == {"a", "b", "c"}
    elif cls is Integers:
        assert set(values) == {3, 4, 5, 6, 7} and all(isinstance(v, int) for v in values)
    else:
        lo, hi = spec.get("low", -math.inf), spec.get("high", math.inf)
        assert all(lo <= v <= hi for v in values) and values == sorted(values)
    if cls is LogUniform:
        assert values[50] == pytest.approx(10.0, rel=0.05)     # the median of 1 .. 100


def test_relative_bounds_scale_the_base_value():
    d = parse_distribution({"distribution": "uniform", "low": 0.9, "high": 1.1, "relative": True},
                           21e6, "p")
    assert (d.low, d.high) == pytest.approx((18.9e6, 23.1e6))


@pytest.mark.parametrize("parameters, head, message", [
    ({"arm.mass_kg": {"distribution": "gamma", "low": 1.0, "high": 2.0}}, {}, "must be one of"),
    ({"arm.mass_kg": {"distribution": "uniform", "low": 1.0}}, {}, "needs ['high']"),
    ({"arm.mass_kg": {"distribution": "uniform", "low": 2.0, "high": 1.0}}, {}, "low must be < high"),
    ({"arm.mass_kg": {"distribution": "uniform", "low": 1.0, "high": 2.0, "scale": 3}}, {},
     "unknown key(s) ['scale']"),
    ({"valve.mode": {"distribution": "uniform", "low": 0.9, "high": 1.1, "relative": True}}, {},
     "no number at this key"),
    ({"arm.mass_kg": {"distribution": "loguniform", "low": 0.0, "high": 1.0}}, {}, "low > 0"),
    ({"arm.mass_kg": [1.0, "x"]}, {}, "of one type"),
    ({"truth.no_such_key": {"distribution": "uniform", "low": 0.0, "high": 1.0}}, {},
     "unknown key(s) ['no_such_key']"),
    ({"truth.bulk_modulus_pa": {"distribution": "uniform", "low": -1e8, "high": 1e8}}, {},
     "truth.bulk_modulus_pa"),
    ({"valve.mode": ["backlash", "overlap"]}, {}, "must be one of ['backlash', 'deadzone']"),
    ({"arm.mass_kg.x": {"distribution": "uniform", "low": 0.0, "high": 1.0}}, {}, "is not a table"),
    ({"scenario.name": ["a", "b"]}, {}, "cannot be sampled"),
    ({"arm.q_max_rad": {"distribution": "uniform", "low": 0.01, "high": 0.05}}, {"duration_s": 20.0},
     "outside the workspace"),
    ({"truth.bulk_modulus_pa": {"distribution": "uniform", "low": 1e8, "high": 3e8}},
     {"within_theta_bounds": True}, "theta[3] (k_t beta)"),
    ({"truth.bulk_modulus_pa": {"distribution": "uniform", "low": 2.1e9, "high": 3e9},
      "valve.flow_gain_m2_per_s_sqrt_pa": {"distribution": "uniform", "low": 1e-3, "high": 1.5e-3}},
     {"within_theta_bounds": True}, "theta[4] (beta)"),
    ({}, {"controllers": ["ARCBF", "LQR"]}, "['LQR']"),
    ({}, {"cases": ["case9"]}, "['case9']"),
    ({}, {"samples": 0}, "samples"),
    ({}, {"seed": -1}, "seed"),
    ({}, {"scenario": "nope.toml"}, "cannot read"),
    ({}, {"colour": "red"}, "unknown key(s) ['colour']"),
])
def test_bad_campaigns_are_refused_at_load_time_by_name(parameters, head, message):
    with pytest.raises(CampaignError) as info:
        _load(parameters, **head)
    assert message in str(info.value)


def test_a_sample_out_of_range_names_the_sample_and_its_values():
    with pytest.raises(CampaignError) as info:
        _load({"truth.bulk_modulus_pa": {"distribution": "uniform", "low": -1e8, "high": 1e8}})
    assert "sample" in str(info.value) and "sampled truth.bulk_modulus_pa = " in str(info.value)


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(CampaignError, match="cannot read"):
        load_campaign(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[campaign\n")
    with pytest.raises(CampaignError, match="not valid TOML"):
        load_campaign(bad)
