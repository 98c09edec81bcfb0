"""The loops' :class:`~hil.loops.link.PlantLink` seam over CANopen, with the node supervision.

The same contract as the native links (:mod:`hil.can.native.links`): ``read``, ``write``,
``write_safe``, ``write_fault_reset``, ``write_stop``, ``send_heartbeat``, ``poll``,
``drain_for``, ``flush_log``, ``valve_status``, ``stats``, ``close``; the loops, the
supervisor, telemetry and recordings do not know which protocol runs. After
:meth:`hil.can.canopen.master.RigMaster.bring_up` the link alone reads the bus:

* A transmit PDO is decoded in one step by its :class:`~hil.can.canopen.codec.PdoCodec`
  and scaled to SI by the rig file (``si = (raw - offset) * scale``). A PDO of the wrong
  length raises :class:`~hil.can.canopen.codec.PdoLengthError` (a ProtocolError: FAULT).
* :class:`CanopenLockstepLink`: ``read`` sends one SYNC and waits for every enabled
  transmit PDO answering it; the sample is at ``t = k * period``. ``write`` sends the
  valve's receive PDO (control word ACTIVE, spool setpoint). A missing PDO is a
  :class:`~hil.errors.SensorTimeoutError`.
* :class:`CanopenRealtimeLink`: SYNC from python-canopen's producer (or from the loop,
  right after each RPDO: ``[master] sync_source = "loop"``); ``read`` returns the freshest value of every
  channel, and raises SensorTimeoutError when one is older than ``sensor_timeout_s``. The
  sample's time is its encoder TPDO's receive stamp (:mod:`hil.can.timestamps`), not the
  time the read took it off the queue.
* Supervision, which python-canopen leaves to the application (it stores heartbeats and
  EMCYs, it watches nothing): every read checks each node's last heartbeat against its
  consumer time, and an EMCY from any node or a heartbeat in a state other than
  OPERATIONAL raises :class:`~hil.errors.DeviceFault`. In lockstep the ages are in plant
  time once the first SYNC is out (the clock ``wall time of SYNC 0 + k * period``, which
  stands still while the pair waits, as the emulated devices' heartbeats do): a busy or
  stopped host cannot age a heartbeat, and a device that stops beating is caught at the
  same tick in every run. Real time judges them on the wall clock. The valve's status word leaving
  ACTIVE makes :attr:`valve_status` a fault (the loops' VALVE_FAULT).
* ``write_safe`` sends the control word DISABLED with the hold setpoint (FAULT, in the
  period it latched); ``write_stop`` sends HOLD (the end of a run; the master then takes
  the valve to DISABLED and stops the nodes).
* The controller's own heartbeat (0x700 + master node ID, OPERATIONAL) goes out from
  :meth:`send_heartbeat` on the loop's schedule.

Every frame received and sent is queued for the CAN log and written by :meth:`flush_log`.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import can

from controller.types import Measurement, ValveCommand
from hil.can.busconfig import DEAD_PEER_S
from hil.can.queued_log import BUS_ERRORS, QueuedLogLink
from hil.can.timestamps import receive_time
from hil.can.canopen.codec import PdoCodec, PdoLengthError
from hil.can.canopen.network import LoggedNetwork
from hil.can.canopen.profiles import (
    CONTROL_WORDS,
    CW_RESET,
    NMT_OPERATIONAL,
    emcy_meaning,
    nmt_state_name,
    valve_state,
)
from hil.can.canopen.rig import NodeConfig, PdoConfig, RigFile
from hil.errors import (
    DeviceFault,
    ProtocolError,
    SensorTimeoutError,
    StopRequested,
    TransportError,
)
from hil.loops.link import SensorSample

SYNC_COB_ID = 0x080
CHANNELS = ("q", "dq", "ddq", "p1", "p2", "ps")


def enabled_tpdos(rig: RigFile, channels: Iterable[str]) -> list[tuple[NodeConfig, PdoConfig]]:
    """The transmit PDOs a run needs: the valve's status PDO and every one carrying a channel
    of ``channels`` (the scenario's sensor set)."""
    wanted = set(channels) | {"status_word"}
    return [(node, pdo) for node in rig.nodes for pdo in node.tpdos if wanted & set(pdo.channels)]


def rig_can_filters(rig: RigFile, master_id: int | None = None) -> list[dict]:
    """python-can ``can_filters`` for what the master receives: its nodes' TPDOs, SDO answers,
    heartbeats and boot-ups, EMCYs (NMT and SYNC from a third party too, to log them)."""
    ids = {0x000, SYNC_COB_ID}
    for node in rig.nodes:
        ids |= {0x580 + node.node_id, 0x700 + node.node_id, 0x080 + node.node_id}
        ids |= {p.cob_id for p in node.tpdos}
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(ids)]


