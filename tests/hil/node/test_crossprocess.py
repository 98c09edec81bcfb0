"""Two processes over the python-can-remote hub on 127.0.0.1: the controller node and the
plant emulator as separate processes, no kernel CAN.

* lockstep over the hub reproduces the offline run (RMS within 10 %);
* a real-time 1 kHz run across the processes tracks with bounded error and reports its
  timing statistics (through ``hil bench-hil``'s code path);
* SIGTERM to ``hil run`` leaves a complete, readable BLF and a "stopped" run directory;
* losing the commands (controller killed) drives the emulator's valve to neutral and
  fault, and SIGTERM to the emulator leaves its log readable.

The hub is started and killed by ``tests.hubutil.remote_hub`` (readiness polled).
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

pytest.importorskip("can_remote", reason="python-can-remote (the two-process hub) is not installed")

from hil.benchmarks.realtime import bench
from hil.can.busconfig import open_bus, safe_shutdown
from hil.can.native import protocol
from hil.can.native.links import controller_can_filters
from hil.can.native.receiver import FrameReceiver
from hil.loops.offline import run_offline
from hil.node.options import NodeOptions
from hil.node.run import run_controller_node
from tests.hubutil import python_env, remote_hub, stop_process

pytestmark = pytest.mark.crossprocess

VALVE_STATUS_ID = protocol.database().get_message_by_name("ValveStatus").frame_id

#: Real-time 1 kHz across processes, measured on this 2-core VM over 5 s runs: RMS
#: 0.0004-0.0007 deg with the loop and its peers in SCHED_FIFO (0.00046 deg offline),
#: up to 0.02 deg at normal priority under load, 0.14 deg once with the emulator starved
#: (loop FIFO, peers not). The bound is the issue's, well above the usual figures.
REALTIME_RMS_BOUND_DEG = 0.05
#: A real-time run over CANopen with more than this share of its periods without a fresh
#: SYNC sample was starved by the host, not by the law. Measured with the synchronous cycle
#: (issue 21) on this 2-core VM, RT throttling on: 15-34 % in most runs (RMS 4.7e-4 to
#: 4.9e-3 deg; without the wait 35-50 %), and 64-68 % in about one run in four (the guard
#: hands over to the PID near 0.5 s, RMS 0.06-0.09 deg).
STARVED = 0.4
#: ... and such a run must still complete and stay bounded (the PID holds it).
STARVED_RMS_BOUND_DEG = 0.5


def _emulator(url: str, mode: str, *extra: str, log: Path | None = None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "plant_emulator", "--mode", mode, "-i", "remote", "-c", url,
           "--eps", "1e-5", "--valve-mode", "backlash", *extra]
    if log is not None:
        cmd += ["--log", str(log)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=python_env())


def _hil_run(url: str, out: Path, *args: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "hil.cli", "run", "-i", "remote", "-c", url, "--out", str(out), *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=python_env(),
                            text=True, bufsize=1)


def _wait_for_line(proc: subprocess.Popen, needle: str, timeout_s: float) -> list[str]:
    """Read ``proc``'s output until a line contains ``needle``."""
    lines = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        lines.append(line)
        if needle in line:
            return lines
    raise AssertionError(f"{needle!r} not seen; output:\n{''.join(lines)}")


def _read_log(path: Path) -> list[can.Message]:
    with can.LogReader(path) as reader:
        return list(reader)


def test_lockstep_over_the_hub_reproduces_the_offline_run(paper, tmp_path):
    """... with the emulator process stopped (SIGSTOP) for 0.7 s mid-run: lockstep waits (the
    timeouts are a dead peer's, :data:`hil.can.busconfig.DEAD_PEER_S`), nothing faults."""
    offline = run_offline(paper.with_valve(1e-5, "backlash"), paper.case("case1"), "ARCBF", 5.0)
    with remote_hub(tmp_path / "hub.log") as url:
        emu = _emulator(url, "lockstep")
        bus = None

        def stop_the_emulator() -> None:
            time.sleep(0.5)
            emu.send_signal(signal.SIGSTOP)
            time.sleep(0.7)
            emu.send_signal(signal.SIGCONT)

        def once_the_loop_runs(text: str) -> None:
            if "controller in the loop" in text:
                threading.Thread(target=stop_the_emulator, daemon=True).start()
        try:
            bus = open_bus({"interface": "remote", "channel": url}, can_filters=controller_can_filters())
            options = NodeOptions(mode="lockstep", duration_s=5.0, out=tmp_path)
            result = run_controller_node(bus, options, emit=once_the_loop_runs)
        finally:
            safe_shutdown(bus)
            stop_process(emu)
    m = result.metrics
    assert m["timing"]["tick_wall_max_s"] > 0.6, "the stop did not land inside the run"
    print(f"lockstep over the hub: {m['timing']['ticks_per_wall_s']:.0f} ticks/s, "
          f"RMS {m['rms_deg']:.6g} deg (offline {offline.metrics['rms_deg']:.6g})")
    assert m["outcome"] == "completed" and m["samples_recorded"] == 10001
    assert m["rms_deg"] == pytest.approx(offline.metrics["rms_deg"], rel=0.10)
    assert m["link"]["total_rejected"] == 0
    assert len(_read_log(result.rundir.can_log_path)) == m["can_log"]["frames"]


