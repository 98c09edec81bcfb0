"""``hil tune``: gains that minimise the scenario's RMS, with the box of rig uncertainty as
constraints: no saturation and no chatter above 20 Hz anywhere in it, a bounded mean |du| at the
scenario, a third of the PID's RMS on the valve's corners and no worse than it on drawn arms
(:mod:`hil.campaign.tune`).

    hil tune --scenario rig --out tuned.toml --scenario-out my-tuned.toml
    hil tune --scenario my.toml --out tuned.toml --tune arc.k1_per_s arc.k2_pa_s_per_rad --maxiter 4

The search is differential evolution, then a compass search from its best (``--refine``
rounds). It writes a scenario fragment (``--out``, with what the best and the scenario's own values
were measured to do in its comments), its report (``--out`` with .json) and, with
``--scenario-out``, the whole scenario with the tuned values. The runs go through the
campaign engine; their rows are cached under ``--cache`` (default: ``--out`` with .cache), so
the same command again replays what is done.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from hil.campaign.engines import ENGINES, make_engine
from hil.campaign.spec import CampaignError
from hil.campaign.tune import OPTIONAL_TUNABLES, TUNABLES, Tuner, describe, write_outputs


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "tune", help="robust gains: the worst RMS over a box of rig uncertainty, minimised",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="rig", help="a shipped scenario (paper, rig) or a path")
    parser.add_argument("--out", type=Path, required=True, help="the scenario fragment to write")
    parser.add_argument("--scenario-out", type=Path, default=None, help="also the whole scenario, tuned")
    parser.add_argument("--cache", type=Path, default=None, help="the runs' cache (default: OUT.cache)")
    parser.add_argument("--cases", nargs="+", default=["case1", "case2"], help="the cases each candidate runs")
    parser.add_argument("--duration-s", type=float, default=8.0, help="seconds per run (default 8)")
    parser.add_argument("--tune", nargs="+", default=None, metavar="PATH",
                        help=f"what to search (default: {', '.join(TUNABLES)}; also "
                             f"{', '.join(OPTIONAL_TUNABLES)})")
    parser.add_argument("--popsize", type=int, default=5, help="differential evolution's popsize (x tunables)")
    parser.add_argument("--maxiter", type=int, default=8, help="its generations")
    parser.add_argument("--seed", type=int, default=19)
    parser.add_argument("--refine", type=int, default=6,
                        help="rounds of the compass search from the evolution's best (default 6; 0: none)")
    parser.add_argument("--max-du-mv", type=float, default=None,
                        help="the chatter bound on every run's mean |du| (default: 5 x the PID's)")
    parser.add_argument("--engine", choices=sorted(ENGINES), default="local")
    parser.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT")
    parser.add_argument("--jobs", type=int, default=None,
                        help="local workers (default: all cores, %d here)" % (os.cpu_count() or 1))
    parser.set_defaults(func=_tune)


def _tune(args: argparse.Namespace) -> int:
    tunables = None
    if args.tune:
        known = {**TUNABLES, **OPTIONAL_TUNABLES}
        unknown = [p for p in args.tune if p not in known]
        if unknown:
            raise CampaignError(f"tune: {unknown} cannot be tuned; choose from {list(known)}")
        tunables = {p: known[p] for p in args.tune}
    if args.popsize < 1 or args.maxiter < 1:
        raise CampaignError("tune: --popsize and --maxiter must be >= 1")
    engine = make_engine(args.engine, scheduler=args.scheduler, jobs=args.jobs)
    emit = lambda s: print(s, flush=True)          # noqa: E731
    try:
        tuner = Tuner(args.scenario, engine, args.cache or args.out.with_suffix(".cache"),
                      cases=tuple(args.cases), duration_s=args.duration_s, tunables=tunables,
                      max_du_mv=args.max_du_mv, emit=emit)
        runs = len(tuner.runs_of(tuner.current()))
        emit(f"tune: {len(tuner.tunables)} values; {runs} runs a candidate ({len(tuner.box)} truth "
             f"plants, {args.duration_s:g} s runs); mean |du| bound "
             + ", ".join(f"{c} {b:.3g} mV" for c, b in tuner.max_du_mv.items()))
        hand = tuner.evaluate([tuner.current()])[0]
        emit(f"as given: {describe(hand)}")
        tuner.search(popsize=args.popsize, maxiter=args.maxiter, seed=args.seed)
        best = tuner.refine(rounds=args.refine)
    finally:
        engine.close()
    if hand.cost <= best.cost:
        best = hand
    written = write_outputs(args.out, best, hand, tuner, args.scenario_out)
    emit(f"tuned: {describe(best)}; " + ", ".join(f"{k} = {v:.4g}" for k, v in best.values.items()))
    for path in written:
        emit(f"wrote {path}")
    return 0
