"""Tests for hil/telemetry/client.py, the loop's side: nothing built when disabled, compaction at
close, durability under SIGKILL, a full ring, a dead worker, odd timing keys, a loop faster
than the logger.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from controller.errors import ConfigError
from controller.types import Measurement, ValveCommand
from hil.loops.inprocess import InProcessLink
from hil.loops.link import SensorSample
from hil.loops.lockstep import run_lockstep
from hil.loops.offline import run_offline
from hil.telemetry import (
    RRD_NAME,
    Telemetry,
    TelemetryConfig,
    open_telemetry,
    read_rrd,
    recover_rrd,
)
from hil.telemetry import blueprint as layout
from tests.hil.telemetry.support import REPO, rrd_reader


def test_the_live_file_is_compacted_with_a_footer_and_its_blueprint_at_close(arcbf_run):
    path, _, tel = arcbf_run
    reader = rrd_reader(path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    assert len(reader.store()) > 0                       # LazyStore needs the footer
    rbl = path.with_suffix(".rbl")
    assert rbl.exists() and len(rrd_reader(rbl).blueprints()) == 1
    assert tel.errors == [] and tel.rows_pushed == 4001
    tel.close()                                          # idempotent
    m = Measurement(q_rad=0.0, dq_rad_s=0.0, ddq_rad_s2=0.0, p1_pa=5e6, p2_pa=3e6, ps_pa=1e7)
    tel.push(SensorSample(9.0, m), ValveCommand(0.0), None)   # after close: dropped, no error
    tel.event(9.0, "after close")


def test_with_telemetry_disabled_nothing_is_built(paper, tmp_path, monkeypatch):
    assert open_telemetry(TelemetryConfig(rrd_path=tmp_path / "x.rrd", enabled=False),
                          name="off") is None
    assert open_telemetry(TelemetryConfig(), name="no sinks") is None
    assert open_telemetry(None, name="none") is None

    def fail(*args, **kwargs):
        raise AssertionError("Rerun called with telemetry disabled")

    for name in ("RecordingStream", "log", "send_columns", "TimeColumn", "Scalars"):
        monkeypatch.setattr(rr, name, fail)
    result = run_offline(paper, paper.case("case1"), "ARCBF", 0.05)
    assert len(result.recording) == 101
    assert not list(tmp_path.iterdir())


def test_the_loop_does_not_import_rerun():
    code = textwrap.dedent("""
        import sys
        from controller.params import load_paper_scenario
        from hil.loops.offline import run_offline
        s = load_paper_scenario()
        run_offline(s, s.case("case1"), "PID", 0.01)
        assert not any(m == "rerun" or m.startswith("rerun.") for m in sys.modules), "rerun imported"
    """)
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=120)


_WRITER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from controller.params import load_paper_scenario
    from controller.registry import make_controller
    from controller.trajectory import PaperTrajectory
    from hil.loops.inprocess import InProcessLink
    from hil.loops.lockstep import run_lockstep
    from hil.telemetry import TelemetryConfig, open_telemetry
    from plant_emulator.plant import HydraulicArmPlant
    from plant_emulator.sensors import SensorModel

    s = load_paper_scenario()
    period = s.timing.control_period_s
    tel = open_telemetry(TelemetryConfig(rrd_path=Path(sys.argv[1])), name="killed", scenario=s)
    print(f"worker {tel._proc.pid}", flush=True)
    ctrl = make_controller("ARCBF", s, PaperTrajectory(s.case("case1").trajectory))
    link = InProcessLink(HydraulicArmPlant(s), SensorModel(s.sensors), period, 4)
    start = time.monotonic()

    def pace(k):                     # plant time = wall time, reported every 50 ms
        if k % 100 == 0:
            ahead = start + k * period - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
            print(f"{k * period:.4f}", flush=True)

    run_lockstep(ctrl, link, 10 ** 9, on_step=pace, telemetry=tel)
""")


def _wait_gone(pid: int, timeout_s: float) -> None:
    """Wait until process ``pid`` has exited (gone, or a zombie awaiting its reaper)."""
    deadline = time.monotonic() + timeout_s
    status = Path(f"/proc/{pid}/status")
    while time.monotonic() < deadline:
        try:
            if "\nState:\tZ" in status.read_text():
                return
        except FileNotFoundError:
            return
        time.sleep(0.05)
    raise AssertionError(f"the telemetry worker {pid} still runs after {timeout_s:g} s")


@pytest.mark.slow
def test_a_run_killed_with_sigkill_leaves_an_rrd_readable_to_its_last_period(tmp_path):
    path = tmp_path / RRD_NAME
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        worker = int(proc.stdout.readline().split()[1])
        last = 0.0
        deadline = time.monotonic() + 60.0
        while last < 3.0 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line, "the writer stopped"
            last = float(line)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL and last >= 3.0
    _wait_gone(worker, 60.0)                             # it drains the ring, then closes the file
    data = read_rrd(path)                                # repairs a cut last frame if need be
    t_e = data[layout.E].time_s
    # the worker, seeing the pipe close, took every period in the ring: the one printed last
    # was pushed before it was printed
    assert t_e[0] == 0.0 and t_e[-1] >= last - 1e-9, (t_e[-1], last)
    assert np.all(np.diff(data[layout.E].tick) == 1)     # no hole before the cut
    assert data[f"{layout.ARM}/boom"].time_s[-1] >= last - 1.0
    fixed = tmp_path / "fixed.rrd"
    size = recover_rrd(path, fixed)
    assert 0 < size <= path.stat().st_size
    assert len(rrd_reader(fixed).recordings()) == 1 and len(rrd_reader(fixed).blueprints()) == 1


