"""Rerun telemetry: every entity of a run read back from its .rrd, the metrics it must agree
with, the arm's rate and geometry, the sinks, durability under SIGKILL, blueprints, review.

Read back headless with ``rerun.chunk.RrdReader`` and pyarrow (rerun-sdk 0.41 has no
``rerun.dataframe``). Rerun's analytics are off in every test (``CI`` set, which
``rerun analytics disable`` also achieves); no test opens a window.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from argparse import ArgumentParser
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
import rerun.chunk as rc

from controller.errors import ConfigError
from controller.model import cylinder_length_m
from controller.types import Measurement, ValveCommand
from hil import blueprint as layout
from hil import study as _study  # noqa: F401  (imported now: ProgressLine binds sys.stderr)
from hil.cli import main as hil_main
from hil.link import InProcessLink, SensorSample
from hil.loop import run_lockstep, run_offline
from hil.telemetry import (
    RRD_NAME,
    Telemetry,
    TelemetryConfig,
    TelemetryError,
    add_telemetry_arguments,
    check_loopback_url,
    free_port,
    open_telemetry,
    read_rrd,
    recover_rrd,
    telemetry_config_from_args,
    telemetry_from_args,
    viewer_executable,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def no_analytics(monkeypatch):
    """Rerun's analytics off (its pipeline is off whenever CI is set), here and in children."""
    monkeypatch.setenv("CI", os.environ.get("CI") or "1")


def _reader(path: Path) -> rc.RrdReader:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return rc.RrdReader(str(path))


def _column(path: Path, entity: str, component: str = "Scalars:scalars") -> tuple[np.ndarray, list]:
    """Time (s) and the raw component lists of ``entity``, straight from the chunks."""
    times, values = [], []
    for chunk in _reader(path).stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch: pa.RecordBatch = chunk.to_record_batch()
        times.append(batch.column("time").cast(pa.int64()).to_numpy() * 1e-9)
        values.extend(batch.column(component).to_pylist())
    t = np.concatenate(times)
    order = np.argsort(t, kind="stable")
    return t[order], [values[i] for i in order]


def _static_entities(path: Path) -> set[str]:
    return {c.entity_path for c in _reader(path).stream() if c.is_static}


@pytest.fixture(scope="module")
def arcbf_run(paper, tmp_path_factory):
    """ARCBF on Case 1 for 2 s, offline, with telemetry to an .rrd (and metrics.json beside)."""
    run_dir = tmp_path_factory.mktemp("arcbf-run")
    os.environ.setdefault("CI", "1")
    tel = open_telemetry(TelemetryConfig(rrd_path=run_dir / RRD_NAME), name="arcbf-case1",
                         scenario=paper, description="# ARCBF, Case 1")
    with tel:
        result = run_offline(paper, paper.case("case1"), "ARCBF", 2.0, telemetry=tel)
    (run_dir / "metrics.json").write_text(json.dumps(result.metrics))
    return run_dir / RRD_NAME, result, tel


# --------------------------------------------------------------------------- content


def test_every_entity_group_of_a_run_is_in_the_rrd(arcbf_run):
    path, result, _ = arcbf_run
    data = read_rrd(path)
    n = len(result.recording)
    expected_full = [layout.Q, layout.Q_D, layout.E, layout.PRESSURE, layout.P_L, layout.CONTROL,
                     layout.CONTROL_TERMS, layout.Z_HAT, layout.Z_TRUE, *layout.BACKSTEPPING,
                     *(f"{p}/hat" for p in layout.THETA),
                     *(f"{layout.TIMING}/{k}" for k in ("compute", "read", "step", "write"))]
    for entity in expected_full:
        assert entity in data, entity
        assert len(data[entity].time_s) == n, entity
        assert data[entity].tick is not None and data[entity].tick[-1] == n - 1, entity
    assert data[layout.PRESSURE].values.shape == (n, 2)
    assert data[layout.CONTROL_TERMS].values.shape == (n, 3)      # u_a, u_s, u_unsat
    assert data[layout.Z_HAT].values.shape == (n, 2)
    for theta in layout.THETA:
        for part in ("min", "max", "true"):
            assert f"{theta}/{part}" in data, (theta, part)
    texts = list(data[layout.EVENTS].values)
    assert texts[0].startswith("start: ARCBF on case1") and texts[-1].startswith("end: RMS e")
    assert {"Transform3D:quaternion"} <= data[f"{layout.ARM}/boom"].components
    assert {"LineStrips3D:strips"} <= data[f"{layout.ARM}/cylinder"].components
    static = _static_entities(path)
    assert {f"{layout.ARM}/ground", f"{layout.ARM}/boom/geometry", f"{layout.ARM}/boom/load",
            layout.INFO} <= static
    np.testing.assert_allclose(data[layout.Q].values, np.degrees(result.recording["q_rad"]))
    np.testing.assert_allclose(data[layout.PRESSURE].values[:, 0], result.recording["p1_pa"] * 1e-5)
    np.testing.assert_allclose(data[layout.Z_TRUE].values, result.recording["z_true_rad"])


