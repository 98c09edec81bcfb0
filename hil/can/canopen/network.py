"""python-canopen's :class:`canopen.Network` with every frame it sends logged and counted.

Both ends use it: the controller's master (SDO requests, NMT, SYNC, its heartbeat, the
valve's receive PDO) and the emulated devices (SDO responses, boot-up, heartbeats, EMCY,
transmit PDOs), so a run's CAN log holds what went out as well as what came in. Nobody
calls :meth:`canopen.Network.connect`: the caller owns the bus, and which thread receives
(a python-can Notifier during bring-up, the loop while it runs) is the caller's choice.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable

import can
import canopen

from hil.can.busconfig import TRANSPORT_ERRORS, send_retrying
from hil.errors import TransportError


class LockedLog:
    """A python-can writer behind a lock (the Notifier thread and the loop both write to it).

    :meth:`ordered` is the lock itself: a frame sent and logged under it is in the log before
    any answer the Notifier thread received meanwhile (an emulated device answers within the
    send call; the answer was once logged before the NMT command it answered).
    """

    def __init__(self, writer) -> None:
        self.writer = writer
        self._lock = threading.RLock()

    def on_message_received(self, msg: can.Message) -> None:
        if self.writer is None:
            return
        with self._lock:
            self.writer.on_message_received(msg)

    def ordered(self) -> threading.RLock:
        return self._lock

    __call__ = on_message_received


class LoggedNetwork(canopen.Network):
    """A :class:`canopen.Network` on ``bus`` whose sends go to ``log`` and are counted.

    A failed send raises :class:`~hil.errors.TransportError` (python-canopen lets
    python-can's error through).
    """

    def __init__(self, bus: can.BusABC, log=None, *, clock: Callable[[], float] = time.time) -> None:
        super().__init__(bus)
        self.log = log
        self.clock = clock
        self.frames_sent = 0
        self.send_retries = 0
        self.last_send_s = float("nan")

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        msg = can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=can_id > 0x7FF,
                          is_remote_frame=remote, is_rx=False)
        self.send(msg)

    def send(self, msg: can.Message) -> float:
        """Send one frame now (stamped with ``clock``), log and count it; return the send time."""
        log = self.log
        ordered = log.ordered() if hasattr(log, "ordered") else contextlib.nullcontext()
        with ordered:                      # logged before any answer to it (LockedLog.ordered)
            now = self.clock()
            msg.timestamp = now
            msg.is_rx = False
            with self.send_lock:
                try:
                    self.send_retries += send_retrying(self.bus, msg)
                except TRANSPORT_ERRORS + (ValueError,) as exc:
                    raise TransportError(f"sending {msg.arbitration_id:#x} on the CAN bus failed: {exc}") from exc
                self.frames_sent += 1
                self.last_send_s = now
            if log is not None:
                log.on_message_received(msg)
        return now
