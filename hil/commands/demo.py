"""``hil demo``: the whole HIL loop in one process, no setup.

The plant-emulator node runs in a thread and the controller node in the main thread, over
python-can's ``virtual`` interface (a private channel), on the paper's Case 1 with
eps = 1e-5 m (backlash), ARCBF. Lockstep by default: the result reproduces the offline
run. The run directory (``can.blf``, ``metrics.json``, ``summary.txt``) is written under
``--out`` and the summary printed.

``--rig [FILE]`` runs the same pair over CANopen instead: the emulator as the rig file's
devices (default ``hil/rigs/emulated.toml``), the controller as their master (NMT boot,
identity, PDO mapping, the valve walked to ACTIVE, one SYNC per period); the run
directory holds the same ``metrics.json``, ``can.blf`` and telemetry.

``-i/--interface`` and ``-c/--channel`` put both nodes on that bus instead of the private
virtual channel, each on its own connection: ``hil demo -i socketcan -c vcan0`` sends every
frame through the kernel's CAN stack (where vcan0 exists). Without them, no CAN_* variable
or python-can config file is read: the demo needs no setup.
"""

from __future__ import annotations

import argparse
import threading
from pathlib import Path

from controller.errors import ConfigError
from hil.can.canopen.rig import shipped_rig_path
from hil.node.demo import run_demo
from plant_emulator.faults import load_fault_schedule
from hil.node.options import MODES, NodeOptions
from hil.node.run import stop_on_signals
from hil.telemetry import add_telemetry_arguments


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``demo`` sub-command."""
    parser = subparsers.add_parser(
        "demo", help="controller and plant emulator in one process over the virtual bus",
        description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("runs"), help="root of run directories (default runs)")
    parser.add_argument("--duration-s", type=float, default=20.0,
                        help="controller time to run (default 20, the whole Case 1)")
    parser.add_argument("--mode", choices=MODES, default="lockstep", help="timing mode (default lockstep)")
    parser.add_argument("--rig", nargs="?", type=Path, const=shipped_rig_path(), default=None, metavar="FILE",
                        help="speak CANopen: the emulator plays this rig file's devices "
                             "(default, without FILE: the shipped emulated.toml)")
    parser.add_argument("--faults", type=Path, default=None, metavar="FILE",
                        help="the emulator injects this fault schedule (plant_emulator/faults.py)")
    parser.add_argument("--scenario", type=Path, default=None,
                        help="scenario TOML file (default: the shipped paper scenario)")
    parser.add_argument("-i", "--interface", default=None,
                        help="both nodes on this python-can interface (e.g. socketcan) instead of a "
                             "private virtual channel")
    parser.add_argument("-c", "--channel", default=None, help="its channel (e.g. vcan0); with -i")
    add_telemetry_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    options = NodeOptions(mode=args.mode, duration_s=args.duration_s, out=args.out,
                          rt_priority=None, startup_timeout_s=5.0, no_rrd=args.no_rrd,
                          viewer=args.viewer, connect=args.connect, serve_grpc=args.serve_grpc,
                          telemetry_every=args.telemetry_every, rig=args.rig, scenario=args.scenario)
    if args.channel is not None and args.interface is None:
        raise ConfigError("hil demo: -c/--channel needs -i/--interface (e.g. -i socketcan -c vcan0)")
    bus_config = None if args.interface is None else {"interface": args.interface, "channel": args.channel}
    stop = threading.Event()
    with stop_on_signals(stop):
        result = run_demo(options, stop_event=stop, emit=lambda text: print(text, flush=True),
                          faults=load_fault_schedule(args.faults) if args.faults else None,
                          bus_config=bus_config)
    return result.exit_status
