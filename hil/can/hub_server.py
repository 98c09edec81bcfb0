"""``python -m hil.can.hub_server``: python-can-remote's hub, its per-receiver copy cheaper.

The same server and arguments as ``python -m can_remote`` (``-i virtual -H 127.0.0.1 -p
PORT``), with one change: python-can's ``virtual`` channel gives every receiver its own
copy of a frame with ``copy.deepcopy`` (through ``Message.__deepcopy__``, the memo, the
slot names), which py-spy found to be 43 % of the hub's time holding the interpreter (230
of 531 samples; hil bench-hil --rig on rig.toml, 1 kHz, 8 frames a period). A frame's
fields are immutable but its ``data``; :func:`copy_frame` gives the same new Message
(``Message.__copy__``, a fresh ``bytearray``) at a fraction of the cost. And the heap
loaded at start is frozen (``gc.freeze``), so that a full collection never scans it. The hub of
:func:`hil.can.hub.remote_hub` is this one; ``python -m can_remote`` still works as it did.
"""

from __future__ import annotations

import copy
import gc
import sys

import can
import can.interfaces.virtual as virtual


def copy_frame(msg: can.Message, memo: dict | None = None) -> can.Message:
    """A copy of ``msg`` that shares nothing mutable with it (what ``deepcopy`` gives)."""
    out = copy.copy(msg)
    out.data = bytearray(msg.data)
    return out


def main(argv: list[str] | None = None) -> None:
    virtual.deepcopy = copy_frame        # the channel's copy for each receiver (VirtualBus.send)
    from can_remote.__main__ import main as serve

    gc.collect()                         # what is loaded now is never scanned again: a full
    gc.freeze()                          # collection is no stall of every frame in flight

    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    serve()


if __name__ == "__main__":
    main()
