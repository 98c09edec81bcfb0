"""Tests for hil/can/native/lockstep_link.py and realtime_link.py: the lockstep handshake, the
freshest-sample link, bad frames, logs.

Both links run over python-can's ``virtual`` interface in this process; the "emulator"
is the test itself, sending frames from a second bus on the same channel, so every test
is synchronous and deterministic (frames are queued before the link reads them).
"""

from __future__ import annotations

import math
import threading
import time
import uuid

import can
import pytest
from cantools.autosar.end_to_end import apply_profile2_crc

from controller.types import ValveCommand
from hil.can.native import protocol
from hil.can.native.links import (
    SENSOR_MESSAGES,
    controller_can_filters,
    controller_rx_ids,
)
from hil.can.native.lockstep_link import LockstepCanLink
from hil.can.native.protocol import AliveCounter
from hil.can.native.realtime_link import RealtimeCanLink
from hil.can.native.receiver import Decoded, FrameReceiver, RejectReason
from hil.errors import ProtocolError, SensorTimeoutError, StopRequested, TransportError

PERIOD = 0.0005
ENCODER_ID = protocol.database().get_message_by_name("ArmEncoder").frame_id


class ListLog:
    """A log writer that keeps what it is given."""

    def __init__(self) -> None:
        self.messages: list[can.Message] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.messages.append(msg)


