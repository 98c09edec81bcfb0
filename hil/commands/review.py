"""``hil review RUN``: open a run's Rerun recording (a run directory or an ``.rrd``) in the viewer.

The viewer gets the ``.rrd`` (which carries its blueprint) and the ``.rbl`` beside it; its
server binds 127.0.0.1. ``--print`` lists the entities and time range instead, with no
display needed. ``--web`` serves Rerun's web viewer on 127.0.0.1 instead of opening a
window (a machine without a screen): it prints the URL and the ``ssh -L`` line that
reaches it from another machine, and serves until Ctrl-C.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hil.telemetry import describe_rrd, find_rrd
from hil.telemetry.viewer import review, review_paths
from hil.telemetry.web import add_web_arguments, serve_web, web_ports_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("review", help="open a run's Rerun recording in the viewer",
                              description=__doc__)
    p.add_argument("run", type=Path, help="a run directory holding one .rrd, or an .rrd file")
    p.add_argument("--print", dest="print_only", action="store_true",
                   help="print the entities and time range instead of opening the viewer")
    add_web_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rrd = find_rrd(args.run)
    if args.print_only:
        print(describe_rrd(rrd))
        return 0
    if args.web:
        serve_web(review_paths(rrd), web_ports_from_args(args), emit=lambda line: print(line, flush=True))
        return 0
    review(rrd)
    return 0
