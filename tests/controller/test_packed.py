"""The packed steps (controller/kernels.py's ``*_packed``: one backing array per class) against
the steps as they were (each class's ``_python_step`` / ``_python_update``: the kernels called
with their arrays one by one), bit for bit: the command, its types, the signals, the state
arrays and the errors with their messages, over random inputs, NaN and infinite channels,
repeated, skipped and backward instants, and resets; and the arrays stay views into the
backing through a reset and the compiled loop's rebinding of the reference."""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller import kernels
from controller.errors import ArcHilError, MeasurementError
from controller.estimation import KalmanEstimator, LinearEso
from controller.params import load_scenario
from controller.registry import CONTROLLERS
from controller.trajectory import PaperTrajectory
from controller.types import Measurement, ValveCommand
from controller.valve_aware import ValveAwareArc

pytestmark = pytest.mark.skipif(not kernels.COMPILED, reason="numba is off: the classes step "
                                "through their Python paths only (NUMBA_DISABLE_JIT)")

SCENARIOS = Path(__file__).resolve().parents[2] / "controller" / "scenarios"


@functools.cache
def _scenario(name: str):
    return load_scenario(SCENARIOS / f"{name}.toml")


def _same(a, b) -> bool:
    """Equal to the bit and of the same type (NaN equal to NaN), tuples field by field."""
    if isinstance(a, tuple):
        return (type(a) is type(b) and len(a) == len(b)
                and all(_same(x, y) for x, y in zip(a, b)))
    if isinstance(a, float):
        return type(b) is float and (a == b or (math.isnan(a) and math.isnan(b)))
    return type(a) is type(b) and a == b


def _arrays(law) -> dict[str, np.ndarray]:
    out = {}
    for name in ("_G", "_I", "_Q", "_P", "_S", "_O", "_R", "_V", "_path_x", "_path_v", "_EP", "_ES",
                 "_CP"):
        if hasattr(law, name):
            out[name] = getattr(law, name)
    if isinstance(law, ValveAwareArc):
        out["SP"], out["CF"] = law.spool._SP, law.command_filter._CF
    return out


def _same_arrays(a, b) -> bool:
    A, B = _arrays(a), _arrays(b)
    return A.keys() == B.keys() and all(np.array_equal(A[k], B[k], equal_nan=True) for k in A)


def _outcome(obj, call):
    try:
        return "ok", call()
    except (MeasurementError, ArcHilError, OverflowError) as exc:
        return type(exc), str(exc)


def _law_pair(scenario_name: str, name: str):
    """Two laws of the registry (no estimator): the first steps packed, the second as before."""
    s = _scenario(scenario_name)
    tr = PaperTrajectory(s.cases[0].trajectory)
    a, b = CONTROLLERS[name](s, tr), CONTROLLERS[name](s, tr)
    b.step = b._python_step
    return a, b


_cached_law_pair = functools.cache(_law_pair)


def _assert_same_law_step(a, b, t, m):
    got, want = _outcome(a, lambda: a.step(t, m)), _outcome(b, lambda: b.step(t, m))
    assert got[0] == want[0] and _same(got[1], want[1]) if got[0] == "ok" else got == want, (t, m)
    if got[0] == "ok":
        assert type(got[1]) is ValveCommand and type(got[1].u_v) is float
        assert type(got[1].saturated) is bool
    _assert_same_law_state(a, b, t)


def _assert_same_law_state(a, b, t):
    assert _same(a.signals, b.signals), (t, a.signals, b.signals)
    assert _same_arrays(a, b), t
    if isinstance(a, ValveAwareArc):
        assert _same(a._t_sample, b._t_sample) and _same(a._command, b._command)
        assert (a.prediction is None) == (b.prediction is None)
        if a.prediction is not None:
            assert _same(a.prediction[0], b.prediction[0])
            assert _same(tuple(a.prediction[1]), tuple(b.prediction[1]))


_finite = st.floats(-1.0, 1.0)
_odd = st.sampled_from([math.nan, math.inf, -math.inf, 1e300])


