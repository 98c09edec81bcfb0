"""CAN implementations of the :class:`~hil.link.PlantLink` seam (the controller's side).

Two links, one per emulator mode, over any ``can.BusABC`` the caller opened:

* :class:`LockstepCanLink`: ``read()`` waits for the LockstepTick of the period it
  expects (with that period's three sensor frames, all valid) and returns the sample at
  plant time ``t = k * period``; ``write()`` answers with ValveCommand(tick = k). This is
  the controller half of the lockstep handshake (see the class docstring).
* :class:`RealtimeCanLink`: keeps the freshest valid frame of each sensor message with its
  receive timestamp; ``read()`` returns the freshest sample, or raises
  :class:`~hil.errors.SensorTimeoutError` when any sensor frame is older than the timeout
  (the stale policy: never hand the controller a stale measurement, let the supervisor
  decide). ``write()`` sends the command at once.

How the bus is drained: in the loop's own thread, ``bus.recv(timeout=0)`` until it returns
None (real time), or ``bus.recv(timeout=slice)`` until the awaited tick (lockstep). A
python-can Notifier thread (``drain="notifier"``: the thread only appends to a deque, the
loop still checks every frame) was measured against it with ``hil bench-hil --drain`` at
1 kHz over the two-process hub: it takes ~30 us off the read phase, but its thread competes
for the GIL with the loop, so the write phase grows and the period jitter p99 went from
0.2-0.6 % to 8-38 % of the period, the deadline misses from 0.02-0.45 % to 0.34-0.61 % and
the sensor-to-command latency p99 from 1.1-1.4 ms to 2.9-8.6 ms. Polling is the default.

Every frame received (accepted or rejected) and every frame sent is queued for the CAN log
(a python-can writer such as ``can.Logger("can.blf")``) and written by :meth:`flush_log`,
which the real-time loop calls after the command has gone out (so a BLF container
compression never delays a command) and the lockstep link calls after each write.

Rejected frames are counted by the link's :class:`~hil.protocol.FrameReceiver`
(:attr:`counts`) and never used.

ControllerHeartbeat goes out through :class:`hil.heartbeat.HeartbeatSender`: on python-can's
``socketcan`` bus the kernel's broadcast manager sends it every 100 ms (``send_periodic``;
``send_heartbeat`` then only changes the node state, a ``modify_data``, and those frames are
neither counted in ``frames_sent`` nor logged: they never pass through the link); on other
buses ``send_heartbeat`` sends one frame, on the loop's schedule.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import can

from controller.errors import ArcHilError
from controller.types import ValveCommand
from hil import protocol
from hil.busconfig import TRANSPORT_ERRORS
from hil.errors import ProtocolError, SensorTimeoutError, TransportError
from hil.heartbeat import HeartbeatSender
from hil.link import SensorSample
from hil.protocol import AliveCounter, Decoded, FrameReceiver, ReceiverCounts

#: How RealtimeCanLink takes frames off the bus: ``bus.recv(timeout=0)`` in the loop, or a
#: python-can Notifier thread feeding a deque the loop empties.
DRAIN_MODES = ("poll", "notifier")

#: The three sensor messages a sample is built from (protocol.to_measurement).
SENSOR_MESSAGES = ("ArmEncoder", "ArmAcceleration", "Pressures")
#: Messages whose latest frame in a discarded backlog is still checked: the valve's state
#: (a fault latched before the node started must be seen before it activates).
_STATE_MESSAGES = ("ValveStatus", "EmulatorHeartbeat")

NODE = "CONTROLLER"


#: What a bus may raise when its transport fails (ValueError: python-can's complaint about
#: a bus that was shut down under it).
BUS_ERRORS = TRANSPORT_ERRORS + (ValueError,)


class StopRequested(ArcHilError):
    """A stop was requested (SIGTERM, operator) while the link waited for the plant."""


class LogWriter(Protocol):
    """What a CAN log needs: python-can's writers (``can.Logger(path)``) are listeners."""

    def on_message_received(self, msg: can.Message) -> None: ...


def controller_rx_ids() -> tuple[int, ...]:
    """Identifiers of the messages the DBC lists CONTROLLER as a receiver of."""
    db = protocol.database()
    return tuple(sorted(m.frame_id for m in db.messages if NODE in m.receivers))


