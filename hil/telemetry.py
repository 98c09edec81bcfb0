"""Rerun telemetry of a run: what the controller saw and did, how it kept time, what went wrong.

The control loop never calls Rerun. :meth:`Telemetry.push` packs the period (sample,
command, the controller's signals, its timing) into the next row of a ring of float rows in
memory shared with a worker process (``python -m hil.telemetry --worker``, niced), 1-1.5
us hot and 5-10 us in a 1 kHz loop, and advances the ring's write index: per period, no
conversion, pipe, system call or thread on the loop's side. The worker owns the recording stream: every ``flush_interval_s`` (0.1 s)
of its own clock it takes the rows written, sends one ``rr.send_columns`` per entity
(:mod:`hil.blueprint` has the layout) on the ``time`` (plant time) and ``tick`` (loop
sequence) timelines and starts a flush of the sinks. The 3D arm is sent at no more than
``arm_rate_hz`` (50 Hz); the box of theta and the true theta once a plant second. What is
rare and irregular (events, CAN counters) goes through a non-blocking pipe.

Why not a logger thread: ``rr.send_columns`` holds the GIL for up to a millisecond at a
time, and any thread of the loop's process that wakes on its own clock must take the GIL
from the loop at random moments. Measured on a 2 kHz loop, a logger thread tripled the
deadline misses, and ``sys.setswitchinterval`` did not help. Why not batches piped from
the loop (the previous design): converting and pickling them cost 0.4-0.6 ms of the loop's
time every 0.1 s at 1 kHz, one deadline overrun each time.

With telemetry disabled (``telemetry=None``, see :func:`open_telemetry`) the loops build
nothing and do not import Rerun.

Sinks (:class:`TelemetryConfig`): an ``.rrd`` file (no footer while it is written, so memory
stays flat however long the run; flushed every batch, so a SIGKILL of the worker loses
about the last 0.1 s; if the loop's process is killed, the worker, seeing the pipe close,
takes every row in the ring and sends it; compacted with a footer by
:meth:`Telemetry.close`), a viewer spawned live (its server bound to 127.0.0.1), a running
viewer or server at a loopback URL, and a gRPC server bound to 127.0.0.1.

Raises :class:`TelemetryError` (sinks, the worker, unreadable files) and
:class:`~controller.errors.ConfigError` (options).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import mmap
import os
import pickle
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

if "rerun" not in sys.modules:
    # The live file has no footer on purpose (close() adds one): keep Rerun's warning about
    # that off the console. Read once, when Rerun is imported; RUST_LOG set by the user wins.
    os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=error")

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from controller.arc import ArcSignals
from controller.errors import ArcHilError, ConfigError
from controller.pid import PidSignals
from hil import blueprint as layout

#: File names of a run directory's telemetry and its blueprint.
RRD_NAME, RBL_NAME = "telemetry.rrd", "telemetry.rbl"
#: URL schemes of a Rerun gRPC endpoint.
URL_SCHEMES = ("rerun", "rerun+http", "rerun+https")
#: Files larger than this are left as written (no footer) rather than compacted in memory.
DEFAULT_OPTIMIZE_MAX_BYTES = 512 * 1024 * 1024
#: Default size of the ring between loop and worker (rows): 32 s at 1 kHz, 9.4 MB.
DEFAULT_BUFFER_ROWS = 1 << 15
#: Worst-case bits of an 8-byte classic CAN frame with an 11-bit id (see hil.busload).
_CAN_FRAME_BITS = 135

_LEVELS = {"trace": "TRACE", "debug": "DEBUG", "info": "INFO", "warn": "WARN", "warning": "WARN",
           "error": "ERROR", "critical": "CRITICAL"}
_COLORS = {"q": (31, 119, 180), "q_d": (200, 200, 200), "e": (214, 39, 40), "p1": (31, 119, 180),
           "p2": (255, 127, 14), "p_l": (44, 160, 44), "u": (214, 39, 40), "u_a": (31, 119, 180),
           "u_s": (44, 160, 44), "u_unsat": (188, 189, 34), "hat": (214, 39, 40),
           "bound": (127, 127, 127), "true": (44, 160, 44), "z1": (31, 119, 180),
           "z2": (255, 127, 14)}


#: Colours of the controllers in overlays (those of the PNG figures).
CONTROLLER_COLORS = {"ARCBF": (214, 39, 40), "ARCF": (31, 119, 180), "ARCB": (44, 160, 44),
                     "PID": (127, 127, 127)}


class TelemetryError(ArcHilError):
    """A telemetry sink could not be opened (file, viewer, URL) or an .rrd could not be read."""


# --------------------------------------------------------------------------- configuration


def check_loopback_url(url: str) -> str:
    """``url`` if it is a Rerun gRPC URL on this machine (127.0.0.0/8, ::1, localhost).

    Raises:
        ConfigError: another scheme, or a host that is not a loopback address.
    """
    parts = urlsplit(url)
    if parts.scheme not in URL_SCHEMES:
        raise ConfigError(f"--connect {url!r}: the scheme must be one of {list(URL_SCHEMES)} "
                          f"(e.g. rerun+http://127.0.0.1:9876/proxy)")
    host = parts.hostname or ""
    if host != "localhost":
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = False
        if not loopback:
            raise ConfigError(f"--connect {url!r}: only loopback hosts are allowed "
                              f"(127.0.0.1, ::1, localhost), got {host!r}")
    return url


@dataclass(frozen=True)
class TelemetryConfig:
    """Where a run's telemetry goes.

    Attributes:
        rrd_path: write the recording here (the run directory's ``telemetry.rrd``).
        spawn_viewer: start a Rerun viewer (bound to 127.0.0.1) and stream to it live.
        connect_url: stream to a running viewer or server; loopback only.
        serve_grpc_port: host a gRPC server on 127.0.0.1 at this port (0: a free port)
            that viewers can connect to; it buffers at most ``server_memory_limit``.
        enabled: False turns everything off (:func:`open_telemetry` returns None).
        flush_interval_s: how often the worker takes the rows and sends them (50-100 ms).
        arm_rate_hz: rate of the 3D arm (at most 50 Hz).
        can_bitrate_bps: bus bit rate; with it the CAN bus load is estimated from the frame
            counts (worst-case 8-byte frames) unless the loop reports ``bus_load`` itself.
        optimize_max_bytes: at close, compact the .rrd and give it a footer if it is at
            most this large (it is loaded into memory for that); 0 never.
        server_memory_limit: what the ``serve_grpc_port`` server buffers for late viewers.
        every: log the series of every ``every``-th tick only (long runs: about 1.2 MB per
            second at 2 kHz with 1); saturation is still found on every period.
        buffer_rows: periods the shared ring between the loop and the worker holds (a power
            of two, >= 1024): how far a real-time loop may run ahead of a stalled worker
            before periods are dropped (counted). 32768 rows take 9.4 MB.
    """

    rrd_path: Path | None = None
    spawn_viewer: bool = False
    connect_url: str | None = None
    serve_grpc_port: int | None = None
    enabled: bool = True
    flush_interval_s: float = 0.1
    arm_rate_hz: float = 50.0
    can_bitrate_bps: float | None = None
    optimize_max_bytes: int = DEFAULT_OPTIMIZE_MAX_BYTES
    server_memory_limit: str = "512MiB"
    every: int = 1
    buffer_rows: int = DEFAULT_BUFFER_ROWS

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ConfigError(f"every must be >= 1, got {self.every}")
        rows = self.buffer_rows
        if not (isinstance(rows, int) and rows >= 1024 and rows & (rows - 1) == 0):
            raise ConfigError(f"buffer_rows must be a power of two >= 1024, got {rows!r}")
        if self.connect_url is not None:
            check_loopback_url(self.connect_url)
        if not 0.01 <= self.flush_interval_s <= 1.0:
            raise ConfigError(f"flush_interval_s must lie in [0.01, 1] s, got {self.flush_interval_s}")
        if not 0.0 < self.arm_rate_hz <= 50.0:
            raise ConfigError(f"arm_rate_hz must lie in (0, 50], got {self.arm_rate_hz}")
        if self.serve_grpc_port is not None and not 0 <= self.serve_grpc_port <= 65535:
            raise ConfigError(f"serve_grpc_port must lie in [0, 65535], got {self.serve_grpc_port}")

    @property
    def active(self) -> bool:
        """Enabled and with at least one sink."""
        return self.enabled and (self.rrd_path is not None or self.spawn_viewer
                                 or self.connect_url is not None or self.serve_grpc_port is not None)


def add_telemetry_arguments(parser: Any) -> None:
    """Add a run's sink options: ``--viewer``, ``--connect URL``, ``--serve-grpc PORT`` and
    ``--no-rrd`` (the .rrd in the run directory is on by default)."""
    group = parser.add_argument_group("telemetry (Rerun)")
    group.add_argument("--viewer", action="store_true",
                       help="spawn the Rerun viewer and stream the run to it live")
    group.add_argument("--connect", metavar="URL", default=None,
                       help="stream to a running Rerun viewer or server on this machine, e.g. "
                            "rerun+http://127.0.0.1:9876/proxy")
    group.add_argument("--serve-grpc", metavar="PORT", type=int, default=None,
                       help="host a Rerun gRPC server on 127.0.0.1:PORT for viewers to connect to")
    group.add_argument("--no-rrd", action="store_true",
                       help=f"do not write {RRD_NAME} in the run directory")
    group.add_argument("--telemetry-every", metavar="N", type=int, default=1,
                       help="log the series every N-th period only (long runs; default 1)")


def telemetry_config_from_args(args: Any, run_dir: Path | None, *,
                               can_bitrate_bps: float | None = None) -> TelemetryConfig:
    """The :class:`TelemetryConfig` of :func:`add_telemetry_arguments`' options.

    Raises:
        ConfigError: ``--connect`` names a non-loopback host or a wrong scheme.
    """
    rrd = None if getattr(args, "no_rrd", False) or run_dir is None else Path(run_dir) / RRD_NAME
    return TelemetryConfig(rrd_path=rrd, spawn_viewer=bool(getattr(args, "viewer", False)),
                           connect_url=getattr(args, "connect", None),
                           serve_grpc_port=getattr(args, "serve_grpc", None),
                           every=getattr(args, "telemetry_every", 1),
                           can_bitrate_bps=can_bitrate_bps)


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


# --------------------------------------------------------------------------- viewer


def viewer_executable() -> str:
    """The ``rerun`` viewer binary shipped with rerun-sdk (``RERUN_CLI_PATH`` overrides it).

    Raises:
        TelemetryError: no viewer binary found.
    """
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    try:
        import rerun_cli
        bundled = Path(rerun_cli.__file__).parent / ("rerun.exe" if os.name == "nt" else "rerun")
        if bundled.exists():
            return str(bundled)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found:
        return found
    raise TelemetryError("no Rerun viewer found (install rerun-sdk, or set RERUN_CLI_PATH)")


def has_display() -> bool:
    """Whether a GUI window can open: on Linux, DISPLAY or WAYLAND_DISPLAY is set."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class ViewerProcess:
    """A viewer started by :func:`start_viewer`; ``port`` is its gRPC port on 127.0.0.1."""

    process: subprocess.Popen
    port: int
    log_path: Path

    @property
    def url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.port}/proxy"

    def error_line(self) -> str:
        """The viewer's last non-empty line of output (why it stopped)."""
        try:
            lines = [ln.strip() for ln in self.log_path.read_text(errors="replace").splitlines()]
        except OSError:
            return ""
        lines = [ln for ln in lines if ln]
        return lines[-1][-300:] if lines else ""