@st.composite
def _samples(draw, scenario):
    """(dt, Measurement) a law may see: mostly plausible, now and then not finite, outside the
    workspace or the pressures' range, at a repeated, skipped or earlier instant."""
    period = scenario.timing.control_period_s
    ps = scenario.supply.supply_pressure_pa
    dt = draw(st.one_of(st.sampled_from([period, period, period, 0.0, 2.5 * period, 0.4 * period,
                                         -period]), st.floats(0.0, 0.01)))
    q = draw(st.one_of(st.floats(-0.05, 0.3), _odd, st.sampled_from([-1.0, 2.0])))
    dq = draw(st.one_of(st.floats(-0.5, 0.5), _odd))
    ddq = draw(st.one_of(st.floats(-5.0, 5.0), _odd))
    p1 = draw(st.one_of(st.floats(0.0, ps), _odd, st.sampled_from([-2.0 * ps, 2.0 * ps])))
    p2 = draw(st.one_of(st.floats(0.0, ps), _odd))
    x_v = draw(st.one_of(st.just(math.nan), st.floats(-1e-3, 1e-3)))
    return dt, Measurement(q, dq, ddq, p1, p2, ps, x_v)


_SETTINGS = settings(max_examples=60, deadline=None,
                     suppress_health_check=[HealthCheck.function_scoped_fixture])


def _run_law(scenario_name, name, data):
    a, b = _cached_law_pair(scenario_name, name)
    a.reset()
    b.reset()
    s = _scenario(scenario_name)
    t = data.draw(st.sampled_from([0.0, 0.1]))
    steps = data.draw(st.lists(_samples(s), min_size=1, max_size=40))
    # a first plausible step anchors the reference (the Python path), then the packed steps
    _assert_same_law_step(a, b, t, Measurement(0.0, 0.0, 0.0, 9e6, 3e6, s.supply.supply_pressure_pa))
    for dt, m in steps:
        t += dt
        _assert_same_law_step(a, b, t, m)


@pytest.mark.parametrize("scenario_name, name", [("paper", "PID"), ("paper", "ARCBF"),
                                                 ("paper", "ARCB"), ("paper", "ARCF"),
                                                 ("rig", "PID"), ("rig", "ARCBF"), ("rig", "ARCF")])
@given(data=st.data())
@_SETTINGS
def test_the_packed_step_is_the_step_as_it_was(scenario_name, name, data):
    _run_law(scenario_name, name, data)


@pytest.mark.parametrize("scenario_name, name", [("paper", "PID"), ("paper", "ARCBF"), ("rig", "ARCBF")])
def test_the_error_contract_holds_its_messages(scenario_name, name):
    """Non-finite measurements and time going backwards: MeasurementError, the messages as before."""
    a, b = _law_pair(scenario_name, name)
    ps = _scenario(scenario_name).supply.supply_pressure_pa
    good = Measurement(0.0, 0.0, 0.0, 9e6, 3e6, ps)
    for law in (a, b):
        law.step(0.0, good)
        law.step(1e-3, good)
    for t, m in ((2e-3, good._replace(q_rad=math.nan)), (2e-3, good._replace(dq_rad_s=math.inf)),
                 (0.5e-3, good)):
        with pytest.raises(MeasurementError) as got:
            a.step(t, m)
        with pytest.raises(MeasurementError) as want:
            b.step(t, m)
        assert str(got.value) == str(want.value)
        assert ("not finite" in str(got.value)) if t == 2e-3 else ("time went backwards" in str(got.value))
    assert _same(a.step(2e-3, good), b.step(2e-3, good)) and _same(a.signals, b.signals)


@pytest.mark.parametrize("name", ["PID", "ARCBF"])
def test_a_reference_the_kernel_does_not_know_steps_packed_too(paper, name):
    """A reference sampled by Python (not the paper's sine) goes through the packed kernel
    with its sample (the valve-aware law takes its Python step)."""
    class Shifted:
        def __init__(self, inner):
            self.inner = inner

        def __call__(self, t):
            return self.inner(t + 0.25)

    tr = Shifted(PaperTrajectory(paper.cases[0].trajectory))
    a, b = CONTROLLERS[name](paper, tr), CONTROLLERS[name](paper, tr)
    b.step = b._python_step
    for k in range(30):
        m = Measurement(1e-3 * k, 0.01, 0.0, 9e6, 3e6, 21e6)
        _assert_same_law_step(a, b, k * 5e-4, m)
    assert a._python_reference


# ---------------------------------------------------------------- the estimator


