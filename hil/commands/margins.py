"""``hil margins``: the stability-margin map of a scenario's controllers against the valve and
the arm the rig really has (:mod:`hil.campaign.margins`).

    hil margins --scenario rig --out runs/margins
    hil margins --scenario my.toml --controller ARCBF ARCB PID --random 20 --out runs/m2
    hil margins --scenario rig --fn 20 30 50 --zeta 0.4 1.2 --delay 0 3 --out runs/wide

A point is inside a controller's region when the run is saturated at most 1 % and its RMS is
at most twice the controller's own at the scenario: the map draws it. Exit status: 0 the map
was made and every ARC variant meets the margin aims (at every point saturated at most 1 % and
u's power above 20 Hz at most 1 %; RMS at most a third of the PID's over the valve's box, no
worse than the PID's on a drawn arm); 1 an aim is missed or runs were lost; 2 an unusable
scenario or option.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from hil.campaign.engines import ENGINES, make_engine
from hil.campaign.margins import MarginAxes, aims_missed, run_margins


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "margins", help="stability-margin map: the valve and arm the rig really has",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = MarginAxes()
    parser.add_argument("--scenario", default="rig", help="a shipped scenario (paper, rig) or a path")
    parser.add_argument("--out", type=Path, required=True, help="the map's directory (resumable)")
    parser.add_argument("--controller", nargs="+", default=["ARCBF", "PID"], dest="controllers",
                        help="controllers to map (default ARCBF PID)")
    parser.add_argument("--case", default="case1", help="the scenario's case (default case1)")
    parser.add_argument("--duration-s", type=float, default=10.0, help="seconds per run (default 10)")
    parser.add_argument("--fn", type=float, nargs="+", default=list(defaults.natural_frequency_hz),
                        help="the truth spool's natural frequencies (Hz)")
    parser.add_argument("--zeta", type=float, nargs="+", default=list(defaults.damping_ratio),
                        help="its damping ratios")
    parser.add_argument("--delay", type=int, nargs="+", default=list(defaults.delay_periods),
                        help="its transport delays (control periods)")
    parser.add_argument("--arm-factor", type=float, nargs="*", default=list(defaults.arm_factors),
                        help="factors on the arm's inertia, mass, viscous friction, bulk modulus "
                             "and flow gain, one at a time (none: no arm points)")
    parser.add_argument("--drawn", type=int, nargs="*", default=list(defaults.drawn_seeds), metavar="SEED",
                        help="arms drawn as identify-bench draws them, by seed (default 1-5; none: no drawn arms)")
    parser.add_argument("--random", type=int, default=0, metavar="N",
                        help="N more valve points drawn in the grid's box (Latin hypercube)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="the random points' seed")
    parser.add_argument("--engine", choices=sorted(ENGINES), default="local")
    parser.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT")
    parser.add_argument("--jobs", type=int, default=None,
                        help="local workers (default: all cores, %d here)" % (os.cpu_count() or 1))
    parser.add_argument("--no-figure", action="store_true", help="skip margins.png")
    parser.set_defaults(func=_margins)


def _margins(args: argparse.Namespace) -> int:
    axes = MarginAxes(natural_frequency_hz=tuple(args.fn), damping_ratio=tuple(args.zeta),
                      delay_periods=tuple(args.delay), arm_factors=tuple(args.arm_factor),
                      random_points=args.random, seed=args.seed, drawn_seeds=tuple(args.drawn))
    engine = make_engine(args.engine, scheduler=args.scheduler, jobs=args.jobs)
    try:
        result, summary = run_margins(args.scenario, args.out, engine, axes, case=args.case,
                                      controllers=tuple(args.controllers),
                                      duration_s=args.duration_s, figure=not args.no_figure,
                                      emit=lambda s: print(s, flush=True))
    finally:
        engine.close()
    print("\n".join(result.lines))
    print(f"table: {result.table}")
    if result.figure is not None:
        print(f"figure: {result.figure}")
    missed = any(aims_missed(s) for s in result.summaries)
    return 1 if missed or summary.lost else 0
