"""Tests for hil/loops/plausibility.py: limits from the scenario and the sample monitor."""

from __future__ import annotations

import dataclasses
import math
import pickle

import pytest

from controller.errors import ArcHilError
from controller.params import load_paper_scenario
from controller.types import Measurement
from hil.loops.plausibility import (
    ImplausibleSample,
    PlausibilityLimits,
    PlausibilityMonitor,
    limits_for,
    max_rate_rad_s,
)

#: The paper run's peak joint rate [rad/s] (about).
PAPER_PEAK_RATE_RAD_S = 0.047


@pytest.fixture(scope="module")
def scenario():
    return load_paper_scenario()


@pytest.fixture(scope="module")
def period(scenario):
    return scenario.timing.control_period_s


def _with_sensors(scenario, **changes):
    return dataclasses.replace(scenario, sensors=dataclasses.replace(scenario.sensors, **changes))


def _m(q=0.0, dq=0.0, ddq=0.0, p1=10e6, p2=10e6, ps=21e6) -> Measurement:
    return Measurement(q_rad=q, dq_rad_s=dq, ddq_rad_s2=ddq, p1_pa=p1, p2_pa=p2, ps_pa=ps)


def _raises(monitor, t, m, reason) -> ImplausibleSample:
    with pytest.raises(ImplausibleSample) as exc:
        monitor.check(t, m)
    assert exc.value.reason == reason, (exc.value.reason, str(exc.value))
    return exc.value


# --------------------------------------------------------------------------- max rate and limits


def test_max_rate_is_positive_and_well_above_the_paper_run(scenario):
    """The valve's fastest joint rate is finite, positive and far above the paper run's peak."""
    rate = max_rate_rad_s(scenario)
    assert math.isfinite(rate)
    assert rate > 5 * PAPER_PEAK_RATE_RAD_S


def test_max_rate_grows_with_supply_pressure(scenario):
    """A higher supply pressure gives a higher rate (sqrt(Ps - Pr) with Pr = 0: x4 -> x2)."""
    base = max_rate_rad_s(scenario)
    sup = scenario.supply
    high = dataclasses.replace(scenario, supply=dataclasses.replace(
        sup, supply_pressure_pa=4 * sup.supply_pressure_pa))
    low = dataclasses.replace(scenario, supply=dataclasses.replace(
        sup, supply_pressure_pa=0.25 * sup.supply_pressure_pa))
    assert max_rate_rad_s(low) < base < max_rate_rad_s(high)
    if sup.return_pressure_pa == 0.0:
        assert max_rate_rad_s(high) == pytest.approx(2 * base)


def test_max_rate_grows_with_u_max(scenario):
    """The rate is proportional to the valve's whole opening k_i u_max + |eps|."""
    base = max_rate_rad_s(scenario)
    v = scenario.valve
    doubled = dataclasses.replace(scenario, valve=dataclasses.replace(v, u_max_v=2 * v.u_max_v))
    opening = v.spool_gain_m_per_v * v.u_max_v
    assert max_rate_rad_s(doubled) == pytest.approx(
        base * (2 * opening + abs(v.eps_m)) / (opening + abs(v.eps_m)))


def test_limits_of_the_paper_scenario(scenario, period):
    """The limits bracket the paper's pressures: [Pr, Ps] widened, supply minimum 70 % of Ps,
    the step the rate over one period times 1.5 plus the margin; no frozen checks."""
    lim = limits_for(scenario, period)
    assert isinstance(lim, PlausibilityLimits)
    sup = scenario.supply
    assert lim.period_s == period
    assert lim.pressure_min_pa < sup.return_pressure_pa
    assert lim.pressure_max_pa > sup.supply_pressure_pa
    assert lim.supply_min_pa == pytest.approx(0.7 * sup.supply_pressure_pa)
    assert lim.max_step_rad == pytest.approx(1.5 * lim.max_rate_rad_s * period + lim.step_margin_rad)
    assert lim.max_step_rad > PAPER_PEAK_RATE_RAD_S * period
    assert dict(lim.frozen_periods) == {}
    assert lim.tracking_limit_rad == pytest.approx(math.radians(2.0))
    assert limits_for(scenario, period, tracking_limit_rad=0.1).tracking_limit_rad == 0.1


