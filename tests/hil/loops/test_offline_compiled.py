"""Tests for hil/loops/compiled.py: the compiled offline loop gives the Python loop's run to the
last digit (metrics, clamps, saturated share, the guard's trip, the residual monitor's alarm and,
recording on, every column of every row), its watches step as the Python classes do, and a run
it cannot do goes to the Python loop."""

from __future__ import annotations

import dataclasses
import math
import random

import numpy as np
import pytest

from controller.errors import ConfigError, MeasurementError
from controller.jit import COMPILED
from controller.motion import Hold
from controller.registry import make_controller
from controller.trajectory import start_from
from controller.types import Measurement
from hil.loops import compiled as cl
from hil.loops.guard import ControllerGuardTrip, ControllerWatch, GuardParams, guarded
from hil.loops.inprocess import InProcessLink
from hil.loops.lockstep import run_lockstep
from hil.loops.motion_files import case_reference
from hil.loops.offline import run_offline
from hil.loops.recording import COLUMNS, TrackingRecorder
from hil.loops.residuals import ResidualMonitor, monitored
from plant_emulator.plant import HydraulicArmPlant
from plant_emulator.sensors import SensorModel

pytestmark = pytest.mark.skipif(not COMPILED, reason="NUMBA_DISABLE_JIT: the compiled loop is off")


def _same(a, b) -> None:
    assert a.metrics.keys() == b.metrics.keys()
    for k, v in a.metrics.items():
        w = b.metrics[k]
        assert v == w or (math.isnan(v) and math.isnan(w)), k
    assert a.pressure_clamps == b.pressure_clamps
    assert a.saturated_fraction == b.saturated_fraction
    assert a.guard == b.guard
    assert a.residual == b.residual
    assert (a.recording is None) == (b.recording is None)
    if a.recording is not None:                 # every column of every row, NaN equal to NaN
        x, y = a.recording.data, b.recording.data
        assert x.shape == y.shape == (len(x), len(COLUMNS)) and x.dtype == y.dtype == np.float64
        for name in COLUMNS:
            np.testing.assert_array_equal(b.recording[name], a.recording[name], err_msg=name)
        assert np.array_equal(x.view(np.uint64), y.view(np.uint64))     # and the bits (-0.0, NaN's)


def _both(scenario, case, controller, seconds, record=False, **kw):
    python = run_offline(scenario, case, controller, seconds, record=record, loop="python", **kw)
    fast = run_offline(scenario, case, controller, seconds, record=record, loop="compiled", **kw)
    return python, fast


#: Each equality test with the recording off (what campaigns run) and on (the study's figures).
recorded = pytest.mark.parametrize("record", [False, True], ids=["metrics", "recording"])


@recorded
@pytest.mark.parametrize("controller", ["ARCBF", "ARCF", "ARCB", "PID"])
@pytest.mark.parametrize("case", ["case1", "case2"])
def test_the_compiled_loop_gives_the_python_loops_metrics_exactly(paper, controller, case, record):
    python, fast = _both(paper, paper.case(case), controller, 0.3, record, residuals="watch")
    _same(python, fast)


@recorded
@pytest.mark.parametrize("mode", ["backlash", "deadzone"])
def test_exactly_the_same_with_a_truth_apart_from_the_design_and_a_displaced_start(paper, mode, record):
    """A campaign's run: the truth's valve, mass, supply and friction drawn apart from the
    controller's model, the arm started off the trajectory (the blended reference)."""
    design = paper.with_valve(4e-5, mode)
    truth = dataclasses.replace(
        design, arm=dataclasses.replace(design.arm, mass_kg=1.15 * design.arm.mass_kg),
        supply=dataclasses.replace(design.supply, supply_pressure_pa=0.93 * design.supply.supply_pressure_pa),
        truth=dataclasses.replace(design.truth, bulk_modulus_pa=1.6e9, leakage_m3_per_s_pa=4e-12))
    displaced = dataclasses.replace(design, initial=dataclasses.replace(design.initial, q_rad=0.01))
    for controller in ("ARCBF", "PID"):
        _same(*_both(displaced, displaced.case("case1"), controller, 0.3, record, truth=truth,
                     residuals="watch"))


