"""Tests for hil/loops/compiled.py: the compiled offline loop gives the Python loop's run to the
last digit (metrics, clamps, saturated share, the guard's trip, the residual monitor's alarm),
its watches step as the Python classes do, and a run it cannot do goes to the Python loop."""

from __future__ import annotations

import dataclasses
import math
import random

import numpy as np
import pytest

from controller.errors import ConfigError, MeasurementError
from controller.jit import COMPILED
from controller.types import Measurement
from hil.loops import compiled as cl
from hil.loops.guard import ControllerGuardTrip, ControllerWatch, GuardParams
from hil.loops.offline import run_offline
from hil.loops.residuals import ResidualMonitor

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


def _both(scenario, case, controller, seconds, **kw):
    python = run_offline(scenario, case, controller, seconds, record=False, loop="python", **kw)
    fast = run_offline(scenario, case, controller, seconds, record=False, loop="compiled", **kw)
    return python, fast


@pytest.mark.parametrize("controller", ["ARCBF", "ARCF", "ARCB", "PID"])
@pytest.mark.parametrize("case", ["case1", "case2"])
def test_the_compiled_loop_gives_the_python_loops_metrics_exactly(paper, controller, case):
    python, fast = _both(paper, paper.case(case), controller, 0.3, residuals="watch")
    _same(python, fast)


@pytest.mark.parametrize("mode", ["backlash", "deadzone"])
def test_exactly_the_same_with_a_truth_apart_from_the_design_and_a_displaced_start(paper, mode):
    """A campaign's run: the truth's valve, mass, supply and friction drawn apart from the
    controller's model, the arm started off the trajectory (the blended reference)."""
    design = paper.with_valve(4e-5, mode)
    truth = dataclasses.replace(
        design, arm=dataclasses.replace(design.arm, mass_kg=1.15 * design.arm.mass_kg),
        supply=dataclasses.replace(design.supply, supply_pressure_pa=0.93 * design.supply.supply_pressure_pa),
        truth=dataclasses.replace(design.truth, bulk_modulus_pa=1.6e9, leakage_m3_per_s_pa=4e-12))
    displaced = dataclasses.replace(design, initial=dataclasses.replace(design.initial, q_rad=0.01))
    for controller in ("ARCBF", "PID"):
        _same(*_both(displaced, displaced.case("case1"), controller, 0.3, truth=truth, residuals="watch"))


def test_the_guards_trip_and_the_monitors_alarm_are_the_python_loops(paper):
    """A truth the model cannot explain (twice the mass, a third of the supply): the residual
    monitor alarms and the guard trips (saturation) within the run, at the same instant, for
    the same reason, with the same message."""
    truth = dataclasses.replace(paper, arm=dataclasses.replace(paper.arm, mass_kg=2.0 * paper.arm.mass_kg),
                                supply=dataclasses.replace(paper.supply,
                                                           supply_pressure_pa=0.35 * paper.supply.supply_pressure_pa))
    python, fast = _both(paper, paper.case("case2"), "ARCBF", 0.4, truth=truth, residuals="watch")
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


def test_runs_the_compiled_loop_cannot_do_go_to_the_python_loop(paper, rig):
    """The rig (an estimator, a spool, transducers), telemetry, a recording: ``auto`` runs the
    Python loop, ``compiled`` says why not."""
    with pytest.raises(ConfigError, match="compiled loop cannot run this"):
        run_offline(rig, rig.case("case1"), "ARCBF", 0.02, record=False, loop="compiled")
    with pytest.raises(ConfigError, match="recording"):
        run_offline(paper, paper.case("case1"), "ARCBF", 0.02, record=True, loop="compiled")
    auto = run_offline(rig, rig.case("case1"), "PID", 0.05, record=False)
    python = run_offline(rig, rig.case("case1"), "PID", 0.05, record=False, loop="python")
    _same(auto, python)
    with pytest.raises(ConfigError, match="loop"):
        run_offline(paper, paper.case("case1"), "ARCBF", 0.02, loop="fast")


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
