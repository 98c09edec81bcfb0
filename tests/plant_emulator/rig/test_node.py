"""Tests for plant_emulator/rig/node.py: the rig emulator's RPDO watchdog in real time."""

from __future__ import annotations

import uuid

import can
import pytest

from hil.can.canopen.rig import load_rig, shipped_rig_path
from plant_emulator.rig import RigEmulatorNode

RIG = load_rig(shipped_rig_path())
SYNC = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
CW_ACTIVE = 0x0007


def _rpdo(setpoint_counts: int) -> can.Message:
    """The valve's receive PDO (control word ACTIVE, spool setpoint)."""
    return can.Message(arbitration_id=0x201, is_extended_id=False,
                       data=CW_ACTIVE.to_bytes(2, "little") + setpoint_counts.to_bytes(2, "little", signed=True))


@pytest.fixture
def active_rig(paper):
    """A real-time rig emulator on a fake clock, every node OPERATIONAL, the valve ACTIVE by an
    RPDO at t = 0.01 s (0.1 s watchdog); yields the node, the controller's bus and the clock."""
    channel = f"test-rig-node-{uuid.uuid4().hex[:8]}"
    emulator_bus = can.Bus(interface="virtual", channel=channel)
    controller_bus = can.Bus(interface="virtual", channel=channel)
    now = [0.0]
    node = RigEmulatorNode(emulator_bus, paper, RIG, mode="realtime", period_s=0.001, clock=lambda: now[0])
    try:
        node.start()
        controller_bus.send(can.Message(arbitration_id=0x000, data=[0x01, 0], is_extended_id=False))
        node.step_once(0.0)                          # NMT start, all nodes
        now[0] = 0.01
        controller_bus.send(_rpdo(1638))
        node.step_once(0.0)
        assert node.valve.valve.state == "ACTIVE" and node.rpdo_timeout_s == 0.1
        yield node, controller_bus, now
    finally:
        node.close()
        controller_bus.shutdown()
        emulator_bus.shutdown()


def test_after_a_stall_a_waiting_rpdo_keeps_the_valve_active_and_the_read_stops_there(active_rig):
    """The emulator stalls 190 ms while SYNCs, an RPDO and more SYNCs arrive: on waking, the
    watchdog reads the waiting frames up to the RPDO (it counts: no trip), not past it; the
    SYNCs behind it are taken one a pass as usual. Read to an empty queue instead, on a busy
    host where SYNC comes (1 kHz) faster than the node takes it, the read did not end: no
    heartbeat and a held plant for 0.9-4.2 s, and the controller faulted on a heartbeat."""
    node, controller_bus, now = active_rig
    syncs = node.counts["syncs"]
    for _ in range(30):
        controller_bus.send(SYNC)
    controller_bus.send(_rpdo(-1638))                # sent during the stall
    for _ in range(30):
        controller_bus.send(SYNC)
    now[0] = 0.2                                     # 190 ms after the last RPDO taken
    node.step_once(0.0)
    assert node.valve.valve.state == "ACTIVE" and node.valve.rpdo_timeouts == 0
    assert node.valve.valve.u_v == pytest.approx(-1.0, abs=1e-3)
    assert node.counts["syncs"] - syncs == 30        # the 30 SYNCs behind the RPDO still wait
    for _ in range(30):
        node.step_once(0.0)
    assert node.counts["syncs"] - syncs == 60


def test_with_no_rpdo_waiting_the_watchdog_trips(active_rig):
    """The same stall with only SYNCs waiting: read to the end, then FAULT_REACTION (EMCY 0x8250)."""
    node, controller_bus, now = active_rig
    for _ in range(30):
        controller_bus.send(SYNC)
    now[0] = 0.2
    node.step_once(0.0)
    assert node.valve.rpdo_timeouts == 1 and node.valve.valve.state in ("FAULT_REACTION", "FAULT_HOLD")
    emcys = []
    while (msg := controller_bus.recv(0.0)) is not None:
        if msg.arbitration_id == 0x081:
            emcys.append(int.from_bytes(msg.data[:2], "little"))
    assert emcys == [0x8250]
