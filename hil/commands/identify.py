"""``hil excite`` and ``hil identify``: the arm's own numbers from runs made for it.

``hil excite [--scenario S] [--truth T] --out DIR`` runs the excitation (a move to the middle
of the workspace, then a five-frequency multi-sine within the valve's and the cylinder's
limits) with ARCBF against the emulator's plant (``--truth``: an arm other than the
scenario's) and writes its run directory. ``hil identify RUN... [--scenario S] --out FILE``
fits inertia, gravity term, friction, flow gain, bulk modulus and leakage from run
directories and writes a scenario TOML fragment (each value with its standard deviation and
the runs it came from, and what could not be identified); ``--scenario-out FILE`` also writes
the whole scenario with them, for ``hil run --scenario``. ``hil identify-bench [--scenario S]
[--seed N]`` measures the identification's aims on an arm drawn from a seed (exit 1: missed).
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

from controller.params import load_scenario, load_scenario_mapping, paper_scenario_path, scenario_toml
from hil.identification import bench as identification_bench
from hil.identification.excite import EXCITATION_S, run_excitation
from hil.identification.fit import apply, fragment, identify


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``excite`` and ``identify``."""
    ex = subparsers.add_parser("excite", help="run an excitation for hil identify",
                               description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ex.add_argument("--scenario", type=Path, default=None, help="scenario TOML (default: the paper's)")
    ex.add_argument("--truth", type=Path, default=None,
                    help="the emulator's arm, when it is not the scenario's (a scenario TOML)")
    ex.add_argument("--duration-s", type=float, default=EXCITATION_S,
                    help=f"length of the multi-sine (default {EXCITATION_S:g} s)")
    ex.add_argument("--controller", default=None,
                    help="the law that tracks the excitation (default PID: before identification "
                         "the model-based laws are not to be trusted)")
    ex.add_argument("--out", type=Path, default=Path("runs"), help="root of run directories")
    ex.set_defaults(func=_excite)

    idf = subparsers.add_parser("identify", help="fit the arm's parameters from runs",
                                description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    idf.add_argument("runs", type=Path, nargs="+", metavar="RUN", help="run directories")
    idf.add_argument("--scenario", type=Path, default=None,
                     help="the known side: geometry, supply, valve spool, friction shape "
                          "(default: the paper's)")
    idf.add_argument("--out", type=Path, required=True, help="the scenario TOML fragment to write")
    idf.add_argument("--scenario-out", type=Path, default=None,
                     help="also write the whole scenario with the identified values")
    idf.set_defaults(func=_identify)

    bench = subparsers.add_parser(
        "identify-bench", help="measure identification's aims on an arm drawn from a seed",
        description=identification_bench.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bench.add_argument("--scenario", type=Path, default=None,
                       help="the scenario the arm is drawn about (default: the paper's; "
                            "controller/scenarios/rig.toml for the rig's)")
    bench.add_argument("--seed", type=int, nargs="+", default=[5], metavar="N",
                       help="the draw (default 5); several: each in turn, then how many met the aims")
    bench.add_argument("--duration-s", type=float, default=EXCITATION_S,
                       help=f"length of the excitation's multi-sine (default {EXCITATION_S:g} s)")
    bench.add_argument("--out", type=Path, default=None, help="keep the excitation run here")
    bench.set_defaults(func=_bench)


def _excite(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario or paper_scenario_path())
    truth = load_scenario(args.truth) if args.truth else None
    path = run_excitation(scenario, args.out, truth=truth, duration_s=args.duration_s,
                          **({"controller": args.controller} if args.controller else {}))
    print(f"hil excite: {path}")
    print(f"next: hil identify {path} --out identified.toml")
    return 0


def _identify(args: argparse.Namespace) -> int:
    scenario_path = args.scenario or paper_scenario_path()
    scenario = load_scenario(scenario_path)
    ident = identify(args.runs, scenario)
    text = fragment(ident, scenario)
    args.out.write_text(text)
    print(text, end="")
    print(f"hil identify: wrote {args.out}")
    if args.scenario_out is not None:
        mapping = apply(tomllib.loads(Path(scenario_path).read_text()), ident, scenario)
        mapping["scenario"]["name"] = f"{scenario.name}-identified"
        load_scenario_mapping(mapping, str(args.scenario_out))         # valid before written
        args.scenario_out.write_text(scenario_toml(mapping))
        print(f"hil identify: wrote {args.scenario_out} (hil run --scenario {args.scenario_out})")
    return 0


def _bench(args: argparse.Namespace) -> int:
    met = []
    for seed in args.seed:
        result = identification_bench.run_bench(args.scenario or paper_scenario_path(), seed,
                                                out=args.out, excitation_s=args.duration_s)
        print(result.table(), end="\n\n" if len(args.seed) > 1 else "\n", flush=True)
        met.append((seed, not result.misses(), result.ratio))
    if len(met) > 1:
        print(f"identify-bench: aims met on {sum(ok for _s, ok, _r in met)} of {len(met)} draws; "
              + ", ".join(f"seed {s} {'met' if ok else 'MISSED'} (RMS ratio {r:.3g})" for s, ok, r in met))
    return 0 if all(ok for _s, ok, _r in met) else 1
