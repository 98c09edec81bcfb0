"""The controller guard (hil/loops/guard.py): its watches, its policies, the bumpless hand-over,
and no trip where the law is healthy."""

import dataclasses
import math

import numpy as np
import pytest

from controller.registry import make_controller
from controller.trajectory import PaperTrajectory
from controller.types import Measurement
from hil.loops.guard import ControllerGuardTrip, ControllerWatch, GuardedController, guarded
from hil.loops.offline import run_offline

R = dataclasses.replace


def _paper_gains_static(rig):
    """The issue's case: rig.toml as it was on main (the static law) with the paper's gains,
    which limit-cycle against the 50 Hz spool (on main saturated from 0.058 s, 88 % of Case 1;
    from 0.048 s since the estimator starts at rest with ddq = 0 too)."""
    arc = R(rig.arc, k1_per_s=200.0, k2_pa_s_per_rad=5e7, k3_per_s=80.0,
            valve=R(rig.arc.valve, model="static"),
            disturbance=R(rig.arc.disturbance, gamma_d1n_pa_per_rad=0.0, gamma_d2n_per_s2=0.0))
    return R(rig, arc=arc, estimation=R(rig.estimation, pressure_observer_hz=0.0)).with_valve(1e-5, "backlash")


def test_the_watch_finds_sustained_saturation_and_a_limit_cycle():
    watch = ControllerWatch(1e-3, 10.0)
    assert all(watch.update(k * 1e-3, 0.5, False) is None for k in range(500))
    hits = [watch.update(0.5 + k * 1e-3, 10.0, True) for k in range(100)]   # a step to the rail
    first = next(i for i, h in enumerate(hits) if h)
    assert hits[first][0] == "saturation" and 20 <= first <= 60     # ~36 ms of a 0.1 s window
    watch.reset()
    assert all(watch.update(k * 1e-3, 0.5 if k < 100 else 8.0, False) is None for k in range(500))
    watch.reset()
    hits = [watch.update(k * 1e-3, 4.0 * math.sin(2 * math.pi * 30 * k * 1e-3), False) for k in range(300)]
    assert next(h for h in hits if h)[0] == "limit_cycle"


def test_an_estimate_that_runs_to_its_bound_and_stays_is_pinned():
    watch = ControllerWatch(1e-3, 10.0)
    # starts at its bound and stays: not pinned (theta6_hat = 0 = theta6_min)
    assert all(watch.update(k * 1e-3, 0.0, False, ((0.0, 0.0, 1.0, 0.0),)) is None for k in range(2000))
    watch.reset()
    values = [0.5 - 0.5 * min(1.0, k / 500) for k in range(7000)]      # travels from mid-box to 0
    hits = [watch.update(k * 1e-3, 0.0, False, ((v, 0.0, 1.0, 0.5),)) for k, v in enumerate(values)]
    first = next(i for i, h in enumerate(hits) if h)
    assert hits[first][0] == "adaptation_pinned" and first == pytest.approx(5500, abs=2)
    watch.reset()                                     # at the bound for 4 s, then away: no trip
    values = [0.0 if 500 <= k < 4500 else 0.5 for k in range(7000)]
    assert all(watch.update(k * 1e-3, 0.0, False, ((v, 0.0, 1.0, 0.5),)) is None for k, v in enumerate(values))


@pytest.mark.slow
def test_the_campaign_sample_whose_truth_sits_near_a_bound_does_not_trip():
    """The shipped robustness campaign's one trip with a pinned watch of 1 s: LuGre sigma0 at 91 %
    of theta1's box, theta1_hat at its bound in stretches up to a second, ARCBF 2x the PID."""
    from controller.params import load_scenario_mapping
    from hil.campaign.spec import load_campaign, shipped_campaign_path

    run = load_campaign(shipped_campaign_path("robustness")).run("1d0e22916fc048b1")
    scenario = load_scenario_mapping(run.mapping, "sample 52")
    result = run_offline(scenario, scenario.case(run.case), run.controller, run.duration_s,
                         record=False, fallback="watch")
    assert result.guard is None