def start_viewer(paths: Iterable[Path] = (), *, port: int | None = None, wait_port: bool = False,
                 startup_s: float = 3.0, memory_limit: str = "50%") -> ViewerProcess:
    """Start the Rerun viewer on ``paths``, its gRPC server bound to 127.0.0.1.

    ``wait_port`` waits until the server accepts connections (to stream a live run into);
    otherwise the call only checks that the viewer did not fail within ``startup_s``.

    Raises:
        TelemetryError: no display, no viewer binary, or the viewer exited at start-up.
    """
    if not has_display():
        raise TelemetryError("cannot open the Rerun viewer: no display (DISPLAY and "
                             "WAYLAND_DISPLAY are unset); use --print, or copy the .rrd to a "
                             "machine with a display and run 'rerun FILE'")
    exe = viewer_executable()
    port = port or free_port()
    fd, log_name = tempfile.mkstemp(prefix="rerun-viewer-", suffix=".log")
    cmd = [exe, "--bind", "127.0.0.1", "--port", str(port), "--memory-limit", memory_limit,
           *(str(p) for p in paths)]
    with os.fdopen(fd, "w") as log:
        try:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                    start_new_session=True)
        except OSError as exc:
            raise TelemetryError(f"cannot start the Rerun viewer {exe}: {exc}") from exc
    viewer = ViewerProcess(proc, port, Path(log_name))
    deadline = time.monotonic() + startup_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise TelemetryError(f"the Rerun viewer exited at start-up (status {proc.returncode}): "
                                 f"{viewer.error_line() or 'no output'}")
        if wait_port:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                    return viewer
            except OSError:
                pass
        time.sleep(0.05)
    if wait_port:
        proc.terminate()
        raise TelemetryError(f"the Rerun viewer did not open port {port} within {startup_s:g} s")
    return viewer


# --------------------------------------------------------------------------- arm geometry


@dataclass(frozen=True)
class ArmGeometry:
    """Fig. 1 in the x-z plane (z up), pivot O at the origin, the boom along +x at q = 0.

    The lower ear O2 is fixed at L1 from O, q0 below the boom's rest line, so that the
    angle O1-O-O2 is q + q0 and |O1 O2| is L(q) of eq. (2). The upper ear O1 is at L3
    and the centre of gravity O3 (the load) at L4, beta0 from O1, on the boom.
    """

    l1_m: float
    l2_m: float
    l3_m: float
    l4_m: float
    q0_rad: float
    beta0_rad: float

    @classmethod
    def from_params(cls, arm: Any) -> ArmGeometry:
        return cls(arm.l1_m, arm.l2_m, arm.l3_m, arm.l4_m, arm.q0_rad, arm.beta0_rad)

    @property
    def o2(self) -> tuple[float, float, float]:
        return (self.l1_m * math.cos(-self.q0_rad), 0.0, self.l1_m * math.sin(-self.q0_rad))

    @property
    def o3_local(self) -> tuple[float, float, float]:
        return (self.l4_m * math.cos(self.beta0_rad), 0.0, self.l4_m * math.sin(self.beta0_rad))

    def o1(self, q: np.ndarray) -> np.ndarray:
        """Upper ear O1 for each q, shape (n, 3)."""
        q = np.asarray(q, dtype=float)
        return np.stack([self.l3_m * np.cos(q), np.zeros_like(q), self.l3_m * np.sin(q)], axis=1)

    def cylinder_strips(self, q: np.ndarray) -> np.ndarray:
        """Barrel and rod of the cylinder for each q, shape (n, 2 strips, 2 points, 3)."""
        o2 = np.asarray(self.o2)
        o1 = self.o1(q)
        d = o1 - o2
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        barrel_end = o2 + d * (0.6 * self.l2_m)
        rod_start = o2 + d * (0.5 * self.l2_m)
        return np.stack([np.stack([np.broadcast_to(o2, o1.shape), barrel_end], axis=1),
                         np.stack([rod_start, o1], axis=1)], axis=1)

    @staticmethod
    def boom_quaternions(q: np.ndarray) -> np.ndarray:
        """Rotation by q about -y (lifting the boom towards +z), xyzw, shape (n, 4)."""
        half = 0.5 * np.asarray(q, dtype=float)
        z = np.zeros_like(half)
        return np.stack([z, -np.sin(half), z, np.cos(half)], axis=1)