@functools.cache
def _estimator_pair(cls, model: str, observer_hz: float):
    rig = _scenario("rig")
    params = dataclasses.replace(rig.estimation, acceleration_model=model,
                                 pressure_observer_hz=observer_hz)
    a, b = cls(rig, params), cls(rig, params)
    b.update = b._python_update
    laws = [CONTROLLERS["ARCBF"](rig, PaperTrajectory(rig.cases[0].trajectory)) for _ in range(2)]
    assert a.use_estimates_of(laws[0]) == b.use_estimates_of(laws[1])
    return a, b, laws


@pytest.mark.parametrize("cls", [KalmanEstimator, LinearEso])
@pytest.mark.parametrize("model", ["none", "nominal", "adaptive"])
@pytest.mark.parametrize("observer_hz", [0.0, 17.8])
@given(data=st.data())
@settings(max_examples=25, deadline=None)
def test_the_packed_update_is_the_update_as_it_was(cls, model, observer_hz, data):
    a, b, (law, law_b) = _estimator_pair(cls, model, observer_hz)
    for x in (a, b, law, law_b):
        x.reset()
    rig = _scenario("rig")
    t = 0.0
    for dt, m in data.draw(st.lists(_samples(rig), min_size=1, max_size=30)):
        t += dt
        raw = m._replace(dq_rad_s=math.nan if data.draw(st.booleans()) else m.dq_rad_s,
                         ddq_rad_s2=math.nan, ps_pa=data.draw(st.sampled_from([math.nan, 2.1e7])))
        u = data.draw(st.floats(-12.0, 12.0))
        got, want = _outcome(a, lambda: a.update(t, raw, u)), _outcome(b, lambda: b.update(t, raw, u))
        assert got[0] == want[0]
        if got[0] == "ok":
            assert _same(got[1], want[1]), (got, want)
            assert got[1].q_rad is raw.q_rad and got[1].x_v_m is raw.x_v_m   # passed through
        else:
            assert got == want
        assert _same(a.signals, b.signals)
        assert _same_arrays(a, b)
        assert np.array_equal(a.pressure_observer._OB, b.pressure_observer._OB, equal_nan=True) \
            if a.pressure_observer is not None else b.pressure_observer is None
        # the law's estimates move between samples, as the law's steps move them
        for x in (law, law_b):
            x.theta_hat = [v * (1.0 + 1e-3 * k) for k, v in enumerate(x.theta_hat)]


# ---------------------------------------------------------------- the backing arrays


def _views_of(law, B) -> bool:
    return all(np.shares_memory(v, B) for v in _arrays(law).values())


def test_the_arrays_stay_views_into_the_backing(paper, rig):
    """reset writes into the views; the compiled loop's ``law._R = ...`` too (a property)."""
    tr = PaperTrajectory(paper.cases[0].trajectory)
    for law in (CONTROLLERS["PID"](paper, tr), CONTROLLERS["ARCBF"](paper, tr),
                CONTROLLERS["ARCBF"](rig, tr)):
        assert _views_of(law, law._B)
        if isinstance(law, ValveAwareArc):
            assert np.shares_memory(law.spool._SP, law._B)
            assert np.shares_memory(law.command_filter._CF, law._B)
        law.step(0.0, Measurement(0.0, 0.0, 0.0, 9e6, 3e6, 21e6))
        law.reset()
        assert _views_of(law, law._B)
        law._R = kernels.reference_parameters(tr)
        assert np.shares_memory(law._R, law._B) and law._R[kernels.R_KIND] == kernels.R_PAPER
    est = KalmanEstimator(rig, rig.estimation)
    assert np.shares_memory(est._ES, est._EB) and np.shares_memory(est.pressure_observer._OB, est._EB)
    est.reset()
    assert np.shares_memory(est._ES, est._EB) and np.shares_memory(est.pressure_observer._OB, est._EB)
    from controller.pressure_observer import PressureObserver
    est.pressure_observer = PressureObserver(rig, 10.0)      # a new observer: a new backing
    assert np.shares_memory(est.pressure_observer._OB, est._EB) and np.shares_memory(est._EP, est._EB)


