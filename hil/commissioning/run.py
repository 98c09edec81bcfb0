"""``hil commission`` end to end: the pulses over the bus, the checks, the report, the fixes.

:func:`run_commission` runs :class:`~hil.commissioning.program.PulseProgram` as the
controller node's law, over either protocol (a rig file: CANopen; none: the native DBC
protocol), on a bus (:func:`hil.node.run.run_on_bus`) or against the emulator in this
process (``emulate``: :func:`hil.node.demo.run_demo`, a fault schedule and another truth
allowed). The node's own safeguards stay on (plausibility, the valve's and the nodes'
watchdogs, the safe command at a fault); the residual monitor and the controller guard,
which judge a law against the model, do not apply to pulses. Then it judges the log
(:func:`hil.commissioning.checks.judge`), writes ``commission.json`` and
``commission.png`` into the node's run directory and, with ``fix_path``, a corrected rig
file or scenario fragment (:mod:`hil.commissioning.fixes`).
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.params import Scenario
from hil.commissioning.checks import HOST_TIMING_CHECKS, Check, Tolerances, host_timing_problem, judge
from hil.commissioning.fixes import Fix, propose_fixes, write_fix
from hil.commissioning.program import PulsePlan, PulseProgram
from hil.commissioning.report import write_report
from hil.errors import TransportError
from hil.node.demo import run_demo
from hil.node.options import NodeOptions, node_scenario
from hil.node.run import NodeResult, run_on_bus
from plant_emulator.faults import FaultSchedule

#: The commission's files in the run directory.
REPORT_NAME, FIGURE_NAME = "commission.json", "commission.png"


@dataclass
class CommissionResult:
    """What :func:`run_commission` found."""

    checks: list[Check]
    node: NodeResult
    report_path: Path
    figure_path: Path | None
    fixes: list[Fix]
    fix_paths: list[Path] = dataclasses.field(default_factory=list)
    """The corrected files ``--fix`` wrote (none: nothing unambiguous to fix)."""
    host_timing: str | None = None
    """Why a real-time run's timing was the host's, not the rig's (None: it was the rig's)."""

    @property
    def not_judged(self) -> list[str]:
        """The checks left unjudged because of the host's timing (:attr:`host_timing`)."""
        if self.host_timing is None:
            return []
        return [c.name for c in self.checks if c.skipped and c.name in HOST_TIMING_CHECKS
                and c.finding == f"not judged: {self.host_timing}"]

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks) and self.node.exit_status == 0

    @property
    def exit_status(self) -> int:
        """0: no problem; 1: a problem (a check, or the run ended in FAULT)."""
        return 0 if self.ok else 1


def commission_options(options: NodeOptions, plan: PulsePlan) -> NodeOptions:
    """The node options of a commissioning run: the plan's length, no telemetry recording,
    no guard and no residual monitor (they judge a law, not pulses)."""
    return dataclasses.replace(options, controller="commission", duration_s=plan.duration_s,
                               fallback="off", residuals="off", no_rrd=True, hold=False,
                               move_to_deg=None, motion=None, excite=False)


def run_commission(options: NodeOptions, *, emulate: bool = False, bus_config: dict[str, Any] | None = None,
                   faults: FaultSchedule | None = None, emulator_scenario: Scenario | None = None,
                   plan: PulsePlan | None = None, tolerances: Tolerances | None = None,
                   fix_path: Path | None = None, stop_event: threading.Event | None = None,
                   emit: Callable[[str], None] = print) -> CommissionResult:
    """Pulse the rig, judge it, write the report (and the fix); see the module docstring.

    Raises:
        ConfigError: bad options, scenario, rig file or fault schedule.
        TransportError: the bus cannot be opened; the emulator failed.
        BringUpError: a CANopen node missing or refusing its configuration.
    """
    plan = plan if plan is not None else PulsePlan()
    options = commission_options(options, plan)
    scenario = node_scenario(options)
    program = PulseProgram(scenario, plan)
    quiet = lambda text: None                                   # noqa: E731 - the node's own chatter
    if emulate:
        node = run_demo(options, stop_event=stop_event, emit=quiet, faults=faults,
                        emulator_scenario=emulator_scenario, controller=program)
    else:
        node = run_on_bus(bus_config or {}, options, stop_event=stop_event, emit=quiet, controller=program)
    log = program.log
    if len(log["t_s"]) < 10:
        raise TransportError(f"the commissioning run got {len(log['t_s'])} samples "
                             f"({node.metrics.get('outcome')}: {node.metrics['supervisor']['operator_message']})")
    aborted = program.aborted
    if node.exit_status != 0 and aborted is None:
        sup = node.metrics["supervisor"]
        aborted = f"the run ended in FAULT: {sup['fault_reason']}: {sup['operator_message']}"
    ran_s = float(log["t_s"][-1] - log["t_s"][0])
    if aborted is None and ran_s < plan.duration_s - 0.01:
        aborted = f"the run stopped after {ran_s:.2f} s of the pulses' {plan.duration_s:.2f} s"
    protocol = "canopen" if options.rig is not None else "native"
    realtime = options.mode == "realtime"
    host_timing = host_timing_problem(node.metrics, tolerances) if realtime else None
    checks, evidence = judge(log, scenario, plan, aborted, tolerances, protocol=protocol,
                             realtime=realtime, host_timing=host_timing)
    fixes = propose_fixes(checks, scenario, options.rig)
    written: list[Path] = []
    if fix_path is not None:
        written = write_fix(fixes, fix_path, rig_path=options.rig, scenario_path=options.scenario)
    rundir = node.rundir.path
    figure = write_report(rundir / REPORT_NAME, rundir / FIGURE_NAME, checks, evidence, fixes, scenario,
                          plan, meta={"rig": str(options.rig) if options.rig else None, "protocol": protocol,
                                      "mode": options.mode, "scenario": scenario.name,
                                      "emulated": emulate, "faults": faults.source if faults else None,
                                      "outcome": node.metrics.get("outcome"), "run_directory": str(rundir)})
    return CommissionResult(checks=checks, node=node, report_path=rundir / REPORT_NAME,
                            figure_path=figure, fixes=fixes, fix_paths=written, host_timing=host_timing)
