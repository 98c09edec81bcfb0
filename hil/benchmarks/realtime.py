"""``hil bench-hil``: the real-time loop's timing at 1 kHz across two processes, and what
telemetry costs it.

Starts a python-can-remote hub on 127.0.0.1 (a free port; never another address), the
plant emulator as a subprocess in real-time mode on it, and runs the controller node's
real-time loop in this process for ``--duration-s``. Prints, from that one run: the
deadline-miss rate, the period jitter p50/p99/max as a fraction of the period, the
compute time (read + step + write) per period, the loop's whole work per period (compute,
then recording and telemetry, then housekeeping), and the sensor-frame-to-command
latency, plus the tracking error.

Telemetry on against off (``--telemetry both``, the default): in the same run, telemetry
(``telemetry.rrd`` written by the worker process, as in every ``hil run``) is on in every
other block of ``--block-s`` (1 s) and off in the blocks between: in an off block the
loop builds no timing dict, reads no frame counts and pushes nothing. The work and
compute per period of each on block are compared with those of the off blocks beside it,
leaving out the first :data:`SETTLE_S` (0.25 s) of every block (the worker takes a
block's last rows up to 0.1 s later), and the median over the on blocks is taken
(:func:`paired_ratio`), for the mean and the median per period. Alternating within one run pairs the two under the same load: two separate runs
on this shared 2-core machine differed by 10-15 % with telemetry the same, and within a
run the load drifts by as much over a few seconds. The mean carries what telemetry adds
on the loop's side (the timing dict, each push, the CAN counters piped every 0.1 s) and
what the worker process, busy with the on block's rows, takes from the loop (caches, the
other core), which shows in read and write. Telemetry may add at most 10 %
(:data:`TELEMETRY_BUDGET`, on the mean work); the command exits 1 beyond it, or if a run
cut short has no pair of blocks to compare. The run's ``telemetry.rrd`` then holds the on
blocks only. ``--telemetry on``/``off`` run it whole.

Absolute timings on a shared machine are noisy: the fractions of the period and the
ratios are the figures to compare. The run directory holds the usual files plus
``hub.log`` and ``emulator.log``.
"""


from __future__ import annotations

import math
import shutil
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from controller.errors import ConfigError
from hil.benchmarks.offline import TELEMETRY_BUDGET
from hil.can.busconfig import open_bus, safe_shutdown
from hil.can.hub import child_env, remote_hub, stop_process
from hil.can.canopen.links import rig_can_filters
from hil.can.native.links import controller_can_filters
from hil.loops.clock import keep_off_core, other_cores
from hil.loops.offline import run_offline
from hil.node.options import NodeOptions, node_scenario
from hil.node.run import prepare_controller_node, run_controller_node

#: ``--telemetry`` choices.
TELEMETRY_MODES = ("both", "on", "off")


