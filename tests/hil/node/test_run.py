"""Tests for ``hil run``, ``hil demo`` and the run directory (hil/node/run.py, demo.py, rundir.py).

The closed-loop test runs the emulator node in a thread and the controller over
python-can's ``virtual`` bus in this process: lockstep, so the result is a function of the
frames alone and is compared with the offline run, not with a clock.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import tomllib
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from controller.errors import ConfigError
from hil import cli
from hil.can.canlog import CanLog
from hil.can.native import protocol
from hil.loops.offline import run_offline
from hil.loops.supervisor import State
from hil.node.demo import run_demo
from hil.node.options import NodeOptions
from hil.node.run import run_controller_node
from hil.node.rundir import RunDirectory, read_recording

FOUNDATION_KEYS = ("max_abs_deg", "mean_abs_deg", "rms_deg", "max_last10s_deg", "rms_last10s_deg")


def _read_blf(path):
    with can.LogReader(path) as reader:
        return list(reader)


@pytest.mark.slow
def test_lockstep_over_virtual_reproduces_the_offline_run(paper, tmp_path):
    """ARCBF, Case 1, eps = 1e-5, first 5 s: RMS within 10 % of the offline run."""
    options = NodeOptions(mode="lockstep", duration_s=5.0, out=tmp_path, rt_priority=None)
    result = run_demo(options, emit=lambda text: None)
    offline = run_offline(paper.with_valve(1e-5, "backlash"), paper.case("case1"), "ARCBF", 5.0)
    m = result.metrics
    assert result.state is State.INACTIVE and m["outcome"] == "completed"
    assert m["samples_recorded"] == len(offline.recording) == 10001
    assert m["rms_deg"] == pytest.approx(offline.metrics["rms_deg"], rel=0.10)
    assert m["max_abs_deg"] == pytest.approx(offline.metrics["max_abs_deg"], rel=0.25)
    # the CAN frames quantise the sensors: close to, not equal to, the offline run
    assert m["link"]["total_rejected"] == 0 and m["emulator"]["command_timeouts"] == 0
    assert m["emulator"]["valve_state"] == "disabled"        # the end-of-run safe command was taken

    files = {p.name for p in result.rundir.path.iterdir()}
    assert {"can.blf", "metrics.json", "summary.txt", "recording.arrows"} <= files
    on_disk = json.loads((result.rundir.path / "metrics.json").read_text())
    for key in FOUNDATION_KEYS:
        assert on_disk[key] == pytest.approx(m[key])
    assert on_disk["timing"]["ticks_per_wall_s"] > 0
    frames = _read_blf(result.rundir.can_log_path)
    assert len(frames) == m["can_log"]["frames"] == m["link"]["frames_received"] + m["link"]["frames_sent"]
    commands = [f for f in frames if f.arbitration_id == 0x100]
    assert len(commands) >= 10001 and not any(f.is_rx for f in commands)
    assert "rms_deg" in (result.rundir.path / "summary.txt").read_text()
    rec = read_recording(result.rundir.path)
    assert len(rec) == 10001
    assert np.allclose(rec["t_s"], np.arange(10001) * 5e-4)


def test_no_emulator_ends_in_fault_with_the_safe_command_logged(tmp_path, capsys):
    channel = f"test-run-{uuid.uuid4().hex[:6]}"
    status = cli.main(["run", "--mode", "lockstep", "--duration-s", "0.1", "--startup-timeout-s", "0.1",
                       "--lockstep-timeout-s", "0.1", "--out", str(tmp_path), "-i", "virtual", "-c", channel])
    out = capsys.readouterr().out
    assert status == 1
    assert "FAULT (sensor_timeout)" in out and "0 V, enable off" in out
    (rundir,) = tmp_path.iterdir()
    metrics = json.loads((rundir / "metrics.json").read_text())
    assert metrics["outcome"] == "fault" and metrics["supervisor"]["fault_reason"] == "sensor_timeout"
    assert metrics["rms_deg"] is None                           # nothing recorded: NaN -> null
    frames = _read_blf(rundir / "can.blf")
    safe = [f for f in frames if f.arbitration_id == 0x100]
    assert safe, "the safe command must be in the log"
    from hil.can.native.receiver import FrameReceiver

    decoded = FrameReceiver(node="EMULATOR").accept(safe[0])
    assert decoded["enable"] == 0 and decoded["command_v"] == 0.0 and decoded.label("mode") == "safe_stop"


def test_bad_options_exit_2(tmp_path, capsys):
    status = cli.main(["run", "--duration-s", "-1", "--out", str(tmp_path), "-i", "virtual", "-c", "x"])
    assert status == 2 and "duration" in capsys.readouterr().err
    status = cli.main(["run", "--case", "nope", "--out", str(tmp_path), "-i", "virtual", "-c", "x"])
    assert status == 2 and "nope" in capsys.readouterr().err


def test_commands_are_registered():
    parser = cli.build_parser()
    args = parser.parse_args(["run", "--mode", "realtime", "--rate-hz", "500", "-i", "virtual"])
    assert args.mode == "realtime" and args.rate_hz == 500 and args.interface == "virtual"
    assert parser.parse_args(["demo"]).duration_s == 20.0
    bench = parser.parse_args(["bench-hil"])
    assert bench.rate_hz == 1000.0 and bench.telemetry == "both" and bench.block_s == 1.0


def test_bench_hil_compares_the_on_and_off_blocks_of_one_run():
    from hil.benchmarks.realtime import compare_blocks, format_comparison, on_block
    from hil.loops.timing import TimingStats

    gate = on_block(10)
    assert [k for k in range(40) if gate(k)] == [*range(10, 20), *range(30, 40)]

    stats = TimingStats(period_s=1e-3)
    for k in range(40):                                  # on blocks: 20 us more work, 15 of it telemetry
        on = (k // 10) % 2 == 1
        stats.cycle_ticks.append(k)
        stats.jitter_s.append(0.9e-3 if k == 35 else 0.0)  # one overrun, in an on block
        stats.work_s.append((320e-6 if on else 300e-6))
        stats.compute_ticks.append(k)
        stats.compute_s.append(285e-6 if on else 280e-6)
        stats.record_s.append(23e-6 if on else 8e-6)
    c = compare_blocks(stats, 10)
    assert c["on_cycles"] == c["off_cycles"] == 20
    assert c["work_mean_ratio"] == pytest.approx(320 / 300)
    assert c["compute_mean_ratio"] == pytest.approx(285 / 280)
    assert c["telemetry_block_mean_us"] == pytest.approx(15.0)
    assert c["on_overrun_rate"] == pytest.approx(1 / 20) and c["off_overrun_rate"] == 0.0
    assert c["within_budget"] and "within budget" in format_comparison(c)
    stats.work_s[:] = [400e-6 if (k // 10) % 2 else 300e-6 for k in range(40)]
    c = compare_blocks(stats, 10)
    assert not c["within_budget"] and "more than 10%" in format_comparison(c)
    # the first periods of each block left out: the worker's tail of an on block lands there
    stats.work_s[:] = [(400e-6 if (k // 10) % 2 else 300e-6) if k % 10 >= 3 else 900e-6
                       for k in range(40)]
    c = compare_blocks(stats, 10, settle=3)
    assert c["work_mean_ratio"] == pytest.approx(400 / 300) and c["on_cycles"] == 14


def test_bench_hil_paired_ratio_cancels_a_drift_of_the_load():
    from hil.benchmarks.realtime import paired_ratio

    ticks = np.arange(50)                                # blocks off, on, off, on, off
    block_index = ticks // 10
    drift = 300e-6 + 2e-6 * block_index                  # the machine gets slower
    work = drift * np.where(block_index % 2 == 1, 1.05, 1.0)   # telemetry adds 5 %
    assert paired_ratio(ticks, work, 10) == pytest.approx(1.05, rel=1e-9)
    ticks = np.arange(60)                                # off, on, ... on: pooling is biased
    block_index = ticks // 10
    work = (300e-6 + 6e-6 * block_index) * np.where(block_index % 2 == 1, 1.05, 1.0)
    pooled = work[block_index % 2 == 1].mean() / work[block_index % 2 == 0].mean()
    assert abs(paired_ratio(ticks, work, 10) - 1.05) < abs(pooled - 1.05) / 2
    with pytest.raises(ConfigError, match="two blocks"):
        paired_ratio(ticks[:10], work[:10], 10)         # an off block only


def test_bench_hil_refuses_a_run_shorter_than_two_blocks(capsys):
    assert cli.main(["bench-hil", "--duration-s", "1.5", "--block-s", "1"]) == 2
    assert "two blocks" in capsys.readouterr().err
    assert cli.main(["bench-hil", "--block-s", "0.2"]) == 2     # not longer than what is left out
    assert "--block-s" in capsys.readouterr().err


def test_run_controller_node_realtime_without_sensors_faults(tmp_path):
    channel = f"test-run-rt-{uuid.uuid4().hex[:6]}"
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        options = NodeOptions(mode="realtime", duration_s=0.1, startup_timeout_s=0.05, out=tmp_path,
                              rt_priority=None)
        result = run_controller_node(bus, options, emit=lambda text: None)
    finally:
        bus.shutdown()
    assert result.exit_status == 1 and result.metrics["supervisor"]["fault_reason"] == "sensor_timeout"
    assert result.metrics["timing"]["safe_commands"] >= 1


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs CPU affinity and two usable cores")
def test_a_pinned_real_time_run_keeps_its_telemetry_worker_off_the_loop_s_core_and_idle(tmp_path):
    cores = os.sched_getaffinity(0)
    cpu = max(cores)
    bus = can.Bus(interface="virtual", channel=f"test-run-cpu-{uuid.uuid4().hex[:6]}")
    try:
        options = NodeOptions(mode="realtime", duration_s=0.1, startup_timeout_s=0.05, out=tmp_path,
                              rt_priority=None, cpu=cpu)
        result = run_controller_node(bus, options, emit=lambda text: None)
    finally:
        bus.shutdown()
    assert result.metrics["cpu"] == cpu
    assert result.metrics["telemetry_worker_cores"] == sorted(cores - {cpu})
    assert result.metrics["telemetry_worker_idle"] is True       # the loop without SCHED_FIFO
    assert os.sched_getaffinity(0) == cores                     # the caller's thread back as it was
    assert f"core {cpu}" in result.summary


def test_a_core_that_is_not_there_or_a_pin_outside_real_time_exits_2(tmp_path, capsys):
    missing = max(os.sched_getaffinity(0)) + 1
    status = cli.main(["run", "--mode", "realtime", "--cpu", str(missing), "--out", str(tmp_path),
                       "-i", "virtual", "-c", "x"])
    assert status == 2 and f"--cpu {missing}: not one of the cores" in capsys.readouterr().err
    status = cli.main(["run", "--cpu", "0", "--out", str(tmp_path), "-i", "virtual", "-c", "x"])
    assert status == 2 and "--cpu pins the real-time loop" in capsys.readouterr().err


# ------------------------------------------------------------------------------ run directory


def test_run_directory_names_are_unique(tmp_path):
    now = dt.datetime(2026, 1, 2, 3, 4, 5)
    a = RunDirectory.create(tmp_path, "ARCBF", "lockstep", now=now)
    b = RunDirectory.create(tmp_path, "ARCBF", "lockstep", now=now)
    assert a.path.name == "20260102-030405-ARCBF-lockstep"
    assert b.path.name == "20260102-030405-ARCBF-lockstep-2"


def test_metrics_json_is_strict(tmp_path):
    rundir = RunDirectory.create(tmp_path, "PID", "realtime")
    path = rundir.write_metrics({"rms_deg": math.nan, "x": np.float64(1.5), "nested": {"y": [math.inf, 2]}})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"rms_deg": None, "x": 1.5, "nested": {"y": [None, 2]}}


def test_can_log_closes_once_and_keeps_every_frame(tmp_path):
    path = tmp_path / "can.blf"
    log = CanLog(path)
    for i in range(100):
        msg = can.Message(arbitration_id=0x110, is_extended_id=False, data=bytes([i, 0, 0, 0, 0, 0, 0]),
                          timestamp=1.7e9 + i * 1e-3, channel="hil-demo-84959582")   # no BLF channel number
        log(msg)
    log.close()
    log.close()
    log(can.Message(arbitration_id=0x110))                    # after close: dropped, no error
    frames = _read_blf(path)
    assert len(frames) == 100 == log.frames
    assert [f.data[0] for f in frames] == list(range(100))


def test_lockstep_over_the_bus_with_the_rig_sensor_set_reproduces_offline(tmp_path):
    """The rig scenario in lockstep over a bus: only its frames go out (ArmAngle, Pressures,
    ValveSpool; no ArmEncoder or ArmAcceleration), and the run is the offline one to within
    two encoder counts at every period, half a count RMS (the bus carries the command at 1 mV:
    the arm moves a fraction of a count apart, a count flips at another period, and the
    valve-aware law's estimator answers the flip)."""
    from controller.params import load_scenario

    rig_path = Path(__file__).resolve().parents[3] / "controller" / "scenarios" / "rig.toml"
    result = run_demo(NodeOptions(mode="lockstep", duration_s=1.0, scenario=rig_path, no_rrd=True,
                                  out=tmp_path, rt_priority=None, startup_timeout_s=5.0),
                      emit=lambda text: None)
    assert result.metrics["outcome"] == "completed" and result.metrics["link"]["total_rejected"] == 0
    sent = result.metrics["emulator"]["frames_sent"]
    assert sent["ArmAngle"] == sent["Pressures"] == sent["ValveSpool"] == sent["LockstepTick"] > 1000
    assert sent["ArmEncoder"] == sent["ArmAcceleration"] == 0
    rec = read_recording(result.rundir.path)
    e_bus = rec["e_rad"]
    assert np.isfinite(rec["spool_position_m"]).all()    # reported over CAN
    rig = load_scenario(rig_path).with_valve(1e-5, "backlash")
    e_off = run_offline(rig, rig.case("case1"), "ARCBF", 1.0).recording["e_rad"]
    count = 2 * math.pi / 2 ** 20
    diff_counts = np.abs(e_bus - e_off) / count
    print(f"bus - offline: max {diff_counts.max():.3f} counts, RMS {np.sqrt(np.mean(diff_counts ** 2)):.3f}")
    assert len(e_bus) == len(e_off) and diff_counts.max() <= 2.001
    assert np.sqrt(np.mean(diff_counts ** 2)) <= 0.5
    rms_bus, rms_off = (float(np.sqrt(np.mean(e ** 2))) for e in (e_bus, e_off))
    assert rms_bus == pytest.approx(rms_off, rel=0.05)


@pytest.mark.slow
def test_the_can_log_rotates_by_size_and_keeps_every_frame(tmp_path):
    """``--can-log-part-mb``: the log rotates into numbered parts; together they hold every frame."""
    from hil.can.canlog import log_parts
    result = run_demo(NodeOptions(mode="lockstep", duration_s=1.0, out=tmp_path, rt_priority=None, no_rrd=True,
                                  can_log_part_mb=0.05), emit=lambda text: None)
    m = result.metrics
    parts = log_parts(result.rundir.can_log_path)
    assert len(parts) == m["can_log"]["parts"] >= 3
    assert parts[-1].name == "can.blf" and parts[0].name == "can.000.blf"
    assert sum(len(_read_blf(p)) for p in parts) == m["can_log"]["frames"]
    assert m["disk"]["can_log_parts_pruned"] == 0 and not m["disk"]["stopped_by_budget"]


@pytest.mark.slow
def test_a_disk_budget_prunes_old_can_log_parts_then_stops_the_run(tmp_path):
    """Over ``--disk-budget-mb`` the oldest CAN log parts go first; when the recording alone
    exceeds it the run stops (safe command, files complete) and says why."""
    result = run_demo(NodeOptions(mode="lockstep", duration_s=20.0, out=tmp_path, rt_priority=None, no_rrd=True,
                                  can_log_part_mb=0.05, disk_budget_mb=0.6), emit=lambda text: None)
    m = result.metrics
    assert m["outcome"] == "stopped (disk budget)" and result.exit_status == 0
    assert m["disk"]["stopped_by_budget"] and m["disk"]["can_log_parts_pruned"] >= 1
    assert m["controller_time_s"] < 20.0
    assert len(read_recording(result.rundir.path)) == m["samples_recorded"]
    frames = _read_blf(result.rundir.can_log_path)
    command = protocol.database().get_message_by_name("ValveCommand")
    last = [command.decode(bytes(f.data)) for f in frames[-30:] if f.arbitration_id == command.frame_id]
    assert last and str(last[-1]["mode"]) == "safe_stop"                # the run ended with the safe command


@pytest.mark.slow
def test_telemetry_decimates_beyond_its_full_rate_duration(tmp_path):
    """``--telemetry-full-s``: every period for that long, then every 10th, so a long run's .rrd
    grows ten times slower (the recording keeps every period)."""
    from hil.telemetry.rrd import read_rrd
    result = run_demo(NodeOptions(mode="lockstep", duration_s=1.0, out=tmp_path, rt_priority=None,
                                  telemetry_full_s=0.5), emit=lambda text: None)
    entities = read_rrd(result.rundir.path / "telemetry.rrd")
    timing = entities["/timing/compute"]
    t = np.asarray(timing.time_s)
    assert np.count_nonzero(t < 0.5 - 1e-9) == 1000                     # every period first
    assert 95 <= np.count_nonzero(t >= 0.5 - 1e-9) <= 101               # then every 10th
    assert len(read_recording(result.rundir.path)) == 2001


def test_a_limit_cycling_law_is_handed_to_the_pid_and_the_switch_is_an_event(tmp_path, rig):
    """The issue's case over the bus: the paper's gains on rig.toml with the static law limit-cycle
    against the 50 Hz spool. The node's guard (--fallback pid, the default) hands the valve to the
    PID in time, and the switch is in metrics.json (an event, with the CAN log's time) and in
    the run's guard entry; the run completes on the PID."""
    from controller.params import scenario_toml

    rig_path = Path(__file__).resolve().parents[3] / "controller" / "scenarios" / "rig.toml"
    mapping = tomllib.loads(rig_path.read_text())
    mapping["arc"].update(k1_per_s=200.0, k2_pa_s_per_rad=5e7, k3_per_s=80.0)
    mapping["arc"]["valve"]["model"] = "static"
    mapping["arc"]["disturbance"].update(gamma_d1n_pa_per_rad=0.0, gamma_d2n_per_s2=0.0)
    mapping["estimation"]["pressure_observer_hz"] = 0.0
    path = tmp_path / "paper-gains.toml"
    path.write_text(scenario_toml(mapping))
    result = run_demo(NodeOptions(mode="lockstep", duration_s=1.5, scenario=path, no_rrd=True,
                                  out=tmp_path, rt_priority=None, startup_timeout_s=5.0),
                      emit=lambda text: None)
    m = result.metrics
    assert m["outcome"] == "completed" and m["guard"]["active_at_end"] == "PID"
    trip = m["guard"]["trip"]
    assert trip["reason"] in ("limit_cycle", "saturation") and trip["t_s"] < 0.26
    events = [e for e in m["supervisor"]["events"] if e["reason"] == "fallback"]
    assert len(events) == 1 and "PID took over" in events[0]["message"]
    assert "CAN log time" in events[0]["message"] and events[0]["t_s"] == trip["t_s"]
    rec = read_recording(result.rundir.path)
    after = rec["t_s"] > trip["t_s"] + 0.3
    assert np.abs(np.degrees(rec["e_rad"][after])).max() < 0.05


@pytest.mark.parametrize(("kind", "params", "hint"), [
    ("swapped", {"channel": "p1", "other": "p2"}, "P1 and P2 look swapped"),
    ("inverted", {"channel": "q"}, "reversed"),
])
@pytest.mark.slow
def test_a_commissioning_mistake_faults_the_node_with_what_it_points_at(tmp_path, kind, params, hint):
    """rig.toml over the bus, the mistake made at 1 s: on main the swap completed at 0.49 deg
    without an event and the reversed encoder ran 2 deg to the tracking limit."""
    from plant_emulator.faults import fault, schedule

    rig_path = Path(__file__).resolve().parents[3] / "controller" / "scenarios" / "rig.toml"
    telemetry = kind == "swapped"            # the residuals in Rerun, once
    result = run_demo(NodeOptions(mode="lockstep", duration_s=1.5, scenario=rig_path, no_rrd=not telemetry,
                                  out=tmp_path, rt_priority=None, startup_timeout_s=5.0),
                      emit=lambda text: None, faults=schedule(fault(kind, 1.0, **params)))
    m = result.metrics
    alarm = m["residuals"]["alarm"]
    assert m["outcome"] == "fault" and m["supervisor"]["fault_reason"] == alarm["reason"]
    assert alarm["reason"] in ("model_residual", "flow_residual") and hint in alarm["message"]
    assert 1.0 < alarm["t_s"] <= 1.2 and m["max_abs_deg"] < 0.06
    if telemetry:
        from hil.telemetry import RRD_NAME, read_rrd

        data = read_rrd(result.rundir.path / RRD_NAME)
        force = data["/supervision/residual/force_balance"]
        flow = data["/supervision/residual/flow_balance"]
        assert set(data["/supervision/residual/alarm_at"].values.ravel()) == {1.0}
        before = force.time_s < 1.0
        assert force.values[before].max() < 1.0 and flow.values[before].max() < 1.0
        assert max(force.values[~before].max(), flow.values[flow.time_s >= 1.0].max()) > 1.0


@pytest.mark.parametrize("mode, allowed", [("realtime", 0.2), ("lockstep", 0.0)])
def test_the_estimator_allows_for_a_late_frame_in_real_time_only(tmp_path, mode, allowed):
    """In real time the rig law's estimator allows for a sample as old as the sensor
    timeout (a frame that came late), as the plausibility monitor does; lockstep is exact."""
    from pathlib import Path

    from hil.node.run import prepare_controller_node

    rig = Path(__file__).resolve().parents[3] / "controller" / "scenarios" / "rig.toml"
    options = NodeOptions(mode=mode, scenario=rig, out=tmp_path, no_rrd=True, sensor_timeout_s=0.2,
                          duration_s=0.1)
    prepared = prepare_controller_node(options, emit=lambda text: None)
    node = prepared.controller
    for attribute in ("inner", "primary"):                  # the residual monitor, the guard
        node = getattr(node, attribute, node)
    assert node.estimator.sample_age_allowance_s == allowed
    if prepared.telemetry is not None:
        prepared.telemetry.close()


@pytest.mark.parametrize("rig", [False, True], ids=["native", "canopen"])
def test_demo_on_a_given_bus_gives_the_private_channels_run(tmp_path, rig):
    """``hil demo -i INTERFACE -c CHANNEL`` (the vcan tier's way onto vcan0): both nodes on
    their own connection to that bus; in lockstep the run is the private channel's, digit for
    digit."""
    from hil.can.canopen.rig import shipped_rig_path

    def demo(out, **kw):
        return run_demo(NodeOptions(mode="lockstep", duration_s=0.3, out=tmp_path / out, rt_priority=None,
                                    no_rrd=True, rig=shipped_rig_path() if rig else None),
                        emit=lambda text: None, **kw)

    channel = f"given-{uuid.uuid4().hex[:8]}"
    private, given = demo("private"), demo("given", bus_config={"interface": "virtual", "channel": channel})
    assert given.metrics["outcome"] == private.metrics["outcome"] == "completed"
    assert given.metrics["demo"]["channel"] == channel
    for key in FOUNDATION_KEYS:
        assert given.metrics[key] == private.metrics[key]


def test_demo_refuses_a_channel_without_an_interface(capsys):
    assert cli.main(["demo", "-c", "vcan0", "--duration-s", "0.1"]) != 0
    assert "-c/--channel needs -i/--interface" in capsys.readouterr().err