def test_logged_tracking_error_agrees_with_the_metrics_file(arcbf_run):
    path, _, _ = arcbf_run
    metrics = json.loads((path.parent / "metrics.json").read_text())
    t, lists = _column(path, layout.E)
    e_deg = np.array([v[0] for v in lists])
    assert t[0] == 0.0 and t[-1] == pytest.approx(2.0)
    assert np.sqrt(np.mean(e_deg ** 2)) == pytest.approx(metrics["rms_deg"], rel=1e-12)
    assert np.abs(e_deg).max() == pytest.approx(metrics["max_abs_deg"], rel=1e-12)


def test_estimates_stay_in_their_box_and_the_truth_is_the_plants(arcbf_run, paper):
    path, _, _ = arcbf_run
    data = read_rrd(path)
    truth = paper.truth.theta(paper.valve)
    for i, theta in enumerate(layout.THETA):
        lo, hi = data[f"{theta}/min"].values, data[f"{theta}/max"].values
        assert np.all(lo == paper.arc.theta_min[i]) and np.all(hi == paper.arc.theta_max[i])
        np.testing.assert_allclose(data[f"{theta}/true"].values, truth[i])
        hat = data[f"{theta}/hat"].values
        assert np.all(hat >= paper.arc.theta_min[i]) and np.all(hat <= paper.arc.theta_max[i])
        assert data[f"{theta}/true"].time_s[-1] == pytest.approx(2.0)   # the lines span the run


def test_the_arm_is_drawn_at_most_at_50_hz_with_the_cylinder_between_its_ears(arcbf_run, paper):
    path, _, _ = arcbf_run
    t, strips = _column(path, f"{layout.ARM}/cylinder", "LineStrips3D:strips")
    assert len(t) == 101                                 # 2 s at 50 Hz, both ends
    assert np.diff(t).min() >= 0.02 - 1e-9
    q = np.radians(read_rrd(path)[layout.Q].values)
    q_at = np.interp(t, read_rrd(path)[layout.Q].time_s, q)
    for ti, qi, (barrel, rod) in zip(t, q_at, strips):
        o2, o1 = np.array(barrel[0]), np.array(rod[1])
        assert np.linalg.norm(o1 - o2) == pytest.approx(cylinder_length_m(qi, paper.arm), rel=1e-6)
        assert np.linalg.norm(o1) == pytest.approx(paper.arm.l3_m, rel=1e-6)   # O1 at L3 from O
    _, quats = _column(path, f"{layout.ARM}/boom", "Transform3D:quaternion")
    angle = 2.0 * np.arctan2(-np.array([qq[0][1] for qq in quats]), [qq[0][3] for qq in quats])
    np.testing.assert_allclose(angle, q_at, atol=1e-6)   # the boom turns by q