def test_a_real_time_loop_never_waits_a_full_ring_drops_periods_and_counts_them(tmp_path):
    path = tmp_path / RRD_NAME
    m = Measurement(q_rad=0.0, dq_rad_s=0.0, ddq_rad_s2=0.0, p1_pa=5e6, p2_pa=3e6, ps_pa=1e7)
    tel = Telemetry(TelemetryConfig(rrd_path=path, buffer_rows=1024), name="stalled worker")
    os.kill(tel._proc.pid, signal.SIGSTOP)               # a worker that does not take rows
    try:
        for k in range(3000):
            tel.push(SensorSample(k * 1e-3, m), ValveCommand(1.0), None, {"compute_s": 1e-4})
        assert tel.dropped_rows == 3000 - 1024 and tel.backlog == 1024
    finally:
        os.kill(tel._proc.pid, signal.SIGCONT)
    tel.close()
    assert any("1976 periods of telemetry dropped" in e for e in tel.errors)
    data = read_rrd(path)
    assert list(data[layout.CONTROL].tick) == list(range(1024))           # the first 1024 kept
    assert len(data[f"{layout.TIMING}/compute"].tick) == 1024


def test_push_never_raises_into_the_loop_when_the_worker_is_gone(tmp_path):
    m = Measurement(q_rad=0.0, dq_rad_s=0.0, ddq_rad_s2=0.0, p1_pa=5e6, p2_pa=3e6, ps_pa=1e7)
    tel = Telemetry(TelemetryConfig(rrd_path=tmp_path / RRD_NAME), name="worker killed")
    os.kill(tel._proc.pid, signal.SIGKILL)
    tel._proc.wait(10)
    for k in range(200):                                  # first timing keys, CAN counters
        tel.push(SensorSample(k * 1e-3, m), ValveCommand(1.0), None, {"compute_s": 1e-4},
                 {"frames_received": k} if k % 50 == 0 else None, k)
    tel.event(0.1, "after the worker died")
    tel.close()
    assert any("worker is gone" in e for e in tel.errors)


def test_timing_of_other_key_sets_and_non_numbers_is_kept(tmp_path):
    path = tmp_path / RRD_NAME
    m = Measurement(q_rad=0.0, dq_rad_s=0.0, ddq_rad_s2=0.0, p1_pa=5e6, p2_pa=3e6, ps_pa=1e7)
    with Telemetry(TelemetryConfig(rrd_path=path), name="timing") as tel:
        for k in range(310):
            if k < 100:
                timing = {"compute_s": 1e-4, "jitter_s": 2e-6}       # the ring's slots
            elif k < 200:
                timing = {"read_s": 3e-6}                          # another set: piped
            elif k < 300:
                timing = {"compute_s": "slow", "jitter_s": 1e-6}   # not a number: piped
            else:
                timing = {"read_s": 10 ** 400}                     # beyond a double: piped
            tel.push(SensorSample(k * 1e-3, m), ValveCommand(1.0), None, timing, None, k)
    assert tel.errors == []
    data = read_rrd(path)
    assert list(data[layout.CONTROL].tick) == list(range(310))     # no period lost
    assert list(data[f"{layout.TIMING}/read"].tick) == list(range(100, 200))
    np.testing.assert_allclose(data[f"{layout.TIMING}/read"].values, 3.0)        # us
    assert list(data[f"{layout.TIMING}/jitter"].tick) == [*range(100), *range(200, 300)]
    assert list(data[f"{layout.TIMING}/compute"].tick) == list(range(100))       # "slow": NaN
    with pytest.raises(ConfigError, match="power of two"):
        TelemetryConfig(buffer_rows=1000)


@pytest.mark.slow
def test_a_loop_faster_than_the_logger_waits_for_it(paper, tmp_path):
    """Offline and lockstep loops set their own pace: they wait for a stalled worker before
    the ring fills, and nothing is lost."""
    from controller.registry import make_controller
    from controller.trajectory import PaperTrajectory
    from hil.loops.lockstep import TELEMETRY_MAX_BACKLOG
    from plant_emulator.plant import HydraulicArmPlant
    from plant_emulator.sensors import SensorModel

    period = paper.timing.control_period_s
    ctrl = make_controller("PID", paper, PaperTrajectory(paper.case("case1").trajectory))
    link = InProcessLink(HydraulicArmPlant(paper), SensorModel(paper.sensors), period, 4)
    path = tmp_path / RRD_NAME
    tel = Telemetry(TelemetryConfig(rrd_path=path), name="slow logger")
    os.kill(tel._proc.pid, signal.SIGSTOP)               # a worker that does not read
    resume = threading.Timer(1.5, os.kill, (tel._proc.pid, signal.SIGCONT))
    resume.start()
    peak = []
    try:
        with tel:
            run_lockstep(ctrl, link, 30000, on_step=lambda k: peak.append(tel.backlog),
                         telemetry=tel)
    finally:
        resume.cancel()
        os.kill(tel._proc.pid, signal.SIGCONT) if tel._proc.poll() is None else None
    # the loop slowed to 64 periods per 5 ms wait: the ring never filled, nothing was dropped
    assert TELEMETRY_MAX_BACKLOG < max(peak) < tel.config.buffer_rows
    assert tel.dropped_rows == 0 and tel.dropped_bytes == 0
    assert len(read_rrd(path)[layout.E].time_s) == 30000
