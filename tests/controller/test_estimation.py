"""Tests of controller/estimation.py: the estimators of dq, ddq and their composition."""

import ast
import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from controller.arc import AdaptiveRobustController
from controller.errors import ConfigError, MeasurementError
from controller.estimation import (
    ESTIMATORS,
    EstimatingController,
    KalmanEstimator,
    LinearEso,
    closed_loop_poles,
    equivalent_bandwidth_rad_s,
    kalman_gains,
    make_estimator,
    savgol_coefficients,
    valve_rate_bound_rad_s,
)
from controller.model import dxp_dq_m_per_rad
from controller.params import (
    EstimationParams,
    load_scenario_mapping,
    paper_scenario_path,
)
from controller.pid import PidController
from controller.registry import CONTROLLERS, make_controller
from controller.trajectory import PaperTrajectory
from controller.types import Measurement

NAN = math.nan
BITS = 20
COUNT = 2.0 * math.pi / 2 ** BITS
T = 5e-4


def _scenario(paper, **est):
    est.setdefault("encoder_bits", BITS)
    return dataclasses.replace(paper, estimation=EstimationParams(**est))


def _quantise(q, count=COUNT):
    return round(q / count) * count


class _Frictionless:
    """Stands in for an ARC whose estimates make the model's friction term zero."""

    theta_hat = (0.0, 900.0, 0.0, 60.0, 5e8, 0.0)
    z_hat = (0.0, 0.0)


def _pressures_for(paper, q, ddq, p2=3.0e6):
    """P1, P2 for which eq. (5) without friction and disturbance gives ``ddq`` at ``q``."""
    arm, cyl = paper.arm, paper.cylinder
    lever = dxp_dq_m_per_rad(q, arm)
    torque = arm.inertia_kg_m2 * ddq + arm.mass_kg * arm.gravity_m_s2 * arm.l4_m * math.cos(q + arm.beta0_rad)
    return (torque / lever + p2 * cyl.area2_m2) / cyl.area1_m2, p2


def _sine(t, amp=0.1, w=2.0, q0=0.3):
    """q, dq, ddq of q0 + amp sin(w t) (rad)."""
    return q0 + amp * math.sin(w * t), amp * w * math.cos(w * t), -amp * w * w * math.sin(w * t)


def _run(est, paper, seconds=4.0, residual=lambda t: 0.0, count=COUNT, signal=_sine):
    """Feed ``est`` a quantised sine; pressures carry the sine's ddq minus ``residual``."""
    rows = []
    for k in range(int(round(seconds / T)) + 1):
        t = k * T
        q, dq, ddq = signal(t)
        p1, p2 = _pressures_for(paper, q, ddq - residual(t))
        m = est.update(t, Measurement(_quantise(q, count), NAN, NAN, p1, p2, NAN))
        rows.append((t, q, dq, ddq, m.dq_rad_s, m.ddq_rad_s2))
    return np.array(rows)


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


# ---------------------------------------------------------------- known derivatives


#: method settings -> (dq RMS bound rad/s, ddq RMS bound rad/s^2) after 1 s on the sine
#: (dq amplitude 0.2 rad/s, ddq 0.4 rad/s^2, jerk 0.8 rad/s^3), kinematic estimators (the
#: pressures unused). Measured: 1.7e-4, 1.4e-2; 2.5e-4, 2.1e-2; 1.5e-4, 1.7e-2; 2.4e-4, 1.2e-2.
KINEMATIC_BOUNDS = [
    (dict(method="kalman", jerk_rms_rad_s3=1.0), 3e-4, 2.5e-2),
    (dict(method="eso", jerk_rms_rad_s3=1.0), 4e-4, 4e-2),
    (dict(method="savgol", savgol_window_s=0.04, savgol_order=3), 3e-4, 3e-2),
    (dict(method="levant", jerk_max_rad_s3=3.0), 5e-4, 2.5e-2),   # L above the jerk, as it must
]


@pytest.mark.parametrize("settings, dq_bound, ddq_bound", KINEMATIC_BOUNDS,
                         ids=[s["method"] for s, _, _ in KINEMATIC_BOUNDS])
