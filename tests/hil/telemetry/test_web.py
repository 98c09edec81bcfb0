"""Tests for hil/telemetry/web.py: the web viewer's ports (127.0.0.1 only, P and P + 1, taken
ones refused), its URL and SSH line, and the server started, serving and stopped cleanly.

The browser tests (the recording drawn in headless Chromium) are those of the commands:
tests/hil/commands/test_review.py and test_compare.py.
"""

from __future__ import annotations

import socket
import urllib.request
from pathlib import Path

import pytest

from hil.errors import TelemetryError
from hil.telemetry.viewer import free_port, review_paths
from hil.telemetry.web import WebPorts, WebViewer, port_is_free, start_web_viewer
from tests.hil.telemetry.support import listen_address


def test_ports_are_p_and_p_plus_one_on_loopback_and_a_taken_one_is_refused():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        with pytest.raises(TelemetryError, match=f"port {taken} on 127.0.0.1 is taken"):
            WebPorts.choose(taken)
        assert not port_is_free(taken)
    free = WebPorts.choose(0)
    assert free.web != free.grpc and port_is_free(free.web) and port_is_free(free.grpc)
    port = free_port()
    if port_is_free(port + 1):
        assert WebPorts.choose(port) == WebPorts(port, port + 1)
    assert WebPorts.choose(port, free.grpc) == WebPorts(port, free.grpc)
    with pytest.raises(TelemetryError, match="not a TCP port"):
        WebPorts.choose(70000)
    with pytest.raises(TelemetryError, match="the same"):
        WebPorts.choose(port, port)


def test_the_url_points_the_viewer_at_the_grpc_port_and_ssh_forwards_both():
    viewer = WebViewer(process=None, ports=WebPorts(9090, 9091), log_path=Path("unused"))
    assert viewer.url == "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9091%2Fproxy"
    assert viewer.ssh_hint() == "ssh -N -L 9090:127.0.0.1:9090 -L 9091:127.0.0.1:9091 user@rig-pc"


def test_a_server_that_fails_at_start_up_says_why(tmp_path, monkeypatch):
    fake = tmp_path / "rerun"
    fake.write_text("#!/bin/sh\necho 'Address already in use (os error 98)' >&2\nexit 3\n")
    fake.chmod(0o755)
    monkeypatch.setenv("RERUN_CLI_PATH", str(fake))
    with pytest.raises(TelemetryError, match=r"exited at start-up \(status 3\): Address already in use"):
        start_web_viewer([tmp_path / "x.rrd"], WebPorts.choose(0))


def test_the_web_viewer_serves_the_run_on_loopback_and_stops_cleanly(arcbf_run):
    rrd = arcbf_run[0]
    paths = review_paths(rrd)
    assert paths == [rrd, rrd.with_suffix(".rbl")]
    viewer = start_web_viewer(paths, WebPorts.choose(0))
    try:
        assert listen_address(viewer.ports.web) == "127.0.0.1"
        assert listen_address(viewer.ports.grpc) == "127.0.0.1"
        args = viewer.process.args
        assert args[args.index("--bind") + 1] == "127.0.0.1" and str(rrd) in args
        with urllib.request.urlopen(f"http://127.0.0.1:{viewer.ports.web}/", timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
    finally:
        status = viewer.stop()
    assert viewer.process.poll() is not None and status == viewer.stop()     # twice is fine
    assert port_is_free(viewer.ports.web) and port_is_free(viewer.ports.grpc)
    assert not viewer.log_path.exists()
