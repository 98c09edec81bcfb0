"""plant_emulator.sensors: encoder, gyro, accelerometer and transducer models of a rig."""

import copy
import dataclasses
import math
from collections import deque

import numpy as np
import pytest

from controller.params import (
    EncoderParams,
    GyroParams,
    PressureTransducerParams,
    SensorParams,
    SpoolParams,
)
from plant_emulator.plant import HydraulicArmPlant
from plant_emulator.sensors import SensorModel
from tests.plant_emulator import reference_plant, reference_sensors

PERIOD = 5e-4
SUBSTEPS = 4
H = PERIOD / SUBSTEPS


def _with_sensors(paper, **kwargs):
    return dataclasses.replace(paper, sensors=SensorParams(**kwargs))


def _u(k):
    """A command that keeps the arm moving (V)."""
    return 2.0 * math.sin(2 * math.pi * 5.0 * k * PERIOD) + (1.0 if (k // 60) % 2 else -0.5)


def _run(plant, model, n, u=_u):
    """Measure, then advance one period, n times (the lockstep order); (measurement, truth) pairs."""
    out = []
    for k in range(n):
        m = model.measure(plant)
        out.append((m, (plant.t, *plant.state, plant.acceleration())))
        plant.advance(u(k), PERIOD, SUBSTEPS)
        plant.t = (k + 1) * PERIOD
    return out


# --------------------------------------------------------------------------- ideal and legacy


def test_paper_sensors_report_the_plant_state_exactly(paper):
    plant = HydraulicArmPlant(paper)
    for m, (_t, q, dq, p1, p2, _z, ddq) in _run(plant, SensorModel(paper.sensors), 200):
        assert (m.q_rad, m.dq_rad_s, m.ddq_rad_s2, m.p1_pa, m.p2_pa, m.ps_pa) == (
            q, dq, ddq, p1, p2, paper.supply.supply_pressure_pa)
    assert plant.history is None and not plant._extended  # the ideal set needs no history


def test_legacy_sensor_keys_give_the_numbers_they_gave_before(paper):
    legacy = SensorParams(angle_noise_rad=1e-5, angle_step_rad=2e-5, rate_noise_rad_s=1e-4,
                          rate_step_rad_s=1e-5, accel_noise_rad_s2=1e-3, accel_step_rad_s2=1e-4,
                          pressure_noise_pa=1e4, pressure_step_pa=1e3, seed=42)
    scenario = dataclasses.replace(paper, sensors=legacy)
    new = [m for m, _ in _run(HydraulicArmPlant(scenario), SensorModel(legacy), 300)]
    old = [m for m, _ in _run(reference_plant.HydraulicArmPlant(scenario),
                              reference_sensors.SensorModel(legacy), 300)]
    assert new == old


# --------------------------------------------------------------------------- encoder


def test_20_bit_encoder_quantises_to_2pi_over_2_to_the_20(paper):
    params = SensorParams(encoder=EncoderParams(resolution_bits=20))
    step = 2 * math.pi / 2 ** 20
    assert params.encoder.step_rad == step == pytest.approx(5.992e-6, rel=1e-4)
    pairs = _run(HydraulicArmPlant(dataclasses.replace(paper, sensors=params)), SensorModel(params), 400)
    counts = np.array([m.q_rad / step for m, _ in pairs])
    truth = np.array([q for _, (_t, q, *_rest) in pairs])
    assert np.allclose(counts, np.round(counts), rtol=0.0, atol=1e-6)  # whole counts
    err = counts * step - truth
    assert np.max(np.abs(err)) <= step / 2 * (1 + 1e-9)
    assert np.max(np.abs(err)) > 0.4 * step  # it does round (the arm crosses many counts)
    assert len(np.unique(np.round(counts))) > 20


def test_encoder_latency_gives_the_angle_of_t_minus_latency(paper):
    """Against the plant's own trajectory: a copy of the plant integrated to t - latency exactly."""
    latency = 3e-4  # 2.4 sub-steps: between sub-step states
    params = SensorParams(encoder=EncoderParams(latency_s=latency))
    plant = HydraulicArmPlant(dataclasses.replace(paper, sensors=params))
    model = SensorModel(params)
    worst = 0.0
    moved = 0.0
    ref_q = math.nan                  # the reference of the previous period (set from k = 0 on)
    for k in range(400):
        u = _u(k)
        if k > 0:
            m = model.measure(plant)
            assert m.q_rad == model.measure(plant).q_rad  # a second read the same instant agrees
            worst = max(worst, abs(m.q_rad - ref_q))
            moved = max(moved, abs(plant.state[0] - ref_q))
        ref = copy.deepcopy(plant)  # at t_k: integrate to t_(k+1) - latency at a finer step
        ref.advance(u, PERIOD - latency, 5)
        ref_q = ref.state[0]
        plant.advance(u, PERIOD, SUBSTEPS)
        plant.t = (k + 1) * PERIOD
    assert moved > 1e-6       # the latency matters: q moves ~ a 20-bit count in 0.3 ms
    # Hermite interpolation of the RK4 sub-steps: 2e-11 here, the RK4's own error level (the
    # reference at 5 or 50 steps differs by 1e-11); linear interpolation would be off by 6e-9.
    assert worst < 1e-10


def test_encoder_latency_of_whole_periods_and_its_own_sample_period(paper):
    params = SensorParams(encoder=EncoderParams(latency_s=2 * PERIOD, sample_period_s=2 * PERIOD))
    pairs = _run(HydraulicArmPlant(dataclasses.replace(paper, sensors=params)), SensorModel(params), 200)
    q_true = [q for _, (_t, q, *_rest) in pairs]
    for k, (m, _truth) in enumerate(pairs):
        # Samples at even periods, each arriving two periods later: q of period 2 floor((k-2)/2).
        j = 2 * ((k - 2) // 2)
        assert m.q_rad == q_true[max(j, 0)], k  # before t = 0 the arm rests at q(0)


def test_absent_channels_are_nan(paper):
    params = SensorParams(channels=("q", "p1", "p2"))
    for m, (_t, q, _dq, p1, p2, _z, _ddq) in _run(HydraulicArmPlant(dataclasses.replace(
            paper, sensors=params)), SensorModel(params), 20):
        assert math.isnan(m.dq_rad_s) and math.isnan(m.ddq_rad_s2) and math.isnan(m.ps_pa)
        assert (m.q_rad, m.p1_pa, m.p2_pa) == (q, p1, p2)


# --------------------------------------------------------------------------- gyro


def test_gyro_bias_and_white_noise_statistics(paper):
    sigma_b, sigma_n = 2e-3, 5e-4
    params = SensorParams(rate_noise_rad_s=sigma_n, gyro=GyroParams(bias_sigma_rad_s=sigma_b), seed=3)
    model = SensorModel(params)
    pairs = _run(HydraulicArmPlant(dataclasses.replace(paper, sensors=params)), model, 20000,
                 u=lambda k: 0.3)
    err = np.array([m.dq_rad_s - dq for m, (_t, _q, dq, *_rest) in pairs])
    n = len(err)
    assert model.gyro_bias_rad_s != 0.0
    assert abs(err.mean() - model.gyro_bias_rad_s) < 4 * sigma_n / math.sqrt(n)
    assert err.std() == pytest.approx(sigma_n, rel=0.03)
    # Lag-1 autocorrelation of the noise ~ 0: white.
    e = err - err.mean()
    assert abs(np.dot(e[1:], e[:-1]) / np.dot(e, e)) < 4 / math.sqrt(n)
    # The bias is drawn per run: N(0, sigma_b) across seeds, fixed within a run.
    biases = np.array([SensorModel(dataclasses.replace(params, seed=s)).gyro_bias_rad_s
                       for s in range(4000)])
    assert abs(biases.mean()) < 4 * sigma_b / math.sqrt(len(biases))
    assert biases.std() == pytest.approx(sigma_b, rel=0.05)
    assert SensorModel(params).gyro_bias_rad_s == model.gyro_bias_rad_s


def test_gyro_latency_gives_the_rate_of_t_minus_latency(paper):
    params = SensorParams(gyro=GyroParams(latency_s=2 * H))  # on a sub-step: exact
    plant = HydraulicArmPlant(dataclasses.replace(paper, sensors=params))
    model = SensorModel(params)
    for k in range(100):
        plant.advance(_u(k), PERIOD, SUBSTEPS)
        plant.t = (k + 1) * PERIOD
        assert model.measure(plant).dq_rad_s == plant.history[-3][2]


# --------------------------------------------------------------------------- pressure transducers


HDA4700 = PressureTransducerParams(full_scale_pa=40e6, accuracy_fs=0.0025, rise_time_s=0.0)


def test_transducer_offset_and_gain_are_drawn_per_seed_within_the_accuracy_class():
    bound = HDA4700.accuracy_fs * HDA4700.full_scale_pa  # 0.25 % of 40 MPa = 100 kPa
    draws = []
    for seed in range(500):
        model = SensorModel(SensorParams(pressure=HDA4700, seed=seed))
        again = SensorModel(SensorParams(pressure=HDA4700, seed=seed))
        assert (model.pressure_offsets_pa, model.pressure_gain_errors) == (
            again.pressure_offsets_pa, again.pressure_gain_errors)
        for off, gain in zip(model.pressure_offsets_pa, model.pressure_gain_errors):
            for p in (0.0, 0.5 * HDA4700.full_scale_pa, HDA4700.full_scale_pa):
                assert abs(off + gain * p) <= bound
        draws.append(model.pressure_offsets_pa + model.pressure_gain_errors)
    draws = np.array(draws)
    assert len({tuple(d) for d in draws}) == 500                  # seeds differ
    assert len(set(draws[0, :3])) == 3                            # so do the three transducers
    assert np.max(np.abs(draws[:, :3])) > 0.95 * bound / 2        # the class's range is used
    assert np.max(np.abs(draws[:, 3:])) > 0.95 * HDA4700.accuracy_fs / 2


def test_transducers_apply_their_static_error_to_the_pressure(paper):
    params = SensorParams(pressure=HDA4700, seed=9)
    model = SensorModel(params)
    off, gain = model.pressure_offsets_pa, model.pressure_gain_errors
    for m, (_t, _q, _dq, p1, p2, _z, _ddq) in _run(HydraulicArmPlant(dataclasses.replace(
            paper, sensors=params)), model, 50):
        assert m.p1_pa == off[0] + (1 + gain[0]) * p1
        assert m.p2_pa == off[1] + (1 + gain[1]) * p2
        assert m.ps_pa == off[2] + (1 + gain[2]) * paper.supply.supply_pressure_pa


class _StepPlant:
    """Just the plant's history interface, with P1 stepping from 0 to 1 MPa at t = 0."""

    def __init__(self, scenario, h):
        self.scenario, self.h = scenario, h
        self.supply_pressure_pa = scenario.supply.supply_pressure_pa
        self.history = deque(maxlen=100000)
        self.history_count = self.history_epoch = 0
        self.history_window_s = 1.0
        self.t = -h
        self.state = [0.0, 0.0, 0.0, 0.0, 0.0]
        self._append()

    def require_history(self, window_s):
        pass

    def _append(self):
        self.history.append((self.t, 0.0, 0.0, self.state[2], self.state[3], 0.0))
        self.history_count += 1

    def step(self, n):
        for _ in range(n):
            self.t += self.h
            self.state = [0.0, 0.0, 1e6, 0.0, 0.0]
            self._append()

    def acceleration(self):
        return 0.0


def test_transducer_lag_step_response_is_first_order_with_tau_from_the_rise_time(paper):
    rise = 1.5e-3
    params = SensorParams(pressure=PressureTransducerParams(rise_time_s=rise))
    tau = params.pressure.time_constant_s
    assert tau == pytest.approx(rise / 2.1972, rel=1e-4)
    h = 1e-6
    plant = _StepPlant(paper, h)
    model = SensorModel(params)
    t, y = [], []
    for _ in range(4000):
        y.append(model.measure(plant).p1_pa / 1e6)
        t.append(plant.t)
        plant.step(1)
    t, y = np.array(t), np.array(y)
    # The input ramps from 0 to 1 over the first sub-step (linear between sub-steps): exact response.
    after = t >= 0.0
    exact = 1.0 - tau / h * (1.0 - np.exp(-h / tau)) * np.exp(-t[after] / tau)
    assert np.max(np.abs(y[after] - exact)) < 1e-9
    assert np.interp(tau, t, y) == pytest.approx(1.0 - math.exp(-1.0), abs=1e-3)  # 63 % at tau
    t10, t90 = np.interp(0.1, y, t), np.interp(0.9, y, t)
    assert t90 - t10 == pytest.approx(rise, rel=1e-3)


def test_transducer_lag_is_integrated_per_substep_whatever_the_sample_rate(paper):
    """Measuring every period or every third one gives the same lagged pressure at common instants."""
    params = SensorParams(pressure=PressureTransducerParams(rise_time_s=1.5e-3), channels=(
        "q", "p1", "p2"))
    scenario = dataclasses.replace(paper, sensors=params)
    every, third = HydraulicArmPlant(scenario), HydraulicArmPlant(scenario)
    m_every, m_third = SensorModel(params), SensorModel(params)
    lag_effect = 0.0
    for k in range(600):
        a = m_every.measure(every)
        if k % 3 == 0:
            b = m_third.measure(third)
            assert (a.p1_pa, a.p2_pa) == pytest.approx((b.p1_pa, b.p2_pa), rel=1e-14)
        lag_effect = max(lag_effect, abs(a.p1_pa - every.state[2]))
        for plant in (every, third):
            plant.advance(_u(k), PERIOD, SUBSTEPS)
            plant.t = (k + 1) * PERIOD
    assert lag_effect > 1e3  # Pa: the lag shows


# --------------------------------------------------------------------------- determinism


RIG = SensorParams(angle_noise_rad=1e-6, rate_noise_rad_s=1e-4, pressure_noise_pa=5e3,
                   pressure_step_pa=100.0, seed=11, channels=("q", "dq", "p1", "p2", "ps"),
                   encoder=EncoderParams(resolution_bits=20, latency_s=2e-4),
                   gyro=GyroParams(bias_sigma_rad_s=1e-3, latency_s=1e-4),
                   pressure=PressureTransducerParams(full_scale_pa=40e6, accuracy_fs=0.0025,
                                                     rise_time_s=1.5e-3))


def _rig_run(paper, params, n=300):
    scenario = dataclasses.replace(paper, sensors=params, spool=SpoolParams(
        enabled=True, natural_frequency_hz=50.0, max_rate_m_s=0.05, transport_delay_periods=1))
    return [m for m, _ in _run(HydraulicArmPlant(scenario), SensorModel(params), n)]


def test_same_seed_same_measurements_other_seed_others(paper):
    first = _rig_run(paper, RIG)
    assert first == _rig_run(paper, RIG)
    other = _rig_run(paper, dataclasses.replace(RIG, seed=12))
    assert all(a.p1_pa != b.p1_pa for a, b in zip(first[1:], other[1:]))
    assert all(math.isnan(m.ddq_rad_s2) for m in first)


def test_reset_restarts_noise_and_lag(paper):
    scenario = dataclasses.replace(paper, sensors=RIG)
    plant = HydraulicArmPlant(scenario)
    model = SensorModel(RIG)
    first = [m for m, _ in _run(plant, model, 100)]
    plant.reset()
    model.reset()
    assert [m for m, _ in _run(plant, model, 100)] == first
    assert model.history_gaps == 0


def test_a_plant_built_without_history_gets_one_from_the_first_sample(paper):
    """A sensor model that needs a history asks the plant for it; the result is the same."""
    params = SensorParams(encoder=EncoderParams(latency_s=3e-4),
                          pressure=PressureTransducerParams(rise_time_s=1.5e-3))
    late = HydraulicArmPlant(paper)  # the paper's sensors: no history
    assert late.history is None
    built = HydraulicArmPlant(dataclasses.replace(paper, sensors=params))
    assert _run(late, SensorModel(params), 200) == _run(built, SensorModel(params), 200)
    assert late.history_window_s == built.history_window_s == 3e-4
