"""The controller node: a controller, its supervisor and its loop on a CAN bus, and a run directory.

:func:`prepare_controller_node` builds what a run needs before the bus is opened (the
scenario, the controller, the run directory, the telemetry, whose worker process takes a
second or two to start); :func:`run_controller_node` runs it on a bus: in lockstep, one
control period per LockstepTick (:func:`hil.loops.lockstep.run_lockstep_supervised` over a
:class:`~hil.can.native.lockstep_link.LockstepCanLink`), the run reproducing the offline
result of the same scenario; in real time, against absolute deadlines
(:class:`hil.loops.realtime.RealtimeLoop` over a
:class:`~hil.can.native.realtime_link.RealtimeCanLink`). :func:`run_on_bus` opens the bus
first, as ``hil run`` does. With a rig file (``options.rig``) the node is the CANopen
master of the rig's devices: :class:`~hil.can.canopen.master.RigMaster` brings them up,
the CANopen links (:mod:`hil.can.canopen.links`) run the same loops, and the master stops
the rig after them.

Every frame goes to ``can.blf`` in the run directory ``<out>/<timestamp>-<controller>-<mode>/``;
at the end the tracking metrics and the timing statistics are written there
(``metrics.json``, ``summary.txt``; ``recording.arrows`` streamed while it runs) and emitted. A stop (SIGTERM and
SIGINT under :func:`stop_on_signals`) ends the loop after the current period; the safe
command goes out and the log is closed, so it stays readable.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import can

from controller.errors import ConfigError, TrajectoryError
from controller.motion import Hold, check_motion, excitation_for
from controller.params import Scenario
from controller.registry import CONTROLLERS, make_controller
from controller.trajectory import Reference, start_from
from hil.can.busconfig import open_bus, safe_shutdown
from hil.can.canlog import CanLog
from hil.can.canopen.links import (
    CanopenLockstepLink,
    CanopenRealtimeLink,
    enabled_tpdos,
    rig_can_filters,
)
from hil.can.canopen.master import RigMaster
from hil.can.canopen.rig import RigFile, load_rig
from hil.can.native.links import controller_can_filters
from hil.can.native.lockstep_link import LockstepCanLink
from hil.can.native.realtime_link import RealtimeCanLink
from hil.can.native.sensor_set import sensor_set
from hil.loops.clock import LoopClock, gc_paused, keep_off_core, pinned_to_core, realtime_priority
from hil.loops.guard import guarded
from hil.loops.residuals import monitored
from hil.loops.lockstep import run_lockstep_supervised
from hil.loops.metrics import COMMAND_METRIC_KEYS
from hil.loops.motion_files import case_reference, load_motion, move_to
from hil.loops.plausibility import PlausibilityMonitor, limits_for
from hil.loops.realtime import RealtimeLoop
from hil.loops.recording import Recorder
from hil.loops.supervisor import State, Supervisor
from hil.loops.timing import TimingStats, format_timing, name_longest_stall
from hil.node.doctor import rt_throttling_us
from hil.node.options import NodeOptions, node_scenario
from hil.node.rundir import DiskBudget, RecordingWriter, RunDirectory
from hil.telemetry import RRD_NAME, Telemetry, telemetry_from_args

#: Periods per chunk of recording.arrows: a chunk costs the loop ~0.4 ms once (converting
#: and writing it), so one a second at 1 kHz rather than ten (a 100-row chunk was a deadline
#: miss ten times a second in hil bench-hil).
RECORDING_CHUNK_ROWS = 1000
#: Beyond ``--telemetry-full-s`` telemetry takes every this many-th period.
TELEMETRY_DECIMATION = 10

TRACKING_KEYS = ("max_abs_deg", "mean_abs_deg", "rms_deg", "max_last10s_deg", "mean_abs_last10s_deg",
                 "rms_last10s_deg")


@dataclass
class NodeResult:
    """The outcome of :func:`run_controller_node`."""

    rundir: RunDirectory
    metrics: dict[str, Any]
    summary: str
    state: State
    timing_stats: TimingStats | None = None
    """Real time: the per-period timing of the loop (None in lockstep)."""

    @property
    def exit_status(self) -> int:
        return 1 if self.state is State.FAULT else 0


@dataclass
class PreparedNode:
    """A controller node ready to run: what :func:`prepare_controller_node` built."""

    options: NodeOptions
    scenario: Scenario
    case: Any
    controller: Any
    rundir: RunDirectory
    recorder: Recorder
    telemetry: Telemetry | None
    supervisor: Supervisor
    telemetry_gate: Callable[[int], bool] | None = None
    """Real time: telemetry only in the periods this returns True for (RealtimeLoop)."""
    rig: RigFile | None = None
    """The rig file (CANopen), None for the native protocol."""
    plausibility: PlausibilityMonitor | None = None
    """Checks each sample before the controller sees it (None: ``--no-plausibility``)."""
    observer: Callable[[Any], None] | None = None
    """Called with the real-time loop before it runs (``hil soak`` reads its counters)."""


def prepare_controller_node(options: NodeOptions, *, can_bitrate_bps: float | None = None,
                            emit: Callable[[str], None] = print,
                            scenario: Scenario | None = None, controller: Any | None = None) -> PreparedNode:
    """Build a controller node's parts before its bus is opened: the scenario, the controller,
    the run directory and the telemetry (whose worker process takes a second or two to start).

    ``can_bitrate_bps`` is the bus's nominal bit rate (telemetry's bus-load estimate);
    ``scenario``, if given, is used instead of the options' scenario file (with the options' valve).
    ``controller``, if given, runs instead of the options' law, as it is (no guard, no
    residual monitor, no trajectory of the options): ``hil commission``'s pulse program.

    Raises:
        ConfigError: bad options, scenario or case; the run directory cannot be written.
        TrajectoryError: the case's trajectory leaves the workspace.
        TelemetryError: a telemetry sink cannot be opened.
    """
    options.check()
    scenario = node_scenario(options) if scenario is None else scenario.with_valve(options.eps_m,
                                                                                   options.valve_mode)
    case = scenario.case(options.case)
    if controller is None and options.controller not in CONTROLLERS:
        raise ConfigError(f"unknown controller {options.controller!r}; choose one of {sorted(CONTROLLERS)}")

    def on_switch(t: float, reason: str, message: str) -> None:
        """The guard's hand-over as an event (metrics.json, Rerun's events view), with the time
        in the CAN log's time base (python-can's frame timestamps) beside the loop's. A fault
        is the supervisor's own event."""
        if options.fallback != "fault":
            supervisor.note(t, "fallback", f"{message} (CAN log time {time.time():.6f})")

    def on_alarm(t: float, reason: str, message: str, faults: bool) -> None:
        """The residual monitor's alarm as an event, unless it faults (the supervisor's own)."""
        if not faults:
            supervisor.note(t, reason, f"residual monitor: {message} (the run goes on)")

    if controller is None:
        trajectory = node_trajectory(options, scenario, case)
        law = make_controller(options.controller, scenario, trajectory)
        estimator = getattr(law, "estimator", None)
        if options.mode == "realtime" and estimator is not None:
            # a sample's time is its frame's arrival: a late frame arrives just before the
            # next (controller.estimation.Estimator.allow_sample_age), as plausibility allows
            estimator.allow_sample_age(options.sensor_timeout_s)
        controller = monitored(guarded(law, scenario, options.fallback, on_switch), scenario,
                               options.residuals, on_alarm=on_alarm)
    rig = None
    if options.rig is not None:
        rig = load_rig(options.rig)
        rig.check_channels(scenario.sensors.channels)
        rig.sync_period_s(node_period_s(options, scenario))
    rundir = RunDirectory.create(options.out, options.controller, options.mode)
    telemetry = telemetry_from_args(
        options, rundir.path, rundir.path.name, scenario=scenario,
        description=f"hil run {options.mode} {options.controller} {case.name} eps {options.eps_m:g} m",
        can_bitrate_bps=can_bitrate_bps)

    def on_event(e) -> None:
        emit(f"hil run: [{e.t_s:8.4f} s] {e.message}")
        if telemetry is not None:
            telemetry.on_supervisor_event(e)

    supervisor = Supervisor(on_event=on_event)

    full = int(round(options.telemetry_full_s / node_period_s(options, scenario)))
    return PreparedNode(options=options, scenario=scenario, case=case, controller=controller,
                        telemetry_gate=(lambda k: k < full or k % TELEMETRY_DECIMATION == 0)
                        if telemetry is not None else None,
                        rundir=rundir, recorder=Recorder(sink=RecordingWriter(rundir.recording_path),
                                                         chunk_rows=RECORDING_CHUNK_ROWS,
                                                         period_s=node_period_s(options, scenario)),
                        telemetry=telemetry,
                        supervisor=supervisor, rig=rig,
                        plausibility=(PlausibilityMonitor(
                            limits_for(scenario, node_period_s(options, scenario),
                                       sample_age_s=options.sensor_timeout_s if options.mode == "realtime" else 0.0),
                            reference=lambda t: _planned_q(controller, t))
                                      if options.plausibility else None))


