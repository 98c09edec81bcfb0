"""``hil run``: the controller node, against a plant emulator on a CAN bus.

Lockstep (``--mode lockstep``): one control period per LockstepTick, at the scenario's
period (``--period-s`` to change it; the emulator must use the same); the run reproduces
the offline result of the same scenario. Real time (``--mode realtime``): the loop runs at
``--rate-hz`` against absolute deadlines (see :mod:`hil.realtime`).

Every frame goes to ``can.blf`` in the run directory ``<out>/<timestamp>-<controller>-<mode>/``;
at the end the tracking metrics and the timing statistics are printed and written there
(``metrics.json``, ``summary.txt``). SIGTERM and SIGINT stop the loop after the current
period; the safe command goes out and the log is closed, so it stays readable.

Exit status: 0 run completed or stopped, 1 the supervisor ended in FAULT, 2 bad options.
"""

from __future__ import annotations

import argparse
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

from controller.errors import ConfigError
from controller.params import VALVE_MODES, Scenario, load_paper_scenario, load_scenario
from controller.registry import CONTROLLERS, make_controller
from controller.trajectory import PaperTrajectory, check_in_workspace
from hil.busconfig import (
    add_bus_arguments,
    bus_config_from_args,
    open_bus,
    safe_shutdown,
)
from hil.canlink import (
    DRAIN_MODES,
    LockstepCanLink,
    RealtimeCanLink,
    controller_can_filters,
)
from hil.metrics import tracking_metrics
from hil.realtime import (
    LoopClock,
    RealtimeLoop,
    TimingStats,
    format_timing,
    realtime_priority,
    run_lockstep_supervised,
)
from hil.recording import Recorder
from hil.rundir import CanLog, RunDirectory
from hil.supervisor import State, Supervisor
from hil.telemetry import RRD_NAME, add_telemetry_arguments, telemetry_from_args

MODES = ("lockstep", "realtime")
TRACKING_KEYS = ("max_abs_deg", "mean_abs_deg", "rms_deg", "max_last10s_deg", "mean_abs_last10s_deg",
                 "rms_last10s_deg")


