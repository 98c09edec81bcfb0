"""``python -m hil.can.hub_server``: python-can-remote's hub, its per-receiver copy cheaper.

The same server and arguments as ``python -m can_remote`` (``-i virtual -H 127.0.0.1 -p
PORT``), with one change: python-can's ``virtual`` channel gives every receiver its own
copy of a frame with ``copy.deepcopy`` (through ``Message.__deepcopy__``, the memo, the
slot names), which py-spy found to be 43 % of the hub's time holding the interpreter (230
of 531 samples; hil bench-hil --rig on rig.toml, 1 kHz, 8 frames a period). A frame's
fields are immutable but its ``data``; :func:`copy_frame` gives the same new Message
(``Message.__copy__``, a fresh ``bytearray``) at a fraction of the cost. And the heap
loaded at start is frozen (``gc.freeze``), so that a full collection never scans it.

A frame keeps its sender's timestamp (:func:`send_keeping_stamp`) where the sender stamped
it on this machine's clock (python-can-remote carries ``msg.timestamp`` both ways; the
emulators stamp every frame as they send it); a frame without one is stamped on arrival,
as python-can's channel does. On a CAN bus a frame's receive stamp is within a frame time of
its sending; a hub stamp instead added the hub's intake (its websocket thread, the sender's
socket buffer): a sample whose value was 2-4 ms older than its stamp after every stall of
the hub, an error spike the estimator took for motion. The hub of
:func:`hil.can.hub.remote_hub` is this one; ``python -m can_remote`` still works as it did.
"""

from __future__ import annotations

import copy
import gc
import sys
import time

import can
import can.interfaces.virtual as virtual

from hil.can.timestamps import receive_time


def copy_frame(msg: can.Message, memo: dict | None = None) -> can.Message:
    """A copy of ``msg`` that shares nothing mutable with it (what ``deepcopy`` gives)."""
    out = copy.copy(msg)
    out.data = bytearray(msg.data)
    return out


_channel_send = virtual.VirtualBus.send


def send_keeping_stamp(bus: virtual.VirtualBus, msg: can.Message, timeout: float | None = None) -> None:
    """The virtual channel's send, with the sender's stamp kept where it is a plausible time
    on this machine's clock (:func:`hil.can.timestamps.receive_time`), else the time now.
    ``msg`` itself is left as it was: a periodic task in the hub (a SYNC producer over it)
    sends one Message again and again, and a stamp written into it would be kept for every
    later send."""
    stamp = receive_time(msg.timestamp, time.time())
    if stamp != msg.timestamp:
        msg = copy.copy(msg)              # (the channel copies it per receiver anyway)
        msg.timestamp = stamp
    bus.preserve_timestamps = True
    _channel_send(bus, msg, timeout)


def main(argv: list[str] | None = None) -> None:
    virtual.deepcopy = copy_frame        # the channel's copy for each receiver (VirtualBus.send)
    virtual.VirtualBus.send = send_keeping_stamp
    from can_remote.__main__ import main as serve

    gc.collect()                         # what is loaded now is never scanned again: a full
    gc.freeze()                          # collection is no stall of every frame in flight

    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    serve()


if __name__ == "__main__":
    main()
