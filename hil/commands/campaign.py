"""``hil campaign``: robustness campaigns of many offline runs over sampled truths.

``run FILE --out DIR`` runs a campaign file's runs (resumable: the same command again skips
what is done), on this machine's cores or, with ``--engine dask --scheduler tcp://HOST:8786``,
on a Dask cluster; ``report DIR`` prints and draws the error distribution per controller and
the worst runs; ``rerun DIR ID`` replays one run exactly with its telemetry; ``bench``
measures the engines' overhead and scaling and exits 1 when an aim is missed.

Exit status of ``run``: 0 every run finished (ok or failed), 1 some runs were lost (their
workers died; run the command again), 2 an unusable file or directory.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from hil.campaign.bench import (
    BENCH_DURATION_S,
    BENCH_ROUNDS,
    BENCH_SAMPLES,
    bench_campaign,
    run_bench,
)
from hil.campaign.engines import ENGINES, make_engine
from hil.campaign.report import make_report
from hil.campaign.rerun import rerun
from hil.campaign.runner import run_campaign
from hil.campaign.spec import load_campaign, shipped_campaign_path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``campaign`` sub-command (run, report, rerun, bench)."""
    parser = subparsers.add_parser("campaign", help="robustness campaigns: run, report, rerun, bench",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="campaign_command", metavar="ACTION", required=True)

    run = sub.add_parser("run", help="run a campaign file into a directory (resumable)")
    run.add_argument("file", type=Path, nargs="?", default=None,
                     help="campaign TOML (default: the shipped robustness.toml)")
    run.add_argument("--out", type=Path, required=True, help="campaign directory")
    run.add_argument("--samples", type=int, default=None, help="override the file's samples")
    run.add_argument("--duration-s", type=float, default=None, help="override every run's duration")
    run.add_argument("--engine", choices=sorted(ENGINES), default="local",
                     help="local process pool (default) or a Dask cluster")
    run.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                     help="the Dask scheduler's address (--engine dask; without it a LocalCluster "
                          "on 127.0.0.1 with --jobs workers)")
    run.add_argument("--jobs", type=int, default=None,
                     help="local workers (default: all cores, %d here)" % (os.cpu_count() or 1))
    run.add_argument("--loop", choices=("auto", "python"), default="auto",
                     help="auto (default): each run in the compiled offline loop where it can be "
                          "(hil.loops.compiled); python: the Python loop, the reference it is held "
                          "to (the same table to the last digit, several times slower)")
    run.set_defaults(func=_run)

    report = sub.add_parser("report", help="error distribution per controller, the worst runs, plots")
    report.add_argument("dir", type=Path)
    report.add_argument("--no-figures", action="store_true", help="skip the PNG plots")
    report.set_defaults(func=_report)

    again = sub.add_parser("rerun", help="replay one run exactly, with its Rerun telemetry")
    again.add_argument("dir", type=Path)
    again.add_argument("run_id", metavar="ID", help="a run ID (or a unique prefix of one)")
    again.add_argument("--viewer", action="store_true", help="open the recording in the Rerun viewer")
    again.set_defaults(func=_rerun)

    bench = sub.add_parser("bench", help="engine overhead, 2-worker scaling, closed-loop speed; "
                                         "exit 1 when an aim is missed")
    bench.add_argument("--samples", type=int, default=BENCH_SAMPLES,
                       help=f"runs (default {BENCH_SAMPLES})")
    bench.add_argument("--duration-s", type=float, default=BENCH_DURATION_S,
                       help=f"seconds per run (default {BENCH_DURATION_S:g})")
    bench.add_argument("--rounds", type=int, default=BENCH_ROUNDS,
                       help=f"measure each engine this many times in turn, keep the best (default {BENCH_ROUNDS})")
    bench.add_argument("--dask", action="store_true", help="also on a LocalCluster of 2 Dask workers")
    bench.set_defaults(func=_bench)


def _run(args: argparse.Namespace) -> int:
    campaign = load_campaign(args.file or shipped_campaign_path("robustness"), samples=args.samples,
                             duration_s=args.duration_s)
    engine = make_engine(args.engine, scheduler=args.scheduler, jobs=args.jobs, loop=args.loop)
    try:
        summary = run_campaign(campaign, args.out, engine, emit=lambda s: print(s, flush=True))
    finally:
        engine.close()
    print(f"report: hil campaign report {args.out}")
    return 1 if summary.lost else 0


def _report(args: argparse.Namespace) -> int:
    report = make_report(args.dir, figures=not args.no_figures)
    print("\n".join(report.lines))
    for path in report.figures:
        print(f"figure: {path}")
    return 0


def _rerun(args: argparse.Namespace) -> int:
    result = rerun(args.dir, args.run_id, viewer=args.viewer, emit=lambda s: print(s, flush=True))
    return 1 if result.matches is False else 0


def _bench(args: argparse.Namespace) -> int:
    result = run_bench(bench_campaign(args.samples, args.duration_s), dask=args.dask,
                       rounds=args.rounds, emit=lambda s: print(s, flush=True))
    return 0 if all(result.aims_met().values()) else 1