# --------------------------------------------------------------------------- angle step


def test_angle_change_within_the_step_passes(scenario, period):
    """q moving by less than max_step_rad in one period passes, either way."""
    lim = limits_for(scenario, period)
    mon = PlausibilityMonitor(lim)
    q = 0.0
    for k in range(1, 20):
        q += 0.95 * lim.max_step_rad * (1 if k % 3 else -1)
        mon.check(k * period, _m(q=q))
    assert mon.checked == 19


def test_angle_step_above_the_limit_in_one_period_raises(scenario, period):
    """q moving by more than max_step_rad in one period raises reason angle_step."""
    lim = limits_for(scenario, period)
    mon = PlausibilityMonitor(lim)
    mon.check(0.0, _m(q=0.1))
    exc = _raises(mon, period, _m(q=0.1 + 1.05 * lim.max_step_rad), "angle_step")
    assert " q " in f" {exc} "
    _raises(mon, period, _m(q=0.1 - 1.05 * lim.max_step_rad), "angle_step")


def test_angle_step_allowed_grows_with_the_time_between_samples(scenario, period):
    """The same change spread over 100 periods passes; the allowed step scales with dt."""
    lim = limits_for(scenario, period)
    jump = 20 * lim.max_step_rad
    mon = PlausibilityMonitor(lim)
    mon.check(0.0, _m(q=0.0))
    _raises(mon, period, _m(q=jump), "angle_step")
    mon = PlausibilityMonitor(lim)
    mon.check(0.0, _m(q=0.0))
    mon.check(100 * period, _m(q=jump))
    # ... but not beyond what 100 periods allow
    _raises(mon, 200 * period, _m(q=jump + 1.05 * (1.5 * lim.max_rate_rad_s * 100 * period
                                                     + lim.step_margin_rad)), "angle_step")


def test_angle_step_dt_is_at_least_one_period(scenario, period):
    """Two samples at the same time are judged over one period, not zero."""
    lim = limits_for(scenario, period)
    mon = PlausibilityMonitor(lim)
    mon.check(1.0, _m(q=0.0))
    mon.check(1.0, _m(q=0.9 * lim.max_step_rad))


def test_angle_noise_widens_the_step(scenario, period):
    """Angle noise adds 12 sigma to the allowed step."""
    noisy = limits_for(_with_sensors(scenario, angle_noise_rad=1e-4), period)
    ideal = limits_for(scenario, period)
    assert noisy.max_step_rad == pytest.approx(ideal.max_step_rad + 12e-4)
    mon = PlausibilityMonitor(noisy)
    mon.check(0.0, _m(q=0.0))
    mon.check(period, _m(q=ideal.max_step_rad + 6e-4))


def test_reset_forgets_the_last_angle(scenario, period):
    """After reset() a jump from the old angle is not an angle step."""
    lim = limits_for(scenario, period)
    mon = PlausibilityMonitor(lim)
    mon.check(0.0, _m(q=0.0))
    mon.reset()
    mon.check(period, _m(q=0.5))


# --------------------------------------------------------------------------- pressures


def test_pressure_above_range_raises_within_passes(scenario, period):
    """P1 above pressure_max_pa raises pressure_range; at the limit it passes; P2 below the
    minimum raises too."""
    lim = limits_for(scenario, period)
    mon = PlausibilityMonitor(lim)
    mon.check(0.0, _m(p1=lim.pressure_max_pa))
    mon.check(period, _m(p1=lim.pressure_min_pa, p2=0.5 * lim.pressure_max_pa))
    exc = _raises(mon, 2 * period, _m(p1=lim.pressure_max_pa + 1e4), "pressure_range")
    assert "P1" in str(exc)
    exc = _raises(mon, 3 * period, _m(p2=lim.pressure_min_pa - 1e4), "pressure_range")
    assert "P2" in str(exc)


def test_supply_pressure_above_range_is_a_range_fault(scenario, period):
    """Ps above the range raises pressure_range naming Ps."""
    lim = limits_for(scenario, period)
    exc = _raises(PlausibilityMonitor(lim), 0.0, _m(ps=lim.pressure_max_pa + 1e5), "pressure_range")
    assert "Ps" in str(exc)