@pytest.mark.slow
def test_the_issues_limit_cycle_is_handed_to_the_pid_in_time_and_tracked_like_it(rig):
    """Measured on main: the paper's gains on rig.toml saturate from 0.058 s, |e| past 0.01 deg
    at 0.27 s. The guard must switch within 0.2 s of the first saturation, with |e| < 0.01 deg
    at the switch, and the arm then track with the PID's accuracy."""
    scenario = _paper_gains_static(rig)
    watched = run_offline(scenario, scenario.case("case1"), "ARCBF", 6.0, fallback="watch")
    sat = watched.recording["saturated"] > 0
    first_saturation = watched.recording["t_s"][np.argmax(sat)]
    assert 0.04 < first_saturation < 0.07 and sat.mean() > 0.8      # the limit cycle, unguarded
    result = run_offline(scenario, scenario.case("case1"), "ARCBF", 8.0, fallback="pid")
    trip = result.guard
    assert trip is not None and trip.policy == "pid"
    assert trip.t_s <= first_saturation + 0.2
    rec = result.recording
    t, e_deg = rec["t_s"], np.degrees(rec.tracking_error_rad())
    assert abs(e_deg[np.searchsorted(t, trip.t_s)]) < 0.01
    assert result.saturated_fraction == 0.0
    pid = run_offline(scenario, scenario.case("case1"), "PID", 8.0)
    e_pid = np.degrees(pid.recording.tracking_error_rad())
    # the 40 ms of limit cycle left the pressures off their balance: the PID (no pressure
    # feedback) takes a few seconds to work it off, the arm within 1.5 times the PID's largest
    # error over the case meanwhile; then it tracks as the PID does on its own
    pid_case = run_offline(scenario, scenario.case("case1"), "PID", record=False)  # all 20 s
    assert np.abs(e_deg).max() < 1.5 * pid_case.metrics["max_abs_deg"]
    late = t >= 5.0
    rms, rms_pid = np.sqrt(np.mean(e_deg[late] ** 2)), np.sqrt(np.mean(e_pid[late] ** 2))
    assert rms == pytest.approx(rms_pid, rel=0.1)
    assert np.isnan(rec["theta_hat1"][t > trip.t_s]).all()   # the PID's signals from the switch on


def test_the_hand_over_is_bumpless(rig):
    """The PID's first command is the command in force (averaged: in a limit cycle it swings)."""
    scenario = _paper_gains_static(rig)
    traj = PaperTrajectory(scenario.case("case1").trajectory)
    guard = GuardedController(make_controller("ARCBF", scenario, traj), scenario, "pid")
    m = Measurement(0.0, 0.0, 0.0, 9.1e6, 3.0e6, 21e6)
    guard.primary.step(0.0, m)                        # the law anchored its reference
    for k in range(200):                              # the watch fed a limit cycle directly
        u = 6.0 * math.sin(2 * math.pi * 30 * k * 1e-3) + 0.4
        found = guard.watch.update(k * 1e-3, u, False)
        if found:
            break
    guard._last_u = guard.watch.u_mean_v             # what step() takes at a trip
    guard.fallback = guard._make_fallback(0.2, m)
    command = guard._fallback_step(0.2, m)
    assert command.u_v == pytest.approx(guard.watch.u_mean_v, abs=1e-9)
    assert abs(guard.watch.u_mean_v) < 1.5            # the swings averaged out, not a rail


@pytest.mark.parametrize("policy", ["hold", "fault", "watch"])
def test_the_other_policies(rig, policy):
    scenario = _paper_gains_static(rig)
    if policy == "fault":
        with pytest.raises(ControllerGuardTrip, match="limit_cycle|saturation"):
            run_offline(scenario, scenario.case("case1"), "ARCBF", 1.0, fallback="fault")
        return
    result = run_offline(scenario, scenario.case("case1"), "ARCBF", 1.0, fallback=policy)
    assert result.guard is not None and result.guard.policy == policy
    u = result.recording["u_v"]
    after = result.recording["t_s"] > result.guard.t_s
    if policy == "hold":
        assert np.all(u[after] == 0.0)
    else:
        assert result.saturated_fraction > 0.5      # watched only: the limit cycle goes on


def test_the_pid_and_the_off_policy_are_not_guarded(paper):
    traj = PaperTrajectory(paper.case("case1").trajectory)
    pid = make_controller("PID", paper, traj)
    assert guarded(pid, paper, "pid") is pid
    arc = make_controller("ARCBF", paper, traj)
    assert guarded(arc, paper, "off") is arc and isinstance(guarded(arc, paper, "pid"), GuardedController)


@pytest.mark.slow
@pytest.mark.parametrize("case, eps, mode", [("case1", 1e-5, "backlash"), ("case2", 1e-5, "backlash"),
                                             ("case1", 1e-4, "deadzone")])
def test_no_trip_where_the_law_is_healthy(paper, rig, case, eps, mode):
    """The paper's runs (a deadzone of 1e-4 m: the inverse jumps across its 1 V band at every
    reversal) and the rig's: the guard watches and never trips."""
    for scenario in (paper, rig):
        s = scenario.with_valve(eps, mode)
        assert run_offline(s, s.case(case), "ARCBF", 6.0, record=False, fallback="fault").guard is None
