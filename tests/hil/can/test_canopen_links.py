"""The CANopen links' clocks: the real-time link's synchronous cycle (a read waits for the
TPDOs answering a SYNC since the last read) and lockstep's heartbeat ages in plant time."""

from __future__ import annotations

import threading
import time

import can
import pytest

from hil.can.canopen.links import CanopenLockstepLink, CanopenRealtimeLink, enabled_tpdos
from hil.can.canopen.network import LoggedNetwork
from hil.can.canopen.rig import load_rig, shipped_rig_path
from hil.errors import DeviceFault

RIG = load_rig(shipped_rig_path())
CHANNELS = ("q", "dq", "ddq", "p1", "p2", "ps")


def _answer_sync(bus: can.BusABC, *, but: int | None = None) -> None:
    """Every synchronous TPDO of the run once (zeros; status word 0), ``but`` that COB-ID."""
    for _node, pdo in enabled_tpdos(RIG, CHANNELS):
        if pdo.synchronous and pdo.cob_id != but:
            bus.send(can.Message(arbitration_id=pdo.cob_id, data=pdo.codec.encode([0] * len(pdo.mapping)),
                                 is_extended_id=False))


@pytest.fixture
def pair():
    channel = f"test-canopen-link-{time.monotonic_ns()}"
    ctl, devices = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    yield ctl, devices
    ctl.shutdown()
    devices.shutdown()


def test_the_synchronous_cycle_waits_for_every_tpdo_of_the_next_sync(pair):
    ctl, devices = pair
    link = CanopenRealtimeLink(ctl, RIG, LoggedNetwork(ctl), CHANNELS, 1.0, fresh_wait_s=0.05)
    _answer_sync(devices)
    link.read()
    encoder = next(p.cob_id for n, p in enabled_tpdos(RIG, CHANNELS) if n.role == "encoder")
    _answer_sync(devices, but=encoder)              # the encoder's answer comes 3 ms later
    timer = threading.Timer(0.003, lambda: devices.send(can.Message(
        arbitration_id=encoder, data=link.tpdos[encoder].codec.encode([0] * len(link.tpdos[encoder].pdo.mapping)),
        is_extended_id=False)))
    timer.start()
    start = time.perf_counter()
    link.read()
    waited = time.perf_counter() - start
    timer.join()
    assert waited < 0.05                            # (0: it came before the read looked)
    assert link.repeated_samples == 0 and link.fresh_wait_timeouts == 0
    start = time.perf_counter()
    link.read()                                     # no SYNC answered: the window passes
    assert time.perf_counter() - start >= 0.05
    assert link.repeated_samples == 1 and link.stats()["fresh_wait_timeouts"] == 1
    immediate = CanopenRealtimeLink(ctl, RIG, LoggedNetwork(ctl), CHANNELS, 1.0)
    _answer_sync(devices)
    immediate.read()
    start = time.perf_counter()
    immediate.read()                                # no window: the freshest at once
    assert time.perf_counter() - start < 0.02 and immediate.repeated_samples == 1


def test_lockstep_heartbeat_ages_are_in_plant_time_once_sync_0_is_out(pair):
    """A host stopped for 0.7 s between two ticks ages no heartbeat; 0.35 s of plant time
    without one (the consumer time) is a device fault whatever the wall clock did."""
    ctl, devices = pair
    wall = [1000.0]
    link = CanopenLockstepLink(ctl, RIG, LoggedNetwork(ctl), CHANNELS, 1e-3, monotonic=lambda: wall[0])
    beats = [0x700 + n.node_id for n in RIG.nodes]

    stop = threading.Event()

    def devices_answer_each_sync() -> None:
        while not stop.is_set():
            msg = devices.recv(0.01)
            if msg is not None and msg.arbitration_id == 0x080:
                _answer_sync(devices)
    responder = threading.Thread(target=devices_answer_each_sync, daemon=True)
    responder.start()

    def one_period() -> None:
        link.read()
        link._pending = False
        link.ticks += 1

    for can_id in beats:
        devices.send(can.Message(arbitration_id=can_id, data=[5], is_extended_id=False))
    one_period()                                     # SYNC 0: the clock is plant time from here
    wall[0] += 0.7                                   # the host stops
    one_period()
    consumer = min(n.heartbeat_timeout_s for n in RIG.nodes)
    try:
        with pytest.raises(DeviceFault, match="no heartbeat for"):
            for _ in range(int(consumer / 1e-3) + 2):    # 0.35 s of plant time, no beat
                one_period()
    finally:
        stop.set()
        responder.join(1.0)
    assert link.ticks == int(consumer / 1e-3) + 1


def test_sync_from_the_loop_follows_each_rpdo(pair):
    """sync_source = "loop": the SYNC goes out right after the RPDO (CiA 301's order: the
    valve acts on it and the devices sample at that SYNC), the safe command's included, so
    in FAULT a synchronous valve still acts; a read sends its own only where no write came
    before it."""
    from controller.types import ValveCommand

    ctl, devices = pair
    link = CanopenRealtimeLink(ctl, RIG, LoggedNetwork(ctl), CHANNELS, 1.0, sync_from_loop=True,
                               fresh_wait_s=0.0)

    def sent() -> list[int]:
        ids = []
        while (msg := devices.recv(0.0)) is not None:
            ids.append(msg.arbitration_id)
        return ids

    _answer_sync(devices)
    link.read()
    assert sent() == [0x080]                        # the first read: its own SYNC
    link.write(ValveCommand(u_v=1.0))
    rpdo = link._rpdo.cob_id
    assert sent() == [rpdo, 0x080]
    _answer_sync(devices)
    link.read()
    assert sent() == []                             # the SYNC after the write was this period's
    link.write_safe()
    assert sent() == [rpdo, 0x080]
    link.read()
    link.read()                                     # no write in between: its own SYNC
    assert sent() == [0x080]
    producer = CanopenRealtimeLink(ctl, RIG, LoggedNetwork(ctl), CHANNELS, 1.0)
    _answer_sync(devices)
    producer.read()
    producer.write(ValveCommand(u_v=1.0))
    assert sent() == [rpdo]                         # a producer's SYNC: none from the link


def test_a_sample_is_timed_by_its_encoder_frame_not_by_the_read(pair):
    """A TPDO that waited in the queue while the loop computed carries the time it reached
    the bus, not the time the read took it: the wait (up to a period, a burst after a stall)
    would otherwise enter the estimator's every derivative (over the hub: the valve-aware
    ARCBF chattered into its guard's limit-cycle trip in runs with 10-30 % repeated samples)."""
    ctl, devices = pair
    link = CanopenRealtimeLink(ctl, RIG, LoggedNetwork(ctl), CHANNELS, 1.0)
    _answer_sync(devices)
    sent = time.time()
    time.sleep(0.02)                                 # the loop busy: the frames queue
    sample = link.read()
    assert sent - 0.005 <= sample.t_s <= sent + 0.005
    assert time.time() - sample.t_s >= 0.02


def test_receive_time_takes_a_plausible_stamp_else_the_local_clock():
    from hil.can.timestamps import receive_time
    assert receive_time(99.5, 100.0) == 99.5
    assert receive_time(100.005, 100.0) == 100.005           # two clocks read microseconds apart
    assert receive_time(0.0, 100.0) == 100.0                 # no stamp
    assert receive_time(50.0, 100.0) == 100.0                # another clock
    assert receive_time(float("nan"), 100.0) == 100.0
    assert receive_time(101.0, 100.0) == 100.0
