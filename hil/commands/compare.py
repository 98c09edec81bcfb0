"""``hil compare RUN_A RUN_B [...]``: runs side by side, in one Rerun recording and a table.

Each run is a run directory (its ``.rrd`` and ``metrics.json``) or an ``.rrd`` file. The
recording (``--out``, default ``compare.rrd``, with its ``.rbl`` beside it) overlays the
runs' tracking error, angle, command, pressures and adaptation estimates on controller
time, one view per signal group and one series per run, named by run; the table printed
lists their metrics with each run's ratio to the first (RUN_A). Useful pairs: before and
after a retune, ARCBF against PID on the same rig, a run against a campaign's median run
(``hil campaign rerun DIR ID`` writes it a run directory). ``--web`` then serves the
comparison in Rerun's web viewer on 127.0.0.1 as ``hil review --web`` does; ``--viewer``
opens it in the native viewer.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hil.telemetry.compare import CompareError, compare_runs
from hil.telemetry.viewer import review, review_paths
from hil.telemetry.web import add_web_arguments, serve_web, web_ports_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("compare", help="runs side by side: one Rerun recording and a metrics table",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN",
                   help="run directories (or .rrd files); the first is the reference of the ratios")
    p.add_argument("--out", type=Path, default=Path("compare.rrd"),
                   help="the comparison's recording (default compare.rrd; its .rbl beside it)")
    p.add_argument("--label", action="append", default=None, metavar="NAME",
                   help="a run's name in the plots and table, once per run in order "
                        "(default: the run directories' names)")
    p.add_argument("--viewer", action="store_true", help="open the comparison in the native viewer")
    add_web_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.label is not None and len(args.label) != len(args.runs):
        raise CompareError(f"--label given {len(args.label)} time(s) for {len(args.runs)} runs")
    ports = web_ports_from_args(args) if args.web else None      # a taken port fails before the work
    compare_runs(args.runs, args.out, labels=args.label, emit=lambda line: print(line, flush=True))
    print(f"hil compare: wrote {args.out} and {args.out.with_suffix('.rbl')}", flush=True)
    if args.web:
        serve_web(review_paths(args.out, prog="hil compare"), ports, prog="hil compare",
                  emit=lambda line: print(line, flush=True))
    elif args.viewer:
        review(args.out)
    else:
        print(f"hil compare: open it with 'hil review {args.out}' (or --web without a display)")
    return 0
