"""``hil commission``: before any ARC run, is the rig the scenario? A few small valve pulses say.

Run it after ``hil rig check`` and before the first closed-loop run. The arm rests with the
spool centred, then gets one small positive and one small negative open-loop pulse (15 %
of the valve's range for 0.3 s: a fraction of a degree on the shipped arm), within an
envelope (+-2 deg from rest, 2 deg from the workspace's ends; the spool back to neutral the
moment it is left, and at any fault). Then each answer is held against the scenario's own
plant under the same commands, one line per check, OK or PROBLEM with the fix:

  envelope   the pulses ran as planned
  channels   P1 rises and P2 falls as the valve opens, the supply stays (swapped transducers)
  polarity   u > 0 moves q the scenario's way (an encoder counting backwards; the valve's ports)
  scale      the angle moves as far as the valve's flow gives (a wrong count per revolution)
  supply     Ps at rest against the scenario's supply pressure
  balance    the gravity balance at rest (a transducer offset, or a load not the file's)
  latency    the angle against the pressures, each pressure against the command (a buffering gateway)
  spool      f_n, zeta and delay fitted to the reported spool (0x6301) against [spool]

The run directory (under --out, as every run) holds commission.json (each check's figures),
commission.png (the pulses against the scenario's plant), can.blf and metrics.json.
--fix FILE writes a corrected rig file (swapped IDs, the encoder's sign and power-of-two
scale) and/or a corrected scenario (the encoder's latency, the spool's dynamics) where the
fix is unambiguous.

--rig [FILE] speaks CANopen (default without FILE: the shipped emulated.toml); without it
the native protocol. The bus is the rig file's [bus] or -i/-c/-b. --emulate runs against
the plant emulator in this process (no setup, as hil demo), with --faults FILE (e.g. a
swapped channel, a scale, a latency: plant_emulator/faults.py), --truth FILE (the arm and
valve the emulator plays, where they are not the scenario's) and --seed N (its sensors).

Exit status: 0 no problem, 1 a problem found (or the run faulted), 2 unusable input.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import threading
from pathlib import Path

from controller.params import load_scenario, paper_scenario_path
from hil.can.busconfig import add_bus_arguments, bus_config_from_args
from hil.can.canopen.rig import shipped_rig_path
from hil.commissioning.matrix import run_matrix
from hil.commissioning.program import PulsePlan
from hil.commissioning.run import run_commission
from hil.node.options import MODES, NodeOptions
from hil.node.run import stop_on_signals
from plant_emulator.faults import load_fault_schedule

#: The scenario a commissioning defaults to: the rig's.
DEFAULT_SCENARIO = paper_scenario_path().with_name("rig.toml")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``commission`` sub-command."""
    parser = subparsers.add_parser("commission", help="pulse the rig and check it against the scenario "
                                                      "before any ARC run",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO,
                        help="the scenario the rig should be (default controller/scenarios/rig.toml)")
    parser.add_argument("--rig", nargs="?", type=Path, const=shipped_rig_path(), default=None, metavar="FILE",
                        help="speak CANopen to this rig file's devices (without FILE: the shipped "
                             "emulated.toml); default: the native protocol")
    parser.add_argument("--emulate", action="store_true",
                        help="against the plant emulator in this process (no bus setup)")
    parser.add_argument("--faults", type=Path, metavar="FILE", help="--emulate: the emulator plays this fault schedule")
    parser.add_argument("--truth", type=Path, metavar="FILE",
                        help="--emulate: the scenario the emulator plays (default: --scenario)")
    parser.add_argument("--seed", type=int, default=None, help="--emulate: the emulator's sensor seed")
    parser.add_argument("--mode", choices=MODES, default="lockstep", help="timing mode (default lockstep)")
    parser.add_argument("--out", type=Path, default=Path("runs"), help="root of run directories (default runs)")
    parser.add_argument("--fix", type=Path, metavar="FILE",
                        help="write the corrected rig file (or scenario) here, where the fix is unambiguous")
    parser.add_argument("--pulse-fraction", type=float, default=PulsePlan.pulse_fraction,
                        help=f"pulse amplitude, fraction of u_max (default {PulsePlan.pulse_fraction:g})")
    parser.add_argument("--max-excursion-deg", type=float, default=math.degrees(PulsePlan.max_excursion_rad),
                        help="the valve goes to neutral if the arm moves further from rest (default 2)")
    parser.add_argument("--matrix", action="store_true",
                        help="emulated: each of the issue's mistakes over both protocols, then the "
                             "shipped rig over --seeds seeds; prints the table, writes matrix.json under --out")
    parser.add_argument("--seeds", type=int, default=20, help="--matrix: seeds of the shipped rig (default 20)")
    add_bus_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.matrix:
        return run_matrix_command(args)
    plan = PulsePlan(pulse_fraction=args.pulse_fraction, max_excursion_rad=math.radians(args.max_excursion_deg))
    scenario = load_scenario(args.scenario)
    options = NodeOptions(scenario=args.scenario, rig=args.rig, mode=args.mode, out=args.out,
                          eps_m=scenario.valve.eps_m, valve_mode=scenario.valve.mode, startup_timeout_s=5.0,
                          rt_priority=None if args.emulate else 50)
    truth = None
    if args.emulate and (args.truth is not None or args.seed is not None):
        truth = load_scenario(args.truth) if args.truth is not None else scenario
        if args.seed is not None:
            truth = dataclasses.replace(truth, sensors=dataclasses.replace(truth.sensors, seed=args.seed))
    faults = load_fault_schedule(args.faults) if args.faults is not None else None
    where = "the emulator in process" if args.emulate else "the bus"
    print(f"hil commission: {args.scenario} over {'CANopen (' + str(args.rig) + ')' if args.rig else 'the native protocol'}"
          f", {where}, {args.mode}; pulses of {plan.pulse_fraction * scenario.valve.u_max_v:.2g} V for "
          f"{plan.pulse_s:g} s", flush=True)
    stop = threading.Event()
    with stop_on_signals(stop):
        result = run_commission(options, emulate=args.emulate, bus_config=bus_config_from_args(args),
                                faults=faults if args.emulate else None, emulator_scenario=truth, plan=plan,
                                fix_path=args.fix, stop_event=stop, emit=lambda text: print(text, flush=True))
    for check in result.checks:
        print(check.line())
    problems = [c.name for c in result.checks if not c.ok]
    unjudged = result.not_judged
    verdict = "no problem" if not problems else f"{len(problems)} PROBLEM(s): {', '.join(problems)}"
    if unjudged:
        verdict += f" ({', '.join(unjudged)} not judged: the host's timing)"
    print(f"hil commission: {verdict}"
          f"; report {result.report_path}" + (f", figure {result.figure_path}" if result.figure_path else ""))
    for fix in result.fixes:
        print(f"hil commission: fixable: {fix.description}")
    for path in result.fix_paths:
        print(f"hil commission: wrote {path}")
    if args.fix is not None and not result.fix_paths:
        print("hil commission: --fix: nothing unambiguous to fix, no file written")
    if args.faults is not None and not args.emulate:
        print("hil commission: note: --faults acts only with --emulate")
    return result.exit_status


def run_matrix_command(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    options = NodeOptions(scenario=args.scenario, mode=args.mode, eps_m=scenario.valve.eps_m,
                          valve_mode=scenario.valve.mode, startup_timeout_s=5.0, rt_priority=None)
    out = args.out / "commission-matrix"
    table = run_matrix(options, scenario, seeds=args.seeds, out=out, emit=lambda text: print(text, flush=True))
    out.mkdir(parents=True, exist_ok=True)
    (out / "matrix.json").write_text(json.dumps(table, indent=2) + "\n")
    rows = table["mistakes"]
    named = {p: sum(r[p]["named"] for r in rows) for p in ("canopen", "native")}
    shipped = table["shipped"]
    print(f"hil commission --matrix: named {named['canopen']}/{len(rows)} over CANopen, {named['native']}/"
          f"{len(rows)} native; the shipped rig clean in {shipped['canopen']['clean']}/{args.seeds} and "
          f"{shipped['native']['clean']}/{args.seeds} seeds; {out / 'matrix.json'}")
    ok = all(shipped[p]["clean"] == args.seeds for p in shipped) and all(
        r[p]["named"] for r in rows for p in ("canopen", "native") if r["mistake"] != "P2 offset -2 % FS")
    return 0 if ok else 1
