"""Tests for hil/telemetry/worker.py: a server on loopback gets the run, a hosted server binds
loopback only, the worker runs below the loop (nice; SCHED_IDLE when asked).
"""

from __future__ import annotations

import os
import signal
import subprocess
import time

from hil.loops.offline import run_offline
from hil.telemetry import (
    Telemetry,
    TelemetryConfig,
    free_port,
    open_telemetry,
    read_rrd,
)
from hil.telemetry import blueprint as layout
from hil.telemetry.viewer import viewer_executable
from hil.telemetry.worker import WORKER_NICE
from tests.hil.telemetry.support import listen_address, wait_port


def test_connect_streams_a_run_to_a_server_on_loopback(paper, tmp_path):
    port = free_port()
    saved = tmp_path / "server.rrd"
    server = subprocess.Popen([viewer_executable(), "--serve-grpc", "--bind", "127.0.0.1", "--port",
                               str(port), "--save", str(saved)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_port(port)
        cfg = TelemetryConfig(connect_url=f"rerun+http://127.0.0.1:{port}/proxy")
        with open_telemetry(cfg, name="connected", scenario=paper) as tel:
            run_offline(paper, paper.case("case1"), "PID", 0.5, telemetry=tel)
        time.sleep(0.5)
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(20)
    data = read_rrd(saved)
    assert len(data[layout.E].time_s) == 1001
    assert f"{layout.THETA[0]}/hat" not in data and f"{layout.THETA[0]}/min" not in data   # PID


def test_serve_grpc_binds_loopback_only(paper):
    port = free_port()
    with Telemetry(TelemetryConfig(serve_grpc_port=port), name="served") as tel:
        wait_port(port)
        assert listen_address(port) == "127.0.0.1"
        assert tel.serve_url == f"rerun+http://127.0.0.1:{port}/proxy"


def test_the_worker_runs_below_the_loop_and_idle_under_a_loop_without_fifo(tmp_path):
    with Telemetry(TelemetryConfig(rrd_path=tmp_path / "run.rrd"), name="idle") as tel:
        assert os.sched_getscheduler(tel.worker_pid) == os.SCHED_OTHER
        assert os.getpriority(os.PRIO_PROCESS, tel.worker_pid) - os.nice(0) == WORKER_NICE
        assert tel.idle_worker()
        assert os.sched_getscheduler(tel.worker_pid) == os.SCHED_IDLE
    assert os.sched_getscheduler(0) == os.SCHED_OTHER               # the loop's process untouched
    assert not tel.idle_worker()                                    # gone: nothing to set, no error
