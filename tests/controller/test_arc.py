import dataclasses
import math
import random

import numpy as np
import pytest

from controller.arc import (
    REGION_BAND,
    REGION_NEG,
    REGION_POS,
    AdaptiveRobustController,
    project_rate,
)
from controller.errors import MeasurementError
from controller.model import flow_terms
from controller.registry import make_controller
from controller.trajectory import PaperTrajectory
from controller.types import Measurement
from hil.loops.offline import run_offline


def _arc(paper, eps=1e-5, mode="backlash", **arc_overrides):
    gains = dataclasses.replace(paper.arc, **arc_overrides)
    return AdaptiveRobustController(
        arm=paper.arm, cylinder=paper.cylinder, supply=paper.supply, friction=paper.friction,
        valve=paper.valve, gains=gains, trajectory=PaperTrajectory(paper.cases[0].trajectory),
        controller_eps_m=eps, controller_valve_mode=mode)


def _region_of(ctrl, u):
    """Region of u by the model's own s() (eq. 13) at x_v = k_i u."""
    x_v = ctrl.valve.spool_gain_m_per_v * u
    s_pos = x_v + ctrl._signed_eps >= 0
    s_neg = -x_v + ctrl._signed_eps >= 0
    return REGION_BAND if s_pos == s_neg else (REGION_POS if s_pos else REGION_NEG)


# ---------------------------------------------------------------- projection, eqs. (24)-(29)


def test_projection_property_26_for_any_tau(paper):
    rng = random.Random(3)
    lo, hi = paper.arc.theta_min, paper.arc.theta_max
    gamma = paper.arc.gamma_rates
    for _ in range(2000):
        theta = [rng.uniform(a, b) for a, b in zip(lo, hi)]
        theta_hat = [rng.choice([a, b, rng.uniform(a, b)]) for a, b in zip(lo, hi)]
        tau = [rng.uniform(-1e3, 1e3) for _ in range(6)]
        total = 0.0
        for i in range(6):
            rate = gamma[i] * tau[i]
            proj = project_rate(theta_hat[i], rate, lo[i], hi[i])
            # theta_tilde_i (Gamma^-1 Proj(Gamma tau) - tau)_i, written to avoid round-off
            total += (theta_hat[i] - theta[i]) * (proj - rate) / gamma[i]
        assert total <= 0.0


def test_projection_property_29_for_any_eta(paper):
    rng = random.Random(4)
    zmin, zmax = paper.arc.z_min_rad, paper.arc.z_max_rad
    for _ in range(2000):
        z = rng.uniform(zmin, zmax)
        z_hat = rng.choice([zmin, zmax, rng.uniform(zmin, zmax)])
        eta = rng.uniform(-1, 1)
        assert (z_hat - z) * (project_rate(z_hat, eta, zmin, zmax) - eta) <= 0.0


@pytest.mark.slow
def test_estimates_stay_in_their_boxes_under_aggressive_adaptation(paper):
    """Adaptation 1e4 times faster than the paper's: the projection must still hold the box."""
    gains = dataclasses.replace(paper.arc, gamma_rates=tuple(g * 1e4 for g in paper.arc.gamma_rates),
                                gamma1=5.0, gamma2=5.0)
    scenario = dataclasses.replace(paper, arc=gains)
    result = run_offline(scenario, scenario.case("case1"), "ARCBF", duration_s=1.0)
    rec = result.recording
    for i in range(6):
        col = rec[f"theta_hat{i + 1}"]
        assert np.all(col >= gains.theta_min[i]) and np.all(col <= gains.theta_max[i])
    hit_bound = any(np.any(rec[f"theta_hat{i + 1}"] == b) for i in range(6)
                    for b in (gains.theta_min[i], gains.theta_max[i]))
    assert hit_bound, "the test should drive some estimate onto its bound"
    for key in ("z_hat1", "z_hat2"):
        assert np.all(rec[key] >= gains.z_min_rad) and np.all(rec[key] <= gains.z_max_rad)


# ---------------------------------------------------------------- alpha_2_dot


