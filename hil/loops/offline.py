"""Offline runs: a controller against the truth plant in this process, one scenario case."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from controller.errors import ConfigError
from controller.params import Scenario, StudyCase
from controller.registry import make_controller
from controller.motion import check_motion
from controller.trajectory import Reference, start_from
from hil.loops import compiled as compiled_loop
from hil.loops.guard import GuardTrip, guarded
from hil.loops.inprocess import InProcessLink
from hil.loops.lockstep import run_lockstep
from hil.loops.motion_files import case_reference
from hil.loops.metrics import command_metrics, tracking_metrics
from hil.loops.recording import Recorder, Recording, TrackingRecorder
from hil.loops.residuals import monitored
from hil.loops.telemetry_sink import TelemetrySink
from plant_emulator.faults import FaultSchedule
from plant_emulator.plant import HydraulicArmPlant
from plant_emulator.sensors import SensorModel


#: The loops :func:`run_offline` can run (its ``loop`` argument).
LOOPS = ("auto", "python", "compiled")
#: Whether the rig's compiled loop will compile (numba's cache cold): a campaign's warm-up then
#: compiles in two processes (:func:`hil.campaign.execute.warm_up`).
rig_loop_uncached = compiled_loop.rig_loop_uncached


@dataclass(frozen=True)
class OfflineResult:
    """An offline run: its recording, metrics, and what the plant had to correct."""

    recording: Recording | None
    """Every period's row (None when the run was asked for its metrics only)."""
    metrics: dict[str, float]
    wall_s: float
    pressure_clamps: int
    saturated_fraction: float
    guard: GuardTrip | None = None
    """The controller guard's first trip (:mod:`hil.loops.guard`), None if it never tripped
    (or there was no guard: the PID, the policy ``off``)."""
    residual: tuple[float, str, str] | None = None
    """The residual monitor's first alarm (t, reason, message; :mod:`hil.loops.residuals`)."""