@recorded
def test_the_guards_trip_and_the_monitors_alarm_are_the_python_loops(paper, record):
    """A truth the model cannot explain (twice the mass, a third of the supply): the residual
    monitor alarms and the guard trips (saturation) within the run, at the same instant, for
    the same reason, with the same message."""
    truth = dataclasses.replace(paper, arm=dataclasses.replace(paper.arm, mass_kg=2.0 * paper.arm.mass_kg),
                                supply=dataclasses.replace(paper.supply,
                                                           supply_pressure_pa=0.35 * paper.supply.supply_pressure_pa))
    python, fast = _both(paper, paper.case("case2"), "ARCBF", 0.4, record, truth=truth, residuals="watch")
    assert python.guard is not None and python.residual is not None
    _same(python, fast)


def test_the_fault_policy_raises_the_python_loops_trip(paper):
    """The study's guard policy: the same ControllerGuardTrip, the same message."""
    truth = dataclasses.replace(paper, supply=dataclasses.replace(
        paper.supply, supply_pressure_pa=0.35 * paper.supply.supply_pressure_pa))
    messages = []
    for loop in ("python", "compiled"):
        with pytest.raises(ControllerGuardTrip) as err:
            run_offline(paper, paper.case("case2"), "ARCBF", 0.4, record=False, loop=loop, truth=truth,
                        fallback="fault")
        messages.append(str(err.value))
    assert messages[0] == messages[1]


@pytest.mark.parametrize("factor,controller", [(3.0, "ARCBF"), (6.0, "ARCBF"), (3.0, "PID")])
def test_a_run_the_law_refuses_raises_what_the_python_loop_raises(paper, factor, controller):
    """A truth three times as heavy falls out of the workspace within the run, six times as
    heavy needs a P1 beyond the physical range at the first sample: the law's MeasurementError,
    the same message, from either loop."""
    truth = dataclasses.replace(paper, arm=dataclasses.replace(paper.arm, mass_kg=factor * paper.arm.mass_kg))
    messages = []
    for loop in ("python", "compiled"):
        try:
            run_offline(paper, paper.case("case1"), controller, 1.0, record=False, loop=loop, truth=truth)
        except MeasurementError as exc:
            messages.append(str(exc))
        else:
            messages.append(None)
    assert messages[0] == messages[1]
    assert controller == "PID" or messages[0] is not None


def test_a_long_runs_recording_is_one_array_allocated_once(paper):
    """20 s at 2 kHz recorded by the compiled loop: the Recording holds the one (periods,
    columns) float64 array the kernel filled (12.8 MB), no copy of it and no list of rows."""
    n = int(round(20.0 / paper.timing.control_period_s)) + 1
    rec = run_offline(paper, paper.case("case1"), "ARCBF", 20.0, loop="compiled").recording
    data = rec.data
    assert data.shape == (n, len(COLUMNS)) and data.dtype == np.float64 and data.nbytes == n * len(COLUMNS) * 8
    assert data.flags.c_contiguous and data.flags.owndata and np.isfinite(rec["t_s"]).all()
    assert rec["t_s"][-1] == (n - 1) * paper.timing.control_period_s


def test_runs_the_compiled_loop_cannot_do_go_to_the_python_loop(paper, rig):
    """An estimator not compiled (Levant's), a guard that hands over, a motion reference, with a
    recording or without: ``auto`` runs the Python loop, ``compiled`` says why not."""
    levant = dataclasses.replace(rig, estimation=dataclasses.replace(rig.estimation, method="levant"))
    with pytest.raises(ConfigError, match="compiled loop cannot run this: the estimator is 'levant'"):
        run_offline(levant, levant.case("case1"), "ARCBF", 0.02, record=False, loop="compiled")
    with pytest.raises(ConfigError, match="a fallback takes over"):
        run_offline(rig, rig.case("case1"), "ARCBF", 0.02, record=False, loop="compiled", fallback="pid")
    hold = Hold()
    with pytest.raises(ConfigError, match="not the paper's sine"):
        run_offline(paper, paper.case("case1"), "ARCBF", 0.02, record=True, loop="compiled", trajectory=hold)
    for record in (False, True):
        auto = run_offline(levant, levant.case("case1"), "PID", 0.05, record=record)
        python = run_offline(levant, levant.case("case1"), "PID", 0.05, record=record, loop="python")
        _same(auto, python)
    with pytest.raises(ConfigError, match="loop"):
        run_offline(paper, paper.case("case1"), "ARCBF", 0.02, loop="fast")


