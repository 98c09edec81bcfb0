"""``hil commission --matrix``: the issue's commissioning mistakes, each made on the emulated rig.

Each row of :data:`MISTAKES` is made from the first sample (a fault schedule, or a truth
that is not the scenario: a slower spool) and commissioned over CANopen (the shipped
emulated.toml) and the native protocol; a row is named when its check says PROBLEM and no
other check does. The shipped rig, over ``seeds`` sensor seeds (their calibration errors
drawn within the class), must give no problem at all.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.params import Scenario
from hil.can.canopen.rig import shipped_rig_path
from hil.commissioning.run import run_commission
from hil.node.options import NodeOptions
from plant_emulator.faults import fault, schedule


@dataclass(frozen=True)
class Mistake:
    """One row: what is made, and the check that must name it."""

    name: str
    expected: str
    faults: Callable[[Scenario], Any] | None = None
    truth: Callable[[Scenario], Scenario] | None = None


def _fs(scenario: Scenario) -> float:
    return scenario.sensors.pressure.full_scale_pa


#: The issue's mistakes (and the P2 offset, which the balance resolves less well).
MISTAKES = (
    Mistake("P1/P2 swapped", "channels", lambda s: schedule(fault("swapped", 0.0, channel="p1", other="p2"))),
    Mistake("encoder sign", "polarity", lambda s: schedule(fault("inverted", 0.0, channel="q"))),
    Mistake("encoder scale 2x", "scale", lambda s: schedule(fault("scale", 0.0, channel="q", factor=2.0))),
    Mistake("angle 20 ms late", "latency", lambda s: schedule(fault("latency", 0.0, channel="q", latency_s=0.02))),
    Mistake("P1 offset +2 % FS", "balance", lambda s: schedule(fault("bias", 0.0, channel="p1", value=0.02 * _fs(s)))),
    Mistake("Ps offset +2 % FS", "supply", lambda s: schedule(fault("bias", 0.0, channel="ps", value=0.02 * _fs(s)))),
    Mistake("P2 offset -2 % FS", "balance", lambda s: schedule(fault("bias", 0.0, channel="p2", value=-0.02 * _fs(s)))),
    Mistake("spool 30 % slower", "spool", truth=lambda s: dataclasses.replace(
        s, spool=dataclasses.replace(s.spool, natural_frequency_hz=0.7 * s.spool.natural_frequency_hz))),
)


def run_matrix(options: NodeOptions, scenario: Scenario, *, seeds: int = 20, out: Path,
               emit: Callable[[str], None] = print) -> dict[str, Any]:
    """Every mistake over both protocols, then the shipped rig over ``seeds`` seeds; emits a
    line per run and returns the table (``named`` and ``clean`` counts per protocol)."""
    protocols = {"canopen": shipped_rig_path(), "native": None}
    table: dict[str, Any] = {"mistakes": [], "shipped": {}}
    for mistake in MISTAKES:
        row = {"mistake": mistake.name, "expected": mistake.expected}
        for proto, rig in protocols.items():
            opts = dataclasses.replace(options, rig=rig, out=out)
            truth = mistake.truth(scenario) if mistake.truth else None
            result = run_commission(opts, emulate=True, faults=mistake.faults(scenario) if mistake.faults else None,
                                    emulator_scenario=truth, emit=lambda text: None)
            problems = [c.name for c in result.checks if not c.ok]
            named = problems == [mistake.expected]
            row[proto] = {"problems": problems, "named": named,
                          "finding": next((c.line() for c in result.checks if c.name == mistake.expected), "")}
            emit(f"{mistake.name:20s} {proto:8s} {'NAMED' if named else 'NOT NAMED':9s} problems {problems or 'none'}")
        table["mistakes"].append(row)
    for proto, rig in protocols.items():
        clean, found = 0, []
        for seed in range(seeds):
            opts = dataclasses.replace(options, rig=rig, out=out)
            truth = dataclasses.replace(scenario, sensors=dataclasses.replace(scenario.sensors, seed=seed))
            result = run_commission(opts, emulate=True, emulator_scenario=truth, emit=lambda text: None)
            problems = [c.name for c in result.checks if not c.ok]
            clean += not problems
            if problems:
                found.append({"seed": seed, "problems": problems})
        table["shipped"][proto] = {"seeds": seeds, "clean": clean, "problems": found}
        emit(f"shipped rig          {proto:8s} {clean}/{seeds} seeds without a problem")
    return table
