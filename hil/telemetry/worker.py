"""The telemetry worker process: ``python -m hil.telemetry.worker``, started by :class:`~.client.Telemetry`.

It owns the Rerun recording stream and its sinks: every flush interval it takes the rows
the loop wrote to the ring (:mod:`.ring`), reads what the pipe brought (:mod:`.pipe`) and
sends both through the entity writer (:mod:`.entities`). "close", or the pipe's EOF when
the loop's process died, makes it send what is left and close the file. It runs below the
loop for the CPU (nice +10; SCHED_IDLE under a loop without SCHED_FIFO, set by the loop's
node); a run pinned to a core (``--cpu``) keeps it off that core.
"""

from __future__ import annotations

import math
import mmap
import os
import pickle
import signal
import sys
import time
from typing import Any

import numpy as np
import rerun as rr

from hil.telemetry import blueprint as layout
from hil.telemetry.entities import EntityWriter, keyed_groups, seconds_to_ns
from hil.telemetry.geometry import ArmGeometry
from hil.telemetry.pipe import FrameReader
from hil.telemetry.ring import MAX_BATCH_ROWS, RING_HEADER, RING_ROW, RingReader
from hil.telemetry.table import COL_T, COL_TICK, MAX_TIMING_KEYS, N_COLS


class Worker:
    """The worker process's side: the recording stream, its sinks, the entity writer, and
    the reading of the ring and of the pipe."""

    def __init__(self, init: dict[str, Any]) -> None:
        self.rec = rr.RecordingStream(layout.APPLICATION_ID, recording_id=init["recording_id"])
        sinks: list[Any] = []
        if init["rrd_path"] is not None:
            sinks.append(rr.FileSink(init["rrd_path"], write_footer=False))
        sinks.extend(rr.GrpcSink(url) for url in init["urls"])
        if init["serve_port"] is not None:
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=init["serve_port"],
                                           server_memory_limit=init["server_memory_limit"]))
        self.rec.set_sinks(*sinks)
        self.rec.send_blueprint(init["blueprint"])
        self.rec.send_recording_name(init["name"])
        geometry = ArmGeometry(*init["geometry"]) if init["geometry"] is not None else None
        self.writer = EntityWriter(self.rec, geometry=geometry, area_ratio=init["area_ratio"],
                                   spool_gain_m_per_v=init["spool_gain_m_per_v"],
                                    theta_bounds=init["theta_bounds"],
                                    arm_rate_hz=init["arm_rate_hz"],
                                    can_bitrate_bps=init["can_bitrate_bps"])
        self.writer.log_static(init["description"])
        self.every = int(init["every"])
        self.interval_s = float(init["flush_interval_s"])
        rows = int(init["ring_rows"])
        fd = int(init["ring_fd"])
        try:
            self.ring = RingReader(mmap.mmap(fd, RING_HEADER + rows * RING_ROW.size), rows)
        finally:
            os.close(fd)
        self.timing_keys: tuple[str, ...] = ()
        self.held: np.ndarray | None = None          # rows waiting for their timing keys
        self.held_since = math.inf
        self.can: list[tuple] = []
        self.supervision: list[tuple] = []
        self.timing: list[tuple] = []
        self.events: list[tuple[float, str, str]] = []
        self.errors: list[str] = []
        self.finished = False
        self.rec.flush(timeout_sec=10.0)

    # ------------------------------------------------------------------ inputs

    def message(self, message: tuple) -> bool:
        """One pipe message; True for "close". A malformed one is noted and skipped."""
        try:
            return self._message(message)
        except Exception as exc:  # noqa: BLE001  one bad message must not stop the worker
            if len(self.errors) < 20:
                self.errors.append(f"message: {type(exc).__name__}: {exc}")
            return False

    def _message(self, message: tuple) -> bool:
        kind = message[0]
        if kind == "events":
            self.events.extend(message[1])
        elif kind == "can":
            self.can.append(message[1:])
        elif kind == "supervision":
            self.supervision.append(message[1:])
        elif kind == "timing":
            self.timing.append(message[1:])
        elif kind == "timing_keys":
            self.timing_keys = tuple(message[1])
        elif kind == "truth":
            self.writer.truth_theta = tuple(message[1])
        elif kind == "close":
            return True
        return False

    # ------------------------------------------------------------------ sending

    def hold_for_keys(self, rows: np.ndarray, final: bool) -> np.ndarray:
        """``rows`` to send now: rows with timing values wait (up to 1 s) until the message
        naming their keys has come, which is sent before the first such row but may still
        be queued in the pipe."""
        if self.held is not None:
            rows = np.concatenate([self.held, rows])
            self.held = None
        if (self.timing_keys or final or not len(rows)
                or not np.isfinite(rows[:, N_COLS:N_COLS + MAX_TIMING_KEYS]).any()):
            self.held_since = math.inf
            return rows
        now = time.monotonic()
        self.held_since = min(self.held_since, now)
        if now - self.held_since > 1.0:
            if len(self.errors) < 20:
                self.errors.append("timing keys never came: timing of the first periods not logged")
            self.held_since = math.inf
            return rows
        self.held = rows
        return rows[:0]

    def batch(self, rows: np.ndarray, final: bool) -> None:
        """Send ``rows`` of the ring and what the pipe brought since the last batch. Each
        part (piped timing, CAN counters, the rows, events) is sent on its own: a bad value
        in one costs that part only (noted in the errors)."""
        w = self.writer
        rows = self.hold_for_keys(rows, final)
        can, self.can = self.can, []
        supervision, self.supervision = self.supervision, []
        piped, self.timing = self.timing, []
        table = rows[:, :N_COLS]
        every = self.every
        keep = table[:, COL_TICK].astype(np.int64) % every == 0 if every > 1 else slice(None)

        def thin(groups: list[tuple]) -> list[tuple]:
            if every == 1:
                return groups
            return [(t_k[on], k_k[on], keys, values[on]) for t_k, k_k, keys, values in groups
                    for on in (k_k % every == 0,)]

        def part(name: str, send: Any) -> None:
            try:
                send()
            except Exception as exc:  # noqa: BLE001  a bad part must not stop the logging
                if len(self.errors) < 20:
                    self.errors.append(f"{name}: {type(exc).__name__}: {exc}")

        k = len(self.timing_keys)
        if k and len(rows):
            ring_timing = [(seconds_to_ns(table[:, COL_T]), table[:, COL_TICK].astype(np.int64),
                            list(self.timing_keys), rows[:, N_COLS:N_COLS + k])]
            part("timing", lambda: w.send_timing(thin(ring_timing)))
        if piped:
            part("piped timing", lambda: w.send_timing(thin(keyed_groups(piped))))
        if can:
            part("CAN counters", lambda: w.send_can(can))
        if supervision:
            part("supervision", lambda: w.send_supervision(supervision))
        if len(table):
            if every > 1:
                part("saturation", lambda: w.saturation(table))
                part("rows", lambda: w.send_table(table[keep], saturation=False))
            else:
                part("rows", lambda: w.send_table(table))   # may add saturation events
        if final:
            part("finish", self.finish)
        events, self.events = self.events, []
        part("events", lambda: w.send_events(events + _take(w.events)))
        try:
            self.rec.flush(timeout_sec=0.0)       # start it now: a kill loses ~1 batch
        except Exception as exc:  # noqa: BLE001  a slow or gone sink must not stop the logger
            if len(self.errors) < 20:
                self.errors.append(f"flush: {exc}")

    def drain(self, final: bool = False) -> int:
        """Send every row written so far, in batches of at most MAX_BATCH_ROWS; return how many."""
        total = 0
        while True:
            written = self.ring.written
            rows = self.ring.take(written)
            last = self.ring.taken >= written or len(rows) == 0
            if len(rows) or last:
                self.batch(rows, final=final and last)
            total += len(rows)
            if last:
                return total

    def finish(self) -> None:
        if not self.finished:
            self.finished = True
            self.writer.finish()

    def close(self) -> dict[str, Any]:
        self.drain(final=True)
        self.finish()
        self.writer.send_events(_take(self.writer.events))
        try:
            self.rec.flush(timeout_sec=30.0)
        except Exception as exc:  # noqa: BLE001  a slow or gone sink must not stop close()
            self.errors.append(f"flush: {exc}")
        self.rec.disconnect()
        return {"saturation_onsets": self.writer.saturation_onsets, "errors": self.errors}


