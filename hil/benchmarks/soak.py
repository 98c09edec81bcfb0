"""``hil soak --duration-s N``: the two-process real-time pair for a long run, minute by minute.

The same pair as ``hil bench-hil`` (a loopback hub, the plant emulator in real time as a
second process, the controller's loop here at 1 kHz, telemetry on: every period for the
first ``--telemetry-full-s``, then every 10th), for ``--duration-s``. A watcher thread
samples, every ``--minute-s`` (60 s): the resident memory (RSS, ``/proc/<pid>/status``) of
the controller process and of the emulator process, the run directory's disk use, and the
loop's cycle, overrun and skipped-period counters, and where the host's CPU time went
(:mod:`.host_cpu`: this program's processes, the others, a VM's steal). After the run the recording
(``recording.arrows``, streamed in chunks) is read batch by batch for the tracking RMS of
each minute. Printed: one row per minute, and the aims:

* RSS growth after the first minute under 5 %, for both processes (the largest RSS of any
  later minute against the first minute's);
* deadline misses under 0.5 % in every minute;
* the run directory within its disk budget (``--disk-budget-mb``);
* no minute's miss rate over twice the run's median minute (misses that come in bursts
  are a stall somewhere, not the host's steady cost).

Each minute's row says what share of the machine's CPU time this program's processes took
(the loop, the emulator, the hub, the telemetry worker), what the other processes took, and
what the hypervisor stole from a virtual machine: a bad minute that comes with a steal or
another job's burst is the host's, one without them this program's.

``--compare-telemetry``: telemetry on in every other minute only (the even minutes; the
odd ones build no timing dict and push nothing, as ``hil bench-hil`` alternates its
blocks), and the deadline misses of the on minutes against the off minutes: at most
:data:`TELEMETRY_MISS_BUDGET` (1.5x) what the same pair misses without telemetry, measured
side by side in one run, since these hosts drift by 2-3x from day to day. The off minutes'
rate is floored at :data:`MISS_RATE_FLOOR` (1 in 10,000) for the ratio.

The command exits 1 when an aim is missed. ``soak.json`` in the run directory has the rows.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from hil.benchmarks.host_cpu import cpu_shares, sample_cpu
from hil.benchmarks.realtime import DEADLINE_MISS_BUDGET, bench
from hil.node.options import NodeOptions

#: The most RSS may grow after the first minute (the issue's aim).
RSS_GROWTH_BUDGET = 0.05
#: The most a minute's miss rate may be of the run's median minute.
MINUTE_OVER_MEDIAN_BUDGET = 2.0
#: ``--compare-telemetry``: the most the on minutes may miss of the off minutes' rate.
TELEMETRY_MISS_BUDGET = 1.5
#: The off minutes' miss rate is taken as at least this for the ratio (none missed is not
#: an infinitely better run than one period in ten thousand).
MISS_RATE_FLOOR = 1e-4


def rss_bytes(pid: int) -> int | None:
    """Resident set size of process ``pid`` (Linux ``/proc``), None if it is gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def dir_bytes(path: Path) -> int:
    try:
        return sum(p.stat().st_size for p in path.iterdir() if p.is_file())
    except OSError:
        return 0