def test_kinematic_estimators_converge_on_a_quantised_sine(paper, settings, dq_bound, ddq_bound):
    est = make_estimator(_scenario(paper, **settings))
    r = _run(est, paper)
    late = r[:, 0] >= 1.0
    assert _rms(r[late, 4] - r[late, 2]) < dq_bound
    assert _rms(r[late, 5] - r[late, 3]) < ddq_bound


def test_kalman_attenuates_quantisation_noise_far_below_differences(paper):
    kf = _run(make_estimator(_scenario(paper, method="kalman", jerk_rms_rad_s3=1.0)), paper)
    diff = _run(make_estimator(_scenario(paper, method="difference")), paper)
    late = kf[:, 0] >= 1.0
    dq_kf, dq_diff = _rms(kf[late, 4] - kf[late, 2]), _rms(diff[late, 4] - diff[late, 2])
    ddq_kf, ddq_diff = _rms(kf[late, 5] - kf[late, 3]), _rms(diff[late, 5] - diff[late, 3])
    assert dq_kf < dq_diff / 20.0                        # measured 30x
    assert ddq_kf < ddq_diff / 500.0                     # measured 1260x
    # one count per period is 6e-6 / 5e-4 = 0.012 rad/s of dq: the differences carry it
    assert dq_diff > 0.1 * COUNT / T


def _lag_s(r, estimate, truth, late, most=100):
    """The delay (s) that best aligns the estimate column with the truth column."""
    errors = [_rms(r[late, estimate] - r[late - s, truth]) for s in range(most)]
    return int(np.argmin(errors)) * T


def test_kinematic_kalman_lags_within_its_bounds(paper):
    """The rate is not late (< 1 ms); ddq is late by 24 ms (measured): below 30 ms."""
    r = _run(make_estimator(_scenario(paper, method="kalman", jerk_rms_rad_s3=1.0)), paper)
    late = np.nonzero(r[:, 0] >= 1.0)[0]
    assert _lag_s(r, 4, 2, late) <= 1e-3
    assert 10e-3 <= _lag_s(r, 5, 3, late) <= 30e-3


def test_model_based_kalman_estimates_the_residual_and_ddq(paper):
    """With pressures, ddq = a_model + residual; the filter learns a residual it is not told."""
    est = make_estimator(_scenario(paper, method="kalman", acceleration_model="adaptive",
                                   jerk_rms_rad_s3=1.0))
    assert est.use_estimates_of(_Frictionless())
    residual = lambda t: 0.03 * math.sin(t) + 0.01        # rad/s^2, as d1 / J of the paper
    r = _run(est, paper, residual=residual)
    late = r[:, 0] >= 1.0
    assert _rms(r[late, 4] - r[late, 2]) < 1e-4
    assert _rms(r[late, 5] - r[late, 3]) < 3e-3
    sig = est.signals
    assert sig.residual == pytest.approx(residual(sig.t), abs=3e-3)
    # without the residual (Yao's ddq = model acceleration) the error is the residual itself
    yao = make_estimator(_scenario(paper, method="kalman", acceleration_model="adaptive",
                                   ddq_from="model"))
    yao.use_estimates_of(_Frictionless())
    ry = _run(yao, paper, residual=residual)
    assert _rms(ry[late, 5] - ry[late, 3]) > 5 * _rms(r[late, 5] - r[late, 3])


def test_the_model_acceleration_enters_exactly_between_samples(paper):
    """A cubic q (ddq a ramp) with its exact pressures and no quantisation: the prediction
    integrates the ramp exactly (q gains dt^2 (a0/3 + a1/6)), so nothing is left to correct."""
    est = make_estimator(_scenario(paper, method="kalman", acceleration_model="adaptive", encoder_bits=40))
    est.use_estimates_of(_Frictionless())
    cubic = lambda t: (0.2 + 0.5 * t ** 3, 1.5 * t ** 2, 3.0 * t)
    r = _run(est, paper, 0.2, count=1e-300, signal=cubic)     # starts at rest, as the filter
    assert abs(est.signals.innovation) < 1e-13
    assert abs(est.signals.residual) < 1e-8
    # round-off only: 1e-17 rad of q through the 40-bit gains (K_r = 6e6 1/s^2) is 1e-10
    assert np.max(np.abs(r[:, 4] - r[:, 2])) < 1e-10
    assert np.max(np.abs(r[:, 5] - r[:, 3])) < 1e-8


