"""Hold and move-to (``hil run --hold``, ``--move-to``): offline, and over both protocols in
lockstep and real time; the checks before any valve moves."""

from __future__ import annotations

import math

from pathlib import Path

import numpy as np
import pytest

from controller.errors import ConfigError, TrajectoryError
from controller.motion import Hold
from hil.loops.motion_files import move_to
from hil.loops.offline import run_offline
from hil.node.demo import run_demo
from hil.node.options import NodeOptions
from hil.node.rundir import read_recording
from hil.node.run import node_trajectory


def test_hold_keeps_the_arm_where_it_is_offline(paper):
    result = run_offline(paper, paper.case("case1"), "ARCBF", 3.0, trajectory=Hold())
    assert result.metrics["max_abs_deg"] < 0.002                # against the 5 kN m disturbance
    assert np.all(result.recording["q_d_rad"] == paper.initial.q_rad)


def test_a_move_to_does_not_overshoot_and_settles_at_the_profile_s_end(paper):
    """The issue's aim on the paper scenario: overshoot <= 0.01 deg, settled (within 0.01 deg of
    the target) from 0.05 s after the profile's end."""
    target = math.radians(10.0)
    move = move_to(10.0, paper)
    end = move.duration_s(paper.initial.q_rad)
    result = run_offline(paper, paper.case("case1"), "ARCBF", end + 1.0, trajectory=move)
    rec = result.recording
    t, q = rec["t_s"], rec["q_true_rad"]
    overshoot = math.degrees(q.max() - target)
    assert overshoot <= 0.01
    late = np.abs(np.degrees(q[t >= end + 0.05] - target))
    assert late.max() <= 0.01
    assert np.all(np.abs(np.diff(rec["q_d_rad"])) <= move.limits.v_max_rad_s * 5e-4 * 1.001)


def _options(**kw):
    base = dict(mode="lockstep", duration_s=1.0, rt_priority=None, no_rrd=True, startup_timeout_s=5.0)
    base.update(kw)
    return NodeOptions(**base)


def test_the_checks_before_any_valve_moves(paper):
    with pytest.raises(TrajectoryError, match="--move-to 75 deg is outside the workspace"):
        node_trajectory(_options(move_to_deg=75.0), paper, paper.case("case1"))
    with pytest.raises(TrajectoryError, match="what the valve passes at full command"):
        node_trajectory(_options(move_to_deg=30.0, v_max_deg_s=60.0), paper, paper.case("case1"))
    with pytest.raises(ConfigError, match="--hold and --move-to: give one motion"):
        _options(hold=True, move_to_deg=3.0).check()
    with pytest.raises(ConfigError, match="go with --move-to"):
        _options(v_max_deg_s=3.0).check()


@pytest.mark.slow
@pytest.mark.parametrize("rig", [False, True], ids=["native", "canopen"])
def test_move_to_over_the_bus_in_lockstep(tmp_path, rig):
    from hil.can.canopen.rig import shipped_rig_path

    options = _options(out=tmp_path, move_to_deg=1.0, v_max_deg_s=2.0, duration_s=1.5,
                       rig=shipped_rig_path() if rig else None)
    result = run_demo(options, emit=lambda text: None)
    assert result.metrics["outcome"] == "completed", result.metrics["supervisor"]
    rec = read_recording(result.rundir.path)
    assert rec["q_d_rad"][-1] == pytest.approx(math.radians(1.0))
    assert abs(math.degrees(rec["q_rad"][-1]) - 1.0) < 0.01
    assert result.metrics["max_abs_deg"] < 0.01


@pytest.mark.slow
def test_hold_in_real_time(tmp_path):
    """A hold in real time with the emulator in the same process, with the rig scenario's law:
    the paper's gains limit-cycle when a busy host leaves periods without a fresh sample (the
    guard then hands over to the PID, 0.04 deg once in CI); the valve-aware law holds its
    command over them."""
    rig_path = Path(__file__).resolve().parents[3] / "controller" / "scenarios" / "rig.toml"
    result = run_demo(_options(out=tmp_path, mode="realtime", hold=True, duration_s=1.0, scenario=rig_path),
                      emit=lambda text: None)
    assert result.metrics["outcome"] == "completed", result.metrics["supervisor"]
    rec = read_recording(result.rundir.path)
    assert np.all(rec["q_d_rad"] == rec["q_d_rad"][0])
    assert result.metrics["max_abs_deg"] < 0.01


@pytest.mark.parametrize(("argv", "controller"), [
    (["run", "--excite"], "PID"),                    # before identification: the model-free law
    (["run", "--excite", "--controller", "ARCBF"], "ARCBF"),
    (["run"], "ARCBF"),
    (["run", "--move-to", "10"], "ARCBF"),
])
def test_an_excitation_runs_with_the_pid_unless_told(argv, controller):
    from hil.cli import build_parser
    from hil.node.options import options_from_args

    assert options_from_args(build_parser().parse_args(argv)).controller == controller


@pytest.mark.slow
def test_the_rig_scenario_s_pid_excites_an_arm_far_from_it_without_limit_cycling():
    """The excitation on an arm 20-50 % away from the rig scenario (the identification bench's
    seed 5). Before issue 19 the scenario's ARCBF saturated 42-67 % of it through a 27 Hz limit
    cycle, which is why hil excite and hil run --excite run the PID. The PID still does not
    saturate; nor now does the valve-aware ARCBF with its lumped disturbances (the excitation
    stays with the PID: before identification the model-free law)."""
    import tomllib

    from controller.motion import excitation_for
    from controller.params import load_scenario_mapping, paper_scenario_path
    from hil.identification.bench import drawn_truth_mapping

    path = paper_scenario_path().with_name("rig.toml")
    mapping = tomllib.loads(path.read_text())
    rig = load_scenario_mapping(mapping, "rig")
    drawn = load_scenario_mapping(drawn_truth_mapping(mapping, 5), "drawn")
    motion = excitation_for(rig, 10.0)
    length = motion.duration_s(rig.initial.q_rad) + 0.5
    for name in ("ARCBF", "PID"):
        result = run_offline(rig, rig.cases[0], name, length, trajectory=motion, truth=drawn)
        assert float(np.mean(result.recording["saturated"])) == 0.0, name
        assert result.metrics["max_abs_deg"] < 0.5 and result.guard is None, name
        assert result.metrics["u_power_above_20hz"] < 0.01, name