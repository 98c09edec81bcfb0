"""Motion files: CSV tables as degree-5 splines, TOML sequences, and their errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.errors import TrajectoryError
from controller.motion import MotionSequence
from hil.loops.motion_files import (
    load_motion,
    load_sequence,
    load_table,
    noise_estimate_rad,
    table_reference,
)


def _write_csv(path, t, q_deg, header="t_s,q_deg"):
    lines = [header] + [f"{float(a)!r},{float(b)!r}" for a, b in zip(t, q_deg)]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_clean_table_is_interpolated_with_its_derivatives(tmp_path):
    t = np.linspace(0.0, 4.0, 401)
    path = _write_csv(tmp_path / "lift.csv", t, np.degrees(0.1 * np.sin(1.5 * t)))
    ref = load_table(path)
    for x in (0.7, 1.9, 3.1):
        s = ref(x)
        assert s.q == pytest.approx(0.1 * math.sin(1.5 * x), abs=1e-8)
        assert s.dq == pytest.approx(0.15 * math.cos(1.5 * x), abs=1e-6)
        assert s.ddq == pytest.approx(-0.225 * math.sin(1.5 * x), abs=1e-4)
        assert s.dddq == pytest.approx(-0.3375 * math.cos(1.5 * x), abs=1e-3)
    assert all(len(c) == 6 for c in ref.coefficients)             # degree 5
    assert all(type(v) is float for c in ref.coefficients for v in c)


def test_the_smoothing_follows_the_file_s_noise():
    rng = np.random.default_rng(1)
    t = np.linspace(0.0, 4.0, 801)
    clean = 0.1 * np.sin(1.5 * t)
    noisy = clean + rng.normal(0.0, 2e-4, t.size)
    assert noise_estimate_rad(noisy) == pytest.approx(2e-4, rel=0.2)
    assert noise_estimate_rad(clean) < 1e-7
    ref = table_reference(t, noisy)
    inner = t[20:-20]
    error = max(abs(ref(x).q - 0.1 * math.sin(1.5 * x)) for x in inner)
    assert error < 0.75 * 2e-4                                       # within the noise, not through it
    assert len(ref.breaks) < 50                                      # smoothed: few knots


@pytest.mark.parametrize("rows, message", [
    (["t_s,q_deg", "0,1", "1,nan", "2,1", "3,1", "4,1", "5,1"], "row 3: not a finite number"),
    (["t_s,q_deg", "0,1", "2,1", "1,1", "3,1", "4,1", "5,1"], "row 4: t_s = 1 does not follow 2"),
    (["t_s,q_deg", "0,1"], "1 row(s); a degree-5 spline needs at least 6"),
    (["time,angle", "0,1"], "needs t_s and q_deg"),
    (["t_s,q_deg", "0,x", "1,1"], "row 2: expected numbers"),
    ([], "empty"),
])
def test_bad_tables_are_refused_by_row(tmp_path, rows, message):
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(TrajectoryError) as info:
        load_table(path)
    assert message in str(info.value)


def test_a_missing_table_is_a_clear_error(tmp_path):
    with pytest.raises(TrajectoryError, match="cannot read the table"):
        load_table(tmp_path / "nope.csv")


def test_a_sequence_file(tmp_path, paper):
    t = np.linspace(0.0, 2.0, 201)
    _write_csv(tmp_path / "wave.csv", t, 10.0 + 0.0 * t)          # at rest at 10 deg
    path = tmp_path / "job.toml"
    path.write_text('[[segment]]\nmove_to_deg = 10.0\nv_max_deg_s = 2.0\ndwell_s = 0.5\n\n'
                    '[[segment]]\nhold_s = 1.0\n\n[[segment]]\ntable = "wave.csv"\n\n'
                    '[[segment]]\nmove_to_deg = 0.0\n')
    seq = load_motion(path, paper)
    assert isinstance(seq, MotionSequence) and [s.kind for s in seq.segments] == \
        ["move", "hold", "table", "move"]
    assert seq.segments[0].reference.limits.v_max_rad_s == pytest.approx(math.radians(2.0))
    run = seq.anchored(0.0, 0.0)
    assert run(run.end_s).q == pytest.approx(0.0, abs=1e-12)
    assert max(abs(run(x).dq) for x in np.linspace(0, 8, 801)) <= math.radians(2.0) * 1.0001


@pytest.mark.parametrize("text, message", [
    ('[[segment]]\nmove_to_deg = 1.0\nhold_s = 2.0\n', "exactly one of"),
    ('[[segment]]\nhold_s = 0.0\n', "must be > 0"),
    ('[[segment]]\nspeed = 1\n', "unknown key(s) ['speed']"),
    ('[[segment]]\nhold_s = 1.0\nv_max_deg_s = 2.0\n', "only go with move_to_deg"),
    ('[other]\nx = 1\n', "expected [[segment]] tables"),
    ('[[segment]\n', "not valid TOML"),
])
def test_bad_sequences_are_refused_by_segment(tmp_path, paper, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(TrajectoryError) as info:
        load_sequence(path, paper)
    assert message in str(info.value)


def test_a_motion_file_of_another_kind_is_refused(tmp_path, paper):
    with pytest.raises(TrajectoryError, match="a .csv table or a .toml sequence"):
        load_motion(tmp_path / "x.json", paper)


def _scenario_with_case(tmp_path, case_toml: str):
    from controller.params import paper_scenario_path

    text = paper_scenario_path().read_text() + "\n" + case_toml
    path = tmp_path / "scenario.toml"
    path.write_text(text)
    return path


def test_a_scenario_case_can_name_a_motion_file(tmp_path):
    from controller.params import load_scenario
    from hil.loops.offline import run_offline

    (tmp_path / "job.toml").write_text('[[segment]]\nmove_to_deg = 2.0\n\n[[segment]]\nhold_s = 1.0\n')
    path = _scenario_with_case(tmp_path, '[[case]]\nname = "job"\nmotion = "job.toml"\n'
                                         'eps_m = [1.0e-5]\nvalve_mode = "backlash"\nduration_s = 6.0\n')
    scenario = load_scenario(path)
    case = scenario.case("job")
    assert case.trajectory is None and case.motion == str((tmp_path / "job.toml").resolve())
    result = run_offline(scenario, case, "ARCBF", 6.0)
    assert result.recording["q_d_rad"][-1] == pytest.approx(math.radians(2.0))
    assert result.metrics["max_abs_deg"] < 0.01


@pytest.mark.parametrize("keys", ['motion = "job.toml"\ntrajectory = { amplitude_rad = 0.1, '
                                  'omega_rad_s = 0.5, ramp_rate_per_s = 0.1 }\n', ''])
def test_a_case_has_a_trajectory_or_a_motion_not_both_or_neither(tmp_path, keys):
    from controller.errors import ConfigError
    from controller.params import load_scenario

    path = _scenario_with_case(tmp_path, '[[case]]\nname = "job"\neps_m = [1.0e-5]\n'
                                         f'valve_mode = "backlash"\nduration_s = 6.0\n{keys}')
    with pytest.raises(ConfigError, match="give exactly one of trajectory and motion"):
        load_scenario(path)
