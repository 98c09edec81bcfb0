"""The compiled ARC law (controller/kernels.py) against its readable reference
(tests/controller/reference_arc.py), bit for bit: every controller, both valve modes, both
shipped scenarios, and the edges (projection at the bounds, the band, NaN channels)."""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller import kernels
from controller.arc import AdaptiveRobustController
from controller.errors import MeasurementError
from controller.params import load_scenario
from controller.pressure_observer import ChamberModel
from controller.registry import CONTROLLERS
from controller.params import TrajectoryParams
from controller.trajectory import BlendedStart, PaperTrajectory, smoothstep7
from controller.types import Measurement
from controller.valve_aware import ValveAwareArc
from controller.valve import CommandFilter, SpoolObserver, spool_command
from tests.controller.reference_arc import (
    ReferenceArc,
    ReferenceChamberModel,
    ReferenceBlendedStart,
    ReferenceCommandFilter,
    ReferencePaperTrajectory,
    ReferencePid,
    ReferencePressureObserver,
    ReferenceSpoolObserver,
    ReferenceValveAwareArc,
    reference_smoothstep7,
    reference_spool_command,
)

SCENARIOS = Path(__file__).resolve().parents[2] / "controller" / "scenarios"
R = dataclasses.replace


@functools.cache
def _scenario(name: str):
    return load_scenario(SCENARIOS / f"{name}.toml")


def _pair(scenario, name: str, eps_m: float | None = None, mode: str | None = None):
    """The production law ``name`` (unwrapped: no estimator) and its reference, same inputs."""
    s = scenario if eps_m is None else scenario.with_valve(eps_m, mode)
    tr = PaperTrajectory(s.cases[0].trajectory)
    law = CONTROLLERS[name](s, tr)            # the registry's law, without an estimator
    tr = ReferencePaperTrajectory(s.cases[0].trajectory)
    valve = s.valve
    eps = valve.eps_m if name != "ARCF" else 0.0
    kwargs = dict(arm=s.arm, cylinder=s.cylinder, supply=s.supply, friction=s.friction,
                  valve=valve, gains=s.arc, trajectory=tr, controller_eps_m=eps,
                  controller_valve_mode=valve.mode, friction_compensation=name != "ARCB",
                  name=name, start_blend_s=s.start.blend_s)
    if isinstance(law, ValveAwareArc):
        signed = eps if valve.mode == "backlash" else -eps
        ref = ReferenceValveAwareArc(
            valve_model=s.arc.valve, period_s=s.timing.control_period_s,
            chamber_model=ReferenceChamberModel(s, s.arc.nominal_flow_gain_m2_per_s_sqrt_pa, signed),
            **kwargs)
    else:
        ref = ReferenceArc(**kwargs)
    return law, ref


def _same(a, b):
    """Equal to the bit (NaN equal to NaN)."""
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return a == b and type(a) is type(b)


def _assert_same_step(law, ref, t, m):
    try:
        want = ref.step(t, m)
    except MeasurementError as exc:
        with pytest.raises(MeasurementError) as got:
            law.step(t, m)
        assert str(got.value) == str(exc)
        return False
    got = law.step(t, m)
    assert _same(tuple(got), tuple(want)), (t, got, want)
    assert type(got.u_v) is float and type(got.saturated) is bool
    sg, sr = law.signals, ref.signals
    for field in sr._fields:
        assert _same(getattr(sg, field), getattr(sr, field)), (t, field, getattr(sg, field),
                                                                getattr(sr, field))
    assert law.theta_hat == list(ref.theta_hat) and law.z_hat == list(ref.z_hat)
    assert law.d_hat == list(ref.d_hat)
    if isinstance(ref, ReferenceValveAwareArc):
        assert _same(law.prediction[0], ref.prediction[0])
        assert _same(tuple(law.prediction[1]), tuple(ref.prediction[1]))
        assert law.xi == list(ref.xi) and law.spool.queue == list(ref.spool._queue)
        assert law.spool.x_m == ref.spool.x_m and law.spool.v_m_s == ref.spool.v_m_s
    return True


# ---------------------------------------------------------------- the closed loop, step by step