def test_model_input_beats_the_kinematic_filter_on_fast_motion(paper):
    """A 3 Hz motion: the kinematic filter's ddq lags; the pressures carry it without lag."""
    fast = lambda t: _sine(t, amp=0.01, w=2 * math.pi * 3)
    kin = make_estimator(_scenario(paper, method="kalman", jerk_rms_rad_s3=1.0))
    mod = make_estimator(_scenario(paper, method="kalman", acceleration_model="adaptive",
                                   jerk_rms_rad_s3=1.0))
    mod.use_estimates_of(_Frictionless())
    rk, rm = _run(kin, paper, 2.0, signal=fast), _run(mod, paper, 2.0, signal=fast)
    late = rk[:, 0] >= 1.0
    assert _rms(rm[late, 5] - rm[late, 3]) < _rms(rk[late, 5] - rk[late, 3]) / 10.0
    idx = np.nonzero(late)[0]
    assert _lag_s(rm, 5, 3, idx) <= 0.5e-3 < _lag_s(rk, 5, 3, idx)


# ---------------------------------------------------------------- gains from the scenario


def _riccati_by_iteration(t, r, q_jerk, steps=40000):
    f = np.array([[1.0, t, 0.5 * t * t], [0.0, 1.0, t], [0.0, 0.0, 1.0]])
    h = np.array([[1.0, 0.0, 0.0]])
    g = np.array([[t ** 3 / 6.0], [0.5 * t * t], [t]])
    q = q_jerk ** 2 * (g @ g.T)
    p = np.eye(3) * 1e-6
    for _ in range(steps):
        k = p @ h.T / (h @ p @ h.T + r)[0, 0]
        p = f @ ((np.eye(3) - k @ h) @ p) @ f.T + q
    return tuple((p @ h.T / (h @ p @ h.T + r)[0, 0]).ravel())


def test_kalman_gains_are_the_steady_state_of_the_riccati_recursion():
    std = COUNT / math.sqrt(12.0)
    gains = kalman_gains(T, std, 1.0)
    assert gains == pytest.approx(_riccati_by_iteration(T, std * std, 1.0), rel=1e-6)
    assert all(abs(z) < 1.0 for z in closed_loop_poles(T, gains))


@pytest.mark.parametrize("bits", [8, 12, 16, 24, 32, 40])
def test_kalman_design_is_stable_for_any_resolution(bits):
    count = 2.0 * math.pi / 2 ** bits
    gains = kalman_gains(T, count / math.sqrt(12.0), 1.0, 1e-3)
    assert all(abs(z) < 1.0 for z in closed_loop_poles(T, gains))
    assert 0.0 < gains[0] < 1.0


def test_kalman_design_refuses_a_noise_free_statement():
    with pytest.raises(ConfigError, match="positive noise levels"):
        kalman_gains(T, 0.0, 1.0)


def test_gains_follow_the_encoder_resolution_and_noise_levels(paper):
    g20 = make_estimator(_scenario(paper, method="kalman", encoder_bits=20)).gains
    g17 = make_estimator(_scenario(paper, method="kalman", encoder_bits=17)).gains
    g20j = make_estimator(_scenario(paper, method="kalman", jerk_rms_rad_s3=10.0)).gains
    gp = make_estimator(_scenario(paper, method="kalman", acceleration_model="nominal",
                                  pressure_noise_pa=1e5)).gains
    g0 = make_estimator(_scenario(paper, method="kalman", acceleration_model="nominal")).gains
    assert g17 != g20 and g20j != g20 and gp != g0
    # a coarser encoder (more noise) and a smaller process noise give a slower filter
    bw = lambda g: equivalent_bandwidth_rad_s(T, g)
    assert bw(g17) < bw(g20) < bw(g20j)
    # the bandwidth of a white-jerk filter goes as (jerk / sigma_q)^(1/3): 2 per 3 bits
    assert bw(g20) / bw(g17) == pytest.approx(2.0, rel=0.05)


