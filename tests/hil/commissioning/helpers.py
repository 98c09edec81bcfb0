"""Commissioning runs offline: the pulse program against the truth plant in process."""

from __future__ import annotations

import dataclasses

from controller.params import Scenario
from hil.commissioning.checks import judge
from hil.commissioning.program import PulsePlan, PulseProgram
from hil.loops.inprocess import InProcessLink
from plant_emulator.plant import HydraulicArmPlant
from plant_emulator.sensors import SensorModel


def pulse_offline(scenario: Scenario, truth: Scenario | None = None, faults=None,
                  plan: PulsePlan | None = None) -> PulseProgram:
    """The pulse program run against ``truth`` (default the scenario) with ``faults``."""
    truth = scenario if truth is None else truth
    program = PulseProgram(scenario, plan)
    plant = HydraulicArmPlant(truth)
    link = InProcessLink(plant, SensorModel(truth.sensors), scenario.timing.control_period_s,
                         scenario.timing.plant_substeps, faults=faults)
    for _ in range(int(round(program.plan.duration_s / scenario.timing.control_period_s)) + 1):
        sample = link.read()
        link.write(program.step(sample.t_s, sample.measurement))
    return program


def problems_offline(scenario: Scenario, truth: Scenario | None = None, faults=None, protocol="canopen"):
    """The names of the checks that say PROBLEM, and every check by name."""
    program = pulse_offline(scenario, truth, faults)
    checks, _ = judge(program.log, scenario, program.plan, program.aborted, protocol=protocol)
    return [c.name for c in checks if not c.ok], {c.name: c for c in checks}


def varied(scenario: Scenario, **tables) -> Scenario:
    """``scenario`` with keys of its tables replaced: ``varied(s, arm={"mass_kg": 1.1e4})``."""
    for table, keys in tables.items():
        scenario = dataclasses.replace(scenario, **{table: dataclasses.replace(getattr(scenario, table), **keys)})
    return scenario