def _closed_loop(scenario, law, ref, steps: int, faults=None) -> int:
    """``law`` and ``ref`` on the same samples, ``law`` driving the plant (its estimator in front
    where the scenario has one); every step's command, signals and state compared."""
    from controller.estimation import make_estimator
    from hil.loops.inprocess import InProcessLink
    from plant_emulator.plant import HydraulicArmPlant
    from plant_emulator.sensors import SensorModel

    link = InProcessLink(HydraulicArmPlant(scenario), SensorModel(scenario.sensors),
                         scenario.timing.control_period_s, scenario.timing.plant_substeps)
    est = make_estimator(scenario)
    u, taken = 0.0, 0
    for _ in range(steps):
        sample = link.read()
        m = sample.measurement if est is None else est.update(sample.t_s, sample.measurement, u)
        taken += _assert_same_step(law, ref, sample.t_s, m)
        u = law.signals.u
        link.write(law.step(sample.t_s, m))    # a repeated instant: the valve-aware law holds
    return taken


#: (scenario, controller, valve mode, changes): every controller, both valve modes, both
#: shipped scenarios; then the paths the shipped files leave out (the robust terms, the
#: lumped disturbances in the paper's law, the spool inverse of a faster command filter, two
#: periods of delay with prediction sub-steps, a deadzone valve that is not the paper's).
CASES = [(s, n, mode, None) for s in ("paper", "rig") for n in ("ARCBF", "ARCF", "ARCB")
         for mode in ("backlash", "deadzone")] + [
    ("paper", "ARCBF", "backlash", "robust"),
    ("paper", "ARCBF", "deadzone", "disturbance"),
    ("rig", "ARCBF", "backlash", "inverse"),
    ("rig", "ARCF", "deadzone", "delay2"),
]


def _changed(s, change):
    if change == "robust":
        return R(s, arc=R(s.arc, robust=R(s.arc.robust, enabled=True, eps2=1e9, eps3=1e9,
                                                delta1=1.0, delta2=1.0)))
    if change == "disturbance":
        return R(s, arc=R(s.arc, disturbance=R(s.arc.disturbance, gamma_d1n_pa_per_rad=1e9,
                                                      gamma_d2n_per_s2=1e6)))
    if change == "inverse":
        return R(s, arc=R(s.arc, valve=R(s.arc.valve, filter_frequency_hz=100.0,
                                                spool_feedback=0.5)))
    if change == "delay2":
        return R(s, arc=R(s.arc, valve=R(s.arc.valve, transport_delay_periods=2,
                                                prediction_substeps=3)),
                 spool=R(s.spool, transport_delay_periods=2))
    return s


@pytest.mark.parametrize("scenario_name, name, mode, change", CASES)
def test_the_compiled_law_is_the_reference_bit_for_bit_in_the_closed_loop(scenario_name, name,
                                                                           mode, change):
    s = _changed(_scenario(scenario_name).with_valve(1e-5, mode), change)
    law, ref = _pair(s, name)
    assert isinstance(law, ValveAwareArc) == (scenario_name == "rig")
    assert _closed_loop(s, law, ref, 600) == 600


# ---------------------------------------------------------------- any input, any state


_finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def _inputs(draw, scenario):
    """A few steps of measurements anywhere in (and a little outside) the arm's range, the
    estimates anywhere in their boxes or on their bounds, the times forward (or repeated)."""
    arm, g = scenario.arm, scenario.arc
    ps = scenario.supply.supply_pressure_pa
    box = lambda lo, hi: st.one_of(st.sampled_from([lo, hi]), st.floats(lo, hi))  # noqa: E731
    theta = [draw(box(lo, hi)) for lo, hi in zip(g.theta_min, g.theta_max)]
    z = [draw(box(g.z_min_rad, g.z_max_rad)) for _ in range(2)]
    steps, t = [], draw(st.floats(0.0, 5.0))
    for _ in range(draw(st.integers(1, 6))):
        t += draw(st.sampled_from([0.0, scenario.timing.control_period_s,
                                   2 * scenario.timing.control_period_s]))
        q = draw(st.one_of(st.floats(arm.q_min_rad, arm.q_max_rad),
                           st.sampled_from([math.nan, arm.q_max_rad + 0.1])))
        p1 = draw(st.one_of(st.floats(0.0, ps), st.sampled_from([math.nan, math.inf, 2.0 * ps])))
        p2 = draw(st.one_of(st.floats(0.0, ps), st.sampled_from([math.nan, -ps])))
        dq = draw(st.one_of(st.floats(-0.5, 0.5), st.floats(-1e-6, 1e-6), st.just(math.nan)))
        ddq = draw(st.one_of(st.floats(-5.0, 5.0), st.just(math.nan)))
        x_v = draw(st.one_of(st.just(math.nan), st.floats(-1e-3, 1e-3)))
        steps.append((t, Measurement(q, dq, ddq, p1, p2, ps, x_v)))
    if draw(st.booleans()):
        steps.append((t - 1e-3, steps[-1][1]))            # time going backwards
    return theta, z, steps


