"""The residual monitor (hil/loops/residuals.py): its threshold from the stated false-alarm
rate, silence on healthy runs and a payload, and the commissioning mistakes it names."""

import math
from statistics import NormalDist

import numpy as np
import pytest

from controller.types import Measurement
from hil.loops.offline import run_offline
from hil.loops.residuals import ResidualMonitor, ResidualParams, noise_factor
from plant_emulator.faults import fault, schedule


def _run(rig, f=None, seconds=1.4):
    scenario = rig.with_valve(1e-5, "backlash")
    return run_offline(scenario, scenario.case("case1"), "ARCBF", seconds,
                       faults=schedule(f) if f is not None else None, residuals="watch")


def _error_at(result, t):
    rec = result.recording
    return abs(math.degrees(rec["e_true_rad"][int(np.searchsorted(rec["t_s"], t))]))


def test_the_noise_threshold_is_the_stated_false_alarm_rate():
    for rate, window in ((0.01, 0.15), (1.0, 0.05)):
        k = noise_factor(rate, window)
        p = 2.0 * (1.0 - NormalDist().cdf(k))
        assert p == pytest.approx(rate * window / 3600.0, rel=1e-6)
    assert noise_factor(0.01, 0.15) > noise_factor(1.0, 0.15)       # rarer alarms, a wider bound


def test_a_healthy_rig_and_a_payload_within_its_uncertainty_ride_through(rig):
    assert _run(rig, seconds=3.0).residual is None
    for factor in (0.8, 1.2):
        assert _run(rig, fault("load_change", 1.0, factor=factor), seconds=2.5).residual is None


def test_swapped_pressures_are_named_within_a_few_periods(rig):
    """Measured on main before the monitor: completed without an event, 0.49 deg."""
    result = _run(rig, fault("swapped", 1.0, channel="p1", other="p2"))
    t, reason, message = result.residual
    assert reason in ("model_residual", "flow_residual") and "P1 and P2 look swapped" in message
    assert 1.0 < t <= 1.1 and _error_at(result, t) < 0.05


def test_a_reversed_encoder_is_named_before_the_arm_runs_away(rig):
    """On main: FAULT tracking_limit after 0.34 s, 2 deg."""
    result = _run(rig, fault("inverted", 1.0, channel="q"))
    t, reason, message = result.residual
    assert reason == "flow_residual" and "reversed" in message
    assert t <= 1.2 and _error_at(result, t) < 0.05


def test_a_scale_that_halves_the_angle_is_named_with_its_factor(rig):
    result = _run(rig, fault("scale", 1.0, channel="q", factor=0.5))
    t, reason, message = result.residual
    assert reason == "flow_residual" and "0.50x" in message and "scale" in message
    assert t <= 1.2 and _error_at(result, t) < 0.05


def test_a_repeated_sample_changes_nothing(rig):
    monitor = ResidualMonitor(rig, ResidualParams())
    m = Measurement(0.01, 0.0, 0.0, 9.1e6, 3.0e6, 21e6, x_v_m=0.0)
    for k in range(40):
        assert monitor.update(k * 1e-3, m, 0.0) is None
    state = (list(monitor._angles), list(monitor._samples), monitor._flow_sum)
    assert monitor.update(39e-3, m._replace(p1_pa=1e6), 0.0) is None   # the same instant again
    assert (list(monitor._angles), list(monitor._samples), monitor._flow_sum) == state


def test_an_arm_far_from_its_scenario_is_reported_but_not_faulted(rig):
    """identify-bench's draw 3 (every key 20-50 % off, the flow gain among them): its stroke is
    1.4x what the scenario's valve says, as a wrong scale's would be; before identification no
    parameter error can be told from that, so the ``fault`` policy reports it and goes on."""
    import tomllib
    from pathlib import Path

    from controller.params import load_scenario_mapping
    from hil.identification.bench import drawn_truth_mapping

    path = Path(__file__).resolve().parents[3] / "controller" / "scenarios" / "rig.toml"
    truth = load_scenario_mapping(drawn_truth_mapping(tomllib.loads(path.read_text()), 3), "draw 3",
                                  base_dir=path.parent)
    result = run_offline(rig, rig.case("case1"), "ARCBF", 2.5, truth=truth, record=False, residuals="fault")
    t, reason, message = result.residual
    assert reason == "flow_residual" and "scale" in message and t < 2.5


def test_the_excitation_of_an_arm_far_from_its_scenario_is_not_faulted(rig):
    """hil run --excite on day one, before identification, on identify-bench's draw 2: its
    strokes fit the flow 2x better some 40 ms late too, which is why a lag is a hint, not
    structural evidence."""
    import tomllib
    from pathlib import Path

    from controller.motion import excitation_for
    from controller.params import load_scenario_mapping
    from hil.identification.bench import drawn_truth_mapping

    path = Path(__file__).resolve().parents[3] / "controller" / "scenarios" / "rig.toml"
    truth = load_scenario_mapping(drawn_truth_mapping(tomllib.loads(path.read_text()), 2), "draw 2",
                                  base_dir=path.parent)
    result = run_offline(rig, rig.cases[0], "PID", 12.0, trajectory=excitation_for(rig, 10.0), truth=truth,
                         record=False, residuals="fault")
    assert result.metrics["max_abs_deg"] < 1.0              # it ran to its end
