"""``hil bench-hil``: the real-time loop's timing at 1 kHz over the two-process hub, and what
telemetry costs it (the long description is :mod:`hil.benchmarks.realtime`'s)."""

from __future__ import annotations

import argparse
import json
import math
import threading
from pathlib import Path

from controller.errors import ConfigError
from controller.params import load_paper_scenario
from hil.benchmarks import realtime as realtime_bench
from hil.can.canopen import pdo_cost
from hil.can.canopen.rig import load_rig, shipped_rig_path
from hil.can.native.realtime_link import DRAIN_MODES
from hil.node.options import NodeOptions
from hil.node.run import stop_on_signals


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``bench-hil`` sub-command."""
    p = subparsers.add_parser("bench-hil", help="real-time loop timing at 1 kHz over the two-process hub",
                              description=realtime_bench.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration-s", type=float, default=10.0, help="controller time of the run (default 10)")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="loop and sensor rate (default 1000)")
    p.add_argument("--rt-priority", type=int, default=50,
                   help="SCHED_FIFO priority of the loop thread, 0 for none (default 50)")
    p.add_argument("--peer-rt-priority", type=int, default=40,
                   help="SCHED_FIFO priority of the hub and emulator processes, 0 for none (default 40)")
    p.add_argument("--cpu", type=int, default=None, metavar="N",
                   help="run the loop thread on core N alone; the hub, the emulator and the "
                        "telemetry worker are kept off it (default: no pinning)")
    p.add_argument("--drain", choices=DRAIN_MODES, default="poll", help="how the loop takes frames")
    p.add_argument("--spin-s", type=float, default=200e-6, help="busy-wait before each deadline")
    p.add_argument("--sensor-timeout-s", type=float, default=0.05, help="sensor frame timeout")
    p.add_argument("--command-timeout-s", type=float, default=0.1, help="the emulator's valve watchdog")
    p.add_argument("--telemetry", choices=realtime_bench.TELEMETRY_MODES, default="both",
                   help="both (default): telemetry on in every other block of the run, compared "
                        "with the blocks between; on or off: the whole run")
    p.add_argument("--block-s", type=float, default=1.0,
                   help="with --telemetry both: length of the on and off blocks (default 1 s; "
                        f"the first {realtime_bench.SETTLE_S:g} s of each is left out)")
    p.add_argument("--scenario", type=Path, default=None,
                   help="scenario file of both processes (default the paper's; a rig runs e.g. "
                        "controller/scenarios/rig.toml)")
    p.add_argument("--sample-wait", type=float, default=NodeOptions.sample_wait, metavar="FRACTION",
                   help=f"the synchronous read's window, a fraction of the period (default "
                        f"{NodeOptions.sample_wait:g}; 0: the freshest at once)")
    p.add_argument("--out", type=Path, default=Path("runs"), help="root of run directories")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.add_argument("--rig", nargs="?", type=Path, const=shipped_rig_path(), default=None, metavar="FILE",
                   help="CANopen: run the native protocol, then this rig file's CANopen pair (default "
                        "the emulated rig), telemetry off in both, and compare their compute per "
                        "period; also time the PDO decode/encode against python-canopen's")
    p.add_argument("--runs", type=int, default=1,
                   help="runs (with --rig: rounds of both protocols, side by side); each run's fresh "
                        "samples and RMS against the lockstep RMS of the same case, and the aims "
                        "over the series (default 1; the issue's series is 5)")
    p.set_defaults(func=run)


def _print_series(runs: dict[str, list[dict]], options: NodeOptions) -> dict[str, dict]:
    """Each protocol's series against the lockstep RMS of the same case, printed."""
    lockstep = realtime_bench.lockstep_rms_deg(options)
    out = {protocol: realtime_bench.series(figures, lockstep) for protocol, figures in runs.items()}
    for protocol, summary in out.items():
        print(realtime_bench.format_series(protocol, summary), flush=True)
    return out