def test_eso_has_a_triple_pole_at_the_kalman_filters_bandwidth(paper):
    eso = make_estimator(_scenario(paper, method="eso", acceleration_model="nominal"))
    kalman = make_estimator(_scenario(paper, method="kalman", acceleration_model="nominal"))
    assert isinstance(eso, LinearEso)
    assert eso.bandwidth_rad_s == pytest.approx(equivalent_bandwidth_rad_s(T, kalman.gains))
    target = math.exp(-eso.bandwidth_rad_s * T)
    for z in closed_loop_poles(T, eso.gains):
        assert abs(z - target) < 1e-3


def test_savgol_weights_differentiate_polynomials_exactly():
    c1, c2 = savgol_coefficients(21, 3)
    tau = np.arange(-20, 1, dtype=float)
    y = 2.0 + 0.5 * tau - 0.25 * tau ** 2 + 0.01 * tau ** 3
    assert float(np.dot(c1, y)) == pytest.approx(0.5, abs=1e-9)
    assert float(np.dot(c2, y)) == pytest.approx(-0.5, abs=1e-9)


# ---------------------------------------------------------------- bad input


@pytest.fixture
def kalman(paper):
    return make_estimator(_scenario(paper, method="kalman", acceleration_model="nominal"))


def _m(q=0.3, p1=8e6, p2=3e6):
    return Measurement(q, NAN, NAN, p1, p2, 21e6)


@pytest.mark.parametrize("bad, message", [
    (dict(q=NAN), "arm angle q is not finite"),
    (dict(q=math.inf), "arm angle q is not finite"),
    (dict(p1=NAN), "chamber pressure is not finite"),
    (dict(p2=NAN), "chamber pressure is not finite"),
    (dict(p1=1e9), "outside the physical range"),
])
def test_non_finite_or_impossible_channels_raise(kalman, bad, message):
    kalman.update(0.0, _m())
    with pytest.raises(MeasurementError, match=message):
        kalman.update(T, _m(**bad))
    with pytest.raises(MeasurementError, match=message):       # at the first sample too
        kalman.reset() or kalman.update(0.0, _m(**bad))


def test_time_going_backwards_raises(kalman):
    kalman.update(1.0, _m())
    with pytest.raises(MeasurementError, match="time went backwards"):
        kalman.update(1.0 - T, _m())
    with pytest.raises(MeasurementError, match="time went backwards or is not finite"):
        kalman.update(NAN, _m())


def test_a_jump_beyond_the_valves_full_flow_raises(paper, kalman):
    bound = kalman.max_rate_rad_s * T + 4 * COUNT
    assert kalman.max_rate_rad_s == pytest.approx(2.0 * valve_rate_bound_rad_s(paper))
    kalman.update(0.0, _m(q=0.3))
    kalman.update(T, _m(q=0.3 + 0.99 * bound))              # just inside: accepted
    with pytest.raises(MeasurementError, match="q jumped"):
        kalman.update(2 * T, _m(q=0.3 + 0.99 * bound + 1.01 * bound))
    kalman.reset()
    kalman.update(0.0, _m(q=0.3))
    kalman.update(10 * T, _m(q=0.3 + 5 * bound))           # a longer gap allows more


@pytest.mark.parametrize("method", ["kalman", "difference"])
def test_a_late_frame_is_no_jump_where_the_sample_age_is_allowed(paper, method):
    """Real time: two samples taken 68 ms apart whose frames came 0.16 ms apart (a sender
    stalled between its sample and its frame) pass once the node allows for its sensor
    timeout; a jump beyond full flow over that age still raises, and says what was allowed.
    Without the allowance (offline, lockstep) the check is as it was."""
    est = make_estimator(_scenario(paper, method=method, acceleration_model="nominal"))
    moved = est.max_rate_rad_s * 0.068 * 0.5                 # half of full flow for 68 ms
    est.update(0.0, _m(q=0.3))
    with pytest.raises(MeasurementError, match="q jumped"):
        est.update(1.6e-4, _m(q=0.3 + moved))
    est.reset()
    assert est.sample_age_allowance_s == 0.0
    est.allow_sample_age(0.2)
    est.update(0.0, _m(q=0.3))
    est.update(1.6e-4, _m(q=0.3 + moved))
    with pytest.raises(MeasurementError, match=r"a sample up to 0.2 s old allowed"):
        est.update(3.2e-4, _m(q=0.3 + moved + est.max_rate_rad_s * 0.25))
    with pytest.raises(ValueError, match="allowance"):
        est.allow_sample_age(-1.0)


