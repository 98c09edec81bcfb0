"""The plant's compiled kernels against the model functions they stand for."""

from __future__ import annotations

import math

import pytest

from controller.model import friction_n, valve_flows_piecewise_m3_s
from plant_emulator import kernels


@pytest.fixture(scope="module")
def params(paper):
    return kernels.pack_parameters(paper, paper.supply.supply_pressure_pa)


def test_the_kernels_are_compiled():
    assert kernels.COMPILED
    assert type(kernels.rk4_substeps).__name__ == "CPUDispatcher"


@pytest.mark.parametrize("x2", [0.0, 1e-9, -3e-8, 1e-6, -2e-4, 0.01, -0.3, 2.0])
def test_friction_n_is_the_model_s_to_the_last_digit(paper, params, x2):
    assert kernels.friction_n(x2, params) == friction_n(x2, paper.friction)


@pytest.mark.parametrize("mode", ["backlash", "deadzone"])
@pytest.mark.parametrize("x_v", [-2e-4, -1e-5, -3e-6, 0.0, 4e-6, 1e-5, 5e-4])
def test_valve_flows_match_eq_10_region_by_region(paper, mode, x_v):
    scenario = paper.with_valve(1e-5, mode)
    p = kernels.pack_parameters(scenario, scenario.supply.supply_pressure_pa)
    got = kernels.valve_flows(x_v, 8e6, 4e6, p)
    want = valve_flows_piecewise_m3_s(x_v, 8e6, 4e6, 1e-5, mode,
                                      scenario.valve.flow_gain_m2_per_s_sqrt_pa, scenario.supply)
    assert got == pytest.approx(want, rel=1e-12, abs=1e-18)


def test_rk4_substeps_is_n_single_substeps(params):
    state = (0.1, 0.01, 8e6, 4e6, 1e-4)
    many = kernels.rk4_substeps(0.0, *state, 2e-5, 1.25e-4, 4, params)
    t, *x = 0.0, *state
    x = list(state)
    clamps = 0
    for _ in range(4):
        t, *x, n1, n2 = kernels.rk4_substeps(t, *x, 2e-5, 1.25e-4, 1, params)
        clamps += n1 + n2
    assert many[:6] == (t, *x) and many[6] + many[7] == clamps


def test_pressures_are_clamped_and_counted(params):
    # the arm rising at 1 rad/s with an empty forward chamber would pull P1 below Pr = 0
    *_, p1, p2, _z, n1, n2 = kernels.rk4_substeps(0.0, 0.1, 1.0, 0.0, 4e6, 0.0, 0.0, 1.25e-4, 4,
                                                 params)
    assert p1 == params[kernels.P_PR] and n1 > 0 and n2 == 0 and not math.isnan(p2)


def test_a_plant_compiles_its_kernels_before_it_runs():
    """Constructing a plant compiles (or loads) every kernel for the types it passes; a run
    then compiles nothing more (a compilation inside a running loop took 3 s once)."""
    from pathlib import Path

    from controller.params import load_scenario
    from plant_emulator.plant import HydraulicArmPlant

    rig = load_scenario(Path(__file__).resolve().parents[2] / "controller" / "scenarios" / "rig.toml")
    plant = HydraulicArmPlant(rig)                 # spool dynamics, a delay, a history
    names = ("rk4_substeps", "rk4_spool_substep", "derivatives", "valve_flows", "friction_n")
    before = {n: len(getattr(kernels, n).signatures) for n in names}
    assert all(before.values())
    for k in range(20):
        plant.advance(0.5 if k % 2 else -0.5, 1e-3, 8)
    plant.acceleration()
    plant.flows(1e-5, 8e6, 4e6)
    assert {n: len(getattr(kernels, n).signatures) for n in names} == before


def test_bristle_filter_is_eq_7_solved_step_by_step(paper, params):
    """z <- g + (z - g) exp(-N h) with the rate held over each step, from z(0) = g(dq(0))."""
    import numpy as np

    t = np.arange(0.0, 2.0, 1e-3)
    dq = 0.05 * np.sin(2.0 * np.pi * 0.7 * t)
    z, dz, decay = (np.empty_like(t) for _ in range(3))
    kernels.bristle_filter(t, dq, z, dz, decay, params)
    zk, decayed = dq[0] / friction_n(dq[0], paper.friction), 0.0
    for k in range(len(t)):
        n = friction_n(dq[k], paper.friction)
        assert z[k] == pytest.approx(zk, rel=1e-12, abs=1e-18)
        assert dz[k] == pytest.approx(dq[k] - n * zk, rel=1e-9, abs=1e-15)
        assert decay[k] == pytest.approx(decayed, rel=1e-12)
        if k + 1 < len(t):
            g = dq[k] / n
            zk = g + (zk - g) * math.exp(-n * 1e-3)
            decayed += n * 1e-3