def node_trajectory(options: NodeOptions, scenario: Scenario, case) -> Reference:
    """What the run tracks: the case's trajectory (or its motion file), or ``--hold``,
    ``--move-to``, ``--motion`` or ``--excite``, checked before any valve moves
    (:func:`controller.motion.check_motion`).

    A hold and a move start where the arm is at activation. Before the run a move is checked
    from both ends of the workspace (its target must lie inside, and its limits must be within
    what the valve and the cylinder give all along), a sequence from the scenario's initial
    angle; the controller anchors them at its first step.

    Raises:
        TrajectoryError: the motion cannot be followed (naming the time and the limit).
    """
    arm = scenario.arm
    if options.hold:
        return Hold()
    if options.move_to_deg is not None:
        move = move_to(options.move_to_deg, scenario, options.v_max_deg_s, options.a_max_deg_s2,
                       options.j_max_deg_s3)
        target = math.degrees(move.target_rad)
        if not arm.q_min_rad <= move.target_rad <= arm.q_max_rad:
            raise TrajectoryError(f"--move-to {target:g} deg is outside the workspace "
                                  f"{math.degrees(arm.q_min_rad):.3f} .. {math.degrees(arm.q_max_rad):.3f} deg")
        for q0 in (arm.q_min_rad, arm.q_max_rad):
            anchored = move.anchored(0.0, q0)
            check_motion(anchored, 0.0, anchored.duration_s, scenario,
                         f"--move-to {target:g} deg from {math.degrees(q0):.1f} deg")
        return move
    if options.motion is not None or options.excite:
        motion = excitation_for(scenario) if options.excite else load_motion(options.motion, scenario)
        start = start_from(motion, 0.0, scenario.initial.q_rad, 0.0)
        check_motion(start, 0.0, options.duration_s, scenario,
                     "--excite" if options.excite else str(options.motion))
        return motion
    trajectory = case_reference(case, scenario)
    start = start_from(trajectory, 0.0, scenario.initial.q_rad, 0.0)
    check_motion(start, 0.0, options.duration_s, scenario, f"case {case.name}")
    return trajectory