def test_valve_rate_bound_is_the_full_opening_flow(paper):
    v, s = paper.valve, paper.supply
    flow = v.flow_gain_m2_per_s_sqrt_pa * (v.spool_gain_m_per_v * v.u_max_v + v.eps_m) * math.sqrt(
        s.supply_pressure_pa - s.return_pressure_pa)
    lever = min(dxp_dq_m_per_rad(q, paper.arm) for q in np.linspace(paper.arm.q_min_rad, paper.arm.q_max_rad, 257))
    assert valve_rate_bound_rad_s(paper) == pytest.approx(flow / (paper.cylinder.area2_m2 * lever))
    assert 0.2 < valve_rate_bound_rad_s(paper) < 1.0       # rad/s, a 10 t arm on a 1 mm spool


def test_errors_come_through_the_composition(paper):
    ctrl = make_controller("ARCBF", _scenario(paper, method="kalman"), PaperTrajectory(paper.cases[0].trajectory))
    ctrl.step(0.0, _m(q=0.0, p1=9.3e6))
    with pytest.raises(MeasurementError, match="estimator kalman: arm angle q is not finite"):
        ctrl.step(T, _m(q=NAN))


# ---------------------------------------------------------------- what fills what


def test_only_absent_channels_are_filled(kalman):
    out = kalman.update(0.0, Measurement(0.3, 0.01, NAN, 8e6, 3e6, NAN))
    assert out.dq_rad_s == 0.01                               # a gyro's rate passes through
    assert math.isfinite(out.ddq_rad_s2) and out.ps_pa == 21e6  # Ps absent: the design supply
    assert (kalman.signals.dq_filled, kalman.signals.ddq_filled) == (False, True)
    out = kalman.update(T, Measurement(0.3, NAN, 0.5, 8e6, 3e6, 20e6))
    assert out.ddq_rad_s2 == 0.5 and out.ps_pa == 20e6 and out.q_rad == 0.3
    assert out.dq_rad_s == kalman.signals.dq_hat


def test_step_outputs_are_plain_floats(kalman):
    for k in range(5):
        out = kalman.update(k * T, _m(q=0.3 + k * COUNT))
        assert type(out.dq_rad_s) is float and type(out.ddq_rad_s2) is float
    assert all(type(g) is float for g in kalman.gains)


def test_the_same_instant_twice_changes_nothing(kalman):
    kalman.update(0.0, _m())
    first = kalman.update(T, _m(q=0.3 + COUNT))
    again = kalman.update(T, _m(q=0.3 + COUNT))
    assert again == first


# ---------------------------------------------------------------- determinism, composition


def _feed(est_or_ctrl, paper, n=400):
    out = []
    for k in range(n):
        t = k * T
        q, _dq, ddq = _sine(t)
        p1, p2 = _pressures_for(paper, q, ddq)
        m = Measurement(_quantise(q), NAN, NAN, p1, p2, 21e6)
        out.append(est_or_ctrl.update(t, m) if hasattr(est_or_ctrl, "update") else est_or_ctrl.step(t, m))
    return out


@pytest.mark.parametrize("method", sorted(ESTIMATORS))
def test_same_inputs_same_outputs(paper, method):
    s = _scenario(paper, method=method, **({} if method in ("difference", "savgol") else
                                           {"acceleration_model": "nominal"}))
    a, b = make_estimator(s), make_estimator(s)
    first = _feed(a, paper)
    assert first == _feed(b, paper)
    a.reset()
    assert _feed(a, paper) == first


