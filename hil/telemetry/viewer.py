"""The Rerun viewer as a process of its own, its gRPC server bound to 127.0.0.1 (the web
viewer, for a machine without a screen, is :mod:`.web`)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from hil.errors import TelemetryError
from hil.telemetry.rrd import readable_copy


def last_line(log_path: Path) -> str:
    """A process's last non-empty line of output in ``log_path`` (why it stopped), at most
    300 characters; "" if there is none."""
    try:
        lines = [ln.strip() for ln in log_path.read_text(errors="replace").splitlines()]
    except OSError:
        return ""
    lines = [ln for ln in lines if ln]
    return lines[-1][-300:] if lines else ""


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
        return last_line(self.log_path)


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



def review_paths(rrd: Path, emit=print, prog: str = "hil review") -> list[Path]:
    """What a viewer opens for ``rrd``: the file (a repaired copy if a kill cut it) and the
    ``.rbl`` beside it, if there is one."""
    paths = [Path(rrd)]
    rbl = paths[0].with_suffix(".rbl")
    if rbl.exists():
        paths.append(rbl)
    fixed = readable_copy(paths[0])
    if fixed is not None:
        emit(f"{prog}: {rrd} ends in a partial frame (killed run?); opening a repaired copy "
             f"{fixed}")
        paths[0] = fixed
    return paths


def review(rrd: Path, emit=print) -> None:
    """Open ``rrd`` (and its ``.rbl`` beside it) in a viewer and wait for it to close; a file
    cut by a kill is opened as a repaired copy (``hil review``).

    Raises:
        TelemetryError: no display or viewer, or the viewer exited with an error.
    """
    paths = review_paths(rrd, emit)
    viewer = start_viewer(paths)
    emit(f"hil review: viewer pid {viewer.process.pid} on {', '.join(str(p) for p in paths)}")
    status = viewer.process.wait()
    if status != 0:
        raise TelemetryError(f"the Rerun viewer exited with status {status}: "
                             f"{viewer.error_line() or 'no output'}")
    viewer.log_path.unlink(missing_ok=True)