# --------------------------------------------------------------------------- telemetry


def _ns(t_s: np.ndarray) -> np.ndarray:
    """Seconds to a timedelta64[ns] array, rounded (not truncated) to the nanosecond."""
    return np.rint(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def _flatten(prefix: str, mapping: Mapping[str, Any], out: dict[str, float]) -> None:
    for key, value in mapping.items():
        name = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, Mapping):
            _flatten(name, value, out)
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[name] = float(value)


def _keyed(samples: list[tuple]) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
    """(t, tick, mapping) samples as times (ns), ticks, the keys and a value matrix (NaN: absent)."""
    t_ns = _ns([x[0] for x in samples])
    ticks = np.array([x[1] for x in samples], dtype=np.int64)
    first = samples[0][2].keys()
    if all(m.keys() == first for _t, _k, m in samples):      # the usual case: the same keys
        try:
            values = np.array([list(m.values()) for _t, _k, m in samples], dtype=float)
            return t_ns, ticks, list(first), values.reshape(len(samples), len(first))
        except (TypeError, ValueError, OverflowError):
            pass
    keys: dict[str, int] = {}
    for _t, _k, mapping in samples:
        for key in mapping:
            keys.setdefault(key, len(keys))
    values = np.full((len(samples), len(keys)), np.nan)
    for i, (_t, _k, mapping) in enumerate(samples):
        for key, value in mapping.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                try:
                    values[i, keys[key]] = value
                except OverflowError:                 # an int beyond a double: not a count
                    pass
    return t_ns, ticks, list(keys), values


#: Row layout of the ring's rows (see Telemetry.push) and of the tables the worker sends (and the study
#: writer from a Recording): time, tick, the measurement, the command, z, then the law's
#: terms (NaN for a PID) and theta_hat.
(_R_T, _R_TICK, _R_Q, _R_P1, _R_P2, _R_U, _R_SAT, _R_ZT, _R_QD, _R_UUN, _R_UA, _R_US, _R_Z1, _R_Z2,
 _R_E1, _R_E2, _R_E3) = range(17)
_R_TH = 17
_NCOLS = _R_TH + 6
#: The Recording columns of the same layout (hil.recording.COLUMNS names).
_RECORDING_COLUMNS = ("t_s", None, "q_rad", "p1_pa", "p2_pa", "u_v", "saturated", "z_true_rad",
                      "q_d_rad", "u_unsat_v", "u_a", "u_s", "z_hat1", "z_hat2", "e1", "e2", "e3",
                      "theta_hat1", "theta_hat2", "theta_hat3", "theta_hat4", "theta_hat5",
                      "theta_hat6")
