"""The rig's devices as the emulator plays them: a :class:`canopen.LocalNode` each, from its EDS.

python-canopen's LocalNode gives each device its object dictionary, its SDO server and its
EMCY producer. What a device does besides, python-canopen leaves to the application, and
:class:`EmulatedDevice` does it:

* **NMT** (CiA 301): reset node / reset communication restore the object dictionary's
  defaults (the communication objects 0x1000-0x1FFF, or all), send the boot-up message and
  enter PRE-OPERATIONAL; start, stop and enter-pre-operational move the state. python-
  canopen's NmtSlave sends no boot-up on a reset command, and its heartbeat is a python-can
  periodic task (a thread, outside the emulator's CAN log, whose sends race the loop's on
  the hub's websocket): here the device's heartbeat (0x1017, written by SDO) is sent from
  the emulator's own loop and logged.
* **PDOs**: on entering OPERATIONAL each PDO's communication and mapping parameters are
  read from the device's data store (as the master wrote them by SDO) and compiled into
  one :class:`~hil.can.canopen.codec.PdoCodec`. A synchronous transmit PDO (transmission
  type n in 1..240) answers every n-th SYNC; LocalNode has no SYNC consumer, the node's
  loop calls :meth:`on_sync`. A receive PDO of the wrong length is not processed and
  answered with EMCY 0x8210. Nothing is sent or applied outside OPERATIONAL.
* **SDO checks** a real device makes: a mapping entry that names an object the dictionary
  lacks, that is not mappable or of another length (abort 0x06040041), a mapping longer
  than 64 bits (0x06040042), a mapping written while its PDO is valid (0x08000022), and
  each profile's own values (device mode, control mode, units per revolution, decimals).
* **Live values**: an SDO read of a process value gives its value now (``hil rig check``
  reads one sample of each).

The devices convert the truth plant's measured values (SI) into their own units: the
encoder counts with its units per revolution (0x6001), the transducers report bar (REAL32
0x6130, or INTEGER32 0x9130 with 0x6132 decimal digits), the valve reports its spool in
counts of 16384 = 100 % stroke (k_i u_max) and takes its setpoint the same way (16384 =
u_max of the model's valve input).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import canopen
from canopen.sdo import SdoAbortedError

from hil.can.canopen.codec import PdoCodec, PdoMappingError, find_variable
from hil.can.canopen.profiles import (
    EMCY_PDO_LENGTH,
    EMCY_RPDO_TIMEOUT,
    ERROR_REGISTER_COMMUNICATION,
    ERROR_REGISTER_GENERIC,
    FULL_STROKE_COUNTS,
    NMT_BOOTUP,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_STOPPED,
)
from hil.can.canopen.rig import NodeConfig
from plant_emulator.rig.valve import Cia408Valve

if TYPE_CHECKING:
    from hil.can.canopen.network import LoggedNetwork

#: SDO abort codes the devices answer with (CiA 301).
ABORT_CANNOT_MAP = 0x06040041
ABORT_MAPPING_TOO_LONG = 0x06040042
ABORT_VALUE_RANGE = 0x06090030
ABORT_VALUE_TOO_HIGH = 0x06090031
ABORT_VALUE_TOO_LOW = 0x06090032
ABORT_DEVICE_STATE = 0x08000022
PDO_NOT_VALID = 0x80000000

NMT_START, NMT_STOP, NMT_ENTER_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = (
    0x01, 0x02, 0x80, 0x81, 0x82)


class _Pdo:
    """One PDO as the device runs it (compiled when the device enters OPERATIONAL)."""

    __slots__ = ("cob_id", "codec", "entries", "number", "syncs", "transmission_type")

    def __init__(self, number: int, cob_id: int, transmission_type: int, codec: PdoCodec,
                 entries: tuple[tuple[int, int], ...]) -> None:
        self.number, self.cob_id, self.transmission_type = number, cob_id, transmission_type
        self.codec, self.entries, self.syncs = codec, entries, 0


class EmulatedDevice:
    """One CANopen device of the rig (see the module docstring); subclasses play a profile.

    Args:
        config: the device's node in the rig file (node ID, EDS, role).
        network: the emulator's network (the device's LocalNode joins it).
        sample: what the device measures now: the emulator's last sample (channel -> SI value).
        product_code: overrides the EDS's product code in 0x1018 sub 2 (a test's wrong device).
    """

    def __init__(self, config: NodeConfig, network: LoggedNetwork, sample: Mapping[str, float], *,
                 product_code: int | None = None) -> None:
        self.config = config
        self.name = config.name
        self.node_id = config.node_id
        self.od = canopen.import_od(str(config.eds), config.node_id)
        self.local = canopen.LocalNode(config.node_id, self.od)
        self.network = network
        network.add_node(self.local)
        # NMT and the heartbeat are this class's (see the module docstring)
        network.unsubscribe(0, self.local.nmt.on_command)
        self.local._write_callbacks.remove(self.local.nmt.on_write)
        network.subscribe(0, self._on_nmt)
        # python-canopen 2.4.1's SdoServer.abort() packs the index and subindex of the transfer
        # under way, None before the first one: a stray segment request would raise struct.error
        # out of the dispatch (found by tests/fuzz). Abort with 0x0000:00 instead.
        self.local.sdo._index, self.local.sdo._subindex = 0, 0
        self.local.add_read_callback(self._on_read)
        self.local.add_write_callback(self._on_write)
        self.sample = sample
        self.product_code = product_code
        self.nmt_state = NMT_BOOTUP
        self.heartbeat_period_s = 0.0
        self.heartbeat_muted = False
        """A test's heartbeat loss: the device stops sending its heartbeat (it still works)."""
        self._next_heartbeat = 0.0
        self._now: Callable[[], float] = lambda: 0.0
        self.tpdos: list[_Pdo] = []
        self.rpdos: list[_Pdo] = []
        self._pending_rpdo: list[tuple[_Pdo, tuple]] = []
        self.counts = {"tpdos_sent": 0, "rpdos_applied": 0, "rpdo_length_errors": 0,
                       "heartbeats_sent": 0, "emcy_sent": 0, "nmt_commands": 0, "boot_ups": 0}

    # ------------------------------------------------------------------ NMT

    def boot(self, now: float, *, application: bool = True) -> None:
        """Power on (or reset): defaults restored, boot-up sent, PRE-OPERATIONAL."""
        self._stop_pdos()
        store = self.local.data_store
        for index in list(store):
            if application or 0x1000 <= index <= 0x1FFF:
                del store[index]
        self.heartbeat_period_s = self._value(0x1017, 0) / 1000.0
        if application:
            self.on_reset()
        self.nmt_state = NMT_BOOTUP
        self.network.send_message(0x700 + self.node_id, [NMT_BOOTUP])
        self.counts["boot_ups"] += 1
        self.nmt_state = NMT_PRE_OPERATIONAL
        self._next_heartbeat = now + self.heartbeat_period_s

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        self.counts["nmt_commands"] += 1
        cmd = data[0]
        if cmd in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            self.boot(self._now(), application=cmd == NMT_RESET_NODE)
        elif cmd == NMT_START and self.nmt_state in (NMT_PRE_OPERATIONAL, NMT_STOPPED):
            self._start_pdos()
            self.nmt_state = NMT_OPERATIONAL
        elif cmd == NMT_STOP:
            self._stop_pdos()
            self.nmt_state = NMT_STOPPED
        elif cmd == NMT_ENTER_PRE_OPERATIONAL:
            self._stop_pdos()
            self.nmt_state = NMT_PRE_OPERATIONAL

    def enter_pre_operational(self) -> None:
        """As an NMT enter-pre-operational command would (a third party's, or a fault's)."""
        self._stop_pdos()
        self.nmt_state = NMT_PRE_OPERATIONAL

    def poll(self, now: float) -> None:
        """Send the heartbeat when it is due (0x1017 > 0 and not muted)."""
        if self.heartbeat_period_s > 0.0 and now >= self._next_heartbeat:
            if not self.heartbeat_muted:
                self.network.send_message(0x700 + self.node_id, [self.nmt_state])
                self.counts["heartbeats_sent"] += 1
            self._next_heartbeat = max(self._next_heartbeat + self.heartbeat_period_s, now)

    def rephase_heartbeat(self, now: float) -> None:
        """The next heartbeat one 0x1017 period after ``now`` (lockstep's SYNC 0)."""
        self._next_heartbeat = now + self.heartbeat_period_s

    def beat_if_silent(self, now: float) -> None:
        """Lockstep: a device out of OPERATIONAL does not answer a SYNC, and plant time, on
        which its heartbeat counts, stands still until it does; so it sends the heartbeat it
        would have sent while the master waited, now (``now`` starts its next period)."""
        if self.nmt_state != NMT_OPERATIONAL and self.heartbeat_period_s > 0.0 and not self.heartbeat_muted:
            self.network.send_message(0x700 + self.node_id, [self.nmt_state])
            self.counts["heartbeats_sent"] += 1
            self._next_heartbeat = now + self.heartbeat_period_s

    def send_emcy(self, code: int, register: int = ERROR_REGISTER_GENERIC, data: bytes = b"") -> None:
        """An emergency message (CiA 301) from this device."""
        self.local.emcy.send(code, register, data)
        self.counts["emcy_sent"] += 1

    # ------------------------------------------------------------------ PDOs

    def _start_pdos(self) -> None:
        self._stop_pdos()
        self.tpdos = self._compile(0x1800, 0x1A00, "TPDO")
        self.rpdos = self._compile(0x1400, 0x1600, "RPDO")
        for pdo in self.rpdos:
            self.network.subscribe(pdo.cob_id, self._on_rpdo)

    def _stop_pdos(self) -> None:
        for pdo in self.rpdos:
            try:
                self.network.unsubscribe(pdo.cob_id, self._on_rpdo)
            except (KeyError, ValueError):
                pass
        self.tpdos, self.rpdos, self._pending_rpdo = [], [], []

    def _compile(self, comm_base: int, map_base: int, kind: str) -> list[_Pdo]:
        pdos = []
        for n in range(512):
            if comm_base + n not in self.od:
                continue
            cob_id = self._value(comm_base + n, 1)
            if cob_id & PDO_NOT_VALID:
                continue
            count = self._value(map_base + n, 0)
            entries = tuple((e >> 16, (e >> 8) & 0xFF) for e in
                            (self._value(map_base + n, i) for i in range(1, count + 1)))
            if not entries:
                continue
            codec = PdoCodec(self.od, entries, f"{self.name} {kind}{n + 1}")
            pdos.append(_Pdo(n + 1, cob_id & 0x7FF, self._value(comm_base + n, 2), codec, entries))
        return pdos

    def on_sync(self) -> None:
        """A SYNC: apply the synchronous RPDOs received since the last one, send the
        synchronous TPDOs due (OPERATIONAL only)."""
        if self.nmt_state != NMT_OPERATIONAL:
            return
        if self._pending_rpdo:
            pending, self._pending_rpdo = self._pending_rpdo, []
            for pdo, values in pending:
                self._apply(pdo, values)
        for pdo in self.tpdos:
            ttype = pdo.transmission_type
            if not 1 <= ttype <= 240:
                continue
            pdo.syncs += 1
            if pdo.syncs < ttype:
                continue
            pdo.syncs = 0
            raw = [self.raw_value(index, sub) for index, sub in pdo.entries]
            self.network.send_message(pdo.cob_id, pdo.codec.encode(raw))
            self.counts["tpdos_sent"] += 1
        self.after_sync()

    def _on_rpdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self.nmt_state != NMT_OPERATIONAL:
            return
        for pdo in self.rpdos:
            if pdo.cob_id != can_id:
                continue
            if len(data) != pdo.codec.size:
                self.counts["rpdo_length_errors"] += 1
                self.send_emcy(EMCY_PDO_LENGTH, ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION,
                               struct.pack("<H", len(data)))
                return
            values = pdo.codec.decode(data)
            if pdo.transmission_type <= 240:
                self._pending_rpdo.append((pdo, values))
            else:
                self._apply(pdo, values)
            return

    def _apply(self, pdo: _Pdo, values: tuple) -> None:
        self.counts["rpdos_applied"] += 1
        for (index, sub), value in zip(pdo.entries, values):
            self.write_value(index, sub, value)
        self.after_rpdo()

    # ------------------------------------------------------------------ object access

    def _value(self, index: int, subindex: int) -> Any:
        """An object's value now (data store, else the EDS default), decoded."""
        var = find_variable(self.od, index, subindex)
        return var.decode_raw(self.local.get_data(index, subindex))

    def _on_read(self, index: int, subindex: int, od, **_kw) -> Any:
        if index == 0x1018 and subindex == 2 and self.product_code is not None:
            return self.product_code
        return self.live_value(index, subindex)

    def _on_write(self, index: int, subindex: int, od, data: bytes, **_kw) -> None:
        value = od.decode_raw(data)
        if index == 0x1017:
            self.heartbeat_period_s = value / 1000.0
            self._next_heartbeat = self._now() + self.heartbeat_period_s
        elif 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF:
            self._check_mapping(index, subindex, value, rpdo=index < 0x1A00)
        else:
            self.check_write(index, subindex, value)
            self.write_value(index, subindex, value)

    def _check_mapping(self, index: int, subindex: int, value: int, *, rpdo: bool) -> None:
        comm = index - 0x200
        if not self._value(comm, 1) & PDO_NOT_VALID:
            raise SdoAbortedError(ABORT_DEVICE_STATE)    # CiA 301: disable the PDO first
        if subindex == 0:
            bits = 0
            for i in range(1, value + 1):
                try:
                    bits += self._value(index, i) & 0xFF
                except (KeyError, SdoAbortedError):
                    raise SdoAbortedError(ABORT_MAPPING_TOO_LONG) from None
            if bits > 64:
                raise SdoAbortedError(ABORT_MAPPING_TOO_LONG)
            return
        if value == 0:
            return
        obj_index, obj_sub, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
        try:
            var = find_variable(self.od, obj_index, obj_sub)
        except PdoMappingError:
            raise SdoAbortedError(ABORT_CANNOT_MAP) from None
        if not var.pdo_mappable or len(var) != bits or (rpdo and not var.writable) or (
                not rpdo and not var.readable):
            raise SdoAbortedError(ABORT_CANNOT_MAP)

    # ------------------------------------------------------------------ for the profiles

    def set_clock(self, now: Callable[[], float]) -> None:
        self._now = now

    def on_reset(self) -> None:
        """Reset node: the application's state back to power-on."""

    def raw_value(self, index: int, subindex: int) -> Any:
        """A mapped object's value now, in the device's units (for a transmit PDO)."""
        value = self.live_value(index, subindex)
        return self._value(index, subindex) if value is None else value

    def live_value(self, index: int, subindex: int) -> Any:
        """A process value now, None for an object whose value is what was stored."""
        return None

    def check_write(self, index: int, subindex: int, value: Any) -> None:
        """Refuse an application value (raise SdoAbortedError with the CiA 301 code)."""

    def write_value(self, index: int, subindex: int, value: Any) -> None:
        """An application object written (by SDO or receive PDO)."""

    def after_sync(self) -> None:
        """After a SYNC's transmit PDOs went out."""

    def after_rpdo(self) -> None:
        """After a receive PDO was applied."""

    def stats(self) -> dict[str, Any]:
        return {"nmt_state": self.nmt_state, **self.counts}


