"""``hil faults [--out DIR]``: the fault-injection matrix (:mod:`hil.node.fault_matrix`).

Every row is a short lockstep run of the controller node against the emulator in this
process over python-can's ``virtual`` bus, with one fault injected on purpose (sensor
dropouts, frozen, biased, drifting, spiking and impossible values, bad CRCs and alive
counters, delays and jitter, error frames, bus off, a babbling node, the valve's fault, a
stuck spool, the supply lost, the emulator or the controller gone, a full transmit queue,
and over CANopen a lost heartbeat, an EMCY, a node dropped to PRE-OPERATIONAL and an SDO
abort at bring-up). It prints the table (kind, detected, by which reason, latency in
periods from the injection, safe command in the same period, time to the valve's neutral,
what the fault did and what the link counted, logs complete, exit status) and writes
``faults.json`` and ``faults.txt`` under ``--out``.

Exit status: 0 every row as it should be, 1 a row falls short.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.node.fault_matrix import HUB_ROWS, ROWS, format_table, run_matrix


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``faults`` sub-command."""
    parser = subparsers.add_parser("faults", help="inject every fault kind and tabulate the reactions",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("runs/faults"),
                        help="where the rows' run directories, faults.json and faults.txt go (default runs/faults)")
    parser.add_argument("--only", action="append", default=None, metavar="TEXT",
                        help="only the rows whose name contains TEXT (repeatable)")
    parser.add_argument("--no-rrd", action="store_true", help="no telemetry file per row (faster)")
    parser.add_argument("--rrd-every", type=int, default=1, metavar="N",
                        help="telemetry (and its completeness check) on every N-th row only (default 1: all)")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="run the rows in N worker processes (default 1; every row is a lockstep "
                             "run, its outcome the same either way)")
    parser.add_argument("--hub", action="store_true",
                        help="also the subset over the loopback hub: the emulator a second process "
                             "(killed for real in one row), the hub dying in another")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rows = [r for r in (*ROWS, *(HUB_ROWS if args.hub else ()))
            if not args.only or any(t in r.name for t in args.only)]
    if args.rrd_every < 1:
        print(f"hil faults: --rrd-every must be >= 1, got {args.rrd_every}", file=sys.stderr)
        return 2
    if args.jobs < 1:
        print(f"hil faults: --jobs must be >= 1, got {args.jobs}", file=sys.stderr)
        return 2
    results = run_matrix(args.out, rows=rows, telemetry=not args.no_rrd, telemetry_every=args.rrd_every,
                         emit=lambda line: print(line, flush=True), jobs=args.jobs)
    print(format_table(results), flush=True)
    print(f"written: {args.out / 'faults.json'}, {args.out / 'faults.txt'}", flush=True)
    return 0 if all(r.ok for r in results) else 1
