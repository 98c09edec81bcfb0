"""The checks name each commissioning mistake, and nothing on a rig that is the scenario (or
close to it: an arm and a valve not quite the file's)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.commissioning.checks import CHECK_NAMES, fit_spool, spool_response
from plant_emulator.faults import fault, schedule
from tests.hil.commissioning.helpers import problems_offline, varied


def test_the_shipped_rig_has_no_problem_over_seeds(rig):
    for seed in (0, 3, 11):
        problems, checks = problems_offline(rig, varied(rig, sensors={"seed": seed}))
        assert problems == [], [checks[p].line() for p in problems]
    assert list(checks) == list(CHECK_NAMES)


@pytest.mark.parametrize("mistake, faults, expected, words", [
    ("swapped P1/P2", [fault("swapped", 0.0, channel="p1", other="p2")], "channels", "P1/P2 swapped"),
    ("supply on P2's port", [fault("swapped", 0.0, channel="p2", other="ps")], "channels", "P2/Ps swapped"),
    ("encoder reversed", [fault("inverted", 0.0, channel="q")], "polarity", "encoder is reversed"),
    ("encoder 2x", [fault("scale", 0.0, channel="q", factor=2.0)], "scale", "2.00x"),
    ("encoder 1/4", [fault("scale", 0.0, channel="q", factor=0.25)], "scale", "0.25x"),
    ("angle 20 ms late", [fault("latency", 0.0, channel="q", latency_s=0.02)], "latency", "+20."),
    ("P1 30 ms late", [fault("latency", 0.0, channel="p1", latency_s=0.03)], "latency", "P1 answers"),
    ("P1 offset 2 % FS", [fault("bias", 0.0, channel="p1", value=0.8e6)], "balance", "P1 offset of +0.7"),
    ("Ps offset -2 % FS", [fault("bias", 0.0, channel="ps", value=-0.8e6)], "supply", "-2.1"),
])
def test_each_mistake_is_named_by_its_check_alone(rig, mistake, faults, expected, words):
    problems, checks = problems_offline(rig, faults=schedule(*faults))
    assert problems == [expected], [checks[p].line() for p in problems]
    assert words in checks[expected].line()


def test_a_slower_spool_is_fitted_and_named(rig):
    slow = varied(rig, spool={"natural_frequency_hz": 35.0})
    problems, checks = problems_offline(rig, truth=slow)
    assert problems == ["spool"]
    values = checks["spool"].values
    assert values["f_n_hz"] == pytest.approx(35.0, rel=0.02)
    assert values["delay_periods"] == rig.spool.transport_delay_periods


def test_valve_ports_reversed_are_told_from_swapped_transducers(rig):
    """Both pressures and the angle move the wrong way: the valve, not the transducers nor
    the encoder (played as P1/P2 swapped plus the encoder reversed: the same readings)."""
    faults = schedule(fault("swapped", 0.0, channel="p1", other="p2"), fault("inverted", 0.0, channel="q"))
    problems, checks = problems_offline(rig, faults=faults)
    assert "channels" in problems and "valve's ports are reversed" in checks["channels"].finding
    assert "encoder is reversed" not in checks["polarity"].finding


@pytest.mark.parametrize("change", [
    {"arm": {"inertia_kg_m2": 1.3e5}, "truth": {"bulk_modulus_pa": 1.2e9}},
    {"valve": {"flow_gain_m2_per_s_sqrt_pa": 1.25e-3}, "truth": {"leakage_m3_per_s_pa": 1.2e-11}},
    {"truth": {"bulk_modulus_pa": 4.5e8, "sigma2_nm_s_per_rad": 4.0e5}, "spool": {"damping_ratio": 0.82}},
    {"initial": {"q_rad": math.radians(12.0), "p2_pa": 5.0e6}, "spool": {"natural_frequency_hz": 54.0}},
])
def test_a_rig_close_to_the_scenario_passes(rig, change):
    """Arms and valves inside what the checks allow, none of them a shipped scenario."""
    truth = varied(rig, **change, sensors={"seed": 17})
    problems, checks = problems_offline(rig, truth=truth)
    assert problems == [], [checks[p].line() for p in problems]


def test_a_heavier_arm_is_a_load_the_balance_names(rig):
    problems, checks = problems_offline(rig, truth=varied(rig, arm={"mass_kg": 1.15e4}))
    assert problems == ["balance"]
    assert "load +1" in checks["balance"].fix


def test_the_spool_fit_recovers_its_own_response():
    u = np.concatenate([np.zeros(50), np.full(200, 2.0), np.zeros(200), np.full(100, -1.0), np.zeros(100)])
    x = spool_response(u, 1e-4, 42.0, 0.55, 2, 1e-3)
    fit = fit_spool(u, x, 1e-4, 1e-3)
    assert fit["f_n_hz"] == pytest.approx(42.0, rel=1e-3)
    assert fit["zeta"] == pytest.approx(0.55, rel=1e-3)
    assert fit["delay_periods"] == 2


def test_a_real_time_log_is_judged_on_the_period_grid(rig):
    """Late periods and repeated samples (as over a busy hub): the samples resampled onto the
    control period's grid, the command held, and the shipped rig still passes."""
    from hil.commissioning.checks import judge, on_period_grid
    from tests.hil.commissioning.helpers import pulse_offline

    program = pulse_offline(rig)
    log = program.log
    rng = np.random.default_rng(3)
    keep = rng.choice(len(log["t_s"]), size=int(0.9 * len(log["t_s"])), replace=False)
    edges = np.flatnonzero(np.diff(log["u_v"])) + 1             # a command that went out is logged
    keep = np.unique(np.concatenate([[0], keep, edges]))
    jittered = {k: v[keep] for k, v in log.items()}
    jittered["t_s"] = jittered["t_s"] + rng.uniform(0.0, 2e-4, len(keep))
    jittered["t_s"][0] = log["t_s"][0]
    grid = on_period_grid(jittered, rig.timing.control_period_s)
    assert np.allclose(np.diff(grid["t_s"]), rig.timing.control_period_s)
    assert on_period_grid(log, rig.timing.control_period_s) is log
    checks, _ = judge(jittered, rig, program.plan)
    assert [c.line() for c in checks if not c.ok] == []