class EmulatedValve(EmulatedDevice):
    """The CiA 408 proportional valve (state machine: :class:`~plant_emulator.rig.valve.Cia408Valve`).

    Args:
        u_max_v: the model's valve input at 100 % stroke [V] (setpoint 16384 counts).
        stroke_m: the spool position at 100 % stroke (k_i u_max) [m].
    """

    def __init__(self, config: NodeConfig, network: LoggedNetwork, sample: Mapping[str, float], *,
                 u_max_v: float, stroke_m: float, product_code: int | None = None) -> None:
        self.valve = Cia408Valve(u_max_v)
        self.stroke_m = float(stroke_m)
        self.last_rpdo_s: float | None = None
        self.rpdo_timeouts = 0
        super().__init__(config, network, sample, product_code=product_code)

    def on_reset(self) -> None:
        self.valve.power_on()
        self.valve.hold_counts = int(self._value(0x6314, 0))
        self.last_rpdo_s = None

    def live_value(self, index: int, subindex: int) -> Any:
        if index == 0x6041:
            return self.valve.status_word
        if index == 0x6301 and subindex == 1:
            x_v = self.sample.get("x_v", 0.0)
            counts = round(x_v / self.stroke_m * FULL_STROKE_COUNTS) if math.isfinite(x_v) else 0
            return max(-32768, min(32767, counts))
        if index == 0x6040:
            return self.valve.control_word
        if index == 0x6300 and subindex == 1:
            return self.valve.setpoint_counts
        return None

    def check_write(self, index: int, subindex: int, value: Any) -> None:
        if index == 0x6042 and value != 1:
            raise SdoAbortedError(ABORT_VALUE_RANGE)     # only "setpoint via the bus" is emulated
        if index == 0x6043 and value not in (1, 2):
            raise SdoAbortedError(ABORT_VALUE_RANGE)     # spool position open or closed loop

    def write_value(self, index: int, subindex: int, value: Any) -> None:
        if index == 0x6040:
            self.valve.command(value)
        elif index == 0x6300 and subindex == 1:
            self.valve.set_setpoint(value)
        elif index == 0x6314:
            self.valve.hold_counts = int(value)

    def after_rpdo(self) -> None:
        self.last_rpdo_s = self._now()

    def after_sync(self) -> None:
        self.valve.settle()          # FAULT_REACTION went out once: on to FAULT_HOLD

    def overdue(self, now: float, timeout_s: float) -> bool:
        """ACTIVE without a receive PDO for ``timeout_s``: what :meth:`watchdog` trips on."""
        return (self.valve.state == "ACTIVE" and self.last_rpdo_s is not None
                and now - self.last_rpdo_s > timeout_s)

    def watchdog(self, now: float, timeout_s: float) -> None:
        """RPDO timeout: ACTIVE without a receive PDO for ``timeout_s`` -> FAULT_REACTION, EMCY 0x8250."""
        if self.overdue(now, timeout_s):
            if self.valve.trip(EMCY_RPDO_TIMEOUT):
                self.rpdo_timeouts += 1
                self.send_emcy(EMCY_RPDO_TIMEOUT, ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION)

    def stats(self) -> dict[str, Any]:
        v = self.valve
        return {**super().stats(), "valve_state": v.state, "status_word": v.status_word,
                "fault_code": v.fault_code, "fault_resets": v.fault_resets,
                "setpoint_clips": v.setpoint_clips, "rpdo_timeouts": self.rpdo_timeouts, "u_v": v.u_v}