def on_block(block: int):
    """The telemetry gate of an on/off comparison: on in the odd blocks of ``block`` periods."""
    return lambda k: (k // block) % 2 == 1


#: Seconds at the start of each block left out of the comparison: the worker takes a
#: block's rows up to one flush interval (0.1 s) later, so its work on an on block's last
#: rows falls into the next block.
SETTLE_S = 0.25


def emulator_command(url: str, options: NodeOptions, command_timeout_s: float,
                     rt_priority: int | None = None) -> list[str]:
    """The plant-emulator command line for a real-time run on the hub ``url`` (in SCHED_FIFO
    at ``rt_priority``, which it takes once built: see ``plant_emulator.node.cli``)."""
    cmd = [sys.executable, "-m", "plant_emulator", "--mode", "realtime", "-i", "remote", "-c", url,
           "--eps", repr(options.eps_m), "--valve-mode", options.valve_mode,
           "--sensor-rate-hz", repr(options.rate_hz), "--command-timeout-s", repr(command_timeout_s),
           "--rt-priority", str(rt_priority or 0)]
    if options.scenario is not None:
        cmd += ["--scenario", str(options.scenario)]
    if options.rig is not None:
        cmd += ["--rig", str(options.rig), "--period-s", repr(1.0 / options.rate_hz)]
    return cmd


def bench(options: NodeOptions, *, peer_rt_priority: int | None, command_timeout_s: float,
          stop_event: threading.Event | None = None, emit=print,
          alternate_block_s: float | None = None,
          on_started: Callable[[object, subprocess.Popen], None] | None = None) -> dict:
    """Hub + emulator subprocess + controller loop here; returns the benchmark figures.

    ``alternate_block_s``: telemetry on in every other block of that length only, and the
    figures get a ``"telemetry_comparison"`` of the on and off blocks
    (:func:`compare_blocks`; ``{"error": ...}`` if the run had no pair of blocks).
    """
    if options.mode != "realtime":
        raise ConfigError("bench-hil measures the real-time loop")
    if alternate_block_s is not None and options.no_rrd:
        raise ConfigError("an on/off comparison needs the telemetry on (no --no-rrd)")
    # The node first (its telemetry worker takes a second or two to start), then the plant.
    prepared = prepare_controller_node(options, emit=emit)
    block = None
    if alternate_block_s is not None and prepared.telemetry is not None:
        block = max(1, int(round(alternate_block_s * options.rate_hz)))
        prepared.telemetry_gate = on_block(block)
    tmp = Path(tempfile.mkdtemp(prefix="hil-bench-"))
    hub_log, emu_log = tmp / "hub.log", tmp / "emulator.log"
    result = None
    try:
        with remote_hub(hub_log, rt_priority=peer_rt_priority, cores=other_cores(options.cpu)) as url:
            with open(emu_log, "wb") as out:
                emu = subprocess.Popen(emulator_command(url, options, command_timeout_s, peer_rt_priority),
                                       stdout=out, stderr=subprocess.STDOUT, env=child_env())
                try:
                    peers_cores = keep_off_core(emu.pid, options.cpu)
                    if on_started is not None:
                        on_started(prepared, emu)
                    filters = (controller_can_filters() if prepared.rig is None
                               else rig_can_filters(prepared.rig))
                    bus = open_bus({"interface": "remote", "channel": url}, can_filters=filters)
                    try:
                        result = run_controller_node(
                            bus, options, stop_event=stop_event, emit=emit, prepared=prepared,
                            extra_metrics={"bench": {"hub": url, "peer_rt_priority": peer_rt_priority,
                                                     "peers_cores": peers_cores}})
                    finally:
                        safe_shutdown(bus)
                finally:
                    stop_process(emu)
        if result is not None and peer_rt_priority and b"refused" in emu_log.read_bytes():
            result.metrics["bench"]["peer_rt_priority"] = None   # the emulator could not have it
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
        "longest_stall_s": (t.get("longest_stall") or {}).get("s"),
        "longest_stall_where": (t.get("longest_stall") or {}).get("where"),
        "rt_priority": m.get("rt_priority"), "peer_rt_priority": m["bench"]["peer_rt_priority"],
        "cpu": m.get("cpu"), "peers_cores": m["bench"].get("peers_cores"),
        "drain": options.drain, "run_directory": str(result.rundir.path),
        "telemetry": "off" if options.no_rrd else ("alternating" if block else "on"),
        "protocol": "native" if options.rig is None else "canopen",
    }
    if block is not None and result.timing_stats is not None:
        settle = int(round(SETTLE_S * options.rate_hz))
        try:
            figures["telemetry_comparison"] = compare_blocks(result.timing_stats, block, settle)
        except ConfigError as exc:                   # a run cut short: no pair of blocks
            figures["telemetry_comparison"] = {"error": str(exc)}
    result.metrics["bench"].update(figures)
    result.rundir.write_metrics(result.metrics)
    return figures


def _cores_text(f: dict) -> str:
    if f.get("cpu") is None:
        return ""
    peers = f.get("peers_cores")
    return f", loop on core {f['cpu']}" + (f", the others on {','.join(map(str, peers))}" if peers else "")