@dataclass(frozen=True, slots=True)
class CanopenValveStatus:
    """The valve's latest status word, as the loops read a valve status."""

    status_word: int
    rx_s: float

    @property
    def state(self) -> str:
        return valve_state(self.status_word)

    @property
    def is_fault(self) -> bool:
        return self.state != "ACTIVE"

    @property
    def fault_code(self) -> str:
        return f"status word {self.status_word:#06x}: {self.state} (CiA 408), not ACTIVE"


class _Tpdo:
    __slots__ = ("codec", "label", "node", "pdo", "rx_s", "sent_s", "seq", "slots", "values")

    def __init__(self, node: NodeConfig, pdo: PdoConfig) -> None:
        self.node, self.pdo, self.codec = node, pdo, pdo.codec
        self.slots = tuple((m.channel, m.scale, m.offset) for m in pdo.mapping)
        self.label = f"{node.name} {pdo.label}"
        self.values: dict[str, float] = {}
        self.rx_s = -math.inf
        self.sent_s = math.nan
        self.seq = 0


class CanopenLinkBase(QueuedLogLink):
    """What both CANopen links share (see the module docstring; the log queue, receiving and
    closing: :class:`~hil.can.queued_log.QueuedLogLink`)."""

    def __init__(self, bus: can.BusABC, rig: RigFile, network: LoggedNetwork, channels: Iterable[str], *,
                 nodes: Iterable[NodeConfig] | None = None, hold_setpoint_counts: int = 0, log=None,
                 clock: Callable[[], float] = time.time,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self._start_log_queue(bus, log)
        self.rig, self.network = rig, network
        self.channels = tuple(channels)
        rig.check_channels([c for c in self.channels])
        self.nodes = tuple(nodes) if nodes is not None else rig.nodes
        self.clock, self._monotonic = clock, monotonic
        network.log = self                         # sends are queued with the received frames
        self.tpdos = {pdo.cob_id: _Tpdo(node, pdo) for node, pdo in enabled_tpdos(rig, self.channels)
                      if node in self.nodes}
        valve = rig.valve
        rpdo = next(p for p in valve.rpdos if "u_v" in p.channels)
        self._rpdo = rpdo
        self._rpdo_codec: PdoCodec = rpdo.codec
        self._rpdo_slots = tuple(m.channel for m in rpdo.mapping)
        self._setpoint = next(m for m in rpdo.mapping if m.channel == "u_v")
        self.hold_setpoint_counts = int(hold_setpoint_counts)
        self._heartbeat_ids = {0x700 + n.node_id: n for n in self.nodes}
        self._emcy_ids = {0x080 + n.node_id: n for n in self.nodes}
        now = monotonic()
        self.last_heartbeat_s = {n.node_id: now for n in self.nodes}
        self.nmt_states = {n.node_id: NMT_OPERATIONAL for n in self.nodes}
        self._fault: str | None = None
        self.valve_status: CanopenValveStatus | None = None
        self.spool_position_m = math.nan
        self.pdos_received = 0
        self.longest_sender_gap_s = 0.0
        """The longest time between two consecutive encoder TPDOs by their timestamps [s],
        every one received: the device not answering (over the hub too, which keeps the
        sender's stamps)."""
        self.emcys: list[dict[str, Any]] = []
        self.length_errors = 0
        self.unexpected_frames = 0
        self.last_send_s = math.nan
        self.encoder_rx_s = math.nan
        self._master_id = rig.master.node_id
        self._cw_active = CONTROL_WORDS["ACTIVE"]

    # ---------------------------------------------------------------- log

    def on_message_received(self, msg: can.Message) -> None:
        """The network's sends land here (queued for the log with the frames received)."""
        self.last_send_s = msg.timestamp
        if self.log is not None:
            self._pending_log.append(msg)

    @property
    def frames_sent(self) -> int:
        return self.network.frames_sent

    # ---------------------------------------------------------------- receive

    def _handle(self, msg: can.Message) -> _Tpdo | None:
        """Take one frame: a TPDO is decoded into its slots (returned); heartbeats and EMCYs
        feed the supervision.

        Raises:
            PdoLengthError: a TPDO whose length is not its mapping's.
        """
        can_id = msg.arbitration_id
        tpdo = self.tpdos.get(can_id)
        if tpdo is not None:
            if msg.is_remote_frame or msg.is_error_frame:
                return None
            try:
                raw = tpdo.codec.decode(msg.data)
            except PdoLengthError:
                self.length_errors += 1                # counted, then the caller decides
                raise
            values = tpdo.values
            for (channel, scale, offset), r in zip(tpdo.slots, raw):
                if channel == "status_word":
                    self.valve_status = CanopenValveStatus(int(r), msg.timestamp)
                elif channel is not None:
                    values[channel] = (r - offset) * scale
            tpdo.rx_s = self._monotonic()
            if "q" in values and tpdo.node.role == "encoder":
                self.encoder_rx_s = receive_time(msg.timestamp, self.clock())
                gap = msg.timestamp - tpdo.sent_s      # every encoder TPDO, read or not
                if gap > self.longest_sender_gap_s:    # False while NaN
                    self.longest_sender_gap_s = gap
            tpdo.sent_s = msg.timestamp
            tpdo.seq += 1
            self.pdos_received += 1
            if "x_v" in values:
                self.spool_position_m = values["x_v"]
            return tpdo
        node = self._heartbeat_ids.get(can_id)
        if node is not None and msg.data:
            state = msg.data[0] & 0x7F
            self.last_heartbeat_s[node.node_id] = self._beat_clock()
            self.nmt_states[node.node_id] = state
            if state != NMT_OPERATIONAL and self._fault is None:
                self._fault = (f"{node.label} left OPERATIONAL: its heartbeat says "
                               f"{nmt_state_name(state)}")
            return None
        node = self._emcy_ids.get(can_id)
        if node is not None:
            data = bytes(msg.data)
            code = int.from_bytes(data[0:2], "little") if len(data) >= 2 else 0
            if code != 0:          # 0x0000: "error reset / no error"
                self.emcys.append({"node": node.name, "code": f"{code:#06x}", "meaning": emcy_meaning(code),
                                   "register": data[2] if len(data) > 2 else 0})
                if self._fault is None:
                    self._fault = f"EMCY {code:#06x} ({emcy_meaning(code)}) from {node.label}"
            return None
        self.unexpected_frames += 1
        return None

    def supervise(self) -> None:
        """Raise DeviceFault for an EMCY, a node out of OPERATIONAL, or a heartbeat older than
        its node's consumer time."""
        if self._fault is not None:
            raise DeviceFault(self._fault)
        now = self._beat_clock()
        last = self.last_heartbeat_s
        for node in self.nodes:
            age = now - last[node.node_id]
            if age > node.heartbeat_timeout_s:
                self._fault = (f"{node.label}: no heartbeat for {age:.3f} s (consumer time "
                               f"{node.heartbeat_timeout_s:g} s)")
                raise DeviceFault(self._fault)

    def _beat_clock(self) -> float:
        """The clock heartbeat ages are judged on [s]: the wall clock (lockstep: plant time)."""
        return self._monotonic()

    def poll(self) -> int:
        """Take what the bus holds without blocking (supervision data, PDOs); return the count."""
        return self._drain_queued(self._take)

    def _drain_queued(self, handle: Callable[[can.Message], object]) -> int:
        """``handle`` every frame the bus holds now (at most ``max_frames_per_poll``); the count."""
        n = 0
        while n < self.max_frames_per_poll:
            msg = self._recv(0.0)
            if msg is None:
                break
            n += 1
            handle(msg)
        if len(self._pending_log) > self.max_log_queue:
            self.flush_log()
        return n

    def _take(self, msg: can.Message) -> None:
        """Handle a frame outside a read (a fault's safe-state periods, the end of a run): a
        malformed PDO is counted, not raised."""
        try:
            self._handle(msg)
        except PdoLengthError:
            pass

    def drain_for(self, duration_s: float) -> int:
        end = self._monotonic() + duration_s
        n = 0
        while (remaining := end - self._monotonic()) > 0.0:
            msg = self._recv(remaining)
            if msg is None:
                continue
            n += 1
            self._take(msg)
        return n

    # ---------------------------------------------------------------- send

    def _send_rpdo(self, control_word: int, setpoint_counts: float) -> float:
        if self._closed:
            raise TransportError("the CAN link is closed")
        values = [control_word if slot == "control_word" else setpoint_counts if slot == "u_v" else 0
                  for slot in self._rpdo_slots]
        data = self._rpdo_codec.encode(values)
        return self.network.send(can.Message(arbitration_id=self._rpdo.cob_id, data=data,
                                             is_extended_id=False))

    def _command(self, u_v: float) -> float:
        setpoint = self._setpoint
        counts = u_v / setpoint.scale + setpoint.offset
        if not math.isfinite(counts):
            raise ProtocolError(f"valve command {u_v!r} V cannot be sent")
        return self._send_rpdo(self._cw_active, counts)

    def write_safe(self) -> float:
        """Control word DISABLED, spool setpoint the hold setpoint."""
        return self._send_rpdo(CONTROL_WORDS["DISABLED"], self.hold_setpoint_counts)

    def write_stop(self) -> float:
        """The end of a run: control word HOLD (the valve follows its hold setpoint)."""
        return self._send_rpdo(CONTROL_WORDS["HOLD"], self.hold_setpoint_counts)

    def write_fault_reset(self) -> float:
        """A rising edge of control word bit 3 (fault reset), DISABLED."""
        self._send_rpdo(CONTROL_WORDS["DISABLED"], self.hold_setpoint_counts)
        return self._send_rpdo(CONTROL_WORDS["DISABLED"] | CW_RESET, self.hold_setpoint_counts)

    def send_heartbeat(self, node_state: str, uptime_ms: int) -> float:
        """The master's heartbeat: OPERATIONAL (STOPPED once ``node_state`` is "stopping")."""
        if self._closed:
            raise TransportError("the CAN link is closed")
        state = 0x04 if node_state == "stopping" else NMT_OPERATIONAL
        return self.network.send(can.Message(arbitration_id=0x700 + self._master_id, data=[state],
                                             is_extended_id=False))

    heartbeat_mode = "software"

    def _sync(self) -> float:
        return self.network.send(can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False))

    # ---------------------------------------------------------------- sample

    def _measurement(self) -> Measurement:
        v: dict[str, float] = {}
        for tpdo in self.tpdos.values():
            v.update(tpdo.values)
        nan = math.nan
        get = v.get
        ch = self.channels
        return Measurement(q_rad=get("q", nan), dq_rad_s=get("dq", nan) if "dq" in ch else nan,
                           ddq_rad_s2=get("ddq", nan) if "ddq" in ch else nan,
                           p1_pa=get("p1", nan), p2_pa=get("p2", nan),
                           ps_pa=get("ps", nan) if "ps" in ch else nan, x_v_m=self.spool_position_m)

    # ---------------------------------------------------------------- life cycle


    def stats(self) -> dict[str, object]:
        status = self.valve_status
        return {
            "protocol": "canopen",
            "frames_received": self.frames_received,
            "frames_sent": self.network.frames_sent,
            "pdos_received": self.pdos_received,
            "rejected_by_reason": {"pdo_length": self.length_errors},
            "total_rejected": self.length_errors,
            "unexpected_frames": self.unexpected_frames,
            "emcy": list(self.emcys),
            "valve": {"status_word": math.nan if status is None else status.status_word,
                      "spool_actual_m": self.spool_position_m},
            "nmt_states": {n.name: self.nmt_states[n.node_id] for n in self.nodes},
            "heartbeat": self.heartbeat_mode,
        }