@pytest.mark.parametrize("robust", [False, True])
def test_alpha2_dot_matches_finite_difference_along_closed_loop(paper, robust):
    # eps chosen so the robust gains stay below k2 and k3: f8 ~ 7e8 makes
    # ||theta_M|| ||phi3|| ~ 1e18, hence eps3 ~ 1e35 (reading note 8)
    rb = dataclasses.replace(paper.arc.robust, enabled=robust, eps2=1e11, eps3=1e35,
                             delta1=1e3, delta2=1e3)
    scenario = dataclasses.replace(paper, arc=dataclasses.replace(paper.arc, robust=rb))
    rec = run_offline(scenario, scenario.case("case1"), "ARCBF", duration_s=2.0).recording
    dt = scenario.timing.control_period_s
    a2, a2dot = rec["alpha2"], rec["alpha2_dot"]
    numeric = (a2[2:] - a2[:-2]) / (2 * dt)
    analytic = a2dot[1:-1]
    window = slice(200, None)    # after the start-up transient
    err = numeric[window] - analytic[window]
    scale = np.sqrt(np.mean(analytic[window] ** 2))
    assert scale > 0
    assert np.sqrt(np.mean(err ** 2)) < 0.02 * scale


# ---------------------------------------------------------------- the inverse of the law (39)


@pytest.mark.parametrize("mode", ["backlash", "deadzone"])
@pytest.mark.parametrize("theta4_hat", [60.0, 100.0, 140.0])
def test_law_inverse_is_consistent_with_its_region_and_monotone(paper, mode, theta4_hat):
    """Sweep e3 (the target falls as e3 rises): u lands in its own region, monotonically.

    theta4_hat != k_t beta of the nominal k_q makes the regions meet with jumps: the
    inverse must still be monotone and never divide by zero in the deadzone band.
    """
    ctrl = _arc(paper, eps=1e-5, mode=mode)
    theta = ctrl.theta_hat
    theta[3] = theta4_hat
    ctrl.theta_hat = theta
    assert ctrl.theta_hat[3] == theta4_hat
    x1, x2, p1, p2, a2dot = 0.02, 0.01, 9.2e6, 3.0e6, 0.0
    us = []
    for e3 in np.linspace(-1e6, 1e6, 4001):
        u, model = ctrl.solve_input(x1, x2, p1, p2, a2dot, float(e3))
        assert math.isfinite(u)
        ub = ctrl._u_band
        if abs(abs(u) - ub) > 1e-12 and u != 0.0:
            assert _region_of(ctrl, u) == model.region, (u, model.region)
            # Interior solution: the modelled rate equals the law's target exactly.
            assert model.residual(u) == pytest.approx(0.0, abs=1e-9 * max(1.0, abs(model.target)))
            w = flow_terms(ctrl.valve.spool_gain_m_per_v * u, p1, p2, ctrl._signed_eps, ctrl._kq,
                           paper.supply)
            v1 = model.f6  # f6 from the region's W's equals f6 from W's at the solved u
            ac = paper.cylinder.area2_m2 / paper.cylinder.area1_m2
            from controller.model import chamber_volumes_m3
            vol1, vol2 = chamber_volumes_m3(x1, paper.arm, paper.cylinder)
            assert v1 == pytest.approx(w.w1 / vol1 + ac * w.w3 / vol2)
        us.append(u)
    assert all(b <= a + 1e-12 for a, b in zip(us, us[1:])), "u must fall as e3 rises"
    assert us[0] > ctrl._u_band and us[-1] < -ctrl._u_band
    if mode == "deadzone":
        inside = [u for u in us if 0.0 < abs(u) < ctrl._u_band]
        assert not inside, "a deadzone inverse jumps across the band"


def test_saturation_is_reported(paper):
    ctrl = _arc(paper)
    m = Measurement(q_rad=-0.1, dq_rad_s=-0.5, ddq_rad_s2=0.0, p1_pa=2e6, p2_pa=15e6, ps_pa=21e6)
    cmd = ctrl.step(1.0, m)
    assert cmd.saturated and cmd.u_v == paper.valve.u_max_v
    assert ctrl.signals.saturated and ctrl.signals.u_unsat > paper.valve.u_max_v


# ---------------------------------------------------------------- contract


@pytest.mark.parametrize("field, value", [("q_rad", math.nan), ("p1_pa", math.inf),
                                          ("q_rad", math.radians(80)), ("p2_pa", 60e6)])
def test_bad_measurements_raise_a_clear_error(paper, field, value):
    ctrl = _arc(paper)
    good = dict(q_rad=0.0, dq_rad_s=0.0, ddq_rad_s2=0.0, p1_pa=9e6, p2_pa=3e6, ps_pa=21e6)
    good[field] = value
    with pytest.raises(MeasurementError):
        ctrl.step(0.0, Measurement(**good))