class EmulatedEncoder(EmulatedDevice):
    """The CiA 406 absolute encoder: 0x6004 in counts of 0x6001 per revolution (INTEGER32 or,
    on the U32 variant, the count modulo 2^32), 0x6030 speed in rpm (saturating INT16), and
    the emulator's own 0x2000 rate [rad/s] and 0x2001 acceleration [rad/s^2] (REAL32)."""

    def live_value(self, index: int, subindex: int) -> Any:
        s = self.sample
        if index == 0x6004:
            q = s.get("q", 0.0)
            if not math.isfinite(q):
                q = 0.0
            counts = round(q * self._value(0x6001, 0) / (2.0 * math.pi))
            if self.od[0x6004].data_type == canopen.objectdictionary.UNSIGNED32:
                return counts % (1 << 32)
            return max(-(1 << 31), min((1 << 31) - 1, counts))
        if index == 0x2000:
            return s.get("dq", math.nan)
        if index == 0x2001:
            return s.get("ddq", math.nan)
        if index == 0x6030 and subindex == 1:
            dq = s.get("dq", 0.0)
            rpm = round(dq * 60.0 / (2.0 * math.pi)) if math.isfinite(dq) else 0
            return max(-32768, min(32767, rpm))
        return None

    def check_write(self, index: int, subindex: int, value: Any) -> None:
        if index == 0x6001 and value == 0:
            raise SdoAbortedError(ABORT_VALUE_TOO_LOW)