def _planned_q(controller: Any, t: float) -> float:
    """The controller's q_d at ``t`` (NaN before its first step anchored its reference)."""
    reference = getattr(controller, "reference", None)
    return reference(t).q if reference is not None else math.nan


def node_period_s(options: NodeOptions, scenario: Scenario) -> float:
    """The control period of a run: lockstep the scenario's (or ``--period-s``), real time 1 / rate."""
    if options.mode == "lockstep":
        return options.period_s or scenario.timing.control_period_s
    return 1.0 / options.rate_hz


def run_controller_node(bus: can.BusABC, options: NodeOptions, *,
                        stop_event: threading.Event | None = None,
                        emit: Callable[[str], None] = print,
                        extra_metrics: dict[str, Any] | None = None,
                        prepared: PreparedNode | None = None, controller: Any | None = None) -> NodeResult:
    """Run the controller node on ``bus`` (already open, with the controller's filters).

    ``prepared`` (from :func:`prepare_controller_node` with the same options) is used as
    built, e.g. prepared before the plant was started; otherwise the node is prepared here
    (with ``controller`` instead of the options' law, if given: :func:`prepare_controller_node`).
    Writes the run directory and returns its metrics and summary. The telemetry is closed.

    Raises:
        ConfigError: bad options, scenario or case; the run directory cannot be written.
        TrajectoryError: the case's trajectory leaves the workspace.
    """
    if prepared is None:
        prepared = prepare_controller_node(
            options, can_bitrate_bps=getattr(bus, "bitrate", None) or _nominal_bitrate(bus), emit=emit,
            controller=controller)
    try:
        return _run_prepared(bus, prepared, stop_event=stop_event, emit=emit,
                             extra_metrics=extra_metrics)
    finally:
        if prepared.telemetry is not None:
            prepared.telemetry.close()       # idempotent; here if the run failed before it did
        if prepared.recorder.sink is not None:
            prepared.recorder.flush()
            prepared.recorder.sink.close()   # idempotent