def test_composition_returns_the_inner_laws_command(paper):
    s = _scenario(paper, method="kalman", acceleration_model="nominal")
    tr = PaperTrajectory(paper.cases[0].trajectory)
    wrapped = make_controller("ARCBF", s, tr)
    assert isinstance(wrapped, EstimatingController)
    assert wrapped.name == "ARCBF" and isinstance(wrapped.controller, AdaptiveRobustController)
    twin_est, twin_law = make_estimator(s), CONTROLLERS["ARCBF"](s, tr)
    u_prev = 0.0
    for k in range(200):
        t = k * T
        q = 1e-4 * k * T
        m = Measurement(_quantise(q), NAN, NAN, 9.3e6, 3e6, 21e6)
        cmd = wrapped.step(t, m)
        expected = twin_law.step(t, twin_est.update(t, m, u_prev))
        u_prev = expected.u_v
        assert cmd == expected
        assert wrapped.signals is wrapped.controller.signals
        assert wrapped.estimated_measurement.dq_rad_s == wrapped.estimator_signals.dq_hat
    wrapped.reset()
    assert wrapped.signals is None and wrapped.estimator_signals is None


def test_adaptive_model_reads_the_arc_and_falls_back_for_pid(paper):
    s = _scenario(paper, method="kalman", acceleration_model="adaptive")
    tr = PaperTrajectory(paper.cases[0].trajectory)
    arc, pid = make_controller("ARCBF", s, tr), make_controller("PID", s, tr)
    assert arc.estimator._estimates is arc.controller
    assert pid.estimator._estimates is None and isinstance(pid.controller, PidController)


# ---------------------------------------------------------------- the paper scenario unchanged


def test_paper_scenario_builds_the_laws_unwrapped(paper):
    assert paper.estimation == EstimationParams()
    assert paper.estimation.method == "none" and make_estimator(paper) is None
    tr = PaperTrajectory(paper.cases[0].trajectory)
    for name in CONTROLLERS:
        assert not isinstance(make_controller(name, paper, tr), EstimatingController)


@pytest.mark.parametrize("name", ["ARCBF", "PID"])
def test_paper_scenario_command_sequence_is_unchanged(paper, name):
    """make_controller against the law built by hand, as before estimation existed."""
    from hil.loops.inprocess import InProcessLink
    from plant_emulator.plant import HydraulicArmPlant
    from plant_emulator.sensors import SensorModel

    s = paper.with_valve(1e-5, "backlash")
    tr = PaperTrajectory(s.cases[0].trajectory)
    if name == "ARCBF":
        v = s.valve
        by_hand = AdaptiveRobustController(
            arm=s.arm, cylinder=s.cylinder, supply=s.supply, friction=s.friction, valve=v,
            gains=s.arc, trajectory=tr, controller_eps_m=v.eps_m, controller_valve_mode=v.mode,
            friction_compensation=True, name="ARCBF")
    else:
        by_hand = PidController(s.pid, s.valve, tr)
    sequences = []
    for ctrl in (make_controller(name, s, tr), by_hand):
        link = InProcessLink(HydraulicArmPlant(s), SensorModel(s.sensors), 5e-4, 4)
        commands = []
        for _ in range(1000):
            sample = link.read()
            commands.append(ctrl.step(sample.t_s, sample.measurement))
            link.write(commands[-1])
        sequences.append(commands)
    assert sequences[0] == sequences[1]


# ---------------------------------------------------------------- configuration


def _paper_dict():
    return tomllib.loads(paper_scenario_path().read_text())


def test_estimation_table_loads(paper):
    data = _paper_dict()
    data["estimation"] = {"method": "kalman", "acceleration_model": "nominal", "encoder_bits": 20,
                          "jerk_rms_rad_s3": 1.0, "pressure_noise_pa": 2e4}
    s = load_scenario_mapping(data, "rig.toml")
    assert s.estimation.method == "kalman" and s.estimation.pressure_noise_pa == 2e4
    ctrl = make_controller("PID", s, PaperTrajectory(s.cases[0].trajectory))
    assert isinstance(ctrl, EstimatingController) and isinstance(ctrl.estimator, KalmanEstimator)


