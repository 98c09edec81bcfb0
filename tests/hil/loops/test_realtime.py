"""Tests for hil/loops/realtime.py (and the supervised lockstep of hil/loops/lockstep.py) in
simulated time: supervision, deadlines, skips, statistics.

A simulated clock (sleep_until jumps to the deadline) and a fake link whose sensors,
costs and faults are scripted make every run deterministic: no sleeps, no wall-clock
asserts.
"""

from __future__ import annotations

import gc
import math
import threading

import numpy as np
import pytest

from controller.errors import MeasurementError
from controller.types import Measurement, ValveCommand
from hil.can.native.links import ValveStatusView
from hil.errors import SensorTimeoutError, TransportError
from hil.loops.clock import LoopClock, gc_paused
from hil.loops.inprocess import InProcessLink
from hil.loops.link import SensorSample
from hil.loops.lockstep import run_lockstep_supervised
from hil.loops.metrics import command_metrics, tracking_metrics
from hil.loops.offline import run_offline
from hil.loops.realtime import RealtimeLoop
from hil.loops.recording import Recorder
from hil.loops.supervisor import FaultReason, State, Supervisor
from hil.loops.timing import TimingStats, format_timing

PERIOD = 0.001
WALL0 = 1.7e9


class SimClock:
    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def wall(self) -> float:
        return WALL0 + self.t

    def sleep_until(self, deadline: float) -> None:
        self.t = max(self.t, deadline)

    def advance(self, dt: float) -> None:
        self.t += dt


class FakeLink:
    """Sensors sampled every ``sensor_period`` between ``sensors_from`` and ``sensors_until``
    (loop time); every call costs simulated time; ``script`` runs before each read."""

    def __init__(self, clock: SimClock, *, sensor_timeout_s: float = 0.02,
                 sensors_from: float = 0.0, sensors_until: float = math.inf,
                 sensor_period: float = 0.001, read_cost: float = 50e-6,
                 write_cost: float = 30e-6, script=None) -> None:
        self.clock = clock
        self.timeout = sensor_timeout_s
        self.sensors_from, self.sensors_until = sensors_from, sensors_until
        self.sensor_period = sensor_period
        self.read_cost, self.write_cost = read_cost, write_cost
        self.script = script
        self.valve_status: ValveStatusView | None = None
        self.encoder_rx_s = math.nan
        self.last_send_s = math.nan
        self.sent: list[tuple[float, str, float]] = []
        self.heartbeats: list[tuple[float, str]] = []
        self.reads: list[float] = []
        self.fail_write = False

    def read(self) -> SensorSample:
        now = self.clock.now()
        self.reads.append(now)
        if self.script is not None:
            self.script(self, now)
        self.clock.advance(self.read_cost)
        now = self.clock.now()
        if now < self.sensors_from:
            raise SensorTimeoutError("ArmEncoder never received")
        last = math.floor(min(now, self.sensors_until) / self.sensor_period) * self.sensor_period
        if now - last > self.timeout:
            raise SensorTimeoutError(f"ArmEncoder {(now - last) * 1e3:.1f} ms old")
        self.encoder_rx_s = WALL0 + last
        return SensorSample(t_s=last, measurement=Measurement(0.01 * last, 0.0, 0.0, 5e6, 3e6, 21e6))

    def poll(self) -> int:
        return 0

    def write(self, command: ValveCommand) -> None:
        self.clock.advance(self.write_cost)
        if self.fail_write:
            raise TransportError("bus off")
        self.last_send_s = self.clock.wall()
        self.sent.append((self.clock.now(), "normal", command.u_v))

    def write_safe(self) -> float:
        self.sent.append((self.clock.now(), "safe", 0.0))
        return self.clock.wall()

    def write_fault_reset(self) -> float:
        self.sent.append((self.clock.now(), "fault_reset", 0.0))
        self.valve_status = ValveStatusView("disabled", "none", 0, WALL0 + self.clock.now())
        return self.clock.wall()

    def send_heartbeat(self, node_state: str, uptime_ms: int) -> float:
        self.heartbeats.append((self.clock.now(), node_state))
        return self.clock.wall()

    def flush_log(self) -> int:
        return 0