class CanopenLockstepLink(CanopenLinkBase):
    """Lockstep over CANopen: one SYNC, one period (see the module docstring).

    Args:
        period_s: the control period; sample k is at ``t = k * period_s``.
        timeout_s: wall time a read waits for the PDOs answering its SYNC (a dead peer:
            default :data:`~hil.can.busconfig.DEAD_PEER_S`).
        stop_event: when set during a wait, :meth:`read` raises StopRequested.
    """

    def __init__(self, bus: can.BusABC, rig: RigFile, network: LoggedNetwork, channels: Iterable[str],
                 period_s: float, timeout_s: float = DEAD_PEER_S, *, stop_event: threading.Event | None = None,
                 wait_slice_s: float = 0.05, **kwargs) -> None:
        super().__init__(bus, rig, network, channels, **kwargs)
        if not (period_s > 0.0 and timeout_s > 0.0):
            raise ValueError("period_s and timeout_s must be > 0")
        self.period_s, self.timeout_s = float(period_s), float(timeout_s)
        self.stop_event, self.wait_slice_s = stop_event, wait_slice_s
        self.ticks = 0
        self._pending = False
        self.wait_s = 0.0
        self._sync0_s: float | None = None

    def _beat_clock(self) -> float:
        """Plant time once SYNC 0 is out (wall time of SYNC 0 + ticks * period), else the wall."""
        if self._sync0_s is None:
            return self._monotonic()
        return self._sync0_s + self.ticks * self.period_s

    def read(self) -> SensorSample:
        """Send SYNC k, wait for every enabled TPDO answering it; return sample k.

        Raises:
            SensorTimeoutError: a TPDO did not come within the timeout.
            DeviceFault: an EMCY, a heartbeat missing or out of OPERATIONAL.
            PdoLengthError: a TPDO of the wrong length. StopRequested, TransportError.
        """
        if self._pending:
            raise ProtocolError("lockstep: a sample was read and not answered")
        self._drain_queued(self._handle)            # the heartbeats queued since the last read
        self.supervise()
        start = self._monotonic()
        deadline = start + self.timeout_s
        waiting = set(self.tpdos)
        if self._sync0_s is None:
            self._sync0_s = start
        self._sync()
        stop = self.stop_event
        while waiting:
            remaining = deadline - self._monotonic()
            if remaining <= 0.0:
                self.wait_s += self._monotonic() - start
                missing = sorted(self.tpdos[c].label for c in waiting)
                raise SensorTimeoutError(f"lockstep: no {', '.join(missing)} within {self.timeout_s:g} s "
                                         f"of SYNC {self.ticks}")
            if stop is not None and stop.is_set():
                raise StopRequested(f"stop requested while waiting for SYNC {self.ticks}'s PDOs")
            msg = self._recv(min(remaining, self.wait_slice_s))
            if msg is None:
                continue
            tpdo = self._handle(msg)
            if tpdo is not None:
                waiting.discard(msg.arbitration_id)
            if self._fault is not None:
                raise DeviceFault(self._fault)
        self.wait_s += self._monotonic() - start
        k = self.ticks
        self._pending = True
        return SensorSample(t_s=k * self.period_s, measurement=self._measurement(),
                            spool_position_m=self.spool_position_m)

    def write(self, command: ValveCommand) -> None:
        """The valve's RPDO: control word ACTIVE and the spool setpoint of ``command.u_v``."""
        if not self._pending:
            raise ProtocolError("lockstep: write() without a read()")
        self._command(command.u_v)
        self._pending = False
        self.ticks += 1
        self.flush_log()

    def stats(self) -> dict[str, object]:
        d = super().stats()
        d.update(ticks=self.ticks, wait_s=self.wait_s)
        return d