def _run_prepared(bus: can.BusABC, prepared: PreparedNode, *,
                  stop_event: threading.Event | None, emit: Callable[[str], None],
                  extra_metrics: dict[str, Any] | None) -> NodeResult:
    options = prepared.options
    scenario, case, controller = prepared.scenario, prepared.case, prepared.controller
    rundir, recorder, telemetry = prepared.rundir, prepared.recorder, prepared.telemetry
    supervisor = prepared.supervisor
    stop = stop_event if stop_event is not None else threading.Event()
    emit(f"hil run: {options.mode}, {options.controller}, {case.name}, {options.valve_mode} valve "
         f"eps {options.eps_m:g} m, {options.duration_s:g} s, bus {getattr(bus, 'channel_info', bus)}; "
         f"run directory {rundir.path}")
    info: dict[str, Any] = {}
    frames = sensor_set(scenario.sensors.channels, scenario.spool.enabled)
    wall_start = time.perf_counter()
    budget = DiskBudget(rundir, options.disk_budget_mb * 1e6, stop, emit=emit, every_s=2.0)
    with CanLog(rundir.can_log_path, max_bytes=int(options.can_log_part_mb * 1e6)) as log, \
            contextlib.ExitStack() as closing:
        budget.start()
        closing.callback(budget.close)
        if telemetry is not None:
            closing.callback(telemetry.close)
        closing.callback(recorder.flush)             # a run cut short keeps what it recorded
        timing_stats = None
        period = node_period_s(options, scenario)
        master = None
        # the collector collected and frozen before the bring-up: a full collection of a large
        # heap (most of a second) between the bring-up and the first SYNC outlasts the nodes'
        # heartbeat consumer times; the loop's own collection is then of what came since
        closing.enter_context(gc_paused())
        if prepared.rig is not None:
            master, link = _bring_up_rig(bus, prepared, log, period, stop, emit, info)
            closing.callback(master.close)
        if options.mode == "lockstep":
            if master is None:
                link = LockstepCanLink(bus, period, options.lockstep_timeout_s, log=log,
                                       startup_timeout_s=options.startup_timeout_s, stop_event=stop,
                                       sensor_set=frames)
            with link:
                n_steps = int(round(options.duration_s / period)) + 1
                result = run_lockstep_supervised(controller, link, supervisor, n_steps, recorder,
                                                 stop_event=stop, telemetry=telemetry,
                                                 plausibility=prepared.plausibility,
                                                 telemetry_gate=prepared.telemetry_gate)
            timing = result.summary()
            timing["period_s"] = period
            timing_text = (f"lockstep: {result.steps} ticks in {result.wall_s:.2f} s wall = "
                           f"{result.ticks_per_wall_s:.0f} ticks/s "
                           f"({result.ticks_per_wall_s * period:.2f}x real time); tick wall p50 "
                           f"{timing['tick_wall_p50_s'] * 1e6:.0f} us, p99 "
                           f"{timing['tick_wall_p99_s'] * 1e6:.0f} us; " + (
                               f"resends {link.resends}, stale ticks {link.stale_ticks}, "
                               f"incomplete sets {link.incomplete_sets}" if master is None else
                               f"CANopen: one SYNC per tick, {link.pdos_received} PDOs received"))
            stopped = result.stopped
        else:
            if master is None:
                link = RealtimeCanLink(bus, options.sensor_timeout_s, log=log, drain=options.drain,
                                       sensor_set=frames, fresh_wait_s=options.sample_wait * period)
            with link:
                loop = RealtimeLoop(controller, link, supervisor, period,
                                    clock=LoopClock(spin_s=options.spin_s), recorder=recorder,
                                    startup_timeout_s=options.startup_timeout_s,
                                    telemetry=telemetry, telemetry_gate=prepared.telemetry_gate,
                                    plausibility=prepared.plausibility)
                if prepared.observer is not None:
                    prepared.observer(loop)
                if options.cpu is not None and telemetry is not None:
                    info["telemetry_worker_cores"] = keep_off_core(telemetry.worker_pid, options.cpu)
                with pinned_to_core(options.cpu) as cpu, realtime_priority(options.rt_priority) as priority:
                    if priority is None and telemetry is not None:   # a loop the worker could preempt
                        info["telemetry_worker_idle"] = telemetry.idle_worker()
                    rt = loop.run(options.duration_s, stop_event=stop)
            timing_stats = rt.stats
            info["rt_priority"] = priority
            info["cpu"] = cpu
            throttling = rt_throttling_us()
            info["rt_throttling_us"] = throttling
            if priority is not None and throttling not in (None, -1):
                emit(f"hil run: note: RT throttling is on (kernel.sched_rt_runtime_us = {throttling}): "
                     "SCHED_FIFO threads that take most of a core are stopped for the rest of each second, "
                     "stalls of ~50 ms (hil doctor; sysctl -w kernel.sched_rt_runtime_us=-1 on a rig PC)")
            if options.rt_priority and priority is None:
                emit(f"hil run: note: could not set SCHED_FIFO priority {options.rt_priority} "
                     "(needs CAP_SYS_NICE); running at normal priority")
            timing = rt.stats.summary()
            stall = name_longest_stall(link.longest_sample_age_s, link.longest_sender_gap_s,
                                       max(rt.stats.longest_late_s, float(timing["work_max_s"])), period)
            timing.update(active_s=rt.active_s, safe_commands=rt.safe_commands,
                          first_safe_command_loop_s=rt.first_safe_command_t,
                          samples=link.samples, repeated_samples=link.repeated_samples,
                          fresh_wait_timeouts=link.fresh_wait_timeouts, longest_stall=stall,
                          drain=options.drain, spin_s=options.spin_s)
            timing_text = format_timing(timing) + (
                f"\nsamples {link.samples}, of which repeated (no new encoder frame in the "
                f"period) {link.repeated_samples}; drain {options.drain}; "
                f"SCHED_FIFO {priority if priority else 'off'}; core {cpu if cpu is not None else 'any'}"
                f"\nlongest stall {stall['s'] * 1e3:.1f} ms: {stall['where']} (oldest sample "
                f"{stall['sample_age_s'] * 1e3:.1f} ms, emulator's longest gap "
                f"{stall['sender_gap_s'] * 1e3:.1f} ms, loop's latest wake-up {stall['loop_late_s'] * 1e3:.1f} ms)")
            stopped = stop.is_set()
        if master is not None:
            problems = master.shutdown()
            info["rig"]["stop"] = problems or "valve DISABLED, nodes STOPPED"
            for problem in problems:
                emit(f"hil run: rig stop: {problem}")
        log_frames = log.frames
        log_parts_written = log.parts + 1
    disk = budget.close()
    wall_s = time.perf_counter() - wall_start

    recorder.finish()                               # the last chunk to recording.arrows
    recorder.sink.close()
    if recorder.rows:
        tracking = {**recorder.tracking.metrics(), **recorder.command.metrics()}
    else:
        tracking = {key: math.nan for key in TRACKING_KEYS + COMMAND_METRIC_KEYS}
    link_stats = link.stats()
    outcome = "fault" if supervisor.state is State.FAULT else ("stopped" if stopped else "completed")
    if disk["stopped_by_budget"] and outcome == "stopped":
        outcome = "stopped (disk budget)"
    metrics: dict[str, Any] = {
        **tracking,
        "outcome": outcome,
        "controller": options.controller, "mode": options.mode, "case": case.name,
        "eps_m": options.eps_m, "valve_mode": options.valve_mode, "scenario": scenario.name,
        "duration_s": options.duration_s, "period_s": period, "samples_recorded": recorder.rows,
        "controller_time_s": float(recorder.last_t_s) if recorder.rows else 0.0,
        "wall_s": wall_s,
        "tracking": tracking,
        "timing": timing,
        "rejections": link_stats["rejected_by_reason"],
        "link": link_stats,
        "guard": _guard_metrics(controller, options.fallback),
        "residuals": _residual_metrics(controller, options.residuals),
        "supervisor": {
            "final_state": str(supervisor.state),
            "fault_reason": None if supervisor.fault_reason is None else str(supervisor.fault_reason),
            "operator_message": supervisor.operator_message,
            "events": [e.as_dict() for e in supervisor.events],
        },
        "can_log": {"path": rundir.can_log_path.name, "frames": log_frames, "parts": log_parts_written,
                    "part_mb": options.can_log_part_mb},
        "disk": disk,
        "telemetry": {"rrd": None if telemetry is None or options.no_rrd else RRD_NAME},
        "bus": str(getattr(bus, "channel_info", "")),
        "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(options).items()},
        **info,
        **(extra_metrics or {}),
    }
    rundir.write_metrics(metrics)
    summary = format_summary(metrics, timing_text)
    rundir.write_summary(summary)
    emit(summary)
    return NodeResult(rundir=rundir, metrics=metrics, summary=summary, state=supervisor.state,
                      timing_stats=timing_stats)


