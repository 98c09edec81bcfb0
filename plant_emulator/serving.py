"""The life cycle of an emulator node that serves a bus in one thread: run, stop, close.

Both emulator nodes (the native protocol's :class:`~plant_emulator.node.EmulatorNode` and
the CANopen rig's :class:`~plant_emulator.rig.RigEmulatorNode`) serve the bus the same
way: :meth:`ServedNode.run` loops over the node's ``step_once`` until a stop event is set,
:meth:`ServedNode.close` is called or plant time reaches a duration; ``close`` (from any
thread, twice if need be) stops the loop, waits for its pass to end, then lets the node
release what it holds (its last heartbeat, its log). The bus belongs to the caller.

In real time the heap is collected and frozen before the node starts (``gc.collect();
gc.freeze()``, unfrozen after the run): a full collection walks every object the process
holds (numba, scipy, cantools, canopen: 126 000 tracked objects, 70 ms a collection on an
idle host here), and the emulator's frames allocate enough to set one off every few
seconds: a stall of the emulated rig's sensor frames of tens of milliseconds (a 30-minute
soak faulted on a 128 ms one). Frozen objects are never scanned again; what the run
allocates is still collected (0.003 ms a collection after the freeze). The collection comes
before the node's first frames: a controller that goes active on them saw the collection
as a 54-68 ms gap in its sensors and FAULTed on its 50 ms sensor timeout (``hil bench-hil``,
native, in most runs).
"""

from __future__ import annotations

import gc
import threading
from collections.abc import Callable
from typing import Any


#: The most waiting frames a node's valve watchdog reads before it judges (the frames queued
#: during a stall of the node's own process; a babbling node cannot keep it reading).
MAX_WAITING_FRAMES = 4096


class ServedNode:
    """``run`` and ``close`` over a node's ``start``, ``step_once``, ``_finished`` and ``_release``."""

    #: The longest single wait of ``run``'s passes: a stop is noticed within about that.
    max_wait_s = 0.02

    def _init_serving(self) -> None:
        self._closed = False
        self._stop = threading.Event()
        self._running = threading.Lock()

    # what a node provides
    def start(self) -> None:
        raise NotImplementedError

    def step_once(self, timeout_s: float) -> bool:
        raise NotImplementedError

    def _finished(self, duration_s: float) -> bool:
        """Whether plant time has reached ``duration_s``."""
        raise NotImplementedError

    def _release(self) -> None:
        """What the node lets go at close (under the run lock, once)."""

    @property
    def stats(self) -> dict[str, Any]:
        raise NotImplementedError

    def _recv(self, timeout_s: float) -> Any:
        """One frame from the node's bus (None after ``timeout_s``); TransportError if it failed."""
        raise NotImplementedError

    def _take_waiting_frames(self, handle: Callable[[Any], None], overdue: Callable[[], bool]) -> None:
        """Hand the frames already waiting to ``handle`` while ``overdue()`` (the valve's
        watchdog would trip: no command among them yet), before the watchdog judges: after a
        stall of this process the commands sent meanwhile are queued behind other frames, and a
        valve's watchdog counts a command the moment it is on the wire (a soak faulted so: the
        emulator stalled 108 ms, the controller's commands were 66 ms apart at most).

        It stops at that command, not at an empty queue: on a busy host frames can come (SYNC
        at 1 kHz) faster than the node takes them, the queue does not empty, and for as long
        as this read went on the node sent no heartbeat and held its plant (1165-1733 frames,
        0.9-4.2 s, in the CANopen heartbeat-loss test beside four busy processes: another
        node's heartbeat went missing for the controller first). The frames behind the
        command are taken one a pass as usual. At most :data:`MAX_WAITING_FRAMES`: a babbling
        node cannot keep it here."""
        for _ in range(MAX_WAITING_FRAMES):
            if not overdue():
                return
            msg = self._recv(0.0)
            if msg is None:
                return
            handle(msg)

    # the life cycle
    def run(self, stop_event: threading.Event | None = None, *, duration_s: float | None = None,
            max_wait_s: float | None = None) -> dict[str, Any]:
        """Serve the bus until ``stop_event`` is set, :meth:`close` is called, or plant time
        reaches ``duration_s``.

        Args:
            stop_event: set it (from a signal handler or another thread) to stop.
            duration_s: stop once this much plant time has passed (None: never).
            max_wait_s: longest single wait (default :attr:`max_wait_s`).

        Returns:
            :attr:`stats` at the end.

        Raises:
            TransportError: the bus failed.
        """
        stop = stop_event if stop_event is not None else threading.Event()
        wait = self.max_wait_s if max_wait_s is None else max_wait_s
        with self._running:
            if self._closed:
                return self.stats
            frozen = getattr(self, "mode", None) == "realtime"
            if frozen:                    # before the first frames: a peer that starts on
                gc.collect()              # them must not see the collection's 50-70 ms
                gc.freeze()               # as a gap in its sensors
            self.start()
            if frozen:
                gc.freeze()               # what start made too (no collection: instant)
            try:
                while not (stop.is_set() or self._stop.is_set()):
                    if duration_s is not None and self._finished(duration_s):
                        break
                    self.step_once(wait)
            finally:
                if frozen:
                    gc.unfreeze()
        return self.stats

    def close(self) -> None:
        """Stop :meth:`run` and release the node's log (and last heartbeat). Safe to call
        twice and from another thread than :meth:`run`'s; the bus is left open."""
        if self._closed:
            return
        self._stop.set()
        got = self._running.acquire(timeout=5.0)  # let run() finish its pass
        try:
            if self._closed:
                return
            self._closed = True
            self._release()
        finally:
            if got:
                self._running.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
