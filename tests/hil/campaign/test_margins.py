"""The stability-margin map (hil/campaign/margins.py), truth-only campaign keys, and the tuning
(hil/campaign/tune.py), on small grids and short runs."""

import json
import math
import tomllib
from dataclasses import replace

import pyarrow.parquet as pq
import pytest

from controller.params import load_scenario
from hil import cli
from hil.campaign.engines import LocalEngine
from hil.campaign.margins import (ControllerMargins, MarginAxes, aims_missed, margin_campaign, margin_points,
                                  run_margins, scenario_mapping)
from hil.campaign.spec import CampaignError, load_campaign
from hil.campaign.tune import RowCache, Tuner, default_box


def test_a_plant_key_changes_the_plant_and_not_the_design(tmp_path):
    (tmp_path / "c.toml").write_text("""
[campaign]
name = "mismatch"
scenario = "rig"
cases = ["case1"]
controllers = ["ARCBF"]
samples = 2
seed = 1
duration_s = 0.2

[parameters]
"plant.arm.inertia_kg_m2" = { distribution = "uniform", low = 1.5, high = 1.6, relative = true }
""")
    campaign = load_campaign(tmp_path / "c.toml")
    run = campaign.runs[0]
    base = campaign.base_mapping["arm"]["inertia_kg_m2"]
    assert run.mapping["arm"]["inertia_kg_m2"] == base
    assert run.plant_mapping["arm"]["inertia_kg_m2"] == pytest.approx(dict(run.values)["plant.arm.inertia_kg_m2"])
    assert run.plant_mapping["arm"]["inertia_kg_m2"] >= 1.5 * base


def test_the_margin_points_cover_the_grid_the_box_and_the_arm():
    base, _ = scenario_mapping("rig")
    axes = MarginAxes(natural_frequency_hz=(25.0, 50.0), damping_ratio=(0.7,), delay_periods=(0, 2),
                      arm_factors=(1.5,), random_points=3, drawn_seeds=(5,))
    points = margin_points(base, axes)
    kinds = [p.kind for p in points]
    assert kinds[0] == "nominal" and kinds.count("valve") == 4 and kinds.count("random") == 3
    assert kinds.count("arm") == 5 and kinds.count("drawn") == 1
    from hil.identification.bench import drawn_truth_mapping
    drawn = dict(points[-1].values)
    assert drawn["plant.arm.inertia_kg_m2"] == drawn_truth_mapping(base, 5)["arm"]["inertia_kg_m2"]
    names = {p for p, _ in points[0].values}
    assert all({p for p, _ in pt.values} == names for pt in points)    # one column each
    for pt in points[1:]:
        values = dict(pt.values)
        if pt.kind == "random":
            assert 25.0 <= values["spool.natural_frequency_hz"] <= 50.0
            assert values["spool.transport_delay_periods"] in (0, 1, 2)
    with pytest.raises(CampaignError, match="must be > 0"):
        margin_points(base, MarginAxes(natural_frequency_hz=(0.0,)))


def test_a_small_map_is_written_and_read(tmp_path):
    axes = MarginAxes(natural_frequency_hz=(25.0, 50.0), damping_ratio=(0.7,), delay_periods=(1,),
                      arm_factors=(1.5,), drawn_seeds=(5,))
    result, summary = run_margins("rig", tmp_path / "m", LocalEngine(2), axes, controllers=("ARCBF", "PID"),
                                  duration_s=0.3, emit=lambda s: None)
    assert summary.failed == 0 and summary.lost == 0
    rows = pq.read_table(tmp_path / "m" / "margins.parquet").to_pylist()
    points = margin_points(scenario_mapping("rig")[0], axes)
    assert len(rows) == 2 * len(points)           # the 50 Hz, delay 1 point is the nominal's too
    nominal = [r for r in rows if r["sample"] == 0]
    assert all(r["rms_ratio_to_nominal"] == 1.0 and r["inside"] for r in nominal)
    assert (tmp_path / "m" / "margins.png").stat().st_size > 10_000
    by = {s.controller: s for s in result.summaries}
    assert by["ARCBF"].points == len(points) and math.isfinite(by["ARCBF"].max_share_of_pid)
    assert by["ARCBF"].drawn_points == 1 and math.isfinite(by["ARCBF"].drawn_max_share_of_pid)
    assert "ARCBF" in "\n".join(result.lines)


