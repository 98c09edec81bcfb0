"""``hil bench-hil``: the real-time loop's timing at 1 kHz across two processes, and what
telemetry costs it.

Starts a python-can-remote hub on 127.0.0.1 (a free port; never another address), the
plant emulator as a subprocess in real-time mode on it, and runs the controller node's
real-time loop in this process for ``--duration-s``. Prints, from one run: the
deadline-miss rate, the period jitter p50/p99/max as a fraction of the period, the
compute time (read + step + write) per period, the loop's whole work per period (compute,
then recording and telemetry, then housekeeping), and the sensor-frame-to-command
latency, plus the tracking error.

Telemetry on against off (``--telemetry both``, the default): the bench runs with
telemetry off (no sink: the loop builds nothing) and on (``telemetry.rrd`` written by the
worker process, as in every ``hil run``), ``--repeat`` pairs in the order off, on, on,
off, ... (so that a drift in the machine's load weighs on both alike), and reports the
on/off ratios of the work and of the compute per period (mean and median). The mean
carries everything telemetry adds: the pushes, the conversion every 16th period, the
batch piped every 0.1 s and the worker process competing for the CPU (which shows in
read and write). Telemetry may add at most 10 % (:data:`TELEMETRY_BUDGET`, on the mean
work); the command exits 1 beyond it. Absolute timings on a shared 2-core machine are
noisy: the fractions of the period and the ratios are the figures to compare.

Each run directory holds the usual files plus ``hub.log`` and ``emulator.log``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import threading
from dataclasses import replace
from pathlib import Path

from controller.errors import ConfigError
from hil.busconfig import open_bus, safe_shutdown
from hil.canlink import DRAIN_MODES, controller_can_filters
from hil.commands.benchmark import TELEMETRY_BUDGET
from hil.commands.run import NodeOptions, prepare_controller_node, run_controller_node, stop_on_signals
from hil.hub import child_env, remote_hub, set_fifo, stop_process

#: ``--telemetry`` choices: the runs of one repetition, in order.
TELEMETRY_RUNS = {"both": ("off", "on"), "on": ("on",), "off": ("off",)}


def emulator_command(url: str, options: NodeOptions, command_timeout_s: float) -> list[str]:
    """The plant-emulator command line for a real-time run on the hub ``url``."""
    cmd = [sys.executable, "-m", "plant_emulator", "--mode", "realtime", "-i", "remote", "-c", url,
           "--eps", repr(options.eps_m), "--valve-mode", options.valve_mode,
           "--sensor-rate-hz", repr(options.rate_hz), "--command-timeout-s", repr(command_timeout_s)]
    if options.scenario is not None:
        cmd += ["--scenario", str(options.scenario)]
    return cmd


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``bench-hil`` sub-command."""
    p = subparsers.add_parser("bench-hil", help="real-time loop timing at 1 kHz over the two-process hub",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration-s", type=float, default=5.0, help="controller time of the run (default 5)")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="loop and sensor rate (default 1000)")
    p.add_argument("--rt-priority", type=int, default=50,
                   help="SCHED_FIFO priority of the loop thread, 0 for none (default 50)")
    p.add_argument("--peer-rt-priority", type=int, default=40,
                   help="SCHED_FIFO priority of the hub and emulator processes, 0 for none (default 40)")
    p.add_argument("--drain", choices=DRAIN_MODES, default="poll", help="how the loop takes frames")
    p.add_argument("--spin-s", type=float, default=200e-6, help="busy-wait before each deadline")
    p.add_argument("--sensor-timeout-s", type=float, default=0.05, help="sensor frame timeout")
    p.add_argument("--command-timeout-s", type=float, default=0.1, help="the emulator's valve watchdog")
    p.add_argument("--telemetry", choices=tuple(TELEMETRY_RUNS), default="both",
                   help="run with telemetry off and on and compare (both, the default), or one")
    p.add_argument("--repeat", type=int, default=2,
                   help="with --telemetry both: this many off/on pairs, in the order off, on, "
                        "on, off, ... (default 2)")
    p.add_argument("--out", type=Path, default=Path("runs"), help="root of run directories")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.set_defaults(func=run)


def bench(options: NodeOptions, *, peer_rt_priority: int | None, command_timeout_s: float,
          stop_event: threading.Event | None = None, emit=print) -> dict:
    """Hub + emulator subprocess + controller loop here; returns the benchmark figures."""
    if options.mode != "realtime":
        raise ConfigError("bench-hil measures the real-time loop")
    # The node first (its telemetry worker takes a second or two to start), the plant after:
    # runs with telemetry on and off then start controlling after the same wait.
    prepared = prepare_controller_node(options, emit=emit)
    tmp = Path(tempfile.mkdtemp(prefix="hil-bench-"))
    hub_log, emu_log = tmp / "hub.log", tmp / "emulator.log"
    result = None
    try:
        with remote_hub(hub_log, rt_priority=peer_rt_priority) as url:
            with open(emu_log, "wb") as out:
                emu = subprocess.Popen(emulator_command(url, options, command_timeout_s), stdout=out,
                                       stderr=subprocess.STDOUT, env=child_env())
                try:
                    peers_fifo = bool(peer_rt_priority) and set_fifo(emu.pid, peer_rt_priority)
                    bus = open_bus({"interface": "remote", "channel": url},
                                   can_filters=controller_can_filters())
                    try:
                        result = run_controller_node(
                            bus, options, stop_event=stop_event, emit=emit, prepared=prepared,
                            extra_metrics={"bench": {"hub": url, "peer_rt_priority":
                                                     peer_rt_priority if peers_fifo else None}})
                    finally:
                        safe_shutdown(bus)
                finally:
                    stop_process(emu)
    finally:
        if prepared.telemetry is not None:
            prepared.telemetry.close()               # closed by the run; here if it never ran
        if result is not None:
            for log in (hub_log, emu_log):
                if log.exists():
                    shutil.copy(log, result.rundir.path / log.name)
        shutil.rmtree(tmp, ignore_errors=True)
    m = result.metrics
    t = m["timing"]
    figures = {
        "rate_hz": options.rate_hz, "period_s": t["period_s"], "cycles": t["cycles"],
        "deadline_miss_rate": t["deadline_miss_rate"], "deadline_misses": t["deadline_misses"],
        "overruns": t["overruns"], "skipped_periods": t["skipped_periods"],
        "jitter_p50_frac": t["jitter_p50_frac"], "jitter_p99_frac": t["jitter_p99_frac"],
        "jitter_max_frac": t["jitter_max_frac"],
        "jitter_p50_us": t["jitter_p50_s"] * 1e6, "jitter_p99_us": t["jitter_p99_s"] * 1e6,
        "jitter_max_us": t["jitter_max_s"] * 1e6,
        "compute_p50_frac": t["compute_p50_frac"], "compute_p99_frac": t["compute_p99_frac"],
        "compute_p50_us": t["compute_p50_s"] * 1e6, "compute_p99_us": t["compute_p99_s"] * 1e6,
        "compute_max_us": t["compute_max_s"] * 1e6, "compute_mean_us": t["compute_mean_s"] * 1e6,
        "work_p50_us": t["work_p50_s"] * 1e6, "work_p99_us": t["work_p99_s"] * 1e6,
        "work_mean_us": t["work_mean_s"] * 1e6, "work_p50_frac": t["work_p50_frac"],
        "record_p50_us": t["record_p50_s"] * 1e6, "record_mean_us": t["record_mean_s"] * 1e6,
        "record_max_us": t["record_max_s"] * 1e6,
        "read_p50_us": t["read_p50_s"] * 1e6, "step_p50_us": t["step_p50_s"] * 1e6,
        "write_p50_us": t["write_p50_s"] * 1e6,
        "latency_p50_us": t["latency_p50_s"] * 1e6, "latency_p99_us": t["latency_p99_s"] * 1e6,
        "latency_max_us": t["latency_max_s"] * 1e6,
        "latency_p50_frac": t["latency_p50_frac"], "latency_p99_frac": t["latency_p99_frac"],
        "repeated_sample_fraction": (t["repeated_samples"] / t["samples"]) if t["samples"] else None,
        "rms_deg": m["rms_deg"], "max_abs_deg": m["max_abs_deg"], "outcome": m["outcome"],
        "rt_priority": m.get("rt_priority"), "peer_rt_priority": m["bench"]["peer_rt_priority"],
        "drain": options.drain, "run_directory": str(result.rundir.path),
        "telemetry": "off" if options.no_rrd else "on",
    }
    result.metrics["bench"].update(figures)
    result.rundir.write_metrics(result.metrics)
    return figures


def format_figures(f: dict) -> str:
    return "\n".join([
        f"bench-hil: {f['rate_hz']:g} Hz over the two-process hub, {f['cycles']} cycles "
        f"(loop SCHED_FIFO {f['rt_priority'] or 'off'}, hub/emulator SCHED_FIFO "
        f"{f['peer_rt_priority'] or 'off'}, drain {f['drain']}), outcome {f['outcome']}",
        f"  deadline misses   {f['deadline_miss_rate']:8.3%}  ({f['deadline_misses']}: {f['overruns']} overruns, "
        f"{f['skipped_periods']} skipped periods)   aim < 0.5%",
        f"  period jitter     p50 {f['jitter_p50_frac']:7.2%}  p99 {f['jitter_p99_frac']:7.2%}  "
        f"max {f['jitter_max_frac']:7.2%} of the period   (p99 {f['jitter_p99_us']:.0f} us; aim p99 < 25%)",
        f"  compute/period    p50 {f['compute_p50_frac']:7.2%}  p99 {f['compute_p99_frac']:7.2%}   "
        f"(p50 {f['compute_p50_us']:.0f} us = read {f['read_p50_us']:.0f} + step {f['step_p50_us']:.0f} "
        f"+ write {f['write_p50_us']:.0f} us; p99 {f['compute_p99_us']:.0f} us)",
        f"  work/period       p50 {f['work_p50_frac']:7.2%}  mean {f['work_mean_us']:5.0f} us   "
        f"(compute, then recording+telemetry p50 {f['record_p50_us']:.1f} us, mean "
        f"{f['record_mean_us']:.1f} us, then housekeeping; telemetry {f['telemetry']})",
        f"  sensor-to-command p50 {f['latency_p50_us']:7.0f} us  p99 {f['latency_p99_us']:7.0f} us  "
        f"max {f['latency_max_us']:7.0f} us   (p50 {f['latency_p50_frac']:.2f}, p99 "
        f"{f['latency_p99_frac']:.2f} periods)",
        f"  samples without a new encoder frame: {f['repeated_sample_fraction']:.1%}; "
        f"tracking RMS {f['rms_deg']:.3g} deg, max {f['max_abs_deg']:.3g} deg",
        f"  run directory {f['run_directory']}",
    ])


def compare_telemetry(runs: dict[str, list[dict]]) -> dict:
    """On/off ratios of the per-period work and compute, from the figures of the runs of each.

    Per kind, the means and medians are averaged over its runs; the ratio is on / off.
    """
    def avg(kind: str, key: str) -> float:
        values = [f[key] for f in runs[kind]]
        return sum(values) / len(values)

    out: dict = {"runs_each": len(runs["on"]), "budget": TELEMETRY_BUDGET}
    for key in ("work_mean_us", "work_p50_us", "compute_mean_us", "compute_p50_us",
                "record_mean_us", "read_p50_us", "write_p50_us", "deadline_miss_rate"):
        out[f"off_{key}"], out[f"on_{key}"] = avg("off", key), avg("on", key)
    for key in ("work_mean", "work_p50", "compute_mean", "compute_p50"):
        out[f"{key}_ratio"] = out[f"on_{key}_us"] / out[f"off_{key}_us"]
    out["telemetry_block_mean_us"] = out["on_record_mean_us"] - out["off_record_mean_us"]
    out["within_budget"] = out["work_mean_ratio"] <= TELEMETRY_BUDGET
    return out


def format_comparison(c: dict) -> str:
    return "\n".join([
        f"telemetry on/off ({c['runs_each']} run(s) each; budget {c['budget']:.2f} on the mean work):",
        f"  work/period       mean {c['on_work_mean_us']:5.0f} / {c['off_work_mean_us']:5.0f} us = "
        f"{c['work_mean_ratio']:.3f}   p50 {c['on_work_p50_us']:5.0f} / {c['off_work_p50_us']:5.0f} us = "
        f"{c['work_p50_ratio']:.3f}",
        f"  compute/period    mean {c['on_compute_mean_us']:5.0f} / {c['off_compute_mean_us']:5.0f} us = "
        f"{c['compute_mean_ratio']:.3f}   p50 {c['on_compute_p50_us']:5.0f} / "
        f"{c['off_compute_p50_us']:5.0f} us = {c['compute_p50_ratio']:.3f}",
        f"  telemetry in the loop {c['telemetry_block_mean_us']:.1f} us a period on average "
        f"({c['telemetry_block_mean_us'] / c['off_work_mean_us']:.1%} of the work off); "
        f"deadline misses {c['on_deadline_miss_rate']:.3%} on, {c['off_deadline_miss_rate']:.3%} off",
        "  within budget" if c["within_budget"] else
        f"  telemetry adds more than {c['budget'] - 1:.0%} to the work per period",
    ])


def run(args: argparse.Namespace) -> int:
    if args.repeat < 1:
        raise ConfigError(f"--repeat must be >= 1, got {args.repeat}")
    options = NodeOptions(mode="realtime", duration_s=args.duration_s, rate_hz=args.rate_hz,
                          sensor_timeout_s=args.sensor_timeout_s, out=args.out,
                          rt_priority=args.rt_priority or None, drain=args.drain, spin_s=args.spin_s,
                          startup_timeout_s=10.0)
    options.check()
    kinds = TELEMETRY_RUNS[args.telemetry]
    runs: dict[str, list[dict]] = {kind: [] for kind in kinds}
    stop = threading.Event()
    status = 0
    with stop_on_signals(stop):
        for repetition in range(args.repeat if len(kinds) > 1 else 1):
            # off, on | on, off | ...: a drift of the machine's load weighs on both alike
            for kind in kinds if repetition % 2 == 0 else kinds[::-1]:
                if stop.is_set():
                    break
                figures = bench(replace(options, no_rrd=kind == "off"),
                                peer_rt_priority=args.peer_rt_priority or None,
                                command_timeout_s=args.command_timeout_s, stop_event=stop,
                                emit=lambda text: None)
                runs[kind].append(figures)
                print(format_figures(figures), flush=True)
                if figures["outcome"] == "fault":
                    status = 1
    result: dict = {"runs": [f for kind in kinds for f in runs[kind]]}
    if len(kinds) > 1 and all(runs[kind] for kind in kinds):
        comparison = compare_telemetry(runs)
        result["telemetry"] = comparison
        print(format_comparison(comparison), flush=True)
        if not comparison["within_budget"]:
            status = 1
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return status