class Emulator:
    """The emulator's side of a virtual channel, driven by hand."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.counters = {name: AliveCounter() for name in protocol.message_names()}
        self.receiver = FrameReceiver(node="EMULATOR")

    def sensors(self, q: float = 0.1, dq: float = 0.01, ddq: float = -0.5, p1: float = 5e6,
                p2: float = 3e6, ps: float = 21e6, *, skip: str | None = None) -> None:
        c = self.counters
        frames = {
            "ArmEncoder": lambda: protocol.encode_arm_encoder(q, dq, c["ArmEncoder"].next()),
            "ArmAcceleration": lambda: protocol.encode_arm_acceleration(ddq, c["ArmAcceleration"].next()),
            "Pressures": lambda: protocol.encode_pressures(p1, p2, ps, c["Pressures"].next()),
        }
        for name, make in frames.items():
            if name != skip:
                self.bus.send(make())

    def tick(self, k: int) -> None:
        self.bus.send(protocol.encode_lockstep_tick(k, self.counters["LockstepTick"].next()))

    def sample_set(self, k: int, **values: float) -> None:
        self.sensors(**values)
        self.tick(k)

    def valve_status(self, state: str, fault_code: str = "none") -> None:
        self.bus.send(protocol.encode_valve_status(state, fault_code, 0,
                                                   self.counters["ValveStatus"].next()))

    def commands(self) -> list[Decoded]:
        out = []
        while (msg := self.bus.recv(timeout=0)) is not None:
            decoded = self.receiver.accept(msg)
            assert decoded is not None, self.receiver.last_rejection
            out.append(decoded)
        return out


@pytest.fixture
def buses():
    channel = f"test-canlink-{uuid.uuid4()}"
    emu = can.Bus(interface="virtual", channel=channel)
    ctl = can.Bus(interface="virtual", channel=channel)
    yield Emulator(emu), ctl
    emu.shutdown()
    ctl.shutdown()


def _reencode(name: str, raw_signals: dict[str, int], counter: int) -> can.Message:
    """Range-unchecked raw values, correctly E2E-protected (a well-formed liar)."""
    message = protocol.database().get_message_by_name(name)
    payload = message.encode(dict(raw_signals, crc=0, alive_counter=counter), scaling=False, strict=False)
    payload = apply_profile2_crc(payload, protocol.data_id(name, counter))
    return can.Message(arbitration_id=message.frame_id, is_extended_id=False, data=bytes(payload))


def bad_frame(reason: RejectReason) -> tuple[can.Message, int]:
    """A bad frame (carrying q = 0.5 where it is an encoder frame) sent after a valid encoder
    frame with counter 0, and the encoder counter the next valid frame must have."""
    good = lambda counter: protocol.encode_arm_encoder(0.5, 0.0, counter)
    if reason is RejectReason.ERROR_FRAME:
        return can.Message(is_error_frame=True), 1
    if reason is RejectReason.REMOTE_FRAME:
        return can.Message(arbitration_id=ENCODER_ID, is_extended_id=False, is_remote_frame=True, dlc=7), 1
    if reason is RejectReason.UNKNOWN_ID:
        return can.Message(arbitration_id=0x555, is_extended_id=False, data=bytes(8)), 1
    if reason is RejectReason.WRONG_LENGTH:
        msg = good(1)
        return can.Message(arbitration_id=ENCODER_ID, is_extended_id=False, data=bytes(msg.data)[:6]), 1
    if reason is RejectReason.BAD_CRC:
        data = bytearray(good(1).data)
        data[0] ^= 0xFF
        return can.Message(arbitration_id=ENCODER_ID, is_extended_id=False, data=bytes(data)), 1
    if reason is RejectReason.REPEATED_COUNTER:
        return good(0), 1
    if reason is RejectReason.SKIPPED_COUNTER:
        return good(5), 6
    if reason is RejectReason.OUT_OF_RANGE:
        return _reencode("ArmEncoder", {"angle_rad": -3_200_000, "rate_rad_s": 0}, 1), 2
    raise AssertionError(reason)


# ------------------------------------------------------------------------------ filters


def test_controller_filters_are_the_dbc_receive_ids():
    db = protocol.database()
    expected = {m.frame_id for m in db.messages if "CONTROLLER" in m.receivers}
    assert set(controller_rx_ids()) == expected
    assert {f["can_id"] for f in controller_can_filters()} == expected
    assert all(f["can_mask"] == 0x7FF and f["extended"] is False for f in controller_can_filters())
    assert db.get_message_by_name("ValveCommand").frame_id not in expected


# ------------------------------------------------------------------------------ lockstep


def test_lockstep_read_returns_the_awaited_set_at_k_times_period(buses):
    emu, ctl = buses
    link = LockstepCanLink(ctl, PERIOD, timeout_s=1.0)
    emu.sample_set(0, q=0.1, dq=0.02, ddq=-0.5, p1=5e6, p2=3e6, ps=21e6)
    sample = link.read()
    assert sample.t_s == 0.0 and sample.truth is None
    m = sample.measurement
    assert m.q_rad == pytest.approx(0.1, abs=1e-6) and m.dq_rad_s == pytest.approx(0.02, abs=1e-5)
    assert m.ddq_rad_s2 == pytest.approx(-0.5, abs=1e-5)
    assert (m.p1_pa, m.p2_pa, m.ps_pa) == (5e6, 3e6, 21e6)
    link.write(ValveCommand(u_v=1.234))
    (cmd,) = emu.commands()
    assert cmd.name == "ValveCommand"
    assert cmd["tick"] == 0 and cmd["enable"] == 1 and cmd.label("mode") == "normal"
    assert cmd["command_v"] == pytest.approx(1.234, abs=1e-3)

    emu.sample_set(1, q=0.2)
    sample = link.read()
    assert sample.t_s == 1 * PERIOD and sample.measurement.q_rad == pytest.approx(0.2, abs=1e-6)
    link.write(ValveCommand(u_v=-2.0))
    (cmd,) = emu.commands()
    assert cmd["tick"] == 1
    assert link.ticks == 2 and link.waiting_tick == 2


def test_lockstep_tick_mod_65536_in_the_command(buses):
    emu, ctl = buses
    link = LockstepCanLink(ctl, PERIOD, start_tick=70_000)
    emu.sample_set(70_000)
    assert link.read().t_s == 70_000 * PERIOD
    link.write(ValveCommand(0.0))
    assert emu.commands()[0]["tick"] == 70_000 % 65536


def test_lockstep_republished_set_of_answered_tick_resends_the_command_without_a_step(buses):
    emu, ctl = buses
    link = LockstepCanLink(ctl, PERIOD)
    emu.sample_set(0)
    link.read()
    link.write(ValveCommand(3.3))
    first = emu.commands()
    # the emulator did not get it (or re-sent before it did): set 0 again, then set 1
    emu.sample_set(0, q=0.9)
    emu.sample_set(1, q=0.3)
    sample = link.read()
    assert sample.t_s == PERIOD and sample.measurement.q_rad == pytest.approx(0.3, abs=1e-6)
    resent = emu.commands()
    assert len(resent) == 1 and link.resends == 1
    assert resent[0]["tick"] == 0 and resent[0]["command_v"] == first[0]["command_v"]
    assert resent[0].counter == (first[0].counter + 1) % 16      # a fresh alive counter
    assert link.ticks == 2                                        # set 0 and set 1; the re-send was no read


def test_lockstep_ignores_older_ticks(buses):
    emu, ctl = buses
    link = LockstepCanLink(ctl, PERIOD, start_tick=10)
    for k in (7, 8, 9):
        emu.sample_set(k)
    emu.sample_set(10, q=0.4)
    assert link.read().measurement.q_rad == pytest.approx(0.4, abs=1e-6)
    assert link.stale_ticks == 3 and link.resends == 0
    assert emu.commands() == []


def test_lockstep_tick_ahead_is_a_desync(buses):
    emu, ctl = buses
    link = LockstepCanLink(ctl, PERIOD)
    emu.sample_set(5)
    with pytest.raises(ProtocolError, match="desync"):
        link.read()


def test_lockstep_incomplete_set_waits_for_the_republish(buses):
    emu, ctl = buses
    link = LockstepCanLink(ctl, PERIOD)
    emu.sensors(q=0.6, skip="Pressures")
    emu.tick(0)
    emu.sample_set(0, q=0.7)
    assert link.read().measurement.q_rad == pytest.approx(0.7, abs=1e-6)
    assert link.incomplete_sets == 1


def test_lockstep_timeout_raises_sensor_timeout(buses):
    _emu, ctl = buses
    link = LockstepCanLink(ctl, PERIOD, timeout_s=0.02, startup_timeout_s=0.02)
    with pytest.raises(SensorTimeoutError, match="tick 0"):
        link.read()


def test_lockstep_stop_event_interrupts_the_wait(buses):
    _emu, ctl = buses
    stop = threading.Event()
    stop.set()
    link = LockstepCanLink(ctl, PERIOD, stop_event=stop)
    with pytest.raises(StopRequested):
        link.read()


def test_lockstep_write_needs_a_read_and_read_needs_an_answer(buses):
    emu, ctl = buses
    link = LockstepCanLink(ctl, PERIOD)
    with pytest.raises(ProtocolError):
        link.write(ValveCommand(0.0))
    emu.sample_set(0)
    link.read()
    with pytest.raises(ProtocolError):
        link.read()


@pytest.mark.parametrize("reason", list(RejectReason))
def test_lockstep_bad_frames_are_counted_and_never_used(buses, reason):
    emu, ctl = buses
    link = LockstepCanLink(ctl, PERIOD)
    emu.bus.send(protocol.encode_arm_encoder(0.1, 0.0, 0))
    bad, next_counter = bad_frame(reason)
    emu.bus.send(bad)
    emu.sensors(skip="ArmEncoder")
    emu.tick(0)
    # the republish of set 0, with a valid encoder frame
    emu.bus.send(protocol.encode_arm_encoder(0.2, 0.0, next_counter))
    emu.sensors(skip="ArmEncoder")
    emu.tick(0)
    sample = link.read()
    assert link.counts.by_reason()[reason] == 1
    assert link.counts.total_rejected == 1
    q = sample.measurement.q_rad
    assert q != pytest.approx(0.5, abs=1e-3)                 # the bad frame's value is never used
    if reason in (RejectReason.ERROR_FRAME, RejectReason.REMOTE_FRAME, RejectReason.UNKNOWN_ID):
        assert q == pytest.approx(0.1, abs=1e-6) and link.incomplete_sets == 0
    else:                                                     # that set's encoder frame was bad
        assert q == pytest.approx(0.2, abs=1e-6) and link.incomplete_sets == 1


def test_lockstep_keeps_valve_status(buses):
    emu, ctl = buses
    link = LockstepCanLink(ctl, PERIOD)
    emu.sensors()
    emu.valve_status("fault", "command_timeout")
    emu.tick(0)
    link.read()
    assert link.valve_status is not None and link.valve_status.is_fault
    assert link.valve_status.fault_code == "command_timeout"


# ------------------------------------------------------------------------------ real time


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_realtime_never_received_is_a_timeout(buses):
    _emu, ctl = buses
    link = RealtimeCanLink(ctl, sensor_timeout_s=0.005)
    with pytest.raises(SensorTimeoutError, match="never received"):
        link.read()
    assert set(link.stale_sensors()) == set(SENSOR_MESSAGES)


def test_realtime_freshest_sample_ages_and_timeout():
    channel = f"test-rt-{uuid.uuid4()}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    ctl = can.Bus(interface="virtual", channel=channel)
    try:
        emu = Emulator(emu_bus)
        clock = FakeClock()
        link = RealtimeCanLink(ctl, sensor_timeout_s=0.005, clock=clock)
        emu.sensors(q=0.1)
        emu.sensors(q=0.2)                       # the freshest wins
        link.poll()                              # received at t = 1000.0 (fake clock)
        clock.t += 0.002
        sample = link.read()
        assert sample.measurement.q_rad == pytest.approx(0.2, abs=1e-6)
        assert sample.t_s == 1000.0 == link.encoder_rx_s
        assert all(a == pytest.approx(0.002) for a in link.ages_s.values())
        clock.t += 0.001
        link.read()
        assert link.repeated_samples == 1        # no new encoder frame in between
        emu.sensors(q=0.3, skip="Pressures")     # pressures stop
        clock.t += 0.003                         # pressures now 6 ms old
        with pytest.raises(SensorTimeoutError, match="Pressures 6.0 ms old"):
            link.read()
        assert set(link.stale_sensors()) == {"Pressures"}
    finally:
        emu_bus.shutdown()
        ctl.shutdown()


@pytest.mark.parametrize("reason", list(RejectReason))
def test_realtime_bad_frames_are_counted_and_never_used(buses, reason):
    emu, ctl = buses
    link = RealtimeCanLink(ctl, sensor_timeout_s=1.0)
    emu.bus.send(protocol.encode_arm_encoder(0.1, 0.0, 0))
    emu.sensors(skip="ArmEncoder")
    assert link.read().measurement.q_rad == pytest.approx(0.1, abs=1e-6)
    bad, next_counter = bad_frame(reason)
    emu.bus.send(bad)
    assert link.read().measurement.q_rad == pytest.approx(0.1, abs=1e-6)   # still the good one
    assert link.counts.by_reason()[reason] == 1 and link.counts.total_rejected == 1
    emu.bus.send(protocol.encode_arm_encoder(0.2, 0.0, next_counter))
    assert link.read().measurement.q_rad == pytest.approx(0.2, abs=1e-6)   # the next valid one is


def test_realtime_backlog_before_the_loop_is_logged_not_checked_and_counters_resync(buses):
    emu, ctl = buses
    log = ListLog()
    link = RealtimeCanLink(ctl, sensor_timeout_s=1.0, log=log)
    emu.sensors(q=0.1)
    assert link.read().measurement.q_rad == pytest.approx(0.1, abs=1e-6)
    for _ in range(50):                         # queued while the node was starting
        emu.sensors(q=0.3)
    emu.bus.send(bad_frame(RejectReason.BAD_CRC)[0])
    assert link.discard_backlog() == 151
    assert link.discarded_at_start == 151 == link.stats()["discarded_at_start"]
    assert link.frames_received == 154 and len(log.messages) == 154   # every frame logged
    assert link.counts.total_rejected == 0      # not checked
    emu.sensors(q=0.4)                          # counters 51 on, after 1-50 were not seen
    assert link.read().measurement.q_rad == pytest.approx(0.4, abs=1e-6)
    assert link.counts.total_rejected == 0      # resynchronised, not "skipped counter"
    assert link.discard_backlog() == 0


def test_realtime_backlog_keeps_the_last_valve_status(buses):
    emu, ctl = buses
    link = RealtimeCanLink(ctl, sensor_timeout_s=1.0)
    emu.valve_status("active")
    emu.sensors()
    emu.valve_status("fault", "command_timeout")     # latched before this node started
    emu.sensors()
    assert link.discard_backlog() == 7               # 8 frames, the last ValveStatus checked
    assert link.valve_status is not None and link.valve_status.is_fault
    assert link.valve_status.fault_code == "command_timeout"
    emu.valve_status("fault", "command_timeout")
    link.poll()
    assert link.counts.total_rejected == 0 and link.valve_status.is_fault


def test_realtime_write_safe_and_fault_reset_and_heartbeat(buses):
    emu, ctl = buses
    link = RealtimeCanLink(ctl, sensor_timeout_s=1.0)
    link.write(ValveCommand(2.5))
    link.write(ValveCommand(-1.0))
    link.write_safe()
    link.write_fault_reset()
    link.send_heartbeat("fault", 1234)
    frames = emu.commands()
    assert [f.name for f in frames] == ["ValveCommand"] * 4 + ["ControllerHeartbeat"]
    assert [f["tick"] for f in frames[:2]] == [0, 1]
    assert frames[0]["command_v"] == pytest.approx(2.5) and frames[0]["enable"] == 1
    safe = frames[2]
    assert safe["command_v"] == 0.0 and safe["enable"] == 0 and safe.label("mode") == "safe_stop"
    assert frames[3].label("mode") == "fault_reset" and frames[3]["enable"] == 0
    assert frames[4].label("node_state") == "fault" and frames[4]["uptime_ms"] == 1234
    assert not math.isnan(link.last_send_s)


def test_realtime_valve_status_view(buses):
    emu, ctl = buses
    link = RealtimeCanLink(ctl, sensor_timeout_s=1.0)
    emu.valve_status("active")
    link.poll()
    assert link.valve_status.state == "active" and not link.valve_status.is_fault
    emu.valve_status("fault", "overpressure")
    link.poll()
    assert link.valve_status.is_fault and link.valve_status.fault_code == "overpressure"


def test_realtime_notifier_drain_gives_the_same_sample(buses):
    emu, ctl = buses
    link = RealtimeCanLink(ctl, sensor_timeout_s=1.0, drain="notifier")
    try:
        emu.sensors(q=0.25)
        for _ in range(2000):                     # the Notifier thread hands frames over
            link.poll()
            if not link.stale_sensors():
                break
            threading.Event().wait(0.001)
        assert link.read().measurement.q_rad == pytest.approx(0.25, abs=1e-6)
    finally:
        link.close()
        link.close()


# ------------------------------------------------------------------------------ log and close


def test_every_frame_sent_and_received_is_logged_and_close_is_idempotent(buses):
    emu, ctl = buses
    log = ListLog()
    link = LockstepCanLink(ctl, PERIOD, log=log)
    bad, _ = bad_frame(RejectReason.BAD_CRC)
    emu.bus.send(bad)
    emu.sample_set(0)
    link.read()
    link.write(ValveCommand(1.0))            # write flushes the queue
    link.send_heartbeat("active", 0)
    link.close()
    link.close()
    rx = [m for m in log.messages if m.is_rx]
    tx = [m for m in log.messages if not m.is_rx]
    assert len(rx) == 5                      # bad frame + 3 sensors + tick
    assert [m.arbitration_id for m in tx] == [0x100, 0x701]
    assert all(m.timestamp > 0 for m in tx)
    assert link.frames_received == 5 and link.frames_sent == 2
    with pytest.raises(TransportError):
        link.write_safe()


def test_send_failure_is_a_transport_error():
    class DeadBus(can.BusABC):
        def __init__(self):
            super().__init__(channel="dead")

        def send(self, msg, timeout=None):
            raise can.CanOperationError("bus off")

        def _recv_internal(self, timeout):
            raise can.CanOperationError("bus off")

    bus = DeadBus()
    link = RealtimeCanLink(bus, sensor_timeout_s=1.0)
    with pytest.raises(TransportError, match="bus off"):
        link.write(ValveCommand(0.0))
    with pytest.raises(TransportError, match="bus off"):
        link.read()
    bus.shutdown()


def test_lockstep_safe_command_carries_the_tick_the_emulator_waits_for(buses):
    emu, ctl = buses
    link = LockstepCanLink(ctl, PERIOD)
    emu.sample_set(0)
    link.read()
    link.write(ValveCommand(1.0))
    emu.commands()
    link.write_safe()                        # e.g. at the end of the run: the emulator waits for 1
    (safe,) = emu.commands()
    assert safe["tick"] == 1 and safe["enable"] == 0 and safe.label("mode") == "safe_stop"


def test_realtime_synchronous_read_waits_for_the_next_sample_set(buses):
    """With a window, a read that finds no set newer than the last waits for one (here sent
    3 ms later) instead of repeating the old sample; without a new set it waits the window
    out and hands back the freshest, counted."""
    emu, ctl = buses
    link = RealtimeCanLink(ctl, sensor_timeout_s=1.0, fresh_wait_s=0.05)
    emu.sensors(q=0.1)
    assert link.read().measurement.q_rad == pytest.approx(0.1, abs=1e-6)
    sender = threading.Timer(0.003, lambda: emu.sensors(q=0.2))
    sender.start()
    start = time.perf_counter()
    sample = link.read()
    waited = time.perf_counter() - start
    sender.join()
    assert sample.measurement.q_rad == pytest.approx(0.2, abs=1e-6)
    assert waited < 0.05 and link.repeated_samples == 0
    # an angle alone is not a set: the read waits for the pressures of the same set
    emu.sensors(q=0.3, skip="Pressures")
    later = threading.Timer(0.003, lambda: emu.sensors(q=0.4, skip="ArmEncoder"))
    later.start()
    sample = link.read()
    later.join()
    assert sample.measurement.p1_pa == pytest.approx(5e6, rel=1e-3) and link.fresh_wait_timeouts == 0
    start = time.perf_counter()
    link.read()                                           # nothing comes: the window passes
    assert time.perf_counter() - start >= 0.05
    assert link.repeated_samples == 1 and link.fresh_wait_timeouts == 1
    assert link.stats()["fresh_wait_timeouts"] == 1
    without = RealtimeCanLink(ctl, sensor_timeout_s=1.0)
    with pytest.raises(ValueError):
        RealtimeCanLink(ctl, sensor_timeout_s=1.0, fresh_wait_s=-1.0)
    assert without.fresh_wait_s == 0.0


def test_realtime_sender_gap_is_between_frames_not_between_reads(buses):
    """A loop that stalls reads once after many frames: the emulator did send them, so its
    gap is the frames' (about a period), not the loop's; a pause in the frames is the gap."""
    emu, ctl = buses
    link = RealtimeCanLink(ctl, sensor_timeout_s=1.0)
    emu.sensors(q=0.1)
    link.read()
    for _ in range(40):                         # 40 ms of frames while the loop does not read
        time.sleep(0.001)
        emu.sensors(q=0.1)
    link.read()
    assert link.longest_sender_gap_s < 0.015
    time.sleep(0.05)                            # the emulator stops 50 ms
    emu.sensors(q=0.1)
    link.read()
    assert 0.045 < link.longest_sender_gap_s < 0.5
