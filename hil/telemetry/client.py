"""The loop's side of a run's telemetry: :class:`Telemetry`, which a control loop pushes to.

The control loop never calls Rerun. :meth:`Telemetry.push` packs the period (sample,
command, the controller's signals, its timing) into the next row of a ring of float rows in
memory shared with a worker process (``python -m hil.telemetry.worker``, niced; :mod:`.ring`), 1-1.5
us hot and 5-10 us in a 1 kHz loop, and advances the ring's write index: per period, no
conversion, pipe, system call or thread on the loop's side. The worker owns the recording stream: every ``flush_interval_s`` (0.1 s)
of its own clock it takes the rows written, sends one ``rr.send_columns`` per entity
(:mod:`.entities`; :mod:`.blueprint` has the layout) on the ``time`` (plant time) and ``tick`` (loop
sequence) timelines and starts a flush of the sinks. The 3D arm is sent at no more than
``arm_rate_hz`` (50 Hz); the box of theta and the true theta once a plant second. What is
rare and irregular (events, CAN counters) goes through a non-blocking pipe (:mod:`.pipe`).

Why not a logger thread: ``rr.send_columns`` holds the GIL for up to a millisecond at a
time, and any thread of the loop's process that wakes on its own clock must take the GIL
from the loop at random moments. Measured on a 2 kHz loop, a logger thread tripled the
deadline misses, and ``sys.setswitchinterval`` did not help. Why not batches piped from
the loop (the previous design): converting and pickling them cost 0.4-0.6 ms of the loop's
time every 0.1 s at 1 kHz, one deadline overrun each time.

With telemetry disabled (``telemetry=None``, see :func:`open_telemetry`) the loops build
nothing and do not import Rerun.

Sinks (:class:`~.config.TelemetryConfig`): an ``.rrd`` file (no footer while it is written, so memory
stays flat however long the run; flushed every batch, so a SIGKILL of the worker loses
about the last 0.1 s; if the loop's process is killed, the worker, seeing the pipe close,
takes every row in the ring and sends it; compacted with a footer by
:meth:`Telemetry.close`), a viewer spawned live (its server bound to 127.0.0.1), a running
viewer or server at a loopback URL, and a gRPC server bound to 127.0.0.1.

Raises :class:`~hil.errors.TelemetryError` (sinks, the worker) and
:class:`~controller.errors.ConfigError` (options).
"""

from __future__ import annotations

import dataclasses
import math
import os
import pickle
import select
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Mapping
from operator import itemgetter
from pathlib import Path
from typing import TYPE_CHECKING, Any

from controller.arc import ArcSignals
from controller.pid import PidSignals
from hil.errors import TelemetryError
from hil.telemetry import blueprint as layout
from hil.telemetry.config import TelemetryConfig, telemetry_config_from_args
from hil.telemetry.geometry import ArmGeometry
from hil.telemetry.pipe import FRAME_LEN, MAX_QUEUED_BYTES, grow_pipe
from hil.telemetry.ring import RING_HEADER, RING_INDEX, RING_ROW, open_ring
from hil.telemetry.rrd import optimize_rrd
from hil.telemetry.table import MAX_TIMING_KEYS, NAN_ARC_TERMS
from hil.telemetry.viewer import ViewerProcess, free_port, start_viewer

if TYPE_CHECKING:
    import rerun.blueprint as rrb

_LEVELS = {"trace": "TRACE", "debug": "DEBUG", "info": "INFO", "warn": "WARN", "warning": "WARN",
           "error": "ERROR", "critical": "CRITICAL"}
_pack_row = RING_ROW.pack_into