class FakeController:
    name = "fake"
    signals = None

    def __init__(self, clock: SimClock, cost: float = 40e-6, raise_at: float | None = None) -> None:
        self.clock, self.cost, self.raise_at = clock, cost, raise_at
        self.ts: list[float] = []

    def step(self, t: float, m: Measurement) -> ValveCommand:
        self.clock.advance(self.cost)
        if self.raise_at is not None and t >= self.raise_at:
            raise MeasurementError(f"fake: q = nan at t = {t}")
        self.ts.append(t)
        return ValveCommand(u_v=1.0 + t)

    def reset(self) -> None:
        self.ts.clear()


def make_loop(clock, link, controller=None, **kw):
    sup = Supervisor()
    kw.setdefault("fault_hold_s", None)
    loop = RealtimeLoop(controller or FakeController(clock), link, sup, PERIOD, clock=clock,
                        recorder=Recorder(), **kw)
    return loop, sup


def kinds_after(link: FakeLink, t: float) -> set[str]:
    return {kind for when, kind, _ in link.sent if when >= t}


# ------------------------------------------------------------------------------ supervision


def test_sensor_loss_reaches_the_safe_state_within_three_periods_after_the_timeout():
    clock = SimClock()
    timeout, lost_at = 0.02, 0.5
    link = FakeLink(clock, sensor_timeout_s=timeout, sensors_until=lost_at)
    loop, sup = make_loop(clock, link)
    result = loop.run(1.0)
    assert sup.state is State.FAULT and sup.fault_reason is FaultReason.SENSOR_TIMEOUT
    first_safe = next(when for when, kind, _ in link.sent if kind == "safe")
    assert result.first_safe_command_t == pytest.approx(first_safe)
    assert lost_at + timeout < first_safe <= lost_at + timeout + 3 * PERIOD
    # before: only controller commands; from the fault on: only the safe command, every period
    assert kinds_after(link, 0.0) - {"safe"} == {"normal"}
    assert all(kind == "normal" for when, kind, _ in link.sent if when < first_safe)
    after = [when for when, kind, _ in link.sent if when >= first_safe]
    assert all(kind == "safe" for when, kind, _ in link.sent if when >= first_safe)
    assert len(after) >= int((1.0 - first_safe) / PERIOD) - 1
    # the first safe command goes out right after the read that found the timeout, the
    # next ones at the start of each period
    assert np.all(np.diff(after[1:-1]) == pytest.approx(PERIOD))
    assert "sensor_timeout" in sup.operator_message


def test_fault_hold_ends_the_run_after_the_hold():
    clock = SimClock()
    link = FakeLink(clock, sensors_until=0.2)
    loop, sup = make_loop(clock, link, fault_hold_s=0.05)
    loop.run(5.0)
    assert sup.state is State.FAULT
    safes = [when for when, kind, _ in link.sent if kind == "safe"]
    assert 0.05 - 2 * PERIOD <= safes[-1] - safes[0] <= 0.05 + 2 * PERIOD
    assert clock.t < 0.4


def test_valve_fault_status_sends_the_safe_command_in_the_same_period():
    clock = SimClock()

    def script(link, now):
        if now >= 0.3 and link.valve_status is None:
            link.valve_status = ValveStatusView("fault", "overpressure", 0, WALL0 + now)

    link = FakeLink(clock, script=script)
    loop, sup = make_loop(clock, link)
    loop.run(0.5)
    assert sup.fault_reason is FaultReason.VALVE_FAULT and "overpressure" in sup.operator_message
    fault_read = next(r for r in link.reads if r >= 0.3)
    assert [kind for when, kind, _ in link.sent if fault_read <= when < fault_read + PERIOD] == ["safe"]
    assert "normal" not in kinds_after(link, fault_read)


def test_measurement_error_faults_and_sends_the_safe_command():
    clock = SimClock()
    link = FakeLink(clock)
    controller = FakeController(clock, raise_at=0.1)
    loop, sup = make_loop(clock, link, controller)
    loop.run(0.3)
    assert sup.fault_reason is FaultReason.MEASUREMENT_ERROR
    assert max(controller.ts) < 0.1
    t_fault = sup.fault_t_s
    assert kinds_after(link, t_fault) == {"safe"}


