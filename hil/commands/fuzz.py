"""``hil fuzz [--frames N] [--seed S]``: random and mutated frames against the controller's
receiver (:mod:`hil.benchmarks.fuzz`): crashes, accepted corrupt frames beside the E2E
profile's residual, and how many of the accepted corrupt angle frames plausibility caught.

Exit status: 0 no crash, 1 a crash (a traceback out of the receiver).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.benchmarks import fuzz


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``fuzz`` sub-command."""
    parser = subparsers.add_parser("fuzz", help="random and mutated frames against the receiver",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=100_000, help="random and mutated frames (default 100000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random draws (default 0)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    figures = fuzz.fuzz(args.frames, args.seed)
    print(fuzz.format_figures(figures), flush=True)
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 1 if figures["crashes"] else 0