_NAN13 = (math.nan,) * 13
#: Timing values a row of the ring holds (the first key set a loop pushes; others are piped).
MAX_TIMING_KEYS = 12
#: A ring row: the table layout ``_R_*``, the timing slots, then the row's sequence number,
#: written last (the worker takes a row only once its number is there).
_RING_COLS = _NCOLS + MAX_TIMING_KEYS + 1
_RING_ROW = struct.Struct(f"{_RING_COLS}d")          # native: one memcpy per value
_pack_row = _RING_ROW.pack_into
_RING_INDEX = struct.Struct("Q")
#: Ring header: rows written (the loop's), rows taken (the worker's), 8 bytes each.
_RING_HEADER = 64
#: Pipe messages (events, CAN samples) queued beyond this many bytes are dropped.
_MAX_OUT = 16 * 1024 * 1024
#: The worker sends at most this many rows in one batch.
_MAX_BATCH_ROWS = 4096
#: A saturation episode ends after this long without saturation (s).
SATURATION_GAP_S = 0.02
class _EntityWriter:
    """Sends one run's tables under ``prefix`` (see :mod:`hil.blueprint`); keeps its state."""

    def __init__(self, rec: rr.RecordingStream, prefix: str = "", *, geometry: ArmGeometry | None,
                 area_ratio: float, theta_bounds: tuple | None, arm_rate_hz: float = 50.0,
                 can_bitrate_bps: float | None = None, label: str | None = None,
                 color: tuple[int, int, int] | None = None) -> None:
        self.rec, self.prefix = rec, prefix
        self.label, self.color = label, color      # for overlays: "ARCBF e" in ARCBF's colour
        self.geometry, self.area_ratio, self.theta_bounds = geometry, area_ratio, theta_bounds
        self.arm_rate_hz, self.can_bitrate_bps = arm_rate_hz, can_bitrate_bps
        self.truth_theta: tuple[float, ...] | None = None
        self.events: list[tuple[float, str, str]] = []
        self.saturation_onsets = 0
        self.last_t, self.last_tick = math.nan, -1
        self._terms: tuple[str, ...] | None = None
        self._sat_on, self._sat_last_t = False, -math.inf
        self._arm_bin = self._bound_bin = -1
        self._can_prev: tuple[float, float] | None = None
        self._has_theta = False

    # ------------------------------------------------------------------ sending

    def send(self, path: str, index: list, columns: Any) -> None:
        self.rec.send_columns(self.prefix + path, indexes=index, columns=columns)

    def scalars(self, path: str, t_ns: np.ndarray, ticks: np.ndarray, values: np.ndarray,
                index: list | None = None) -> None:
        """Send the finite rows of ``values`` ((n,) or (n, k); a row is kept if any is finite)."""
        finite = np.isfinite(values) if values.ndim == 1 else np.isfinite(values).any(axis=1)
        if finite.all():
            idx = index or [rr.TimeColumn(layout.TIME, duration=t_ns),
                            rr.TimeColumn(layout.TICK, sequence=ticks)]
            self.send(path, idx, rr.Scalars.columns(scalars=values))
        elif finite.any():
            idx = [rr.TimeColumn(layout.TIME, duration=t_ns[finite]),
                   rr.TimeColumn(layout.TICK, sequence=ticks[finite])]
            self.send(path, idx, rr.Scalars.columns(scalars=values[finite]))

    def log_static(self, description: str | None = None) -> None:
        """Series names and colours, the box of theta, the arm's fixed geometry."""
        p = self.prefix

        def log(path: str, archetype: Any) -> None:
            self.rec.log(p + path, archetype, static=True)

        if description:
            log(layout.INFO, rr.TextDocument(description, media_type="text/markdown"))
        series = {layout.Q: ("q", "q"), layout.Q_D: ("q_d", "q_d"), layout.E: ("e", "e"),
                  layout.PRESSURE: ("P1 P2", "p1 p2"), layout.P_L: ("P_L", "p_l"),
                  layout.CONTROL: ("u", "u"), layout.Z_HAT: ("z_hat1 z_hat2", "z1 z2"),
                  layout.Z_TRUE: ("z", "true")}
        for path, (names, colors) in series.items():
            self.style(path, names.split(), colors.split(), fixed=path == layout.Q_D)
        for i, path in enumerate(layout.THETA, start=1):
            self.style(f"{path}/hat", [f"theta_hat{i}"], ["hat"])
            self.style(f"{path}/true", [f"theta{i} true"], ["true"], fixed=True)
            for end in ("min", "max"):
                self.style(f"{path}/{end}", [f"theta{i} {end}"], ["bound"], widths=1.0, fixed=True)
        if self.theta_bounds is not None:
            for path, a, b in zip(layout.THETA, *self.theta_bounds):
                log(path, rr.AnyValues(theta_min=float(a), theta_max=float(b)))
        g = self.geometry
        if g is None:
            return
        arm, o2, o3 = layout.ARM, g.o2, g.o3_local
        log(arm, rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        log(f"{arm}/ground", rr.Points3D([(0.0, 0.0, 0.0), o2], labels=["O", "O2"], radii=0.06,
                                         colors=(80, 80, 80)))
        floor = o2[2] - 0.3
        log(f"{arm}/ground/frame", rr.LineStrips3D(
            [[(0.0, 0.0, 0.0), o2], [(0.0, 0.0, 0.0), (0.0, 0.0, floor)],
             [(-0.5, 0.0, floor), (o2[0] + 0.5, 0.0, floor)]], radii=0.04, colors=(110, 110, 110)))
        reach = 1.15 * max(g.l3_m, g.l4_m)
        log(f"{arm}/boom/geometry", rr.LineStrips3D(
            [[(0.0, 0.0, 0.0), (reach, 0.0, 0.0)], [(0.0, 0.0, 0.0), o3]],
            radii=[0.09, 0.03], colors=(230, 160, 30)))
        log(f"{arm}/boom/ears", rr.Points3D([(g.l3_m, 0.0, 0.0), o3], labels=["O1", "O3"],
                                            radii=0.07, colors=(60, 60, 60)))
        log(f"{arm}/boom/load", rr.Boxes3D(centers=[o3], half_sizes=[(0.35, 0.35, 0.35)],
                                           colors=(200, 60, 60), labels=["load"],
                                           fill_mode=rr.components.FillMode.Solid))
        # Style only: a static ``strips`` would hide the temporal ones.
        log(f"{arm}/cylinder", rr.LineStrips3D.from_fields(
            radii=[0.12, 0.06], colors=[(70, 110, 200), (190, 190, 200)]))

    def style(self, path: str, names: list[str], colors: list[str], *, widths: float | None = None,
              fixed: bool = False) -> None:
        """Static SeriesLines of ``path``: names prefixed with the label, and (unless ``fixed``,
        as bounds and truth are) drawn in the run's colour when it has one."""
        if self.label:
            names = [f"{self.label} {n}" for n in names]
        rgb = [self.color] * len(colors) if self.color and not fixed else [_COLORS[c] for c in colors]
        self.rec.log(self.prefix + path, rr.SeriesLines(names=names, colors=rgb, widths=widths),
                     static=True)

    def send_tracking(self, table: np.ndarray, index: list | None = None) -> None:
        """q, q_d and e = q - q_d of the rows (degrees)."""
        t_ns, ticks = _ns(table[:, _R_T]), table[:, _R_TICK].astype(np.int64)
        index = index or [rr.TimeColumn(layout.TIME, duration=t_ns),
                          rr.TimeColumn(layout.TICK, sequence=ticks)]
        deg = 180.0 / math.pi
        q, q_d = table[:, _R_Q], table[:, _R_QD]
        self.scalars(layout.Q, t_ns, ticks, q * deg, index)
        self.scalars(layout.Q_D, t_ns, ticks, q_d * deg, index)
        self.scalars(layout.E, t_ns, ticks, (q - q_d) * deg, index)

    def send_table(self, table: np.ndarray, *, tracking: bool = True,
                   saturation: bool = True) -> None:
        """One batch of rows (layout ``_R_*``); their timing and the CAN samples are sent by
        :meth:`send_timing` and :meth:`send_can`.

        ``tracking=False`` leaves out q, q_d, e (sent by :meth:`send_tracking` at another
        rate); ``saturation=False`` the saturation events (found by :meth:`saturation`).
        """
        if len(table) == 0:
            return
        t, ticks = table[:, _R_T], table[:, _R_TICK].astype(np.int64)
        t_ns = _ns(t)
        index = [rr.TimeColumn(layout.TIME, duration=t_ns), rr.TimeColumn(layout.TICK, sequence=ticks)]
        q = table[:, _R_Q]
        if tracking:
            self.send_tracking(table, index)
        p1, p2 = table[:, _R_P1], table[:, _R_P2]
        self.scalars(layout.PRESSURE, t_ns, ticks, table[:, [_R_P1, _R_P2]] * 1e-5, index)
        self.scalars(layout.P_L, t_ns, ticks, (p1 - self.area_ratio * p2) * 1e-5, index)
        self.scalars(layout.CONTROL, t_ns, ticks, table[:, _R_U], index)
        self._send_terms(table, t_ns, ticks, index)
        self._has_theta = self._has_theta or bool(np.isfinite(table[:, _R_TH]).any())
        for i, path in enumerate(layout.THETA):
            self.scalars(f"{path}/hat", t_ns, ticks, table[:, _R_TH + i], index)
        self.scalars(layout.Z_HAT, t_ns, ticks, table[:, [_R_Z1, _R_Z2]], index)
        self.scalars(layout.Z_TRUE, t_ns, ticks, table[:, _R_ZT], index)
        for path, col in zip(layout.BACKSTEPPING, (_R_E1, _R_E2, _R_E3)):
            self.scalars(path, t_ns, ticks, table[:, col], index)
        if saturation:
            self.saturation(table)
        self._send_arm(t, ticks, t_ns, q)
        bins = np.floor(t + 1e-9)                  # the box and the true theta once a second
        new = np.flatnonzero(bins > self._bound_bin)
        if new.size:
            keep = new[np.unique(bins[new], return_index=True)[1]]
            self._bound_bin = int(bins[-1])
            self.send_bounds(t[keep], ticks[keep])
        self.last_t, self.last_tick = float(t[-1]), int(ticks[-1])

    def send_timing(self, timing: list[tuple] | None) -> None:
        """Groups (t_ns, ticks, keys, values) of loop timing: ``*_s`` keys shown in us."""
        for t_k, k_k, keys, values in timing or ():
            if len(t_k) == 0:
                continue
            idx = [rr.TimeColumn(layout.TIME, duration=t_k), rr.TimeColumn(layout.TICK, sequence=k_k)]
            for j, key in enumerate(keys):
                name, scale = (key[:-2], 1e6) if key.endswith("_s") else (key, 1.0)
                self.scalars(f"{layout.TIMING}/{name}", t_k, k_k, values[:, j] * scale, idx)

    def _send_terms(self, table: np.ndarray, t_ns, ticks, index) -> None:
        if self._terms is None:
            arc = bool(np.isfinite(table[:, _R_UA]).any())
            self._terms = ("u_a", "u_s", "u_unsat") if arc else ("u_unsat",)
            self.style(layout.CONTROL_TERMS, list(self._terms), list(self._terms))
        cols = [_R_UA, _R_US, _R_UUN] if len(self._terms) == 3 else [_R_UUN]
        self.scalars(layout.CONTROL_TERMS, t_ns, ticks, table[:, cols], index)

    def send_bounds(self, t: np.ndarray, ticks: np.ndarray) -> None:
        """theta_min, theta_max and the true theta at times ``t`` (lines in the plots).

        Nothing before a theta_hat was seen: a PID run has no estimates to frame.
        """
        if not self._has_theta:
            return
        t_ns, n = _ns(t), len(t)
        ticks = np.asarray(ticks, dtype=np.int64)
        idx = [rr.TimeColumn(layout.TIME, duration=t_ns), rr.TimeColumn(layout.TICK, sequence=ticks)]
        if self.theta_bounds is not None:
            for path, a, b in zip(layout.THETA, *self.theta_bounds):
                self.scalars(f"{path}/min", t_ns, ticks, np.full(n, float(a)), idx)
                self.scalars(f"{path}/max", t_ns, ticks, np.full(n, float(b)), idx)
        if self.truth_theta is not None:
            for path, value in zip(layout.THETA, self.truth_theta):
                self.scalars(f"{path}/true", t_ns, ticks, np.full(n, float(value)), idx)

    def send_can(self, can: list[tuple]) -> None:
        flat = []
        for t, k, mapping in can:
            values: dict[str, float] = {}
            _flatten("", mapping, values)
            flat.append((t, k, values))
        t_ns, ticks, keys, values = _keyed(flat)
        t = t_ns.astype(np.int64) * 1e-9
        bitrate = self.can_bitrate_bps
        if bitrate and "bus_load" not in keys and "frames_received" in keys:
            total = values[:, keys.index("frames_received")]
            if "frames_sent" in keys:
                total = total + np.nan_to_num(values[:, keys.index("frames_sent")])
            prev_t = np.concatenate([[self._can_prev[0] if self._can_prev else np.nan], t[:-1]])
            prev_n = np.concatenate([[self._can_prev[1] if self._can_prev else np.nan], total[:-1]])
            with np.errstate(invalid="ignore", divide="ignore"):
                load = (total - prev_n) / (t - prev_t) * _CAN_FRAME_BITS / bitrate
            self._can_prev = (float(t[-1]), float(total[-1]))
            keys = [*keys, "bus_load"]
            values = np.column_stack([values, np.where(t > prev_t, load, np.nan)])
        idx = [rr.TimeColumn(layout.TIME, duration=t_ns), rr.TimeColumn(layout.TICK, sequence=ticks)]
        for j, key in enumerate(keys):
            v = values[:, j]
            if key == "bus_load":                    # a fraction, plotted in percent
                v = np.round(v * 100.0, 6)
            self.scalars(f"{layout.CAN}/{key}", t_ns, ticks, v, idx)

    def saturation(self, table: np.ndarray) -> None:
        """Events at each saturation onset and end (episodes apart by SATURATION_GAP_S)."""
        sat = table[:, _R_SAT] > 0.5
        t, u_un = table[:, _R_T], table[:, _R_UUN]
        on, last = self._sat_on, self._sat_last_t
        for i in np.flatnonzero(sat):
            ti = float(t[i])
            if not on or ti - last > SATURATION_GAP_S:
                if on:
                    self.events.append((last, "saturation over", "INFO"))
                self.saturation_onsets += 1
                text = (f"saturation: u_unsat = {u_un[i]:+.2f} V outside the valve range "
                        f"(onset {self.saturation_onsets})")
                self.events.append((ti, text, "WARN"))
                on = True
            last = ti
        if on and float(t[-1]) - last > SATURATION_GAP_S:
            self.events.append((last, "saturation over", "INFO"))
            on = False
        self._sat_on, self._sat_last_t = on, last

    def finish(self) -> None:
        """End of the run: close an open saturation episode and draw the box to the end."""
        if self._sat_on:
            self.events.append((self._sat_last_t, "saturation over (end of run)", "INFO"))
            self._sat_on = False
        if self.last_tick >= 0:
            self.send_bounds(np.array([self.last_t]), np.array([self.last_tick]))

    def send_events(self, events: list[tuple[float, str, str]]) -> None:
        if not events:
            return
        events = sorted(events, key=lambda e: e[0])
        self.send(layout.EVENTS, [rr.TimeColumn(layout.TIME, duration=_ns([e[0] for e in events]))],
                  rr.TextLog.columns(text=[e[1] for e in events], level=[e[2] for e in events]))

    def _send_arm(self, t: np.ndarray, ticks: np.ndarray, t_ns: np.ndarray, q: np.ndarray) -> None:
        g = self.geometry
        if g is None:
            return
        bins = np.floor(t * self.arm_rate_hz + 1e-6)   # at most one pose per 1/arm_rate_hz
        new = np.flatnonzero((bins > self._arm_bin) & np.isfinite(q))
        if new.size == 0:
            return
        keep = new[np.unique(bins[new], return_index=True)[1]]
        self._arm_bin = int(bins[keep[-1]])
        idx = [rr.TimeColumn(layout.TIME, duration=t_ns[keep]),
               rr.TimeColumn(layout.TICK, sequence=ticks[keep])]
        qk = q[keep]
        self.send(f"{layout.ARM}/boom", idx, rr.Transform3D.columns(quaternion=g.boom_quaternions(qk)))
        strips = g.cylinder_strips(qk).reshape(-1, 2, 3)
        self.send(f"{layout.ARM}/cylinder", idx,
                  rr.LineStrips3D.columns(strips=list(strips)).partition(np.full(len(keep), 2)))


class Telemetry:
    """One run's Rerun recording, fed by a control loop through :meth:`push`.

    The Rerun work runs in a worker process (``python -m hil.telemetry --worker``, niced)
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
        blueprint: the layout (default :func:`hil.blueprint.run_blueprint`).

    Raises:
        TelemetryError: a sink cannot be opened, or the worker does not start.
    """

    def __init__(self, config: TelemetryConfig, *, name: str, arm: Any = None,
                 area_ratio: float = math.nan,
                 theta_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
                 description: str | None = None, blueprint: rrb.Blueprint | None = None) -> None:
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
            ring_fd, self._ring = _open_ring(config.buffer_rows)
        except TelemetryError:
            self._stop_viewer()
            raise
        init = {"recording_id": self.recording_id, "name": name, "description": description,
                "blueprint": self.blueprint,
                "rrd_path": str(self.rrd_path) if self.rrd_path is not None else None,
                "urls": urls, "serve_port": port, "server_memory_limit": config.server_memory_limit,
                "geometry": dataclasses.astuple(geometry) if geometry is not None else None,
                "area_ratio": area_ratio, "theta_bounds": theta_bounds,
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
        _grow_pipe(self._fd)
        if self.rrd_path is not None:
            try:
                self.blueprint.save(layout.APPLICATION_ID, str(self.rrd_path.with_suffix(".rbl")))
            except (OSError, RuntimeError) as exc:
                self.errors.append(f"blueprint file: {exc}")

    # ------------------------------------------------------------------ the loop's side

    def push(self, sample: Any, command: Any, signals: Any, timing: Mapping[str, float] | None = None,
             can: Mapping[str, Any] | None = None, tick: int | None = None) -> None:
        """Write one period to the ring: a :class:`~hil.link.SensorSample`, the ValveCommand,
        the controller's signals (ArcSignals, PidSignals or None).

        ``timing`` maps names to values of this period (``*_s`` keys in seconds, shown in
        us; e.g. ``period_s``, ``jitter_s``, ``compute_s``, ``latency_s``, ``overruns``):
        the first key set pushed (at most :data:`MAX_TIMING_KEYS`) goes into the ring, any
        other through the pipe. ``can`` maps counter names (nested mappings allowed, e.g. a
        CAN link's ``stats()``) to counts, and ``bus_load`` to a fraction (shown in %);
        pass it every few periods, not every one: it is pickled and piped. ``tick`` is the
        loop's period index (default: a count of pushes). No Rerun call happens here, and
        nothing blocks; call it after the period's command went out.
        """
        n = self._n
        if n - self._taken >= self._capacity:
            if self._closed:
                return
            self._taken = _RING_INDEX.unpack_from(self._ring, 8)[0]
            if n - self._taken >= self._capacity:            # the worker is that far behind
                self.dropped_rows += 1
                return
        if tick is None:
            tick = self._tick + 1
        self._tick = tick
        t = sample.t_s
        truth = sample.truth
        if truth is not None:
            z_true = truth.z_rad
            if truth.theta is not self._truth_theta:
                self._truth_theta = truth.theta
                self._send(("truth", tuple(truth.theta)))
        else:
            z_true = math.nan
        if not timing:
            values = self._timing_nan
        elif len(timing) == self._timing_len:
            try:
                values = self._timing_get(timing) + self._timing_pad
            except KeyError:
                values = self._timing_other(t, tick, timing)
        else:
            values = self._timing_other(t, tick, timing)
        offset = _RING_HEADER + (n & self._mask) * _RING_ROW.size
        m = sample.measurement
        sat = 1.0 if command.saturated else 0.0
        # One pack_into with the attributes read in its arguments (0.6 us hot): building the
        # row as a tuple first cost 1.4 us.
        try:
            if type(signals) is ArcSignals:
                _pack_row(self._ring, offset, t, tick, m.q_rad, m.p1_pa, m.p2_pa, command.u_v, sat,
                          z_true, signals.q_d, signals.u_unsat, signals.u_a, signals.u_s,
                          signals.z_hat1, signals.z_hat2, signals.e1, signals.e2, signals.e3,
                          *signals.theta_hat, *values, n)
            else:
                if type(signals) is PidSignals:
                    q_d, u_un = signals.q_d, signals.u_unsat
                else:
                    q_d, u_un = math.nan, command.u_v
                _pack_row(self._ring, offset, t, tick, m.q_rad, m.p1_pa, m.p2_pa, command.u_v, sat,
                          z_true, q_d, u_un, *_NAN13, *values, n)
        except (struct.error, TypeError):                   # a timing value is not a number?
            if not self._push_without_timing(offset, sample, command, signals, z_true, tick, n):
                return
            if values is not self._timing_nan:
                self._send(("timing", t, tick, dict(timing)))
        _RING_INDEX.pack_into(self._ring, 0, n + 1)
        self._n = n + 1
        if can:
            self._send(("can", t, tick, can))

    def _push_without_timing(self, offset: int, sample: Any, command: Any, signals: Any,
                             z_true: float, tick: int, n: int) -> bool:
        """The slow path of a period whose row did not pack: again with NaN timing (the
        timing then goes through the pipe). False, with an error noted, if that fails too."""
        t, m = sample.t_s, sample.measurement
        if type(signals) is ArcSignals:
            terms = (signals.q_d, signals.u_unsat, signals.u_a, signals.u_s, signals.z_hat1,
                     signals.z_hat2, signals.e1, signals.e2, signals.e3, *signals.theta_hat)
        elif type(signals) is PidSignals:
            terms = (signals.q_d, signals.u_unsat, *_NAN13)
        else:
            terms = (math.nan, command.u_v, *_NAN13)
        try:
            _pack_row(self._ring, offset, t, tick, m.q_rad, m.p1_pa, m.p2_pa, command.u_v,
                      1.0 if command.saturated else 0.0, z_true, *terms, *self._timing_nan, n)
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
        """A :class:`hil.supervisor.SupervisorEvent` as an event (``Supervisor(on_event=...)``)."""
        level = "error" if str(ev.to_state) == "fault" else "info"
        self.event(ev.t_s, f"{ev.from_state} -> {ev.to_state} ({ev.reason}): {ev.message}", level)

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
        self._taken = _RING_INDEX.unpack_from(self._ring, 8)[0]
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
        takes without waiting. Past :data:`_MAX_OUT` queued bytes, or if it does not pickle,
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
            if len(self._out) + len(data) > _MAX_OUT and not block:
                self.dropped_bytes += len(data)
                return
            self._out += _FRAME_LEN.pack(len(data))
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


#: Length prefix of a pipe message.
_FRAME_LEN = struct.Struct("<I")


def _open_ring(rows: int) -> tuple[int, mmap.mmap]:
    """A shared ring of ``rows`` rows: an fd for the worker (memfd on Linux, else an unlinked
    temporary file) and this process's mapping of it."""
    size = _RING_HEADER + rows * _RING_ROW.size
    try:
        if hasattr(os, "memfd_create"):
            fd = os.memfd_create("hil-telemetry-ring")
        else:                                                   # pragma: no cover - macOS
            fd, name = tempfile.mkstemp(prefix="hil-telemetry-ring-")
            os.unlink(name)
        os.ftruncate(fd, size)
        ring = mmap.mmap(fd, size)
        # Touch every page now (a first write to a page faults, and in a VM at 1 kHz that was
        # a fault every 14 periods on the loop's time), with all-ones bytes: NaN doubles, so
        # that no row's sequence number matches before it is written. The header is zero.
        ones = b"\xff" * mmap.PAGESIZE
        for offset in range(0, size, mmap.PAGESIZE):
            end = min(size, offset + mmap.PAGESIZE)
            ring[offset:end] = ones[:end - offset]
        ring[:_RING_HEADER] = bytes(_RING_HEADER)
        return fd, ring
    except OSError as exc:
        raise TelemetryError(f"cannot create the telemetry buffer ({size} bytes): {exc}") from exc


def _grow_pipe(fd: int, size: int = 1 << 20) -> None:
    """Raise the pipe's capacity (Linux: F_SETPIPE_SZ) so bursts fit; best effort."""
    try:
        import fcntl
        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), size)
    except (ImportError, OSError):
        pass