def test_the_aims_judge_the_arc_variants_against_the_pid_not_the_region():
    ok = ControllerMargins("ARCBF", 2.8e-4, points=91, inside=90, worst_saturated=0.0, worst_ratio=2.13,
                           worst_label="an arm drawn with seed 2", worst_u_power_above_20hz=6e-4,
                           max_share_of_pid=0.098, drawn_points=5, drawn_worst_saturated=0.0,
                           drawn_worst_u_power_above_20hz=6e-4, drawn_max_share_of_pid=0.039)
    assert aims_missed(ok) == []                     # outside its 2x region at one point: no aim
    assert aims_missed(replace(ok, controller="PID", max_share_of_pid=math.nan, worst_saturated=0.5)) == []
    assert aims_missed(replace(ok, worst_saturated=0.02)) == ["saturated above 1 %"]
    assert aims_missed(replace(ok, drawn_worst_u_power_above_20hz=0.03)) == ["u's power above 20 Hz above 1 %"]
    assert aims_missed(replace(ok, max_share_of_pid=0.4)) == ["RMS above 0.333 x the PID's in the valve's box"]
    assert aims_missed(replace(ok, drawn_max_share_of_pid=1.2)) == ["RMS above the PID's on a drawn arm"]


def test_the_margins_command_runs_and_says_so(tmp_path, capsys):
    status = cli.main(["margins", "--scenario", "rig", "--out", str(tmp_path / "m"), "--fn", "50",
                       "--zeta", "0.7", "--delay", "1", "--arm-factor", "--drawn", "--duration-s", "0.2",
                       "--controller", "ARCBF"])
    out = capsys.readouterr().out
    assert status in (0, 1) and "points inside" in out and "margins.png" in out
    assert ("aims: met" in out) == (status == 0)
    assert cli.main(["margins", "--scenario", "nosuch", "--out", str(tmp_path / "x")]) == 2


@pytest.mark.slow
def test_a_tiny_tuning_writes_a_fragment_that_loads_and_replays_from_its_cache(tmp_path):
    cache = tmp_path / "cache"
    tunables = {"arc.k3_per_s": (5.0, 20.0)}
    box = default_box(scenario_mapping("rig")[0])
    box = [box[0], box[1], box[-1]]                  # the scenario, a slow valve, a drawn arm
    tuner = Tuner("rig", LocalEngine(2), cache, cases=("case1",), duration_s=0.3, box=box,
                  tunables=tunables, emit=lambda s: None, max_du_mv=100.0)
    assert set(tuner.pid) == {("case1", p.label) for p in box}
    best = tuner.search(popsize=2, maxiter=1, seed=1)
    assert 5.0 <= best.values["arc.k3_per_s"] <= 20.0 and math.isfinite(best.cost)
    hand = tuner.evaluate([tuner.current()])[0]
    from hil.campaign.tune import write_outputs
    frag, report, full = write_outputs(tmp_path / "t.toml", best, hand, tuner, tmp_path / "full.toml")
    assert tomllib.loads(frag.read_text())["arc"]["k3_per_s"] == pytest.approx(best.values["arc.k3_per_s"], rel=1e-3)
    assert load_scenario(full).arc.k3_per_s == best.values["arc.k3_per_s"]
    assert json.loads(report.read_text())["best"]["cost"] == best.cost
    # the same runs again: every row from the cache, none run
    again = Tuner("rig", _NoRuns(), cache, cases=("case1",), duration_s=0.3, box=box,
                  tunables=tunables, emit=lambda s: None, max_du_mv=100.0)
    assert again.evaluate([best.values])[0].cost == best.cost
    assert len(RowCache(cache).rows) >= 2


class _NoRuns:
    name = "none"
    workers = 1

    def run(self, runs, done):
        raise AssertionError(f"{len(runs)} runs asked for: the cache should have them")

    def close(self):
        pass