def test_the_live_file_is_compacted_with_a_footer_and_its_blueprint_at_close(arcbf_run):
    path, _, tel = arcbf_run
    reader = _reader(path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    assert len(reader.store()) > 0                       # LazyStore needs the footer
    rbl = path.with_suffix(".rbl")
    assert rbl.exists() and len(_reader(rbl).blueprints()) == 1
    assert tel.errors == [] and tel.rows_pushed == 4001
    tel.close()                                          # idempotent
    m = Measurement(q_rad=0.0, dq_rad_s=0.0, ddq_rad_s2=0.0, p1_pa=5e6, p2_pa=3e6, ps_pa=1e7)
    tel.push(SensorSample(9.0, m), ValveCommand(0.0), None)   # after close: dropped, no error
    tel.event(9.0, "after close")


def test_can_counters_rejections_and_bus_load(paper, tmp_path):
    class CountingLink(InProcessLink):
        """The offline link with the counters a CAN link reports in ``stats()``."""

        def stats(self):
            n = self._steps
            return {"frames_received": 4 * n, "frames_sent": n, "accepted": {"ArmEncoder": n},
                    "rejected_by_reason": {"bad_crc": n // 100, "skipped_counter": 0},
                    "total_rejected": n // 100}

    from controller.registry import make_controller
    from controller.trajectory import PaperTrajectory
    from plant_emulator.plant import HydraulicArmPlant
    from plant_emulator.sensors import SensorModel

    case = paper.case("case1")
    ctrl = make_controller("ARCBF", paper, PaperTrajectory(case.trajectory))
    period = paper.timing.control_period_s
    link = CountingLink(HydraulicArmPlant(paper), SensorModel(paper.sensors), period, 4)
    path = tmp_path / RRD_NAME
    with Telemetry(TelemetryConfig(rrd_path=path, can_bitrate_bps=500e3), name="can") as tel:
        run_lockstep(ctrl, link, 2001, telemetry=tel)
    data = read_rrd(path)
    for key in ("frames_received", "frames_sent", "accepted/ArmEncoder",
                "rejected_by_reason/bad_crc", "rejected_by_reason/skipped_counter", "bus_load"):
        assert f"{layout.CAN}/{key}" in data, key
    rx = data[f"{layout.CAN}/frames_received"]
    assert len(rx.time_s) == 11 and np.all(np.diff(rx.time_s) >= 0.1 - 1e-9)   # every 0.1 s
    # 5 frames per 0.5 ms period of 135 bits worst case on a 500 kbit/s bus
    np.testing.assert_allclose(data[f"{layout.CAN}/bus_load"].values, 100 * 5 / period * 135 / 500e3)


def test_saturation_onsets_faults_and_state_changes_are_events(tmp_path):
    path = tmp_path / RRD_NAME
    m = Measurement(q_rad=0.0, dq_rad_s=0.0, ddq_rad_s2=0.0, p1_pa=5e6, p2_pa=3e6, ps_pa=1e7)
    saturated = [False] * 10 + [True] * 5 + [False] * 100 + [True] * 3 + [False] * 10
    with Telemetry(TelemetryConfig(rrd_path=path), name="events") as tel:
        for k, sat in enumerate(saturated):
            tel.push(SensorSample(k * 5e-4, m), ValveCommand(10.0 if sat else 1.0, sat), None)

        class Ev:
            t_s, from_state, to_state, reason, message = 0.05, "active", "fault", "valve_fault", "x"

        tel.on_supervisor_event(Ev())
        tel.event(0.01, "operator: start", "info")
    assert tel.saturation_onsets == 2
    t, text = _column(path, layout.EVENTS, "TextLog:text")
    _, level = _column(path, layout.EVENTS, "TextLog:level")
    got = [(round(ti, 4), x[0], lv[0]) for ti, x, lv in zip(t, text, level)]
    onsets = [g for g in got if g[1].startswith("saturation:")]
    assert [g[0] for g in onsets] == [0.005, 0.0575] and {g[2] for g in onsets} == {"WARN"}
    assert sum(g[1].startswith("saturation over") for g in got) == 2
    assert (0.05, "active -> fault (valve_fault): x", "ERROR") in got
    assert (0.01, "operator: start", "INFO") in got
    assert layout.CONTROL in read_rrd(path)             # no signals: u still logged


# --------------------------------------------------------------------------- disabled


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
        from hil.loop import run_offline
        s = load_paper_scenario()
        run_offline(s, s.case("case1"), "PID", 0.01)
        assert not any(m == "rerun" or m.startswith("rerun.") for m in sys.modules), "rerun imported"
    """)
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=120)


# --------------------------------------------------------------------------- durability


_WRITER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from controller.params import load_paper_scenario
    from controller.registry import make_controller
    from controller.trajectory import PaperTrajectory
    from hil.link import InProcessLink
    from hil.loop import run_lockstep
    from hil.telemetry import TelemetryConfig, open_telemetry
    from plant_emulator.plant import HydraulicArmPlant
    from plant_emulator.sensors import SensorModel

    s = load_paper_scenario()
    period = s.timing.control_period_s
    tel = open_telemetry(TelemetryConfig(rrd_path=Path(sys.argv[1])), name="killed", scenario=s)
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


def test_a_run_killed_with_sigkill_leaves_an_rrd_readable_to_its_last_period(tmp_path):
    path = tmp_path / RRD_NAME
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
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
    assert len(_reader(fixed).recordings()) == 1 and len(_reader(fixed).blueprints()) == 1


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


def test_ring_reader_takes_rows_in_order_and_stops_at_one_not_yet_numbered():
    from hil.telemetry import _RING_COLS, _RING_HEADER, _RING_INDEX, _RING_ROW, RingReader, _open_ring

    fd, ring = _open_ring(1024)
    os.close(fd)

    def write(n, seq=None, advance=True):
        row = [float(n)] * (_RING_COLS - 1) + [float(n if seq is None else seq)]
        _RING_ROW.pack_into(ring, _RING_HEADER + (n % 1024) * _RING_ROW.size, *row)
        if advance:
            _RING_INDEX.pack_into(ring, 0, n + 1)

    reader = RingReader(ring, 1024)
    for n in range(10):
        write(n, seq=-1.0 if n == 5 else None)            # row 5 half-written
    rows = reader.take(reader.written)
    assert list(rows[:, 0]) == [0, 1, 2, 3, 4] and reader.taken == 5
    assert _RING_INDEX.unpack_from(ring, 8)[0] == 5      # slots handed back to the writer
    write(5, advance=False)                               # its number lands
    assert list(reader.take(reader.written)[:, 0]) == [5, 6, 7, 8, 9]
    for n in range(10, 1030):                             # across the end of the ring
        write(n)
    rows = np.concatenate([reader.take(reader.written, limit=600),
                           reader.take(reader.written, limit=600)])
    assert list(rows[:, 0]) == list(range(10, 1030)) and rows.shape[1] == _RING_COLS
    assert len(reader.take(reader.written)) == 0
    del reader, rows
    ring.close()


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


def test_recover_rrd_drops_a_partial_last_frame(arcbf_run, tmp_path):
    path, _, _ = arcbf_run
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(path.read_bytes()[:-7000])
    with pytest.raises(TelemetryError):
        read_rrd(cut, recover=False)
    fixed = tmp_path / "fixed.rrd"
    assert recover_rrd(cut, fixed) < cut.stat().st_size
    assert layout.E in read_rrd(fixed, recover=False)


# --------------------------------------------------------------------------- sinks


def test_connect_refuses_hosts_off_this_machine():
    for url in ("rerun+http://127.0.0.1:9876/proxy", "rerun+http://localhost:9876/proxy",
                "rerun+http://[::1]:9876/proxy", "rerun://127.0.0.2:9876/proxy"):
        assert check_loopback_url(url) == url
    for url in ("rerun+http://10.0.0.5:9876/proxy", "rerun+http://example.com:9876/proxy",
                "http://127.0.0.1:9876/proxy", "127.0.0.1:9876"):
        with pytest.raises(ConfigError):
            TelemetryConfig(connect_url=url)


def _wait_port(port: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"nothing listens on 127.0.0.1:{port}")


def _listen_address(port: int) -> str:
    """Local address of the LISTEN socket on ``port`` (from /proc/net/tcp)."""
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if int(p, 16) == port and state == "0A":
            return socket.inet_ntoa(bytes.fromhex(addr)[::-1])
    raise AssertionError(f"no listener on {port}")


def test_connect_streams_a_run_to_a_server_on_loopback(paper, tmp_path):
    port = free_port()
    saved = tmp_path / "server.rrd"
    server = subprocess.Popen([viewer_executable(), "--serve-grpc", "--bind", "127.0.0.1", "--port",
                               str(port), "--save", str(saved)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_port(port)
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
        _wait_port(port)
        assert _listen_address(port) == "127.0.0.1"
        assert tel.serve_url == f"rerun+http://127.0.0.1:{port}/proxy"


def test_viewer_is_spawned_on_loopback_and_gets_the_run_live(paper, tmp_path, monkeypatch):
    """The spawn path with a stand-in viewer: the real binary as a headless server."""
    saved = tmp_path / "viewer.rrd"
    fake = tmp_path / "rerun"
    fake.write_text(f"#!/bin/sh\nexec {viewer_executable()} --serve-grpc --save {saved} \"$@\"\n")
    fake.chmod(0o755)
    monkeypatch.setenv("RERUN_CLI_PATH", str(fake))
    monkeypatch.setenv("DISPLAY", ":0")
    tel = Telemetry(TelemetryConfig(spawn_viewer=True), name="live")
    try:
        assert "--bind" in tel.viewer.process.args and "127.0.0.1" in tel.viewer.process.args
        assert _listen_address(tel.viewer.port) == "127.0.0.1"
        with tel:
            run_offline(paper, paper.case("case1"), "ARCBF", 0.2, telemetry=tel)
        time.sleep(0.5)
    finally:
        tel.viewer.process.send_signal(signal.SIGINT)
        tel.viewer.process.wait(20)
    assert len(read_rrd(saved)[layout.E].time_s) == 401


def test_cli_sink_options(tmp_path):
    parser = ArgumentParser()
    add_telemetry_arguments(parser)
    cfg = telemetry_config_from_args(parser.parse_args([]), tmp_path)
    assert cfg.rrd_path == tmp_path / RRD_NAME and cfg.active and not cfg.spawn_viewer
    args = parser.parse_args(["--no-rrd"])
    assert telemetry_from_args(args, tmp_path, "x") is None
    cfg = telemetry_config_from_args(parser.parse_args(["--viewer", "--connect",
                                                        "rerun+http://127.0.0.1:1/proxy",
                                                        "--telemetry-every", "4"]), None)
    assert cfg.spawn_viewer and cfg.rrd_path is None and cfg.every == 4
    with pytest.raises(ConfigError):
        telemetry_config_from_args(parser.parse_args(["--connect",
                                                      "rerun+http://192.168.1.2:9876/proxy"]), None)


# --------------------------------------------------------------------------- blueprints, review


def test_blueprints_build_and_load(tmp_path):
    run_rbl, study_rbl = tmp_path / "run.rbl", tmp_path / "study.rbl"
    layout.run_blueprint().save(layout.APPLICATION_ID, str(run_rbl))
    layout.study_blueprint([("case1", "eps1e-05"), ("case2", "eps1e-05")],
                           ["ARCBF", "ARCF", "ARCB", "PID"]).save(layout.APPLICATION_ID, str(study_rbl))
    for rbl in (run_rbl, study_rbl):
        reader = _reader(rbl)
        assert len(reader.blueprints()) == 1 and not reader.recordings()
        assert reader.blueprints()[0].application_id == layout.APPLICATION_ID
        assert sum(1 for _ in reader.stream(store=reader.blueprints()[0])) > 0


def test_review_print_lists_the_entities_and_time_range(arcbf_run, capsys):
    path, _, _ = arcbf_run
    assert hil_main(["review", str(path.parent), "--print"]) == 0
    out = capsys.readouterr().out
    assert "1 recording(s), 1 blueprint(s)" in out and "time 0.000 .. 2.000 s" in out
    for entity in (layout.E, layout.PRESSURE, f"{layout.ARM}/boom", layout.EVENTS):
        assert entity in out


def test_review_fails_with_one_line_without_rrd_or_display(arcbf_run, tmp_path, monkeypatch,
                                                           capsys):
    path, _, _ = arcbf_run
    assert hil_main(["review", str(tmp_path)]) == 2
    assert "holds no .rrd" in capsys.readouterr().err
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert hil_main(["review", str(path)]) == 2
    err = capsys.readouterr().err
    assert "no display" in err and err.count("\n") == 1
    monkeypatch.setenv("DISPLAY", ":99")                  # a display that is not there
    assert hil_main(["review", str(path)]) == 2
    err = capsys.readouterr().err
    assert "viewer exited at start-up" in err and err.count("\n") == 1


def test_review_opens_the_rrd_and_its_blueprint(arcbf_run, tmp_path, monkeypatch):
    path, _, _ = arcbf_run
    argv_file = tmp_path / "argv"
    fake = tmp_path / "rerun"
    fake.write_text(f"#!/bin/sh\necho \"$@\" > {argv_file}\nsleep 3.5\n")
    fake.chmod(0o755)
    monkeypatch.setenv("RERUN_CLI_PATH", str(fake))
    monkeypatch.setenv("DISPLAY", ":0")
    assert hil_main(["review", str(path.parent)]) == 0
    argv = argv_file.read_text().split()
    assert argv[:2] == ["--bind", "127.0.0.1"]
    assert str(path) in argv and str(path.with_suffix(".rbl")) in argv


# --------------------------------------------------------------------------- the study


def test_reproduce_paper_writes_one_recording_with_every_controller_of_each_case(tmp_path):
    out = tmp_path / "paper"
    assert hil_main(["reproduce-paper", "--out", str(out), "--duration", "0.5", "--jobs", "2",
                     "--no-sweep", "--no-figures"]) == 0
    path = out / "paper.rrd"
    reader = _reader(path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    data = read_rrd(path)
    metrics = json.loads((out / "metrics.json").read_text())["runs"]
    assert len(metrics) == 12
    for run in metrics:
        base = f"/{run['case']}/{layout.eps_label(run['eps_m'])}/{run['controller']}"
        for entity in (layout.Q, layout.Q_D, layout.E, layout.CONTROL, layout.P_L, layout.EVENTS):
            assert base + entity in data, base + entity
        e = data[base + layout.E].values
        assert math.sqrt(np.mean(e ** 2)) == pytest.approx(run["rms_deg"], rel=0.05)
        assert (base + f"{layout.THETA[0]}/hat" in data) == (run["controller"] != "PID")
    assert (out / "paper.rbl").exists()


def test_reproduce_paper_no_rrd(tmp_path):
    out = tmp_path / "paper"
    assert hil_main(["reproduce-paper", "--out", str(out), "--duration", "0.05", "--jobs", "1",
                     "--no-sweep", "--no-figures", "--no-rrd"]) == 0
    assert not (out / "paper.rrd").exists() and (out / "metrics.json").exists()


# --------------------------------------------------------------------------- cost


def test_benchmark_reports_telemetry_on_off(tmp_path, paper):
    from hil.commands.benchmark import measure_telemetry

    r = measure_telemetry(paper, 0.25)
    assert r["periods_each"] == 500
    for key in ("off_median_us", "on_median_us", "median_ratio", "mean_ratio", "push_us"):
        assert math.isfinite(r[key]) and r[key] > 0, key
    assert r["push_us"] < 50.0          # an append, not a Rerun call (a loose, load-proof bound)


def test_every_nth_period_for_long_runs_keeps_every_saturation_onset(paper, tmp_path):
    path = tmp_path / RRD_NAME
    m = Measurement(q_rad=0.0, dq_rad_s=0.0, ddq_rad_s2=0.0, p1_pa=5e6, p2_pa=3e6, ps_pa=1e7)
    with Telemetry(TelemetryConfig(rrd_path=path, every=10), name="every") as tel:
        for k in range(1000):
            sat = k == 503                                  # one period, off the grid of 10
            tel.push(SensorSample(k * 5e-4, m), ValveCommand(10.0 if sat else 1.0, sat), None,
                     {"compute_s": 1e-5}, None, k)
    data = read_rrd(path)
    assert list(data[layout.CONTROL].tick) == list(range(0, 1000, 10))
    assert list(data[f"{layout.TIMING}/compute"].tick) == list(range(0, 1000, 10))
    assert tel.saturation_onsets == 1
    with pytest.raises(ConfigError):
        TelemetryConfig(every=0)


def test_a_loop_faster_than_the_logger_waits_for_it(paper, tmp_path):
    """Offline and lockstep loops set their own pace: they wait for a stalled worker before
    the ring fills, and nothing is lost."""
    from controller.registry import make_controller
    from controller.trajectory import PaperTrajectory
    from hil.loop import TELEMETRY_MAX_BACKLOG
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
