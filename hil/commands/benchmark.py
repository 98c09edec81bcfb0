"""``hil benchmark``: controller compute per step and closed-loop speed, measured in one run.

Reports ratios (step time per control period, simulated seconds per wall second by the
compiled and the Python offline loop, a campaign's runs per minute, telemetry's cost per
control period), as absolute timings on a shared 2-core machine are noisy. Exits 1 if
telemetry takes more than 5 % of a control period.
``hil bench-hil`` measures the same in the real-time loop over the bus.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from controller.params import load_scenario, paper_scenario_path
from hil.benchmarks.offline import run_benchmark


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("benchmark", help="time controller steps and the offline closed loop",
                              description=__doc__)
    p.add_argument("--scenario", type=Path, default=None)
    p.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per controller")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    p.add_argument("--no-telemetry", action="store_true",
                   help="skip the telemetry on/off measurement")
    p.add_argument("--campaign-runs", type=int, default=4,
                   help="robustness campaign runs timed by each loop (0: skip; default 4)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario or paper_scenario_path())
    if args.campaign_runs < 0:
        raise SystemExit("hil benchmark: --campaign-runs must be >= 0")
    results, within_budget = run_benchmark(scenario, args.seconds, telemetry=not args.no_telemetry,
                                           campaign_runs=args.campaign_runs)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0 if within_budget else 1
