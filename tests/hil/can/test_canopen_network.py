"""The master's LoggedNetwork and LockedLog: what goes out is logged before what answers it."""

from __future__ import annotations

import threading

import can

from hil.can.canopen.network import LockedLog, LoggedNetwork


class _AnsweringBus(can.BusABC):
    """A bus whose device answers from another thread within the send call, as an emulated
    device on python-can's virtual bus can (the answer is logged by the receiving thread)."""

    def __init__(self, log: LockedLog) -> None:
        super().__init__(channel="answering")
        self.log = log
        self.answering: list[threading.Thread] = []

    def send(self, msg, timeout=None):
        answer = can.Message(arbitration_id=0x701, data=b"\x00", is_extended_id=False)
        thread = threading.Thread(target=self.log.on_message_received, args=(answer,))
        thread.start()
        self.answering.append(thread)
        thread.join(0.2)                 # the answer is logged now unless the log is held

    def _recv_internal(self, timeout):
        return None, False


def test_a_sent_frame_is_logged_before_the_answer_it_got():
    logged: list[int] = []

    class Writer:
        def on_message_received(self, msg):
            logged.append(msg.arbitration_id)

    log = LockedLog(Writer())
    bus = _AnsweringBus(log)
    network = LoggedNetwork(bus, log)
    network.send_message(0x000, b"\x82\x00")                   # NMT reset communication
    for thread in bus.answering:
        thread.join(1.0)
    assert logged == [0x000, 0x701]
    bus.shutdown()
