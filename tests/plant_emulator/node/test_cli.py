"""Tests for plant_emulator/node/cli.py (``plant-emulator``, ``python -m plant_emulator``): a
duration, one-line errors, signals that leave a complete log, lockstep across processes.

The cross-process tests look at the wall clock and assert loosely.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time

import can
import pytest

from hil.can.native import protocol
from hil.can.native.receiver import FrameReceiver
from plant_emulator.node.cli import main
from tests.hubutil import python_env, remote_hub, stop_process
from tests.plant_emulator.node.support import (
    Controller,
    channels,
    lockstep_run,
)


def test_main_runs_for_a_duration_and_writes_the_log(tmp_path, capsys):
    log = tmp_path / "cli.blf"
    status = main(["--mode", "realtime", "-i", "virtual", "-c", f"emu-cli-{next(channels)}",
                   "--duration-s", "0.05", "--log", str(log), "--valve-mode", "deadzone",
                   "--eps", "2e-5"])
    out = capsys.readouterr().out.splitlines()
    assert status == 0
    assert out[0].startswith("plant-emulator: realtime") and "deadzone valve eps 2e-05 m" in out[0]
    assert out[-1].startswith("plant-emulator: stopped:")
    frames = list(can.LogReader(log))
    assert sum(m.arbitration_id == 0x110 for m in frames) >= 1


@pytest.mark.parametrize("rig", [False, True], ids=["native", "rig"])
def test_real_time_takes_its_fifo_priority_once_built_not_during_its_start_up(rig, monkeypatch, capsys):
    import plant_emulator.node.cli as cli
    from plant_emulator.rig import node as rig_node

    events = []
    monkeypatch.setattr(cli, "set_fifo", lambda pid, priority: events.append(("fifo", pid, priority)) or True)
    node_class = rig_node.RigEmulatorNode if rig else cli.EmulatorNode
    original_init, original_run = node_class.__init__, node_class.run

    def built(self, *args, **kwargs):
        original_init(self, *args, **kwargs)
        events.append("built")

    def run(self, *args, **kwargs):
        events.append("run")
        return original_run(self, *args, **kwargs)

    monkeypatch.setattr(node_class, "__init__", built)
    monkeypatch.setattr(node_class, "run", run)
    argv = ["--mode", "realtime", "-i", "virtual", "-c", f"emu-cli-{next(channels)}", "--duration-s", "0.02",
            "--rt-priority", "40"]
    if rig:
        argv += ["--rig", "hil/rigs/emulated.toml"]
    assert main(argv) == 0
    assert events == ["built", ("fifo", 0, 40), "run"]
    assert "SCHED_FIFO 40" in capsys.readouterr().out.splitlines()[0]


def test_fifo_is_for_real_time_only_and_a_refusal_is_said(monkeypatch):
    import argparse

    import plant_emulator.node.cli as cli

    asked = []
    monkeypatch.setattr(cli, "set_fifo", lambda pid, priority: asked.append(priority) or False)
    assert cli._priority_text(argparse.Namespace(mode="lockstep", rt_priority=40)) == ""
    assert cli._priority_text(argparse.Namespace(mode="realtime", rt_priority=0)) == ""
    assert asked == []
    text = cli._priority_text(argparse.Namespace(mode="realtime", rt_priority=40))
    assert asked == [40] and "SCHED_FIFO 40 refused (needs CAP_SYS_NICE)" in text


@pytest.mark.parametrize("argv, message", [
    (["--scenario", "/nonexistent/scenario.toml"], "cannot read scenario"),
    (["--case", "no-such-case"], "no case"),
    (["--eps=-1e-5"], "--eps"),
    (["--command-timeout-s", "0"], "command_timeout_s"),
])
def test_main_reports_errors_in_one_line(argv, message, capsys):
    status = main([*argv, "-i", "virtual", "-c", f"emu-cli-{next(channels)}"])
    err = capsys.readouterr().err
    assert status == 2
    assert message in err and len(err.strip().splitlines()) == 1


def _start_emulator(channel: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "plant_emulator", "-i", "remote", "-c", channel, *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=python_env())


def _wait_for_frames(bus: can.BusABC, frame_id: int, n: int, timeout_s: float) -> int:
    seen, give_up = 0, time.monotonic() + timeout_s
    while seen < n and time.monotonic() < give_up:
        msg = bus.recv(0.1)
        if msg is not None and msg.arbitration_id == frame_id:
            seen += 1
    return seen


@pytest.mark.crossprocess
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
@pytest.mark.slow
def test_signal_leaves_a_complete_readable_log(tmp_path, signum):
    log = tmp_path / "emu.blf"
    encoder_id = protocol.database().get_message_by_name("ArmEncoder").frame_id
    with remote_hub(tmp_path / "hub.log") as channel:
        proc = _start_emulator(channel, "--mode", "realtime", "--log", str(log))
        try:
            with can.Bus(interface="remote", channel=channel) as observer:
                assert _wait_for_frames(observer, encoder_id, 1, 20.0) == 1, "no sensor frames"
                seen = 1 + _wait_for_frames(observer, encoder_id, 10**9, 1.0)  # ~1 s of running
            proc.send_signal(signum)
            out, err = proc.communicate(timeout=10.0)
        finally:
            stop_process(proc)
    assert proc.returncode == 0, err
    assert "plant-emulator: stopped:" in out
    frames = list(can.LogReader(log))                      # reads to the end without error
    encoders = [m for m in frames if m.arbitration_id == encoder_id]
    assert len(encoders) >= seen >= 100                    # the log has at least what we saw
    receiver = FrameReceiver()
    assert all(receiver.accept(m) is not None for m in encoders)
    assert frames[-1].timestamp >= frames[0].timestamp


@pytest.mark.crossprocess
@pytest.mark.slow
def test_lockstep_over_the_hub_matches_the_in_process_node(paper, tmp_path):
    n_ticks = 200
    commands = [3.0 * math.sin(0.05 * k) for k in range(n_ticks)]
    db = protocol.database()
    encoder_id = db.get_message_by_name("ArmEncoder").frame_id
    local = [db.decode_message(frame_id, data) for frame_id, data in lockstep_run(paper, commands)
             if frame_id == encoder_id]
    assert len(local) == n_ticks + 1

    hub: dict[int, tuple[float, float]] = {}
    with remote_hub(tmp_path / "hub.log") as channel:
        proc = _start_emulator(channel, "--mode", "lockstep", "--command-timeout-s", "inf")
        try:
            with can.Bus(interface="remote", channel=channel) as bus:
                ctl = Controller(bus)
                latest = None
                give_up = time.monotonic() + 30.0
                while len(hub) < n_ticks + 1 and time.monotonic() < give_up:
                    msg = bus.recv(0.5)
                    frame = None if msg is None else ctl.receiver.accept(msg)
                    if frame is None:
                        continue
                    if frame.name == "ArmEncoder":
                        latest = frame
                    elif frame.name == "LockstepTick" and latest is not None:
                        k = int(frame["tick"])
                        hub.setdefault(k, (latest["angle_rad"], latest["rate_rad_s"]))
                        if k < n_ticks:
                            ctl.command(commands[k], k)    # a re-sent set gets its command again
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=10.0)
        finally:
            stop_process(proc)
    assert proc.returncode == 0, err
    assert sorted(hub) == list(range(n_ticks + 1))
    assert [hub[k] for k in range(n_ticks + 1)] == [(v["angle_rad"], v["rate_rad_s"]) for v in local]
