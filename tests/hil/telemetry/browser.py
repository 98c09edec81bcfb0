"""Helper of the web-viewer tests: headless Chromium driven over its DevTools protocol.

Chromium (Debian's ``chromium``, which ``.ci/run`` installs) runs headless with a new
profile, no network of its own (no sync, updates, QUIC or background requests) and its
DevTools endpoint on 127.0.0.1; Rerun's web viewer draws with WebGL through SwiftShader
(software). A test gets a screenshot as an RGB array and counts the pixels of a series'
colour in the plot panes: the viewer with its blueprint but no data draws empty panes
(none of a series' colours), so the colour shows that the recording's data were drawn.

Without Chromium a test skips, with the reason; in CI (``CI`` set when the tests were
collected: the telemetry fixtures set it for Rerun's analytics later) it fails instead.
"""

from __future__ import annotations

import base64
import io
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

#: Whether the suite runs in CI, read at import (before any fixture sets CI for Rerun).
IN_CI = bool(os.environ.get("CI"))
CHROMIUM_PATHS = ("/usr/bin/chromium", "chromium", "chromium-browser")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-default-apps", "--disable-extensions", "--mute-audio",
         "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
         "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0")


def chromium_or_skip() -> str:
    """The Chromium binary; skips the test without one (fails it in CI)."""
    for name in CHROMIUM_PATHS:
        found = shutil.which(name)
        if found:
            return found
    reason = ("no chromium for the web-viewer test (apt-get install -y --no-install-recommends "
              "chromium)")
    if IN_CI:
        pytest.fail(f"{reason}: CI must install it (.ci/run)")
    pytest.skip(reason)


class Browser:
    """Headless Chromium with one page, driven over DevTools (``with Browser() as b``)."""

    def __init__(self, width: int = 800, height: int = 600, startup_s: float = 20.0) -> None:
        import websocket

        exe = chromium_or_skip()
        self._dir = Path(tempfile.mkdtemp(prefix="hil-chromium-"))
        self._log = open(self._dir / "chromium.log", "wb")
        self.proc = subprocess.Popen(
            [exe, *FLAGS, f"--user-data-dir={self._dir / 'profile'}",
             f"--window-size={width},{height}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=self._log, stderr=self._log)
        try:
            port = self._devtools_port(startup_s)
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                targets = json.load(r)
            page = next(t for t in targets if t["type"] == "page")
            self.devtools_port = port
            self._ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=30,
                                                   suppress_origin=True)
        except BaseException:
            self.close()
            raise
        self._id = 0
        self.events: list[str] = []
        self.call("Page.enable")

    def _devtools_port(self, startup_s: float) -> int:
        """The DevTools port Chromium picked (it writes ``DevToolsActivePort`` in its profile)."""
        active = self._dir / "profile" / "DevToolsActivePort"
        deadline = time.monotonic() + startup_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"chromium exited at start-up ({self.proc.returncode}): "
                                     f"{(self._dir / 'chromium.log').read_text(errors='replace')[-500:]}")
            try:
                lines = active.read_text().split()
                if lines:
                    return int(lines[0])
            except (OSError, ValueError):
                pass
            time.sleep(0.05)
        raise AssertionError(f"chromium wrote no DevTools port within {startup_s:g} s")

    def call(self, method: str, **params) -> dict:
        """One DevTools command; its result (events in between are kept in :attr:`events`)."""
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            message = json.loads(self._ws.recv())
            if message.get("id") == self._id:
                if "error" in message:
                    raise AssertionError(f"{method}: {message['error']}")
                return message.get("result", {})
            if "method" in message:
                self.events.append(message["method"])

    def navigate(self, url: str, timeout_s: float = 30.0) -> None:
        """Open ``url`` and wait for its load event (the page is attached again after it)."""
        self.events.clear()
        self.call("Page.navigate", url=url)
        deadline = time.monotonic() + timeout_s
        while "Page.loadEventFired" not in self.events:
            if time.monotonic() > deadline:
                raise AssertionError(f"{url} did not load within {timeout_s:g} s")
            self._ws.settimeout(max(0.1, deadline - time.monotonic()))
            try:
                message = json.loads(self._ws.recv())
            finally:
                self._ws.settimeout(30)
            if "method" in message:
                self.events.append(message["method"])

    def screenshot(self) -> np.ndarray:
        """The page as an (h, w, 3) uint8 RGB array."""
        import matplotlib.image as mpimg

        png = base64.b64decode(self.call("Page.captureScreenshot", format="png",
                                                  optimizeForSpeed=True)["data"])
        rgba = mpimg.imread(io.BytesIO(png), format="png")
        return np.rint(rgba[:, :, :3] * 255).astype(np.uint8)

    def close(self) -> None:
        ws = getattr(self, "_ws", None)
        if ws is not None:
            ws.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def plot_region(img: np.ndarray, right: float = 0.6) -> np.ndarray:
    """The plot panes of a screenshot: below the top bar, above the time panel, left of
    ``right`` (the fraction of the width the time series take in both blueprints)."""
    h, w, _ = img.shape
    return img[int(0.05 * h):int(0.93 * h), :int(right * w)]


def color_pixels(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 30) -> int:
    """Pixels of ``img`` within ``tol`` of ``rgb`` in every channel."""
    return int((np.abs(img.astype(int) - np.array(rgb)).max(axis=2) <= tol).sum())


def wait_for_colors(browser: Browser, url: str, colors: list[tuple[int, int, int]], *,
                    min_pixels: int = 150, timeout_s: float = 60.0) -> tuple[np.ndarray, list[int]]:
    """Open ``url`` and screenshot it until the plot panes show ``min_pixels`` of each colour;
    returns the last screenshot and the counts (the caller asserts them). A screenshot of
    the software-rendered viewer takes about a second on an idle machine, several on a busy
    one: the loop polls no faster than that."""
    browser.navigate(url)
    deadline = time.monotonic() + timeout_s
    while True:
        img = browser.screenshot()
        counts = [color_pixels(plot_region(img), c) for c in colors]
        if all(n >= min_pixels for n in counts) or time.monotonic() > deadline:
            return img, counts
        time.sleep(1.0)


class ServedCommand:
    """``hil ARGS`` (a ``--web`` command) in a child process, until it prints its viewer URL.

    :meth:`interrupt` sends Ctrl-C (SIGINT) and returns the exit status; its output lines are
    in :attr:`lines`.
    """

    URL = re.compile(r"web viewer at (http://127\.0\.0\.1:\d+/\S*)")

    def __init__(self, args: list[str], timeout_s: float = 60.0) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.cli", *args], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        self.lines: list[str] = []
        self._queue: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.url = self._wait_url(timeout_s)

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def _wait_url(self, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            if line is None:
                break
            self.lines.append(line)
            match = self.URL.search(line)
            if match:
                return match.group(1)
        self.interrupt()
        raise AssertionError("no web viewer URL printed:\n" + "\n".join(self.lines))

    def interrupt(self, timeout_s: float = 20.0) -> int:
        """Ctrl-C; the exit status (the rest of the output read into :attr:`lines`)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError("the command did not stop on Ctrl-C") from None
        while True:
            try:
                line = self._queue.get(timeout=5)
            except queue.Empty:
                break
            if line is None:
                break
            self.lines.append(line)
        return self.proc.returncode

    def __enter__(self) -> ServedCommand:
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.interrupt()