#: The worker's niceness: below the loop, yet enough of a busy host's CPU to keep up.
WORKER_NICE = 10


def below_the_loop() -> None:
    """Nice this process +10 (left as it is where the OS refuses). A loop without SCHED_FIFO
    then has the worker put in SCHED_IDLE by its node
    (:meth:`hil.telemetry.client.Telemetry.idle_worker`)."""
    try:
        os.nice(WORKER_NICE)
    except (OSError, AttributeError):
        pass


def main() -> int:
    """Serve one Telemetry: framed messages on stdin, the ring every flush interval, replies
    on stdout; "close" or EOF (the loop's process is gone) sends what is left and closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # Ctrl-C is the run's: close on its word
    below_the_loop()
    out = sys.stdout.buffer
    sys.stdout = sys.stderr                         # keep the reply channel clean
    reader = FrameReader(sys.stdin.fileno())

    def reply(message: Any) -> None:
        out.write(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))
        out.flush()

    init = None
    while init is None and not reader.eof:
        reader.wait(60.0)
        messages = reader.read()
        init = messages[0] if messages else None
    if init is None:
        return 1
    try:
        worker = Worker(init)
    except Exception as exc:  # noqa: BLE001  every failure to open is the caller's error
        reply(("error", f"{type(exc).__name__}: {exc}"))
        return 1
    reply(("ready", None))
    next_batch = time.monotonic() + worker.interval_s
    def take_messages() -> bool:
        """Handle what the pipe brought; whether "close" was among it."""
        closing = False
        for message in reader.read():
            closing = worker.message(message) or closing
        worker.errors.extend(reader.errors)
        reader.errors.clear()
        return closing

    while True:
        if reader.wait(next_batch - time.monotonic()):
            if take_messages():
                reply(("closed", worker.close()))
                return 0
            if reader.eof:                          # the run's process is gone
                worker.close()
                return 0
        now = time.monotonic()
        if now >= next_batch:
            # the index first, then the pipe: what a row needs (its timing keys, the truth)
            # was piped before the row was written
            written = worker.ring.written
            if reader.wait(0.0) and take_messages():
                reply(("closed", worker.close()))
                return 0
            rows = worker.ring.take(written)
            worker.batch(rows, final=False)
            behind = worker.ring.written - worker.ring.taken
            # a loop faster than real time: take the next batch at once; a thin stream (a long
            # run's decimated telemetry, a slow loop): wait up to SPARSE_INTERVAL_S, since every
            # batch costs each entity a chunk whatever its rows (at 100 rows/s, 10 batches a
            # second made the .rrd grow 0.5 MB/s, half the undecimated rate)
            if behind >= MAX_BATCH_ROWS // 2:
                next_batch = now
            elif len(rows) < SPARSE_BATCH_ROWS:
                next_batch = now + max(worker.interval_s, SPARSE_INTERVAL_S)
            else:
                next_batch = now + worker.interval_s


#: A batch of fewer rows than this waits SPARSE_INTERVAL_S for the next one.
SPARSE_BATCH_ROWS = 50
SPARSE_INTERVAL_S = 1.0


def _take(items: list) -> list:
    """Remove and return the items of a list (safe against a thread that only appends).

    ``del items[:n]`` is one operation under the GIL, and appends land after ``n``: no
    item is lost, unlike swapping the list for a new one under an appending thread.
    """
    n = len(items)
    taken = items[:n]
    del items[:n]
    return taken


if __name__ == "__main__":
    sys.exit(main())