def test_realtime_1khz_across_processes_tracks_and_reports_timing(tmp_path):
    options = NodeOptions(mode="realtime", duration_s=2.5, rate_hz=1000.0, sensor_timeout_s=0.2,
                          startup_timeout_s=10.0, out=tmp_path)
    figures = bench(options, peer_rt_priority=40, command_timeout_s=0.5, emit=lambda text: None)
    print("real time over the hub:", json.dumps({k: figures[k] for k in (
        "deadline_miss_rate", "jitter_p50_frac", "jitter_p99_frac", "jitter_max_frac", "compute_p50_us",
        "compute_p99_us", "latency_p50_us", "latency_p99_us", "rms_deg")}))
    assert figures["outcome"] == "completed"
    assert figures["rms_deg"] < REALTIME_RMS_BOUND_DEG
    for key in ("deadline_miss_rate", "jitter_p50_frac", "jitter_p99_frac", "jitter_max_frac",
                "compute_p50_us", "compute_p99_us", "latency_p50_us", "latency_p99_us"):
        assert math.isfinite(figures[key]), key
    rundir = Path(figures["run_directory"])
    metrics = json.loads((rundir / "metrics.json").read_text())
    assert metrics["timing"]["cycles"] == figures["cycles"] >= 2000       # start-up wait included
    assert metrics["timing"]["active_s"] == pytest.approx(2.5)
    assert 2000 <= metrics["samples_recorded"] <= 2500                    # minus skipped periods
    assert {"hub.log", "emulator.log", "can.blf", "summary.txt"} <= {p.name for p in rundir.iterdir()}
    assert "sensor-to-command" in (rundir / "summary.txt").read_text()


