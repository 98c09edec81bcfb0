"""``hil soak --duration-s N``: the two-process real-time pair for a long run, with RSS of both
processes, disk use, deadline misses and tracking RMS per minute (:mod:`hil.benchmarks.soak`).

A benchmark, not a test: ``hil soak --duration-s 1800`` is the issue's half-hour run.
Exit status: 0 within the aims, 1 an aim missed.
"""

from __future__ import annotations

import argparse
import threading
from pathlib import Path

from hil.benchmarks import soak
from hil.node.options import NodeOptions
from hil.node.run import stop_on_signals


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``soak`` sub-command."""
    p = subparsers.add_parser("soak", help="a long real-time run over the hub, minute by minute",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration-s", type=float, default=1800.0, help="controller time (default 1800)")
    p.add_argument("--minute-s", type=float, default=60.0, help="length of a reported 'minute' (default 60 s)")
    p.add_argument("--rt-priority", type=int, default=50, help="SCHED_FIFO priority of the loop, 0 for none")
    p.add_argument("--peer-rt-priority", type=int, default=40, help="of the hub and emulator, 0 for none")
    p.add_argument("--cpu", type=int, default=None, metavar="N",
                   help="run the loop thread on core N alone; the hub, the emulator and the "
                        "telemetry worker are kept off it (default: no pinning)")
    p.add_argument("--disk-budget-mb", type=float, default=NodeOptions.disk_budget_mb)
    p.add_argument("--telemetry-full-s", type=float, default=NodeOptions.telemetry_full_s)
    p.add_argument("--sensor-timeout-s", type=float, default=0.2,
                   help="sensor frame timeout (default 0.2 s: rides the shared machine's stalls)")
    p.add_argument("--out", type=Path, default=Path("runs"), help="root of run directories")
    p.add_argument("--scenario", type=Path, default=None,
                   help="scenario file of both processes (default the paper's; e.g. controller/scenarios/rig.toml)")
    p.add_argument("--no-rrd", action="store_true", help="no telemetry recording (telemetry.rrd)")
    p.add_argument("--compare-telemetry", action="store_true",
                   help="telemetry on in every other minute only, and the misses of the on minutes "
                        "against the off minutes of the same run (aim <= 1.5x)")
    p.add_argument("--command-timeout-s", type=float, default=0.1,
                   help="the emulator's valve watchdog, wall time (default 0.1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    with stop_on_signals(stop):
        result = soak.soak(args.duration_s, out=args.out, minute_s=args.minute_s,
                           rt_priority=args.rt_priority or None, peer_rt_priority=args.peer_rt_priority or None,
                           cpu=args.cpu,
                           disk_budget_mb=args.disk_budget_mb, telemetry_full_s=args.telemetry_full_s,
                           sensor_timeout_s=args.sensor_timeout_s, scenario=args.scenario,
                           no_rrd=args.no_rrd, command_timeout_s=args.command_timeout_s,
                           compare_telemetry=args.compare_telemetry,
                           emit=lambda text: None, progress=lambda line: print(line, flush=True))
    print(soak.format_soak(result), flush=True)
    return 0 if result["verdict"]["within_aims"] else 1