def test_the_packed_kernels_compile_nothing_in_a_loop(paper, rig):
    """Constructed laws and estimators have their packed kernels compiled (or loaded); steps
    add no signature to them or to the kernels they call."""
    tr = PaperTrajectory(paper.cases[0].trajectory)
    laws = [CONTROLLERS[n](s, tr) for s in (paper, rig) for n in ("PID", "ARCBF")]
    est = KalmanEstimator(rig, rig.estimation)
    from controller.registry import make_controller
    pair = make_controller("ARCBF", rig, tr)                 # the rig's pair, in one call
    names = ("pid_step_packed", "arc_step_packed", "valve_aware_step_packed",
             "estimator_update_packed", "estimate_then_valve_aware_step_packed", "pid_step",
             "arc_law", "valve_aware_step", "estimator_update", "check_measurement")
    before = {n: len(getattr(kernels, n).signatures) for n in names}
    assert all(before.values()), before
    m = Measurement(0.0, 0.0, 0.0, 9e6, 3e6, 21e6)
    for law in laws:
        est.reset()
        for k in range(5):
            law.step(k * 1e-3, est.update(k * 1e-3, m._replace(dq_rad_s=math.nan), 0.0))
        law.signals
    for k in range(5):
        pair.step(k * 1e-3, m._replace(dq_rad_s=math.nan, ps_pa=math.nan))
    pair.signals
    assert {n: len(getattr(kernels, n).signatures) for n in names} == before


# ---------------------------------------------------------------- the estimator and the law in one call


def _rig_variation(delay_periods: int, method: str, filter_hz: float):
    """rig.toml with another transport delay, estimator or command filter: a customer's rig
    is not quite the file's."""
    rig = _scenario("rig")
    valve = dataclasses.replace(rig.arc.valve, transport_delay_periods=delay_periods,
                                filter_frequency_hz=filter_hz)
    return dataclasses.replace(rig, arc=dataclasses.replace(rig.arc, valve=valve),
                               estimation=dataclasses.replace(rig.estimation, method=method))


@functools.cache
def _estimating_pair(name: str, delay_periods: int, method: str, filter_hz: float):
    """Two of the rig's laws behind their estimators, as :func:`controller.registry.make_controller`
    builds them: the first steps in one call, the second the estimator's update then the law's step."""
    from controller.registry import make_controller

    s = _rig_variation(delay_periods, method, filter_hz)
    tr = PaperTrajectory(s.cases[0].trajectory)
    a, b = make_controller(name, s, tr), make_controller(name, s, tr)
    calls = [0]
    one_call = a._pair_step

    def counted(*args):
        calls[0] += 1
        return one_call(*args)

    a._pair_step, b._pair_step = counted, None
    return s, a, b, calls


_PAIRS = [("ARCBF", 1, "kalman", 0.0), ("ARCF", 1, "kalman", 0.0), ("ARCB", 1, "kalman", 0.0),
          ("ARCBF", 0, "kalman", 0.0), ("ARCBF", 3, "eso", 80.0)]


def _assert_same_pair_step(a, b, t, m):
    got, want = _outcome(a, lambda: a.step(t, m)), _outcome(b, lambda: b.step(t, m))
    assert got[0] == want[0] and _same(got[1], want[1]) if got[0] == "ok" else got == want, (t, m)
    assert _same(a.estimated_measurement, b.estimated_measurement), t
    assert _same(a.estimator_signals, b.estimator_signals), t
    assert _same(a._u_prev, b._u_prev)
    assert _same_arrays(a.estimator, b.estimator)
    assert np.array_equal(a.estimator._EB, b.estimator._EB, equal_nan=True)
    _assert_same_law_state(a.controller, b.controller, t)


@pytest.mark.parametrize("name, delay_periods, method, filter_hz", _PAIRS)
@given(data=st.data())
@_SETTINGS
def test_the_estimator_and_the_law_in_one_call_are_the_two_steps(name, delay_periods, method,
                                                                 filter_hz, data):
    """:func:`controller.kernels.estimate_then_valve_aware_step_packed` behind
    EstimatingController.step against the estimator's update then the law's step: the command,
    the estimates, both signals, every state array and the errors with their messages, over
    samples a rig may send (NaN and out-of-range channels, repeated, skipped and backward
    instants)."""
    s, a, b, _calls = _estimating_pair(name, delay_periods, method, filter_hz)
    a.reset()
    b.reset()
    t = data.draw(st.sampled_from([0.0, 0.1]))
    ps = s.supply.supply_pressure_pa
    _assert_same_pair_step(a, b, t, Measurement(0.0, 0.0, 0.0, 9e6, 3e6, ps))   # anchors
    for dt, m in data.draw(st.lists(_samples(s), min_size=1, max_size=40)):
        t += dt
        m = m._replace(dq_rad_s=math.nan if data.draw(st.booleans()) else m.dq_rad_s,
                       ddq_rad_s2=math.nan, ps_pa=data.draw(st.sampled_from([math.nan, ps])))
        _assert_same_pair_step(a, b, t, m)