def format_figures(f: dict) -> str:
    return "\n".join([
        f"bench-hil: {f['rate_hz']:g} Hz over the two-process hub, {f.get('protocol', 'native')} protocol, "
        f"{f['cycles']} cycles "
        f"(loop SCHED_FIFO {f['rt_priority'] or 'off'}, hub/emulator SCHED_FIFO "
        f"{f['peer_rt_priority'] or 'off'}, drain {f['drain']}{_cores_text(f)}), outcome {f['outcome']}",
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


#: ``hil bench-hil --rig``: the most CANopen's compute per period may be of the native
#: protocol's in the run beside it (the issue's aim).
CANOPEN_COMPUTE_BUDGET = 1.3
#: Deadline misses a run may have (the issue's aim).
DEADLINE_MISS_BUDGET = 0.005


def compare_protocols(native: dict, canopen: dict, pdo_cost: dict) -> dict:
    """CANopen's run against the native run beside it: the compute ratios (mean and p50) and
    the deadline misses, against the aims; plus the PDO decode/encode cost per period."""
    mean = canopen["compute_mean_us"] / native["compute_mean_us"]
    p50 = canopen["compute_p50_us"] / native["compute_p50_us"]
    return {"compute_mean_ratio": mean, "compute_p50_ratio": p50,
            "canopen_deadline_miss_rate": canopen["deadline_miss_rate"],
            "native_deadline_miss_rate": native["deadline_miss_rate"],
            "within_budget": bool(mean <= CANOPEN_COMPUTE_BUDGET
                                  and canopen["deadline_miss_rate"] < DEADLINE_MISS_BUDGET
                                  and canopen["outcome"] == "completed"),
            "pdo_cost": pdo_cost}


def format_protocols(c: dict) -> str:
    cost = c["pdo_cost"]
    return "\n".join([
        f"CANopen against native, runs side by side: compute per period mean {c['compute_mean_ratio']:.2f}x, "
        f"p50 {c['compute_p50_ratio']:.2f}x   aim <= {CANOPEN_COMPUTE_BUDGET:g}x",
        f"  deadline misses CANopen {c['canopen_deadline_miss_rate']:.3%}, native "
        f"{c['native_deadline_miss_rate']:.3%}   aim < {DEADLINE_MISS_BUDGET:.1%}",
        f"  PDOs per period ({cost['tpdos_per_period']} TPDOs decoded to SI, the valve RPDO encoded): "
        f"python-canopen's PdoMap {cost['canopen_per_period_s'] * 1e6:.1f} us, this toolkit's one-step "
        f"codec {cost['codec_per_period_s'] * 1e6:.1f} us ({cost['ratio']:.1f}x less)",
        f"  verdict: {'within the aims' if c['within_budget'] else 'an aim is MISSED'}",
    ])


#: Real time's sample aims (issue 21): a fresh encoder sample in this share of a run's periods,
FRESH_SAMPLE_AIM = 0.99
#: its tracking RMS at most this many times the lockstep RMS of the same case,
RMS_RATIO_AIM = 2.0
#: both in at least this share of a series' runs (4 of 5).
RUNS_WITHIN_AIM = 0.8


def lockstep_rms_deg(options: NodeOptions) -> float:
    """The tracking RMS [deg] of the run's controller, case and duration in lockstep: the
    offline loop, which a lockstep pair over a bus reproduces to the last digit."""
    scenario = node_scenario(options)
    result = run_offline(scenario, scenario.case(options.case), options.controller,
                         duration_s=options.duration_s, record=False)
    return float(result.metrics["rms_deg"])


def series(runs: list[dict], lockstep_rms: float) -> dict:
    """A series of one protocol's runs against the aims: each run's fresh-sample share, its
    RMS against ``lockstep_rms`` and whether it meets both; the count that does, and the
    verdict (at least :data:`RUNS_WITHIN_AIM` of the runs)."""
    rows = []
    for f in runs:
        repeated = f["repeated_sample_fraction"]
        fresh = math.nan if repeated is None else 1.0 - repeated
        ratio = f["rms_deg"] / lockstep_rms if lockstep_rms > 0 else math.nan
        rows.append({"fresh": fresh, "rms_ratio": ratio, "outcome": f["outcome"],
                     "fresh_ok": bool(fresh >= FRESH_SAMPLE_AIM),
                     "rms_ok": bool(ratio <= RMS_RATIO_AIM and f["outcome"] == "completed"),
                     "deadline_miss_rate": f["deadline_miss_rate"],
                     "longest_stall_s": f.get("longest_stall_s"), "longest_stall_where": f.get("longest_stall_where")})
    both = sum(r["fresh_ok"] and r["rms_ok"] for r in rows)
    need = math.ceil(RUNS_WITHIN_AIM * len(rows) - 1e-9)
    return {"runs": rows, "lockstep_rms_deg": lockstep_rms, "fresh_ok": sum(r["fresh_ok"] for r in rows),
            "rms_ok": sum(r["rms_ok"] for r in rows), "both_ok": both, "needed": need,
            "met": bool(rows) and both >= need}


def format_series(protocol: str, s: dict) -> str:
    rows = s["runs"]
    lines = [f"{protocol}: {len(rows)} runs against the lockstep RMS of the same case "
             f"({s['lockstep_rms_deg']:.3e} deg)"]
    for i, r in enumerate(rows, 1):
        stall = (f"{r['longest_stall_s'] * 1e3:.1f} ms {r['longest_stall_where']}"
                 if r["longest_stall_s"] is not None else "none")
        lines.append(f"  run {i}: fresh {r['fresh']:.1%}, RMS {r['rms_ratio']:.2f}x lockstep, "
                     f"deadline misses {r['deadline_miss_rate']:.2%}, longest stall {stall}, {r['outcome']}")
    lines.append(f"  fresh >= {FRESH_SAMPLE_AIM:.0%}: {s['fresh_ok']} of {len(rows)}; RMS <= "
                 f"{RMS_RATIO_AIM:g}x lockstep: {s['rms_ok']} of {len(rows)}; both: {s['both_ok']} of "
                 f"{len(rows)}   aim: both in {s['needed']} of {len(rows)}: "
                 f"{'MET' if s['met'] else 'NOT MET'}")
    return "\n".join(lines)


def block_ratios(ticks: np.ndarray, values: np.ndarray, block: int, statistic=np.mean,
                 settle: int = 0) -> list[float]:
    """On/off ratios of ``statistic`` of ``values`` by blocks of ``block`` ticks (odd: on),
    one per on block: against the mean of the off blocks either side, which cancels a
    drift of the machine's load. The first ``settle`` ticks of each block are left out,
    and so are blocks with fewer than half their other periods (the last one, say).

    Raises:
        ConfigError: not one on block next to an off block.
    """
    kept = ticks % block >= settle
    ticks, values = ticks[kept], values[kept]
    index = ticks // block
    per = {int(i): float(statistic(values[index == i])) for i in np.unique(index)
           if np.count_nonzero(index == i) >= max(1, (block - settle) // 2)}
    ratios = []
    for i, value in per.items():
        if i % 2 == 1:
            sides = [per[j] for j in (i - 1, i + 1) if j in per]
            if sides:
                ratios.append(value / (sum(sides) / len(sides)))
    if not ratios:
        raise ConfigError("no on block next to an off block: --duration-s must cover at least "
                          "two blocks of --block-s")
    return ratios


def paired_ratio(ticks: np.ndarray, values: np.ndarray, block: int, statistic=np.mean,
                 settle: int = 0) -> float:
    """The median of :func:`block_ratios`: a load spike of the host in one block (this
    shared VM has them: a sensor stall of 85 ms once) does not decide the verdict; a cost
    of telemetry's shows in every block.

    Raises:
        ConfigError: not one on block next to an off block.
    """
    return float(np.median(block_ratios(ticks, values, block, statistic, settle)))


def compare_blocks(stats, block: int, settle: int = 0) -> dict:
    """Telemetry on against off within one run, from its :class:`hil.loops.timing.TimingStats`:
    the per-period timing of the on blocks (odd blocks of ``block`` ticks,
    :func:`on_block`) against the off blocks, as :func:`paired_ratio` ratios; the pooled
    means and medians of each kind are given too. Only the periods that computed and sent a
    command count, and not the first ``settle`` of each block; work, compute and record
    are split by the tick of their period; a cycle overran if it ended after the next
    deadline (jitter + work > period).
    """
    period = stats.period_s
    compute_ticks = np.asarray(stats.compute_ticks)
    compute, record = np.asarray(stats.compute_s), np.asarray(stats.record_s)
    settled = compute_ticks % block >= settle
    compute_ticks, compute, record = compute_ticks[settled], compute[settled], record[settled]
    # the cycles that computed and sent a command: the start-up wait (short cycles, all in
    # the first, off, block) and a fault's safe-state cycles are not the loop's work
    active = np.isin(np.asarray(stats.cycle_ticks), compute_ticks)
    cycle_ticks = np.asarray(stats.cycle_ticks)[active]
    work, late = np.asarray(stats.work_s)[active], np.asarray(stats.jitter_s)[active]
    on_cycle = (cycle_ticks // block) % 2 == 1
    on_compute = (compute_ticks // block) % 2 == 1
    out: dict = {"block_periods": block, "settle_periods": settle, "budget": TELEMETRY_BUDGET}
    for kind, cycles, computed in (("on", on_cycle, on_compute), ("off", ~on_cycle, ~on_compute)):
        if not cycles.any() or not computed.any():
            raise ConfigError(f"no {kind} block in the run: --duration-s must cover at least two "
                              f"blocks of --block-s")
        out[f"{kind}_cycles"] = int(cycles.sum())
        out[f"{kind}_work_mean_us"] = float(work[cycles].mean() * 1e6)
        out[f"{kind}_work_p50_us"] = float(np.median(work[cycles]) * 1e6)
        out[f"{kind}_compute_mean_us"] = float(compute[computed].mean() * 1e6)
        out[f"{kind}_compute_p50_us"] = float(np.median(compute[computed]) * 1e6)
        out[f"{kind}_record_mean_us"] = float(record[computed].mean() * 1e6)
        out[f"{kind}_overrun_rate"] = float(np.mean(late[cycles] + work[cycles] > period))
    out["work_mean_ratios"] = block_ratios(cycle_ticks, work, block, settle=settle)
    out["work_mean_ratio"] = float(np.median(out["work_mean_ratios"]))   # as paired_ratio
    out["work_p50_ratio"] = paired_ratio(cycle_ticks, work, block, np.median, settle)
    out["compute_mean_ratio"] = paired_ratio(compute_ticks, compute, block, settle=settle)
    out["compute_p50_ratio"] = paired_ratio(compute_ticks, compute, block, np.median, settle)
    out["telemetry_block_mean_us"] = out["on_record_mean_us"] - out["off_record_mean_us"]
    out["within_budget"] = out["work_mean_ratio"] <= TELEMETRY_BUDGET
    return out


def format_comparison(c: dict) -> str:
    return "\n".join([
        f"telemetry on/off, alternate blocks of {c['block_periods']} periods in this run, the "
        f"first {c['settle_periods']} of each left out ({c['on_cycles']} cycles on, "
        f"{c['off_cycles']} off); ratio = the median over the on blocks of each against the "
        f"off blocks beside it; budget {c['budget']:.2f} on the mean work:",
        f"  work/period       mean {c['work_mean_ratio']:.3f}  p50 {c['work_p50_ratio']:.3f}   "
        f"(pooled: mean {c['on_work_mean_us']:.0f} / {c['off_work_mean_us']:.0f} us, p50 "
        f"{c['on_work_p50_us']:.0f} / {c['off_work_p50_us']:.0f} us)",
        "  mean work, each on block: " + " ".join(f"{r:.3f}" for r in c["work_mean_ratios"]),
        f"  compute/period    mean {c['compute_mean_ratio']:.3f}  p50 {c['compute_p50_ratio']:.3f}   "
        f"(pooled: mean {c['on_compute_mean_us']:.0f} / {c['off_compute_mean_us']:.0f} us, p50 "
        f"{c['on_compute_p50_us']:.0f} / {c['off_compute_p50_us']:.0f} us)",
        f"  telemetry in the loop {c['telemetry_block_mean_us']:.1f} us a period on average "
        f"({c['telemetry_block_mean_us'] / c['off_work_mean_us']:.1%} of the work off); overruns "
        f"{c['on_overrun_rate']:.3%} of the cycles on, {c['off_overrun_rate']:.3%} off",
        "  within budget" if c["within_budget"] else
        f"  telemetry adds more than {c['budget'] - 1:.0%} to the work per period",
    ])