class EmulatedTransducer(EmulatedDevice):
    """A CiA 404 pressure transducer of channel ``config.role`` (p1, p2 or ps): bar as REAL32
    (0x6130 sub 1) or as INTEGER32 with 0x6132 sub 1 decimal digits (0x9130 sub 1)."""

    def live_value(self, index: int, subindex: int) -> Any:
        if subindex != 1 or index not in (0x6130, 0x9130):
            return None
        bar = self.sample.get(self.config.role, math.nan) / 1.0e5
        if index == 0x6130:
            return bar
        if not math.isfinite(bar):
            return 0
        counts = round(bar * 10 ** self._value(0x6132, 1))
        return max(-(1 << 31), min((1 << 31) - 1, counts))

    def check_write(self, index: int, subindex: int, value: Any) -> None:
        if index == 0x6132 and value > 9:
            raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)


def make_device(config: NodeConfig, network: LoggedNetwork, sample: Mapping[str, float], *,
                u_max_v: float, stroke_m: float, product_code: int | None = None) -> EmulatedDevice:
    """The emulated device of a rig file's node, by its role."""
    if config.role == "valve":
        return EmulatedValve(config, network, sample, u_max_v=u_max_v, stroke_m=stroke_m,
                             product_code=product_code)
    if config.role == "encoder":
        return EmulatedEncoder(config, network, sample, product_code=product_code)
    return EmulatedTransducer(config, network, sample, product_code=product_code)