@functools.cache
def _cached_pair(scenario_name, name, mode):
    return _pair(_scenario(scenario_name).with_valve(1e-5, mode), name)


def _run_inputs(scenario_name, name, mode, data):
    """The drawn steps from the drawn state, both laws reset first (built once: a valve-aware
    law's spool model costs a matrix exponential)."""
    theta, z, steps = data
    law, ref = _cached_pair(scenario_name, name, mode)
    law.reset()
    ref.reset()
    law.theta_hat = list(theta)
    ref.theta_hat[:] = theta
    if law.friction_compensation:
        law.z_hat = list(z)
        ref.z_hat[:] = z
    for t, m in steps:
        _assert_same_step(law, ref, t, m)


_SETTINGS = settings(max_examples=40, deadline=None,
                     suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.mark.parametrize("mode", ["backlash", "deadzone"])
@pytest.mark.parametrize("name", ["ARCBF", "ARCF", "ARCB"])
@given(data=st.data())
@_SETTINGS
def test_any_input_and_state_gives_the_reference_s_step_paper(name, mode, data):
    _run_inputs("paper", name, mode, data.draw(_inputs(_scenario("paper"))))


@pytest.mark.parametrize("mode", ["backlash", "deadzone"])
@pytest.mark.parametrize("name", ["ARCBF", "ARCB"])
@given(data=st.data())
@_SETTINGS
def test_any_input_and_state_gives_the_reference_s_step_valve_aware(name, mode, data):
    _run_inputs("rig", name, mode, data.draw(_inputs(_scenario("rig"))))


# ---------------------------------------------------------------- the edges, one by one


@pytest.mark.parametrize("mode", ["backlash", "deadzone"])
@pytest.mark.parametrize("eps_m", [0.0, 1e-5])
@pytest.mark.parametrize("theta4_hat", [50.0, 60.0, 140.0, 500.0])
def test_the_inverse_of_39_is_the_reference_s_across_the_band(mode, eps_m, theta4_hat):
    """e3 swept through the band (and the jumps between regions the estimates make): the same u
    and the same region model, to the bit."""
    s = _scenario("paper")
    law, ref = _pair(s, "ARCBF", eps_m, mode)
    th = law.theta_hat
    th[3] = theta4_hat
    law.theta_hat = th
    ref.theta_hat[3] = theta4_hat
    for i in range(-400, 401):
        e3 = i * 2.5e3
        for x2 in (0.0, 0.01, -0.02):
            u, model = law.solve_input(0.02, x2, 9.2e6, 3.0e6, 0.0, e3)
            u_ref, model_ref = ref.solve_input(0.02, x2, 9.2e6, 3.0e6, 0.0, e3)
            assert _same(u, u_ref) and _same(tuple(model), tuple(model_ref)), (e3, x2)


def test_the_projection_holds_estimates_on_their_bounds_as_the_reference(paper):
    """theta_hat and z_hat started on their bounds with errors that push them out: the same
    clipped estimates and projected rates."""
    for bound in ("theta_min", "theta_max"):
        law, ref = _pair(paper, "ARCBF")
        law.theta_hat = list(getattr(paper.arc, bound))
        ref.theta_hat[:] = getattr(paper.arc, bound)
        z = paper.arc.z_max_rad if bound == "theta_max" else paper.arc.z_min_rad
        law.z_hat = [z, z]
        ref.z_hat[:] = [z, z]
        for k in range(200):
            m = Measurement(0.001 * (k % 7), 0.05 * (-1) ** k, 0.3, 9.1e6 + 5e4 * k, 3e6, 21e6)
            assert _assert_same_step(law, ref, k * 5e-4, m)
        assert all(lo <= v <= hi for v, lo, hi in zip(law.theta_hat, paper.arc.theta_min,
                                                      paper.arc.theta_max))


@pytest.mark.parametrize("field", ["q_rad", "dq_rad_s", "ddq_rad_s2", "p1_pa", "p2_pa"])
@pytest.mark.parametrize("scenario_name", ["paper", "rig"])
def test_a_nan_channel_is_the_reference_s_measurement_error(scenario_name, field):
    law, ref = _pair(_scenario(scenario_name), "ARCBF")
    good = Measurement(0.0, 0.0, 0.0, 9e6, 3e6, 21e6)
    assert _assert_same_step(law, ref, 0.0, good)
    bad = good._replace(**{field: math.nan})
    assert not _assert_same_step(law, ref, 1e-3, bad)       # the same MeasurementError
    assert _assert_same_step(law, ref, 2e-3, good)          # and nothing changed by it


def test_the_laws_hand_back_plain_floats_and_compile_nothing_in_a_loop(paper):
    """The kernels are compiled (or loaded) at construction, for the types a step passes."""
    assert kernels.COMPILED and type(kernels.arc_law).__name__ == "CPUDispatcher"
    rig = _scenario("rig")
    laws = [_pair(s, n)[0] for s in (paper, rig) for n in ("ARCBF", "ARCB")]
    names = ("arc_law", "check_measurement", "predict", "advance_xi", "chamber_rates")
    before = {n: len(getattr(kernels, n).signatures) for n in names}
    assert all(before.values())
    for law in laws:
        for k in range(5):
            law.step(k * 1e-3, Measurement(0.0, 0.0, 0.0, 9e6, 3e6, 21e6))
        sig = law.signals
        assert all(type(getattr(sig, f)) is float for f in ("e1", "e3", "u", "alpha2_dot"))
        assert type(sig.saturated) is bool and type(sig.region) is int
        assert all(type(v) is float for v in (*law.theta_hat, *law.z_hat, *law.d_hat))
    assert {n: len(getattr(kernels, n).signatures) for n in names} == before


def test_the_chamber_model_is_the_reference_s(rig):
    signed = rig.valve.signed_eps_m
    kq = rig.arc.nominal_flow_gain_m2_per_s_sqrt_pa
    law, ref = ChamberModel(rig, kq, signed), ReferenceChamberModel(rig, kq, signed)
    theta = list(rig.arc.theta_hat0)
    for q in (-0.1, 0.0, 0.2):
        geometry = law.geometry(q)
        for x_v in (-2e-4, -1e-5, -3e-6, 0.0, 4e-6, 1e-5, 5e-4):
            for p1, p2 in ((8e6, 4e6), (1e5, 2e7), (2.2e7, -1e5)):
                assert law.rates(geometry, 0.03, p1, p2, x_v, theta) == ref.rates(
                    geometry, 0.03, p1, p2, x_v, theta)


def test_the_production_classes_keep_their_contract(paper):
    law, _ = _pair(paper, "ARCBF")
    assert type(law) is AdaptiveRobustController and law.signals is None
    law.step(0.0, Measurement(0.0, 0.0, 0.0, 9e6, 3e6, 21e6))
    first = law.signals
    law.reset()
    assert law.signals is None and law.reference is None
    law.step(0.0, Measurement(0.0, 0.0, 0.0, 9e6, 3e6, 21e6))
    assert law.signals == first


# ---------------------------------------------------------------- the spool model and the command filter


@given(commands=st.lists(st.tuples(st.floats(-12.0, 12.0), st.integers(0, 3),
                                   st.one_of(st.just(math.nan), st.floats(-1e-3, 1e-3))),
                         min_size=1, max_size=30),
       delay=st.integers(0, 3), correction_hz=st.sampled_from([0.0, 100.0]),
       filter_hz=st.sampled_from([40.0, 150.0]), rate=st.sampled_from([0.0, 0.154]),
       feedback=st.sampled_from([0.0, 0.5]))
@settings(max_examples=40, deadline=None)
def test_the_spool_observer_and_the_command_filter_are_the_reference_s(commands, delay,
                                                                       correction_hz, filter_hz,
                                                                       rate, feedback):
    """Commands pushed, periods advanced (0 to 3: a repeated instant, skipped periods), spool
    positions measured or not; the filter and the inverse on the same inputs: the same numbers."""
    k_i, T = 1e-4, 1e-3
    obs, obs_ref = (cls(k_i, 40.0, 0.7, delay, T, correction_hz)
                    for cls in (SpoolObserver, ReferenceSpoolObserver))
    cf, cf_ref = (cls(filter_hz, 1.0, T, 1e-3, rate) for cls in (CommandFilter, ReferenceCommandFilter))
    for u, periods, x_v in commands:
        obs.advance(periods)
        obs_ref.advance(periods)
        obs.correct(x_v)
        obs_ref.correct(x_v)
        assert obs.predicted() == obs_ref.predicted() and obs.measured == obs_ref.measured
        cmd, cmd_ref = cf.update(u * k_i), cf_ref.update(u * k_i)
        assert tuple(cmd) == tuple(cmd_ref)
        x_p, v_p = obs.predicted()[-1]
        assert spool_command(cmd, obs, x_p, v_p, feedback, 0.5 * T) == reference_spool_command(
            cmd_ref, obs_ref, x_p, v_p, feedback, 0.5 * T)
        obs.push(u)
        obs_ref.push(u)
        assert obs.queue == list(obs_ref._queue) and obs.x_m == obs_ref.x_m


# ---------------------------------------------------------------- the references


@given(t=st.one_of(st.floats(-1.0, 40.0), st.sampled_from([0.0, 5e-4, 1.0])),
       amp=st.floats(-0.5, 0.5), omega=st.floats(0.01, 20.0), lam=st.floats(0.0, 50.0),
       offset=st.floats(-0.2, 0.2), t0=st.floats(0.0, 2.0), blend_s=st.floats(0.01, 3.0))
@settings(max_examples=200, deadline=None)
def test_the_paper_s_sine_and_the_bumpless_start_are_the_reference_s(t, amp, omega, lam, offset,
                                                                    t0, blend_s):
    params = TrajectoryParams(amplitude_rad=amp, omega_rad_s=omega, ramp_rate_per_s=lam)
    sine, sine_ref = PaperTrajectory(params), ReferencePaperTrajectory(params)
    assert tuple(sine(t)) == tuple(sine_ref(t))
    blended = BlendedStart(sine, offset, t0, blend_s)
    assert tuple(blended(t)) == tuple(ReferenceBlendedStart(sine_ref, offset, t0, blend_s)(t))
    tau = (t - t0) / blend_s
    assert smoothstep7(tau) == reference_smoothstep7(tau)
    # the law's kernel evaluates the same reference itself
    for reference in (sine, blended):
        R = kernels.reference_parameters(reference)
        assert R[kernels.R_KIND] != kernels.R_PYTHON
        assert kernels.reference_sample(t, R) == tuple(reference(t))


def test_a_reference_the_kernel_does_not_know_is_sampled_by_python(paper):
    from controller.motion import Hold

    law, ref = _pair(paper, "ARCBF")
    law.trajectory = ref.trajectory = Hold()
    m = Measurement(0.01, 0.0, 0.0, 9e6, 3e6, 21e6)
    for k in range(20):
        assert _assert_same_step(law, ref, k * 5e-4, m)
    assert law._python_reference and law.signals.q_d == 0.01


# ---------------------------------------------------------------- the PID


def _pid_pair(scenario):
    from controller.pid import PidController

    law = CONTROLLERS["PID"](scenario, PaperTrajectory(scenario.cases[0].trajectory))
    assert type(law) is PidController
    ref = ReferencePid(scenario.pid, scenario.valve, ReferencePaperTrajectory(scenario.cases[0].trajectory),
                       start_blend_s=scenario.start.blend_s)
    return law, ref


def _assert_same_pid_step(law, ref, t, m):
    try:
        want = ref.step(t, m)
    except MeasurementError as exc:
        with pytest.raises(MeasurementError) as got:
            law.step(t, m)
        assert str(got.value) == str(exc)
        return False
    got = law.step(t, m)
    assert _same(tuple(got), tuple(want)) and type(got.u_v) is float
    assert _same(tuple(law.signals), tuple(ref.signals)) and type(law.signals.saturated) is bool
    assert law.integral == ref._integral
    return True


@pytest.mark.parametrize("scenario_name", ["paper", "rig"])
def test_the_compiled_pid_is_the_reference_bit_for_bit_in_the_closed_loop(scenario_name):
    from controller.estimation import make_estimator
    from hil.loops.inprocess import InProcessLink
    from plant_emulator.plant import HydraulicArmPlant
    from plant_emulator.sensors import SensorModel

    s = _scenario(scenario_name)
    law, ref = _pid_pair(s)
    link = InProcessLink(HydraulicArmPlant(s), SensorModel(s.sensors), s.timing.control_period_s,
                         s.timing.plant_substeps)
    est = make_estimator(s)
    u = 0.0
    for _ in range(600):
        sample = link.read()
        m = sample.measurement if est is None else est.update(sample.t_s, sample.measurement, u)
        assert _assert_same_pid_step(law, ref, sample.t_s, m)
        u = law.signals.u
        link.write(law.step(sample.t_s, m))


@given(steps=st.lists(st.tuples(st.sampled_from([0.0, 5e-4, 1e-3]),
                                st.one_of(st.floats(-0.3, 0.3), st.just(math.nan)),
                                st.one_of(st.floats(-2.0, 2.0), st.just(math.inf))),
                      min_size=1, max_size=40),
       bumpless=st.one_of(st.none(), st.floats(-12.0, 12.0)), back=st.booleans())
@settings(max_examples=60, deadline=None)
def test_any_input_gives_the_reference_pid_s_step(steps, bumpless, back):
    """Saturation both ways (the anti-windup freeze and the integrator clamp), NaN channels,
    repeated instants, time going backwards, a bumpless take-over: the same numbers."""
    law, ref = _cached_pid_pair()
    law.reset()
    ref.reset()
    t = 0.0
    if bumpless is not None:
        m = Measurement(0.01, 0.0, 0.0, 9e6, 3e6, 21e6)
        law.initialise_bumpless(0.0, m, bumpless)
        ref.initialise_bumpless(0.0, m, bumpless)
    for dt, q, dq in steps:
        t += dt
        _assert_same_pid_step(law, ref, t, Measurement(q, dq, 0.0, 9e6, 3e6, 21e6))
    if back:
        _assert_same_pid_step(law, ref, t - 1e-3, Measurement(0.0, 0.0, 0.0, 9e6, 3e6, 21e6))


@functools.cache
def _cached_pid_pair():
    return _pid_pair(_scenario("paper"))


# ---------------------------------------------------------------- the pressure observer


@pytest.mark.parametrize("substeps", [1, 3])
def test_the_rig_s_estimator_is_the_same_with_the_reference_pressure_observer(rig, substeps):
    """The rig's compiled Kalman estimator with its compiled pressure observer and the readable
    estimator with the reference's, on the same samples of a closed loop: the same Measurement,
    to the bit."""
    from controller.estimation import make_estimator
    from controller.pressure_observer import PressureObserver
    from hil.loops.inprocess import InProcessLink
    from plant_emulator.plant import HydraulicArmPlant
    from plant_emulator.sensors import SensorModel

    from tests.controller.reference_estimation import ReferenceKalman

    law, _ = _pair(rig, "ARCBF")
    est, est_ref = make_estimator(rig), ReferenceKalman(rig, rig.estimation)
    hz = rig.estimation.pressure_observer_hz
    est.pressure_observer = PressureObserver(rig, hz, substeps)
    est_ref.pressure_observer = ReferencePressureObserver(rig, hz, substeps)
    for e in (est, est_ref):
        e.use_estimates_of(law)
    link = InProcessLink(HydraulicArmPlant(rig), SensorModel(rig.sensors), rig.timing.control_period_s,
                         rig.timing.plant_substeps)
    u = 0.0
    for _ in range(400):
        sample = link.read()
        t = sample.t_s
        m = est.update(t, sample.measurement, u)
        assert _same(tuple(m), tuple(est_ref.update(t, sample.measurement, u)))
        obs, ref = est.pressure_observer, est_ref.pressure_observer
        assert (obs.p1, obs.p2, obs.d1, obs.d2) == (ref.p1, ref.p2, ref.d1, ref.d2)
        command = law.step(t, m)
        u = command.u_v
        link.write(command)


@given(steps=st.lists(st.tuples(st.sampled_from([0.0, 1e-3, 2.5e-3, 0.06, 2.0]), st.floats(-0.2, 0.3),
                                st.floats(-0.5, 0.5), st.floats(-1e-3, 1e-3), st.floats(-1e-3, 1e-3),
                                st.floats(0.0, 2.1e7), st.floats(0.0, 2.1e7)),
                      min_size=1, max_size=12))
@settings(max_examples=60, deadline=None)
def test_the_pressure_observer_is_the_reference_s_for_any_input(steps):
    from controller.pressure_observer import PressureObserver

    rig = _scenario("rig")
    obs, ref = PressureObserver(rig, 17.8, 2), ReferencePressureObserver(rig, 17.8, 2)
    theta = list(rig.arc.theta_hat0)
    for dt, q, dq, x0, x1, p1, p2 in steps:
        assert obs.update(dt, q, dq, x0, x1, p1, p2, theta) == ref.update(dt, q, dq, x0, x1, p1, p2, theta)
        assert (obs.p1, obs.p2, obs.d1, obs.d2, obs.started) == (ref.p1, ref.p2, ref.d1, ref.d2, ref.started)