def test_supply_below_minimum_is_a_collapse_checked_before_the_range(scenario, period):
    """Ps below supply_min_pa raises supply_collapse, even when P1 is out of range as well."""
    lim = limits_for(scenario, period)
    mon = PlausibilityMonitor(lim)
    mon.check(0.0, _m(ps=lim.supply_min_pa + 1.0))
    exc = _raises(mon, period, _m(ps=lim.supply_min_pa - 1e4), "supply_collapse")
    assert "Ps" in str(exc)
    _raises(mon, 2 * period, _m(p1=lim.pressure_max_pa + 1e6, ps=0.1 * lim.supply_min_pa),
            "supply_collapse")


# --------------------------------------------------------------------------- frozen channel


def _pressure_noisy_limits(scenario, period, noise=5e3, **more):
    return limits_for(_with_sensors(scenario, pressure_noise_pa=noise, **more), period)


def test_noisy_pressures_have_a_frozen_check(scenario, period):
    """Pressure noise 5 kPa at the 1 kPa floor: P1, P2 and Ps get a frozen count of at least 3;
    the noiseless q, dq, ddq get none."""
    lim = _pressure_noisy_limits(scenario, period)
    assert set(lim.frozen_periods) == {"p1", "p2", "ps"}
    n = lim.frozen_periods["p1"]
    assert 3 <= n <= 20
    # n identical values of a 5 kPa noise at 1 kPa steps are less likely than 1e-9
    p_repeat = 1e3 / (5e3 * math.sqrt(4 * math.pi))
    assert p_repeat ** (n - 1) < 1e-9 <= p_repeat ** (n - 2)


def test_frozen_p1_raises_after_n_identical_values_not_before(scenario, period):
    """n - 1 identical P1 values pass, the n-th raises frozen_channel."""
    lim = _pressure_noisy_limits(scenario, period)
    n = lim.frozen_periods["p1"]
    mon = PlausibilityMonitor(lim)
    for k in range(n - 1):
        mon.check(k * period, _m(p1=9.5e6, p2=10e6 + 1e3 * k, ps=21e6 + 1e3 * k))
    exc = _raises(mon, (n - 1) * period, _m(p1=9.5e6, p2=10e6 + 1e3 * n, ps=21e6 + 1e3 * n),
                  "frozen_channel")
    assert "p1" in str(exc) and str(n) in str(exc)


def test_a_changing_value_resets_the_frozen_count(scenario, period):
    """A different P1 value restarts the count: n - 1 of one value, n - 1 of another pass."""
    lim = _pressure_noisy_limits(scenario, period)
    n = lim.frozen_periods["p1"]
    mon = PlausibilityMonitor(lim)
    k = 0
    for value in (9.5e6, 9.6e6, 9.5e6):
        for _ in range(n - 1):
            mon.check(k * period, _m(p1=value, p2=10e6 + 1e3 * k, ps=21e6 + 1e3 * k))
            k += 1
    _raises(mon, k * period, _m(p1=9.5e6, p2=10e6 + 1e3 * k, ps=21e6 + 1e3 * k), "frozen_channel")


def test_frozen_angle_with_angle_noise(scenario, period):
    """Angle noise gives q a frozen check: n identical q values raise naming q."""
    lim = limits_for(_with_sensors(scenario, angle_noise_rad=1e-4), period)
    n = lim.frozen_periods["q"]
    mon = PlausibilityMonitor(lim)
    for k in range(n - 1):
        mon.check(k * period, _m(q=0.2))
    exc = _raises(mon, n * period, _m(q=0.2), "frozen_channel")
    assert "q" in str(exc)


def test_ideal_sensors_are_never_frozen(scenario, period):
    """The paper's ideal sensors (no noise): identical values forever pass."""
    mon = PlausibilityMonitor(limits_for(scenario, period))
    for k in range(2000):
        mon.check(k * period, _m())
    assert mon.checked == 2000