def _bring_up_rig(bus: can.BusABC, prepared: PreparedNode, log: CanLog, period_s: float,
                  stop: threading.Event, emit: Callable[[str], None], info: dict[str, Any]):
    """The CANopen master's bring-up and the run's CANopen link (lockstep or real time).

    Raises:
        BringUpError: a node missing, of the wrong identity, refusing its configuration, or
            a valve that does not reach ACTIVE (the CAN log holds the whole exchange).
    """
    options, rig = prepared.options, prepared.rig
    channels = prepared.scenario.sensors.channels
    needed = [(node.name, pdo.number) for node, pdo in enabled_tpdos(rig, channels)]
    master = RigMaster(bus, rig, log=log, enabled_tpdos=needed, emit=emit)
    try:
        up = master.bring_up()
    except BaseException:
        master.close()
        raise
    info["rig"] = {"file": str(rig.path), "name": rig.name, "booted": up.booted,
                   "missing_optional": up.missing_optional, "identities": up.identities,
                   "pdos": up.pdos, "bring_up_s": up.wall_s, "sync_period_s": period_s,
                   "sync_source": "loop" if options.mode == "lockstep" else rig.master.sync_source}
    emit(f"hil run: rig {rig.name} up in {up.wall_s:.2f} s ({', '.join(up.booted)})")
    common = dict(nodes=master.present, hold_setpoint_counts=up.hold_setpoint_counts, log=log)
    if options.mode == "lockstep":
        link = CanopenLockstepLink(bus, rig, master.network, channels, period_s,
                                   options.lockstep_timeout_s, stop_event=stop, **common)
    else:
        from_loop = rig.master.sync_source == "loop"
        link = CanopenRealtimeLink(bus, rig, master.network, channels, options.sensor_timeout_s,
                                   sync_from_loop=from_loop, fresh_wait_s=options.sample_wait * period_s,
                                   **common)
        if not from_loop:
            master.start_sync(period_s)
    return master, link


