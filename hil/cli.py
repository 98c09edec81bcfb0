"""The ``hil`` command line: one subcommand per module in ``hil.commands``.

Each module exposes ``register(subparsers)``, adding its parser and setting
``func(args) -> int``. Errors the toolkit raises on purpose end the command with a one-line
message and exit status 2, not a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from controller.errors import ArcHilError

#: Subcommand modules, in the order ``hil --help`` lists them.
COMMAND_MODULES = (
    "hil.commands.reproduce",
    "hil.commands.benchmark",
    "hil.commands.busload",
    "hil.commands.run", "hil.commands.demo", "hil.commands.bench_hil",
    "hil.commands.review", "hil.commands.compare",
    "hil.commands.rig",
    "hil.commands.commission",
    "hil.commands.faults",
    "hil.commands.fuzz",
    "hil.commands.soak",
    "hil.commands.doctor",
    "hil.commands.campaign",
    "hil.commands.margins",
    "hil.commands.tune",
    "hil.commands.identify",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil", description="ARCBF hydraulic-arm controller: offline study and HIL over CAN.")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue                      # a subcommand not shipped in this build
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ArcHilError as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
