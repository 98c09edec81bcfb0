"""``hil rig check FILE``: what a user bringing up a real rig runs first.

Brings the rig file's CANopen nodes up as far as is safe (NMT reset communication, boot-up,
identity, PDO mappings and startup SDOs written and read back; no NMT start, the valve not
enabled) and prints, node by node: which nodes answer, their device type and identity
against the file, their PDO mappings as read back, one sample of each process value in SI
units, their heartbeat periods, and the encoder's scale against its units per revolution.
Each problem is one line starting with PROBLEM (a missing node, a wrong product, a mapping
refused with its SDO abort code and meaning).

The bus is the rig file's ``[bus]``; ``-i``/``-c``/``-b`` override it. ``--log FILE`` keeps
every frame of the check (``.blf``, ``.asc``, ...).

Exit status: 0 no problem, 1 problems found, 2 an unusable rig file or bus.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hil.can.busconfig import (
    add_bus_arguments,
    bus_config_from_args,
    open_bus,
    safe_shutdown,
)
from hil.can.canlog import CanLog
from hil.can.canopen.check import check_rig
from hil.can.canopen.links import rig_can_filters
from hil.can.canopen.rig import load_rig


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``rig`` sub-command (``hil rig check``)."""
    parser = subparsers.add_parser("rig", help="CANopen rig files: check a rig's devices (hil rig check FILE)",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="rig_command", metavar="ACTION", required=True)
    check = sub.add_parser("check", help="bring the rig up as far as is safe and list every problem",
                           description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    check.add_argument("rig_file", type=Path, metavar="FILE", help="the rig file (e.g. hil/rigs/emulated.toml)")
    check.add_argument("--log", type=Path, metavar="FILE", help="CAN log of the check (.blf, .asc, ...)")
    check.add_argument("--heartbeat-window-s", type=float, default=1.0,
                       help="listen this long to measure the heartbeat periods (default 1)")
    add_bus_arguments(check)
    check.set_defaults(func=run_check)


def run_check(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig_file)
    bus = open_bus({**rig.bus, **bus_config_from_args(args)}, can_filters=rig_can_filters(rig))
    log = CanLog(args.log) if args.log is not None else None
    try:
        print(f"hil rig check: {rig.path} ({rig.name}), {len(rig.nodes)} nodes, bus {bus.channel_info}",
              flush=True)
        result = check_rig(bus, rig, log=log, emit=lambda line: print(line, flush=True),
                           heartbeat_window_s=args.heartbeat_window_s)
    finally:
        if log is not None:
            log.close()
        safe_shutdown(bus)
    return 0 if result.ok else 1