@pytest.mark.parametrize("table, message", [
    ({"method": "kalmann", "encoder_bits": 20}, "[estimation].method: must be one of"),
    ({"method": "kalman"}, "[estimation].encoder_bits: required when method is 'kalman'"),
    ({"method": "kalman", "encoder_bits": 20, "ddq_from": "model"}, "[estimation].ddq_from: 'model' needs"),
    ({"method": "kalman", "encoder_bits": 20, "jerk_rms_rad_s3": 0.0}, "jerk_rms_rad_s3: must be > 0.0"),
    ({"method": "kalman", "encoder_bits": 20, "gain": 3.0}, "unknown key(s) ['gain']"),
    ({"method": "kalman", "encoder_bits": 20.5}, "[estimation].encoder_bits: expected an integer"),
    ({"method": "kalman", "encoder_bits": 20, "rate_margin": 0.5}, "rate_margin: must be >= 1.0"),
])
def test_bad_estimation_settings_name_the_key(table, message):
    data = _paper_dict()
    data["estimation"] = table
    with pytest.raises(ConfigError) as info:
        load_scenario_mapping(data, "rig.toml")
    assert message in str(info.value)


# ---------------------------------------------------------------- numpy and scipy stay out of the steps


#: The controller's modules that design something once with numpy/scipy (an estimator's gains,
#: the spool model's discretisation); nothing else in controller/ may import them.
DESIGN_MODULES = ("estimation.py", "valve.py")
#: ... but the compiled kernels, whose state and parameters are numpy arrays (numpy only).
KERNEL_MODULES = ("kernels.py",)


def test_only_estimation_imports_numpy_or_scipy_and_only_inside_functions():
    root = Path(__file__).resolve().parents[2] / "controller"
    for path in sorted(root.glob("*.py")):
        tree = ast.parse(path.read_text())
        top_level = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            if path.name in KERNEL_MODULES and all(n.split(".")[0] != "scipy" for n in names):
                continue
            if any(n.split(".")[0] in ("numpy", "scipy") for n in names):
                assert path.name in DESIGN_MODULES, f"{path.name} imports {names}"
                assert id(node) not in top_level, f"{path.name}: module-level import of {names}"


# ---------------------------------------------------------------- closed loop on rig-like sensors


class _RigSensors:
    """q rounded to 20 bits, dq and ddq absent; the truth kept for the error."""

    def __init__(self):
        self.q_true = []

    def measure(self, plant):
        q, _dq, p1, p2, _z = plant.state
        self.q_true.append(q)
        return Measurement(_quantise(q), NAN, NAN, p1, p2, 21e6)


@pytest.mark.slow
def test_arcbf_tracks_on_rig_sensors_with_the_chosen_estimator(paper):
    """Case 1, 3 s: within 3x the paper's ideal-sensor RMS (measured 3.8e-4 deg over 3 s), no
    saturation; the PID behind the same estimator stays at its ideal-sensor level."""
    from hil.loops.inprocess import InProcessLink
    from hil.loops.lockstep import run_lockstep
    from plant_emulator.plant import HydraulicArmPlant

    s = _scenario(paper.with_valve(1e-5, "backlash"), method="kalman", acceleration_model="nominal")
    tr = PaperTrajectory(s.case("case1").trajectory)
    rms = {}
    for name in ("ARCBF", "PID"):
        ctrl = make_controller(name, s, tr)
        sensors = _RigSensors()
        q_d, sat = [], []

        def on_step(k):
            q_d.append(ctrl.signals.q_d)
            sat.append(ctrl.signals.saturated)

        run_lockstep(ctrl, InProcessLink(HydraulicArmPlant(s), sensors, 5e-4, 4), 6001, on_step=on_step)
        rms[name] = math.degrees(_rms(np.array(sensors.q_true) - np.array(q_d)))
        assert not any(sat)
    assert rms["ARCBF"] < 3 * 3.8e-4
    assert rms["ARCBF"] < rms["PID"] / 3.0
