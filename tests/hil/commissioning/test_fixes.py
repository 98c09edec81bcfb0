"""--fix: corrected rig files and scenarios, edited as text, loading again."""

from __future__ import annotations

import pytest

from controller.params import load_scenario, paper_scenario_path
from hil.can.canopen.rig import load_rig, shipped_rig_path
from hil.commissioning.checks import Check
from hil.commissioning.fixes import propose_fixes, write_fix


def _check(name, finding="", **values):
    return Check(name, False, finding, values=values)


def test_swapped_transducers_swap_their_node_ids(rig, tmp_path):
    checks = [_check("channels", "P1/P2 swapped", carries={"p1": "p2", "p2": "p1", "ps": "ps"})]
    fixes = propose_fixes(checks, rig, shipped_rig_path())
    [path] = write_fix(fixes, tmp_path / "fixed.toml", rig_path=shipped_rig_path(), scenario_path=None)
    before, after = load_rig(shipped_rig_path()), load_rig(path)
    assert after.node("p1").node_id == before.node("p2").node_id
    assert after.node("p2").node_id == before.node("p1").node_id
    assert after.node("ps").node_id == before.node("ps").node_id


def test_a_supply_on_a_chamber_port_moves_the_roles_where_the_devices_differ(rig, tmp_path):
    checks = [_check("channels", "P1/Ps swapped", carries={"p1": "ps", "ps": "p1", "p2": "p2"})]
    fixes = propose_fixes(checks, rig, shipped_rig_path())
    [path] = write_fix(fixes, tmp_path / "fixed.toml", rig_path=shipped_rig_path(), scenario_path=None)
    before, after = load_rig(shipped_rig_path()), load_rig(path)
    assert after.node("ps").node_id == before.node("p1").node_id     # the device keeps its ID
    assert after.node("ps").eds.resolve() == before.node("p1").eds.resolve()


def test_encoder_sign_and_power_of_two_scale_edit_its_0x6004_scale(rig, tmp_path):
    checks = [_check("polarity", "the encoder is reversed", cause="encoder_reversed"),
              _check("scale", "", power_of_two=1)]
    fixes = propose_fixes(checks, rig, shipped_rig_path())
    [path] = write_fix(fixes, tmp_path / "fixed.toml", rig_path=shipped_rig_path(), scenario_path=None)
    scale = lambda r: r.node("encoder").pdo("q")[1].scale      # noqa: E731
    assert scale(load_rig(path)) == pytest.approx(-scale(load_rig(shipped_rig_path())) / 2.0)
    assert "# position: 2 pi / 2^30 rad" in path.read_text()    # the comments stay


def test_latency_and_spool_go_into_a_corrected_scenario(rig, tmp_path):
    scenario_path = paper_scenario_path().with_name("rig.toml")
    checks = [_check("latency", "the angle is +20.0 ms later", q_late_s=0.02, q_late_problem=True),
              _check("spool", "f_n 35", f_n_hz=35.04, zeta=0.71, delay_periods=1)]
    fixes = propose_fixes(checks, rig, None)
    [path] = write_fix(fixes, tmp_path / "fixed-scenario.toml", rig_path=None, scenario_path=scenario_path)
    fixed = load_scenario(path)
    assert fixed.sensors.encoder.latency_s == pytest.approx(rig.sensors.encoder.latency_s + 0.02)
    assert fixed.spool.natural_frequency_hz == 35.0 and fixed.arc.valve.natural_frequency_hz == 35.0
    assert fixed.spool.damping_ratio == 0.71
    assert fixed.arc.k1_per_s == rig.arc.k1_per_s                  # the rest untouched


def test_offsets_and_odd_scales_are_not_fixed(rig, tmp_path):
    checks = [_check("balance", "off", residual_as_p1_pa=8e5), _check("supply", "off"),
              _check("scale", "", power_of_two=None, ratio=1.6)]
    assert propose_fixes(checks, rig, shipped_rig_path()) == []
    assert write_fix([], tmp_path / "x.toml", rig_path=shipped_rig_path(), scenario_path=None) == []
    assert not (tmp_path / "x.toml").exists()


def test_a_fix_that_cannot_be_written_is_a_clear_error(rig, tmp_path):
    from controller.errors import ConfigError

    checks = [_check("channels", "P1/P2 swapped", carries={"p1": "p2", "p2": "p1", "ps": "ps"})]
    fixes = propose_fixes(checks, rig, shipped_rig_path())
    with pytest.raises(ConfigError, match="cannot write"):
        write_fix(fixes, tmp_path / "no-such-dir" / "fixed.toml", rig_path=shipped_rig_path(), scenario_path=None)
