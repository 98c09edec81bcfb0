"""``hil campaign bench``: what an engine costs against bare runs, and what a second worker gives.

One command, one machine, ratios measured in the same run (absolute timings on a shared
machine are noisy):

* **bare**: the campaign's runs one after the other in this process
  (:func:`hil.campaign.execute.execute_run`, no pool, no table);
* **1 worker** and **2 workers**: the same runs through ``hil campaign run``'s whole path on
  the local engine, into a temporary directory (pool start-up, pickling, journal, table);
* optionally the same on a ``LocalCluster`` of 2 Dask workers.

Aims (:data:`AIMS`): the engine's overhead (1 worker against bare) at most 10 %, 2 workers at
least 1.8 times as fast as one, and the closed loop itself (simulated seconds per second of
the run's loop, in the bare runs) at least 20 times real time per core.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hil.campaign.engines import DaskEngine, LocalEngine
from hil.campaign.execute import execute_run
from hil.campaign.runner import run_campaign
from hil.campaign.spec import Campaign, load_campaign_mapping

#: name -> (limit, True if the measured value must be at most the limit).
AIMS = {"engine_overhead": (0.10, True), "two_worker_speedup": (1.8, False),
        "closed_loop_rtf_per_core": (20.0, False)}


def bench_campaign(samples: int = 12, duration_s: float = 2.0) -> Campaign:
    """The benchmark's campaign: ARCBF on Case 1 of the paper scenario over sampled truths."""
    data = {"campaign": {"name": "bench", "scenario": "paper", "cases": ["case1"],
                         "controllers": ["ARCBF"], "samples": samples, "seed": 7,
                         "duration_s": duration_s},
            "parameters": {
                "truth.sigma0_nm_per_rad": {"distribution": "uniform", "low": 5.0e5, "high": 2.0e6},
                "arm.mass_kg": {"distribution": "uniform", "low": 0.8, "high": 1.2, "relative": True},
                "valve.eps_m": {"distribution": "uniform", "low": 0.0, "high": 1.0e-4}}}
    return load_campaign_mapping(data, "<hil campaign bench>", Path("."))


@dataclass(frozen=True)
class BenchResult:
    runs: int
    simulated_s: float
    bare_s: float
    loop_s: float
    one_worker_s: float
    two_workers_s: float
    dask_two_workers_s: float | None

    @property
    def engine_overhead(self) -> float:
        return self.one_worker_s / self.bare_s - 1.0

    @property
    def two_worker_speedup(self) -> float:
        return self.one_worker_s / self.two_workers_s

    @property
    def closed_loop_rtf_per_core(self) -> float:
        return self.simulated_s / self.loop_s

    def aims_met(self) -> dict[str, bool]:
        met = {}
        for name, (limit, at_most) in AIMS.items():
            value = getattr(self, name)
            met[name] = value <= limit if at_most else value >= limit
        return met


def run_bench(campaign: Campaign, *, dask: bool = False,
              emit: Callable[[str], None] = print) -> BenchResult:
    """Measure ``campaign`` bare, on 1 and 2 local workers (and 2 Dask workers with ``dask``)."""
    quiet = lambda line: None                                      # noqa: E731
    runs = campaign.runs
    emit(f"campaign bench: {len(runs)} runs of {runs[0].duration_s:g} s ({campaign.name})")
    execute_run(runs[0])                                           # warm: imports, first-call costs
    start = time.perf_counter()
    rows = [execute_run(r) for r in runs]
    bare = time.perf_counter() - start
    loop = sum(r["loop_wall_s"] for r in rows)
    simulated = sum(r["duration_s"] for r in rows)
    emit(f"  bare, in this process:  {bare:7.2f} s  (closed loop {simulated / loop:.1f}x real time)")
    walls = {}
    for jobs in (1, 2):
        with tempfile.TemporaryDirectory(prefix="hil-campaign-bench-") as tmp:
            start = time.perf_counter()
            run_campaign(campaign, Path(tmp), LocalEngine(jobs), emit=quiet)
            walls[jobs] = time.perf_counter() - start
        emit(f"  local engine, {jobs} worker{'s' if jobs > 1 else ' '}: {walls[jobs]:7.2f} s")
    dask_wall = None
    if dask:
        engine = DaskEngine(None, 2)
        try:
            with tempfile.TemporaryDirectory(prefix="hil-campaign-bench-") as tmp:
                start = time.perf_counter()
                run_campaign(campaign, Path(tmp), engine, emit=quiet)
                dask_wall = time.perf_counter() - start
        finally:
            engine.close()
        emit(f"  dask LocalCluster, 2 workers: {dask_wall:7.2f} s  "
             f"({dask_wall / walls[2]:.2f}x the local engine's)")
    result = BenchResult(len(runs), simulated, bare, loop, walls[1], walls[2], dask_wall)
    met = result.aims_met()
    for name, (limit, at_most) in AIMS.items():
        value = getattr(result, name)
        shown = f"{value:+.1%}" if name == "engine_overhead" else f"{value:.2f}x"
        bound = f"<= {limit:.0%}" if at_most else f">= {limit:g}x"
        emit(f"  {name.replace('_', ' ')}: {shown} (aim {bound}) {'met' if met[name] else 'MISSED'}")
    return result
