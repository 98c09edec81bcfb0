"""What a controller's CAN link shares whatever its protocol: the log queue, receiving, closing.

The frames a link receives and sends are queued, not written, in the period: the loop
writes them to the CAN log with :meth:`QueuedLogLink.flush_log` after the period's command
went out, so a log's disk write never sits between a sample and its command. ``close``
flushes what is queued and refuses further sends; the bus and the log writer belong to the
caller. The native links (:class:`hil.can.native.links.CanLinkBase`) and the CANopen links
(:class:`hil.can.canopen.links.CanopenLinkBase`) build on it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

import can

from hil.can.busconfig import TRANSPORT_ERRORS
from hil.errors import TransportError

#: What a bus may raise when its transport fails (ValueError: python-can's complaint about
#: a bus that was shut down under it).
BUS_ERRORS = TRANSPORT_ERRORS + (ValueError,)


class LogWriter(Protocol):
    """What a CAN log needs: python-can's writers (``can.Logger(path)``) are listeners."""

    def on_message_received(self, msg: can.Message) -> None: ...


class QueuedLogLink:
    """The log queue, counted receiving and the life cycle of a controller's CAN link.

    A subclass calls :meth:`_start_log_queue` in its ``__init__`` and may override
    :meth:`_before_close` (e.g. to stop a heartbeat, so that its last frame is logged).
    """

    max_frames_per_poll = 512
    max_log_queue = 8192

    def _start_log_queue(self, bus: can.BusABC, log: LogWriter | None) -> None:
        self.bus = bus
        self.log = log
        self.frames_received = 0
        self._pending_log: list[can.Message] = []
        self._closed = False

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

    def _recv(self, timeout: float) -> can.Message | None:
        """One frame from the bus (None after ``timeout``), counted and queued for the log.

        Raises:
            TransportError: the bus failed.
        """
        try:
            msg = self.bus.recv(timeout=timeout)
        except BUS_ERRORS as exc:
            raise TransportError(f"receiving from the CAN bus failed: {exc}") from exc
        if msg is not None:
            self.frames_received += 1
            if self.log is not None:
                self._pending_log.append(msg)
        return msg

    def _take_until(self, done: Callable[[], bool], take: Callable[[can.Message], None],
                    window_s: float, monotonic: Callable[[], float]) -> float:
        """Frames received and given to ``take`` until ``done()``, for at most ``window_s``
        (the real-time links' synchronous read); the time it took, NaN if the window passed.

        Raises:
            TransportError: the bus failed; whatever ``take`` raises.
        """
        start = monotonic()
        deadline = start + window_s
        while not done():
            remaining = deadline - monotonic()
            if remaining <= 0.0:
                return math.nan
            msg = self._recv(remaining)
            if msg is not None:
                take(msg)
        return monotonic() - start

    def _before_close(self) -> None:
        """What a link does first when it closes (nothing here)."""

    def close(self) -> None:
        """Flush the log queue and refuse further sends. Safe to call twice.

        The bus and the log writer belong to the caller, who closes them.
        """
        if self._closed:
            return
        self._before_close()
        self._closed = True
        self.flush_log()

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
