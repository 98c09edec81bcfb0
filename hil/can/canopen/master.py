"""The controller as the rig's CANopen master: bring-up, and the stop.

:class:`RigMaster` does, on a bus the caller opened, what a CANopen master does before a
control loop may run, with python-canopen's SDO client, NMT and PDO configuration
(:class:`canopen.RemoteNode` per node, from the rig file's EDS):

1. NMT reset communication (broadcast) and wait for every node's boot-up message
   (``[master] boot_timeout_s``); a mandatory node that does not boot is a
   :class:`NodeMissingError`, an optional one is left out.
2. Device type (0x1000) and identity (0x1018 vendor ID and product code) against the rig
   file: :class:`IdentityError`.
3. The heartbeat producer time (0x1017), every PDO the rig file lists (python-canopen's
   ``PdoMap.save``: disabled, transmission type, mapping, enabled), every other PDO of the
   EDS disabled, the startup SDOs; each read back and compared. A device that refuses a
   write answers with an SDO abort: :class:`ConfigurationError` with the code and its
   meaning (CiA 301).
4. NMT start, and each node's heartbeat confirming OPERATIONAL.
5. The valve's CiA 408 state machine walked DISABLED -> HOLD -> ACTIVE by its control
   word (0x6040 by SDO, each state confirmed in 0x6041; a latched fault is reset first by a
   rising edge of bit 3), with the spool setpoint at 0 and the hold setpoint (0x6314) read
   for the safe command.

While it configures, a python-can Notifier feeds the bus to python-canopen (SDO answers,
heartbeats, boot-ups) and every frame received to the CAN log; :meth:`RigMaster.bring_up`
stops it before it returns, so the loop's link alone reads the bus from then on.
:meth:`RigMaster.shutdown` is the stop after the loop (the link has sent HOLD or the safe
command): the valve to DISABLED by SDO, SYNC stopped, NMT stop.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import can
import canopen
from canopen.network import MessageListener
from canopen.objectdictionary import ODArray, ODRecord
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from controller.errors import ArcHilError
from hil.can.canopen.network import LockedLog, LoggedNetwork
from hil.can.canopen.profiles import (
    CONTROL_WORDS,
    CW_RESET,
    FAULT_STATES,
    NMT_BOOTUP,
    NMT_OPERATIONAL,
    nmt_state_name,
    profile_number,
    sdo_abort_meaning,
    valve_state,
)
from hil.can.canopen.rig import NodeConfig, PdoConfig, RigFile
from hil.errors import TransportError

PDO_NOT_VALID = 0x80000000
RTR_NOT_ALLOWED = 0x40000000


class BringUpError(ArcHilError):
    """The rig could not be brought up (the message says which node and why)."""


class NodeMissingError(BringUpError):
    """A mandatory node did not boot (no boot-up message) or does not answer SDO."""


class IdentityError(BringUpError):
    """A node's device type or identity (0x1000, 0x1018) is not the rig file's."""


class ConfigurationError(BringUpError):
    """A node refused or did not keep a configuration write (SDO abort, read-back mismatch)."""


class ValveStateError(BringUpError):
    """The valve did not follow its control word to the state asked for."""


@dataclass
class BringUp:
    """What a bring-up found (for metrics.json and ``hil rig check``)."""

    booted: list[str] = field(default_factory=list)
    missing_optional: list[str] = field(default_factory=list)
    identities: dict[str, dict[str, int]] = field(default_factory=dict)
    pdos: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    hold_setpoint_counts: int = 0
    wall_s: float = 0.0


def sdo_error_text(node: NodeConfig, what: str, exc: BaseException) -> str:
    """One line for a failed SDO transfer: the abort code and its meaning, or the timeout."""
    if isinstance(exc, SdoAbortedError):
        return (f"{node.label}: {what} refused with SDO abort {exc.code:#010x} "
                f"({sdo_abort_meaning(exc.code)})")
    return f"{node.label}: {what}: no SDO answer ({exc})"


class RigMaster:
    """The CANopen master of a rig (see the module docstring).

    Args:
        bus: an open bus (the caller shuts it down).
        rig: the loaded rig file.
        log: python-can writer for every frame sent and received (e.g. a CanLog).
        enabled_tpdos: (node name, TPDO number) of the transmit PDOs to enable; the others
            are configured and left disabled. None: every listed one.
        emit: progress lines.
    """

    def __init__(self, bus: can.BusABC, rig: RigFile, *, log=None,
                 enabled_tpdos: Iterable[tuple[str, int]] | None = None,
                 emit: Callable[[str], None] = lambda line: None,
                 clock: Callable[[], float] = time.time,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.bus, self.rig, self.emit = bus, rig, emit
        self.log = LockedLog(log) if log is not None else None
        self.network = LoggedNetwork(bus, self.log, clock=clock)
        self._monotonic = monotonic
        self.enabled_tpdos = None if enabled_tpdos is None else set(enabled_tpdos)
        self.nodes: dict[str, canopen.RemoteNode] = {}
        for config in rig.nodes:
            node = canopen.RemoteNode(config.node_id, config.od)
            node.sdo.RESPONSE_TIMEOUT = rig.master.sdo_timeout_s
            self.network.add_node(node)
            self.nodes[config.name] = node
        self.present: list[NodeConfig] = []
        self._notifier: can.Notifier | None = None
        self._heartbeats: dict[int, list[int]] = {c.node_id: [] for c in rig.nodes}
        self._hb_cond = threading.Condition()
        for config in rig.nodes:
            self.network.subscribe(0x700 + config.node_id, self._on_heartbeat)
        self.result = BringUp()

    # ------------------------------------------------------------------ service mode

    def start_service(self) -> None:
        """A python-can Notifier feeds python-canopen (SDO, heartbeats) and the log."""
        if self._notifier is None:
            listeners = [MessageListener(self.network)]
            if self.log is not None:
                listeners.insert(0, self.log)
            self._notifier = can.Notifier(self.bus, listeners, timeout=0.05)

    def stop_service(self) -> None:
        if self._notifier is not None:
            notifier, self._notifier = self._notifier, None
            notifier.stop(timeout=1.0)

    def _on_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        if not data:
            return
        with self._hb_cond:
            self._heartbeats[can_id - 0x700].append(data[0] & 0x7F)
            self._hb_cond.notify_all()

    def _wait_heartbeats(self, nodes: Iterable[NodeConfig], state: int, timeout_s: float) -> list[NodeConfig]:
        """Wait until each node sent a heartbeat/boot-up with ``state``; return those that did not."""
        waiting = {n.node_id: n for n in nodes}
        deadline = self._monotonic() + timeout_s
        with self._hb_cond:
            while True:
                for node_id in [i for i in waiting if state in self._heartbeats[i]]:
                    del waiting[node_id]
                remaining = deadline - self._monotonic()
                if not waiting or remaining <= 0.0:
                    return list(waiting.values())
                self._hb_cond.wait(min(remaining, 0.05))

    def _clear_heartbeats(self) -> None:
        with self._hb_cond:
            for states in self._heartbeats.values():
                states.clear()

    # ------------------------------------------------------------------ SDO helpers

    def sdo_variable(self, config: NodeConfig, index: int, subindex: int):
        obj = self.nodes[config.name].sdo[index]
        if isinstance(config.od[index], (ODRecord, ODArray)):
            return obj[subindex]
        return obj

    def read(self, config: NodeConfig, index: int, subindex: int, what: str) -> Any:
        """An object's value by SDO upload.

        Raises:
            ConfigurationError: an SDO abort. NodeMissingError: no answer.
        """
        try:
            return self.sdo_variable(config, index, subindex).raw
        except SdoAbortedError as exc:
            raise ConfigurationError(sdo_error_text(config, f"reading {what} ({index:#06x} sub {subindex})",
                                                    exc)) from None
        except SdoCommunicationError as exc:
            raise NodeMissingError(sdo_error_text(config, f"reading {what} ({index:#06x} sub {subindex})",
                                                  exc)) from None

    def write(self, config: NodeConfig, index: int, subindex: int, value: Any, what: str, *,
              check: bool = True) -> None:
        """An SDO download, read back and compared when ``check``.

        Raises:
            ConfigurationError: an SDO abort, or the value read back differs.
            NodeMissingError: no answer.
        """
        try:
            self.sdo_variable(config, index, subindex).raw = value
        except SdoAbortedError as exc:
            raise ConfigurationError(sdo_error_text(
                config, f"writing {what} ({index:#06x} sub {subindex}) = {value!r}", exc)) from None
        except SdoCommunicationError as exc:
            raise NodeMissingError(sdo_error_text(
                config, f"writing {what} ({index:#06x} sub {subindex})", exc)) from None
        if check:
            back = self.read(config, index, subindex, what)
            same = (math.isclose(back, value, rel_tol=1e-6, abs_tol=1e-9)
                    if isinstance(value, float) or isinstance(back, float) else back == value)
            if not same:
                raise ConfigurationError(f"{config.label}: {what} ({index:#06x} sub {subindex}) was "
                                         f"written {value!r} and reads back {back!r}")

    # ------------------------------------------------------------------ bring-up

    def bring_up(self) -> BringUp:
        """Steps 1-5 of the module docstring; returns what was found.

        Raises:
            NodeMissingError, IdentityError, ConfigurationError, ValveStateError: see the
                module docstring (the message names the node and the object).
            TransportError: the bus failed.
        """
        start = self._monotonic()
        self.start_service()
        try:
            self.boot()
            for config in self.present:
                self.check_identity(config)
            for config in self.present:
                self.configure(config)
            self.start_nodes()
            self.activate_valve()
        finally:
            self.stop_service()
        self.result.wall_s = self._monotonic() - start
        return self.result

    def boot(self) -> None:
        """NMT reset communication; wait for the boot-ups (step 1)."""
        master = self.rig.master
        self._clear_heartbeats()
        self.emit(f"rig {self.rig.name}: NMT reset communication, waiting up to "
                  f"{master.boot_timeout_s:g} s for {len(self.rig.nodes)} boot-up messages")
        self.network.nmt.send_command(0x82)
        silent = self._wait_heartbeats(self.rig.nodes, NMT_BOOTUP, master.boot_timeout_s)
        self.present = [n for n in self.rig.nodes if n not in silent]
        self.result.booted = [n.name for n in self.present]
        missing = [n for n in silent if n.mandatory]
        if missing:
            raise NodeMissingError(
                "; ".join(f"{n.label}: no boot-up message within {master.boot_timeout_s:g} s of the "
                          f"NMT reset (check its power, node ID, bit rate and wiring)" for n in missing))
        self.result.missing_optional = [n.name for n in silent]
        for n in silent:
            self.emit(f"rig {self.rig.name}: optional {n.label} did not boot; left out")

    def check_identity(self, config: NodeConfig) -> None:
        """Device type and identity against the rig file (step 2)."""
        device_type = self.read(config, 0x1000, 0, "device type")
        vendor = self.read(config, 0x1018, 1, "vendor ID")
        product = self.read(config, 0x1018, 2, "product code")
        self.result.identities[config.name] = {"device_type": device_type, "vendor_id": vendor,
                                               "product_code": product}
        problems = []
        if profile_number(device_type) != profile_number(config.device_type):
            problems.append(f"device type {device_type:#010x} (profile CiA {profile_number(device_type)}), "
                            f"the rig file expects {config.device_type:#010x} (CiA {config.profile})")
        if vendor != config.vendor_id:
            problems.append(f"vendor ID {vendor:#010x}, the rig file expects {config.vendor_id:#010x}")
        if product != config.product_code:
            problems.append(f"product code {product:#010x}, the rig file expects {config.product_code:#010x}")
        if problems:
            raise IdentityError(f"{config.label}: " + "; ".join(problems) + f" (EDS {config.eds.name})")

    def configure(self, config: NodeConfig) -> None:
        """Heartbeat, PDOs, startup SDOs, each read back (step 3)."""
        self.write(config, 0x1017, 0, int(round(config.heartbeat_period_s * 1000)), "heartbeat producer time")
        node = self.nodes[config.name]
        listed = {("tpdo", p.number): p for p in config.tpdos}
        listed.update({("rpdo", p.number): p for p in config.rpdos})
        records = []
        for kind, maps in (("tpdo", node.tpdo.map), ("rpdo", node.rpdo.map)):
            for number, pdo_map in maps.items():
                pdo = listed.get((kind, number))
                if pdo is None:
                    self._disable(config, kind, number)
                    continue
                enable = kind == "rpdo" or self.enabled_tpdos is None or (config.name, number) in self.enabled_tpdos
                records.append(self._save_pdo(config, pdo_map, pdo, enable))
        self.result.pdos[config.name] = records
        for sdo in config.startup_sdo:
            self.write(config, sdo.index, sdo.subindex, sdo.value, "startup SDO")

    def _disable(self, config: NodeConfig, kind: str, number: int) -> None:
        comm = (0x1800 if kind == "tpdo" else 0x1400) + number - 1
        cob = self.read(config, comm, 1, f"{kind.upper()}{number} COB-ID")
        if not cob & PDO_NOT_VALID:
            self.write(config, comm, 1, cob | PDO_NOT_VALID, f"{kind.upper()}{number} COB-ID (disabled)")

    def _save_pdo(self, config: NodeConfig, pdo_map, pdo: PdoConfig, enable: bool) -> dict[str, Any]:
        what = f"{pdo.label} configuration"
        pdo_map.clear()
        for m in pdo.mapping:
            pdo_map.add_variable(m.index, m.subindex)
        pdo_map.cob_id = pdo.cob_id
        pdo_map.trans_type = pdo.transmission_type
        pdo_map.enabled = enable
        try:
            pdo_map.save()
        except SdoAbortedError as exc:
            raise ConfigurationError(sdo_error_text(config, f"writing {what}", exc)) from None
        except SdoCommunicationError as exc:
            raise NodeMissingError(sdo_error_text(config, f"writing {what}", exc)) from None
        # read back what the node now holds, object by object
        direction_base = 0x1800 if pdo.direction == "tpdo" else 0x1400
        comm, mapping = direction_base + pdo.number - 1, direction_base + 0x200 + pdo.number - 1
        cob = self.read(config, comm, 1, f"{pdo.label} COB-ID")
        ttype = self.read(config, comm, 2, f"{pdo.label} transmission type")
        count = self.read(config, mapping, 0, f"{pdo.label} number of mapped objects")
        entries = [self.read(config, mapping, i, f"{pdo.label} mapping entry {i}") for i in range(1, count + 1)]
        expected = [v.mapping_entry for v in pdo.codec.variables]
        problems = []
        if cob & 0x7FF != pdo.cob_id:
            problems.append(f"COB-ID {cob & 0x7FF:#x}, not {pdo.cob_id:#x}")
        if bool(cob & PDO_NOT_VALID) == enable:
            problems.append("enabled" if enable is False else "not enabled")
        if ttype != pdo.transmission_type:
            problems.append(f"transmission type {ttype}, not {pdo.transmission_type}")
        if entries != expected:
            problems.append(f"mapping {[f'{e:#010x}' for e in entries]}, not {[f'{e:#010x}' for e in expected]}")
        if problems:
            raise ConfigurationError(f"{config.label}: {pdo.label} reads back " + ", ".join(problems))
        return {"pdo": pdo.label, "enabled": enable, "transmission_type": ttype,
                "mapping": [f"{e:#010x}" for e in entries]}

    def start_nodes(self) -> None:
        """NMT start; each node's heartbeat confirms OPERATIONAL (step 4)."""
        self._clear_heartbeats()
        for config in self.present:
            self.nodes[config.name].nmt.send_command(0x01)
        timeout = max(3.0 * max(n.heartbeat_period_s for n in self.present), 0.5,
                      min(self.rig.master.boot_timeout_s, 5.0))
        late = self._wait_heartbeats(self.present, NMT_OPERATIONAL, timeout)
        if late:
            raise NodeMissingError("; ".join(
                f"{n.label}: no heartbeat in OPERATIONAL within {timeout:g} s of the NMT start "
                f"(last state {self._last_state(n)})" for n in late))

    def _last_state(self, config: NodeConfig) -> str:
        states = self._heartbeats[config.node_id]
        return nmt_state_name(states[-1]) if states else "none heard"

    def valve_state(self) -> str:
        valve = self.rig.valve
        return valve_state(self.read(valve, 0x6041, 0, "status word"))

    def _walk(self, state: str) -> None:
        valve = self.rig.valve
        self.write(valve, 0x6040, 0, CONTROL_WORDS[state], f"control word ({state})", check=False)
        deadline = self._monotonic() + max(1.0, 5.0 * self.rig.master.sdo_timeout_s)
        while (now := self.valve_state()) != state:
            if self._monotonic() > deadline:
                raise ValveStateError(f"{valve.label}: control word {CONTROL_WORDS[state]:#06x} asks for "
                                      f"{state}, the status word stays {now} (hardware enable off?)")
            time.sleep(0.005)

    def activate_valve(self) -> None:
        """The valve DISABLED -> HOLD -> ACTIVE by its control word (step 5)."""
        valve = self.rig.valve
        state = self.valve_state()
        if state in FAULT_STATES:
            self.emit(f"rig {self.rig.name}: {valve.label} is in {state}: fault reset (control word bit 3)")
            base = CONTROL_WORDS["DISABLED"]
            self.write(valve, 0x6040, 0, base, "control word", check=False)
            self.write(valve, 0x6040, 0, base | CW_RESET, "control word (fault reset)", check=False)
        self.result.hold_setpoint_counts = int(self.read(valve, 0x6314, 0, "hold setpoint"))
        self.write(valve, 0x6300, 1, 0, "spool setpoint", check=False)
        for step in ("DISABLED", "HOLD", "ACTIVE"):
            self._walk(step)
        self.emit(f"rig {self.rig.name}: {', '.join(self.result.booted)} OPERATIONAL; valve ACTIVE")

    # ------------------------------------------------------------------ SYNC and stop

    def start_sync(self, period_s: float) -> None:
        """python-canopen's SYNC producer at ``period_s`` (``send_periodic``: the kernel's
        broadcast manager on socketcan, a python-can thread elsewhere)."""
        try:
            self.network.sync.start(period_s)
        except (can.CanError, OSError, ValueError) as exc:
            raise TransportError(f"cannot start the SYNC producer: {exc}") from exc

    def stop_sync(self) -> None:
        try:
            self.network.sync.stop()
        except (can.CanError, OSError, ValueError):
            pass

    def shutdown(self) -> list[str]:
        """After the loop: SYNC stopped, the valve DISABLED by SDO, NMT stop. Returns the
        problems met (the stop goes on past each: it must leave the rig safe)."""
        problems = []
        self.stop_sync()
        self.network.log = self.log          # the link, closed now, had its sends queued
        self.start_service()
        try:
            valve = self.rig.valve
            if valve in self.present:
                try:
                    self._walk("DISABLED")
                except ArcHilError as exc:
                    problems.append(str(exc))
            try:
                self.network.nmt.send_command(0x02)
            except ArcHilError as exc:
                problems.append(str(exc))
        finally:
            self.stop_service()
        return problems

    def close(self) -> None:
        self.stop_sync()
        self.stop_service()