def test_time_going_backwards_is_rejected(paper):
    ctrl = _arc(paper)
    m = Measurement(0.0, 0.0, 0.0, 9e6, 3e6, 21e6)
    ctrl.step(1.0, m)
    with pytest.raises(MeasurementError, match="backwards"):
        ctrl.step(0.5, m)


def test_arcb_has_no_friction_estimate_and_arcf_no_band(paper):
    tr = PaperTrajectory(paper.cases[0].trajectory)
    arcb = make_controller("ARCB", paper, tr)
    arcf = make_controller("ARCF", paper, tr)
    m = Measurement(0.001, 0.01, 0.0, 9.1e6, 3e6, 21e6)
    for k in range(50):
        arcb.step(k * 5e-4, m)
        arcf.step(k * 5e-4, m)
    assert arcb.z_hat == [0.0, 0.0]
    assert arcf.eps_m == 0.0 and arcf.z_hat != [0.0, 0.0]


def test_step_is_deterministic_and_reset_restores_state(paper):
    ctrl = _arc(paper)
    ms = [Measurement(0.001 * k, 0.01, 0.001, 9.1e6 + 1e3 * k, 3e6, 21e6) for k in range(20)]
    first = [ctrl.step(k * 5e-4, m) for k, m in enumerate(ms)]
    theta_first = list(ctrl.theta_hat)
    ctrl.reset()
    second = [ctrl.step(k * 5e-4, m) for k, m in enumerate(ms)]
    assert first == second and ctrl.theta_hat == theta_first


def test_robust_terms_oppose_the_errors(paper):
    rb = dataclasses.replace(paper.arc.robust, enabled=True, eps2=1e9, eps3=1e9, delta1=1.0, delta2=1.0)
    ctrl = _arc(paper, robust=rb)
    rng = random.Random(5)
    for _ in range(200):
        e2 = rng.uniform(-1e-3, 1e-3)
        a = ctrl._alpha2_robust(0.02, rng.uniform(-0.05, 0.05), 1e-3, -1e-3, e2)
        assert a * e2 <= 0.0


# ---------------------------------------------------------------- beyond the paper: [arc.disturbance]


def test_the_lumped_disturbances_are_off_in_the_paper_and_the_law_unchanged(paper):
    ctrl = _arc(paper)
    m = Measurement(0.001, 0.002, 0.01, 9.1e6, 3.0e6, 21e6)
    for k in range(50):
        ctrl.step(k * 5e-4, m)
    assert ctrl.d_hat == [0.0, 0.0] and ctrl.signals.d1n_hat == 0.0


@pytest.mark.slow
def test_the_mechanical_lumped_disturbance_learns_a_heavier_arm(paper):
    """The plant's arm 20 % heavier than the design's: the gravity the law leaves out is
    D1 = -0.2 m g L4 cos(q) / (A1 dx_p/dq) in load pressure. D1n_hat learns it (the
    projection holding it in its box), and the tracking error falls."""
    from controller.model import dxp_dq_m_per_rad

    dist = dataclasses.replace(paper.arc.disturbance, gamma_d1n_pa_per_rad=4e9, d1n_max_pa=5e6)
    design = dataclasses.replace(paper, arc=dataclasses.replace(paper.arc, disturbance=dist))
    truth = dataclasses.replace(paper, arm=dataclasses.replace(paper.arm, mass_kg=1.2 * paper.arm.mass_kg))
    on = run_offline(design, design.case("case1"), "ARCBF", 4.0, truth=truth)
    off = run_offline(paper, paper.case("case1"), "ARCBF", 4.0, truth=truth)
    rec = on.recording
    q = rec["q_rad"][-1]
    a = paper.arm
    expected = -(0.2 * a.mass_kg * a.gravity_m_s2 * a.l4_m * math.cos(q + a.beta0_rad)
                 / (paper.cylinder.area1_m2 * dxp_dq_m_per_rad(q, a)))
    assert rec["d1n_hat"][-1] == pytest.approx(expected, rel=0.1)
    assert np.all(np.abs(rec["d1n_hat"]) <= dist.d1n_max_pa)
    assert on.metrics["rms_deg"] < 0.2 * off.metrics["rms_deg"]
