"""The controller's half of the lockstep handshake with the plant emulator, over CAN.

See :class:`LockstepCanLink`; what both CAN links share is :mod:`hil.can.native.links`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import can

from controller.types import ValveCommand
from hil.can.busconfig import DEAD_PEER_S
from hil.can.native import protocol
from hil.can.native.links import CanLinkBase, LogWriter
from hil.can.native.receiver import Decoded
from hil.can.native.sensor_set import SensorSet
from hil.errors import ProtocolError, SensorTimeoutError, StopRequested
from hil.loops.link import SensorSample


class LockstepCanLink(CanLinkBase):
    """Controller side of the lockstep handshake.

    The emulator sends "sample set k" (the sensor set's frames, e.g. ArmEncoder,
    ArmAcceleration, Pressures, measured at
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
        timeout_s: wall time a read may wait for its tick (a dead peer; default
            :data:`~hil.can.busconfig.DEAD_PEER_S`).
        log: python-can writer every frame sent and received goes to.
        startup_timeout_s: wall time the first read may wait (the emulator may start later).
        start_tick: the first tick expected.
        stop_event: when set during a wait, :meth:`read` raises :class:`StopRequested`.
        wait_slice_s: a blocked read wakes this often to check ``stop_event``.
        sensor_set: the frames of a sample set (the scenario's; the paper's by default).
    """

    def __init__(self, bus: can.BusABC, period_s: float, timeout_s: float = DEAD_PEER_S, *,
                 log: LogWriter | None = None, startup_timeout_s: float = 10.0,
                 start_tick: int = 0, stop_event: threading.Event | None = None,
                 wait_slice_s: float = 0.05, clock: Callable[[], float] = time.time,
                 monotonic: Callable[[], float] = time.monotonic,
                 sensor_set: SensorSet | None = None) -> None:
        super().__init__(bus, log=log, clock=clock, sensor_set=sensor_set)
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
        sensor_messages = self._sensor_messages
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
            if name in sensor_messages:
                slots[name] = decoded
                continue
            if name != "LockstepTick":
                continue
            tick = int(decoded["tick"])
            have, slots = slots, {}
            self._set = slots
            if tick == k_mod:
                if len(have) == len(sensor_messages):
                    self._pending = k
                    self.ticks += 1
                    self.wait_s += self._monotonic() - start
                    return SensorSample(t_s=k * self.period_s,
                                        measurement=self.sensor_set.measurement(have),
                                        spool_position_m=self.sensor_set.spool_position_m(have))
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
