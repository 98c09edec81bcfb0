"""The python-can-remote hub on loopback: two processes on one CAN bus without kernel CAN.

``remote_hub()`` starts ``python -m hil.can.hub_server -i virtual -H 127.0.0.1 -p PORT``
(python-can-remote's server, its per-receiver frame copy cheaper: :mod:`hil.can.hub_server`)
on a free port, waits until it accepts connections and always stops it on exit; clients use
``can.Bus(interface="remote", channel="ws://127.0.0.1:PORT/")``. Used by ``hil bench-hil``
and the cross-process tests. It never binds anything but 127.0.0.1.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from hil.errors import TransportError

HUB_HOST = "127.0.0.1"
"""The hub listens on loopback only."""

REPO_ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HUB_HOST, 0))
        return s.getsockname()[1]


def child_env() -> dict[str, str]:
    """Environment of a child Python process: this source tree importable."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p)
    return env


def wait_for_port(port: int, timeout_s: float, proc: subprocess.Popen | None = None) -> None:
    """Poll until 127.0.0.1:``port`` accepts TCP connections.

    Raises:
        TransportError: ``proc`` exited first, or nothing listened within ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if proc is not None and proc.poll() is not None:
            raise TransportError(f"the hub exited with status {proc.returncode} before listening")
        try:
            with socket.create_connection((HUB_HOST, port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TransportError(f"nothing listens on {HUB_HOST}:{port} after {timeout_s} s") from None
            time.sleep(0.05)


def stop_process(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """SIGTERM ``proc``, then SIGKILL if it does not exit in time."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)


def set_fifo(pid: int, priority: int) -> bool:
    """Put process ``pid``'s main thread (and the threads it creates later) in SCHED_FIFO."""
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError):
        return False


@contextlib.contextmanager
def remote_hub(log_path: Path | None = None, timeout_s: float = 15.0,
               rt_priority: int | None = None,
               cores: frozenset[int] | None = None) -> Iterator[str]:
    """``python -m hil.can.hub_server -i virtual -H 127.0.0.1 -p PORT``; yields ``ws://127.0.0.1:PORT/``.

    ``rt_priority``: the hub in SCHED_FIFO at it; ``cores``: the hub's affinity (off the core
    of a pinned loop). The hub is killed on exit, whatever happens.
    """
    port = free_port()
    out = open(log_path, "wb") if log_path is not None else subprocess.DEVNULL
    proc = subprocess.Popen([sys.executable, "-m", "hil.can.hub_server", "-i", "virtual", "-H", HUB_HOST,
                             "-p", str(port)], stdout=out, stderr=subprocess.STDOUT, env=child_env())
    try:
        if rt_priority:
            set_fifo(proc.pid, rt_priority)
        if cores:                                   # off a pinned loop's core
            try:
                os.sched_setaffinity(proc.pid, cores)
            except (AttributeError, OSError):
                pass
        wait_for_port(port, timeout_s, proc)
        yield f"ws://{HUB_HOST}:{port}/"
    finally:
        stop_process(proc)
        if log_path is not None:
            out.close()
