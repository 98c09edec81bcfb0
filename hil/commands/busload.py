"""``hil busload``: print the worst-case CAN bus load of the protocol's frame set."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from controller.errors import ConfigError
from controller.params import load_paper_scenario, load_scenario
from hil.can.canopen import busload as canopen_busload
from hil.can.canopen.rig import load_rig
from hil.can.frame_timing import BusConfig
from hil.can.native import busload
from hil.can.native.sensor_set import sensor_set
from hil.errors import ProtocolError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``busload`` sub-command; its handler ``args.func(args) -> int`` is the exit code."""
    parser = subparsers.add_parser(
        "busload",
        help="worst-case CAN bus load of the frame set",
        description=(
            "Worst-case bus load (every possible stuff bit counted) of the frames sent per control "
            "period plus the fixed-rate status and heartbeat frames, for classic CAN or CAN FD. "
            "Exit code 0 if the set fits in the budget, 1 if not, 2 on bad options."
        ),
    )
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="control rate (default 1000)")
    parser.add_argument("--bitrate", type=float, default=1_000_000,
                        help="classic or FD nominal bit rate, bit/s (default 1000000)")
    parser.add_argument("--fd", action="store_true", help="CAN FD frames with bit rate switching")
    parser.add_argument("--data-bitrate", type=float, default=None,
                        help="CAN FD data bit rate, bit/s (needs --fd)")
    parser.add_argument("--lockstep", action="store_true",
                        help="include the per-period LockstepTick frame")
    parser.add_argument("--limit-percent", type=float, default=busload.DEFAULT_LOAD_LIMIT * 100,
                        help="bus load budget, %% (default 60)")
    parser.add_argument("--scenario", type=Path, default=None,
                        help="the frames of this scenario's sensor set (default: the paper's ideal set)")
    parser.add_argument("--rig", type=Path, default=None, metavar="FILE",
                        help="the CANopen frame set of this rig file (SYNC, PDOs, heartbeats) instead "
                             "of the native protocol's")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print the table; 0 if the frame set fits, 1 if not, 2 on bad options."""
    limit = args.limit_percent / 100
    try:
        if not 0 < limit <= 1:
            raise ConfigError(f"--limit-percent must be in (0, 100], got {args.limit_percent}")
        bus = BusConfig(nominal_bitrate_bps=args.bitrate, fd=args.fd, data_bitrate_bps=args.data_bitrate)
        if args.rig is not None:
            scenario = load_scenario(args.scenario) if args.scenario is not None else load_paper_scenario()
            rig = load_rig(args.rig)
            rig.check_channels(scenario.sensors.channels)
            text, fits = canopen_busload.report(rig, scenario.sensors.channels, args.rate_hz, bus, limit=limit)
            print(text)
            return 0 if fits else 1
        frames = None
        if args.scenario is not None:
            scenario = load_scenario(args.scenario)
            frames = sensor_set(scenario.sensors.channels, scenario.spool.enabled)
        text, fits = busload.report(args.rate_hz, bus, lockstep=args.lockstep, limit=limit,
                                    sensor_set=frames)
    except (ConfigError, ProtocolError) as err:
        print(f"hil busload: {err}", file=sys.stderr)
        return 2
    print(text)
    return 0 if fits else 1
