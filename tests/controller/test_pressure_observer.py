"""The model-based pressure observer (controller/pressure_observer.py) on the rig's quantised,
noisy transducers."""

import dataclasses

import numpy as np
import pytest

from controller.pressure_observer import ChamberModel, PressureObserver
from hil.loops.offline import run_offline

R = dataclasses.replace


def test_the_chamber_model_is_the_plants_eq_9(paper):
    """With the true theta and the plant's own k_q, (O1) is the plant's dP1/dt, dP2/dt."""
    from plant_emulator.plant import HydraulicArmPlant

    plant = HydraulicArmPlant(paper)
    model = ChamberModel(paper, paper.valve.flow_gain_m2_per_s_sqrt_pa, paper.valve.signed_eps_m)
    for q, dq, p1, p2, x_v in [(0.1, 0.02, 9e6, 3e6, 2e-4), (0.5, -0.05, 12e6, 4e6, -3e-4),
                               (0.0, 0.0, 9.1e6, 3e6, 5e-6)]:
        d = plant.derivatives_at_spool(0.0, (q, dq, p1, p2, 0.0), x_v)
        r1, r2 = model.rates(model.geometry(q), dq, p1, p2, x_v, plant.true_theta)
        assert r1 == pytest.approx(d[2], rel=1e-9) and r2 == pytest.approx(d[3], rel=1e-9)


@pytest.mark.slow
def test_the_observed_pressures_are_smoother_than_the_transducers_and_as_close(rig):
    """On the rig scenario (40 kPa steps, 6.7 kPa noise, a 0.68 ms lag), the observer's load
    pressure changes a third as much from one period to the next as the measured one (its
    correction gain at 30 Hz is 1 - exp(-4 pi 30 T) = 0.31), and stays as close."""
    result = run_offline(rig, rig.case("case1"), "ARCBF", 4.0)
    rec = result.recording
    ac = rig.cylinder.area2_m2 / rig.cylinder.area1_m2
    measured = rec["p1_pa"] - ac * rec["p2_pa"]
    # rebuild the observer on the recorded measurements, with the recorded spool
    obs = PressureObserver(rig, rig.estimation.pressure_observer_hz)
    theta = rig.arc.theta_hat0
    observed = []
    for k in range(len(rec)):
        p1, p2 = obs.update(1e-3 if k else 0.0, rec["q_rad"][k], rec["dq_law_rad_s"][k - 1] if k else 0.0,
                            rec["spool_position_m"][k - 1] if k else rec["spool_position_m"][0],
                            rec["spool_position_m"][k], rec["p1_pa"][k], rec["p2_pa"][k], theta)
        observed.append(p1 - ac * p2)
    observed = np.array(observed)[500:]
    measured = measured[500:]
    step_obs = np.mean(np.abs(np.diff(observed)))
    step_meas = np.mean(np.abs(np.diff(measured)))
    assert step_obs < 0.4 * step_meas
    assert np.sqrt(np.mean((observed - measured) ** 2)) < 30e3     # within the transducers' noise


def test_a_constant_model_error_goes_to_the_extended_state(paper):
    """A flow the model does not know (a leak of 2e-6 m^3/s into chamber 1): the observer's
    pressure still converges to the measured one, and d1 takes the leak's rate."""
    obs = PressureObserver(paper, 20.0)
    theta = list(paper.truth.theta(paper.valve))
    model = obs.model
    geometry = model.geometry(0.0)
    leak_rate = 7e8 / geometry[2] * 2e-6                 # beta / V1 x the leak flow
    p1, p2 = 9.1e6, 3.0e6
    obs.update(0.0, 0.0, 0.0, 0.0, 0.0, p1, p2, theta)
    for _ in range(3000):
        r1, r2 = model.rates(geometry, 0.0, p1, p2, 0.0, theta)
        p1 += 1e-3 * (r1 + leak_rate)
        p2 += 1e-3 * r2
        obs.update(1e-3, 0.0, 0.0, 0.0, 0.0, p1, p2, theta)
    assert obs.p1 == pytest.approx(p1, abs=50.0)
    assert obs.d1 == pytest.approx(leak_rate, rel=0.02)


def test_a_gap_of_many_periods_is_predicted_period_by_period(rig):
    """A starved real-time loop's sample 80 ms after the last, the spool wide open into chamber
    1 and the chamber at the supply: the observer stays at the supply, where one Euler step over
    the whole gap (what it took before) lands 20 % past it from rest (in a starved test run,
    with the extended states of a saturating command, past 1.5 Ps, the law's limit of a
    physical pressure: FAULT measurement_error)."""
    from controller import kernels

    ps = rig.supply.supply_pressure_pa
    x_open = 0.9 * rig.valve.spool_gain_m_per_v * rig.valve.u_max_v      # 90 % of the stroke
    theta = list(rig.arc.theta_hat0)

    def after_gap(period_s):
        obs = PressureObserver(rig, rig.estimation.pressure_observer_hz)
        m = obs.model
        obs.update(0.0, 0.0, 0.0, x_open, x_open, 0.9 * ps, 0.3 * ps, theta)    # the start
        OB = obs._OB.copy()
        return kernels.pressure_observer_update(
            0.08, 0.0, 0.0, x_open, x_open, ps, 0.3 * ps, theta[3], theta[4], theta[5], m.k_i, m.kq,
            m.signed_eps, obs.substeps, period_s, obs.l1, obs.l2, m._P, OB)[0]

    one_step = after_gap(1.0)                   # a "period" of 1 s: one step over the 80 ms
    assert one_step > 1.15 * ps
    obs = PressureObserver(rig, rig.estimation.pressure_observer_hz)
    obs.update(0.0, 0.0, 0.0, x_open, x_open, 0.9 * ps, 0.3 * ps, theta)
    p1, _p2 = obs.update(0.08, 0.0, 0.0, x_open, x_open, ps, 0.3 * ps, theta)
    assert p1 == after_gap(rig.timing.control_period_s) and 0.95 * ps < p1 <= 1.01 * ps
