"""One campaign run, in whatever process an engine gives it: the row of the results table.

:func:`execute_run` builds the run's scenario from its mapping, runs the offline closed loop
(:func:`hil.loops.offline.run_offline`) and returns its row. A run that diverges or is
refused by the controller is a result with its error, not a crash of the campaign; so is any
other exception, recorded with its type, so that one bad sample cannot stop a campaign of
thousands. The row's metrics are those of the study's ``metrics.json`` (:data:`METRIC_KEYS`).
"""

from __future__ import annotations

import math
import os
import socket
import time
from typing import Any

from controller.errors import ArcHilError
from controller.params import load_scenario_mapping
from hil.campaign.spec import CampaignRun
from hil.loops.metrics import COMMAND_METRIC_KEYS
from hil.loops.offline import rig_loop_uncached, run_offline

#: Tracking metrics of a row, as the study's metrics.json names them (degrees)...
TRACKING_METRIC_KEYS = ("max_abs_deg", "mean_abs_deg", "rms_deg", "max_last10s_deg",
                        "mean_abs_last10s_deg", "rms_last10s_deg")
#: ... and with the command's chatter (:func:`hil.loops.metrics.command_metrics`).
METRIC_KEYS = TRACKING_METRIC_KEYS + COMMAND_METRIC_KEYS
#: Row status: a finished run, a run that ended in an error (diverged, refused), a run whose
#: worker died more often than the retries allow (run again by the next ``campaign run``).
STATUSES = ("ok", "failed", "lost")


def worker_name() -> str:
    """host:pid of this process (the ``worker`` column)."""
    return f"{socket.gethostname()}:{os.getpid()}"


def _row_of(run: CampaignRun) -> dict[str, Any]:
    """What a row says of its run before it ran: the ID, the sample and its values."""
    return {"run_id": run.run_id, "sample": run.sample, "case": run.case,
            "controller": run.controller, "duration_s": run.duration_s, **dict(run.values)}


def _no_metrics(status: str, error: str) -> dict[str, Any]:
    return {**dict.fromkeys(METRIC_KEYS, math.nan), "pressure_clamps": 0,
            "saturated_fraction": math.nan, "guard": None, "guard_t_s": None,
            "residual": None, "residual_t_s": None,
            "loop_wall_s": math.nan, "status": status, "error": error}


def execute_run(run: CampaignRun, loop: str = "auto") -> dict[str, Any]:
    """Run ``run`` in this process and return its row (see :mod:`hil.campaign.store`).

    ``loop``: :func:`hil.loops.offline.run_offline`'s (``auto``: the compiled loop, which the
    shipped campaigns' runs can all use; ``python``: the Python loop, the reference the
    compiled one is held to: the same row to the last digit but the wall times)."""
    start = time.perf_counter()
    row = _row_of(run)
    try:
        scenario = load_scenario_mapping(run.mapping, f"run {run.run_id}")
        plant = (load_scenario_mapping(run.plant_mapping, f"run {run.run_id} (the plant)")
                 if run.plant_mapping is not None else None)
        result = run_offline(scenario, scenario.case(run.case), run.controller, run.duration_s,
                             record=False, truth=plant, residuals="watch", loop=loop)
    except (ArithmeticError, ArcHilError, ValueError) as exc:   # diverged, refused
        row.update(_no_metrics("failed", f"{type(exc).__name__}: {exc}"))
    except Exception as exc:     # noqa: BLE001 - a bug in one sample must not end the campaign
        row.update(_no_metrics("failed", f"unexpected {type(exc).__name__}: {exc}"))
    else:
        guard = result.guard
        row.update({k: float(result.metrics[k]) for k in METRIC_KEYS},
                   pressure_clamps=int(result.pressure_clamps),
                   saturated_fraction=float(result.saturated_fraction),
                   guard=None if guard is None else guard.reason,
                   guard_t_s=None if guard is None else float(guard.t_s),
                   residual=None if result.residual is None else result.residual[1],
                   residual_t_s=None if result.residual is None else float(result.residual[0]),
                   loop_wall_s=float(result.wall_s), status="ok", error=None)
    row.update(wall_s=time.perf_counter() - start, worker=worker_name(), attempts=1)
    return row


def _warm_paper() -> None:
    """The paper scenario's runs: the paper's laws, the plant, the compiled loop."""
    from controller.params import load_paper_scenario

    scenario = load_paper_scenario()
    for name in ("ARCBF", "PID"):
        run_offline(scenario, scenario.cases[0], name, 0.005, record=False, residuals="watch")


def _warm_rig() -> None:
    """The rig scenario's runs: the valve-aware law, the estimator, the sensors, the rig's
    compiled loop."""
    from controller.params import load_scenario
    from hil.campaign.spec import shipped_scenario_path

    rig_path = shipped_scenario_path("rig")
    if rig_path is not None:
        rig = load_scenario(rig_path)
        for name in ("PID", "ARCBF"):
            run_offline(rig, rig.cases[0], name, 0.003, record=False, residuals="watch")


def warm_up() -> None:
    """Import and load everything a run needs (the compiled kernels of the laws, the plant and
    the compiled loop: loaded from numba's cache in about 2 s, compiled in tens of seconds
    the first time after an install), so that no run compiles and no run's wall time carries
    it. The local engine calls it before its pool forks, the Dask engine on every worker.

    When the cache is cold, a forked process compiles the rig's runs into numba's on-disk
    cache while this one compiles the paper's; this one then loads the rig's from the cache
    (or compiles whatever the other could not: its failure costs only time). Measured on a
    fresh cache: 19-26 s against 36-40 s in one process (docs/measurements.md)."""
    import multiprocessing
    import threading

    helper = None
    if (rig_loop_uncached() and hasattr(os, "fork") and threading.active_count() == 1
            and not multiprocessing.current_process().daemon):   # a Dask worker: one process
        helper = multiprocessing.get_context("fork").Process(target=_warm_rig, daemon=True)
        try:
            helper.start()
        except OSError:
            helper = None
    _warm_paper()
    if helper is not None:
        helper.join()
    _warm_rig()


def lost_row(run: CampaignRun, attempts: int, reason: str) -> dict[str, Any]:
    """The row of a run that no worker could finish (its worker died ``attempts`` times)."""
    return {**_row_of(run), **_no_metrics("lost", reason), "wall_s": math.nan, "worker": None,
            "attempts": attempts}