def test_transport_error_on_write_faults():
    clock = SimClock()

    def script(link, now):
        link.fail_write = now >= 0.05

    link = FakeLink(clock, script=script)
    loop, sup = make_loop(clock, link)
    loop.run(0.1)
    assert sup.fault_reason is FaultReason.TRANSPORT_ERROR and "bus off" in sup.operator_message


def test_the_controller_runs_on_its_samples_time_so_a_repeated_sample_holds_the_command():
    """Sensors at half the loop rate: every other period has no new sample. The controller
    gets that period's sample again at the same time (no stale angle against a later
    reference), and the times never go backwards."""
    clock = SimClock()
    link = FakeLink(clock, sensor_period=2 * PERIOD, sensor_timeout_s=0.02)
    controller = FakeController(clock)
    loop, _sup = make_loop(clock, link, controller)
    loop.run(0.02)
    ts = controller.ts
    assert ts[0] == 0.0 and len(ts) == 20
    assert ts == sorted(ts)
    assert ts[0::2] == ts[1::2]                              # each sample used twice, same time
    assert np.allclose(np.diff(ts[0::2]), 2 * PERIOD)
    normal = [u for _when, kind, u in link.sent if kind == "normal"]
    assert normal[0::2] == normal[1::2]                       # so the command is held


def test_startup_waits_for_sensors_and_controller_time_starts_at_activation():
    clock = SimClock()
    link = FakeLink(clock, sensors_from=0.25)
    controller = FakeController(clock)
    loop, sup = make_loop(clock, link, controller, startup_timeout_s=1.0)
    result = loop.run(0.2)
    assert sup.state is State.INACTIVE and [e.reason for e in sup.events] == ["activate", "stop"]
    assert sup.events[0].t_s == pytest.approx(0.25)
    assert controller.ts[0] == 0.0
    assert len(controller.ts) == 200 and controller.ts[-1] == pytest.approx(0.199)
    assert result.active_s == pytest.approx(0.2)
    assert "normal" not in {kind for when, kind, _ in link.sent if when < 0.25}   # nothing while INACTIVE
    rec = result.recorder.finish()
    assert len(rec) == 200 and rec["t_s"][1] == pytest.approx(PERIOD)


def test_no_sensors_at_start_faults_after_the_startup_timeout():
    clock = SimClock()
    link = FakeLink(clock, sensors_from=math.inf)
    loop, sup = make_loop(clock, link, startup_timeout_s=0.1, fault_hold_s=0.01)
    loop.run(1.0)
    assert sup.fault_reason is FaultReason.SENSOR_TIMEOUT and "start-up" in sup.operator_message
    assert sup.fault_t_s == pytest.approx(0.1)
    assert "normal" not in kinds_after(link, 0.0)


def test_a_valve_fault_latched_before_start_is_reset_once_then_the_loop_activates():
    clock = SimClock()
    link = FakeLink(clock)
    link.valve_status = ValveStatusView("fault", "command_timeout", 0, WALL0)
    loop, sup = make_loop(clock, link)
    loop.run(0.05)
    resets = [when for when, kind, _ in link.sent if kind == "fault_reset"]
    assert resets == [pytest.approx(50e-6)]                # right after the first read
    assert sup.events[0].reason == "activate" and sup.state is State.INACTIVE


def test_a_valve_fault_that_does_not_clear_at_start_faults():
    clock = SimClock()
    link = FakeLink(clock)
    link.write_fault_reset = lambda: link.sent.append((clock.now(), "fault_reset", 0.0))  # ignored
    link.valve_status = ValveStatusView("fault", "overpressure", 0, WALL0)
    loop, sup = make_loop(clock, link, startup_timeout_s=0.3, heartbeat_period_s=0.1)
    loop.run(0.5)
    assert sup.fault_reason is FaultReason.VALVE_FAULT
    assert len([k for _, k, _ in link.sent if k == "fault_reset"]) == 3   # one per 100 ms