@pytest.mark.parametrize("name, delay_periods, method, filter_hz", _PAIRS[:1] + _PAIRS[-1:])
def test_the_one_call_pair_closes_the_loop_as_the_two_steps(name, delay_periods, method, filter_hz):
    """1.5 s of Case 1 in closed loop with the plant and the sensors: the same commands and
    signals every period, bit for bit, one call or two."""
    from hil.loops.offline import InProcessLink
    from plant_emulator.plant import HydraulicArmPlant
    from plant_emulator.sensors import SensorModel

    s, a, b, calls = _estimating_pair(name, delay_periods, method, filter_hz)
    before = calls[0]
    runs = []
    for controller in (a, b):
        controller.reset()
        link = InProcessLink(HydraulicArmPlant(s), SensorModel(s.sensors), s.timing.control_period_s,
                             s.timing.plant_substeps)
        rows = []
        for _ in range(1500):
            sample = link.read()
            command = controller.step(sample.t_s, sample.measurement)
            rows.append((command, controller.signals, controller.estimated_measurement))
            link.write(command)
        runs.append(rows)
    assert all(_same(x, y) for x, y in zip(*runs))
    assert calls[0] - before == 1499                # every period but the first, which anchors
    assert max(abs(r[1].e1) for r in runs[0][500:]) < 0.01      # it tracked: a loop, not a freeze


def test_only_the_rig_pair_steps_in_one_call(rig):
    """The PID behind the estimator, a law with no estimator and an estimator replaced by a
    wrapper step one after the other; putting the estimator back steps in one call again."""
    from controller.estimation import EstimatingController
    from controller.registry import make_controller

    tr = PaperTrajectory(rig.cases[0].trajectory)
    assert make_controller("PID", rig, tr)._pair_step is None
    pair = make_controller("ARCBF", rig, tr)
    assert isinstance(pair, EstimatingController) and pair._pair_step is not None
    estimator = pair.estimator

    class Timed:
        def __init__(self, inner):
            self.inner, self.calls = inner, 0

        def update(self, t, m, u):
            self.calls += 1
            return self.inner.update(t, m, u)

    pair.estimator = timed = Timed(estimator)
    assert pair._pair_step is None
    for k in range(3):
        pair.step(k * 1e-3, Measurement(0.0, 0.0, 0.0, 9e6, 3e6, 21e6))
    assert timed.calls == 3
    pair.estimator = estimator
    assert pair._pair_step is not None
    unpaired = EstimatingController(KalmanEstimator(rig, rig.estimation), pair.controller)
    assert unpaired._pair_step is None          # the estimator takes no estimates from this law


@pytest.mark.parametrize("name, delay_periods, method, filter_hz", _PAIRS[:1] + _PAIRS[-1:])
def test_the_one_call_pair_refuses_as_the_two_steps(name, delay_periods, method, filter_hz):
    """What the estimator passes and the law refuses (the arm walking out of its workspace),
    a repeated instant (the command in force) and a backward one: the same outcome, message
    and all, one call or two."""
    s, a, b, _calls = _estimating_pair(name, delay_periods, method, filter_hz)
    q_max = s.arm.q_max_rad
    ps = s.supply.supply_pressure_pa
    for controller in (a, b):
        controller.reset()
    t = 0.0
    for k in range(30):
        t = k * s.timing.control_period_s
        m = Measurement(q_max - 0.002 + k * 1e-4, 0.1, 0.0, 9e6, 3e6, ps)
        _assert_same_pair_step(a, b, t, m)
        _assert_same_pair_step(a, b, t, m)                     # the same instant again
    assert _outcome(a, lambda: a.step(t, m))[0] is MeasurementError     # it did walk out
    _assert_same_pair_step(a, b, t - 0.5 * s.timing.control_period_s, m)
