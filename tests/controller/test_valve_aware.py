"""The valve-aware law (controller/valve_aware.py): selected by [arc.valve], its prediction
over the delay, its compensated errors, its signals, and what it does on a rig's valve."""

import dataclasses
import math

import numpy as np
import pytest

from controller.arc import AdaptiveRobustController
from controller.errors import MeasurementError
from controller.registry import make_controller
from controller.trajectory import PaperTrajectory
from controller.types import Measurement
from controller.valve_aware import ValveAwareArc
from hil.loops.offline import run_offline

R = dataclasses.replace


def _law(scenario, name="ARCBF"):
    ctrl = make_controller(name, scenario, PaperTrajectory(scenario.case("case1").trajectory))
    return getattr(ctrl, "controller", ctrl)


def _with_valve(scenario, **kw):
    return R(scenario, arc=R(scenario.arc, valve=R(scenario.arc.valve, **kw)))


def test_the_key_selects_the_law_for_each_arc_variant(rig, paper):
    for name in ("ARCBF", "ARCF", "ARCB"):
        assert type(_law(rig, name)) is ValveAwareArc
        assert type(_law(paper, name)) is AdaptiveRobustController   # absent: the paper's law
        assert type(_law(_with_valve(rig, model="static"), name)) is AdaptiveRobustController
    assert _law(rig, "ARCF").eps_m == 0.0 and not _law(rig, "ARCB").friction_compensation


def test_without_a_delay_the_law_steps_on_the_measurement_itself(rig):
    """delay 0 and the filter at the spool's own dynamics: the flow law's u is the paper's
    eq. (39) at the measured state, and the command is x_vd / k_i."""
    scenario = _with_valve(rig, transport_delay_periods=0)
    va = _law(scenario)
    m = Measurement(0.0, 0.0, 0.0, 9.1e6, 3.0e6, 21e6)
    command = va.step(0.0, m)
    sig = va.signals
    assert sig.x_vd == pytest.approx(rig.valve.spool_gain_m_per_v * sig.u_unsat)
    paper_law = _law(_with_valve(scenario, model="static"))
    assert command.u_v == paper_law.step(0.0, m).u_v


def test_the_prediction_is_the_plant_d_periods_ahead(rig):
    """With the law's valve the truth's, the state it steps with is the plant's d periods on:
    the angle to a fraction of what it moves over the delay, the load pressure to a fraction
    of its change, and the observer's spool is the plant's."""
    from hil.loops.inprocess import InProcessLink
    from plant_emulator.plant import HydraulicArmPlant
    from plant_emulator.sensors import SensorModel

    d = 2
    scenario = R(_with_valve(rig, transport_delay_periods=d),
                 spool=R(rig.spool, transport_delay_periods=d))
    ctrl = make_controller("ARCBF", scenario, PaperTrajectory(scenario.case("case1").trajectory))
    va = ctrl.controller
    plant = HydraulicArmPlant(scenario)
    link = InProcessLink(plant, SensorModel(scenario.sensors), 1e-3, scenario.timing.plant_substeps)
    ac = scenario.cylinder.area2_m2 / scenario.cylinder.area1_m2
    predicted, truth, spool = [], [], []
    for _ in range(3000):
        sample = link.read()
        link.write(ctrl.step(sample.t_s, sample.measurement))
        q, _dq, p1, p2, _z = plant.state
        truth.append((q, p1 - ac * p2))
        m = va.prediction[1]
        predicted.append((m.q_rad, m.p1_pa - ac * m.p2_pa))
        spool.append((va.spool_estimate_m, sample.spool_position_m))
    predicted, truth = np.array(predicted), np.array(truth)
    # predicted at step k (for t(k + d)) against the truth at the end of step k + d - 1
    err = predicted[1000:-d] - truth[1000 + d - 1:-1]
    moved = truth[1000 + d - 1:-1] - truth[1000 - 1:-d - 1]
    assert np.sqrt(np.mean(err[:, 0] ** 2)) < 0.2 * np.sqrt(np.mean(moved[:, 0] ** 2))
    assert np.sqrt(np.mean(err[:, 1] ** 2)) < 0.6 * np.sqrt(np.mean(moved[:, 1] ** 2)) + 20e3
    spool = np.array(spool)[1000:]
    assert np.max(np.abs(spool[:, 0] - spool[:, 1])) < 2e-6          # 0.2 % of the stroke