# ------------------------------------------------------------------ the rig: estimator, spool, sensors


def _slower_valve(rig):
    """A truth valve slower and later than the law's design (25 Hz against 50, two periods of
    delay against one, half the stroke rate)."""
    return dataclasses.replace(rig, spool=dataclasses.replace(rig.spool, natural_frequency_hz=25.0,
                                                              transport_delay_periods=2,
                                                              max_rate_m_s=0.077))


def _noisier_sensors(rig):
    """The rig's transducers with a noisy encoder latched at its own 0.25 ms, a gyro (bias,
    latency, noise, a step) and an accelerometer on the arm, another seed."""
    s = rig.sensors
    return dataclasses.replace(rig, sensors=dataclasses.replace(
        s, seed=7, channels=("q", "dq", "ddq", "p1", "p2", "ps"), angle_noise_rad=2e-6,
        rate_noise_rad_s=1e-4, rate_step_rad_s=1e-5, accel_noise_rad_s2=1e-3, accel_step_rad_s2=1e-4,
        encoder=dataclasses.replace(s.encoder, sample_period_s=2.5e-4, latency_s=3e-4),
        gyro=dataclasses.replace(s.gyro, bias_sigma_rad_s=1e-4, latency_s=2e-4)))


@recorded
@pytest.mark.parametrize("controller", ["ARCBF", "ARCF", "ARCB", "PID"])
def test_the_rig_runs_compiled_to_the_last_digit(rig, controller, record):
    """rig.toml as it ships: the Kalman filter and its pressure observer in front of the
    valve-aware law (or the PID), the spool and its delay, the encoder's latency, the
    transducers' lag, calibration, noise and steps; the same metrics, clamps and saturated share
    (and recording) as the Python loop, bit for bit."""
    _same(*_both(rig, rig.case("case1"), controller, 0.5, record, residuals="watch"))


@pytest.mark.parametrize("variation", ["slower_valve", "delay_only_valve", "unlimited_rate", "noisier_sensors",
                                       "eso", "adaptive_model", "case2_displaced", "static_law",
                                       "ideal_sensors_spool"])
@pytest.mark.parametrize("controller", ["ARCBF", "PID"])
@recorded
def test_variations_of_the_rig_no_other_test_names(rig, variation, controller, record):
    """A slower, later valve than designed for; a valve with the delay only (no spool dynamics,
    no spool report) and one with no rate limit and no delay; every sensor channel with latency,
    bias, noise and steps; the ESO; the estimator's model on the law's theta_hat (adaptive);
    Case 2 from a displaced start with a truth apart (mass, supply); the paper's static law
    behind the estimator; the ideal sensors on a plant with a spool: the same run."""
    scenario, truth, case = rig, None, "case1"
    if variation == "slower_valve":
        truth = _slower_valve(rig)
    elif variation == "delay_only_valve":            # no spool dynamics (none reported), 2 periods late
        truth = dataclasses.replace(rig, spool=dataclasses.replace(rig.spool, enabled=False,
                                                                   transport_delay_periods=2))
    elif variation == "unlimited_rate":               # no stroke-rate limit, no delay
        truth = dataclasses.replace(rig, spool=dataclasses.replace(rig.spool, max_rate_m_s=0.0,
                                                                   transport_delay_periods=0))
    elif variation == "noisier_sensors":
        scenario = _noisier_sensors(rig)
    elif variation == "eso":
        scenario = dataclasses.replace(rig, estimation=dataclasses.replace(rig.estimation, method="eso"))
    elif variation == "adaptive_model":              # the estimator's eq. (5) with the law's theta_hat
        scenario = dataclasses.replace(rig, estimation=dataclasses.replace(rig.estimation,
                                                                           acceleration_model="adaptive"))
    elif variation == "case2_displaced":
        scenario = dataclasses.replace(rig, initial=dataclasses.replace(rig.initial, q_rad=0.01))
        truth = dataclasses.replace(scenario, arm=dataclasses.replace(scenario.arm, mass_kg=1.1 * rig.arm.mass_kg),
                                    supply=dataclasses.replace(scenario.supply, supply_pressure_pa=0.95
                                                               * rig.supply.supply_pressure_pa))
        case = "case2"
    elif variation == "static_law":
        scenario = dataclasses.replace(rig, arc=dataclasses.replace(
            rig.arc, valve=dataclasses.replace(rig.arc.valve, model="static")))
    else:
        from controller.params import SensorParams

        scenario = dataclasses.replace(rig, sensors=SensorParams(seed=3))
    _same(*_both(scenario, scenario.case(case), controller, 0.4, record, truth=truth, residuals="watch"))