@dataclass(frozen=True)
class NodeOptions:
    """What a controller-node run needs besides the bus (the ``hil run`` options)."""

    mode: str = "lockstep"
    controller: str = "ARCBF"
    case: str = "case1"
    eps_m: float = 1e-5
    valve_mode: str = "backlash"
    duration_s: float = 5.0
    rate_hz: float = 1000.0
    """Real time: loop rate."""
    period_s: float | None = None
    """Lockstep: plant period (default the scenario's)."""
    sensor_timeout_s: float = 0.05
    """Real time: maximum age of a sensor frame."""
    lockstep_timeout_s: float = 1.0
    """Lockstep: wall time to wait for a tick (the emulator re-sends every ~50 ms)."""
    startup_timeout_s: float = 10.0
    """How long to wait for the emulator's first frames."""
    scenario: Path | None = None
    out: Path = Path("runs")
    rt_priority: int | None = 50
    """Real time: SCHED_FIFO priority of the loop thread (None/0: normal scheduling)."""
    drain: str = "poll"
    spin_s: float = 200e-6
    no_rrd: bool = False
    """Telemetry: no ``telemetry.rrd`` in the run directory (it is written by default)."""
    viewer: bool = False
    """Telemetry: spawn the Rerun viewer live."""
    connect: str | None = None
    """Telemetry: stream to a running Rerun viewer or server at this loopback URL."""
    serve_grpc: int | None = None
    """Telemetry: host a Rerun gRPC server on 127.0.0.1 at this port."""
    telemetry_every: int = 1
    """Telemetry: log every N-th period."""

    def check(self) -> None:
        """Raises ConfigError on an unusable option."""
        if self.mode not in MODES:
            raise ConfigError(f"--mode must be one of {MODES}, got {self.mode!r}")
        if self.valve_mode not in VALVE_MODES:
            raise ConfigError(f"--valve-mode must be one of {VALVE_MODES}, got {self.valve_mode!r}")
        if not (math.isfinite(self.eps_m) and self.eps_m >= 0.0):
            raise ConfigError(f"--eps must be a finite width >= 0 m, got {self.eps_m!r}")
        for name in ("duration_s", "rate_hz", "sensor_timeout_s", "lockstep_timeout_s",
                     "startup_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"--{name.replace('_', '-')} must be > 0, got {value!r}")
        if self.period_s is not None and not (math.isfinite(self.period_s) and self.period_s > 0.0):
            raise ConfigError(f"--period-s must be > 0, got {self.period_s!r}")
        if self.drain not in DRAIN_MODES:
            raise ConfigError(f"--drain must be one of {DRAIN_MODES}, got {self.drain!r}")


def node_scenario(options: NodeOptions) -> Scenario:
    """The scenario of a run, with the truth valve of the options."""
    scenario = load_scenario(options.scenario) if options.scenario else load_paper_scenario()
    return scenario.with_valve(options.eps_m, options.valve_mode)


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
    telemetry: Any
    supervisor: Supervisor
    telemetry_gate: Callable[[int], bool] | None = None
    """Real time: telemetry only in the periods this returns True for (RealtimeLoop)."""


def prepare_controller_node(options: NodeOptions, *, can_bitrate_bps: float | None = None,
                            emit: Callable[[str], None] = print) -> PreparedNode:
    """Build a controller node's parts before its bus is opened: the scenario, the controller,
    the run directory and the telemetry (whose worker process takes a second or two to start).

    ``can_bitrate_bps`` is the bus's nominal bit rate (telemetry's bus-load estimate).

    Raises:
        ConfigError: bad options, scenario or case; the run directory cannot be written.
        TrajectoryError: the case's trajectory leaves the workspace.
        TelemetryError: a telemetry sink cannot be opened.
    """
    options.check()
    scenario = node_scenario(options)
    case = scenario.case(options.case)
    if options.controller not in CONTROLLERS:
        raise ConfigError(f"unknown controller {options.controller!r}; choose one of {sorted(CONTROLLERS)}")
    trajectory = PaperTrajectory(case.trajectory)
    check_in_workspace(trajectory, options.duration_s, scenario.arm, scenario.cylinder)
    controller = make_controller(options.controller, scenario, trajectory)
    rundir = RunDirectory.create(options.out, options.controller, options.mode)
    telemetry = telemetry_from_args(
        options, rundir.path, rundir.path.name, scenario=scenario,
        description=f"hil run {options.mode} {options.controller} {case.name} eps {options.eps_m:g} m",
        can_bitrate_bps=can_bitrate_bps)

    def on_event(e) -> None:
        emit(f"hil run: [{e.t_s:8.4f} s] {e.message}")
        if telemetry is not None:
            telemetry.on_supervisor_event(e)

    return PreparedNode(options=options, scenario=scenario, case=case, controller=controller,
                        rundir=rundir, recorder=Recorder(), telemetry=telemetry,
                        supervisor=Supervisor(on_event=on_event))


def run_controller_node(bus: can.BusABC, options: NodeOptions, *,
                        stop_event: threading.Event | None = None,
                        emit: Callable[[str], None] = print,
                        extra_metrics: dict[str, Any] | None = None,
                        prepared: PreparedNode | None = None) -> NodeResult:
    """Run the controller node on ``bus`` (already open, with the controller's filters).

    ``prepared`` (from :func:`prepare_controller_node` with the same options) is used as
    built, e.g. prepared before the plant was started; otherwise the node is prepared here.
    Writes the run directory and returns its metrics and summary. The telemetry is closed.

    Raises:
        ConfigError: bad options, scenario or case; the run directory cannot be written.
        TrajectoryError: the case's trajectory leaves the workspace.
    """
    if prepared is None:
        prepared = prepare_controller_node(
            options, can_bitrate_bps=getattr(bus, "bitrate", None) or _nominal_bitrate(bus), emit=emit)
    try:
        return _run_prepared(bus, prepared, stop_event=stop_event, emit=emit,
                             extra_metrics=extra_metrics)
    finally:
        if prepared.telemetry is not None:
            prepared.telemetry.close()       # idempotent; here if the run failed before it did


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
    wall_start = time.perf_counter()
    with CanLog(rundir.can_log_path) as log, contextlib.ExitStack() as closing:
        if telemetry is not None:
            closing.callback(telemetry.close)
        timing_stats = None
        if options.mode == "lockstep":
            period = options.period_s or scenario.timing.control_period_s
            link = LockstepCanLink(bus, period, options.lockstep_timeout_s, log=log,
                                   startup_timeout_s=options.startup_timeout_s, stop_event=stop)
            with link:
                n_steps = int(round(options.duration_s / period)) + 1
                result = run_lockstep_supervised(controller, link, supervisor, n_steps, recorder,
                                                 stop_event=stop, telemetry=telemetry)
            timing = result.summary()
            timing["period_s"] = period
            timing_text = (f"lockstep: {result.steps} ticks in {result.wall_s:.2f} s wall = "
                           f"{result.ticks_per_wall_s:.0f} ticks/s "
                           f"({result.ticks_per_wall_s * period:.2f}x real time); tick wall p50 "
                           f"{timing['tick_wall_p50_s'] * 1e6:.0f} us, p99 "
                           f"{timing['tick_wall_p99_s'] * 1e6:.0f} us; resends {link.resends}, "
                           f"stale ticks {link.stale_ticks}, incomplete sets {link.incomplete_sets}")
            stopped = result.stopped
        else:
            period = 1.0 / options.rate_hz
            link = RealtimeCanLink(bus, options.sensor_timeout_s, log=log, drain=options.drain)
            with link:
                loop = RealtimeLoop(controller, link, supervisor, period,
                                    clock=LoopClock(spin_s=options.spin_s), recorder=recorder,
                                    startup_timeout_s=options.startup_timeout_s,
                                    telemetry=telemetry, telemetry_gate=prepared.telemetry_gate)
                with realtime_priority(options.rt_priority) as priority:
                    rt = loop.run(options.duration_s, stop_event=stop)
            timing_stats = rt.stats
            info["rt_priority"] = priority
            if options.rt_priority and priority is None:
                emit(f"hil run: note: could not set SCHED_FIFO priority {options.rt_priority} "
                     "(needs CAP_SYS_NICE); running at normal priority")
            timing = rt.stats.summary()
            timing.update(active_s=rt.active_s, safe_commands=rt.safe_commands,
                          first_safe_command_loop_s=rt.first_safe_command_t,
                          samples=link.samples, repeated_samples=link.repeated_samples,
                          drain=options.drain, spin_s=options.spin_s)
            timing_text = format_timing(timing) + (
                f"\nsamples {link.samples}, of which repeated (no new encoder frame in the "
                f"period) {link.repeated_samples}; drain {options.drain}; "
                f"SCHED_FIFO {priority if priority else 'off'}")
            stopped = stop.is_set()
        log_frames = log.frames
    wall_s = time.perf_counter() - wall_start

    rec = recorder.finish()
    if len(rec):
        tracking = tracking_metrics(rec["t_s"], rec["e_rad"])
        rundir.write_recording(rec)
    else:
        tracking = {key: math.nan for key in TRACKING_KEYS}
    link_stats = link.stats()
    outcome = "fault" if supervisor.state is State.FAULT else ("stopped" if stopped else "completed")
    metrics: dict[str, Any] = {
        **tracking,
        "outcome": outcome,
        "controller": options.controller, "mode": options.mode, "case": case.name,
        "eps_m": options.eps_m, "valve_mode": options.valve_mode, "scenario": scenario.name,
        "duration_s": options.duration_s, "period_s": period, "samples_recorded": len(rec),
        "controller_time_s": float(rec["t_s"][-1]) if len(rec) else 0.0,
        "wall_s": wall_s,
        "tracking": tracking,
        "timing": timing,
        "rejections": link_stats["rejected_by_reason"],
        "link": link_stats,
        "supervisor": {
            "final_state": str(supervisor.state),
            "fault_reason": None if supervisor.fault_reason is None else str(supervisor.fault_reason),
            "operator_message": supervisor.operator_message,
            "events": [e.as_dict() for e in supervisor.events],
        },
        "can_log": {"path": rundir.can_log_path.name, "frames": log_frames},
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


# ------------------------------------------------------------------------------ command line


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


def add_node_arguments(parser: argparse.ArgumentParser, defaults: NodeOptions = NodeOptions()) -> None:
    """The controller-node options shared by ``hil run`` and ``hil bench-hil``."""
    d = defaults
    parser.add_argument("--mode", choices=MODES, default=d.mode, help=f"timing mode (default {d.mode})")
    parser.add_argument("--controller", default=d.controller, choices=sorted(CONTROLLERS),
                        help=f"control law (default {d.controller})")
    parser.add_argument("--case", default=d.case, help=f"study case (default {d.case})")
    parser.add_argument("--eps", type=float, default=d.eps_m, metavar="M",
                        help=f"valve epsilon in metres (default {d.eps_m:g}); the emulator must match")
    parser.add_argument("--valve-mode", choices=VALVE_MODES, default=d.valve_mode,
                        help=f"valve underlap or overlap (default {d.valve_mode})")
    parser.add_argument("--duration-s", type=float, default=d.duration_s,
                        help=f"controller time to run (default {d.duration_s:g})")
    parser.add_argument("--rate-hz", type=float, default=d.rate_hz,
                        help=f"real time: loop rate (default {d.rate_hz:g})")
    parser.add_argument("--period-s", type=float, default=d.period_s,
                        help="lockstep: plant period (default: the scenario's control period)")
    parser.add_argument("--sensor-timeout-s", type=float, default=d.sensor_timeout_s,
                        help=f"real time: safe state when a sensor frame is older (default {d.sensor_timeout_s:g})")
    parser.add_argument("--lockstep-timeout-s", type=float, default=d.lockstep_timeout_s,
                        help=f"lockstep: safe state when a tick does not come (default {d.lockstep_timeout_s:g})")
    parser.add_argument("--startup-timeout-s", type=float, default=d.startup_timeout_s,
                        help=f"wait this long for the emulator's first frames (default {d.startup_timeout_s:g})")
    parser.add_argument("--scenario", type=Path, default=d.scenario,
                        help="scenario TOML file (default: the shipped paper scenario)")
    parser.add_argument("--out", type=Path, default=d.out, help=f"root of run directories (default {d.out})")
    parser.add_argument("--rt-priority", type=int, default=d.rt_priority, metavar="N",
                        help=f"real time: SCHED_FIFO priority of the loop thread, 0 for none "
                             f"(default {d.rt_priority}; needs CAP_SYS_NICE, else normal priority)")
    parser.add_argument("--drain", choices=DRAIN_MODES, default=d.drain,
                        help="real time: take frames with recv(timeout=0) in the loop (poll, default) "
                             "or from a python-can Notifier thread")
    parser.add_argument("--spin-s", type=float, default=d.spin_s,
                        help=f"real time: busy-wait this last part of each period (default {d.spin_s:g})")
    add_telemetry_arguments(parser)


def options_from_args(args: argparse.Namespace) -> NodeOptions:
    return NodeOptions(mode=args.mode, controller=args.controller, case=args.case, eps_m=args.eps,
                       valve_mode=args.valve_mode, duration_s=args.duration_s, rate_hz=args.rate_hz,
                       period_s=args.period_s, sensor_timeout_s=args.sensor_timeout_s,
                       lockstep_timeout_s=args.lockstep_timeout_s,
                       startup_timeout_s=args.startup_timeout_s, scenario=args.scenario, out=args.out,
                       rt_priority=args.rt_priority or None, drain=args.drain, spin_s=args.spin_s,
                       no_rrd=args.no_rrd, viewer=args.viewer, connect=args.connect,
                       serve_grpc=args.serve_grpc, telemetry_every=args.telemetry_every)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``run`` sub-command."""
    parser = subparsers.add_parser(
        "run", help="the controller node against a plant emulator on a CAN bus",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_node_arguments(parser)
    add_bus_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    options.check()
    stop = threading.Event()
    bus = None
    with stop_on_signals(stop):
        try:
            bus = open_bus(bus_config_from_args(args), can_filters=controller_can_filters())
            result = run_controller_node(bus, options, stop_event=stop,
                                         emit=lambda text: print(text, flush=True))
        finally:
            safe_shutdown(bus)
    return result.exit_status