def test_signals_report_the_error_at_the_sample_time(rig):
    """The law steps at t + d T; its q_d (so the recorded e = q - q_d) is the reference at t."""
    scenario = _with_valve(rig, transport_delay_periods=3)
    va = _law(scenario)
    traj = PaperTrajectory(rig.case("case1").trajectory)
    m = Measurement(0.0, 0.0, 0.0, 9.1e6, 3.0e6, 21e6)
    for k in range(5):
        va.step(k * 1e-3, m)
    assert va.signals.q_d == traj(4e-3).q


def test_a_bad_measurement_is_refused_before_it_is_predicted(rig):
    va = _law(rig)
    with pytest.raises(MeasurementError, match="not finite"):
        va.step(0.0, Measurement(math.nan, 0.0, 0.0, 9e6, 3e6, 21e6))
    va.step(0.0, Measurement(0.0, 0.0, 0.0, 9.1e6, 3.0e6, 21e6))
    with pytest.raises(MeasurementError, match="backwards"):
        va.step(-1e-3, Measurement(0.0, 0.0, 0.0, 9.1e6, 3.0e6, 21e6))


def test_reset_restores_the_first_step(rig):
    va = _law(rig)
    m = Measurement(0.001, 0.002, 0.0, 9.1e6, 3.0e6, 21e6, 1e-5)
    first = [va.step(k * 1e-3, m).u_v for k in range(20)]
    va.reset()
    assert [va.step(k * 1e-3, m).u_v for k in range(20)] == first


@pytest.mark.slow
@pytest.mark.parametrize("f_hz, zeta, delay", [(50.0, 0.7, 1), (30.0, 1.0, 2)])
def test_the_rig_law_survives_a_slower_valve_than_its_own(rig, f_hz, zeta, delay):
    """The issue's table: on main a 30 Hz valve with 2 periods of delay saturated ARCBF 61 % of
    Case 1 (RMS 1.6e-2 deg, 3 times the PID's). The valve-aware law with its lumped disturbances:
    no saturation and a small fraction of the PID's RMS."""
    truth = R(rig, spool=R(rig.spool, natural_frequency_hz=f_hz, damping_ratio=zeta,
                           transport_delay_periods=delay))
    arc = run_offline(rig, rig.case("case1"), "ARCBF", 8.0, truth=truth, record=False)
    pid = run_offline(rig, rig.case("case1"), "PID", 8.0, truth=truth, record=False)
    assert arc.saturated_fraction == 0.0 and arc.guard is None
    assert arc.metrics["rms_deg"] < pid.metrics["rms_deg"] / 3.0
    assert arc.metrics["u_power_above_20hz"] < 0.01


def test_a_repeated_sample_holds_the_command_and_changes_nothing(rig):
    """A real-time period without a fresh sample steps the law again at the same instant: it
    holds its command, and its spool model keeps one command in flight per sample (before, each
    repeat queued another, the modelled delay grew, and a busy bus saturated the rig at 0.7 s)."""
    va = _law(rig)
    m = Measurement(0.0, 0.0, 0.0, 9.1e6, 3.0e6, 21e6)
    first = va.step(0.0, m)
    va.step(0.001, m)
    queue, xi, x_c = list(va.spool.queue), list(va.xi), va.signals.x_c
    for _ in range(3):
        assert va.step(0.001, m) == va.step(0.001, m)
    assert list(va.spool.queue) == queue and va.xi == xi and va.signals.x_c == x_c
    assert len(queue) == rig.arc.valve.transport_delay_periods + 1
    assert first.u_v != 0.0