def test_heartbeat_every_100_ms_with_the_supervisor_state():
    clock = SimClock()
    link = FakeLink(clock, sensors_until=0.3)
    loop, _sup = make_loop(clock, link)
    loop.run(0.5)
    times = [t for t, _ in link.heartbeats]
    states = [s for _, s in link.heartbeats]
    assert np.diff(times[:-1]) == pytest.approx(0.1, abs=2 * PERIOD)
    assert states[0] == "active" and "fault" in states
    assert states[-1] == "stopping"


def test_stop_event_ends_the_run_and_disables_the_valve():
    clock = SimClock()
    stop = threading.Event()

    def script(link, now):
        if now >= 0.05:
            stop.set()

    link = FakeLink(clock, script=script)
    loop, sup = make_loop(clock, link)
    loop.run(10.0, stop_event=stop)
    assert clock.t < 0.06
    assert sup.state is State.INACTIVE and sup.operator_message == "inactive: stopped"
    assert link.sent[-1][1] == "safe" and link.heartbeats[-1][1] == "stopping"


# ------------------------------------------------------------------------------ timing


def test_a_slow_cycle_counts_an_overrun_and_skips_missed_periods_without_a_burst():
    clock = SimClock()
    slow_at = 0.1

    def script(link, now):
        if slow_at <= now < slow_at + PERIOD / 2:
            clock.advance(2.5 * PERIOD)

    link = FakeLink(clock, script=script)
    loop, _ = make_loop(clock, link)
    result = loop.run(0.2)
    stats = result.stats
    assert stats.overruns == 1
    # the cycle of 100 ms ended at 102.62 ms: the 101 ms deadline is skipped, 102 ms runs late
    assert stats.skipped_periods == 1
    assert stats.deadline_misses == 2 and stats.miss_rate == pytest.approx(2 / 200)
    # the stall is the late wake-up before the skip (1.6 periods), not what jitter keeps of it
    assert stats.longest_late_s == pytest.approx(1.62 * PERIOD, abs=0.05 * PERIOD)
    assert max(stats.jitter_s) < PERIOD
    starts = np.asarray(link.reads)
    # never two cycles in one period: no burst to catch up
    slots = np.floor(starts / PERIOD + 1e-9)
    assert len(set(slots)) == len(slots)
    after = starts[starts > slow_at + PERIOD / 2]
    assert after[0] == pytest.approx(slow_at + 2.5 * PERIOD + 50e-6 + 40e-6 + 30e-6, abs=1e-9)
    assert after[1] == pytest.approx(0.103)                # back on the grid
    assert max(stats.jitter_s) == pytest.approx(0.62 * PERIOD, abs=1e-9)
    assert stats.cycles == 200 - 1


def test_timing_statistics_and_latency():
    clock = SimClock()
    link = FakeLink(clock)
    loop, _ = make_loop(clock, link)
    result = loop.run(0.1)
    s = result.stats.summary()
    assert s["cycles"] == 100 and s["deadline_misses"] == 0 and s["deadline_miss_rate"] == 0.0
    assert s["jitter_max_s"] == 0.0                          # simulated sleeps are exact
    assert s["compute_p50_s"] == pytest.approx(120e-6)        # read 50 + step 40 + write 30 us
    assert s["compute_p50_frac"] == pytest.approx(0.12)
    # encoder frame sampled at the period start, command sent 120 us later
    assert s["latency_p50_s"] == pytest.approx(120e-6, abs=1e-6)
    # the whole work of a period: compute, then recording, then housekeeping (free here)
    assert s["work_p50_s"] == pytest.approx(120e-6) and s["record_max_s"] == 0.0
    assert len(result.stats.work_s) == 100 and len(result.stats.record_s) == 100
    text = format_timing(s)
    assert "deadline misses 0" in text and "p99" in text


def test_frames_queued_before_the_loop_are_taken_before_its_first_period():
    clock = SimClock()
    link = FakeLink(clock)
    taken = []
    link.discard_backlog = lambda: taken.append((clock.now(), len(link.reads))) or 0
    loop, _ = make_loop(clock, link)
    loop.run(0.01)
    assert taken == [(0.0, 0)]                              # once, before the first read


