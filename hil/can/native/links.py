"""What the controller's two CAN links share (:mod:`.lockstep_link`, :mod:`.realtime_link`).

Both implement the :class:`~hil.loops.link.PlantLink` seam over any ``can.BusABC`` the
caller opened, one per emulator mode:

* :class:`~hil.can.native.lockstep_link.LockstepCanLink`: ``read()`` waits for the
  LockstepTick of the period it expects (with that period's three sensor frames, all
  valid) and returns the sample at plant time ``t = k * period``; ``write()`` answers with
  ValveCommand(tick = k). This is the controller half of the lockstep handshake.
* :class:`~hil.can.native.realtime_link.RealtimeCanLink`: keeps the freshest valid frame
  of each sensor message with its receive timestamp; ``read()`` returns the freshest
  sample, or raises :class:`~hil.errors.SensorTimeoutError` when any sensor frame is
  older than the timeout (the stale policy: never hand the controller a stale
  measurement, let the supervisor decide). ``write()`` sends the command at once.

Every frame received (accepted or rejected) and every frame sent is queued for the CAN log
(a python-can writer such as :class:`hil.can.canlog.CanLog`) and written by
:meth:`flush_log`, which the real-time loop calls after the command has gone out (so a
BLF container compression never delays a command) and the lockstep link calls after each
write.

Rejected frames are counted by the link's :class:`~hil.can.native.receiver.FrameReceiver`
(:attr:`counts`) and never used.

ControllerHeartbeat goes out through :class:`hil.can.native.heartbeat.HeartbeatSender`: on
python-can's ``socketcan`` bus the kernel's broadcast manager sends it every 100 ms
(``send_periodic``; ``send_heartbeat`` then only changes the node state, a
``modify_data``, and those frames are neither counted in ``frames_sent`` nor logged: they
never pass through the link); on other buses ``send_heartbeat`` sends one frame, on the
loop's schedule.
"""


from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from hil.can.busconfig import send_retrying, transmit_queue_full
from hil.can.native import protocol
from hil.can.native.heartbeat import HeartbeatSender
from hil.can.native.protocol import AliveCounter
from hil.can.native.receiver import Decoded, FrameReceiver, ReceiverCounts
from hil.can.native.sensor_set import MESSAGE_CHANNELS, SensorSet
from hil.can.queued_log import BUS_ERRORS, LogWriter, QueuedLogLink
from hil.can.timestamps import receive_time
from hil.errors import ProtocolError, TransportError

#: The sensor frames of the paper's ideal sensor set (a link's default :class:`SensorSet`).
SENSOR_MESSAGES = SensorSet().messages
#: Messages whose latest frame in a discarded backlog is still checked: the valve's state
#: (a fault latched before the node started must be seen before it activates).
STATE_MESSAGES = ("ValveStatus", "EmulatorHeartbeat")

NODE = "CONTROLLER"




def controller_rx_ids() -> tuple[int, ...]:
    """Identifiers of the messages the DBC lists CONTROLLER as a receiver of."""
    db = protocol.database()
    return tuple(sorted(m.frame_id for m in db.messages if NODE in m.receivers))


def controller_can_filters() -> list[dict]:
    """python-can ``can_filters`` for the controller's receive IDs (standard 11-bit IDs).

    Pass them to the bus constructor (``open_bus(..., can_filters=...)``):
    python-can-remote ignores ``set_filters`` after connecting.
    """
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in controller_rx_ids()]


@dataclass(frozen=True, slots=True)
class ValveStatusView:
    """The latest accepted ValveStatus."""

    state: str
    """DBC label: disabled, active or fault."""
    fault_code: str
    """DBC label: none, command_timeout, overpressure, ..."""
    last_command_tick: int
    rx_s: float
    """Receive timestamp (the bus's, time.time() domain)."""

    @property
    def is_fault(self) -> bool:
        return self.state == "fault"


