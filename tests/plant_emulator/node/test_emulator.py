"""Tests for plant_emulator/node/emulator.py (with its timing modes): the emulator CAN node.

In one process on python-can's ``virtual`` bus, the node is driven pass by pass with
``step_once`` (lockstep needs no threads and no wall clock) or, for the timeouts of real
time, with a simulated clock. Only the real-time rate check looks at the wall clock, and it
asserts loosely.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import can
import pytest

from controller.errors import ConfigError
from controller.types import ValveCommand
from hil.can.native import protocol
from hil.can.native.receiver import Decoded, FrameReceiver
from hil.can.native.sensor_set import SensorSet
from hil.loops.inprocess import InProcessLink
from plant_emulator.node import EmulatorNode
from plant_emulator.plant import HydraulicArmPlant
from plant_emulator.sensors import SensorModel
from tests.plant_emulator.node.support import (
    QUIET,
    SENSOR_NAMES,
    Controller,
    corrupt_frame,
    lockstep_run,
    names,
    take,
)


def test_lockstep_answers_each_command_with_one_sample_set(paper, buses):
    emu_bus, ctl_bus = buses
    ctl = Controller(ctl_bus)
    with EmulatorNode(emu_bus, paper, **QUIET) as node:
        node.start()
        first = ctl.drain()
        assert names(first) == [*SENSOR_NAMES, "ValveStatus", "LockstepTick", "EmulatorHeartbeat"]
        assert first[4]["tick"] == 0 and first[3].label("state") == "disabled"

        # The offline link with the same plant is the reference: one period per command.
        ref = InProcessLink(HydraulicArmPlant(paper), SensorModel(paper.sensors),
                            paper.timing.control_period_s, paper.timing.plant_substeps)
        status_every = round(0.01 / paper.timing.control_period_s)
        for k in range(60):
            u = 4.0 * math.sin(0.1 * k)
            ref.write(ValveCommand(u_v=round(u * 1000.0) / 1000.0))  # 1 mV on the bus
            frames = take(node, ctl, u)
            status = node.tick % status_every == 0 or k == 0  # k == 0: disabled -> active
            expected = [*SENSOR_NAMES, *(["ValveStatus"] if status else []), "LockstepTick"]
            assert names(frames) == expected, k
            assert frames[-1]["tick"] == k + 1 == node.tick
            m = SensorSet().measurement({f.name: f for f in frames[:3]})
            truth = ref.read().measurement
            assert m.q_rad == pytest.approx(truth.q_rad, abs=0.6e-6)
            assert m.dq_rad_s == pytest.approx(truth.dq_rad_s, abs=0.6e-5)
            assert m.ddq_rad_s2 == pytest.approx(truth.ddq_rad_s2, abs=0.6e-5)
            assert m.p1_pa == pytest.approx(truth.p1_pa, abs=600.0)
            assert m.p2_pa == pytest.approx(truth.p2_pa, abs=600.0)
        assert node.plant.t == 60 * paper.timing.control_period_s
        stats = node.stats
        assert stats["commands_taken"] == 60 and stats["ticks"] == 60
        assert stats["commands_rejected_total"] == 0 and stats["stale_commands"] == 0
        assert stats["valve_state"] == "active"


def test_lockstep_is_deterministic(paper):
    commands = [3.0 * math.sin(0.05 * k) + (2.0 if k > 100 else 0.0) for k in range(250)]
    first = lockstep_run(paper, commands)
    assert len(first) > 4 * len(commands)
    assert lockstep_run(paper, commands) == first


def test_republish_resends_the_waiting_sample_set(paper, buses):
    emu_bus, ctl_bus = buses
    ctl = Controller(ctl_bus)
    now = [0.0]
    with EmulatorNode(emu_bus, paper, republish_s=0.05, heartbeat_period_s=1e6,
                      clock=lambda: now[0]) as node:
        node.start()
        take(node, ctl, 1.0)
        ctl.drain()
        before = node.plant.state
        now[0] = 0.051
        node.step_once(0.0)
        again = ctl.drain()
        assert names(again) == [*SENSOR_NAMES, "LockstepTick"]
        assert again[-1]["tick"] == 1 and node.tick == 1
        assert node.plant.state == before                   # no plant time passes waiting
        assert node.stats["republishes"] == 1
        # A command for the tick already taken (the controller's re-send) is stale.
        ctl.command(1.0, 0)
        node.step_once(0.0)
        assert ctl.drain() == [] and node.stats["stale_commands"] == 1 and node.tick == 1


def test_sensor_values_saturate_at_the_dbc_range_and_are_counted(paper, buses):
    emu_bus, ctl_bus = buses
    supply = dataclasses.replace(paper.supply, supply_pressure_pa=45e6)  # beyond the 40 MPa range
    scenario = dataclasses.replace(paper, supply=supply)
    ctl = Controller(ctl_bus)
    with EmulatorNode(emu_bus, scenario, **QUIET) as node:
        node.start()
        frames = ctl.drain() + take(node, ctl, 0.0) + take(node, ctl, 0.0)
        pressures = [f for f in frames if f.name == "Pressures"]
        assert len(pressures) == 3
        assert all(f["ps_pa"] == 40e6 for f in pressures)
        assert node.stats["sensor_saturations"]["ps_pa"] == 3
        assert node.stats["sensor_saturations_total"] == 3


def _bad_frames(tick: int) -> dict[str, can.Message]:
    good = protocol.encode_valve_command(5.0, True, "normal", tick, 1)
    flipped = bytearray(good.data)
    flipped[2] ^= 0x01                                     # command_v changed, crc not updated
    short = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,
                        data=bytes(good.data[:5]))
    return {
        "bad_crc": can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,
                               data=bytes(flipped)),
        "repeated_counter": protocol.encode_valve_command(5.0, True, "normal", tick, 0),
        "skipped_counter": protocol.encode_valve_command(5.0, True, "normal", tick, 3),
        "wrong_length": short,
        "out_of_range": corrupt_frame("ValveCommand", {"command_v": 12_000, "enable": 1, "mode": 0,
                                                        "tick": tick}, 1),
    }


@pytest.mark.parametrize("reason", ["bad_crc", "repeated_counter", "skipped_counter", "wrong_length",
                                    "out_of_range"])
def test_rejected_command_is_never_applied_and_is_counted(paper, buses, reason):
    emu_bus, ctl_bus = buses
    ctl = Controller(ctl_bus)
    with EmulatorNode(emu_bus, paper, **QUIET) as node:
        node.start()
        ctl.drain()
        take(node, ctl, 1.0)                              # counter 0, tick 0: taken
        state, t = list(node.plant.state), node.plant.t
        ctl_bus.send(_bad_frames(tick=1)[reason])
        assert node.step_once(1.0)
        assert ctl.drain() == []                           # no sample set for a rejected command
        assert node.tick == 1 and node.u_v == 1.0
        assert node.plant.state == state and node.plant.t == t
        stats = node.stats
        assert stats["commands_rejected"][reason] == 1
        assert stats["commands_rejected_total"] == 1
        assert stats["frames_rejected"][reason] == 1
        assert stats["commands_taken"] == 1


def test_command_after_a_skipped_counter_is_taken_again(paper, buses):
    emu_bus, ctl_bus = buses
    with EmulatorNode(emu_bus, paper, **QUIET) as node:
        node.start()
        ctl = Controller(ctl_bus)
        take(node, ctl, 1.0)                              # counter 0
        ctl.counter = protocol.AliveCounter(5)             # as after lost frames
        ctl.command(2.0, node.tick)
        node.step_once(1.0)
        ctl.drain()
        assert node.tick == 1 and node.stats["commands_rejected"]["skipped_counter"] == 1
        take(node, ctl, 2.0)                              # counter 6: resynchronised
        assert node.tick == 2 and node.u_v == 2.0


def test_stale_ticks_are_ignored_and_counted(paper, buses):
    emu_bus, ctl_bus = buses
    ctl = Controller(ctl_bus)
    with EmulatorNode(emu_bus, paper, **QUIET) as node:
        node.start()
        for _ in range(3):
            take(node, ctl, 1.0)
        state = list(node.plant.state)
        for tick in (2, 4, 3 + 65536 + 1):                 # last one, next one, next one mod 2**16
            ctl.command(-5.0, tick)
            node.step_once(1.0)
        assert node.tick == 3 and node.u_v == 1.0 and node.plant.state == state
        assert node.stats["stale_commands"] == 3
        assert ctl.drain() == []
        ctl.command(-5.0, 3 + 65536)                       # tick is sent modulo 2**16
        node.step_once(1.0)
        assert node.tick == 4 and node.u_v == -5.0


def test_safe_stop_and_disable_drive_zero_and_clipping_is_counted(paper, buses):
    emu_bus, ctl_bus = buses
    valve = dataclasses.replace(paper.valve, u_max_v=5.0)
    ctl = Controller(ctl_bus)
    with EmulatorNode(emu_bus, dataclasses.replace(paper, valve=valve), **QUIET) as node:
        node.start()
        take(node, ctl, 8.0)
        assert node.u_v == 5.0 and node.stats["command_clips"] == 1
        assert node.plant.u == 5.0
        frames = take(node, ctl, 3.0, mode="safe_stop")
        assert node.u_v == 0.0 and node.valve_state == "disabled"
        assert [f.label("state") for f in frames if f.name == "ValveStatus"] == ["disabled"]
        take(node, ctl, 3.0, enable=False)
        assert node.u_v == 0.0 and node.plant.u == 0.0


def _statuses(frames: list[Decoded]) -> list[tuple[str, str]]:
    return [(f.label("state"), f.label("fault_code")) for f in frames if f.name == "ValveStatus"]


def test_losing_commands_drives_the_valve_to_neutral_lockstep(paper, buses):
    emu_bus, ctl_bus = buses
    ctl = Controller(ctl_bus)
    with EmulatorNode(emu_bus, paper, command_timeout_s=0.05, republish_s=0.02) as node:
        node.start()
        for _ in range(5):
            take(node, ctl, 3.0)
        assert node.valve_state == "active" and node.u_v == 3.0
        # The controller goes quiet; the node keeps serving (wall clock) until its watchdog bites.
        seen: list[tuple[str, str]] = []
        give_up = time.monotonic() + 5.0
        while ("fault", "command_timeout") not in seen and time.monotonic() < give_up:
            node.step_once(0.02)
            seen += _statuses(ctl.drain())
        assert ("fault", "command_timeout") in seen
        assert node.valve_state == "fault" and node.fault_code == "command_timeout" and node.u_v == 0.0
        assert node.stats["command_timeouts"] == 1 and node.tick == 5

        # Commands keep the handshake going but do not drive a faulted valve.
        frames = take(node, ctl, 3.0)
        assert node.tick == 6 and node.plant.u == 0.0 and node.valve_state == "fault"
        assert frames[-1].name == "LockstepTick" and frames[-1]["tick"] == 6
        # fault_reset clears it and is applied like a normal command.
        frames = take(node, ctl, 2.5, mode="fault_reset")
        assert node.valve_state == "active" and node.fault_code == "none" and node.u_v == 2.5
        assert ("active", "none") in _statuses(frames)
        assert node.stats["fault_resets"] == 1 and node.stats["command_timeouts"] == 1


def test_losing_commands_in_real_time_neutralises_while_the_plant_runs_on(paper, buses):
    emu_bus, ctl_bus = buses
    ctl = Controller(ctl_bus)
    now = [100.0]                                          # simulated wall clock
    with EmulatorNode(emu_bus, paper, mode="realtime", command_timeout_s=0.05,
                      clock=lambda: now[0]) as node:
        node.start()
        for k in range(40):                                # 1 kHz commands for 40 ms
            ctl.command(4.0, k)
            node.step_once(0.0)
            now[0] += 0.001
            node.step_once(0.0)
        assert node.valve_state == "active" and node.plant.u == 4.0
        assert node.plant.t == pytest.approx(0.04, abs=2e-4)
        ctl.drain()
        # Silence: 60 ms of simulated time in 1 ms passes.
        for _ in range(60):
            now[0] += 0.001
            node.step_once(0.0)
        frames = ctl.drain()
        assert ("fault", "command_timeout") in _statuses(frames)
        assert node.u_v == 0.0 and node.plant.u == 0.0
        assert node.plant.t == pytest.approx(0.1, abs=2e-4)   # it kept integrating, with u = 0
        assert sum(f.name == "ArmEncoder" for f in frames) == 60
        assert node.stats["command_timeouts"] == 1
        # A normal command does not clear the latched fault.
        ctl.command(4.0, 0)
        node.step_once(0.0)
        assert node.valve_state == "fault" and node.u_v == 0.0


def test_fault_recovery_policy_enable_clears_on_an_enabled_command(paper, buses):
    emu_bus, ctl_bus = buses
    ctl = Controller(ctl_bus)
    now = [0.0]
    with EmulatorNode(emu_bus, paper, command_timeout_s=0.05, fault_recovery="enable",
                      republish_s=1e6, heartbeat_period_s=1e6, clock=lambda: now[0]) as node:
        node.start()
        take(node, ctl, 1.0)
        now[0] = 0.06
        node.step_once(0.0)
        assert node.valve_state == "fault"
        take(node, ctl, 1.0, enable=False)
        assert node.valve_state == "fault"
        take(node, ctl, 1.5)
        assert node.valve_state == "active" and node.u_v == 1.5


def test_watchdog_waits_for_the_first_command(paper, buses):
    emu_bus, _ctl_bus = buses
    now = [0.0]
    with EmulatorNode(emu_bus, paper, command_timeout_s=0.05, clock=lambda: now[0]) as node:
        node.start()
        now[0] = 10.0
        node.step_once(0.0)
        assert node.valve_state == "disabled" and node.stats["command_timeouts"] == 0


def test_watchdog_is_not_armed_once_the_controller_disabled_the_valve(paper, buses):
    emu_bus, ctl_bus = buses
    ctl = Controller(ctl_bus)
    now = [0.0]
    with EmulatorNode(emu_bus, paper, command_timeout_s=0.05, republish_s=1e6,
                      heartbeat_period_s=1e6, clock=lambda: now[0]) as node:
        node.start()
        take(node, ctl, 1.0)
        assert node.valve_state == "active"
        take(node, ctl, 0.0, mode="safe_stop", enable=False)   # the end of a run
        now[0] = 10.0
        node.step_once(0.0)
        assert node.valve_state == "disabled" and node.stats["command_timeouts"] == 0
        take(node, ctl, 2.0)                                     # enabled again: armed again
        now[0] = 10.1
        node.step_once(0.0)
        assert node.valve_state == "fault" and node.stats["command_timeouts"] == 1


def _wake_after_a_stall(paper, buses, heartbeats: int, behind: int = 0):
    """An active real-time emulator (0.1 s watchdog) that stalls 108 ms while ``heartbeats``
    controller heartbeats, a command (1.5 V) and ``behind`` heartbeats more arrive; returns
    the node and its clock after its first pass on waking (the node still open)."""
    emu_bus, ctl_bus = buses
    ctl = Controller(ctl_bus)
    now = [0.0]
    hb = protocol.AliveCounter()
    node = EmulatorNode(emu_bus, paper, mode="realtime", sensor_rate_hz=1000.0, command_timeout_s=0.1,
                        republish_s=1e6, heartbeat_period_s=1e6, clock=lambda: now[0])
    node.start()
    ctl.command(1.0, 0)
    node.step_once(0.0)
    assert node.valve_state == "active"
    for _ in range(heartbeats):
        ctl_bus.send(protocol.encode_heartbeat("CONTROLLER", "active", 1, hb.next()))
    ctl.command(1.5, 1)                           # sent while the emulator was stalled
    for _ in range(behind):
        ctl_bus.send(protocol.encode_heartbeat("CONTROLLER", "active", 1, hb.next()))
    now[0] = 0.108                                # the emulator wakes 108 ms later
    node.step_once(0.0)                           # reads one frame; the rest waits
    return node, now


def test_a_stall_of_the_emulator_itself_does_not_trip_the_watchdog_on_waiting_commands(paper, buses):
    """After a stall of the emulator's own process, a command that arrived meanwhile counts,
    though other frames wait before it; with none waiting the watchdog still trips."""
    node, now = _wake_after_a_stall(paper, buses, heartbeats=1)
    with node:
        assert node.valve_state == "active" and node.stats["command_timeouts"] == 0
        assert node.u_v == 1.5
        now[0] = 0.25                             # then nothing for longer than the timeout
        node.step_once(0.0)
        assert node.valve_state == "fault" and node.stats["command_timeouts"] == 1


def test_the_watchdogs_read_of_waiting_frames_stops_at_the_waiting_command(paper, buses):
    """After the stall the watchdog reads up to the command it waits for, not past it: the
    frames behind it are taken one a pass as usual (read to an empty queue, on a busy host
    where frames come faster than the node takes them, the read did not end, and the node
    sent nothing meanwhile)."""
    node, now = _wake_after_a_stall(paper, buses, heartbeats=2, behind=5)
    with node:
        assert node.valve_state == "active" and node.stats["command_timeouts"] == 0
        assert node.u_v == 1.5
        assert node.stats["controller_heartbeats"] == 2          # the 5 behind the command wait
        for _ in range(5):
            node.step_once(0.0)
        assert node.stats["controller_heartbeats"] == 7


def test_the_watchdogs_read_of_waiting_frames_is_bounded(paper, buses, monkeypatch):
    """A babbling node cannot keep the watchdog reading: past MAX_WAITING_FRAMES it judges."""
    from plant_emulator import serving

    monkeypatch.setattr(serving, "MAX_WAITING_FRAMES", 3)
    node, _now = _wake_after_a_stall(paper, buses, heartbeats=6)   # the command behind the bound
    with node:
        assert node.valve_state == "fault" and node.stats["command_timeouts"] == 1


def test_realtime_applies_the_freshest_command_and_ignores_its_tick(paper, buses):
    emu_bus, ctl_bus = buses
    ctl = Controller(ctl_bus)
    now = [0.0]
    with EmulatorNode(emu_bus, paper, mode="realtime", sensor_rate_hz=1000.0, clock=lambda: now[0],
                      command_timeout_s=math.inf) as node:
        node.start()
        now[0] = 0.0103                                    # 10.3 ms under u = 0
        ctl.command(2.0, 999)
        ctl.command(-1.0, 7)
        node.step_once(0.0)
        node.step_once(0.0)
        assert node.u_v == -1.0 and node.stats["commands_taken"] == 2
        # Integrated up to the command under the old input: 82 whole sub-steps of 0.125 ms.
        assert node.plant.t == pytest.approx(82 * 0.000125)
        frames = ctl.drain()
        assert "LockstepTick" not in names(frames)
        # The set at t = 0, then the one due at 10 ms; the nine deadlines in between were
        # missed and skipped, not burst.
        assert sum(f.name == "ArmEncoder" for f in frames) == 2
        assert node.stats["missed_sensor_deadlines"] == 9


def test_realtime_sends_sensor_frames_at_about_the_configured_rate(paper, buses):
    emu_bus, ctl_bus = buses
    stop = threading.Event()
    node = EmulatorNode(emu_bus, paper, mode="realtime", sensor_rate_hz=1000.0)
    thread = threading.Thread(target=node.run, args=(stop,), daemon=True)
    received = {name: 0 for name in (*SENSOR_NAMES, "ValveStatus", "LockstepTick")}
    ctl = Controller(ctl_bus)
    try:
        thread.start()
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            msg = ctl_bus.recv(0.05)
            if msg is not None and (frame := ctl.receiver.accept(msg)) is not None:
                if frame.name in received:
                    received[frame.name] += 1
    finally:
        stop.set()
        thread.join(5.0)
        node.close()
    assert not thread.is_alive()
    assert received["ArmEncoder"] >= 250                   # >= 50 % of 1 kHz over 0.5 s
    assert received["ArmAcceleration"] >= 250 and received["Pressures"] >= 250
    assert received["ValveStatus"] >= 25 and received["LockstepTick"] == 0
    assert ctl.receiver.counts.total_rejected == 0


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log"])
def test_log_holds_every_frame_and_close_is_safe_twice(paper, buses, tmp_path, suffix):
    emu_bus, ctl_bus = buses
    ctl = Controller(ctl_bus)
    path = tmp_path / f"emu{suffix}"
    node = EmulatorNode(emu_bus, paper, log_path=path, **QUIET)
    node.start()
    for _ in range(30):
        take(node, ctl, 1.0)
    ctl_bus.send(_bad_frames(tick=node.tick)["bad_crc"])   # rejected frames are logged too
    node.step_once(1.0)
    logged = node.stats["log_frames"]
    node.close()
    node.close()
    frames = list(can.LogReader(path))
    assert len(frames) == logged + 1                       # + the "stopping" heartbeat
    command_id = protocol.database().get_message_by_name("ValveCommand").frame_id
    assert sum(m.arbitration_id == command_id for m in frames) == 31
    assert sum(m.arbitration_id == 0x110 for m in frames) == 31
    last = FrameReceiver().accept(frames[-1])
    assert last is not None and last.name == "EmulatorHeartbeat" and last.label("node_state") == "stopping"


def test_run_stops_on_close_from_another_thread(paper, buses):
    emu_bus, _ = buses
    node = EmulatorNode(emu_bus, paper)
    thread = threading.Thread(target=node.run, daemon=True)
    thread.start()
    while not node.stats["frames_sent"]["LockstepTick"]:
        time.sleep(0.005)
    node.close()
    thread.join(5.0)
    assert not thread.is_alive()
    node.close()


def test_configuration_errors(paper, buses, tmp_path):
    emu_bus, _ = buses
    with pytest.raises(ConfigError, match="mode"):
        EmulatorNode(emu_bus, paper, mode="turbo")
    with pytest.raises(ConfigError, match="command_timeout_s"):
        EmulatorNode(emu_bus, paper, command_timeout_s=0.0)
    with pytest.raises(ConfigError, match="fault_recovery"):
        EmulatorNode(emu_bus, paper, fault_recovery="never")
    with pytest.raises(ConfigError, match="CAN log"):
        EmulatorNode(emu_bus, paper, log_path=tmp_path / "emu.unknownsuffix")


def test_a_real_time_run_freezes_the_heap_and_a_lockstep_one_does_not(paper, buses):
    """A full collection walks every object loaded (70 ms here): in real time the node
    freezes what it holds at start, so a collection never stalls its frames; after the
    run the heap is as it was."""
    import gc

    emu_bus, _ = buses
    assert gc.get_freeze_count() == 0
    seen = {}
    for mode in ("realtime", "lockstep"):
        node = EmulatorNode(emu_bus, paper, mode=mode, **QUIET)
        stop = threading.Event()
        thread = threading.Thread(target=node.run, args=(stop,), daemon=True)
        thread.start()
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not (mode == "realtime" and gc.get_freeze_count() > 0):
            time.sleep(0.01)
            if mode == "lockstep" and time.monotonic() > deadline - 4.8:
                break
        seen[mode] = gc.get_freeze_count()
        stop.set()
        thread.join(5.0)
        node.close()
        assert gc.get_freeze_count() == 0
    assert seen["realtime"] > 0 and seen["lockstep"] == 0


def test_a_real_time_run_collects_before_its_first_frames(paper, buses, monkeypatch):
    """The collection before the freeze takes 50-70 ms with everything loaded: made after
    the first sensor frames, it was a gap that a controller gone active on them took for
    dead sensors (FAULT sensor_timeout at 50 ms in most ``hil bench-hil`` runs). It comes
    before the node sends anything."""
    import gc

    emu_bus, _ = buses
    events = []
    real_collect = gc.collect
    monkeypatch.setattr(gc, "collect", lambda *a: events.append("collect") or real_collect(*a))
    node = EmulatorNode(emu_bus, paper, mode="realtime", **QUIET)
    real_start = node.start
    monkeypatch.setattr(node, "start", lambda: (events.append("start"), real_start())[1])
    stop = threading.Event()
    thread = threading.Thread(target=node.run, args=(stop,), daemon=True)
    thread.start()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and "start" not in events:
        time.sleep(0.01)
    stop.set()
    thread.join(5.0)
    node.close()
    assert events[:2] == ["collect", "start"]
    assert gc.get_freeze_count() == 0