def _start_worker(ring_fd: int) -> subprocess.Popen:
    """``python -m hil.telemetry --worker`` with this package importable; pipes both ways and
    the ring's fd inherited."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    try:
        return subprocess.Popen([sys.executable, "-m", "hil.telemetry", "--worker"],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
                                pass_fds=(ring_fd,))
    except OSError as exc:
        raise TelemetryError(f"cannot start the telemetry worker: {exc}") from exc


class _Worker:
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
        self.writer = _EntityWriter(self.rec, geometry=geometry, area_ratio=init["area_ratio"],
                                    theta_bounds=init["theta_bounds"],
                                    arm_rate_hz=init["arm_rate_hz"],
                                    can_bitrate_bps=init["can_bitrate_bps"])
        self.writer.log_static(init["description"])
        self.every = int(init["every"])
        self.interval_s = float(init["flush_interval_s"])
        rows = int(init["ring_rows"])
        fd = int(init["ring_fd"])
        try:
            self.ring = RingReader(mmap.mmap(fd, _RING_HEADER + rows * _RING_ROW.size), rows)
        finally:
            os.close(fd)
        self.timing_keys: tuple[str, ...] = ()
        self.held: np.ndarray | None = None          # rows waiting for their timing keys
        self.held_since = math.inf
        self.can: list[tuple] = []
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
                or not np.isfinite(rows[:, _NCOLS:_NCOLS + MAX_TIMING_KEYS]).any()):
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
        piped, self.timing = self.timing, []
        table = rows[:, :_NCOLS]
        every = self.every
        keep = table[:, _R_TICK].astype(np.int64) % every == 0 if every > 1 else slice(None)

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
            ring_timing = [(_ns(table[:, _R_T]), table[:, _R_TICK].astype(np.int64),
                            list(self.timing_keys), rows[:, _NCOLS:_NCOLS + k])]
            part("timing", lambda: w.send_timing(thin(ring_timing)))
        if piped:
            part("piped timing", lambda: w.send_timing(thin(_keyed_groups(piped))))
        if can:
            part("CAN counters", lambda: w.send_can(can))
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
        """Send every row written so far, in batches of at most _MAX_BATCH_ROWS; return how many."""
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


class RingReader:
    """The worker's side of the ring :class:`Telemetry` writes: rows in the layout ``_R_*``,
    the timing slots, the row's sequence number (written last); a header of two counters,
    rows written (the loop's) and rows taken (this reader's, which frees their slots).

    There is no memory fence: a row is complete once the write index covers it where
    stores become visible in program order (x86-64). On a weaker memory model (aarch64)
    the sequence-number check catches a row not yet written (the ring starts as NaN), not
    one whose number is visible before its other values.

    Args:
        buffer: the shared mapping (header and ``rows`` rows).
        rows: the ring's size.
    """

    def __init__(self, buffer: Any, rows: int) -> None:
        self.index = np.frombuffer(buffer, dtype=np.uint64, count=2)     # [written, taken]
        self.rows = np.frombuffer(buffer, dtype=np.float64, count=rows * _RING_COLS,
                                  offset=_RING_HEADER).reshape(rows, _RING_COLS)
        self.taken = int(self.index[1])

    @property
    def written(self) -> int:
        """Rows the loop has written so far."""
        return int(self.index[0])

    def take(self, written: int, limit: int = _MAX_BATCH_ROWS) -> np.ndarray:
        """Copy out up to ``limit`` rows of [taken, written), stopping at a row whose sequence
        number is not in place yet (written last, so a row seen half-written is left for the
        next call), and hand their slots back to the loop."""
        n = min(written - self.taken, limit)
        if n <= 0:
            return self.rows[:0].copy()
        cap = self.rows.shape[0]
        start = self.taken % cap
        stop = start + n
        if stop <= cap:
            rows = self.rows[start:stop].copy()
        else:
            rows = np.concatenate([self.rows[start:], self.rows[:stop - cap]])
        ok = rows[:, -1] == np.arange(self.taken, self.taken + n, dtype=np.float64)
        if not ok.all():
            rows = rows[:int(np.argmin(ok))]
        self.taken += len(rows)
        self.index[1] = self.taken
        return rows


def _keyed_groups(samples: list[tuple]) -> list[tuple]:
    """(t, tick, mapping) samples as :func:`_keyed` groups, one per run of the same keys."""
    groups: list[tuple] = []
    run: list[tuple] = []
    for sample in samples:
        if run and sample[2].keys() != run[-1][2].keys():
            groups.append(_keyed(run))
            run = []
        run.append(sample)
    if run:
        groups.append(_keyed(run))
    return groups


class _FrameReader:
    """Length-prefixed pickled messages from a file descriptor, read as they arrive."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.buffer = bytearray()
        self.eof = False
        self.errors: list[str] = []

    def read(self) -> list[Any]:
        """What one ``os.read`` brought, as whole messages (EOF sets :attr:`eof`)."""
        try:
            data = os.read(self.fd, 1 << 20)
        except BlockingIOError:
            return []
        except OSError:
            data = b""
        if not data:
            self.eof = True
        self.buffer += data
        out = []
        head = _FRAME_LEN.size
        while len(self.buffer) >= head:
            (n,) = _FRAME_LEN.unpack_from(self.buffer)
            if len(self.buffer) < head + n:
                break
            try:
                out.append(pickle.loads(bytes(self.buffer[head:head + n])))
            except Exception as exc:  # noqa: BLE001  one bad message must not stop the worker
                self.errors.append(f"message: {type(exc).__name__}: {exc}")
            del self.buffer[:head + n]
        return out

    def wait(self, timeout_s: float) -> bool:
        """Whether input is ready within ``timeout_s``."""
        ready, _, _ = select.select([self.fd], [], [], max(0.0, timeout_s))
        return bool(ready)


