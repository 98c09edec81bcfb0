"""The controller's real-time CAN link: the freshest valid sample of each sensor message.

See :class:`RealtimeCanLink`; what both CAN links share is :mod:`hil.can.native.links`.

How the bus is drained: in the loop's own thread, ``bus.recv(timeout=0)`` until it returns
None. A python-can Notifier thread (``drain="notifier"``: the thread only appends to a
deque, the loop still checks every frame) was measured against it with ``hil bench-hil
--drain`` at 1 kHz over the two-process hub: it takes ~30 us off the read phase, but its
thread competes for the GIL with the loop, so the write phase grows and the period jitter
p99 went from 0.2-0.6 % to 8-38 % of the period, the deadline misses from 0.02-0.45 % to
0.34-0.61 % and the sensor-to-command latency p99 from 1.1-1.4 ms to 2.9-8.6 ms. Polling
is the default.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Callable

import can

from controller.types import ValveCommand
from hil.can.native import protocol
from hil.can.native.links import STATE_MESSAGES, CanLinkBase, LogWriter
from hil.can.native.receiver import Decoded
from hil.can.native.sensor_set import SensorSet
from hil.errors import SensorTimeoutError
from hil.loops.link import SensorSample

#: How RealtimeCanLink takes frames off the bus: ``bus.recv(timeout=0)`` in the loop, or a
#: python-can Notifier thread feeding a deque the loop empties.
DRAIN_MODES = ("poll", "notifier")


class RealtimeCanLink(CanLinkBase):
    """Freshest valid sample of each sensor message, against the wall clock.

    :meth:`poll` drains the bus without blocking (``bus.recv(timeout=0)`` until empty, at
    most ``max_frames_per_poll``); each accepted sensor frame replaces the one held, with
    its receive timestamp (the bus's ``msg.timestamp``, time.time() domain, which is when
    the frame reached this machine's bus; the local clock if the bus gives none).

    Synchronous read (``fresh_wait_s > 0``, what the controller node runs): when :meth:`read`
    finds no sample newer than the last one it returned (a frame of every message of the
    sensor set received since), it waits for one, at most ``fresh_wait_s``, so the loop is
    slaved to the sensor's cycle: the emulator's sample set goes out on its own clock, at a
    phase to the loop's deadlines that the two starts set, and a read taken at the deadline
    raced the frames due around it (14-49 % of the periods repeated their sample before).
    A window that passes without a new set hands back the freshest there is (counted in
    :attr:`repeated_samples`, and the wait in :attr:`fresh_wait_timeouts`).

    Stale policy: :meth:`read` raises :class:`~hil.errors.SensorTimeoutError` if any of
    the sensor set's messages has never been received or its freshest frame is older than
    ``sensor_timeout_s``; it never returns a stale measurement. Otherwise it returns the
    freshest sample (``t_s`` = receive time of its angle frame, ArmEncoder or ArmAngle) and
    records the ages in
    :attr:`ages_s`. A sample whose encoder frame was already returned counts as
    :attr:`repeated_samples` (no new frame arrived within the period).

    Args:
        bus: an open bus; the caller shuts it down.
        sensor_timeout_s: maximum age of each sensor frame.
        log: python-can writer; frames are queued and written by :meth:`flush_log`.
        clock: wall clock of the timestamps (``time.time``).
        sensor_set: the frames of a sample (the scenario's; the paper's by default).
        fresh_wait_s: the synchronous read's window [s] (0: the freshest at once).
    """

    def __init__(self, bus: can.BusABC, sensor_timeout_s: float, *, log: LogWriter | None = None,
                 clock: Callable[[], float] = time.time, max_frames_per_poll: int = 512,
                 max_log_queue: int = 8192, drain: str = "poll",
                 sensor_set: SensorSet | None = None, fresh_wait_s: float = 0.0,
                 monotonic: Callable[[], float] = time.perf_counter) -> None:
        super().__init__(bus, log=log, clock=clock, sensor_set=sensor_set)
        if not sensor_timeout_s > 0.0:
            raise ValueError("sensor_timeout_s must be > 0")
        if drain not in DRAIN_MODES:
            raise ValueError(f"drain must be one of {DRAIN_MODES}, got {drain!r}")
        if not fresh_wait_s >= 0.0:
            raise ValueError("fresh_wait_s must be >= 0")
        self.drain = drain
        self.fresh_wait_s = float(fresh_wait_s)
        self._monotonic = monotonic
        self.fresh_wait_timeouts = 0
        self.last_wait_s = math.nan
        """How long the last read waited for its set [s]: 0 found at once, NaN the window
        passed (the loop locks its phase on it)."""
        self.free_running = True
        """The sensor frames come on the emulator's clock, not in answer to the loop."""
        self.longest_sample_age_s = 0.0
        """The oldest angle frame a read met [s] (a sensor timeout's included): a stall as the
        loop saw it, wherever it was."""
        self.longest_sender_gap_s = 0.0
        """The longest time between two consecutive angle frames by their timestamps [s],
        every frame received (a loop that did not read in between changes nothing): the
        emulator not sending (over the hub too, which keeps the emulator's stamps;
        :func:`hil.loops.timing.name_longest_stall`)."""
        self._last_angle_frame_s = math.nan
        self._angle_message = self.sensor_set.angle_message
        self._seq: dict[str, int] = {}
        self._read_seq: dict[str, int] = {}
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
        state_ids = {protocol.database().get_message_by_name(name).frame_id for name in STATE_MESSAGES}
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
        name = decoded.name
        if name in self._sensor_messages:
            self._latest[name] = decoded
            rx = self._rx_time(decoded.timestamp_s)
            if name == self._angle_message:            # every angle frame, read or not
                if rx - self._last_angle_frame_s > self.longest_sender_gap_s:   # False while NaN
                    self.longest_sender_gap_s = rx - self._last_angle_frame_s
                self._last_angle_frame_s = rx
            self._rx[name] = rx
            self._seq[name] = self._seq.get(name, 0) + 1

    def _has_new_set(self) -> bool:
        seq, read = self._seq, self._read_seq
        return all(seq.get(name, 0) != read.get(name, 0) for name in self._sensor_messages)

    def _wait_for_new_set(self) -> float:
        """The synchronous read's wait: frames taken until every sensor message has a new one,
        at most :attr:`fresh_wait_s`; returns the time waited (NaN: the window passed)."""
        waited = self._take_until(self._has_new_set, self._take_frame, self.fresh_wait_s, self._monotonic)
        if waited != waited:
            self.fresh_wait_timeouts += 1
        return waited

    def _take_frame(self, msg: can.Message) -> None:
        decoded = self._accept(msg)
        if decoded is not None:
            self._on_accepted(decoded)

    def stale_sensors(self, now: float | None = None) -> dict[str, float]:
        """Sensor messages older than the timeout (or never received: age inf), with ages."""
        now = self.clock() if now is None else now
        stale = {}
        for name in self._sensor_messages:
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
        if self.fresh_wait_s > 0.0:                # NaN stays without a window: no information
            self.last_wait_s = 0.0 if self._has_new_set() else self._wait_for_new_set()
        self._read_seq = dict(self._seq)
        now = self.clock()
        rx = self._rx
        ages = {}
        for name in self._sensor_messages:
            t = rx.get(name)
            age = math.inf if t is None else now - t
            ages[name] = age
        self.ages_s = ages
        angle_age = ages[self.sensor_set.angle_message]
        if angle_age > self.longest_sample_age_s and not math.isinf(angle_age):
            self.longest_sample_age_s = angle_age
        stale = {n: a for n, a in ages.items() if a > self.sensor_timeout_s}
        if stale:
            detail = ", ".join(f"{n} {'never received' if math.isinf(a) else f'{a * 1e3:.1f} ms old'}"
                               for n, a in stale.items())
            raise SensorTimeoutError(f"sensor frames older than {self.sensor_timeout_s * 1e3:g} ms: {detail}")
        latest = self._latest
        enc_rx = rx[self.sensor_set.angle_message]
        if enc_rx == self._last_encoder_rx:
            self.repeated_samples += 1
        self._last_encoder_rx = enc_rx
        self.encoder_rx_s = enc_rx
        self.samples += 1
        return SensorSample(t_s=enc_rx, measurement=self.sensor_set.measurement(latest),
                            spool_position_m=self.sensor_set.spool_position_m(latest))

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
                 discarded_at_start=self.discarded_at_start, fresh_wait_timeouts=self.fresh_wait_timeouts,
                 longest_sample_age_s=self.longest_sample_age_s, longest_sender_gap_s=self.longest_sender_gap_s)
        return d
