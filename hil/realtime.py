"""The controller node's loops: real time against absolute deadlines, and supervised lockstep.

Real time (:class:`RealtimeLoop`), after taking the frames queued before it started
(logged, not checked: ``discard_backlog``), per period k with deadline ``start + k * period``:

1. sleep until ~``spin_s`` before the deadline, then spin to it (:class:`LoopClock`);
   a wake-up later than a whole period skips the missed periods (counted, no burst);
2. read -> step -> write, each phase timed; the controller time is the loop time on the
   period grid since activation, ``t = (k - k_active) * period``;
3. after the command went out: the CAN log is written, the heartbeat sent every
   ``heartbeat_period_s``.

The garbage collector is kept out of the loop (``gc.collect(); gc.freeze(); gc.disable()``,
undone afterwards). Supervision (:mod:`hil.supervisor`): the loop activates once all three
sensors are fresh (and the valve reports no fault), steps the controller only while ACTIVE,
and on a fault sends the safe command in the same period, then every period.

Statistics (:class:`TimingStats`): period jitter (actual start - deadline), compute time
(read + step + write), the recording and telemetry after it, the loop's whole work per
period (compute, recording, telemetry, housekeeping), sensor-to-command latency (command
send time - receive timestamp of the freshest encoder frame, both ``time.time()``),
overruns (a cycle that ends after the next deadline) and skipped periods; the
deadline-miss rate counts both.

Lockstep (:func:`run_lockstep_supervised`) reuses :func:`hil.loop.run_lockstep` unchanged
(only the link differs from the offline run) behind a supervising link wrapper.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from controller.errors import ArcHilError, MeasurementError
from controller.registry import Controller
from controller.types import ValveCommand
from hil.canlink import StopRequested
from hil.errors import ProtocolError, SensorTimeoutError, TransportError
from hil.link import SensorSample
from hil.loop import run_lockstep
from hil.recording import Recorder
from hil.supervisor import FaultReason, State, Supervisor, SupervisorError

#: Seconds between two frame-count samples a real-time loop sends to telemetry.
TELEMETRY_CAN_PERIOD_S = 0.1

DEFAULT_SPIN_S = 200e-6
"""Spin (busy-wait) this last part of each period instead of sleeping: Linux wakes a
sleeping thread ~50-100 us late; the spin absorbs that."""


# ------------------------------------------------------------------------------ clocks


class Clock(Protocol):
    """Loop time: ``now()`` in seconds (monotonic), ``sleep_until(t)``, and ``wall()``
    (the time.time() domain of CAN timestamps)."""

    def now(self) -> float: ...

    def sleep_until(self, deadline: float) -> None: ...

    def wall(self) -> float: ...


class LoopClock:
    """``time.perf_counter`` deadlines: sleep until ``spin_s`` before, then spin.

    Args:
        spin_s: busy-wait this long before each deadline.
        timer_slack_s: on Linux, set the calling thread's timer slack (``prctl
            PR_SET_TIMERSLACK``; default 50 us) so ``time.sleep`` wakes closer to its time
            (measured here: median oversleep 85 us -> 25 us). None leaves it.
    """

    def __init__(self, spin_s: float = DEFAULT_SPIN_S, timer_slack_s: float | None = 1e-6) -> None:
        self.spin_s = spin_s
        self.now = time.perf_counter
        self.wall = time.time
        self.timer_slack_set = timer_slack_s is not None and set_timer_slack(timer_slack_s)

    def sleep_until(self, deadline: float) -> None:
        now = time.perf_counter
        remaining = deadline - now()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while now() < deadline:
            pass


PR_SET_TIMERSLACK = 29


def set_timer_slack(slack_s: float) -> bool:
    """Set the calling thread's timer slack (Linux ``prctl``); return whether it worked."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_TIMERSLACK, max(1, int(slack_s * 1e9)), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


@contextlib.contextmanager
def realtime_priority(priority: int | None) -> Iterator[int | None]:
    """Run the block with the calling thread in ``SCHED_FIFO`` at ``priority`` (1..99).

    As ros2_control's controller manager does for its update thread. Needs
    CAP_SYS_NICE (root); without it the block runs at normal priority. Yields the
    priority in effect (None: normal scheduling); the old policy is restored after.
    """
    if not priority or not hasattr(os, "sched_setscheduler"):
        yield None
        return
    old_policy = os.sched_getscheduler(0)
    old_param = os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (PermissionError, OSError):
        yield None
        return
    try:
        yield int(priority)
    finally:
        try:
            os.sched_setscheduler(0, old_policy, old_param)
        except OSError:
            pass