def controller_can_filters() -> list[dict]:
    """python-can ``can_filters`` for the controller's receive IDs (standard 11-bit IDs).

    Pass them to the bus constructor (``open_bus(..., can_filters=...)``):
    python-can-remote ignores ``set_filters`` after connecting.
    """
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in controller_rx_ids()]


@dataclass(frozen=True, slots=True)
class ValveStatusView:
    """The latest accepted ValveStatus."""

    state: str
    """DBC label: disabled, active or fault."""
    fault_code: str
    """DBC label: none, command_timeout, overpressure, ..."""
    last_command_tick: int
    rx_s: float
    """Receive timestamp (the bus's, time.time() domain)."""

    @property
    def is_fault(self) -> bool:
        return self.state == "fault"


class _CanLinkBase:
    """What both links share: sending, receiving, counting, logging, closing."""

    max_frames_per_poll = 512
    max_log_queue = 8192

    def __init__(self, bus: can.BusABC, *, log: LogWriter | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        self.bus = bus
        self.log = log
        self.clock = clock
        self.receiver = FrameReceiver(node=NODE)
        self.valve_status: ValveStatusView | None = None
        self.emulator_heartbeat: Decoded | None = None
        self.frames_received = 0
        self.frames_sent = 0
        self.last_send_s = math.nan
        """Wall time (``clock``) the last frame was sent."""
        self._pending_log: list[can.Message] = []
        self._command_counter = AliveCounter()
        self._heartbeat = HeartbeatSender(bus, NODE, node_state="init", send=self._send)
        self._closed = False

    # ---------------------------------------------------------------- counts and log

    @property
    def counts(self) -> ReceiverCounts:
        """Accepted and rejected frames (by message and reason) of this link's receiver."""
        return self.receiver.counts

    def flush_log(self) -> int:
        """Write the frames queued since the last flush to the log; return how many."""
        pending = self._pending_log
        if not pending:
            return 0
        self._pending_log = []
        if self.log is not None:
            write = self.log.on_message_received
            for msg in pending:
                write(msg)
        return len(pending)

    # ---------------------------------------------------------------- bus access

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            msg = self.bus.recv(timeout=timeout)
        except BUS_ERRORS as exc:
            raise TransportError(f"receiving from the CAN bus failed: {exc}") from exc
        if msg is not None:
            self.frames_received += 1
            if self.log is not None:
                self._pending_log.append(msg)
        return msg

    def _send(self, msg: can.Message) -> float:
        if self._closed:
            raise TransportError("the CAN link is closed")
        now = self.clock()
        msg.timestamp = now
        msg.is_rx = False
        try:
            self.bus.send(msg)
        except BUS_ERRORS as exc:
            raise TransportError(f"sending {msg.arbitration_id:#x} on the CAN bus failed: {exc}") from exc
        self.frames_sent += 1
        self.last_send_s = now
        if self.log is not None:
            self._pending_log.append(msg)
        return now

    def _accept(self, msg: can.Message) -> Decoded | None:
        """Check one frame; keep ValveStatus and EmulatorHeartbeat; return it if accepted."""
        decoded = self.receiver.accept(msg)
        if decoded is None:
            return None
        name = decoded.name
        if name == "ValveStatus":
            self.valve_status = ValveStatusView(
                state=decoded.label("state"), fault_code=decoded.label("fault_code"),
                last_command_tick=int(decoded["last_command_tick"]),
                rx_s=self._rx_time(decoded.timestamp_s))
        elif name == "EmulatorHeartbeat":
            self.emulator_heartbeat = decoded
        return decoded

    def _rx_time(self, timestamp_s: float) -> float:
        """The bus's receive timestamp if plausible (time.time() domain), else now."""
        now = self.clock()
        if now - 10.0 < timestamp_s <= now + 0.01:
            return timestamp_s
        return now

    def _on_accepted(self, decoded: Decoded) -> None:
        """Hook for a subclass: an accepted frame (after ValveStatus/heartbeat handling)."""

    def poll(self) -> int:
        """Drain the bus without blocking (``recv(timeout=0)`` until empty, at most
        ``max_frames_per_poll`` frames); check, count and log each. Returns the frames taken."""
        n = 0
        while n < self.max_frames_per_poll:
            msg = self._recv(0.0)
            if msg is None:
                break
            n += 1
            decoded = self._accept(msg)
            if decoded is not None:
                self._on_accepted(decoded)
        if len(self._pending_log) > self.max_log_queue:
            self.flush_log()
        return n

    def drain_for(self, duration_s: float, monotonic: Callable[[], float] = time.monotonic) -> int:
        """Receive, check, count and log frames for ``duration_s`` of wall time."""
        end = monotonic() + duration_s
        n = 0
        while (remaining := end - monotonic()) > 0.0:
            msg = self._recv(remaining)
            if msg is None:
                continue
            n += 1
            decoded = self._accept(msg)
            if decoded is not None:
                self._on_accepted(decoded)
        return n

    # ---------------------------------------------------------------- commands

    def _command_tick(self) -> int:
        raise NotImplementedError

    def write_safe(self) -> float:
        """Send the safe command: 0 V, enable off, mode safe_stop. Returns the send time."""
        return self._send(protocol.encode_valve_command(
            0.0, False, "safe_stop", self._command_tick(), self._command_counter.next()))

    def write_fault_reset(self) -> float:
        """Send ValveCommand(mode = fault_reset, 0 V, enable off): clears a latched valve fault."""
        return self._send(protocol.encode_valve_command(
            0.0, False, "fault_reset", self._command_tick(), self._command_counter.next()))

    def send_heartbeat(self, node_state: str, uptime_ms: int) -> float:
        """ControllerHeartbeat with the supervisor's ``node_state`` (DBC label).

        Software: one frame now. Kernel (socketcan): the broadcast manager's cycle, started
        by the first call; a changed state replaces its frames (with ``uptime_ms``).
        Returns the send time (``clock``), or the time of the call on the kernel path.
        """
        if self._closed:
            raise TransportError("the CAN link is closed")
        if self._heartbeat.beat(node_state, uptime_ms=int(uptime_ms)):
            return self.last_send_s
        return self.clock()

    @property
    def heartbeat_mode(self) -> str:
        """``"kernel"`` (socketcan's broadcast manager) or ``"software"``."""
        return self._heartbeat.mode

    # ---------------------------------------------------------------- life cycle

    def close(self) -> None:
        """Flush the log queue and refuse further sends. Safe to call twice.

        The bus and the log writer belong to the caller, who closes them.
        """
        if self._closed:
            return
        self._heartbeat.stop()      # kernel: lets the last state (e.g. "stopping") go out first
        self._closed = True
        self.flush_log()

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stats(self) -> dict[str, object]:
        """Frame counts for metrics.json."""
        counts = self.counts
        return {
            "frames_received": self.frames_received,
            "frames_sent": self.frames_sent,
            "accepted": dict(counts.accepted),
            "rejected_by_reason": {str(k): v for k, v in counts.by_reason().items()},
            "rejected_by_message": {name: {str(r): n for r, n in per.items() if n}
                                    for name, per in counts.rejected.items()
                                    if any(per.values())},
            "unknown_ids": {f"{k:#x}": v for k, v in counts.unknown_ids.items()},
            "total_rejected": counts.total_rejected,
            "heartbeat": self._heartbeat.mode,
        }


class LockstepCanLink(_CanLinkBase):
    """Controller side of the lockstep handshake.

    The emulator sends "sample set k" (ArmEncoder, ArmAcceleration, Pressures measured at
    ``t_k = k * period``) then LockstepTick(k), and waits for ValveCommand(tick = k mod
    2**16) before it advances one period. It re-sends set k every ~50 ms wall while it
    waits. This link:

    * :meth:`read` returns set k once LockstepTick(k) arrives after the three sensor frames
      of that set, all accepted. A set with a missing or rejected frame is dropped
      (:attr:`incomplete_sets`) and the re-send awaited. Sensor frames are collected per
      set: every LockstepTick starts a new set.
    * A LockstepTick older than the awaited one is ignored (:attr:`stale_ticks`), except
      the tick last answered: its command is sent again (new alive counter, same values;
      no second controller step) (:attr:`resends`).
    * A LockstepTick ahead of the awaited one means the two sides lost step:
      :class:`~hil.errors.ProtocolError`.
    * Nothing usable for ``timeout_s`` (``startup_timeout_s`` before the first sample):
      :class:`~hil.errors.SensorTimeoutError`.

    Args:
        bus: an open bus; the caller shuts it down.
        period_s: plant period; the sample of tick k is at ``t_s = k * period_s``.
        timeout_s: wall time a read may wait for its tick.
        log: python-can writer every frame sent and received goes to.
        startup_timeout_s: wall time the first read may wait (the emulator may start later).
        start_tick: the first tick expected.
        stop_event: when set during a wait, :meth:`read` raises :class:`StopRequested`.
        wait_slice_s: a blocked read wakes this often to check ``stop_event``.
    """

    def __init__(self, bus: can.BusABC, period_s: float, timeout_s: float = 0.5, *,
                 log: LogWriter | None = None, startup_timeout_s: float = 10.0,
                 start_tick: int = 0, stop_event: threading.Event | None = None,
                 wait_slice_s: float = 0.05, clock: Callable[[], float] = time.time,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        super().__init__(bus, log=log, clock=clock)
        if not period_s > 0.0 or not timeout_s > 0.0:
            raise ValueError("period_s and timeout_s must be > 0")
        self.period_s = period_s
        self.timeout_s = timeout_s
        self.startup_timeout_s = max(startup_timeout_s, timeout_s)
        self.stop_event = stop_event
        self.wait_slice_s = wait_slice_s
        self._monotonic = monotonic
        self._waiting = start_tick          # tick the next read returns
        self._pending: int | None = None    # tick read and not yet answered
        self._last_answered: int | None = None
        self._last_command: tuple[float, bool, str] | None = None
        self._set: dict[str, Decoded] = {}
        self.resends = 0
        self.stale_ticks = 0
        self.incomplete_sets = 0
        self.ticks = 0
        self.wait_s = 0.0
        """Wall time spent inside read() waiting for ticks."""

    @property
    def waiting_tick(self) -> int:
        """The tick the next :meth:`read` waits for."""
        return self._waiting

    def read(self) -> SensorSample:
        """Wait for LockstepTick(k) with its three valid sensor frames; return sample k.

        Raises:
            SensorTimeoutError: no complete set k within the timeout.
            ProtocolError: the emulator is ahead of the awaited tick (lost step).
            StopRequested: ``stop_event`` was set while waiting.
            TransportError: the bus failed.
        """
        if self._pending is not None:
            raise ProtocolError(f"lockstep: tick {self._pending} was read and not answered")
        k = self._waiting
        k_mod = k % protocol.LOCKSTEP_TICK_MODULUS
        last_mod = (None if self._last_answered is None
                    else self._last_answered % protocol.LOCKSTEP_TICK_MODULUS)
        timeout = self.startup_timeout_s if self._last_answered is None else self.timeout_s
        start = self._monotonic()
        deadline = start + timeout
        stop = self.stop_event
        slots = self._set
        while True:
            remaining = deadline - self._monotonic()
            if remaining <= 0.0:
                self.wait_s += self._monotonic() - start
                raise SensorTimeoutError(
                    f"lockstep: no complete sample set for tick {k} within {timeout:g} s "
                    f"(have {sorted(slots) or 'no sensor frames'})")
            if stop is not None and stop.is_set():
                raise StopRequested(f"stop requested while waiting for tick {k}")
            msg = self._recv(min(remaining, self.wait_slice_s))
            if msg is None:
                continue
            decoded = self._accept(msg)
            if decoded is None:
                rejection = self.receiver.last_rejection
                if rejection is not None and rejection.name in slots:
                    del slots[rejection.name]     # this set's frame was bad: the set is unusable
                continue
            name = decoded.name
            if name in SENSOR_MESSAGES:
                slots[name] = decoded
                continue
            if name != "LockstepTick":
                continue
            tick = int(decoded["tick"])
            have, slots = slots, {}
            self._set = slots
            if tick == k_mod:
                if len(have) == len(SENSOR_MESSAGES):
                    self._pending = k
                    self.ticks += 1
                    self.wait_s += self._monotonic() - start
                    measurement = protocol.to_measurement(
                        have["ArmEncoder"], have["ArmAcceleration"], have["Pressures"])
                    return SensorSample(t_s=k * self.period_s, measurement=measurement)
                self.incomplete_sets += 1
            elif tick == last_mod:
                self._resend_last()
            elif (tick - k_mod) % protocol.LOCKSTEP_TICK_MODULUS > protocol.LOCKSTEP_TICK_MODULUS // 2:
                self.stale_ticks += 1
            else:
                raise ProtocolError(f"lockstep desync: the emulator sent tick {tick} while the "
                                    f"controller waits for tick {k_mod}")

    def write(self, command: ValveCommand) -> None:
        """Answer the tick just read with ValveCommand(enable, normal, u_v, tick = k).

        Raises:
            ProtocolError: no tick is waiting for an answer, or the command does not encode.
            TransportError: the bus failed.
        """
        k = self._pending
        if k is None:
            raise ProtocolError("lockstep: write() without a read() of a new tick")
        self._send_command(command.u_v, True, "normal", k)
        self._pending = None
        self._last_answered = k
        self._waiting = k + 1
        self.flush_log()

    def _send_command(self, u_v: float, enable: bool, mode: str, tick: int) -> float:
        self._last_command = (u_v, enable, mode)
        return self._send(protocol.encode_valve_command(
            u_v, enable, mode, tick, self._command_counter.next()))

    def _resend_last(self) -> None:
        if self._last_command is None or self._last_answered is None:
            return
        u_v, enable, mode = self._last_command
        self._send(protocol.encode_valve_command(
            u_v, enable, mode, self._last_answered, self._command_counter.next()))
        self.resends += 1

    def _command_tick(self) -> int:
        # the tick the emulator waits for: the one read and not answered, else the next one
        return self._waiting

    def stats(self) -> dict[str, object]:
        d = super().stats()
        d.update(ticks=self.ticks, resends=self.resends, stale_ticks=self.stale_ticks,
                 incomplete_sets=self.incomplete_sets, wait_s=self.wait_s)
        return d


class RealtimeCanLink(_CanLinkBase):
    """Freshest valid sample of each sensor message, against the wall clock.

    :meth:`poll` drains the bus without blocking (``bus.recv(timeout=0)`` until empty, at
    most ``max_frames_per_poll``); each accepted sensor frame replaces the one held, with
    its receive timestamp (the bus's ``msg.timestamp``, time.time() domain, which is when
    the frame reached this machine's bus; the local clock if the bus gives none).

    Stale policy: :meth:`read` raises :class:`~hil.errors.SensorTimeoutError` if any of
    the three sensor messages has never been received or its freshest frame is older than
    ``sensor_timeout_s``; it never returns a stale measurement. Otherwise it returns the
    freshest sample (``t_s`` = receive time of its encoder frame) and records the ages in
    :attr:`ages_s`. A sample whose encoder frame was already returned counts as
    :attr:`repeated_samples` (no new frame arrived within the period).

    Args:
        bus: an open bus; the caller shuts it down.
        sensor_timeout_s: maximum age of each sensor frame.
        log: python-can writer; frames are queued and written by :meth:`flush_log`.
        clock: wall clock of the timestamps (``time.time``).
    """

    def __init__(self, bus: can.BusABC, sensor_timeout_s: float, *, log: LogWriter | None = None,
                 clock: Callable[[], float] = time.time, max_frames_per_poll: int = 512,
                 max_log_queue: int = 8192, drain: str = "poll") -> None:
        super().__init__(bus, log=log, clock=clock)
        if not sensor_timeout_s > 0.0:
            raise ValueError("sensor_timeout_s must be > 0")
        if drain not in DRAIN_MODES:
            raise ValueError(f"drain must be one of {DRAIN_MODES}, got {drain!r}")
        self.drain = drain
        self._inbox: collections.deque[can.Message] | None = None
        self._notifier: can.Notifier | None = None
        if drain == "notifier":
            # A python-can Notifier thread blocks in bus.recv and only appends to a deque
            # (thread-safe); the loop still checks and decodes every frame in poll().
            self._inbox = collections.deque()
            self._notifier = can.Notifier(bus, [self._inbox.append], timeout=0.05)
        self.sensor_timeout_s = sensor_timeout_s
        self.max_frames_per_poll = max_frames_per_poll
        self.max_log_queue = max_log_queue
        self._latest: dict[str, Decoded] = {}
        self._rx: dict[str, float] = {}
        self.ages_s: dict[str, float] = {}
        self.encoder_rx_s = math.nan
        self.repeated_samples = 0
        self.samples = 0
        self.discarded_at_start = 0
        self._last_encoder_rx = math.nan
        self._tick = 0

    def discard_backlog(self, max_frames: int = 1_000_000) -> int:
        """Take the frames queued before the loop starts without checking them; return how many.

        They are received, counted in ``frames_received`` and :attr:`discarded_at_start`
        and logged (the CAN log keeps every frame), but not decoded: they are older than the
        first period, and checking the thousands that queue while a node starts (its
        telemetry worker takes a second or two) made the first periods 10 ms each. The
        receiver's alive counters are then reset, so the next frame of each message is
        accepted to resynchronise rather than rejected as skipped, and the last ValveStatus
        and EmulatorHeartbeat of the backlog are checked and kept: a valve fault latched
        before the node started is known before the loop activates.

        Raises:
            TransportError: the bus failed.
        """
        state_ids = {protocol.database().get_message_by_name(name).frame_id for name in _STATE_MESSAGES}
        latest: dict[int, can.Message] = {}
        n = 0
        while n < max_frames:
            msg = self._recv(0.0)
            if msg is None:
                break
            n += 1
            if msg.arbitration_id in state_ids and not msg.is_extended_id:
                latest[msg.arbitration_id] = msg
            if len(self._pending_log) > self.max_log_queue:
                self.flush_log()
        self.flush_log()
        self.receiver.reset()
        for msg in latest.values():
            n -= 1                                   # checked after all: not discarded
            decoded = self._accept(msg)
            if decoded is not None:
                self._on_accepted(decoded)
        self.discarded_at_start += n
        return n

    def _on_accepted(self, decoded: Decoded) -> None:
        if decoded.name in SENSOR_MESSAGES:
            self._latest[decoded.name] = decoded
            self._rx[decoded.name] = self._rx_time(decoded.timestamp_s)

    def stale_sensors(self, now: float | None = None) -> dict[str, float]:
        """Sensor messages older than the timeout (or never received: age inf), with ages."""
        now = self.clock() if now is None else now
        stale = {}
        for name in SENSOR_MESSAGES:
            rx = self._rx.get(name)
            age = math.inf if rx is None else now - rx
            if age > self.sensor_timeout_s:
                stale[name] = age
        return stale

    def read(self) -> SensorSample:
        """Drain the bus and return the freshest sample.

        Raises:
            SensorTimeoutError: a sensor frame is older than ``sensor_timeout_s`` or was
                never received (the message names each and its age).
            TransportError: the bus failed.
        """
        self.poll()
        now = self.clock()
        rx = self._rx
        ages = {}
        for name in SENSOR_MESSAGES:
            t = rx.get(name)
            age = math.inf if t is None else now - t
            ages[name] = age
        self.ages_s = ages
        stale = {n: a for n, a in ages.items() if a > self.sensor_timeout_s}
        if stale:
            detail = ", ".join(f"{n} {'never received' if math.isinf(a) else f'{a * 1e3:.1f} ms old'}"
                               for n, a in stale.items())
            raise SensorTimeoutError(f"sensor frames older than {self.sensor_timeout_s * 1e3:g} ms: {detail}")
        latest = self._latest
        enc_rx = rx["ArmEncoder"]
        if enc_rx == self._last_encoder_rx:
            self.repeated_samples += 1
        self._last_encoder_rx = enc_rx
        self.encoder_rx_s = enc_rx
        self.samples += 1
        measurement = protocol.to_measurement(latest["ArmEncoder"], latest["ArmAcceleration"],
                                              latest["Pressures"])
        return SensorSample(t_s=enc_rx, measurement=measurement)

    def write(self, command: ValveCommand) -> None:
        """Send ValveCommand(enable, normal, u_v) now; the tick field counts commands.

        Raises:
            ProtocolError: the command does not encode (e.g. non-finite).
            TransportError: the bus failed.
        """
        self._send(protocol.encode_valve_command(
            command.u_v, True, "normal", self._tick, self._command_counter.next()))
        self._tick += 1

    def _recv(self, timeout: float) -> can.Message | None:
        inbox = self._inbox
        if inbox is None:
            return super()._recv(timeout)
        try:
            msg = inbox.popleft()
        except IndexError:
            if timeout > 0.0:
                time.sleep(min(timeout, 0.001))
            return None
        self.frames_received += 1
        if self.log is not None:
            self._pending_log.append(msg)
        return msg

    def close(self) -> None:
        """Stop the Notifier thread (if any), flush the log queue; safe to call twice."""
        notifier, self._notifier = self._notifier, None
        if notifier is not None:
            notifier.stop(timeout=1.0)
        super().close()

    def _command_tick(self) -> int:
        return self._tick

    def stats(self) -> dict[str, object]:
        d = super().stats()
        d.update(samples=self.samples, repeated_samples=self.repeated_samples,
                 discarded_at_start=self.discarded_at_start)
        return d
