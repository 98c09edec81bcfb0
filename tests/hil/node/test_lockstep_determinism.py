"""A lockstep run is a simulation: its outcome does not depend on the host's load.

``hil demo`` (native and ``--rig``) runs as a process of its own while busy processes hold
every core, and is stopped (SIGSTOP) for 0.7 s mid-run, as a laptop that suspends or a VM
that is descheduled would be. Its metrics must equal an idle run's to the last digit: the
valve watchdog and the controller's wait for its tick are dead-peer timeouts of seconds in
lockstep, and CANopen heartbeats are produced and judged in plant time
(:data:`hil.can.busconfig.DEAD_PEER_S`). A dead peer is still caught, within that timeout.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from controller.params import load_scenario
from hil import cli
from hil.can.busconfig import DEAD_PEER_S
from hil.can.canopen.rig import load_rig, shipped_rig_path
from hil.can.native.links import controller_can_filters
from hil.node.options import NodeOptions
from hil.node.run import run_controller_node
from plant_emulator.node import EmulatorNode, receive_filters
from plant_emulator.rig import RigEmulatorNode

REPO = Path(__file__).resolve().parents[3]
RIG_SCENARIO = REPO / "controller" / "scenarios" / "rig.toml"
DURATION_S = 1.5
STOP_S = 0.7

#: What a run's wall clock may change in metrics.json: timings, frame counts (republishes,
#: heartbeats during the bring-up), log sizes, the private channel's name.
WALL_KEYS = {"wall_s", "timing", "link", "can_log", "disk", "bus", "demo", "emulator", "rig",
             "telemetry", "options"}


def _outcome(metrics: dict) -> dict:
    """Everything in metrics.json that the run's frames decide."""
    return {k: v for k, v in metrics.items() if k not in WALL_KEYS}


def _demo_args(out: Path, rig: bool) -> list[str]:
    return ["demo", "--scenario", str(RIG_SCENARIO), "--duration-s", str(DURATION_S),
            "--out", str(out), "--no-rrd"] + (["--rig"] if rig else [])


def _metrics(out: Path) -> dict:
    (path,) = out.glob("*/metrics.json")
    return json.loads(path.read_text())


def _hogged_and_stopped(out: Path, rig: bool) -> tuple[dict, float]:
    """``hil demo`` as a process; once its loop runs, a busy loop holds each core and the
    process is SIGSTOPped for :data:`STOP_S`; its metrics and the longest tick's wall time."""
    hogs: list[subprocess.Popen] = []
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from hil.cli import main; sys.exit(main())",
                             *_demo_args(out, rig)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            if "controller in the loop" in line and not hogs:
                hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                        for _ in range(os.cpu_count() or 2)]

                def pause() -> None:
                    time.sleep(0.2)
                    proc.send_signal(signal.SIGSTOP)
                    time.sleep(STOP_S)
                    proc.send_signal(signal.SIGCONT)
                threading.Thread(target=pause, daemon=True).start()
        assert proc.wait(60) == 0, "".join(lines)
    finally:
        proc.kill()
        for hog in hogs:
            hog.kill()
            hog.wait()
    assert hogs, "".join(lines)
    metrics = _metrics(out)
    return metrics, metrics["timing"]["tick_wall_max_s"]


@pytest.mark.slow
@pytest.mark.parametrize("rig", [False, True], ids=["native", "canopen"])
def test_a_hogged_and_stopped_lockstep_run_gives_the_idle_runs_metrics(tmp_path, rig):
    assert cli.main(_demo_args(tmp_path / "idle", rig)) == 0
    idle = _metrics(tmp_path / "idle")
    loaded, longest_tick_s = _hogged_and_stopped(tmp_path / "loaded", rig)
    assert longest_tick_s > 0.6, "the stop did not land inside the run"
    assert idle["outcome"] == "completed"
    assert _outcome(loaded) == _outcome(idle)


class _Clock:
    """A wall clock the test moves."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_the_native_emulators_lockstep_watchdog_is_the_dead_peer_timeout(paper):
    """In lockstep the valve watchdog waits :data:`DEAD_PEER_S` of wall time (a stopped host
    is not a dead controller), in real time a real valve's 0.1 s; a silent controller still
    takes the valve to neutral and fault once that has passed."""
    bus = can.Bus(interface="virtual", channel="test-dead-peer-native", can_filters=receive_filters())
    clock = _Clock()
    try:
        lockstep = EmulatorNode(bus, paper, mode="lockstep", clock=clock)
        realtime = EmulatorNode(bus, paper, mode="realtime", clock=clock)
        assert lockstep.command_timeout_s == DEAD_PEER_S >= 1.0
        assert realtime.command_timeout_s == 0.1
        lockstep.valve.command("normal", True, 0.5)          # driven: the watchdog armed
        lockstep._last_command_wall = clock.t
        clock.t += 0.7                                       # a 0.7 s stop of the host
        lockstep._due(clock())
        assert lockstep.valve_state == "active"
        clock.t += DEAD_PEER_S                               # the controller is gone
        lockstep._due(clock())
        assert lockstep.valve_state == "fault" and lockstep.fault_code == "command_timeout"
        assert lockstep.u_v == 0.0
    finally:
        bus.shutdown()


@pytest.mark.slow
def test_canopen_lockstep_heartbeats_are_in_plant_time(paper, tmp_path):
    """Over CANopen in lockstep the devices beat on plant time once SYNC 0 is out, and the
    master judges the ages on the same clock: while the pair waits (a stopped host), no beat
    is due and none ages; the beats that come are one 0x1017 period of plant time apart."""
    rig = load_rig(shipped_rig_path())
    channel = "test-plant-time-beats"
    emulator_bus = can.Bus(interface="virtual", channel=channel)
    sniffer = can.Bus(interface="virtual", channel=channel)
    node = RigEmulatorNode(emulator_bus, paper, rig, mode="lockstep")
    assert node.rpdo_timeout_s == DEAD_PEER_S
    other = can.Bus(interface="virtual", channel=channel + "-rt")
    try:
        assert RigEmulatorNode(other, paper, rig, mode="realtime").rpdo_timeout_s == 0.1
    finally:
        other.shutdown()
    stop = threading.Event()
    thread = threading.Thread(target=node.run, args=(stop,), daemon=True)
    thread.start()
    controller_bus = can.Bus(interface="virtual", channel=channel)
    try:
        beats_at: list[float] = []
        options = NodeOptions(mode="lockstep", duration_s=1.0, out=tmp_path, rt_priority=None,
                              rig=shipped_rig_path(), no_rrd=True)

        def count_beats() -> None:
            while not stop.is_set():
                msg = sniffer.recv(0.05)
                if msg is not None and msg.arbitration_id == 0x700 + rig.valve.node_id and node._synced:
                    beats_at.append(node.plant.t)
        watcher = threading.Thread(target=count_beats, daemon=True)
        watcher.start()
        result = run_controller_node(controller_bus, options, emit=lambda text: None)
    finally:
        stop.set()
        thread.join(5.0)
        node.close()
        for bus in (emulator_bus, controller_bus, sniffer):
            bus.shutdown()
    assert result.metrics["outcome"] == "completed", result.metrics["supervisor"]
    period = node.devices["valve"].heartbeat_period_s
    assert period > 0.0
    # one beat per 0x1017 period of plant time over the run (its wall time is another matter)
    assert len(beats_at) == pytest.approx(1.0 / period, abs=1.5)
    gaps = [b - a for a, b in zip(beats_at, beats_at[1:])]
    assert gaps and max(gaps) <= period + 2 * paper.timing.control_period_s