@pytest.mark.parametrize("noise,step", [(100.0, 0.0), (1e3, 1e4)])
def test_noise_below_the_resolution_disables_the_frozen_check(scenario, period, noise, step):
    """A pressure noise below step / (2 sqrt(4 pi)) (1 kPa floor; or a coarse 10 kPa step)
    makes repeats likely: no frozen check for the pressures."""
    eff_step = max(step, 1e3)
    assert noise < eff_step / (2 * math.sqrt(4 * math.pi))
    lim = _pressure_noisy_limits(scenario, period, noise=noise, pressure_step_pa=step)
    assert not {"p1", "p2", "ps"} & set(lim.frozen_periods)
    mon = PlausibilityMonitor(lim)
    for k in range(500):
        mon.check(k * period, _m())


def test_frozen_check_starts_where_a_repeat_becomes_unlikely(scenario, period):
    """The frozen check is off while a repeat is at least even odds (step / (sigma sqrt(4 pi))
    >= 0.5, sigma <= 2 step / sqrt(4 pi), about 564 Pa at 1 kPa) and on just above it."""
    edge = 2 * 1e3 / math.sqrt(4 * math.pi)
    below = _pressure_noisy_limits(scenario, period, noise=0.97 * edge)
    above = _pressure_noisy_limits(scenario, period, noise=1.03 * edge)
    assert "p1" not in below.frozen_periods
    assert above.frozen_periods["p1"] > 20


def test_frozen_check_only_for_channels_the_sensor_set_has(scenario, period):
    """A sensor set without ps has no frozen check on ps even with pressure noise."""
    lim = _pressure_noisy_limits(scenario, period, channels=("q", "dq", "ddq", "p1", "p2"))
    assert set(lim.frozen_periods) == {"p1", "p2"}


# --------------------------------------------------------------------------- tracking limit


def test_tracking_limit_with_a_reference(scenario, period):
    """With reference q_d = 0, |q| beyond tracking_limit_rad raises tracking_limit; within passes."""
    lim = limits_for(scenario, period)
    mon = PlausibilityMonitor(lim, reference=lambda t: 0.0)
    mon.check(0.0, _m(q=0.99 * lim.tracking_limit_rad))
    mon.reset()
    mon.check(0.0, _m(q=-0.99 * lim.tracking_limit_rad))
    mon.reset()
    exc = _raises(mon, 0.0, _m(q=1.01 * lim.tracking_limit_rad), "tracking_limit")
    assert f"{math.degrees(1.01 * lim.tracking_limit_rad):+.3f}" in str(exc)
    mon.reset()
    _raises(mon, 0.0, _m(q=-1.5 * lim.tracking_limit_rad), "tracking_limit")


def test_tracking_is_against_the_reference_at_the_sample_time(scenario, period):
    """The error is q - q_d(t_s): q following a moving reference passes; the same smooth q
    fails once the reference jumps away from it."""
    lim = limits_for(scenario, period)
    ramp = lambda t: 0.01 * t
    mon = PlausibilityMonitor(lim, reference=lambda t: ramp(t) if t < 0.05 else ramp(t) + 0.1)
    for k in range(100):
        t = k * period
        mon.check(t, _m(q=ramp(t) + 0.5 * lim.tracking_limit_rad))
    _raises(mon, 100 * period, _m(q=ramp(100 * period) + 0.5 * lim.tracking_limit_rad), "tracking_limit")


def test_no_reference_no_tracking_check(scenario, period):
    """Without a reference, a q far from anything passes."""
    mon = PlausibilityMonitor(limits_for(scenario, period))
    mon.check(0.0, _m(q=0.5))
    mon.check(period, _m(q=0.5))


# --------------------------------------------------------------------------- NaN channels


def test_nan_channels_are_not_checked(scenario, period):
    """A sensor set without ps gives Ps = NaN: no collapse, no range, no frozen check on it;
    NaN P1/P2 and q are skipped too."""
    lim = _pressure_noisy_limits(scenario, period, channels=("q", "dq", "ddq", "p1", "p2"))
    mon = PlausibilityMonitor(lim, reference=lambda t: 0.0)
    nan = math.nan
    for k in range(3 * max(lim.frozen_periods.values())):
        mon.check(k * period, _m(p1=9e6 + 1e3 * k, p2=8e6 - 1e3 * k, ps=nan))
    mon.check(1.0, _m(q=nan, p1=nan, p2=nan, ps=nan))