def run_rig(args: argparse.Namespace) -> int:
    """``--rig``: the native run, then the CANopen run beside it, and the comparison; ``--runs``
    rounds of the two, then each protocol's series."""
    runs: dict[str, list[dict]] = {"native": [], "canopen": []}
    comparisons = []
    for _round in range(args.runs):
        figures = {}
        for protocol, rig in (("native", None), ("canopen", args.rig)):
            options = NodeOptions(mode="realtime", duration_s=args.duration_s, rate_hz=args.rate_hz,
                                  sensor_timeout_s=args.sensor_timeout_s, out=args.out,
                                  rt_priority=args.rt_priority or None, cpu=args.cpu, drain=args.drain, spin_s=args.spin_s,
                                  startup_timeout_s=10.0, no_rrd=True, rig=rig, scenario=args.scenario,
                                  sample_wait=args.sample_wait)
            options.check()
            stop = threading.Event()
            with stop_on_signals(stop):
                figures[protocol] = realtime_bench.bench(
                    options, peer_rt_priority=args.peer_rt_priority or None,
                    command_timeout_s=args.command_timeout_s, stop_event=stop, emit=lambda text: None)
            print(realtime_bench.format_figures(figures[protocol]), flush=True)
            if stop.is_set():
                return 1
            runs[protocol].append(figures[protocol])
        rig = load_rig(args.rig)
        cost = pdo_cost.measure(rig, load_paper_scenario().sensors.channels)
        comparisons.append(realtime_bench.compare_protocols(figures["native"], figures["canopen"], cost))
        print(realtime_bench.format_protocols(comparisons[-1]), flush=True)
    summaries = _print_series(runs, options)
    if args.json:
        document = ({"native": runs["native"][0], "canopen": runs["canopen"][0], "comparison": comparisons[0]}
                    if args.runs == 1 else {"runs": runs, "comparisons": comparisons})
        args.json.write_text(json.dumps({**document, "series": summaries}, indent=2) + "\n")
    return 0 if all(c["within_budget"] for c in comparisons) and all(s["met"] for s in summaries.values()) else 1


def run(args: argparse.Namespace) -> int:
    if args.runs < 1:
        raise ConfigError(f"--runs must be at least 1, got {args.runs}")
    if args.rig is not None:
        return run_rig(args)
    if not (math.isfinite(args.block_s) and args.block_s > realtime_bench.SETTLE_S):
        raise ConfigError(f"--block-s must be longer than the {realtime_bench.SETTLE_S:g} s left out of "
                          f"each block, got {args.block_s}")
    options = NodeOptions(mode="realtime", duration_s=args.duration_s, rate_hz=args.rate_hz,
                          sensor_timeout_s=args.sensor_timeout_s, out=args.out,
                          rt_priority=args.rt_priority or None, cpu=args.cpu, drain=args.drain, spin_s=args.spin_s,
                          startup_timeout_s=10.0, no_rrd=args.telemetry == "off", scenario=args.scenario,
                          sample_wait=args.sample_wait)
    options.check()
    if args.telemetry == "both" and args.duration_s < 2 * args.block_s:
        raise ConfigError(f"--duration-s {args.duration_s:g} must cover at least two blocks of "
                          f"--block-s {args.block_s:g}")
    runs, status = [], 0
    for _run in range(args.runs):
        stop = threading.Event()
        with stop_on_signals(stop):
            figures = realtime_bench.bench(options, peer_rt_priority=args.peer_rt_priority or None,
                            command_timeout_s=args.command_timeout_s, stop_event=stop,
                            emit=lambda text: None,
                            alternate_block_s=args.block_s if args.telemetry == "both" else None)
        print(realtime_bench.format_figures(figures), flush=True)
        runs.append(figures)
        status = 1 if figures["outcome"] == "fault" else status
        comparison = figures.get("telemetry_comparison")
        if comparison is not None and "error" in comparison:
            print(f"telemetry on/off: not measured ({comparison['error']})", flush=True)
            status = 1
        elif comparison is not None:
            print(realtime_bench.format_comparison(comparison), flush=True)
            if not comparison["within_budget"]:
                status = 1
        if stop.is_set():
            return 1
    summaries = _print_series({"native": runs}, options)
    if args.json:
        document = runs[0] if args.runs == 1 else {"runs": runs, "series": summaries}
        args.json.write_text(json.dumps(document, indent=2) + "\n")
    return status
