"""``hil run``: the controller node, against a plant emulator on a CAN bus.

Lockstep (``--mode lockstep``): one control period per LockstepTick, at the scenario's
period (``--period-s`` to change it; the emulator must use the same); the run reproduces
the offline result of the same scenario. Real time (``--mode realtime``): the loop runs at
``--rate-hz`` against absolute deadlines (see :mod:`hil.loops.realtime`).

With ``--rig FILE`` the node speaks CANopen to the rig file's devices instead of the native
protocol: it is their master (NMT boot, identity and device type checked, PDO mappings and
startup SDOs written and read back, the CiA 408 valve walked to ACTIVE, SYNC at the control
period; see :mod:`hil.can.canopen.master`), and the bus defaults to the file's ``[bus]``.
A bring-up failure is one line naming the node and the cause (exit status 2).

Every frame goes to ``can.blf`` in the run directory ``<out>/<timestamp>-<controller>-<mode>/``;
at the end the tracking metrics and the timing statistics are printed and written there
(``metrics.json``, ``summary.txt``). SIGTERM and SIGINT stop the loop after the current
period; the safe command goes out and the log is closed, so it stays readable.

Exit status: 0 run completed or stopped, 1 the supervisor ended in FAULT, 2 bad options.
"""

from __future__ import annotations

import argparse
import threading

from hil.can.busconfig import add_bus_arguments, bus_config_from_args
from hil.node.options import add_node_arguments, options_from_args
from hil.node.run import run_on_bus, stop_on_signals


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``run`` sub-command."""
    parser = subparsers.add_parser(
        "run", help="the controller node against a plant emulator on a CAN bus",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_node_arguments(parser)
    add_bus_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    options.check()
    stop = threading.Event()
    with stop_on_signals(stop):
        result = run_on_bus(bus_config_from_args(args), options, stop_event=stop,
                            emit=lambda text: print(text, flush=True))
    return result.exit_status