@contextlib.contextmanager
def gc_paused(enabled: bool = True) -> Iterator[None]:
    """Collect, freeze and disable the garbage collector for the block; restore after."""
    if not enabled:
        yield
        return
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


# ------------------------------------------------------------------------------ statistics


def _quantiles(values: list[float]) -> dict[str, float]:
    a = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if a.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "mean": math.nan}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "mean": float(a.mean())}


@dataclass
class TimingStats:
    """Per-period timing of a real-time run (seconds; ``summary()`` adds fractions of the period)."""

    period_s: float
    jitter_s: list[float] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)
    read_s: list[float] = field(default_factory=list)
    step_s: list[float] = field(default_factory=list)
    write_s: list[float] = field(default_factory=list)
    housekeeping_s: list[float] = field(default_factory=list)
    record_s: list[float] = field(default_factory=list)
    """Recording and telemetry of an ACTIVE period (after the command went out)."""
    work_s: list[float] = field(default_factory=list)
    """Everything the loop thread did in a period: compute, record/telemetry, housekeeping."""
    latency_s: list[float] = field(default_factory=list)
    cycle_ticks: list[int] = field(default_factory=list)
    """The period index k of each ``jitter_s``/``work_s`` entry (every cycle)."""
    compute_ticks: list[int] = field(default_factory=list)
    """The period index k of each ``compute_s``/``record_s``/``latency_s`` entry (the
    periods that computed and sent a command)."""
    cycles: int = 0
    overruns: int = 0
    skipped_periods: int = 0

    @property
    def deadline_misses(self) -> int:
        """Cycles that ended after the next deadline plus periods skipped altogether."""
        return self.overruns + self.skipped_periods

    @property
    def miss_rate(self) -> float:
        scheduled = self.cycles + self.skipped_periods
        return self.deadline_misses / scheduled if scheduled else math.nan

    def summary(self) -> dict[str, object]:
        p = self.period_s
        out: dict[str, object] = {
            "period_s": p, "cycles": self.cycles, "overruns": self.overruns,
            "skipped_periods": self.skipped_periods, "deadline_misses": self.deadline_misses,
            "deadline_miss_rate": self.miss_rate,
        }
        for name, values in (("jitter", self.jitter_s), ("compute", self.compute_s),
                             ("read", self.read_s), ("step", self.step_s), ("write", self.write_s),
                             ("housekeeping", self.housekeeping_s), ("record", self.record_s),
                             ("work", self.work_s), ("latency", self.latency_s)):
            q = _quantiles(values)
            for key, v in q.items():
                out[f"{name}_{key}_s"] = v
                out[f"{name}_{key}_frac"] = v / p
        return out


def format_timing(summary: dict[str, object]) -> str:
    """Human-readable lines of :meth:`TimingStats.summary` (fractions of the period)."""
    s = summary
    p_ms = float(s["period_s"]) * 1e3

    def line(name: str, label: str) -> str:
        return (f"{label:<22} p50 {float(s[f'{name}_p50_s']) * 1e6:8.1f} us ({float(s[f'{name}_p50_frac']):6.1%})"
                f"  p99 {float(s[f'{name}_p99_s']) * 1e6:8.1f} us ({float(s[f'{name}_p99_frac']):6.1%})"
                f"  max {float(s[f'{name}_max_s']) * 1e6:8.1f} us ({float(s[f'{name}_max_frac']):6.1%})")

    return "\n".join([
        f"period {p_ms:g} ms, {s['cycles']} cycles, deadline misses {s['deadline_misses']} "
        f"({float(s['deadline_miss_rate']):.3%}: {s['overruns']} overruns, "
        f"{s['skipped_periods']} skipped periods)",
        line("jitter", "period jitter"),
        line("compute", "compute (read+step+write)"),
        line("latency", "sensor-to-command"),
    ])


# ------------------------------------------------------------------------------ real time


class RealtimeLink(Protocol):
    """What :class:`RealtimeLoop` needs from a link (:class:`hil.canlink.RealtimeCanLink`)."""

    valve_status: object
    encoder_rx_s: float
    last_send_s: float

    def read(self) -> SensorSample: ...

    def poll(self) -> int: ...

    def write(self, command: ValveCommand) -> None: ...

    def write_safe(self) -> float: ...

    def write_fault_reset(self) -> float: ...

    def send_heartbeat(self, node_state: str, uptime_ms: int) -> float: ...

    def flush_log(self) -> int: ...


