"""The hub's cheaper per-receiver copy: the same frame as deepcopy gives, sharing nothing mutable."""

from __future__ import annotations

import copy

import can

from hil.can.hub import remote_hub
from hil.can.hub_server import copy_frame


def test_the_copy_is_what_deepcopy_gives():
    msg = can.Message(timestamp=12.5, arbitration_id=0x181, is_extended_id=False, dlc=8,
                      data=bytes(range(8)), channel="hub", is_rx=True)
    ours, theirs = copy_frame(msg), copy.deepcopy(msg)
    assert ours.equals(theirs, timestamp_delta=0.0) and ours.channel == theirs.channel
    assert ours.is_rx == theirs.is_rx and ours.dlc == theirs.dlc
    ours.data[0] = 0xFF                                           # its own bytes
    assert msg.data[0] == 0
    error = can.Message(is_error_frame=True, arbitration_id=0x20000004, is_extended_id=True, dlc=8,
                        data=bytes(8))
    assert copy_frame(error).equals(copy.deepcopy(error))


def test_the_hub_carries_frames_between_two_clients():
    with remote_hub() as url:
        a = can.Bus(interface="remote", channel=url)
        b = can.Bus(interface="remote", channel=url)
        try:
            for i in range(20):
                a.send(can.Message(arbitration_id=0x100 + i, data=[i] * 8, is_extended_id=False))
            got = [b.recv(5.0) for _ in range(20)]
        finally:
            a.shutdown()
            b.shutdown()
    assert [m.arbitration_id for m in got] == [0x100 + i for i in range(20)]
    assert [bytes(m.data) for m in got] == [bytes([i] * 8) for i in range(20)]


def test_the_hub_keeps_a_senders_stamp_and_stamps_a_frame_without_one():
    """A frame's stamp is its sender's where the sender gave one on this clock (the emulators
    stamp what they send): the hub's intake delay is not the sample's age. A frame without
    a stamp (0, or another clock's) is stamped when it reaches the hub."""
    import time

    with remote_hub() as url:
        a = can.Bus(interface="remote", channel=url)
        b = can.Bus(interface="remote", channel=url)
        try:
            stamped = time.time() - 0.5                       # sent half a second ago
            a.send(can.Message(arbitration_id=0x181, data=[1], is_extended_id=False, timestamp=stamped))
            before = time.time()
            a.send(can.Message(arbitration_id=0x182, data=[2], is_extended_id=False))   # timestamp 0
            a.send(can.Message(arbitration_id=0x183, data=[3], is_extended_id=False, timestamp=12345.0))
            got = {m.arbitration_id: m.timestamp for m in (b.recv(5.0) for _ in range(3))}
            after = time.time()
        finally:
            a.shutdown()
            b.shutdown()
    assert got[0x181] == stamped
    assert before - 0.01 <= got[0x182] <= after and before - 0.01 <= got[0x183] <= after


def test_a_periodic_frame_through_the_hub_is_stamped_at_each_send():
    """A SYNC producer over the hub is a periodic task in the hub, which sends one Message
    again and again: each send gets its own stamp (one written into the Message would be
    kept as the sender's for every later send)."""
    with remote_hub() as url:
        a = can.Bus(interface="remote", channel=url)
        b = can.Bus(interface="remote", channel=url)
        try:
            task = a.send_periodic(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), 0.01)
            got = [b.recv(5.0) for _ in range(6)]
            task.stop()
        finally:
            a.shutdown()
            b.shutdown()
    stamps = [m.timestamp for m in got]
    gaps = [later - earlier for earlier, later in zip(stamps, stamps[1:])]
    assert all(0.002 < gap < 0.1 for gap in gaps), gaps
