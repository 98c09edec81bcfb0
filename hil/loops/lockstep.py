"""The lockstep control loop: read -> step -> write, one period per iteration.

The same :func:`run_lockstep` drives the in-process plant (offline, :mod:`hil.loops.offline`)
and a CAN link in lockstep mode: only the link differs. :func:`run_lockstep_supervised`
runs it unchanged behind a supervising link wrapper, as the controller node does in
lockstep over a bus. The real-time loop is :mod:`hil.loops.realtime`.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from controller.errors import ArcHilError, MeasurementError, TrajectoryError
from controller.registry import Controller
from controller.types import ValveCommand
from hil.errors import (
    DeviceFault,
    ProtocolError,
    SensorTimeoutError,
    StopRequested,
    TransportError,
)
from hil.loops.clock import gc_paused
from hil.loops.guard import ControllerGuardTrip
from hil.loops.link import PlantLink, SensorSample
from hil.loops.plausibility import ImplausibleSample, PlausibilityMonitor
from hil.loops.recording import Recorder, law_input
from hil.loops.supervisor import FaultReason, State, Supervisor, SupervisorError
from hil.loops.telemetry_sink import TelemetrySink
from hil.loops.timing import quantiles

#: Plant seconds between two CAN counter samples sent to telemetry (a link with ``stats()``).
CAN_TELEMETRY_PERIOD_S = 0.1
#: Period of the supervisor's values in telemetry (the residual monitor's peaks) [s].
SUPERVISION_TELEMETRY_PERIOD_S = 0.01
#: A loop faster than real time waits for the telemetry logger beyond this backlog (periods).
TELEMETRY_MAX_BACKLOG = 8192


def run_lockstep(controller: Controller, link: PlantLink, n_steps: int,
                 recorder: Recorder | None = None,
                 on_step: Callable[[int], None] | None = None,
                 telemetry: TelemetrySink | None = None,
                 telemetry_gate: Callable[[int], bool] | None = None) -> None:
    """Run ``n_steps`` control periods: sample, compute, command.

    With ``telemetry``, each period is also pushed with its read/step/write times (the
    offline link's write integrates the plant) and, every :data:`CAN_TELEMETRY_PERIOD_S`,
    the link's ``stats()`` counters if it has them (the CAN links). This loop sets its own
    pace, so it waits for the telemetry worker (5 ms at a time, every 64 periods) while
    more than :data:`TELEMETRY_MAX_BACKLOG` periods are queued: memory stays bounded
    however long the run.
    """
    if telemetry is not None:
        _run_lockstep_telemetry(controller, link, n_steps, recorder, on_step, telemetry, telemetry_gate)
        return
    for k in range(n_steps):
        sample = link.read()
        command = controller.step(sample.t_s, sample.measurement)
        link.write(command)
        if recorder is not None:
            recorder.record(sample, command, controller.signals, law_input(controller))
        if on_step is not None:
            on_step(k)


def _next_slot(slot_s: float, t_s: float, period_s: float) -> float:
    """The first slot of the ``period_s`` grid after ``t_s`` from ``slot_s`` (skipped slots skipped)."""
    while slot_s <= t_s + 1e-9:
        slot_s += period_s
    return slot_s


def _run_lockstep_telemetry(controller: Controller, link: PlantLink, n_steps: int,
                            recorder: Recorder | None, on_step: Callable[[int], None] | None,
                            telemetry: TelemetrySink,
                            gate: Callable[[int], bool] | None = None) -> None:
    push = telemetry.push
    clock = time.perf_counter_ns
    stats = getattr(link, "stats", None)
    take_supervision = getattr(controller, "take_supervision", None)
    next_can = next_supervision = 0.0
    for k in range(n_steps):
        t0 = clock()
        sample = link.read()
        t1 = clock()
        command = controller.step(sample.t_s, sample.measurement)
        t2 = clock()
        link.write(command)
        t3 = clock()
        signals = controller.signals
        used = law_input(controller)
        if recorder is not None:
            recorder.record(sample, command, signals, used)
        if gate is not None and not gate(k):
            if on_step is not None:
                on_step(k)
            continue
        can = supervision = None
        if stats is not None and sample.t_s >= next_can - 1e-9:
            next_can = _next_slot(next_can, sample.t_s, CAN_TELEMETRY_PERIOD_S)
            can = stats()
        if take_supervision is not None and sample.t_s >= next_supervision - 1e-9:
            next_supervision = _next_slot(next_supervision, sample.t_s, SUPERVISION_TELEMETRY_PERIOD_S)
            supervision = take_supervision()
        push(sample, command, signals,
             {"read_s": (t1 - t0) * 1e-9, "step_s": (t2 - t1) * 1e-9, "write_s": (t3 - t2) * 1e-9,
              "compute_s": (t3 - t0) * 1e-9}, can, k, used, supervision)
        if k & 63 == 63 and telemetry.backlog > TELEMETRY_MAX_BACKLOG:
            # a few ms at a time: a lockstep peer has timeouts of its own
            telemetry.wait_for_logger(TELEMETRY_MAX_BACKLOG, timeout_s=0.005)
        if on_step is not None:
            on_step(k)


# ------------------------------------------------------------------------------ supervised


class ValveFaultReported(ArcHilError):
    """The valve reported a fault during a lockstep run (raised to leave run_lockstep)."""


class SupervisedLink:
    """A lockstep link behind the supervisor: the first sample activates, writes need ACTIVE.

    Raises:
        SupervisorError: from :meth:`write` when the supervisor is not ACTIVE.
    """

    def __init__(self, link, supervisor: Supervisor, plausibility: PlausibilityMonitor | None = None) -> None:
        self.link = link
        self.supervisor = supervisor
        self.plausibility = plausibility

    def read(self) -> SensorSample:
        """The link's sample, checked for plausibility (ImplausibleSample) before it is used."""
        sample = self.link.read()
        if self.plausibility is not None:
            self.plausibility.check(sample.t_s, sample.measurement)
        if self.supervisor.state is State.INACTIVE:
            self.supervisor.activate(sample.t_s)
        return sample

    def write(self, command: ValveCommand) -> None:
        if not self.supervisor.commands_allowed:
            raise SupervisorError(f"command refused in state {self.supervisor.state}")
        self.link.write(command)

    def close(self) -> None:
        self.link.close()

    @property
    def stats(self):
        """The wrapped link's ``stats`` (its CAN counters, for telemetry), None if it has none."""
        return getattr(self.link, "stats", None)


@dataclass
class LockstepResult:
    """What a supervised lockstep run produced."""

    steps: int
    wall_s: float
    state: State
    stopped: bool
    tick_wall_s: list[float]

    @property
    def ticks_per_wall_s(self) -> float:
        return self.steps / self.wall_s if self.wall_s > 0 else math.nan

    def summary(self) -> dict[str, object]:
        q = quantiles(self.tick_wall_s)
        return {"steps": self.steps, "wall_s": self.wall_s, "ticks_per_wall_s": self.ticks_per_wall_s,
                "tick_wall_p50_s": q["p50"], "tick_wall_p99_s": q["p99"], "tick_wall_max_s": q["max"],
                "stopped": self.stopped}


def run_lockstep_supervised(controller: Controller, link, supervisor: Supervisor, n_steps: int,
                            recorder: Recorder | None = None, *,
                            stop_event: threading.Event | None = None,
                            heartbeat_period_s: float = 0.1, fault_hold_s: float = 0.2,
                            monotonic: Callable[[], float] = time.monotonic,
                            telemetry: TelemetrySink | None = None,
                            plausibility: PlausibilityMonitor | None = None,
                            telemetry_gate: Callable[[int], bool] | None = None) -> LockstepResult:
    """``n_steps`` lockstep periods with :func:`run_lockstep` and supervision.

    ``link`` is a :class:`hil.can.native.lockstep_link.LockstepCanLink` (or anything with
    its methods: ``valve_status``, ``send_heartbeat``, ``write_safe``, ``drain_for``,
    ``flush_log``, ``period_s``). A
    sensor timeout, a valve fault, a MeasurementError or a bus/protocol failure puts the
    supervisor in FAULT; the safe command is then sent at once and repeated every 10 ms for
    ``fault_hold_s`` (answering whatever the emulator waits for), and the run ends.
    A stop (``stop_event``, e.g. SIGTERM) ends the run after the current period. With
    ``plausibility``, a sample that cannot be physical faults the run with its reason
    (:mod:`hil.loops.plausibility`) before the controller sees it.
    """
    supervised = SupervisedLink(link, supervisor, plausibility)
    tick_wall: list[float] = []
    start = monotonic()
    last = [start, start]            # [last tick end, last heartbeat]
    steps = [0]

    def on_step(k: int) -> None:
        t = monotonic()
        tick_wall.append(t - last[0])
        last[0] = t
        steps[0] = k + 1
        status = link.valve_status
        if status is not None and status.is_fault:
            raise ValveFaultReported(f"valve reports fault {status.fault_code}")
        if t - last[1] >= heartbeat_period_s:
            last[1] = t
            link.send_heartbeat(str(supervisor.state), int((t - start) * 1e3))
        if stop_event is not None and stop_event.is_set():
            raise StopRequested("stop requested")

    stopped = False
    fault: tuple[FaultReason, str] | None = None
    with gc_paused(True):
        try:
            run_lockstep(controller, supervised, n_steps, recorder, on_step, telemetry=telemetry,
                         telemetry_gate=telemetry_gate)
        except StopRequested:
            stopped = True
        except SensorTimeoutError as exc:
            fault = (FaultReason.SENSOR_TIMEOUT, str(exc))
        except ValveFaultReported as exc:
            fault = (FaultReason.VALVE_FAULT, str(exc))
        except MeasurementError as exc:
            fault = (FaultReason.MEASUREMENT_ERROR, str(exc))
        except TrajectoryError as exc:                 # a motion anchored at activation
            fault = (FaultReason.TRAJECTORY, str(exc))
        except ControllerGuardTrip as exc:
            fault = (FaultReason.CONTROLLER_GUARD, str(exc))
        except DeviceFault as exc:
            fault = (FaultReason.DEVICE_FAULT, str(exc))
        except ImplausibleSample as exc:
            fault = (FaultReason(exc.reason), str(exc))
        except (TransportError, ProtocolError) as exc:
            fault = (FaultReason.TRANSPORT_ERROR, str(exc))
    wall = monotonic() - start
    t_now = steps[0] * getattr(link, "period_s", 0.0)
    if fault is not None:
        supervisor.fault(t_now, *fault)
        _hold_safe(link, fault_hold_s, monotonic)
    else:
        supervisor.stop(t_now, "inactive: stopped" if stopped else "inactive: run finished")
        try:
            getattr(link, "write_stop", link.write_safe)()     # CANopen: HOLD; native: the safe command
        except ArcHilError:
            pass
    try:
        link.send_heartbeat("stopping", int((monotonic() - start) * 1e3))
    except ArcHilError:
        pass
    link.flush_log()
    return LockstepResult(steps=steps[0], wall_s=wall, state=supervisor.state, stopped=stopped,
                          tick_wall_s=tick_wall)


def _hold_safe(link, hold_s: float, monotonic: Callable[[], float], interval_s: float = 0.01) -> None:
    """Send the safe command now, then every ``interval_s`` for ``hold_s``, draining the bus."""
    end = monotonic() + hold_s
    while True:
        try:
            link.write_safe()
            if monotonic() >= end:
                return
            link.drain_for(interval_s)
        except ArcHilError:
            return