def test_nan_angle_keeps_the_last_angle(scenario, period):
    """A NaN q does not replace the last angle: the next finite q is compared with the one before."""
    lim = limits_for(scenario, period)
    mon = PlausibilityMonitor(lim)
    mon.check(0.0, _m(q=0.0))
    mon.check(period, _m(q=math.nan))
    _raises(mon, period, _m(q=2 * lim.max_step_rad), "angle_step")


# --------------------------------------------------------------------------- the error


def _all_faults(scenario, period):
    """One ImplausibleSample of each reason."""
    out = {}
    lim = limits_for(scenario, period)
    mon = PlausibilityMonitor(lim)
    mon.check(0.0, _m(q=0.0))
    out["angle_step"] = _raises(mon, period, _m(q=0.1), "angle_step")
    out["pressure_range"] = _raises(PlausibilityMonitor(lim), 0.0, _m(p1=-5e6), "pressure_range")
    out["supply_collapse"] = _raises(PlausibilityMonitor(lim), 0.0, _m(ps=1e6), "supply_collapse")
    out["tracking_limit"] = _raises(PlausibilityMonitor(lim, lambda t: 0.0), 0.0, _m(q=0.2), "tracking_limit")
    flim = _pressure_noisy_limits(scenario, period)
    mon = PlausibilityMonitor(flim)
    with pytest.raises(ImplausibleSample) as exc:
        for k in range(flim.frozen_periods["p1"] + 1):
            mon.check(k * period, _m(p1=9.5e6, p2=10e6 + 1e3 * k, ps=21e6 + 1e3 * k))
    out["frozen_channel"] = exc.value
    return out


def test_every_implausible_sample_is_a_one_line_arc_hil_error(scenario, period):
    """Each reason's error is an ArcHilError whose message is one line with its numbers."""
    faults = _all_faults(scenario, period)
    assert set(faults) == {"angle_step", "pressure_range", "supply_collapse", "tracking_limit",
                           "frozen_channel"}
    for reason, exc in faults.items():
        msg = str(exc)
        assert isinstance(exc, ArcHilError)
        assert exc.reason == reason
        assert msg and "\n" not in msg, msg
        assert any(ch.isdigit() for ch in msg), msg
    assert "q moved" in str(faults["angle_step"]) and f"{math.degrees(0.1):+.4f}" in str(faults["angle_step"])
    assert "P1 = -5.000 MPa" in str(faults["pressure_range"])
    assert "Ps = 1.000 MPa" in str(faults["supply_collapse"])
    assert "+11.459" in str(faults["tracking_limit"])
    assert "p1 = 9500000" in str(faults["frozen_channel"])


def test_implausible_sample_pickles(scenario, period):
    """An ImplausibleSample survives a pickle round trip with its reason and message
    (controller/errors.py: every project error crosses process boundaries)."""
    exc = _all_faults(scenario, period)["angle_step"]
    back = pickle.loads(pickle.dumps(exc))
    assert back.reason == "angle_step" and str(back) == str(exc)


def test_in_real_time_a_burst_after_a_stall_is_not_an_angle_step():
    """Samples received 2 ms apart may have been measured up to the sensor timeout apart (a
    backlog delivered in a burst after a stall, seen in a 30 min soak): real time allows for it."""
    import math as _math

    from controller.params import load_paper_scenario as _paper
    from controller.types import Measurement as _M
    from hil.loops.plausibility import ImplausibleSample as _Bad
    from hil.loops.plausibility import PlausibilityMonitor as _Mon
    from hil.loops.plausibility import limits_for as _limits

    nan = _math.nan
    def m(q):
        return _M(q_rad=q, dq_rad_s=nan, ddq_rad_s2=nan, p1_pa=nan, p2_pa=nan, ps_pa=nan)
    paper = _paper()
    jump = 0.6 * _limits(paper, 1e-3).max_rate_rad_s * 0.035      # 35 ms of fast motion
    lockstep = _Mon(_limits(paper, 1e-3))
    lockstep.check(0.0, m(0.0))
    with pytest.raises(_Bad):
        lockstep.check(0.002, m(jump))
    realtime = _Mon(_limits(paper, 1e-3, sample_age_s=0.05))
    realtime.check(0.0, m(0.0))
    realtime.check(0.002, m(jump))
    with pytest.raises(_Bad):                                       # a spike is still one
        realtime.check(0.004, m(jump + 0.1))