class CanLinkBase(QueuedLogLink):
    """What both native links share: sending, checking, counting (the log queue, receiving
    and closing: :class:`~hil.can.queued_log.QueuedLogLink`)."""

    def __init__(self, bus: can.BusABC, *, log: LogWriter | None = None,
                 clock: Callable[[], float] = time.time,
                 sensor_set: SensorSet | None = None) -> None:
        self._start_log_queue(bus, log)
        self.sensor_set = sensor_set if sensor_set is not None else SensorSet()
        """The frames a sample set is made of (the scenario's sensor set; the paper's by default)."""
        self._sensor_messages = self.sensor_set.messages
        self.clock = clock
        self.receiver = FrameReceiver(node=NODE)
        self.valve_status: ValveStatusView | None = None
        self.emulator_heartbeat: Decoded | None = None
        self.frames_sent = 0
        self.send_retries = 0
        """Sends retried because the transmit queue was full (ENOBUFS), ridden through."""
        self.last_send_s = math.nan
        """Wall time (``clock``) the last frame was sent."""
        self._command_counter = AliveCounter()
        self._heartbeat = HeartbeatSender(bus, NODE, node_state="init", send=self._send)

    # ---------------------------------------------------------------- counts and log

    @property
    def counts(self) -> ReceiverCounts:
        """Accepted and rejected frames (by message and reason) of this link's receiver."""
        return self.receiver.counts

    # ---------------------------------------------------------------- bus access

    def _send(self, msg: can.Message) -> float:
        if self._closed:
            raise TransportError("the CAN link is closed")
        now = self.clock()
        msg.timestamp = now
        msg.is_rx = False
        try:
            self.send_retries += send_retrying(self.bus, msg)
        except BUS_ERRORS as exc:
            full = " (the transmit queue stayed full)" if transmit_queue_full(exc) else ""
            raise TransportError(f"sending {msg.arbitration_id:#x} on the CAN bus failed{full}: {exc}") from exc
        self.frames_sent += 1
        self.last_send_s = now
        if self.log is not None:
            self._pending_log.append(msg)
        return now

    def _accept(self, msg: can.Message) -> Decoded | None:
        """Check one frame; keep ValveStatus and EmulatorHeartbeat; return it if accepted.

        Raises:
            ProtocolError: a sensor frame that this node's sensor set does not have (the two
                nodes run different scenarios).
        """
        decoded = self.receiver.accept(msg)
        if decoded is None:
            return None
        name = decoded.name
        if name in MESSAGE_CHANNELS and name not in self._sensor_messages:
            raise ProtocolError(
                f"the emulator sends {name} frames, which this node's sensor set (channels "
                f"{list(self.sensor_set.channels)}, frames {list(self._sensor_messages)}) does "
                f"not have: run both nodes with the same scenario")
        if name == "ValveStatus":
            self.valve_status = ValveStatusView(
                state=decoded.label("state"), fault_code=decoded.label("fault_code"),
                last_command_tick=int(decoded["last_command_tick"]),
                rx_s=self._rx_time(decoded.timestamp_s))
        elif name == "EmulatorHeartbeat":
            self.emulator_heartbeat = decoded
        return decoded

    def _rx_time(self, timestamp_s: float) -> float:
        """The bus's receive timestamp if plausible (time.time() domain), else now."""
        return receive_time(timestamp_s, self.clock())

    def _on_accepted(self, decoded: Decoded) -> None:
        """Hook for a subclass: an accepted frame (after ValveStatus/heartbeat handling)."""

    def poll(self) -> int:
        """Drain the bus without blocking (``recv(timeout=0)`` until empty, at most
        ``max_frames_per_poll`` frames); check, count and log each. Returns the frames taken."""
        n = 0
        while n < self.max_frames_per_poll:
            msg = self._recv(0.0)
            if msg is None:
                break
            n += 1
            decoded = self._accept(msg)
            if decoded is not None:
                self._on_accepted(decoded)
        if len(self._pending_log) > self.max_log_queue:
            self.flush_log()
        return n

    def drain_for(self, duration_s: float, monotonic: Callable[[], float] = time.monotonic) -> int:
        """Receive, check, count and log frames for ``duration_s`` of wall time."""
        end = monotonic() + duration_s
        n = 0
        while (remaining := end - monotonic()) > 0.0:
            msg = self._recv(remaining)
            if msg is None:
                continue
            n += 1
            decoded = self._accept(msg)
            if decoded is not None:
                self._on_accepted(decoded)
        return n

    # ---------------------------------------------------------------- commands

    def _command_tick(self) -> int:
        raise NotImplementedError

    def write_safe(self) -> float:
        """Send the safe command: 0 V, enable off, mode safe_stop. Returns the send time."""
        return self._send(protocol.encode_valve_command(
            0.0, False, "safe_stop", self._command_tick(), self._command_counter.next()))

    def write_fault_reset(self) -> float:
        """Send ValveCommand(mode = fault_reset, 0 V, enable off): clears a latched valve fault."""
        return self._send(protocol.encode_valve_command(
            0.0, False, "fault_reset", self._command_tick(), self._command_counter.next()))

    def send_heartbeat(self, node_state: str, uptime_ms: int) -> float:
        """ControllerHeartbeat with the supervisor's ``node_state`` (DBC label).

        Software: one frame now. Kernel (socketcan): the broadcast manager's cycle, started
        by the first call; a changed state replaces its frames (with ``uptime_ms``).
        Returns the send time (``clock``), or the time of the call on the kernel path.
        """
        if self._closed:
            raise TransportError("the CAN link is closed")
        if self._heartbeat.beat(node_state, uptime_ms=int(uptime_ms)):
            return self.last_send_s
        return self.clock()

    @property
    def heartbeat_mode(self) -> str:
        """``"kernel"`` (socketcan's broadcast manager) or ``"software"``."""
        return self._heartbeat.mode

    # ---------------------------------------------------------------- life cycle

    def _before_close(self) -> None:
        self._heartbeat.stop()      # kernel: lets the last state (e.g. "stopping") go out first

    def stats(self) -> dict[str, object]:
        """Frame counts for metrics.json."""
        counts = self.counts
        return {
            "frames_received": self.frames_received,
            "frames_sent": self.frames_sent,
            "accepted": dict(counts.accepted),
            "rejected_by_reason": {str(k): v for k, v in counts.by_reason().items()},
            "rejected_by_message": {name: {str(r): n for r, n in per.items() if n}
                                    for name, per in counts.rejected.items()
                                    if any(per.values())},
            "unknown_ids": {f"{k:#x}": v for k, v in counts.unknown_ids.items()},
            "total_rejected": counts.total_rejected,
            "heartbeat": self._heartbeat.mode,
            "send_retries": self.send_retries,
        }