def _worker_main() -> int:
    """Serve one Telemetry: framed messages on stdin, the ring every flush interval, replies
    on stdout; "close" or EOF (the loop's process is gone) sends what is left and closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # Ctrl-C is the run's: close on its word
    try:
        os.nice(10)                                 # the control loop first for the CPU
    except (OSError, AttributeError):
        pass
    out = sys.stdout.buffer
    sys.stdout = sys.stderr                         # keep the reply channel clean
    reader = _FrameReader(sys.stdin.fileno())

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
        worker = _Worker(init)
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
            worker.batch(worker.ring.take(written), final=False)
            behind = worker.ring.written - worker.ring.taken
            # a loop faster than real time: take the next batch at once
            next_batch = now if behind >= _MAX_BATCH_ROWS // 2 else now + worker.interval_s


def _take(items: list) -> list:
    """Remove and return the items of a list (safe against a thread that only appends).

    ``del items[:n]`` is one operation under the GIL, and appends land after ``n``: no
    item is lost, unlike swapping the list for a new one under an appending thread.
    """
    n = len(items)
    taken = items[:n]
    del items[:n]
    return taken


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
        kwargs = {"arm": scenario.arm,
                  "area_ratio": scenario.cylinder.area2_m2 / scenario.cylinder.area1_m2,
                  "theta_bounds": (scenario.arc.theta_min, scenario.arc.theta_max)}
    return Telemetry(config, name=name, description=description, **kwargs)


def table_from_recording(recording: Any, period_s: float) -> np.ndarray:
    """A :class:`hil.recording.Recording` in the writer's row layout; tick = t / period."""
    cols = []
    for name in _RECORDING_COLUMNS:
        if name is None:
            cols.append(np.rint(recording["t_s"] / period_s))
        else:
            cols.append(recording[name])
    return np.stack(cols, axis=1).astype(float)