def _nominal_bitrate(bus: can.BusABC) -> float | None:
    """The bus's nominal bit rate where python-can knows it (virtual and hub buses: None)."""
    timing = getattr(bus, "bit_timing", None)
    return getattr(timing, "nom_bitrate", None) or getattr(timing, "bitrate", None)


def format_summary(metrics: dict[str, Any], timing_text: str) -> str:
    """The end-of-run text: tracking metrics (deg), timing, rejections, supervisor."""
    m = metrics
    rejected = {k: v for k, v in m["rejections"].items() if v}
    sup = m["supervisor"]
    lines = [
        f"hil run {m['mode']} {m['controller']} {m['case']} eps {m['eps_m']:g} m ({m['valve_mode']}): "
        f"{m['outcome']}, {m['samples_recorded']} periods recorded, controller time "
        f"{m['controller_time_s']:.3f} s, wall {m['wall_s']:.2f} s",
        "tracking error [deg]: " + ", ".join(
            f"{key} {m[key]:.6g}" for key in ("max_abs_deg", "mean_abs_deg", "rms_deg",
                                              "max_last10s_deg", "rms_last10s_deg")),
        timing_text,
        f"frames: received {m['link']['frames_received']}, sent {m['link']['frames_sent']}, "
        f"rejected {m['link']['total_rejected']}" + (f" {rejected}" if rejected else ""),
        f"supervisor: {sup['final_state']}" + (f" ({sup['fault_reason']})" if sup["fault_reason"] else "")
        + f"; {sup['operator_message']}",
        f"CAN log: {m['can_log']['frames']} frames in {m['can_log']['path']}",
    ]
    return "\n".join(lines)


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGTERM and SIGINT set ``stop`` for the block (main thread only); handlers restored after."""
    previous = {}
    for signum in (signal.SIGTERM, signal.SIGINT):
        try:
            previous[signum] = signal.signal(signum, lambda _sig, _frame: stop.set())
        except ValueError:          # not the main thread
            pass
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def run_on_bus(bus_config: dict[str, Any], options: NodeOptions, *,
               stop_event: threading.Event | None = None,
               emit: Callable[[str], None] = print, controller: Any | None = None) -> NodeResult:
    """Open the bus of ``bus_config`` (python-can's settings, :mod:`hil.can.busconfig`) with
    the controller's receive filters, run the node on it and shut the bus down. ``controller``
    runs instead of the options' law (:func:`prepare_controller_node`).

    Raises:
        ConfigError: bad options or bus settings. TransportError: the bus cannot be opened.
        TrajectoryError: the case's trajectory leaves the workspace.
    """
    options.check()
    bus = None
    try:
        if options.rig is not None:
            rig = load_rig(options.rig)
            bus = open_bus({**rig.bus, **bus_config}, can_filters=rig_can_filters(rig))
        else:
            bus = open_bus(bus_config, can_filters=controller_can_filters())
        return run_controller_node(bus, options, stop_event=stop_event, emit=emit, controller=controller)
    finally:
        safe_shutdown(bus)


def _guard_metrics(controller: Any, policy: str) -> dict[str, Any]:
    """metrics.json's ``guard``: the policy, and the trip (None: it never tripped or no guard)."""
    trip = getattr(controller, "trip", None)
    return {"policy": policy, "guarded": hasattr(controller, "trip"),
            "active_at_end": getattr(controller, "active", getattr(controller, "name", None)),
            "trip": None if trip is None else trip._asdict()}


def _residual_metrics(controller: Any, policy: str) -> dict[str, Any]:
    """metrics.json's ``residuals``: the policy and the first alarm (None: none, or no monitor)."""
    alarm = getattr(controller, "residual_alarm", None)
    return {"policy": policy, "alarm": None if alarm is None else
            {"t_s": alarm[0], "reason": alarm[1], "message": alarm[2]}}