def test_telemetry_gate_keeps_telemetry_to_the_periods_it_allows():
    clock = SimClock()
    link = FakeLink(clock)
    link.stats = lambda: {"frames_received": 1}
    pushed = []

    class Sink:
        def push(self, sample, command, signals, timing=None, can=None, tick=None, law_input=None,
                 supervision=None):
            pushed.append((tick, can is not None))

    loop, _ = make_loop(clock, link, telemetry=Sink(), telemetry_gate=lambda k: k % 2 == 0)
    loop.run(0.2)
    assert pushed and all(tick % 2 == 0 for tick, _ in pushed)
    assert len(pushed) == 100 and any(can for _, can in pushed)   # CAN counters every 100 ms


def test_deterministic():
    def run():
        clock = SimClock()
        link = FakeLink(clock, sensors_until=0.15)
        loop, _sup = make_loop(clock, link)
        result = loop.run(0.2)
        return link.sent, result.stats.summary(), result.recorder.finish().data

    a, b = run(), run()
    assert a[0] == b[0]
    assert a[1] == b[1]
    np.testing.assert_array_equal(a[2], b[2])


def test_gc_is_paused_in_the_loop_and_restored():
    assert gc.isenabled()
    seen = []
    clock = SimClock()
    link = FakeLink(clock, script=lambda link, now: seen.append(gc.isenabled()))
    loop, _ = make_loop(clock, link)
    loop.run(0.01)
    assert seen and not any(seen)
    assert gc.isenabled()
    with gc_paused(False):
        assert gc.isenabled()


def test_miss_rate_of_an_empty_run_is_nan():
    assert math.isnan(TimingStats(period_s=PERIOD).miss_rate)


def test_loop_clock_sleeps_until_the_deadline():
    clock = LoopClock(spin_s=200e-6)
    deadline = clock.now() + 0.002
    clock.sleep_until(deadline)
    assert clock.now() >= deadline


# ------------------------------------------------------------------------------ lockstep


class InProcessLockstepLink(InProcessLink):
    """The offline link with the CAN lockstep link's extra methods."""

    def __init__(self, *args, fail_at: int | None = None, **kw):
        super().__init__(*args, **kw)
        self.valve_status = None
        self.fail_at = fail_at
        self.safe = 0
        self.heartbeats = 0

    def read(self):
        if self.fail_at is not None and self._steps >= self.fail_at:
            raise SensorTimeoutError("lockstep: no complete sample set")
        return super().read()

    def write_safe(self):
        self.safe += 1
        return 0.0

    def send_heartbeat(self, node_state, uptime_ms):
        self.heartbeats += 1
        return 0.0

    def flush_log(self):
        return 0

    def drain_for(self, duration_s):
        return 0


def _offline_parts(paper, duration_s, **kw):
    from controller.registry import make_controller
    from controller.trajectory import PaperTrajectory
    from plant_emulator.plant import HydraulicArmPlant
    from plant_emulator.sensors import SensorModel

    scenario = paper.with_valve(1e-5, "backlash")
    case = scenario.case("case1")
    controller = make_controller("ARCBF", scenario, PaperTrajectory(case.trajectory))
    period = scenario.timing.control_period_s
    link = InProcessLockstepLink(HydraulicArmPlant(scenario), SensorModel(scenario.sensors), period,
                                 scenario.timing.plant_substeps, **kw)
    return scenario, case, controller, link, int(round(duration_s / period)) + 1


def test_supervised_lockstep_reproduces_the_offline_run_exactly(paper):
    scenario, case, controller, link, n = _offline_parts(paper, 0.5)
    sup = Supervisor()
    rec = Recorder()
    result = run_lockstep_supervised(controller, link, sup, n, rec)
    offline = run_offline(scenario, case, "ARCBF", 0.5)
    got = rec.finish()
    np.testing.assert_array_equal(got["e_rad"], offline.recording["e_rad"])
    assert {**tracking_metrics(got["t_s"], got["e_rad"]),
            **command_metrics(got["u_v"], scenario.timing.control_period_s,
                              got["spool_position_m"])} == offline.metrics
    assert result.steps == n and not result.stopped and sup.state is State.INACTIVE
    assert link.safe == 1                       # the valve is disabled at the end