class CanopenRealtimeLink(CanopenLinkBase):
    """Real time over CANopen: the freshest value of each channel (see the module docstring).

    The synchronous cycle (``fresh_wait_s > 0``, what the controller node runs): the read
    (after its SYNC, with ``sync_source = "loop"``) waits, at most ``fresh_wait_s``, until
    every synchronous TPDO has answered a SYNC since the last read, so every period computes
    on the sample of its own SYNC and the RPDO goes out before the next one. Without the wait
    a read took whatever had come by the deadline: 38-49 % of the periods had no new encoder
    sample. A window that passes hands back the freshest there is (:attr:`repeated_samples`,
    :attr:`fresh_wait_timeouts`).

    Args:
        sensor_timeout_s: the oldest a channel's PDO may be when read.
        sync_from_loop: True: every read first sends a SYNC (``sync_source = "loop"``);
            False: a SYNC producer runs (the master's).
        fresh_wait_s: the synchronous cycle's window [s] (0: the freshest at once).
    """

    def __init__(self, bus: can.BusABC, rig: RigFile, network: LoggedNetwork, channels: Iterable[str],
                 sensor_timeout_s: float = 0.05, *, sync_from_loop: bool = False,
                 fresh_wait_s: float = 0.0, **kwargs) -> None:
        super().__init__(bus, rig, network, channels, **kwargs)
        if not fresh_wait_s >= 0.0:
            raise ValueError("fresh_wait_s must be >= 0")
        self.sensor_timeout_s = float(sensor_timeout_s)
        self.sync_from_loop = sync_from_loop
        self.fresh_wait_s = float(fresh_wait_s)
        self.fresh_wait_timeouts = 0
        self.last_wait_s = math.nan
        """How long the last read waited for its set [s]: 0 found at once, NaN the window
        passed (the loop locks its phase on it)."""
        self.free_running = not sync_from_loop
        """SYNC comes from a producer on its own clock, not from the loop's reads."""
        self._sync_sent = False
        self.longest_sample_age_s = 0.0
        """The oldest encoder TPDO a read met [s] (a sensor timeout's included)."""
        self._synchronous = tuple(t for t in self.tpdos.values() if t.pdo.synchronous)
        self._read_seq = {id(t): t.seq for t in self._synchronous}
        self.samples = 0
        self.repeated_samples = 0
        self._last_seq = -1
        self._encoder = next((t for t in self.tpdos.values() if "q" in t.pdo.channels), None)

    def discard_backlog(self) -> None:
        """Take what queued while the loop started (supervision sees it, values are overwritten)."""
        self.poll()

    def read(self) -> SensorSample:
        """The freshest sample.

        Raises:
            SensorTimeoutError: a channel's PDO is older than ``sensor_timeout_s`` (or never came).
            DeviceFault, PdoLengthError, TransportError: as in lockstep.
        """
        if self.sync_from_loop and not self._sync_sent:
            self._sync()                            # the first read, or one after no write
        self._sync_sent = False
        self._drain_queued(self._handle)            # a malformed PDO raises here, unlike in poll()
        if self.fresh_wait_s > 0.0:                # NaN stays without a window: no information
            self.last_wait_s = 0.0 if self._has_new_set() else self._wait_for_new_set()
        self._read_seq = {id(t): t.seq for t in self._synchronous}
        self.supervise()
        now = self._monotonic()
        encoder = self._encoder
        if encoder is not None and encoder.rx_s > -math.inf:
            self.longest_sample_age_s = max(self.longest_sample_age_s, now - encoder.rx_s)
        for tpdo in self.tpdos.values():
            age = now - tpdo.rx_s
            if age > self.sensor_timeout_s:
                raise SensorTimeoutError(
                    f"{tpdo.label} is {'missing' if tpdo.rx_s == -math.inf else f'{age:.4f} s old'} "
                    f"(sensor timeout {self.sensor_timeout_s:g} s)")
        self.samples += 1
        seq = self._encoder.seq if self._encoder is not None else 0
        if seq == self._last_seq:
            self.repeated_samples += 1
        self._last_seq = seq
        t_s = self.encoder_rx_s if math.isfinite(self.encoder_rx_s) else self.clock()
        return SensorSample(t_s=t_s, measurement=self._measurement(),
                            spool_position_m=self.spool_position_m)

    def _has_new_set(self) -> bool:
        read = self._read_seq
        return all(t.seq != read[id(t)] for t in self._synchronous)

    def _wait_for_new_set(self) -> float:
        """The synchronous cycle's wait: PDOs taken until every synchronous TPDO has a new one,
        at most :attr:`fresh_wait_s`; returns the time waited (NaN: the window passed).

        Raises:
            PdoLengthError: a TPDO of the wrong length. DeviceFault: an EMCY or NMT change.
        """
        waited = self._take_until(self._has_new_set, self._take_supervised, self.fresh_wait_s, self._monotonic)
        if waited != waited:
            self.fresh_wait_timeouts += 1
        return waited

    def _take_supervised(self, msg: can.Message) -> None:
        self._handle(msg)
        if self._fault is not None:
            raise DeviceFault(self._fault)

    def write(self, command: ValveCommand) -> None:
        self._command(command.u_v)
        self._sync_after_write()

    def write_safe(self) -> float:
        """Control word DISABLED, the hold setpoint; with SYNC from the loop, the SYNC that
        makes a synchronous valve act on it (every period in FAULT, as the loop sends it)."""
        sent = super().write_safe()
        self._sync_after_write()
        return sent

    def _sync_after_write(self) -> None:
        """With SYNC from the loop: the next period's SYNC right after the RPDO (see the class)."""
        if self.sync_from_loop:
            self._sync()
            self._sync_sent = True

    def stats(self) -> dict[str, object]:
        d = super().stats()
        d.update(samples=self.samples, repeated_samples=self.repeated_samples,
                 fresh_wait_timeouts=self.fresh_wait_timeouts,
                 longest_sample_age_s=self.longest_sample_age_s, longest_sender_gap_s=self.longest_sender_gap_s)
        return d