def write_study_rrd(path: Path, outcomes: Iterable[Any], scenario: Any, *,
                    name: str = "paper", every_tracking: int = 2, every: int = 10) -> Path:
    """One recording of a study's runs (:class:`hil.study.RunOutcome` with recordings).

    Each run goes under ``/CASE/epsEPS/CONTROLLER`` with the run layout (no 3D arm), its
    saturation onsets and a summary as events; the blueprint overlays the controllers of
    each (case, eps). q, q_d and e keep every ``every_tracking``-th row of the outcome's
    recording (2 ms in the study, whose recordings have 1 ms rows), the other series every
    ``every``-th (10 ms), and saturation is found on every row: the 12 runs of 20 s take
    about 30 MB. Written with a footer; ``.rbl`` beside it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    runs = [o for o in outcomes if o.recording is not None and len(o.recording)]
    groups: list[tuple[str, str]] = []
    controllers: list[str] = []
    for o in runs:
        g = (o.spec.case, layout.eps_label(o.spec.eps_m))
        if g not in groups:
            groups.append(g)
        if o.spec.controller not in controllers:
            controllers.append(o.spec.controller)
    blueprint = layout.study_blueprint(groups, controllers)
    rec = rr.RecordingStream(layout.APPLICATION_ID, recording_id=uuid.uuid4().hex)
    try:
        rec.set_sinks(rr.FileSink(str(path), write_footer=True))
        rec.send_recording_name(name)
        rec.send_blueprint(blueprint)
        period = scenario.timing.control_period_s
        ratio = scenario.cylinder.area2_m2 / scenario.cylinder.area1_m2
        for o in runs:
            s = o.spec
            run_scenario = scenario.with_valve(s.eps_m, s.valve_mode)
            w = _EntityWriter(rec, f"/{s.case}/{layout.eps_label(s.eps_m)}/{s.controller}",
                              geometry=None, area_ratio=ratio, label=s.controller,
                              color=CONTROLLER_COLORS.get(s.controller),
                              theta_bounds=None if s.controller == "PID" else
                              (scenario.arc.theta_min, scenario.arc.theta_max))
            if s.controller != "PID":
                w.truth_theta = run_scenario.truth.theta(run_scenario.valve)
            w.log_static()
            table = table_from_recording(o.recording, period)
            w.send_tracking(table[::every_tracking])
            w.saturation(table)
            w.send_table(table[::every], tracking=False, saturation=False)
            w.last_t, w.last_tick = float(table[-1, _R_T]), int(table[-1, _R_TICK])
            w.finish()
            m = o.metrics
            summary = (f"{s.label()}: RMS e = {m['rms_deg']:.4g} deg, max |e| = "
                       f"{m['max_abs_deg']:.4g} deg, saturated {o.saturated_fraction:.1%} of the periods")
            w.events.append((w.last_t, summary, "INFO"))
            w.send_events(w.events)
        rec.flush(timeout_sec=60.0)
    finally:
        rec.disconnect()
    blueprint.save(layout.APPLICATION_ID, str(path.with_suffix(".rbl")))
    return path


# --------------------------------------------------------------------------- .rrd files


def _reader(path: Path):
    import rerun.chunk as rc
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")    # "no footer": expected of a live or killed file
        try:
            return rc.RrdReader(str(path))
        except (RuntimeError, OSError, ValueError) as exc:
            raise TelemetryError(f"cannot read {path}: {exc}") from exc


def optimize_rrd(path: Path, blueprint: rrb.Blueprint | None = None) -> None:
    """Rewrite ``path`` compacted (``OptimizationProfile.LIVE``) with a footer, in place.

    The recording keeps its application and recording id; ``blueprint`` is sent with it
    (the file's own blueprint store is not carried over).
    """
    import rerun.chunk as rc
    path = Path(path)
    reader = _reader(path)
    recordings = reader.recordings()
    if not recordings:
        return
    entry = recordings[0]
    store = reader.stream(store=entry).collect(optimize=rc.OptimizationProfile.LIVE)
    tmp = path.with_name(path.name + ".tmp")
    out = rr.RecordingStream(entry.application_id, recording_id=entry.recording_id,
                             send_properties=False)
    try:
        out.set_sinks(rr.FileSink(str(tmp), write_footer=True))
        if blueprint is not None:
            out.send_blueprint(blueprint)
        out.send_chunks(store)
        out.flush(timeout_sec=60.0)
    finally:
        out.disconnect()
    os.replace(tmp, path)


def recover_rrd(path: Path, out: Path) -> int:
    """Copy to ``out`` the complete frames of ``path`` (a file cut by a kill); return its bytes.

    An .rrd is a 12-byte stream header ("RRF2", version, options) and frames of a
    16-byte header (kind, payload length; little-endian u64) and the payload; a kill can
    leave the last frame short, and the reader then refuses the whole file.
    """
    data = Path(path).read_bytes()
    off = 0
    end = 0
    while off + 12 <= len(data):
        if data[off:off + 4] == b"RRF2":
            off += 12
            end = off
            continue
        if off + 16 > len(data):
            break
        _kind, length = struct.unpack_from("<QQ", data, off)
        if off + 16 + length > len(data):
            break
        off += 16 + length
        end = off
    Path(out).write_bytes(data[:end])
    return end


@dataclass
class EntityData:
    """One entity's temporal scalars (or text) read back from an .rrd."""

    time_s: np.ndarray
    tick: np.ndarray | None
    values: np.ndarray            # (n,) or (n, k) floats; for text, an object array
    components: set[str] = field(default_factory=set)


def read_rrd(path: Path, *, recover: bool = True) -> dict[str, EntityData]:
    """Every temporal entity of the first recording in ``path``: time (s), tick and values.

    Scalars come back as floats ((n,) or (n, k)), TextLog as strings, anything else
    (transforms, line strips) with its time and component names only. A file cut short
    by a kill is read up to its last complete frame when ``recover`` is set.

    Raises:
        TelemetryError: the file cannot be read.
    """
    path = Path(path)
    try:
        chunks = list(_reader(path).stream())
    except (TelemetryError, RuntimeError) as exc:
        if not recover:
            raise TelemetryError(f"cannot read {path}: {exc}") from exc
        with tempfile.TemporaryDirectory() as tmp:
            fixed = Path(tmp) / path.name
            recover_rrd(path, fixed)
            try:
                chunks = list(_reader(fixed).stream())
            except RuntimeError as exc:
                raise TelemetryError(f"cannot read {path}: {exc}") from exc
    parts: dict[str, list] = {}
    for chunk in chunks:
        if chunk.is_static or chunk.num_rows == 0 or layout.TIME not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        t = batch.column(layout.TIME).cast("int64").to_numpy() * 1e-9
        tick = batch.column(layout.TICK).to_numpy() if layout.TICK in names else None
        comps = {n for n in names if ":" in n}
        if "Scalars:scalars" in names:
            values = _list_values(batch.column("Scalars:scalars"))
        elif "TextLog:text" in names:
            values = np.array([v[0] if v else "" for v in batch.column("TextLog:text").to_pylist()],
                              dtype=object)
        else:
            values = np.full(len(t), np.nan)
        parts.setdefault(chunk.entity_path, []).append((t, tick, values, comps))
    out: dict[str, EntityData] = {}
    for entity, pieces in parts.items():
        t = np.concatenate([p[0] for p in pieces])
        order = np.argsort(t, kind="stable")
        ticks = [p[1] for p in pieces]
        tick = np.concatenate(ticks)[order] if all(x is not None for x in ticks) else None
        values = np.concatenate([p[2] for p in pieces])[order]
        out[entity] = EntityData(t[order], tick, values, set().union(*(p[3] for p in pieces)))
    return out


def _list_values(column: Any) -> np.ndarray:
    lengths = column.value_lengths().to_numpy(zero_copy_only=False)
    flat = column.flatten().to_numpy(zero_copy_only=False).astype(float)
    k = int(lengths.max()) if len(lengths) else 1
    if k == 1 and np.all(lengths == 1):
        return flat
    if np.all(lengths == k):
        return flat.reshape(-1, k)
    out = np.full((len(lengths), k), np.nan)
    pos = 0
    for i, n in enumerate(lengths):
        out[i, :n] = flat[pos:pos + n]
        pos += n
    return out


def rrd_stores(path: Path) -> tuple[int, int]:
    """(recordings, blueprints) in ``path``."""
    reader = _reader(Path(path))
    return len(reader.recordings()), len(reader.blueprints())


if __name__ == "__main__" and sys.argv[1:] == ["--worker"]:
    sys.exit(_worker_main())