class Watcher:
    """Samples RSS, disk and the loop's counters every ``every_s`` (a thread)."""

    def __init__(self, every_s: float, emit=lambda line: None) -> None:
        self.every_s = every_s
        self.emit = emit
        self.samples: list[dict[str, Any]] = []
        self.loop = None
        self.emulator_pid: int | None = None
        self.rundir: Path | None = None
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0

    def attach(self, prepared, emulator) -> None:
        self.emulator_pid = emulator.pid
        self.rundir = prepared.rundir.path
        prepared.observer = self._on_loop

    def _on_loop(self, loop) -> None:
        self.loop = loop
        self._t0 = time.monotonic()
        self._sample()
        self._thread = threading.Thread(target=self._run, name="soak-watcher", daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        stats = getattr(self.loop, "stats", None)
        if self.samples and stats is not None and stats.cycles == self.samples[-1]["cycles"]:
            return          # the loop has ended (closing files, telemetry): not the run's memory
        self.samples.append({
            "t_s": time.monotonic() - self._t0,
            "controller_rss_mb": (rss_bytes(os.getpid()) or 0) / 1e6,
            "emulator_rss_mb": (rss_bytes(self.emulator_pid) or 0) / 1e6 if self.emulator_pid else math.nan,
            "disk_mb": dir_bytes(self.rundir) / 1e6 if self.rundir else math.nan,
            "cycles": stats.cycles if stats else 0,
            "overruns": stats.overruns if stats else 0,
            "skipped": stats.skipped_periods if stats else 0,
            "cpu": sample_cpu(),
        })

    def _run(self) -> None:
        while not self._done.wait(self.every_s):
            n = len(self.samples)
            self._sample()
            if len(self.samples) == n:
                return
            a, b = self.samples[-2], self.samples[-1]
            misses, scheduled, shares = b["minute"] = minute_figures(a, b)
            self.emit(f"hil soak: {b['t_s']:7.0f} s  controller RSS {b['controller_rss_mb']:.1f} MB, emulator "
                      f"{b['emulator_rss_mb']:.1f} MB, disk {b['disk_mb']:.1f} MB, misses "
                      f"{misses / scheduled if scheduled else math.nan:.3%}, CPU ours {shares['ours']:.1%} "
                      f"others {shares['others']:.1%} steal {shares['steal']:.1%}")

    def stop(self) -> None:
        """Stop sampling (a minute cut short by the end of the run is left out)."""
        self._done.set()
        if self._thread is not None:
            self._thread.join(5.0)


def minute_figures(a: dict[str, Any], b: dict[str, Any]) -> tuple[int, int, dict[str, float]]:
    """Between the watcher's samples ``a`` and ``b``: the deadlines missed (overruns and
    skipped periods), the periods scheduled, and the machine's CPU shares
    (:func:`hil.benchmarks.host_cpu.cpu_shares`)."""
    skipped = b["skipped"] - a["skipped"]
    return ((b["overruns"] - a["overruns"]) + skipped, (b["cycles"] - a["cycles"]) + skipped,
            cpu_shares(a.get("cpu"), b.get("cpu")))


def rms_per_minute(recording: Path, minute_s: float) -> list[float]:
    """Tracking RMS [deg] of each ``minute_s`` of a recording, read batch by batch."""
    sums: dict[int, list[float]] = {}
    try:
        with pa.OSFile(str(recording), "rb") as fh:
            reader = pa.ipc.open_stream(fh)
            names = reader.schema.names
            it, ie = names.index("t_s"), names.index("e_rad")
            while True:
                try:
                    batch = reader.read_next_batch()
                except (StopIteration, pa.ArrowInvalid, OSError):
                    break
                t = batch.column(it).to_numpy()
                e = np.degrees(batch.column(ie).to_numpy())
                minute = (t // minute_s).astype(int)
                for m in np.unique(minute):
                    sel = e[minute == m]
                    acc = sums.setdefault(int(m), [0.0, 0])
                    acc[0] += float(np.dot(sel, sel))
                    acc[1] += sel.size
    except (OSError, pa.ArrowInvalid):
        return []
    return [math.sqrt(s / n) if n else math.nan for _m, (s, n) in sorted(sums.items())]


def soak(duration_s: float, *, out: Path, minute_s: float = 60.0, rt_priority: int | None = 50,
         peer_rt_priority: int | None = 40, disk_budget_mb: float = NodeOptions.disk_budget_mb,
         telemetry_full_s: float = NodeOptions.telemetry_full_s, sensor_timeout_s: float = 0.2,
         scenario: Path | None = None, no_rrd: bool = False, command_timeout_s: float = 0.1,
         compare_telemetry: bool = False, cpu: int | None = None, emit=print,
         progress=lambda line: None) -> dict[str, Any]:
    """The soak run (see the module docstring); returns its rows and verdicts.

    ``sensor_timeout_s`` is 0.2 s rather than ``hil run``'s 0.05 s: on a shared machine a
    peer process stalls for 50-90 ms now and then over half an hour, which would end the
    soak in FAULT (a correct reaction, counted in the misses) before it measured anything.
    ``scenario`` is the scenario file of both processes (default the paper's); ``no_rrd``
    leaves the telemetry's recording out; ``command_timeout_s`` is the emulator's valve
    watchdog (wall time; a host that stalls longer ends the run in FAULT); ``compare_telemetry``
    turns the telemetry on in every other minute only (see the module docstring); ``cpu`` runs
    the loop thread on that core alone, the other processes kept off it. The result counts the residual monitor's alarms
    (events and a FAULT of its reasons, :mod:`hil.loops.residuals`): a healthy run has none.
    """
    options = NodeOptions(mode="realtime", duration_s=duration_s, rate_hz=1000.0, out=out,
                          sensor_timeout_s=sensor_timeout_s,
                          rt_priority=rt_priority, cpu=cpu, startup_timeout_s=10.0,
                          disk_budget_mb=disk_budget_mb,
                          telemetry_full_s=telemetry_full_s, scenario=scenario, no_rrd=no_rrd)
    options.check()
    watcher = Watcher(minute_s, progress)
    try:
        figures = bench(options, peer_rt_priority=peer_rt_priority, command_timeout_s=command_timeout_s,
                        emit=emit, on_started=watcher.attach,
                        alternate_block_s=minute_s if compare_telemetry else None)
    finally:
        watcher.stop()
    rundir = Path(figures["run_directory"])
    rms = rms_per_minute(rundir / "recording.arrows", minute_s)
    samples = watcher.samples
    rows = []
    for i in range(1, len(samples)):
        a, b = samples[i - 1], samples[i]
        misses, scheduled, shares = b.get("minute") or minute_figures(a, b)
        rows.append({"minute": i, "t_s": b["t_s"], "controller_rss_mb": b["controller_rss_mb"],
                     "emulator_rss_mb": b["emulator_rss_mb"], "disk_mb": b["disk_mb"],
                     "deadline_miss_rate": misses / scheduled if scheduled else math.nan,
                     "misses": misses, "scheduled": scheduled,
                     "telemetry": ("on" if (i - 1) % 2 == 1 else "off") if compare_telemetry
                     else ("off" if no_rrd else "on"),
                     "rms_deg": rms[i - 1] if i - 1 < len(rms) else math.nan,
                     "cpu_ours": shares["ours"], "cpu_others": shares["others"],
                     "cpu_steal": shares["steal"],
                     **{f"cpu_{role}": shares[role] for role in ("controller", "emulator", "hub", "telemetry")}})
    full = [r for r in rows if r["t_s"] >= minute_s * 0.99]
    verdict: dict[str, Any] = {}
    for proc in ("controller", "emulator"):
        if len(full) >= 2:
            first = full[0][f"{proc}_rss_mb"]
            peak = max(r[f"{proc}_rss_mb"] for r in full[1:])
            verdict[f"{proc}_rss_growth"] = (peak - first) / first if first else math.nan
        else:
            verdict[f"{proc}_rss_growth"] = math.nan
    verdict["worst_minute_miss_rate"] = max((r["deadline_miss_rate"] for r in full), default=math.nan)
    worst = max((r for r in full if math.isfinite(r["deadline_miss_rate"])),
                key=lambda r: r["deadline_miss_rate"], default=None)
    verdict["worst_minute"] = worst["minute"] if worst else None
    rates = [r["deadline_miss_rate"] for r in full if math.isfinite(r["deadline_miss_rate"])]
    median = float(np.median(rates)) if rates else math.nan
    verdict["median_minute_miss_rate"] = median
    verdict["worst_minute_over_median"] = (
        verdict["worst_minute_miss_rate"] / max(median, MISS_RATE_FLOOR) if rates else math.nan)
    comparison = telemetry_comparison(full) if compare_telemetry else None
    verdict["disk_mb"] = rows[-1]["disk_mb"] if rows else math.nan
    verdict["disk_budget_mb"] = disk_budget_mb
    verdict["within_aims"] = bool(
        full and all(verdict[f"{p}_rss_growth"] < RSS_GROWTH_BUDGET for p in ("controller", "emulator"))
        and verdict["worst_minute_miss_rate"] < DEADLINE_MISS_BUDGET
        and verdict["worst_minute_over_median"] <= MINUTE_OVER_MEDIAN_BUDGET
        and (comparison is None or comparison["ratio"] <= TELEMETRY_MISS_BUDGET)
        and verdict["disk_mb"] <= disk_budget_mb and figures["outcome"] == "completed")
    alarms = residual_alarms(rundir / "metrics.json")
    result = {"duration_s": duration_s, "minute_s": minute_s, "rows": rows, "verdict": verdict,
              "telemetry_comparison": comparison,
              "scenario": str(scenario) if scenario else "paper", "residual_alarms": alarms,
              "outcome": figures["outcome"], "run_directory": str(rundir),
              "overall_miss_rate": figures["deadline_miss_rate"], "rms_deg": figures["rms_deg"]}
    (rundir / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def telemetry_comparison(rows: list[dict[str, Any]]) -> dict[str, float]:
    """The on minutes' deadline-miss rate against the off minutes' (the off rate floored at
    :data:`MISS_RATE_FLOOR`); NaN where a kind of minute is missing."""
    out: dict[str, float] = {}
    for kind in ("on", "off"):
        misses = sum(r["misses"] for r in rows if r["telemetry"] == kind)
        scheduled = sum(r["scheduled"] for r in rows if r["telemetry"] == kind)
        out[f"{kind}_minutes"] = sum(1 for r in rows if r["telemetry"] == kind)
        out[f"{kind}_miss_rate"] = misses / scheduled if scheduled else math.nan
    out["ratio"] = (out["on_miss_rate"] / max(out["off_miss_rate"], MISS_RATE_FLOOR)
                    if out["on_minutes"] and out["off_minutes"] else math.nan)
    return out


def residual_alarms(metrics_path: Path) -> list[dict[str, Any]]:
    """The residual monitor's alarms of a run (its events, and a FAULT of its reasons)."""
    try:
        m = json.loads(metrics_path.read_text())
    except (OSError, ValueError):
        return []
    reasons = ("model_residual", "flow_residual")
    return [e for e in m.get("supervisor", {}).get("events", []) if e.get("reason") in reasons]


def _host_line(r: dict[str, Any], minute: int) -> str:
    """Where the host's CPU went in ``minute`` against the run's median minute."""
    row = next(x for x in r["rows"] if x["minute"] == minute)

    def median(key: str) -> float:
        values = [x[key] for x in r["rows"] if math.isfinite(x.get(key, math.nan))]
        return float(np.median(values)) if values else math.nan

    keys = ("ours", "controller", "emulator", "hub", "telemetry", "others", "steal")
    names = ("CPU ours", "loop", "emulator", "hub", "telemetry", "others", "steal")
    worst = ", ".join(f"{n} {row.get(f'cpu_{k}', math.nan):.1%}" for n, k in zip(names, keys))
    typical = ", ".join(f"{n} {median(f'cpu_{k}'):.1%}" for n, k in zip(names, keys))
    return f"  the worst minute ({minute}): {worst}\n  the median minute: {typical}"


def format_soak(r: dict[str, Any]) -> str:
    lines = [f"hil soak: {r['duration_s']:g} s at 1 kHz over the two-process hub, outcome {r['outcome']}, "
             f"run directory {r['run_directory']}",
             "(CPU: shares of the machine's CPU time: ours = this program's processes, of which the"
             " loop's process, the emulator, the hub and the telemetry worker; others = the other"
             " processes; steal = taken by the hypervisor)",
             f"{'minute':>6} {'ctl RSS MB':>10} {'emu RSS MB':>10} {'disk MB':>8} {'misses':>8} {'RMS deg':>10}"
             f" {'telemetry':>9} {'CPU ours':>8} {'loop':>6} {'emu':>6} {'hub':>6} {'tel':>6} {'others':>7}"
             f" {'steal':>6}"]
    for row in r["rows"]:
        lines.append(f"{row['minute']:>6} {row['controller_rss_mb']:>10.1f} {row['emulator_rss_mb']:>10.1f} "
                     f"{row['disk_mb']:>8.1f} {row['deadline_miss_rate']:>8.3%} {row['rms_deg']:>10.3g}"
                     f" {row.get('telemetry', ''):>9} {row.get('cpu_ours', math.nan):>8.1%}"
                     + "".join(f" {row.get(f'cpu_{role}', math.nan):>6.1%}"
                               for role in ("controller", "emulator", "hub", "telemetry"))
                     + f" {row.get('cpu_others', math.nan):>7.1%} {row.get('cpu_steal', math.nan):>6.1%}")
    v = r["verdict"]
    lines += [
        f"RSS growth after the first minute: controller {v['controller_rss_growth']:.1%}, emulator "
        f"{v['emulator_rss_growth']:.1%}   aim < {RSS_GROWTH_BUDGET:.0%}",
        f"deadline misses, worst minute {v['worst_minute_miss_rate']:.3%} (whole run "
        f"{r['overall_miss_rate']:.3%})   aim < {DEADLINE_MISS_BUDGET:.1%} in every minute",
        f"worst minute {v['worst_minute_over_median']:.2f}x the median minute "
        f"({v['median_minute_miss_rate']:.3%})   aim <= {MINUTE_OVER_MEDIAN_BUDGET:g}x",
        *([_host_line(r, v["worst_minute"])] if v.get("worst_minute") is not None else []),
        *([f"telemetry on {c['on_miss_rate']:.3%} ({c['on_minutes']} minutes) against off "
           f"{c['off_miss_rate']:.3%} ({c['off_minutes']}): {c['ratio']:.2f}x   aim <= {TELEMETRY_MISS_BUDGET:g}x"]
          if (c := r.get("telemetry_comparison")) else []),
        f"disk {v['disk_mb']:.1f} MB of the budget {v['disk_budget_mb']:g} MB",
        f"residual monitor ({r.get('scenario', 'paper')}): {len(r.get('residual_alarms', []))} alarms   aim 0"
        + "".join(f"\n  {e['t_s']:.3f} s {e['reason']}: {e['message']}" for e in r.get("residual_alarms", [])[:5]),
        f"verdict: {'within the aims' if v['within_aims'] else 'an aim is MISSED'}",
    ]
    return "\n".join(lines)