def _eq(a, b) -> bool:
    """Equal values, NaN equal to NaN, tuples (signals, measurements) field by field."""
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_eq(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return a == b


def _built(scenario, case, controller, *, fallback="watch", residuals="watch"):
    """The controller stack and the link as run_offline builds them (for a look inside)."""
    trajectory = case_reference(scenario.case(case), scenario)
    stack = monitored(guarded(make_controller(controller, scenario, trajectory), scenario, fallback),
                      scenario, residuals)
    plant = HydraulicArmPlant(scenario)
    link = InProcessLink(plant, SensorModel(scenario.sensors), scenario.timing.control_period_s,
                         scenario.timing.plant_substeps)
    return stack, link


@pytest.mark.parametrize("controller", ["ARCBF", "PID"])
def test_the_rig_leaves_every_state_where_the_python_loop_does(rig, controller):
    """Every period's (t, e, u, saturated, x_v) and, after the run, the plant (state, spool, delay
    queue, sub-step history, clamps), the sensor model (its lag and its random stream: the same
    state, the next draw the same), the estimator's and the law's arrays: the same numbers."""
    n = 400
    py_stack, py_link = _built(_noisier_sensors(rig), "case1", controller)
    recorder = TrackingRecorder()
    run_lockstep(py_stack, py_link, n, recorder)
    c_stack, c_link = _built(_noisier_sensors(rig), "case1", controller)
    arrays = cl.run(c_stack, c_link, n, _noisier_sensors(rig))
    assert np.array_equal(arrays.t_s, recorder["t_s"])
    assert np.array_equal(arrays.e_rad, recorder.tracking_error_rad())
    assert np.array_equal(arrays.u_v, recorder["u_v"])
    assert np.array_equal(arrays.saturated, recorder["saturated"])
    assert np.array_equal(arrays.spool_position_m, recorder["spool_position_m"])
    a, b = py_link.plant, c_link.plant
    assert a.state == b.state and a.t == b.t and a.u == b.u and a.applied_u_v == b.applied_u_v
    assert a.spool_state == b.spool_state and list(a._pending) == list(b._pending)
    assert list(a.history) == list(b.history) and a.history_count == b.history_count
    assert a.counters == b.counters
    sa, sb = py_link.sensors, c_link.sensors
    assert (sa._lag_seen, sa._lag_prev, sa._lag_y, sa._lag_dt) == (sb._lag_seen, sb._lag_prev, sb._lag_y, sb._lag_dt)
    assert sa._rng.getstate() == sb._rng.getstate() and sa.history_gaps == sb.history_gaps
    assert _eq(sa.measure(a), sb.measure(b))             # the next sample: the same draws
    ea, eb = py_stack.inner.primary if controller != "PID" else py_stack.inner, (
        c_stack.inner.primary if controller != "PID" else c_stack.inner)
    assert np.array_equal(ea.estimator._ES, eb.estimator._ES)
    assert _eq(ea.estimator.signals, eb.estimator.signals)
    assert ea._u_prev == eb._u_prev and _eq(ea.estimated_measurement, eb.estimated_measurement)
    la, lb = ea.controller, eb.controller
    assert _eq(la.signals, lb.signals)
    if controller == "PID":
        assert np.array_equal(la._I, lb._I)
    else:
        for name in ("_S", "_O", "_V", "_path_x", "_path_v"):
            assert np.array_equal(getattr(la, name), getattr(lb, name), equal_nan=True), name
        assert np.array_equal(la.spool._SP, lb.spool._SP) and np.array_equal(la.command_filter._CF,
                                                                              lb.command_filter._CF)
        assert la._t_sample == lb._t_sample and la._command == lb._command
        assert _eq(la.prediction, lb.prediction)
    assert py_stack._u_prev == c_stack._u_prev


@recorded
def test_the_rigs_guard_trip_and_monitor_alarm_are_the_python_loops(rig, record):
    """A truth the rig's model cannot explain (1.5 times the mass, half the supply): the guard's
    trip (saturation) and the residual monitor's alarm (the flow balance) at the same instant
    with the same message (and the same recording through and after them); with the fault
    policy the same ControllerGuardTrip."""
    truth = dataclasses.replace(rig, arm=dataclasses.replace(rig.arm, mass_kg=1.5 * rig.arm.mass_kg),
                                supply=dataclasses.replace(rig.supply,
                                                           supply_pressure_pa=0.5 * rig.supply.supply_pressure_pa))
    python, fast = _both(rig, rig.case("case2"), "ARCBF", 1.0, record, truth=truth, residuals="watch")
    assert python.guard is not None and python.residual is not None
    _same(python, fast)
    messages = []
    for loop in ("python", "compiled"):
        with pytest.raises(ControllerGuardTrip) as err:
            run_offline(rig, rig.case("case2"), "ARCBF", 1.0, record=record, loop=loop, truth=truth,
                        fallback="fault")
        messages.append(str(err.value))
    assert messages[0] == messages[1]


def _refusal(scenario, controller, seconds, truth=None):
    out = []
    for loop in ("python", "compiled"):
        try:
            run_offline(scenario, scenario.case("case1"), controller, seconds, record=False, loop=loop,
                        truth=truth, residuals="watch")
        except (MeasurementError, ControllerGuardTrip) as exc:
            out.append((type(exc).__name__, str(exc)))
        else:
            out.append(None)
    return out


@pytest.mark.parametrize("controller", ["ARCBF", "PID"])
def test_the_estimators_refusals_are_the_python_loops(rig, controller):
    """The estimator's own checks: a P1 beyond the physical range at the first sample (an arm six
    times as heavy), a jump of q beyond what the valve's flow allows (a 12-bit encoder's count,
    1.5 mrad in a period, against the estimator's 20-bit design), the law's workspace (three
    times as heavy): the same MeasurementError, the same message, at the same step, from either
    loop."""
    heavy = dataclasses.replace(rig, arm=dataclasses.replace(rig.arm, mass_kg=6.0 * rig.arm.mass_kg))
    first = _refusal(rig, controller, 0.3, truth=heavy)
    assert first[0] == first[1] and "estimator kalman: P1" in first[0][1]
    coarse = dataclasses.replace(
        rig, sensors=dataclasses.replace(rig.sensors, encoder=dataclasses.replace(rig.sensors.encoder,
                                                                                  resolution_bits=12)),
        estimation=dataclasses.replace(rig.estimation, rate_margin=1.0))
    jump = _refusal(coarse, controller, 2.0)
    assert jump[0] == jump[1] and "estimator kalman: q jumped" in jump[0][1]
    falls = _refusal(rig, controller, 3.0,
                     truth=dataclasses.replace(rig, arm=dataclasses.replace(rig.arm, mass_kg=3.0 * rig.arm.mass_kg)))
    assert falls[0] == falls[1]


def test_a_refused_run_leaves_the_states_where_the_python_loop_does(rig):
    """The estimator's jump check refusing a 12-bit encoder's count mid-run: the same message,
    and the plant, the sensors' random stream (drawn up to the refused sample only), the
    estimator and the law where the Python loop leaves them."""
    coarse = dataclasses.replace(
        rig, sensors=dataclasses.replace(rig.sensors, encoder=dataclasses.replace(rig.sensors.encoder,
                                                                                  resolution_bits=12)),
        estimation=dataclasses.replace(rig.estimation, rate_margin=1.0))
    n = 3000
    py_stack, py_link = _built(coarse, "case1", "ARCBF")
    with pytest.raises(MeasurementError) as py_err:
        run_lockstep(py_stack, py_link, n, TrackingRecorder())
    c_stack, c_link = _built(coarse, "case1", "ARCBF")
    with pytest.raises(MeasurementError) as c_err:
        cl.run(c_stack, c_link, n, coarse)
    assert str(py_err.value) == str(c_err.value) and "q jumped" in str(c_err.value)
    a, b = py_link.plant, c_link.plant
    assert a.state == b.state and a.t == b.t and list(a.history) == list(b.history)
    assert py_link.sensors._rng.getstate() == c_link.sensors._rng.getstate()
    ea, eb = py_stack.inner.primary, c_stack.inner.primary
    assert np.array_equal(ea.estimator._ES, eb.estimator._ES)
    assert np.array_equal(ea.controller._S, eb.controller._S)
    assert ea._u_prev == eb._u_prev and py_stack._u_prev == c_stack._u_prev


@pytest.mark.parametrize("channel", ["dq", "p1", "p2", "ps"])
def test_a_sample_python_cannot_round_stops_both_loops_at_its_channel(rig, channel):
    """A value Python's round refuses in one channel (an infinite gyro bias, an infinite offset
    of one transducer; every channel noisy and stepped): the same error from either loop, and
    the sensors' random stream drawn up to that channel's draw, no further (each channel's own
    refusal), the plant untouched."""
    scenario = _noisier_sensors(rig)
    errors, links = [], []
    for loop in ("python", "compiled"):
        stack, link = _built(scenario, "case1", "ARCBF")
        sensors = link.sensors
        if channel == "dq":
            sensors.gyro_bias_rad_s = math.inf
        else:
            offsets = list(sensors.pressure_offsets_pa)
            offsets[("p1", "p2", "ps").index(channel)] = math.inf
            sensors.pressure_offsets_pa = tuple(offsets)
        with pytest.raises((ValueError, OverflowError)) as err:
            if loop == "python":
                run_lockstep(stack, link, 50, TrackingRecorder())
            else:
                cl.run(stack, link, 50, scenario)
        errors.append((type(err.value), str(err.value)))
        links.append(link)
    assert errors[0] == errors[1]
    a, b = links
    assert a.sensors._rng.getstate() == b.sensors._rng.getstate()
    reference = random.Random(scenario.sensors.seed)
    for _ in range(("q", "dq", "ddq", "p1", "p2", "ps").index(channel) + 1):
        reference.gauss(0.0, 1.0)
    assert a.sensors._rng.getstate() == reference.getstate()
    assert a.plant.state == b.plant.state and a.plant.t == b.plant.t == 0.0


@pytest.mark.parametrize("pending", [False, True])
def test_the_noise_is_random_gauss_bit_for_bit(pending):
    """gauss_draws on the stream's own uniforms against rng.gauss itself: 200,001 draws of three
    channels' sigmas, with and without a normal cached, the same numbers and the same state after
    (the next draw the same too)."""
    from plant_emulator.sensors import SensorModel
    from controller.params import SensorParams

    sensors = SensorModel(SensorParams(seed=11, pressure_noise_pa=6.7e3, angle_noise_rad=2e-6))
    reference = random.Random(11)
    sensors._rng = random.Random(11)
    if pending:
        reference.gauss(0.0, 1.0)
        sensors._rng.gauss(0.0, 1.0)
    n = 66667
    D, _state, columns = cl._draw_noise(sensors, n)
    sigmas = [sigma for _ch, sigma in columns]
    expected = np.array([reference.gauss(0.0, sigma) for _ in range(n) for sigma in sigmas]).reshape(n, -1)
    got = D[:, [ch for ch, _sigma in columns]]
    assert np.array_equal(got, expected) and (np.signbit(got) == np.signbit(expected)).all()
    assert sensors._rng.getstate() == reference.getstate()
    assert sensors._rng.gauss(0.0, 1.0) == reference.gauss(0.0, 1.0)


def test_a_sensor_value_python_cannot_round_raises_what_python_raises():
    """round(value / step) * step as the kernel computes it: Python's round for halves, signs,
    neighbours of halves and large values; NaN and infinity refused (Python's round raises)."""
    rng = random.Random(5)
    values = [0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 0.49999999999999994, -0.49999999999999994, 1e16 + 1.0,
              -0.3, 0.0, -0.0, 4503599627370497.0]
    values += [rng.uniform(-1e3, 1e3) for _ in range(2000)] + [rng.randrange(-100, 100) + 0.5 for _ in range(200)]
    for step in (1.0, 40e3, 2 * math.pi / 2 ** 20, 1e-5):
        for v in values:
            x = v * step
            got, ok = cl._round_to(x, step)
            want = round(x / step) * step
            assert ok and got == want and math.copysign(1.0, got) == math.copysign(1.0, want), (x, step)
    for bad in (math.nan, math.inf, -math.inf):
        assert not cl._round_to(bad, 1.0)[1]


# ------------------------------------------------------------------ the watches, one step at a time


@pytest.mark.parametrize("seed", range(4))
def test_the_guards_watch_steps_as_controller_watch(seed):
    """Random commands (steps, rails, oscillations) and estimates wandering to their bounds: the
    kernel's trip is ControllerWatch's, at the same step, with the same values."""
    rng = random.Random(seed)
    period = 5e-4
    params = GuardParams(pinned_s=0.05, saturated_share=rng.choice([0.3, 0.9]))
    watch = ControllerWatch(period, 10.0, params, band_allowance_v=rng.choice([0.0, 0.4]))
    bounds = [(0, 0.0, 1.0, 0.5), (7, -2.0, 2.0, 0.0)]
    W = np.zeros(cl.W_COUNT)
    W[cl.W_ON], W[cl.W_A], W[cl.W_A_MEAN] = 1.0, watch._a, watch._a_mean
    W[cl.W_B0], W[cl.W_B1], W[cl.W_B2] = watch._b
    W[cl.W_A1], W[cl.W_A2], W[cl.W_LIMIT] = watch._a1, watch._a2, watch.band_limit_v
    W[cl.W_WINDOW], W[cl.W_SAT], W[cl.W_PINNED_S], W[cl.W_N] = params.window_s, params.saturated_share, 0.05, 2
    WS = np.zeros(cl.WS_COUNT)
    WS[cl.WS_FIRST] = 1.0
    E = np.zeros((2, cl.E_COUNT))
    for row, (i, lo, hi, _s) in enumerate(bounds):
        E[row, cl.E_INDEX], E[row, cl.E_LO], E[row, cl.E_HI], E[row, cl.E_SINCE] = i, lo, hi, math.nan
    C = np.zeros(int(params.window_s / period) + 4)
    from controller import kernels as ck
    S = np.zeros(ck.S_COUNT)
    theta, d2 = 0.5, 0.0
    u = 0.0
    for k in range(3000):
        t = k * period
        phase = (k // 400) % 4
        if phase == 0:
            u = rng.uniform(-1.0, 1.0)
        elif phase == 1:
            u = 10.0 if rng.random() < 0.5 else u
        elif phase == 2:
            u = 3.0 * math.sin(2 * math.pi * 40.0 * t) + rng.gauss(0.0, 0.1)
        else:
            u = 0.0
        saturated = abs(u) >= 10.0
        theta = min(1.0, max(0.0, theta + rng.gauss(0.0, 0.05)))
        d2 = min(2.0, max(-2.0, d2 + rng.gauss(0.0, 0.2)))
        S[ck.S_TH], S[ck.S_D2N] = theta, d2
        estimates = ((theta, 0.0, 1.0, 0.5), (d2, -2.0, 2.0, 0.0))
        expected = watch.update(t, u, saturated, estimates)
        got = cl.watch_update(t, u, saturated, W, WS, E, C, S)
        assert WS[cl.WS_UMEAN] == watch.u_mean_v and WS[cl.WS_SHARE] == watch.saturated_share
        assert WS[cl.WS_MS] == watch.band_ms and int(WS[cl.WS_LEN]) == len(watch._crossings)
        reasons = {cl.TRIP_NONE: None, cl.TRIP_SATURATION: "saturation", cl.TRIP_LIMIT_CYCLE: "limit_cycle",
                   cl.TRIP_PINNED: "adaptation_pinned"}
        assert reasons[got] == (expected[0] if expected else None), k


@pytest.mark.parametrize("seed", range(3))
def test_the_residual_monitor_steps_as_residual_monitor(paper, seed):
    """A sampled arm with noise, NaN channels, a repeated sample, a gap that restarts the windows
    and a swapped pair of pressures: the kernel's first alarm is ResidualMonitor's, at the same
    step, and its window sums are the same numbers."""
    rng = random.Random(seed)
    monitor = ResidualMonitor(paper)
    from hil.loops.residuals import MonitoredController

    class _Inner:
        def reset(self):
            pass

    wrapper = MonitoredController(_Inner(), paper, "watch")
    wrapper.monitor = monitor
    M, PD, MS, H, WB = cl._monitor_arrays(wrapper, paper)
    period = paper.timing.control_period_s
    t = 0.0
    q, p1, p2 = 0.1, 9.0e6, 3.0e6
    swap_at = rng.randrange(600, 900)
    first = None
    for k in range(1200):
        t += period * (25 if k == 300 else 1)
        q += 1e-5 * math.sin(k / 50.0)
        p1 += rng.gauss(0.0, 2e4)
        p2 += rng.gauss(0.0, 2e4)
        a, b = (p2, p1) if k >= swap_at else (p1, p2)
        if k == 100:
            a = math.nan
        u = rng.uniform(-0.5, 0.5)
        tk = t - period if k == 200 else t              # a repeated instant
        expected = monitor.update(tk, Measurement(q, math.nan, math.nan, a, b, math.nan), u)
        got = cl.monitor_update(tk, q, a, b, math.nan, u, M, PD, MS, H, WB) if first is None else 0
        assert MS[cl.MS_FLOW] == monitor._flow_sum and MS[cl.MS_ABS] == monitor._abs_flow_sum
        if expected is not None and first is None:
            first = expected[0]
            assert got == (cl.ALARM_FORCE if first == "model_residual" else cl.ALARM_FLOW), k
            break
        assert got == cl.ALARM_NONE, k
    assert first is not None


def test_the_compiled_high_pass_is_the_plain_float_loop():
    """The chatter metric's two biquads (hil.loops.metrics._highpass_energy, compiled) against
    the same loop in plain floats: the same energy and the same carried state, bit for bit."""
    from hil.loops.metrics import _highpass_energy, butterworth_highpass_sections

    def plain(u, sections, state):
        (b0, b1, b2), (a1, a2) = sections[0]
        (c0, c1, c2), (d1, d2) = sections[1]
        (z1, z2), (w1, w2) = state
        energy = 0.0
        for x in u:
            y = b0 * x + z1
            z1 = b1 * x - a1 * y + z2
            z2 = b2 * x - a2 * y
            v = c0 * y + w1
            w1 = c1 * y - d1 * v + w2
            w2 = c2 * y - d2 * v
            energy += v * v
        state[0][0], state[0][1], state[1][0], state[1][1] = z1, z2, w1, w2
        return energy

    rng = np.random.default_rng(3)
    sections = butterworth_highpass_sections(20.0, 5e-4)
    for n in (1, 7, 4001):
        u = rng.normal(size=n) * 3.0
        s1, s2 = [[0.1, -0.2], [0.3, 0.05]], [[0.1, -0.2], [0.3, 0.05]]
        assert _highpass_energy(u, sections, s1) == plain(u.tolist(), sections, s2)
        assert s1 == s2