def run_offline(scenario: Scenario, case: StudyCase, controller_name: str,
                duration_s: float | None = None,
                telemetry: TelemetrySink | None = None,
                faults: FaultSchedule | None = None, *, record: bool = True,
                trajectory: Reference | None = None, truth: Scenario | None = None,
                fallback: str = "watch", residuals: str = "off", loop: str = "auto") -> OfflineResult:
    """Run ``controller_name`` on ``case`` against the truth plant of ``scenario``, in process.

    ``scenario.valve`` is the truth valve of the run (see :meth:`Scenario.with_valve`).
    ``telemetry`` (owned and closed by the caller) gets every period and the run's events.
    ``faults``: a fault schedule's value and plant faults, as the emulator plays them
    (:class:`~hil.loops.inprocess.InProcessLink`). ``record=False`` keeps only what the
    metrics need (:class:`~hil.loops.recording.TrackingRecorder`): the result has no recording.
    ``trajectory`` replaces the case's (a hold, a move, a table, a sequence:
    :mod:`controller.motion`); it is checked anchored where the arm starts. ``truth``: the
    plant and its sensors are this scenario's while the controller keeps ``scenario`` as its
    design model (an arm that differs from the one the controller was given). ``fallback`` is
    the controller guard's policy (:data:`hil.loops.guard.POLICIES`; ``watch``, the default,
    records a trip in the result and changes nothing; the study runs ``fault``). ``residuals``
    is the residual monitor's (:data:`hil.loops.residuals.RESIDUAL_POLICIES`; ``off``, the
    default, costs nothing; ``watch``: its first alarm in the result's ``residual``; campaigns
    watch). ``loop``: ``auto`` runs the compiled loop (:mod:`hil.loops.compiled`: the whole run
    in one kernel call, the same recording, metrics, trip and alarm to the last digit) where it
    can run the run (no telemetry, :func:`hil.loops.compiled.eligible`) and numba is on, else
    the Python loop (:func:`hil.loops.lockstep.run_lockstep`); ``python`` always the latter;
    ``compiled`` the former or ConfigError.

    Raises:
        TrajectoryError: the trajectory leaves the workspace, or asks for more rate or
            acceleration than the valve and the cylinder give (:func:`controller.motion.check_motion`).
        ConfigError: unknown controller name.
        ControllerGuardTrip: the guard tripped with the ``fault`` policy.
        ConfigError: ``loop`` unknown, or ``compiled`` for a run the compiled loop cannot run.
    """
    if loop not in LOOPS:
        raise ConfigError(f"loop {loop!r}: choose one of {LOOPS}")
    duration_s = case.duration_s if duration_s is None else duration_s
    what = f"case {case.name}" if trajectory is None else "trajectory"
    trajectory = case_reference(case, scenario) if trajectory is None else trajectory
    check_motion(start_from(trajectory, 0.0, scenario.initial.q_rad, scenario.start.blend_s), 0.0,
                 duration_s, scenario, what)
    def on_switch(t: float, reason: str, message: str) -> None:
        if telemetry is not None:
            telemetry.event(t, message, "warning")

    def on_alarm(t: float, reason: str, message: str, faults: bool) -> None:
        if telemetry is not None:
            telemetry.event(t, f"residual monitor ({reason}): {message}", "warning")

    controller = monitored(guarded(make_controller(controller_name, scenario, trajectory), scenario, fallback,
                                   on_switch), scenario, residuals, on_alarm=on_alarm)
    plant_side = scenario if truth is None else truth
    plant = HydraulicArmPlant(plant_side)
    period = scenario.timing.control_period_s
    link = InProcessLink(plant, SensorModel(plant_side.sensors), period, scenario.timing.plant_substeps,
                         faults=faults)
    n_steps = int(round(duration_s / period)) + 1
    use_compiled = False
    if loop != "python":
        why = compiled_loop.eligible(controller, link, telemetry=telemetry)
        if why is None and not compiled_loop.COMPILED and loop == "auto":
            why = "numba is off (NUMBA_DISABLE_JIT)"
        if why is not None and loop == "compiled":
            raise ConfigError(f"the compiled loop cannot run this: {why}")
        use_compiled = why is None
    if use_compiled:
        start = time.perf_counter()
        arrays = compiled_loop.run(controller, link, n_steps, scenario, record=record)
        wall = time.perf_counter() - start
        if not record:
            metrics = tracking_metrics(arrays.t_s, arrays.e_rad)
            metrics.update(command_metrics(arrays.u_v, period, arrays.spool_position_m))
            saturated = arrays.saturated
            return OfflineResult(recording=None, metrics=metrics, wall_s=wall,
                                 pressure_clamps=plant.counters.pressure_clamps,
                                 saturated_fraction=float(saturated.mean()) if len(saturated) else math.nan,
                                 guard=getattr(controller, "trip", None),
                                 residual=getattr(controller, "residual_alarm", None))
        rec = arrays.recording            # the Python loop's Recording: its metrics as below
    else:
        recorder = Recorder() if record else TrackingRecorder()
        if telemetry is not None:
            telemetry.event(0.0, f"start: {controller_name} on {case.name}, valve {scenario.valve.mode} "
                                 f"eps = {scenario.valve.eps_m:g} m, {duration_s:g} s offline")
        start = time.perf_counter()
        try:
            run_lockstep(controller, link, n_steps, recorder, telemetry=telemetry)
        except Exception as exc:
            if telemetry is not None:
                telemetry.event(plant.t, f"run failed: {type(exc).__name__}: {exc}", "error")
            raise
        wall = time.perf_counter() - start
        rec = recorder.finish()
    t_s, saturated = rec["t_s"], rec["saturated"]
    metrics = tracking_metrics(t_s, rec.tracking_error_rad())
    metrics.update(command_metrics(rec["u_v"], period, rec["spool_position_m"]))
    if telemetry is not None:
        telemetry.event(float(t_s[-1]), f"end: RMS e = {metrics['rms_deg']:.4g} deg, "
                        f"max |e| = {metrics['max_abs_deg']:.4g} deg, "
                        f"mean |du| = {metrics['du_mean_abs_mv']:.3g} mV a period, "
                        f"{100.0 * metrics['u_power_above_20hz']:.3g} % of u's power above 20 Hz, "
                        f"{plant.counters.pressure_clamps} pressure clamps")
    return OfflineResult(recording=rec if record else None, metrics=metrics,
                         wall_s=wall, pressure_clamps=plant.counters.pressure_clamps,
                         saturated_fraction=float(saturated.mean()) if len(saturated) else math.nan,
                         guard=getattr(controller, "trip", None),
                         residual=getattr(controller, "residual_alarm", None))