def test_realtime_bench_compares_telemetry_on_and_off_blocks_of_one_run(tmp_path):
    from hil.telemetry import RRD_NAME, read_rrd
    from hil.telemetry import blueprint as layout

    options = NodeOptions(mode="realtime", duration_s=2.5, rate_hz=1000.0, sensor_timeout_s=0.2,
                          startup_timeout_s=10.0, out=tmp_path)
    figures = bench(options, peer_rt_priority=40, command_timeout_s=0.5, emit=lambda text: None,
                    alternate_block_s=0.5)
    assert figures["outcome"] == "completed" and figures["telemetry"] == "alternating"
    c = figures["telemetry_comparison"]
    print("telemetry on/off:", json.dumps({k: c[k] for k in (
        "work_mean_ratio", "compute_mean_ratio", "telemetry_block_mean_us")}))
    assert c["on_cycles"] > 0 and c["off_cycles"] > 0
    for key in ("work_mean_ratio", "work_p50_ratio", "compute_mean_ratio", "compute_p50_ratio"):
        assert math.isfinite(c[key]) and c[key] > 0, key
    assert c["telemetry_block_mean_us"] > 0             # the pushes cost something, measured
    ticks = read_rrd(Path(figures["run_directory"]) / RRD_NAME)[layout.CONTROL].tick
    assert len(ticks) and np.all((ticks // 500) % 2 == 1)   # the on blocks only


def test_sigterm_to_hil_run_leaves_a_complete_log(tmp_path):
    with remote_hub(tmp_path / "hub.log") as url:
        emu = _emulator(url, "lockstep", "--command-timeout-s", "2")
        run = _hil_run(url, tmp_path, "--mode", "lockstep", "--duration-s", "20")
        try:
            _wait_for_line(run, "active: controller in the loop", 30.0)
            time.sleep(0.5)
            run.send_signal(signal.SIGTERM)
            out, _ = run.communicate(timeout=15.0)
        finally:
            stop_process(run)
            stop_process(emu)
    assert run.returncode == 0, out
    (rundir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    metrics = json.loads((rundir / "metrics.json").read_text())
    assert metrics["outcome"] == "stopped" and 0 < metrics["samples_recorded"] < 40001
    frames = _read_log(rundir / "can.blf")
    assert len(frames) == metrics["can_log"]["frames"] > 0
    commands = [FrameReceiver(node="EMULATOR").accept(f) for f in frames if f.arbitration_id == 0x100]
    last = [c for c in commands if c is not None][-1]
    assert last.label("mode") == "safe_stop" and last["enable"] == 0      # the valve left disabled


def test_losing_the_commands_neutralises_the_emulator_valve_and_sigterm_keeps_its_log(tmp_path):
    emulator_log = tmp_path / "emulator.blf"
    with remote_hub(tmp_path / "hub.log") as url:
        emu = _emulator(url, "realtime", "--command-timeout-s", "0.1", log=emulator_log)
        monitor = can.Bus(interface="remote", channel=url,
                          can_filters=[{"can_id": VALVE_STATUS_ID, "can_mask": 0x7FF, "extended": False}])
        run = _hil_run(url, tmp_path, "--mode", "realtime", "--duration-s", "30", "--sensor-timeout-s", "0.2")
        try:
            _wait_for_line(run, "active: controller in the loop", 30.0)
            receiver = FrameReceiver(node="CONTROLLER")

            def next_status(timeout_s: float):
                deadline = time.monotonic() + timeout_s
                while time.monotonic() < deadline:
                    msg = monitor.recv(timeout=0.1)
                    if msg is not None and (frame := receiver.accept(msg)) is not None:
                        return frame
                raise AssertionError("no ValveStatus")

            deadline = time.monotonic() + 5.0
            while next_status(1.0).label("state") != "active":
                assert time.monotonic() < deadline, "the valve never became active"
            run.kill()                                  # commands stop; no safe command
            run.wait(10.0)
            deadline = time.monotonic() + 5.0
            while True:
                status = next_status(1.0)
                if status.label("state") == "fault":
                    break
                assert time.monotonic() < deadline, "the valve never faulted"
            assert status.label("fault_code") == "command_timeout"
            emu.send_signal(signal.SIGTERM)
            out, _ = emu.communicate(timeout=15.0)
        finally:
            stop_process(run)
            stop_process(emu)
            safe_shutdown(monitor)
    assert emu.returncode == 0, out
    frames = _read_log(emulator_log)
    statuses = [FrameReceiver().accept(f) for f in frames if f.arbitration_id == VALVE_STATUS_ID]
    assert any(s is not None and s.label("fault_code") == "command_timeout" for s in statuses)


def test_the_hub_dying_faults_the_controller_and_the_log_stays_readable(tmp_path):
    from tests.hubutil import HOST, free_port, wait_for_port

    port = free_port()
    hub = subprocess.Popen([sys.executable, "-m", "hil.can.hub_server", "-i", "virtual", "-H", HOST, "-p", str(port)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, env=python_env())
    url = f"ws://{HOST}:{port}/"
    emu = run = None
    try:
        wait_for_port(port, 15.0, hub)
        emu = _emulator(url, "realtime")
        run = _hil_run(url, tmp_path, "--mode", "realtime", "--duration-s", "30")
        _wait_for_line(run, "active: controller in the loop", 30.0)
        hub.kill()
        out, _ = run.communicate(timeout=20.0)
    finally:
        for proc in (run, emu, hub):
            if proc is not None:
                stop_process(proc)
    assert run.returncode == 1, out
    assert "FAULT" in out
    (rundir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    metrics = json.loads((rundir / "metrics.json").read_text())
    assert metrics["outcome"] == "fault"
    assert metrics["supervisor"]["fault_reason"] in ("transport_error", "sensor_timeout")
    assert len(_read_log(rundir / "can.blf")) == metrics["can_log"]["frames"] > 0


# ------------------------------------------------------------------------------ CANopen


def _rig_emulator(url: str, mode: str, *extra: str) -> subprocess.Popen:
    from hil.can.canopen.rig import shipped_rig_path
    cmd = [sys.executable, "-m", "plant_emulator", "--rig", str(shipped_rig_path()), "--mode", mode,
           "-i", "remote", "-c", url, "--eps", "1e-5", "--valve-mode", "backlash", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=python_env())


def test_canopen_lockstep_over_the_hub_reproduces_the_offline_run(paper, tmp_path):
    """``plant-emulator --rig`` in its own process, the CANopen master here, over the hub:
    RMS within 1 % of the offline run (the paper scenario, 3 s)."""
    from hil.can.canopen.links import rig_can_filters
    from hil.can.canopen.rig import load_rig, shipped_rig_path
    offline = run_offline(paper.with_valve(1e-5, "backlash"), paper.case("case1"), "ARCBF", 3.0)
    rig = load_rig(shipped_rig_path())
    with remote_hub(tmp_path / "hub.log") as url:
        emu = _rig_emulator(url, "lockstep", "--command-timeout-s", "2")
        bus = None
        try:
            bus = open_bus({"interface": "remote", "channel": url}, can_filters=rig_can_filters(rig))
            result = run_controller_node(bus, NodeOptions(mode="lockstep", duration_s=3.0, out=tmp_path,
                                                          rig=shipped_rig_path(), no_rrd=True),
                                         emit=lambda text: None)
        finally:
            safe_shutdown(bus)
            stop_process(emu)
    m = result.metrics
    print(f"CANopen lockstep over the hub: {m['timing']['ticks_per_wall_s']:.0f} ticks/s, "
          f"RMS {m['rms_deg']:.6g} deg (offline {offline.metrics['rms_deg']:.6g})")
    assert m["outcome"] == "completed" and m["samples_recorded"] == 6001, m["supervisor"]
    assert m["rms_deg"] == pytest.approx(offline.metrics["rms_deg"], rel=0.01)
    assert m["rig"]["stop"] == "valve DISABLED, nodes STOPPED"
    assert len(_read_log(result.rundir.can_log_path)) == m["can_log"]["frames"]


def test_canopen_realtime_over_the_hub_tracks_with_sync_from_the_producer(tmp_path):
    """Real time at 1 kHz over the hub with python-canopen's SYNC producer (send_periodic,
    which python-can-remote runs in the hub), the pair as ``hil bench-hil --rig`` runs it (the
    loop, the hub and the emulator at SCHED_FIFO where allowed, as the native real-time test):
    it completes and tracks. With the rig scenario's law (valve-aware): what a rig runs. A
    period without a fresh SYNC sample (a third to a half of them on this shared VM when it is
    busy) holds the law's command; before the law did so its spool model lost count of the
    commands in flight and the run saturated from 0.7 s (RMS 0.06 deg). The paper's gains here
    limit-cycle at such miss rates, and the guard hands over to the PID; the rig's law does
    too when the host starves it worse still (CI once: 60 % of the periods without a fresh
    sample, 9.7 % of the deadlines missed, the guard at 1.7 s and RMS 0.022 deg: the
    synchronous cycle of issue 21 is what takes that away)."""
    from hil.can.canopen.rig import shipped_rig_path
    rig_scenario = Path(__file__).resolve().parents[3] / "controller" / "scenarios" / "rig.toml"
    options = NodeOptions(mode="realtime", duration_s=2.0, rate_hz=1000.0, sensor_timeout_s=0.2,
                          startup_timeout_s=10.0, out=tmp_path, rig=shipped_rig_path(), no_rrd=True,
                          scenario=rig_scenario)
    figures = bench(options, peer_rt_priority=40, command_timeout_s=0.5, emit=lambda text: None)
    metrics = json.loads((Path(figures["run_directory"]) / "metrics.json").read_text())
    print(f"CANopen real time over the hub: RMS {figures['rms_deg']:.3g} deg, misses "
          f"{figures['deadline_miss_rate']:.3%}, repeated samples {metrics['timing']['repeated_samples']}, "
          f"guard {metrics['guard']['trip']}")
    assert figures["outcome"] == "completed" and figures["protocol"] == "canopen", figures
    starved = metrics["timing"]["repeated_samples"] / max(1, metrics["timing"]["samples"])
    assert metrics["guard"]["trip"] is None or starved > STARVED, (starved, metrics["guard"]["trip"])
    if starved <= STARVED:
        assert figures["rms_deg"] < REALTIME_RMS_BOUND_DEG
    else:   # the host starved it (timing.longest_stall says where): it completes, bounded
        assert figures["rms_deg"] < STARVED_RMS_BOUND_DEG, metrics["timing"]["longest_stall"]
    assert metrics["rig"]["sync_source"] == "producer"
    assert metrics["link"]["pdos_received"] > 0.9 * 2000 * 5        # the rig sensor set's TPDOs a SYNC


def test_the_fault_matrix_subset_over_the_hub(tmp_path, capsys):
    """``hil faults --hub``: the emulator a second process with a fault schedule, killed for real
    in one row, the hub dying in another: each detected (or ridden through) as its row says."""
    from hil import cli
    status = cli.main(["faults", "--hub", "--only", "hub:", "--no-rrd", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    print(out)
    rows = json.loads((tmp_path / "faults.json").read_text())
    assert status == 0, [(r["name"], r["problems"]) for r in rows if not r["ok"]]
    assert [r["name"] for r in rows] == ["hub: dropout all", "hub: bad CRC, single",
                                         "hub: emulator process killed (SIGKILL)", "hub: the hub dies"]
