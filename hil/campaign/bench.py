"""``hil campaign bench``: what an engine costs against bare runs, and what a second worker gives.

One command, one machine, ratios measured in the same run (absolute timings on a shared
machine are noisy, so the three are measured in turn, :data:`BENCH_ROUNDS` times, and each
figure is the best of its rounds):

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
from hil.campaign.execute import execute_run, warm_up
from hil.campaign.runner import run_campaign
from hil.campaign.spec import Campaign, load_campaign_mapping

#: name -> (limit, True if the measured value must be at most the limit).
AIMS = {"engine_overhead": (0.10, True), "two_worker_speedup": (1.8, False),
        "closed_loop_rtf_per_core": (20.0, False)}


#: The default benchmark: 16 runs of 20 s (the shipped campaign's), about 3 s of work for one
#: core here in the compiled loop (16 runs of 5 s had been 4 s in the Python loop; compiled,
#: 0.9 s, the engines' one-off costs, a pool, the journal's first part, the table, some 0.2 s,
#: were a quarter of it and a second worker could not pay for its start).
BENCH_SAMPLES, BENCH_DURATION_S = 16, 20.0
#: Rounds of the benchmark: bare, 1 and 2 workers in turn, the best of each kept.
BENCH_ROUNDS = 3


def bench_campaign(samples: int = BENCH_SAMPLES, duration_s: float = BENCH_DURATION_S) -> Campaign:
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


def run_bench(campaign: Campaign, *, dask: bool = False, rounds: int = BENCH_ROUNDS,
              emit: Callable[[str], None] = print) -> BenchResult:
    """Measure ``campaign`` bare, on 1 and 2 local workers (and 2 Dask workers with ``dask``),
    ``rounds`` times in turn; each figure is the best of its rounds (the machine's noise only
    ever adds time)."""
    quiet = lambda line: None                                      # noqa: E731
    runs = campaign.runs
    emit(f"campaign bench: {len(runs)} runs of {runs[0].duration_s:g} s ({campaign.name}), "
         f"{rounds} rounds, the best of each")
    warm_up()                                                      # imports, the plant's kernels
    bare, loop, walls = [], [], {"1 local": [], "2 local": [], "2 dask": []}

    def through(name: str, engine) -> None:
        with tempfile.TemporaryDirectory(prefix="hil-campaign-bench-") as tmp:
            start = time.perf_counter()
            run_campaign(campaign, Path(tmp), engine, emit=quiet)
            walls[name].append(time.perf_counter() - start)

    for k in range(rounds):
        start = time.perf_counter()
        rows = [execute_run(r) for r in runs]
        bare.append(time.perf_counter() - start)
        loop.append(sum(r["loop_wall_s"] for r in rows))
        through("1 local", LocalEngine(1))
        through("2 local", LocalEngine(2))
        emit(f"  round {k + 1}: bare {bare[-1]:.2f} s, 1 local worker {walls['1 local'][-1]:.2f} s, "
             f"2 local workers {walls['2 local'][-1]:.2f} s")
    if dask:
        # after the local rounds: the LocalCluster's scheduler runs in this process and would
        # take its share of the GIL from the bare runs
        engine = DaskEngine(None, 2)
        try:
            for k in range(rounds):
                through("2 dask", engine)
                emit(f"  round {k + 1}: 2 Dask workers {walls['2 dask'][-1]:.2f} s")
        finally:
            engine.close()
    simulated = sum(r.duration_s for r in runs)
    dask_wall = min(walls["2 dask"]) if dask else None
    result = BenchResult(len(runs), simulated, min(bare), min(loop), min(walls["1 local"]),
                         min(walls["2 local"]), dask_wall)
    emit(f"  bare, in this process:  {result.bare_s:7.2f} s  (closed loop "
         f"{result.closed_loop_rtf_per_core:.1f}x real time)")
    emit(f"  local engine, 1 worker : {result.one_worker_s:7.2f} s")
    emit(f"  local engine, 2 workers: {result.two_workers_s:7.2f} s")
    if dask_wall is not None:
        emit(f"  Dask LocalCluster, 2 workers: {dask_wall:7.2f} s ({dask_wall / result.two_workers_s:.2f}x "
             f"the local engine's)")
    met = result.aims_met()
    for name, (limit, at_most) in AIMS.items():
        value = getattr(result, name)
        shown = f"{value:+.1%}" if name == "engine_overhead" else f"{value:.2f}x"
        bound = f"<= {limit:.0%}" if at_most else f">= {limit:g}x"
        emit(f"  {name.replace('_', ' ')}: {shown} (aim {bound}) {'met' if met[name] else 'MISSED'}")
    return result
