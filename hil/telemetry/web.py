"""Rerun's web viewer served from this machine, for review without a screen (``--web``).

One ``rerun --serve-web`` process (the viewer binary of rerun-sdk) loads the ``.rrd`` and
the ``.rbl`` beside it, holds them in its gRPC server and serves the web viewer over HTTP;
both bind 127.0.0.1 only. The browser loads the viewer from the HTTP port and then reads
the recording from the gRPC port, so a remote browser needs both ports forwarded
(:meth:`WebViewer.ssh_hint`). Stopping it (Ctrl-C) terminates the process and waits for it.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import tempfile
import threading
import time
import urllib.parse
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from hil.errors import TelemetryError
from hil.telemetry.viewer import free_port, last_line, viewer_executable

#: The only address the web viewer binds.
HOST = "127.0.0.1"
#: Rerun's default web-viewer port; the gRPC server takes the next one unless told otherwise.
DEFAULT_WEB_PORT = 9090


@dataclass(frozen=True)
class WebPorts:
    """The two ports of a served web viewer on 127.0.0.1: HTTP (the viewer) and gRPC (the data)."""

    web: int
    grpc: int

    @classmethod
    def choose(cls, web: int | None = DEFAULT_WEB_PORT, grpc: int | None = None) -> WebPorts:
        """``web`` (0 or None: a free port) and ``grpc`` (None: ``web + 1``, or a free port when
        ``web`` was 0), each checked free on 127.0.0.1.

        Raises:
            TelemetryError: a port is out of range, taken, or both are the same.
        """
        web_port = web or free_port()
        grpc_port = grpc if grpc else (web_port + 1 if web else free_port())
        for name, port in (("web viewer", web_port), ("gRPC", grpc_port)):
            if not 0 < port < 65536:
                raise TelemetryError(f"the {name} port {port} is not a TCP port (1..65535)")
            if not port_is_free(port):
                raise TelemetryError(f"the {name} port {port} on {HOST} is taken (another "
                                     f"'hil review --web'?); choose another with --port/--grpc-port")
        if web_port == grpc_port:
            raise TelemetryError(f"the web viewer and gRPC ports are the same ({web_port})")
        return cls(web_port, grpc_port)


def add_web_arguments(p: argparse.ArgumentParser) -> None:
    """``--web``, ``--port P`` and ``--grpc-port G`` (``hil review``, ``hil compare``)."""
    g = p.add_argument_group("web viewer (no display needed)")
    g.add_argument("--web", action="store_true",
                   help="serve Rerun's web viewer on 127.0.0.1 and print its URL, until Ctrl-C")
    g.add_argument("--port", type=int, default=DEFAULT_WEB_PORT, metavar="P",
                   help=f"the web viewer's HTTP port on 127.0.0.1 (default {DEFAULT_WEB_PORT}; "
                        "0: a free one)")
    g.add_argument("--grpc-port", type=int, default=None, metavar="G",
                   help="the port the page reads the recording from (default P + 1)")


def web_ports_from_args(args: argparse.Namespace) -> WebPorts:
    """The ports :func:`add_web_arguments` asked for, checked free.

    Raises:
        TelemetryError: see :meth:`WebPorts.choose`.
    """
    return WebPorts.choose(args.port, args.grpc_port)


def port_is_free(port: int) -> bool:
    """Whether ``port`` can be bound on 127.0.0.1 now (no one listens on it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # as the server binds (SO_REUSEADDR): a port left in TIME_WAIT by the last server is free
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((HOST, port))
        except OSError:
            return False
    return True


@dataclass
class WebViewer:
    """A web viewer started by :func:`start_web_viewer`."""

    process: subprocess.Popen
    ports: WebPorts
    log_path: Path

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://{HOST}:{self.ports.grpc}/proxy"

    @property
    def url(self) -> str:
        """The page to open: the viewer, told where the recording is."""
        return f"http://{HOST}:{self.ports.web}/?url={urllib.parse.quote(self.grpc_url, safe='')}"

    def ssh_hint(self, host: str = "user@rig-pc") -> str:
        """How to reach it from another machine: forward both ports, then open :attr:`url` there."""
        w, g = self.ports.web, self.ports.grpc
        return f"ssh -N -L {w}:{HOST}:{w} -L {g}:{HOST}:{g} {host}"

    def error_line(self) -> str:
        """The server's last non-empty line of output (why it stopped)."""
        return last_line(self.log_path)

    def stop(self, timeout_s: float = 10.0) -> int:
        """Stop the server (SIGINT, then SIGKILL after ``timeout_s``) and return its status;
        safe to call twice."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.log_path.unlink(missing_ok=True)
        return self.process.returncode

    def __enter__(self) -> WebViewer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def start_web_viewer(paths: Iterable[Path], ports: WebPorts | None = None, *,
                     startup_s: float = 20.0, memory_limit: str = "50%") -> WebViewer:
    """Serve ``paths`` (.rrd and .rbl files) in Rerun's web viewer on 127.0.0.1; returns once
    both ports accept connections. Needs no display.

    Raises:
        TelemetryError: no viewer binary, a port taken, or the server failed to start.
    """
    ports = ports or WebPorts.choose()
    exe = viewer_executable()
    cmd = [exe, "--serve-web", "--bind", HOST, "--port", str(ports.grpc),
           "--web-viewer-port", str(ports.web), "--server-memory-limit", memory_limit,
           *(str(p) for p in paths)]
    fd, log_name = tempfile.mkstemp(prefix="rerun-web-", suffix=".log")
    with os.fdopen(fd, "w") as log:
        try:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                    start_new_session=True)
        except OSError as exc:
            raise TelemetryError(f"cannot start the Rerun web viewer {exe}: {exc}") from exc
    viewer = WebViewer(proc, ports, Path(log_name))
    waiting = {ports.web, ports.grpc}
    deadline = time.monotonic() + startup_s
    while waiting and time.monotonic() < deadline:
        if proc.poll() is not None:
            line = viewer.error_line()
            viewer.stop()
            raise TelemetryError(f"the Rerun web viewer exited at start-up (status "
                                 f"{proc.returncode}): {line or 'no output'}")
        for port in list(waiting):
            try:
                with socket.create_connection((HOST, port), timeout=0.2):
                    waiting.discard(port)
            except OSError:
                pass
        time.sleep(0.05)
    if waiting:
        viewer.stop()
        raise TelemetryError(f"the Rerun web viewer did not open port(s) "
                             f"{', '.join(map(str, sorted(waiting)))} within {startup_s:g} s")
    return viewer


class _Stop(Exception):
    """SIGTERM while serving: stop as on Ctrl-C."""


def _raise_stop(signum, frame) -> None:
    raise _Stop


def serve_web(paths: Iterable[Path], ports: WebPorts | None = None, *, emit: Callable[[str], None] = print,
              prog: str = "hil review") -> None:
    """Serve ``paths`` in the web viewer until Ctrl-C or SIGTERM (or the server stops), printing
    the URL and how to reach it over SSH; Ctrl-C stops the server and returns. The server runs
    in a session of its own, so it is this function that stops it, never left behind.

    Raises:
        TelemetryError: the server could not start, or stopped on its own with an error.
    """
    paths = list(paths)
    viewer = start_web_viewer(paths, ports)
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _raise_stop)
    try:
        with viewer:
            emit(f"{prog}: serving {', '.join(str(p) for p in paths)}")
            emit(f"{prog}: web viewer at {viewer.url}")
            emit(f"{prog}: from another machine, forward both ports (viewer {viewer.ports.web}, "
                 f"data {viewer.ports.grpc}):")
            emit(f"    {viewer.ssh_hint()}")
            emit("  then open the same URL there; Ctrl-C here stops the server")
            try:
                status = viewer.process.wait()
            except (KeyboardInterrupt, _Stop):
                viewer.stop()
                emit(f"{prog}: stopped")
                return
            line = viewer.error_line()
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if status != 0:
        raise TelemetryError(f"the Rerun web viewer exited with status {status}: {line or 'no output'}")