@dataclass
class RealtimeResult:
    """What a real-time run produced."""

    stats: TimingStats
    recorder: Recorder
    state: State
    active_s: float
    """Controller time reached (seconds of ACTIVE operation)."""
    wall_s: float
    safe_commands: int
    safe_command_failures: int
    first_safe_command_t: float | None
    """Loop time (clock.now() - start) the first safe command after a fault went out."""
    start: float
    """clock.now() at the loop start (period 0's deadline)."""


class RealtimeLoop:
    """Real-time controller loop; see the module docstring.

    Args:
        controller: the control law (pure; ``step(t, measurement)``).
        link: a :class:`RealtimeLink`.
        supervisor: the state machine; starts INACTIVE.
        period_s: control period.
        clock: :class:`LoopClock` (default) or a simulated clock for tests.
        recorder: gets one row per ACTIVE period (the offline loop's columns).
        heartbeat_period_s: ControllerHeartbeat interval (loop time).
        startup_timeout_s: how long to wait INACTIVE for fresh sensors (and a valve without
            fault) before faulting.
        reset_valve_fault_at_start: a valve fault latched before this node started (e.g. a
            command timeout while no controller ran) is cleared with one fault_reset command
            per ``heartbeat_period_s`` during start-up; restarting the node is the reset.
        fault_hold_s: after a fault, keep sending the safe command this long, then end the
            run (None: until the duration is over).
        manage_gc: pause the garbage collector around the loop.
        telemetry: a :class:`hil.telemetry.Telemetry` that gets every ACTIVE period with its
            timing (one row written to a ring shared with the telemetry's worker process),
            the link's frame counts every ``TELEMETRY_CAN_PERIOD_S``; None builds nothing.
        telemetry_gate: if given, telemetry's work (the timing dict, the frame counts, the
            push) is done only in the periods k it returns True for (``hil bench-hil``
            compares blocks with telemetry on and off in one run).
    """

    def __init__(self, controller: Controller, link: RealtimeLink, supervisor: Supervisor,
                 period_s: float, *, clock: Clock | None = None, recorder: Recorder | None = None,
                 heartbeat_period_s: float = 0.1, startup_timeout_s: float = 2.0,
                 reset_valve_fault_at_start: bool = True, fault_hold_s: float | None = 1.0,
                 manage_gc: bool = True, telemetry=None,
                 telemetry_gate: Callable[[int], bool] | None = None) -> None:
        if not period_s > 0.0:
            raise ValueError("period_s must be > 0")
        self.controller = controller
        self.link = link
        self.supervisor = supervisor
        self.period_s = period_s
        self.clock = clock or LoopClock()
        self.recorder = recorder
        self.heartbeat_period_s = heartbeat_period_s
        self.startup_timeout_s = startup_timeout_s
        self.reset_valve_fault_at_start = reset_valve_fault_at_start
        self.fault_hold_s = fault_hold_s
        self.manage_gc = manage_gc
        self.telemetry = telemetry
        self.telemetry_gate = telemetry_gate

    def run(self, duration_s: float, stop_event: threading.Event | None = None) -> RealtimeResult:
        """Run ``duration_s`` of ACTIVE control (plus the start-up wait); see the class docstring."""
        period = self.period_s
        clock, link, sup, ctrl = self.clock, self.link, self.supervisor, self.controller
        rec = self.recorder
        telemetry = self.telemetry
        gate = self.telemetry_gate
        can_every = max(1, int(round(TELEMETRY_CAN_PERIOD_S / period)))
        stats = TimingStats(period_s=period)
        n_active = int(round(duration_s / period))
        startup_periods = int(math.ceil(self.startup_timeout_s / period))
        hb_periods = max(1, int(round(self.heartbeat_period_s / period)))
        hold_periods = None if self.fault_hold_s is None else max(1, int(round(self.fault_hold_s / period)))
        jitter, compute, latency = stats.jitter_s, stats.compute_s, stats.latency_s
        read_s, step_s, write_s, hk_s = stats.read_s, stats.step_s, stats.write_s, stats.housekeeping_s
        record_s, work_s = stats.record_s, stats.work_s
        cycle_ticks, compute_ticks = stats.cycle_ticks, stats.compute_ticks
        now = clock.now
        safe_commands = safe_failures = 0
        first_safe_t: float | None = None
        k_active: int | None = None
        k_fault: int | None = None
        next_hb = 0
        next_reset = 0
        end_k = startup_periods + n_active      # replaced once ACTIVE
        stopped = False

        def send_safe() -> None:
            nonlocal safe_commands, safe_failures, first_safe_t
            try:
                link.write_safe()
            except ArcHilError:
                safe_failures += 1
                return
            safe_commands += 1
            if first_safe_t is None:
                first_safe_t = now() - start

        def enter_fault(t_loop: float, reason: FaultReason, detail: str) -> None:
            nonlocal k_fault, end_k
            if sup.fault(t_loop, reason, detail):
                k_fault = k
                if hold_periods is not None:
                    end_k = min(end_k, k + hold_periods)
            send_safe()                      # the safe command first, in this very period

        discard = getattr(link, "discard_backlog", None)
        if discard is not None:
            try:
                discard()                    # frames queued while the node started are stale
            except ArcHilError:
                pass                         # the first read meets the failure, supervised
        with gc_paused(self.manage_gc):
            start = now()
            k = 0
            while k < end_k:
                if stop_event is not None and stop_event.is_set():
                    stopped = True
                    break
                deadline = start + k * period
                clock.sleep_until(deadline)
                t0 = now()
                late = t0 - deadline
                if late >= period:           # woke a whole period late or more: skip, no burst
                    skip = int(late // period)
                    stats.skipped_periods += skip
                    k += skip
                    if k >= end_k:
                        break
                    deadline = start + k * period
                    late = t0 - deadline
                jitter.append(late)
                t_loop = k * period
                state = sup.state

                if state is State.FAULT:
                    try:
                        link.poll()
                    except ArcHilError:
                        pass
                    send_safe()
                    t3 = now()
                    read_s.append(t3 - t0)
                else:
                    try:
                        sample = link.read()
                    except SensorTimeoutError as exc:
                        t1 = now()
                        read_s.append(t1 - t0)
                        if state is State.ACTIVE:
                            enter_fault(t_loop, FaultReason.SENSOR_TIMEOUT, str(exc))
                        elif k >= startup_periods:
                            enter_fault(t_loop, FaultReason.SENSOR_TIMEOUT,
                                        f"no fresh sensor frames within the start-up timeout "
                                        f"{self.startup_timeout_s:g} s ({exc})")
                        sample = None
                    except (TransportError, ProtocolError) as exc:
                        read_s.append(now() - t0)
                        enter_fault(t_loop, FaultReason.TRANSPORT_ERROR, str(exc))
                        sample = None
                    if sample is not None:
                        t1 = now()
                        read_s.append(t1 - t0)
                        status = link.valve_status
                        valve_fault = status is not None and status.is_fault
                        if valve_fault and state is State.INACTIVE:
                            if k >= startup_periods:
                                enter_fault(t_loop, FaultReason.VALVE_FAULT,
                                            f"valve reports fault {status.fault_code} at start-up")
                            elif self.reset_valve_fault_at_start and k >= next_reset:
                                next_reset = k + hb_periods
                                try:
                                    link.write_fault_reset()
                                except ArcHilError as exc:
                                    enter_fault(t_loop, FaultReason.TRANSPORT_ERROR, str(exc))
                        elif valve_fault:
                            enter_fault(t_loop, FaultReason.VALVE_FAULT,
                                        f"valve reports fault {status.fault_code}")
                        else:
                            if state is State.INACTIVE:
                                sup.activate(t_loop)
                                k_active = k
                                end_k = k + n_active
                            t_ctrl = (k - k_active) * period
                            try:
                                command = ctrl.step(t_ctrl, sample.measurement)
                            except MeasurementError as exc:
                                step_s.append(now() - t1)
                                enter_fault(t_loop, FaultReason.MEASUREMENT_ERROR, str(exc))
                            else:
                                t2 = now()
                                step_s.append(t2 - t1)
                                try:
                                    link.write(command)
                                except (TransportError, ProtocolError) as exc:
                                    enter_fault(t_loop, FaultReason.TRANSPORT_ERROR, str(exc))
                                else:
                                    t3 = now()
                                    write_s.append(t3 - t2)
                                    compute.append(t3 - t0)
                                    compute_ticks.append(k)
                                    latency.append(link.last_send_s - link.encoder_rx_s)
                                    if rec is not None or telemetry is not None:
                                        row = SensorSample(t_s=t_ctrl, measurement=sample.measurement)
                                        if rec is not None:
                                            rec.record(row, command, ctrl.signals)
                                        if telemetry is not None and (gate is None or gate(k)):
                                            telemetry.push(
                                                row, command, ctrl.signals,
                                                timing={"jitter_s": late, "compute_s": t3 - t0,
                                                        "latency_s": latency[-1],
                                                        "overruns": stats.overruns,
                                                        "skipped_periods": stats.skipped_periods},
                                                can=link.stats() if k % can_every == 0 else None,
                                                tick=k)
                                    record_s.append(now() - t3)

                # housekeeping, after the command went out
                t4 = now()
                link.flush_log()
                if k >= next_hb:
                    next_hb = k + hb_periods
                    try:
                        link.send_heartbeat(str(sup.state), int(t_loop * 1e3))
                    except ArcHilError:
                        pass
                t5 = now()
                hk_s.append(t5 - t4)
                work_s.append(t5 - t0)
                cycle_ticks.append(k)
                stats.cycles += 1
                if t5 > deadline + period:
                    stats.overruns += 1
                k += 1
            end_loop = now()

        t_end = k * period
        sup.stop(t_end, "inactive: stopped" if stopped else "inactive: run finished")
        try:
            link.write_safe()                        # leave the valve disabled
            link.send_heartbeat("stopping", int(t_end * 1e3))
        except ArcHilError:
            safe_failures += 1
        link.flush_log()
        active_s = 0.0 if k_active is None else ((k_fault if k_fault is not None else k) - k_active) * period
        return RealtimeResult(stats=stats, recorder=rec if rec is not None else Recorder(),
                              state=sup.state, active_s=max(0.0, active_s),
                              wall_s=end_loop - start, safe_commands=safe_commands,
                              safe_command_failures=safe_failures, first_safe_command_t=first_safe_t,
                              start=start)


# ------------------------------------------------------------------------------ lockstep


class ValveFaultReported(ArcHilError):
    """The valve reported a fault during a lockstep run (raised to leave run_lockstep)."""


class SupervisedLink:
    """A lockstep link behind the supervisor: the first sample activates, writes need ACTIVE.

    Raises:
        SupervisorError: from :meth:`write` when the supervisor is not ACTIVE.
    """

    def __init__(self, link, supervisor: Supervisor) -> None:
        self.link = link
        self.supervisor = supervisor

    def read(self) -> SensorSample:
        sample = self.link.read()
        if self.supervisor.state is State.INACTIVE:
            self.supervisor.activate(sample.t_s)
        return sample

    def write(self, command: ValveCommand) -> None:
        if not self.supervisor.commands_allowed:
            raise SupervisorError(f"command refused in state {self.supervisor.state}")
        self.link.write(command)

    def close(self) -> None:
        self.link.close()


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
        q = _quantiles(self.tick_wall_s)
        return {"steps": self.steps, "wall_s": self.wall_s, "ticks_per_wall_s": self.ticks_per_wall_s,
                "tick_wall_p50_s": q["p50"], "tick_wall_p99_s": q["p99"], "tick_wall_max_s": q["max"],
                "stopped": self.stopped}


def run_lockstep_supervised(controller: Controller, link, supervisor: Supervisor, n_steps: int,
                            recorder: Recorder | None = None, *,
                            stop_event: threading.Event | None = None,
                            heartbeat_period_s: float = 0.1, fault_hold_s: float = 0.2,
                            monotonic: Callable[[], float] = time.monotonic,
                            telemetry=None) -> LockstepResult:
    """``n_steps`` lockstep periods with :func:`hil.loop.run_lockstep` and supervision.

    ``link`` is a :class:`hil.canlink.LockstepCanLink` (or anything with its methods). A
    sensor timeout, a valve fault, a MeasurementError or a bus/protocol failure puts the
    supervisor in FAULT; the safe command is then sent at once and repeated every 10 ms for
    ``fault_hold_s`` (answering whatever the emulator waits for), and the run ends.
    A stop (``stop_event``, e.g. SIGTERM) ends the run after the current period.
    """
    supervised = SupervisedLink(link, supervisor)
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
            run_lockstep(controller, supervised, n_steps, recorder, on_step, telemetry=telemetry)
        except StopRequested:
            stopped = True
        except SensorTimeoutError as exc:
            fault = (FaultReason.SENSOR_TIMEOUT, str(exc))
        except ValveFaultReported as exc:
            fault = (FaultReason.VALVE_FAULT, str(exc))
        except MeasurementError as exc:
            fault = (FaultReason.MEASUREMENT_ERROR, str(exc))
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
            link.write_safe()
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
