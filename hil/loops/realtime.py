"""The controller node's real-time loop, against absolute deadlines.

Real time (:class:`RealtimeLoop`), after taking the frames queued before it started
(logged, not checked: ``discard_backlog``), per period k with deadline ``start + k * period``:

1. sleep until ~``spin_s`` before the deadline, then spin to it (:class:`LoopClock`);
   a wake-up later than a whole period skips the missed periods (counted, no burst);
2. read -> step -> write, each phase timed; the controller time is the time of the sample
   it is given, since activation (``sample.t_s``: on CAN the receive time of its encoder
   frame), never going backwards: a period without a new encoder frame hands the
   controller the same sample at the same time, so it holds its command. (On the loop's
   period grid, ``t = (k - k_active) * period``, such a period paired a stale angle with a
   later reference: measured offline with 5 % of periods repeating their sample, ARCBF's
   command made 687 steps of more than 0.5 V in 10 s, up to 3.6 V; none on the sample's
   time, where the largest step was 0.018 V, as with no repeats.)
3. after the command went out: the CAN log is written, the heartbeat sent every
   ``heartbeat_period_s``.

Phase lock (a link whose samples come on their own clock, ``link.free_running``: the
native emulator's sensor frames, or SYNC from a producer; and whose read waits for a new
set, ``link.fresh_wait_s > 0``): the frames arrive at a phase to
the loop's deadlines that the two starts set, and a read taken where they fall raced them
(a repeated sample in 14-49 % of the periods). The link's synchronous read waits for a
new set (``link.last_wait_s``), and the loop moves its deadline grid on it: after a wait
of w, w + :data:`PHASE_MARGIN` of a period later (at most :data:`PHASE_STEP_MAX` of a
period a cycle); after a read that found its set at once, :data:`PHASE_CREEP` of a period
earlier. The reads so settle just after the frames come (between them and the margin):
a fresh sample every period, the wait a few microseconds, most of the period left to
compute; no timestamp of another clock is needed (a hub's transit is not the sender's
phase). A window that passed moves nothing (a stall, not a phase). The moves are summed in
``stats.phase_shift_s``. With SYNC from the loop the TPDOs answer its own SYNC and there
is nothing to lock.

The garbage collector is kept out of the loop (``gc.collect(); gc.freeze(); gc.disable()``,
undone afterwards). Supervision (:mod:`hil.loops.supervisor`): the loop activates once all three
sensors are fresh (and the valve reports no fault), steps the controller only while ACTIVE,
and on a fault sends the safe command in the same period, then every period.

Statistics (:class:`TimingStats`): period jitter (actual start - deadline), compute time
(read + step + write), the recording and telemetry after it, the loop's whole work per
period (compute, recording, telemetry, housekeeping), sensor-to-command latency (command
send time - receive timestamp of the freshest encoder frame, both ``time.time()``),
overruns (a cycle that ends after the next deadline) and skipped periods; the
deadline-miss rate counts both.

Clocks and priority are :mod:`hil.loops.clock`'s, the statistics :mod:`hil.loops.timing`'s;
the supervised lockstep loop is :func:`hil.loops.lockstep.run_lockstep_supervised`.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from controller.errors import ArcHilError, MeasurementError, TrajectoryError
from controller.registry import Controller
from controller.types import ValveCommand
from hil.errors import DeviceFault, ProtocolError, SensorTimeoutError, TransportError
from hil.loops.clock import Clock, LoopClock, gc_paused
from hil.loops.guard import ControllerGuardTrip
from hil.loops.link import SensorSample
from hil.loops.plausibility import ImplausibleSample, PlausibilityMonitor
from hil.loops.recording import Recorder, law_input
from hil.loops.supervisor import FaultReason, State, Supervisor
from hil.loops.telemetry_sink import TelemetrySink
from hil.loops.timing import TimingStats

#: Phase lock: after a wait, the grid moves this much later than the wait (a fraction of the period).
PHASE_MARGIN = 0.05
#: Phase lock: after a read that found its set at once, the grid moves this much earlier.
PHASE_CREEP = 0.005
#: Phase lock: the largest move of the deadline grid in one cycle (a fraction of the period).
PHASE_STEP_MAX = 0.2

#: Seconds between two frame-count samples a real-time loop sends to telemetry.
TELEMETRY_CAN_PERIOD_S = 0.1
#: Period of the supervisor's values in telemetry (the residual monitor's peaks) [s].
SUPERVISION_TELEMETRY_PERIOD_S = 0.01


class RealtimeLink(Protocol):
    """What :class:`RealtimeLoop` needs from a link
    (:class:`hil.can.native.realtime_link.RealtimeCanLink`)."""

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
        telemetry: a :class:`~hil.loops.telemetry_sink.TelemetrySink` (:class:`hil.telemetry.Telemetry`)
            that gets every ACTIVE period with its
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
                 manage_gc: bool = True, telemetry: TelemetrySink | None = None,
                 telemetry_gate: Callable[[int], bool] | None = None,
                 plausibility: PlausibilityMonitor | None = None) -> None:
        if not period_s > 0.0:
            raise ValueError("period_s must be > 0")
        self.plausibility = plausibility
        self.stats: TimingStats | None = None
        """The running loop's statistics, from the start of :meth:`run` (counters are safe to read
        from another thread)."""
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
        plausibility = self.plausibility
        can_every = max(1, int(round(TELEMETRY_CAN_PERIOD_S / period)))
        supervision_every = max(1, int(round(SUPERVISION_TELEMETRY_PERIOD_S / period)))
        take_supervision = getattr(self.controller, "take_supervision", None)
        stats = self.stats = TimingStats(period_s=period)      # readable while it runs (hil soak)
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
        t_sample0 = 0.0                         # sample time at activation
        t_ctrl = 0.0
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

        lock_phase = bool(getattr(link, "free_running", False)) and getattr(link, "fresh_wait_s", 0.0) > 0.0
        margin, creep, step_max = PHASE_MARGIN * period, PHASE_CREEP * period, PHASE_STEP_MAX * period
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
                if late > stats.longest_late_s:
                    stats.longest_late_s = late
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
                    except DeviceFault as exc:
                        read_s.append(now() - t0)
                        enter_fault(t_loop, FaultReason.DEVICE_FAULT, str(exc))
                        sample = None
                    except (TransportError, ProtocolError) as exc:
                        read_s.append(now() - t0)
                        enter_fault(t_loop, FaultReason.TRANSPORT_ERROR, str(exc))
                        sample = None
                    if sample is not None:
                        t1 = now()
                        read_s.append(t1 - t0)
                        if lock_phase:
                            waited = link.last_wait_s
                            if waited > 0.0:
                                shift = min(step_max, waited + margin)
                            elif waited == 0.0:
                                shift = -creep
                            else:                   # NaN: the window passed, a stall
                                shift = 0.0
                            start += shift
                            stats.phase_shift_s += shift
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
                                t_sample0 = sample.t_s
                            t_ctrl = max(t_ctrl, sample.t_s - t_sample0)
                            try:
                                if plausibility is not None:
                                    plausibility.check(t_ctrl, sample.measurement)
                                command = ctrl.step(t_ctrl, sample.measurement)
                            except ImplausibleSample as exc:
                                step_s.append(now() - t1)
                                enter_fault(t_loop, FaultReason(exc.reason), str(exc))
                            except MeasurementError as exc:
                                step_s.append(now() - t1)
                                enter_fault(t_loop, FaultReason.MEASUREMENT_ERROR, str(exc))
                            except TrajectoryError as exc:     # a motion anchored at activation
                                step_s.append(now() - t1)
                                enter_fault(t_loop, FaultReason.TRAJECTORY, str(exc))
                            except ControllerGuardTrip as exc:  # --fallback fault
                                step_s.append(now() - t1)
                                enter_fault(t_loop, FaultReason.CONTROLLER_GUARD, str(exc))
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
                                        row = SensorSample(t_s=t_ctrl, measurement=sample.measurement,
                                                           spool_position_m=sample.spool_position_m)
                                        used = law_input(ctrl)
                                        if rec is not None:
                                            rec.record(row, command, ctrl.signals, used)
                                        if telemetry is not None and (gate is None or gate(k)):
                                            telemetry.push(
                                                row, command, ctrl.signals,
                                                timing={"jitter_s": late, "compute_s": t3 - t0,
                                                        "latency_s": latency[-1],
                                                        "overruns": stats.overruns,
                                                        "skipped_periods": stats.skipped_periods},
                                                can=link.stats() if k % can_every == 0 else None,
                                                tick=k, law_input=used,
                                                supervision=take_supervision()
                                                if take_supervision is not None
                                                and k % supervision_every == 0 else None)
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
        faulted = sup.state is State.FAULT
        sup.stop(t_end, "inactive: stopped" if stopped else "inactive: run finished")
        try:
            if faulted:
                link.write_safe()                    # leave the valve disabled
            else:                                    # CANopen: HOLD, then the master's stop
                getattr(link, "write_stop", link.write_safe)()
            link.send_heartbeat("stopping", int(t_end * 1e3))
        except ArcHilError:
            safe_failures += 1
        link.flush_log()
        k_last = k_fault if k_fault is not None else min(k, end_k)   # a late wake-up's skip may pass end_k
        active_s = 0.0 if k_active is None else (k_last - k_active) * period
        return RealtimeResult(stats=stats, recorder=rec if rec is not None else Recorder(),
                              state=sup.state, active_s=max(0.0, active_s),
                              wall_s=end_loop - start, safe_commands=safe_commands,
                              safe_command_failures=safe_failures, first_safe_command_t=first_safe_t,
                              start=start)