class Telemetry:
    """One run's Rerun recording, fed by a control loop through :meth:`push`.

    The Rerun work runs in a worker process (``python -m hil.telemetry.worker``, niced)
    that owns the recording stream and the sinks. The loop's side is a ring of float rows
    in memory shared with the worker (a memfd, or an unlinked temporary file, mapped by
    both): :meth:`push` packs the period into the next row (one ``struct.pack_into``,
    1-1.5 us hot) and advances the ring's write index. Nothing else happens per period: no
    conversion, no pipe, no system call, no thread; the worker takes the rows every
    ``flush_interval_s`` of its own clock. What is irregular and rare (events, CAN
    counters every few periods, timing of an unexpected key set) is pickled into a
    non-blocking pipe. :meth:`push` never blocks and never raises.

    Why not a logger thread in the loop's process: ``rr.send_columns`` holds the GIL for
    up to a millisecond, and any thread that wakes on its own clock takes the GIL from the
    loop at random times (measured on a 2 kHz loop: deadline misses tripled). Why not pipe
    batches: converting and pickling them in the loop cost 0.4-0.6 ms every 0.1 s at 1 kHz
    (a deadline overrun each time, ``hil bench-hil``).

    A real-time loop never waits: with the ring full (the worker stalled for
    ``buffer_rows`` periods) a period is dropped and counted (:attr:`dropped_rows`). A
    loop faster than real time calls :meth:`wait_for_logger`. If this process dies, the
    worker sees the pipe close, takes every row written, sends it and closes the file.

    Args:
        config: the sinks.
        name: the recording name (the run's name).
        arm: :class:`controller.params.ArmParams` (draws the arm in 3D), or None.
        area_ratio: A2/A1 for the load pressure P_L = P1 - (A2/A1) P2 (NaN: no P_L).
        theta_bounds: (theta_min, theta_max) of eq. (21), drawn around each theta_hat.
        description: markdown shown in the viewer's "Run" panel.
        spool_gain_m_per_v: k_i of eq. (19): the command drawn as a spool position in /valve.
        blueprint: the layout (default :func:`hil.telemetry.blueprint.run_blueprint`).

    Raises:
        TelemetryError: a sink cannot be opened, or the worker does not start.
    """

    def __init__(self, config: TelemetryConfig, *, name: str, arm: Any = None,
                 area_ratio: float = math.nan,
                 theta_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
                 description: str | None = None, blueprint: rrb.Blueprint | None = None,
                 spool_gain_m_per_v: float = math.nan) -> None:
        self.config = config
        self.name = name
        self.rrd_path = Path(config.rrd_path) if config.rrd_path is not None else None
        self.blueprint = blueprint if blueprint is not None else layout.run_blueprint()
        self.viewer: ViewerProcess | None = None
        self.serve_url: str | None = None
        self.dropped_rows = 0
        self.dropped_bytes = 0
        self.errors: list[str] = []
        self.stats: dict[str, Any] = {}
        self._n = 0                                # rows written
        self._taken = 0                            # rows the worker took, as last read
        self._capacity = config.buffer_rows
        self._mask = config.buffer_rows - 1
        self._tick = -1
        self._truth_theta: Any = None
        self._timing_keys: tuple[str, ...] | None = None
        self._timing_len = -1
        self._timing_get: Any = None
        self._timing_pad: tuple[float, ...] = (math.nan,) * MAX_TIMING_KEYS
        self._timing_nan = (math.nan,) * MAX_TIMING_KEYS
        self._out = bytearray()
        self._wlock = threading.Lock()
        self._dead = False
        self._closed = False
        self.recording_id = uuid.uuid4().hex
        urls: list[str] = []
        if self.rrd_path is not None:
            try:
                self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
                self.rrd_path.touch()
            except OSError as exc:
                raise TelemetryError(f"cannot write {self.rrd_path}: {exc.strerror}") from exc
        if config.spawn_viewer:
            self.viewer = start_viewer(wait_port=True, startup_s=10.0)
            urls.append(self.viewer.url)
        if config.connect_url is not None:
            urls.append(config.connect_url)
        port = None
        if config.serve_grpc_port is not None:
            port = config.serve_grpc_port or free_port()
            self.serve_url = f"rerun+http://127.0.0.1:{port}/proxy"
        geometry = ArmGeometry.from_params(arm) if arm is not None else None
        try:
            ring_fd, self._ring = open_ring(config.buffer_rows)
        except TelemetryError:
            self._stop_viewer()
            raise
        init = {"recording_id": self.recording_id, "name": name, "description": description,
                "blueprint": self.blueprint,
                "rrd_path": str(self.rrd_path) if self.rrd_path is not None else None,
                "urls": urls, "serve_port": port, "server_memory_limit": config.server_memory_limit,
                "geometry": dataclasses.astuple(geometry) if geometry is not None else None,
                "area_ratio": area_ratio, "theta_bounds": theta_bounds,
                "spool_gain_m_per_v": spool_gain_m_per_v,
                "arm_rate_hz": config.arm_rate_hz, "can_bitrate_bps": config.can_bitrate_bps,
                "every": config.every, "flush_interval_s": config.flush_interval_s,
                "ring_fd": ring_fd, "ring_rows": config.buffer_rows}
        try:
            self._proc = _start_worker(ring_fd)
        except TelemetryError:
            self._ring.close()
            self._stop_viewer()
            raise
        finally:
            os.close(ring_fd)                      # both sides keep their mapping
        self._fd = self._proc.stdin.fileno()
        try:
            self._send(init, block=True)
            kind, detail = self._reply(timeout_s=60.0)
            if kind != "ready":
                raise TelemetryError(f"telemetry: {detail}")
        except TelemetryError:
            self._abandon_worker()
            raise
        os.set_blocking(self._fd, False)          # the loop never waits for the worker
        grow_pipe(self._fd)
        if self.rrd_path is not None:
            try:
                self.blueprint.save(layout.APPLICATION_ID, str(self.rrd_path.with_suffix(".rbl")))
            except (OSError, RuntimeError) as exc:
                self.errors.append(f"blueprint file: {exc}")

    # ------------------------------------------------------------------ the loop's side

    def push(self, sample: Any, command: Any, signals: Any, timing: Mapping[str, float] | None = None,
             can: Mapping[str, Any] | None = None, tick: int | None = None,
             law_input: Any = None, supervision: Mapping[str, float] | None = None) -> None:
        """Write one period to the ring: a :class:`~hil.loops.link.SensorSample`, the ValveCommand,
        the controller's signals (ArcSignals, PidSignals or None), and the Measurement the law
        stepped with when an estimator stands in front of it (``law_input``: its dq and ddq are
        shown beside the sample's truth).

        ``timing`` maps names to values of this period (``*_s`` keys in seconds, shown in
        us; e.g. ``period_s``, ``jitter_s``, ``compute_s``, ``latency_s``, ``overruns``):
        the first key set pushed (at most :data:`MAX_TIMING_KEYS`) goes into the ring, any
        other through the pipe. ``can`` maps counter names (nested mappings allowed, e.g. a
        CAN link's ``stats()``) to counts, and ``bus_load`` to a fraction (shown in %);
        pass it every few periods, not every one: it is pickled and piped. ``tick`` is the
        loop's period index (default: a count of pushes). ``supervision`` maps names to values
        shown under ``/supervision`` (the residual monitor's ratios to their bounds; piped, so
        every few periods). No Rerun call happens here, and
        nothing blocks; call it after the period's command went out.
        """
        n = self._n
        if n - self._taken >= self._capacity:
            if self._closed:
                return
            self._taken = RING_INDEX.unpack_from(self._ring, 8)[0]
            if n - self._taken >= self._capacity:            # the worker is that far behind
                self.dropped_rows += 1
                return
        if tick is None:
            tick = self._tick + 1
        self._tick = tick
        t = sample.t_s
        truth = sample.truth
        if truth is not None:
            z_true, dq_true, ddq_true = truth.z_rad, truth.dq_rad_s, truth.ddq_rad_s2
            if truth.theta is not self._truth_theta:
                self._truth_theta = truth.theta
                self._send(("truth", tuple(truth.theta)))
        else:
            z_true = dq_true = ddq_true = math.nan
        if not timing:
            values = self._timing_nan
        elif len(timing) == self._timing_len:
            try:
                values = self._timing_get(timing) + self._timing_pad
            except KeyError:
                values = self._timing_other(t, tick, timing)
        else:
            values = self._timing_other(t, tick, timing)
        offset = RING_HEADER + (n & self._mask) * RING_ROW.size
        m = sample.measurement
        law = m if law_input is None else law_input
        sat = 1.0 if command.saturated else 0.0
        # One pack_into with the attributes read in its arguments (0.6 us hot): building the
        # row as a tuple first cost 1.4 us.
        try:
            if type(signals) is ArcSignals:
                _pack_row(self._ring, offset, t, tick, m.q_rad, m.p1_pa, m.p2_pa, command.u_v, sat,
                          z_true, signals.q_d, signals.u_unsat, signals.u_a, signals.u_s,
                          signals.z_hat1, signals.z_hat2, signals.e1, signals.e2, signals.e3,
                          *signals.theta_hat, law.dq_rad_s, law.ddq_rad_s2, dq_true, ddq_true,
                          sample.spool_position_m, *values, n)
            else:
                if type(signals) is PidSignals:
                    q_d, u_un = signals.q_d, signals.u_unsat
                else:
                    q_d, u_un = math.nan, command.u_v
                _pack_row(self._ring, offset, t, tick, m.q_rad, m.p1_pa, m.p2_pa, command.u_v, sat,
                          z_true, q_d, u_un, *NAN_ARC_TERMS, law.dq_rad_s, law.ddq_rad_s2,
                          dq_true, ddq_true, sample.spool_position_m, *values, n)
        except (struct.error, TypeError):                   # a timing value is not a number?
            rig = (law.dq_rad_s, law.ddq_rad_s2, dq_true, ddq_true, sample.spool_position_m)
            if not self._push_without_timing(offset, sample, command, signals, z_true, rig, tick, n):
                return
            if values is not self._timing_nan:
                self._send(("timing", t, tick, dict(timing)))
        RING_INDEX.pack_into(self._ring, 0, n + 1)
        self._n = n + 1
        if can:
            self._send(("can", t, tick, can))
        if supervision:
            self._send(("supervision", t, tick, supervision))

    def _push_without_timing(self, offset: int, sample: Any, command: Any, signals: Any,
                             z_true: float, rig: tuple, tick: int, n: int) -> bool:
        """The slow path of a period whose row did not pack: again with NaN timing (the
        timing then goes through the pipe). False, with an error noted, if that fails too."""
        t, m = sample.t_s, sample.measurement
        if type(signals) is ArcSignals:
            terms = (signals.q_d, signals.u_unsat, signals.u_a, signals.u_s, signals.z_hat1,
                     signals.z_hat2, signals.e1, signals.e2, signals.e3, *signals.theta_hat)
        elif type(signals) is PidSignals:
            terms = (signals.q_d, signals.u_unsat, *NAN_ARC_TERMS)
        else:
            terms = (math.nan, command.u_v, *NAN_ARC_TERMS)
        try:
            _pack_row(self._ring, offset, t, tick, m.q_rad, m.p1_pa, m.p2_pa, command.u_v,
                      1.0 if command.saturated else 0.0, z_true, *terms, *rig, *self._timing_nan, n)
        except (struct.error, TypeError) as exc:
            if len(self.errors) < 20:
                self.errors.append(f"period {tick} not logged: {exc}")
            return False
        return True

    def _timing_other(self, t: float, tick: int, timing: Mapping[str, float]) -> tuple:
        """The ring's timing slots for ``timing``: the first key set defines them (told to the
        worker before the row that uses them); another one goes through the pipe."""
        if self._timing_keys is None:
            keys = tuple(timing)[:MAX_TIMING_KEYS]
            if len(timing) > MAX_TIMING_KEYS:
                self.errors.append(f"timing keys beyond the first {MAX_TIMING_KEYS} not logged: "
                                   f"{list(timing)[MAX_TIMING_KEYS:]}")
            self._timing_keys, self._timing_len = keys, len(timing)
            getter = itemgetter(*keys)
            self._timing_get = getter if len(keys) > 1 else (lambda m, _g=getter: (_g(m),))
            self._timing_pad = (math.nan,) * (MAX_TIMING_KEYS - len(keys))
            # Before the first row with them: the worker reads the ring's index before the
            # pipe, and holds rows with timing until it knows their keys.
            self._send(("timing_keys", keys))
            return self._timing_get(timing) + self._timing_pad
        self._send(("timing", t, tick, dict(timing)))
        return self._timing_nan

    def event(self, t_s: float, text: str, level: str = "info") -> None:
        """A text event at plant time ``t_s`` (state change, fault, operator message).

        Sent at once (a fault may stop the pushes), from any thread.
        """
        if not self._closed:
            self._send(("events", [(float(t_s), str(text), _LEVELS.get(level.lower(), "INFO"))]))

    def on_supervisor_event(self, ev: Any) -> None:
        """A :class:`hil.loops.supervisor.SupervisorEvent` as an event (``Supervisor(on_event=...)``)."""
        level = "error" if str(ev.to_state) == "fault" else "info"
        self.event(ev.t_s, f"{ev.from_state} -> {ev.to_state} ({ev.reason}): {ev.message}", level)

    @property
    def worker_pid(self) -> int:
        """The worker process's id (a run pinned to a core keeps it off that core)."""
        return self._proc.pid

    def idle_worker(self) -> bool:
        """Put the worker in SCHED_IDLE (Linux): it then runs only when no normal thread
        wants the core, so a loop without SCHED_FIFO that wakes preempts it at once; whether
        it was set.

        For a loop without SCHED_FIFO only. Measured here (2-minute soaks of the rig
        scenario, telemetry on in every other 10 s, the loop, hub and emulator without
        SCHED_FIFO): the on blocks missed 2.32x the deadlines of the off blocks with the
        worker at nice +10, 0.53x with it in SCHED_IDLE. A loop in SCHED_FIFO preempts the
        worker either way (the same soaks with it: 0.93x and 0.60x), and there the worker
        keeps its nice +10, which still gets it a share of a host busy with other work
        (the scheduler's weights: 110 against a normal thread's 1024; SCHED_IDLE's is 3,
        and the ring holds 32768 periods, 33 s at 1 kHz, before periods are dropped).
        """
        if not hasattr(os, "SCHED_IDLE") or self._dead:
            return False
        try:
            os.sched_setscheduler(self._proc.pid, os.SCHED_IDLE, os.sched_param(0))
            return True
        except OSError:
            return False

    @property
    def rows_pushed(self) -> int:
        """Periods written to the ring."""
        return self._n

    @property
    def saturation_onsets(self) -> int:
        """Saturation episodes found (known once the telemetry is closed)."""
        return int(self.stats.get("saturation_onsets", 0))

    @property
    def backlog(self) -> int:
        """Periods written and not yet taken by the worker."""
        if self._closed:
            return 0
        self._taken = RING_INDEX.unpack_from(self._ring, 8)[0]
        return self._n - self._taken

    def wait_for_logger(self, max_backlog: int, timeout_s: float = 10.0) -> None:
        """Block until the backlog is at most ``max_backlog`` (or ``timeout_s`` passed).

        For loops faster than real time (offline, lockstep), whose pace is their own: they
        would otherwise fill the ring and drop periods. A real-time loop never calls this.
        """
        deadline = time.monotonic() + timeout_s
        while self.backlog > max_backlog and not self._dead and time.monotonic() < deadline:
            if self._out:
                with self._wlock:
                    self._drain_out()
            if self._proc.poll() is not None:
                self._dead = True
                break
            time.sleep(0.0005)

    # ------------------------------------------------------------------ life cycle

    def close(self) -> None:
        """Have the worker send every row, close the sinks and compact the .rrd. Safe to
        call twice; :meth:`push` after it is ignored."""
        with self._wlock:
            if self._closed:
                return
            self._closed = True
        self._capacity = -1                        # push() returns at once from now on
        try:
            os.set_blocking(self._fd, True)
            self._send(("close",), block=True, closing=True)
            kind, detail = self._reply(timeout_s=120.0)
            if kind == "closed":
                self.stats = detail
                self.errors.extend(detail.get("errors", []))
        except (TelemetryError, OSError) as exc:
            self.errors.append(str(exc))
        try:
            self._proc.stdin.close()
            self._proc.wait(30.0)
        except (OSError, subprocess.TimeoutExpired):
            self._proc.kill()
            self._proc.wait()
        self._proc.stdout.close()
        self._ring.close()
        if self.dropped_rows:
            self.errors.append(f"{self.dropped_rows} periods of telemetry dropped "
                               f"(the worker was {self.config.buffer_rows} periods behind)")
        if self.dropped_bytes:
            self.errors.append(f"{self.dropped_bytes} bytes of telemetry messages dropped "
                               f"(worker too slow)")
        if self.rrd_path is not None and self.config.optimize_max_bytes > 0:
            try:
                if self.rrd_path.stat().st_size <= self.config.optimize_max_bytes:
                    optimize_rrd(self.rrd_path, self.blueprint)
            except (OSError, RuntimeError, ValueError, TelemetryError) as exc:
                self.errors.append(f"optimize {self.rrd_path}: {exc}")
        for err in self.errors:
            print(f"telemetry: {err}", file=sys.stderr)

    def _abandon_worker(self) -> None:
        """After a failed start: end the worker, close its pipes, the ring and a viewer."""
        self._closed = self._dead = True
        self._proc.kill()
        self._proc.wait()
        for stream in (self._proc.stdin, self._proc.stdout):
            try:
                stream.close()
            except OSError:
                pass
        self._ring.close()
        self._stop_viewer()

    def _stop_viewer(self) -> None:
        if self.viewer is not None:
            self.viewer.process.terminate()

    def __enter__(self) -> Telemetry:  # noqa: PYI034
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the pipe

    def _send(self, message: Any, block: bool = False, closing: bool = False) -> None:
        """Queue ``message`` (length-prefixed pickle) for the worker and write what the pipe
        takes without waiting. Past :data:`MAX_QUEUED_BYTES` queued bytes, or if it does not pickle,
        it is dropped (counted). ``block`` (start and close only, never from the loop's
        calls): write all of it, and raise :class:`TelemetryError` if the worker is gone."""
        try:
            data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # noqa: BLE001  e.g. a CAN mapping holding an object
            if len(self.errors) < 20:
                self.errors.append(f"telemetry message not sent: {type(exc).__name__}: {exc}")
            return
        with self._wlock:
            if self._dead or (self._closed and not closing):
                return
            if len(self._out) + len(data) > MAX_QUEUED_BYTES and not block:
                self.dropped_bytes += len(data)
                return
            self._out += FRAME_LEN.pack(len(data))
            self._out += data
            self._drain_out()
            while block and self._out and not self._dead:
                select.select([], [self._fd], [], 1.0)
                self._drain_out()
        if self._dead and block:
            raise TelemetryError(f"the telemetry worker is gone (status {self._proc.poll()})")

    def _drain_out(self) -> None:
        """Write queued bytes to the worker while the pipe takes them (call with the lock)."""
        while self._out:
            try:
                n = os.write(self._fd, self._out)
            except BlockingIOError:
                return
            except OSError as exc:                      # the worker is gone
                self._dead = True
                self._out.clear()
                if len(self.errors) < 20:
                    self.errors.append(f"the telemetry worker is gone ({exc}); "
                                       f"status {self._proc.poll()}")
                return
            del self._out[:n]

    def _reply(self, timeout_s: float) -> tuple[str, Any]:
        ready, _, _ = select.select([self._proc.stdout], [], [], timeout_s)
        if not ready:
            raise TelemetryError(f"the telemetry worker did not answer within {timeout_s:g} s")
        try:
            return pickle.load(self._proc.stdout)
        except (EOFError, pickle.UnpicklingError, OSError) as exc:
            raise TelemetryError(f"the telemetry worker exited (status {self._proc.poll()})") from exc


