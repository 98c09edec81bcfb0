"""Where a campaign's runs execute: a process pool on this machine, or a Dask cluster.

Both engines take the runs still to do and hand each finished run's row to a callback in
the calling process, as it finishes (:class:`Engine`). Each run executes
:func:`hil.campaign.execute.execute_run` in a worker process, so the same run gives the same
row, to the last digit, on either engine.

A worker that dies (killed, out of memory) is replaced and its runs are run again, up to
:data:`MAX_ATTEMPTS` executions each; a run that has killed that many workers gets a ``lost``
row (the next ``hil campaign run`` tries it again).

* :class:`LocalEngine` keeps exactly one run per worker in flight, so when the pool breaks
  it knows which runs were on it.
* :class:`DaskEngine` submits every run to a ``dask.distributed`` scheduler (given by its
  address, or a ``LocalCluster`` it starts on 127.0.0.1); the scheduler itself moves the runs
  of a dead worker to the others (``distributed.scheduler.allowed-failures`` times).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

from hil.campaign.execute import execute_run, lost_row, warm_up
from hil.campaign.spec import CampaignError, CampaignRun

#: Executions of one run (the first and the retries after its worker died) before it is lost.
MAX_ATTEMPTS = 3

RowCallback = Callable[[dict[str, Any]], None]


class Engine(Protocol):
    """Runs campaign runs and reports each row as it finishes."""

    name: str

    @property
    def workers(self) -> int: ...

    def run(self, runs: Sequence[CampaignRun], done: RowCallback) -> None: ...

    def close(self) -> None: ...


class LocalEngine:
    """A process pool of ``jobs`` workers on this machine (the default engine)."""

    name = "local"

    def __init__(self, jobs: int | None = None, loop: str = "auto") -> None:
        jobs = jobs or os.cpu_count() or 1
        if jobs < 1:
            raise CampaignError(f"--jobs must be >= 1, got {jobs}")
        self.jobs = jobs
        #: The offline loop of every run (:func:`hil.campaign.execute.execute_run`).
        self.loop = loop
        #: Times a worker died during :meth:`run` (the pool was replaced each time).
        self.worker_deaths = 0
        #: Called with the pool's worker PIDs whenever a pool starts (tests kill one).
        self.on_pool: Callable[[list[int]], None] | None = None

    @property
    def workers(self) -> int:
        return self.jobs

    def run(self, runs: Sequence[CampaignRun], done: RowCallback) -> None:
        attempts = {r.run_id: 0 for r in runs}
        queue = list(reversed(runs))                      # pop() takes them in plan order
        if queue:
            warm_up()                                     # the forked workers start warm
        while queue:
            with ProcessPoolExecutor(max_workers=self.jobs) as pool:
                in_flight: dict[Any, CampaignRun] = {}
                try:
                    self._drain(pool, queue, in_flight, attempts, done)
                except BrokenProcessPool:
                    self.worker_deaths += 1
                    for fut, run in in_flight.items():   # rows that made it, then retries
                        if fut.done() and fut.exception() is None:
                            done(fut.result())
                        elif attempts[run.run_id] >= MAX_ATTEMPTS:
                            done(lost_row(run, attempts[run.run_id],
                                          f"its worker died {attempts[run.run_id]} times"))
                        else:
                            queue.append(run)
                except BaseException:
                    for fut in in_flight:
                        fut.cancel()
                    raise

    def _drain(self, pool: ProcessPoolExecutor, queue: list[CampaignRun],
               in_flight: dict[Any, CampaignRun], attempts: dict[str, int],
               done: RowCallback) -> None:
        announced = False
        while queue or in_flight:
            while queue and len(in_flight) < self.jobs:
                run = queue.pop()
                attempts[run.run_id] += 1
                in_flight[pool.submit(execute_run, run, self.loop)] = run
            if not announced and self.on_pool is not None:
                announced = True
                self.on_pool(list(pool._processes))      # noqa: SLF001 - started by submit
            finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
            for fut in finished:
                row = fut.result()                        # BrokenProcessPool if a worker died
                run = in_flight.pop(fut)
                row["attempts"] = attempts[run.run_id]
                done(row)

    def close(self) -> None:
        pass


class DaskEngine:
    """Runs on a ``dask.distributed`` cluster: the scheduler at ``address``, or (``address``
    None) a ``LocalCluster`` of ``jobs`` single-threaded worker processes on 127.0.0.1.

    Raises:
        CampaignError: dask.distributed is not installed, or the scheduler does not answer.
    """

    name = "dask"

    def __init__(self, address: str | None = None, jobs: int | None = None,
                 connect_timeout_s: float = 10.0, loop: str = "auto") -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise CampaignError("--engine dask needs dask.distributed: pip install "
                                "'arcbf-hil[dask]' (or 'dask[distributed]')") from exc
        self._cluster = None
        self.loop = loop
        if address is None:
            self._cluster = LocalCluster(n_workers=jobs or os.cpu_count() or 1, threads_per_worker=1,
                                         processes=True, host="127.0.0.1", dashboard_address=None)
            address = self._cluster.scheduler_address
        self.address = address
        try:
            self.client = Client(address, timeout=connect_timeout_s)
        except (OSError, TimeoutError) as exc:
            self.close()
            raise CampaignError(f"no Dask scheduler answers at {address}: {exc}") from exc
        self.client.run(warm_up)                          # every worker there now starts warm

    @property
    def workers(self) -> int:
        info = self.client.scheduler_info()
        return sum(w.get("nthreads", 1) for w in info.get("workers", {}).values())

    def run(self, runs: Sequence[CampaignRun], done: RowCallback) -> None:
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        by_key = {}
        futures = []
        for run in runs:
            fut = self.client.submit(execute_run, run, self.loop, key=f"arcbf-run-{run.run_id}", pure=False)
            by_key[fut.key] = run
            futures.append(fut)
        try:
            for fut in as_completed(futures):
                run = by_key[fut.key]
                # exception() waits while the run is computed again: a result still held by a
                # worker that died after it finished is lost and recomputed elsewhere, and
                # as_completed hands such a future over pending; it finishes without an error.
                exc = fut.exception()
                if exc is None:
                    done(fut.result())
                elif isinstance(exc, KilledWorker):
                    done(lost_row(run, MAX_ATTEMPTS, f"its workers died: {exc}"))
                else:
                    done(lost_row(run, 1, f"dask: {type(exc).__name__}: {exc}"))
                fut.release()
        finally:
            for fut in futures:
                if not fut.done():
                    fut.cancel()

    def close(self) -> None:
        client = getattr(self, "client", None)
        if client is not None:
            client.close()
            self.client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None


#: Engine name -> constructor taking (address, jobs, loop).
ENGINES: dict[str, Callable[[str | None, int | None, str], Engine]] = {
    "local": lambda address, jobs, loop: LocalEngine(jobs, loop),
    "dask": lambda address, jobs, loop: DaskEngine(address, jobs, loop=loop),
}


def make_engine(name: str, *, scheduler: str | None = None, jobs: int | None = None,
                loop: str = "auto") -> Engine:
    """The engine called ``name`` (:data:`ENGINES`).

    Raises:
        CampaignError: unknown engine, or ``scheduler`` with the local engine.
    """
    if name not in ENGINES:
        raise CampaignError(f"unknown engine {name!r}; choose from {sorted(ENGINES)}")
    if scheduler is not None and name != "dask":
        raise CampaignError("--scheduler needs --engine dask")
    return ENGINES[name](scheduler, jobs, loop)
