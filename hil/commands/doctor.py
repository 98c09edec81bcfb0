"""``hil doctor``: is this host fit to run a rig's real-time loop for a shift?

Checks the kernel (PREEMPT_RT, isolated cores, RT throttling), the process's rights
(SCHED_FIFO, memory locking), the cores and their governor, SocketCAN and the CAN
adapter's interrupts, and prints what is missing with what to do
(:mod:`hil.node.doctor`). Exit status 1 when something a rig needs is missing.
"""

from __future__ import annotations

import argparse

from hil.node.doctor import MISSING, check_host, format_checks


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("doctor", help="check this host for what a rig's real-time loop needs",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    checks = check_host()
    print(format_checks(checks))
    return 1 if any(c.status == MISSING for c in checks) else 0