def _start_worker(ring_fd: int) -> subprocess.Popen:
    """``python -m hil.telemetry.worker`` with this package importable; pipes both ways and
    the ring's fd inherited."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    try:
        return subprocess.Popen([sys.executable, "-m", "hil.telemetry.worker"],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
                                pass_fds=(ring_fd,))
    except OSError as exc:
        raise TelemetryError(f"cannot start the telemetry worker: {exc}") from exc


def open_telemetry(config: TelemetryConfig | None, *, name: str, scenario: Any = None,
                   description: str | None = None) -> Telemetry | None:
    """A :class:`Telemetry` for ``config`` with the scenario's static data, or None if disabled.

    ``scenario`` (a :class:`controller.params.Scenario`) gives the arm geometry, the area
    ratio for P_L and the box of theta.
    """
    if config is None or not config.active:
        return None
    kwargs: dict[str, Any] = {}
    if scenario is not None:
        kwargs = {"arm": scenario.arm, "spool_gain_m_per_v": scenario.valve.spool_gain_m_per_v,
                  "area_ratio": scenario.cylinder.area2_m2 / scenario.cylinder.area1_m2,
                  "theta_bounds": (scenario.arc.theta_min, scenario.arc.theta_max)}
    return Telemetry(config, name=name, description=description, **kwargs)


def telemetry_from_args(args: Any, run_dir: Path | None, name: str, *, scenario: Any = None,
                        description: str | None = None,
                        can_bitrate_bps: float | None = None) -> Telemetry | None:
    """The run's :class:`Telemetry` from the command line, or None with every sink off.

    ``can_bitrate_bps`` (the bus's nominal bit rate) turns on the bus-load estimate.

    Raises:
        ConfigError: bad options. TelemetryError: a sink cannot be opened.
    """
    config = telemetry_config_from_args(args, run_dir, can_bitrate_bps=can_bitrate_bps)
    return open_telemetry(config, name=name, scenario=scenario, description=description)