def test_supervised_lockstep_sensor_timeout_faults_and_sends_the_safe_command(paper):
    _s, _c, controller, link, n = _offline_parts(paper, 0.5, fail_at=100)
    sup = Supervisor()
    result = run_lockstep_supervised(controller, link, sup, n, Recorder(), fault_hold_s=0.0)
    assert result.state is State.FAULT and sup.fault_reason is FaultReason.SENSOR_TIMEOUT
    assert result.steps == 100 and link.safe >= 1


def test_supervised_lockstep_stop_event(paper):
    _s, _c, controller, link, n = _offline_parts(paper, 0.5)
    stop = threading.Event()
    stop.set()
    result = run_lockstep_supervised(controller, link, Supervisor(), n, Recorder(), stop_event=stop)
    assert result.stopped and result.steps == 1


class FreeRunningLink(FakeLink):
    """Sensor frames on their own clock, at ``phase_s`` past each multiple of the period; a
    read with no frame newer than the last waits for the next one (the synchronous read)."""

    def __init__(self, clock: SimClock, phase_s: float, *, free_running: bool = True, **kw) -> None:
        super().__init__(clock, **kw)
        self.phase_s = phase_s
        self.free_running = free_running
        self.fresh_wait_s = 0.5 * PERIOD
        self.last_wait_s = math.nan
        self.waits: list[float] = []
        self.returned: list[float] = []
        self.ages: list[float] = []
        self._last = -math.inf

    def _newest(self, now: float) -> float:
        return math.floor((now - self.phase_s) / self.sensor_period) * self.sensor_period + self.phase_s

    def read(self) -> SensorSample:
        self.clock.advance(self.read_cost)
        now = self.clock.now()
        newest = self._newest(now)
        wait = 0.0
        if newest <= self._last:                   # nothing new: wait for the next frame
            wait = newest + self.sensor_period - now
            self.clock.advance(wait)
            newest += self.sensor_period
        self.last_wait_s = wait
        self.waits.append(wait)
        self.returned.append(newest)
        self.ages.append(self.clock.now() - newest)
        self._last = newest
        self.encoder_rx_s = WALL0 + newest
        return SensorSample(t_s=newest, measurement=Measurement(0.0, 0.0, 0.0, 5e6, 3e6, 21e6))


@pytest.mark.parametrize("phase", [0.02, 0.5, 0.97])
def test_the_loop_locks_its_phase_just_after_free_running_frames(phase):
    """Wherever the frames fall in the loop's period, the loop moves its deadlines until its
    reads come just after them: every read fresh, a sample at most the margin old (half a
    period at the 0.5 phase without the lock), the waits at most the creep, and it stays
    there. A link whose frames answer the loop is not moved."""
    from hil.loops.realtime import PHASE_CREEP, PHASE_MARGIN

    clock = SimClock()
    link = FreeRunningLink(clock, phase * PERIOD)
    loop, _sup = make_loop(clock, link)
    result = loop.run(0.5)
    settled = link.waits[-200:]
    assert max(settled) <= PHASE_CREEP * PERIOD * 1.0001
    assert max(link.ages[-200:]) <= (PHASE_MARGIN + PHASE_CREEP) * PERIOD
    # a new frame every period, one period apart: none repeated, none skipped
    assert np.allclose(np.diff(link.returned[-200:]), PERIOD, rtol=0, atol=1e-9)
    assert result.stats.overruns == 0 and result.stats.skipped_periods == 0
    answered = FreeRunningLink(SimClock(), phase * PERIOD, free_running=False)
    loop, _sup = make_loop(answered.clock, answered)
    assert loop.run(0.05).stats.phase_shift_s == 0.0
    no_window = FreeRunningLink(SimClock(), phase * PERIOD)     # --sample-wait 0: nothing to lock on
    no_window.fresh_wait_s = 0.0
    loop, _sup = make_loop(no_window.clock, no_window)
    assert loop.run(0.05).stats.phase_shift_s == 0.0