def test_a_run_cut_short_skips_what_it_cannot_judge(rig):
    from hil.commissioning.checks import judge
    from tests.hil.commissioning.helpers import pulse_offline

    program = pulse_offline(rig)
    short = {k: v[:550] for k, v in program.log.items()}          # stopped 0.05 s into the pulse
    checks, _ = judge(short, rig, program.plan, aborted="the run stopped after 0.55 s")
    by = {c.name: c for c in checks}
    assert not by["envelope"].ok and "metrics.json" in by["envelope"].fix
    assert all(by[n].skipped for n in ("channels", "polarity", "scale", "latency", "spool"))
    assert by["supply"].ok and by["balance"].ok                   # the rest was long enough


def test_a_starved_real_time_run_leaves_the_timing_checks_unjudged(rig):
    """A host that missed deadlines shifts samples against commands by milliseconds: the
    latency and spool checks say so (SKIP, the host's figures), the others still judge,
    and a mistake the timing does not hide is still named."""
    from hil.commissioning.checks import judge
    from tests.hil.commissioning.helpers import pulse_offline

    program = pulse_offline(rig)
    why = "the loop missed 40.3 % of its deadlines (over 5 %)"
    checks, _ = judge(program.log, rig, program.plan, realtime=True, host_timing=why)
    by = {c.name: c for c in checks}
    assert by["latency"].skipped and by["spool"].skipped and why in by["latency"].finding
    assert "SKIP" in by["spool"].line()
    assert not any(by[n].skipped for n in ("channels", "polarity", "scale", "supply", "balance"))
    swapped = pulse_offline(rig, faults=schedule(fault("swapped", 0.0, channel="p1", other="p2")))
    checks, _ = judge(swapped.log, rig, swapped.plan, realtime=True, host_timing=why)
    assert [c.name for c in checks if not c.ok] == ["channels"]


def test_the_host_timing_is_named_from_the_nodes_metrics():
    from hil.commissioning.checks import Tolerances, host_timing_problem

    healthy = {"timing": {"deadline_miss_rate": 0.01, "samples": 2000, "repeated_samples": 20},
               "emulator": {"ticks": 2000, "missed_sensor_deadlines": 30}}
    assert host_timing_problem(healthy) is None
    assert host_timing_problem({}) is None                       # lockstep, or no figures
    loop = host_timing_problem({"timing": {"deadline_miss_rate": 0.403}})
    assert "the loop missed 40.3 %" in loop and "lockstep" in loop
    starved = host_timing_problem({**healthy, "emulator": {"ticks": 2000, "missed_sensor_deadlines": 480}})
    assert "emulated rig missed 24.0 %" in starved and "loop" not in starved
    repeated = host_timing_problem({"timing": {"samples": 1000, "repeated_samples": 300}})
    assert "30.0 % of its periods had no fresh sample" in repeated
    assert host_timing_problem(healthy, Tolerances(realtime_miss_limit=0.005)) is not None
