"""The time a frame reached this machine's bus, for both protocols' real-time links.

A sample's time is its encoder frame's receive timestamp (python-can's ``msg.timestamp``,
the ``time.time()`` domain: SocketCAN's kernel stamp, the virtual bus's send time, over
the python-can-remote hub the sender's, which :mod:`hil.can.hub_server` keeps), not the
time the link took it off its queue: a frame that waited there while the loop computed (up
to a period, a burst after a stall) would carry the wait into the sample's time, and so
into every derivative the estimator takes. A bus that gives no plausible stamp (none, another clock) falls back
to the local clock.
"""

from __future__ import annotations

#: How far a frame's stamp may lie before the local clock and still be taken [s] (older:
#: another clock, or none).
PLAUSIBLE_AGE_S = 10.0
#: How far after it (two clocks of one machine read a few microseconds apart) [s].
PLAUSIBLE_LEAD_S = 0.01


def receive_time(timestamp_s: float, now_s: float) -> float:
    """``timestamp_s`` if it is a plausible receive time on the clock ``now_s`` was read
    from (time.time() domain), else ``now_s``."""
    if now_s - PLAUSIBLE_AGE_S < timestamp_s <= now_s + PLAUSIBLE_LEAD_S:
        return timestamp_s
    return now_s
