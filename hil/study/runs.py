"""The runs of the paper's simulation study and of the eps sweep, offline on all cores.

:func:`study_specs` lists every (case, eps, controller) of the scenario and
:func:`sweep_specs` the sweep of tracking error against eps for the ARC variants in both
valve modes; :func:`run_all` runs them in a process pool (:func:`execute` is one run).
Their ``metrics.json`` entries (a stable interface, see :data:`RUN_KEYS`) are written by
:mod:`hil.study.report`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Callable, TextIO

from controller.errors import MeasurementError, TrajectoryError
from controller.params import Scenario
from hil.loops.guard import ControllerGuardTrip
from hil.loops.offline import run_offline
from hil.loops.recording import Recording

#: Controllers of the study (Section 4) and of the sweep.
STUDY_CONTROLLERS = ("ARCBF", "ARCF", "ARCB", "PID")
SWEEP_CONTROLLERS = ("ARCBF", "ARCF", "ARCB")
#: Keys of each entry of ``runs`` in metrics.json (more keys may follow; these stay).
RUN_KEYS = ("case", "valve_mode", "eps_m", "controller", "max_abs_deg", "mean_abs_deg", "rms_deg",
            "max_last10s_deg", "rms_last10s_deg", "wall_s")
#: Rows kept of a study run's recording for figures (every 2nd: 1 ms resolution).
FIGURE_DECIMATION = 2


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run of the study or the sweep."""

    kind: str            # "study" or "sweep"
    case: str
    valve_mode: str
    eps_m: float
    controller: str
    duration_s: float

    def label(self) -> str:
        return f"{self.kind} {self.case} {self.valve_mode} eps={self.eps_m:g} {self.controller}"


@dataclass(frozen=True)
class RunOutcome:
    """Metrics of one run, and its decimated recording for study runs."""

    spec: RunSpec
    metrics: dict[str, float]
    wall_s: float
    pressure_clamps: int
    saturated_fraction: float
    recording: Recording | None
    error: str | None = None

    def as_json(self) -> dict:
        s = self.spec
        entry = {"case": s.case, "valve_mode": s.valve_mode, "eps_m": s.eps_m,
                 "controller": s.controller}
        entry.update({k: _finite_or_none(v) for k, v in self.metrics.items()})
        entry.update(wall_s=round(self.wall_s, 3), duration_s=s.duration_s,
                     pressure_clamps=self.pressure_clamps,
                     saturated_fraction=self.saturated_fraction, error=self.error)
        return entry


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def study_specs(scenario: Scenario, duration_s: float | None = None) -> list[RunSpec]:
    """The paper's runs: every case at each of its eps, for every study controller."""
    return [RunSpec("study", c.name, c.valve_mode, eps, ctrl, duration_s or c.duration_s)
            for c in scenario.cases for eps in c.eps_m for ctrl in STUDY_CONTROLLERS]


def sweep_specs(scenario: Scenario, duration_s: float | None = None) -> list[RunSpec]:
    """Tracking error against eps for the ARC variants, in both valve modes."""
    sw = scenario.sweep
    return [RunSpec("sweep", sw.case, mode, eps, ctrl, duration_s or sw.duration_s)
            for mode in sw.valve_modes for eps in sw.eps_m for ctrl in SWEEP_CONTROLLERS]


def execute(scenario: Scenario, spec: RunSpec) -> RunOutcome:
    """Run one spec in this process (the unit of work of the pool)."""
    run_scenario = scenario.with_valve(spec.eps_m, spec.valve_mode)
    start = time.perf_counter()
    try:
        # a law the controller guard finds gone wrong is a result of the study, not handed to
        # the PID (which would hide it): the fault policy
        # (both run in the compiled loop, hil.loops.compiled; a sweep run keeps no recording)
        result = run_offline(run_scenario, run_scenario.case(spec.case), spec.controller,
                             spec.duration_s, fallback="fault", record=spec.kind == "study")
    except (ArithmeticError, MeasurementError, TrajectoryError, ControllerGuardTrip) as exc:
        nan = math.nan
        metrics = dict.fromkeys(("max_abs_deg", "mean_abs_deg", "rms_deg", "max_last10s_deg",
                                 "mean_abs_last10s_deg", "rms_last10s_deg"), nan)
        return RunOutcome(spec, metrics, time.perf_counter() - start, 0, nan, None,
                          error=f"{type(exc).__name__}: {exc}")
    keep = result.recording.decimated(FIGURE_DECIMATION) if spec.kind == "study" else None
    return RunOutcome(spec, result.metrics, result.wall_s, result.pressure_clamps,
                      result.saturated_fraction, keep)


def run_all(scenario: Scenario, specs: list[RunSpec], jobs: int | None = None,
            progress: Callable[[int, int, RunOutcome], None] | None = None) -> list[RunOutcome]:
    """Run ``specs`` on ``jobs`` processes (default: all cores); results in spec order.

    A sweep point that is also a study run (same case, valve, eps, controller, duration)
    runs once and serves both.
    """
    jobs = jobs or os.cpu_count() or 1
    unique: dict[tuple, RunSpec] = {}
    for spec in specs:
        key = _run_key(spec)
        if key not in unique or spec.kind == "study":   # a study run keeps its recording
            unique[key] = spec
    todo = list(unique.values())
    done: dict[tuple, RunOutcome] = {}

    def finished(outcome: RunOutcome) -> None:
        done[_run_key(outcome.spec)] = outcome
        if progress:
            progress(len(done), len(todo), outcome)

    if jobs == 1:
        for spec in todo:
            finished(execute(scenario, spec))
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for fut in as_completed([pool.submit(execute, scenario, spec) for spec in todo]):
                finished(fut.result())
    return [dataclasses.replace(done[_run_key(spec)], spec=spec) for spec in specs]


def _run_key(spec: RunSpec) -> tuple:
    return (spec.case, spec.valve_mode, spec.eps_m, spec.controller, spec.duration_s)


class ProgressLine:
    """A one-line-per-run progress display with elapsed time and an estimate of the rest."""

    def __init__(self, stream: TextIO | None = None):
        self.stream = stream if stream is not None else sys.stderr   # the stderr of now, not of import
        self.start = time.perf_counter()

    def __call__(self, done: int, total: int, outcome: RunOutcome) -> None:
        elapsed = time.perf_counter() - self.start
        eta = elapsed / done * (total - done)
        rms = outcome.metrics.get("rms_deg", math.nan)
        status = outcome.error or f"rms {rms:.3e} deg"
        self.stream.write(f"[{done:3d}/{total}] {elapsed:6.1f} s elapsed, ~{eta:5.1f} s left  "
                          f"{outcome.spec.label():<42} {status}\n")
        self.stream.flush()
