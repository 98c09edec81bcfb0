"""A rig file: the CANopen bus of a rig, its master and its nodes, loaded into frozen dataclasses.

In the spirit of ros2_canopen's ``bus.yml``, but explicit and checked against each node's
EDS when it is loaded (every problem a :class:`RigError` naming the file, the node and
the key)::

    [rig]                       # name and description
    [bus]                       # python-can settings (-i/-c on the command line override them)
    [master]                    # node_id, sync_period_s, heartbeat_period_s, boot_timeout_s, ...
    [defaults]                  # any node key but name and node_id
    [[node]]                    # name, role, node_id, eds, vendor_id, product_code, device_type,
                                # mandatory, heartbeat_period_s, heartbeat_timeout_s,
                                # startup_sdo = [{index, subindex, value}, ...]
    [[node.tpdo]] / [[node.rpdo]]   # number, transmission_type, cob_id, mapping = [
                                    #   {index, subindex, scale, offset}, ...]

A key a ``[[node]]`` gives overrides the same key of ``[defaults]`` (ros2_canopen does it
the other way round, and its users trip on it). Roles are ``valve``, ``encoder``, ``p1``,
``p2`` and ``ps`` (:data:`~.profiles.ROLES`); what each mapped object carries follows
from the role (:data:`~.profiles.OBJECT_CHANNELS`). A mapped value in SI units is
``(raw - offset) * scale``: radians for the encoder, pascals for the transducers, metres
for the spool and volts of the model's valve input u_v for the spool setpoint (16384
counts, 100 % stroke, = u_max). Data types come from the EDS, never from this code.

Transmit PDOs are synchronous (transmission type 1: each answers every SYNC), which the
loops need; receive PDOs may be synchronous (1-240: applied at the next SYNC) or event
driven (254, 255: applied on receipt). COB-IDs default to the predefined connection set.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import canopen
from canopen.objectdictionary import ObjectDictionary

from controller.errors import ConfigError
from hil.can.canopen.codec import (
    STRUCT_CODES,
    MappedVariable,
    PdoCodec,
    PdoMappingError,
    find_variable,
)
from hil.can.canopen.profiles import (
    COMMAND_CHANNELS,
    OBJECT_CHANNELS,
    PROFILE_OF_ROLE,
    REQUIRED_ROLES,
    ROLES,
    object_channel,
    profile_number,
)


class RigError(ConfigError):
    """A rig file that cannot be used (the message names the file, node and key)."""


#: The sync sources: python-canopen's SYNC producer (``send_periodic``: the kernel's
#: broadcast manager on socketcan) or the loop, one SYNC per period.
SYNC_SOURCES = ("producer", "loop")
#: Transmission types of a receive PDO: synchronous (applied at the next SYNC) or event driven.
RPDO_TRANSMISSION_TYPES = (*range(241), 254, 255)


def shipped_rig_path(name: str = "emulated") -> Path:
    """The path of a rig file shipped in :mod:`hil.rigs` (``emulated``: the emulator's rig)."""
    return Path(str(resources.files("hil.rigs").joinpath(f"{name}.toml")))


@dataclass(frozen=True)
class MappedObject:
    """One object of a PDO mapping and its scaling to SI: ``si = (raw - offset) * scale``."""

    index: int
    subindex: int
    channel: str | None
    """What it carries (:data:`~.profiles.OBJECT_CHANNELS`), None if this toolkit does not use it."""
    scale: float = 1.0
    offset: float = 0.0

    def to_si(self, raw: float) -> float:
        return (raw - self.offset) * self.scale

    def to_raw(self, si: float) -> float:
        return si / self.scale + self.offset


@dataclass(frozen=True)
class PdoConfig:
    """One transmit or receive PDO of a node, as the rig file wants it configured."""

    direction: str
    """``"tpdo"`` (the node transmits) or ``"rpdo"`` (the node receives)."""
    number: int
    """1-512; the communication parameter is 0x1800 (TPDO) or 0x1400 (RPDO) + number - 1."""
    cob_id: int
    transmission_type: int
    mapping: tuple[MappedObject, ...]
    codec: PdoCodec = field(compare=False, repr=False)

    @property
    def synchronous(self) -> bool:
        return self.transmission_type <= 240

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(m.channel for m in self.mapping if m.channel is not None)

    @property
    def label(self) -> str:
        return f"{'TPDO' if self.direction == 'tpdo' else 'RPDO'}{self.number} ({self.cob_id:#x})"


@dataclass(frozen=True)
class StartupSdo:
    """An SDO write at bring-up, after the PDO mappings (ros2_canopen's ``sdo`` list)."""

    index: int
    subindex: int
    value: int | float


@dataclass(frozen=True)
class NodeConfig:
    """One device of the rig."""

    name: str
    role: str
    node_id: int
    eds: Path
    vendor_id: int
    product_code: int
    device_type: int
    """Expected 0x1000 value; its low 16 bits are the profile (408, 406, 404)."""
    mandatory: bool
    heartbeat_period_s: float
    """Producer time written to 0x1017 at bring-up."""
    heartbeat_timeout_s: float
    """Consumer time: the controller faults when the node's heartbeat is older."""
    startup_sdo: tuple[StartupSdo, ...]
    tpdos: tuple[PdoConfig, ...]
    rpdos: tuple[PdoConfig, ...]
    od: ObjectDictionary = field(compare=False, repr=False)

    @property
    def profile(self) -> int:
        return profile_number(self.device_type)

    @property
    def label(self) -> str:
        return f"{self.name} (node {self.node_id})"

    def pdo(self, channel: str) -> tuple[PdoConfig, MappedObject] | None:
        """The PDO and mapping entry that carry ``channel``, None if none does."""
        for pdo in (*self.tpdos, *self.rpdos):
            for m in pdo.mapping:
                if m.channel == channel:
                    return pdo, m
        return None


@dataclass(frozen=True)
class MasterConfig:
    """The controller as the CANopen master."""

    node_id: int = 127
    sync_period_s: float | None = None
    """SYNC period; None: the scenario's control period (a given one must equal it)."""
    heartbeat_period_s: float = 0.1
    boot_timeout_s: float = 5.0
    """How long to wait for every node's boot-up after the reset."""
    sdo_timeout_s: float = 0.3
    sync_source: str = "producer"
    """Real time: ``"producer"`` (python-canopen's SYNC producer) or ``"loop"``; lockstep
    always sends one SYNC per period from the loop."""


@dataclass(frozen=True)
class RigFile:
    """A loaded rig file (see the module docstring)."""

    path: Path
    name: str
    description: str
    bus: Mapping[str, Any]
    master: MasterConfig
    nodes: tuple[NodeConfig, ...]

    def node(self, role: str) -> NodeConfig | None:
        return next((n for n in self.nodes if n.role == role), None)

    @property
    def valve(self) -> NodeConfig:
        node = self.node("valve")
        assert node is not None     # a loaded rig always has one
        return node

    @property
    def channels(self) -> tuple[str, ...]:
        """The channels the rig's transmit PDOs carry."""
        return tuple(c for n in self.nodes for p in n.tpdos for c in p.channels)

    def check_channels(self, channels: Iterable[str]) -> None:
        """Refuse a sensor set that reads a channel no transmit PDO of the rig carries.

        Raises:
            RigError: naming the channels missing.
        """
        have = set(self.channels)
        missing = [c for c in channels if c not in have]
        if missing:
            raise RigError(f"{self.path}: the scenario's sensor set reads {missing}, which no "
                           f"transmit PDO of rig {self.name!r} carries (it maps {sorted(have)})")

    def sync_period_s(self, control_period_s: float) -> float:
        """The SYNC period of a run at ``control_period_s``.

        Raises:
            RigError: the rig file's sync_period_s is not the control period.
        """
        given = self.master.sync_period_s
        if given is not None and not math.isclose(given, control_period_s, rel_tol=1e-9):
            raise RigError(f"{self.path}: [master] sync_period_s = {given:g} s, but the scenario's "
                           f"control period is {control_period_s:g} s (one SYNC is one period)")
        return control_period_s


# ------------------------------------------------------------------ loading

_TOP_KEYS = {"rig", "bus", "master", "defaults", "node"}
_MASTER_KEYS = {"node_id", "sync_period_s", "heartbeat_period_s", "boot_timeout_s", "sdo_timeout_s",
                "sync_source"}
_NODE_KEYS = {"name", "role", "node_id", "eds", "vendor_id", "product_code", "device_type",
              "mandatory", "heartbeat_period_s", "heartbeat_timeout_s", "startup_sdo", "tpdo", "rpdo"}
_NODE_REQUIRED = ("name", "role", "node_id", "eds", "vendor_id", "product_code", "device_type")
_NODE_DEFAULTS = {"mandatory": True, "heartbeat_period_s": 0.1, "heartbeat_timeout_s": 0.3,
                  "startup_sdo": [], "tpdo": [], "rpdo": []}
_PDO_KEYS = {"number", "transmission_type", "cob_id", "mapping"}
_MAPPING_KEYS = {"index", "subindex", "scale", "offset"}
_SDO_KEYS = {"index", "subindex", "value"}


def load_rig(path: str | Path) -> RigFile:
    """Load and check a rig file (and the EDS files it names, relative to it).

    Raises:
        RigError: an unreadable file or EDS, an unknown or missing key, a value out of
            range, a mapping its EDS refuses, or a required role missing.
    """
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise RigError(f"rig file {path} not found") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise RigError(f"rig file {path}: {exc}") from exc
    where = str(path)
    _check_keys(data, _TOP_KEYS, where)
    info = _table(data, "rig", where)
    _check_keys(info, {"name", "description"}, f"{where} [rig]")
    bus = dict(_table(data, "bus", where))
    master = _master(_table(data, "master", where), f"{where} [master]")
    defaults = dict(_table(data, "defaults", where))
    for key in ("name", "node_id"):
        if key in defaults:
            raise RigError(f"{where} [defaults]: {key} is per node, it cannot have a default")
    _check_keys(defaults, _NODE_KEYS, f"{where} [defaults]")
    raw_nodes = data.get("node", [])
    if not isinstance(raw_nodes, list) or not raw_nodes:
        raise RigError(f"{where}: no [[node]] tables")
    nodes = tuple(_node({**_NODE_DEFAULTS, **defaults, **raw}, path, i)
                  for i, raw in enumerate(raw_nodes))
    _check_rig(nodes, master, where)
    return RigFile(path=path, name=str(info.get("name", path.stem)),
                   description=str(info.get("description", "")), bus=bus, master=master, nodes=nodes)


def _table(data: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, Mapping):
        raise RigError(f"{where}: [{key}] must be a table")
    return value


def _check_keys(table: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise RigError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def _int(value: Any, where: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise RigError(f"{where}: must be an integer, got {value!r}")
    if not lo <= value <= hi:
        raise RigError(f"{where}: {value} is outside {lo}..{hi}")
    return value


def _seconds(value: Any, where: str, *, allow_none: bool = False) -> float | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and value > 0):
        raise RigError(f"{where}: must be a time > 0 s, got {value!r}")
    return float(value)


def _master(table: Mapping[str, Any], where: str) -> MasterConfig:
    _check_keys(table, _MASTER_KEYS, where)
    d = MasterConfig()
    source = table.get("sync_source", d.sync_source)
    if source not in SYNC_SOURCES:
        raise RigError(f"{where} sync_source: must be one of {SYNC_SOURCES}, got {source!r}")
    return MasterConfig(
        node_id=_int(table.get("node_id", d.node_id), f"{where} node_id", 1, 127),
        sync_period_s=_seconds(table.get("sync_period_s"), f"{where} sync_period_s", allow_none=True),
        heartbeat_period_s=_seconds(table.get("heartbeat_period_s", d.heartbeat_period_s),
                                    f"{where} heartbeat_period_s"),
        boot_timeout_s=_seconds(table.get("boot_timeout_s", d.boot_timeout_s), f"{where} boot_timeout_s"),
        sdo_timeout_s=_seconds(table.get("sdo_timeout_s", d.sdo_timeout_s), f"{where} sdo_timeout_s"),
        sync_source=source)


def _node(raw: Mapping[str, Any], rig_path: Path, i: int) -> NodeConfig:
    where = f"{rig_path} [[node]] #{i + 1}"
    if "name" in raw:
        where = f"{rig_path} node {raw['name']!r}"
    _check_keys(raw, _NODE_KEYS, where)
    for key in _NODE_REQUIRED:
        if key not in raw:
            raise RigError(f"{where}: {key} missing")
    name = str(raw["name"])
    role = raw["role"]
    if role not in ROLES:
        raise RigError(f"{where} role: must be one of {list(ROLES)}, got {role!r}")
    node_id = _int(raw["node_id"], f"{where} node_id", 1, 127)
    device_type = _int(raw["device_type"], f"{where} device_type", 0, 0xFFFFFFFF)
    if profile_number(device_type) != PROFILE_OF_ROLE[role]:
        raise RigError(f"{where} device_type: {device_type:#x} is profile {profile_number(device_type)}, "
                       f"a {role} is CiA {PROFILE_OF_ROLE[role]}")
    vendor_id = _int(raw["vendor_id"], f"{where} vendor_id", 0, 0xFFFFFFFF)
    product_code = _int(raw["product_code"], f"{where} product_code", 0, 0xFFFFFFFF)
    eds = Path(str(raw["eds"]))
    if not eds.is_absolute():
        eds = rig_path.parent / eds
    od = _import_eds(eds, node_id, where)
    info = od.device_information
    for key, expected, in_eds in (("vendor_id", vendor_id, getattr(info, "vendor_number", None)),
                                  ("product_code", product_code, getattr(info, "product_number", None))):
        if in_eds and in_eds != expected:
            raise RigError(f"{where} {key}: {expected:#x}, but its EDS {eds.name} says {in_eds:#x}")
    heartbeat = _seconds(raw["heartbeat_period_s"], f"{where} heartbeat_period_s")
    timeout = _seconds(raw["heartbeat_timeout_s"], f"{where} heartbeat_timeout_s")
    if timeout <= heartbeat:
        raise RigError(f"{where} heartbeat_timeout_s: {timeout:g} s must exceed the producer time "
                       f"heartbeat_period_s = {heartbeat:g} s")
    if not isinstance(raw["mandatory"], bool):
        raise RigError(f"{where} mandatory: must be true or false")
    tpdos = tuple(_pdo(p, "tpdo", role, node_id, od, f"{where} tpdo #{j + 1}")
                  for j, p in enumerate(_list(raw["tpdo"], f"{where} tpdo")))
    rpdos = tuple(_pdo(p, "rpdo", role, node_id, od, f"{where} rpdo #{j + 1}")
                  for j, p in enumerate(_list(raw["rpdo"], f"{where} rpdo")))
    for pdos, kind in ((tpdos, "tpdo"), (rpdos, "rpdo")):
        numbers = [p.number for p in pdos]
        if len(set(numbers)) != len(numbers):
            raise RigError(f"{where}: {kind} numbers repeat: {numbers}")
    sdos = tuple(_startup_sdo(s, od, f"{where} startup_sdo #{j + 1}")
                 for j, s in enumerate(_list(raw["startup_sdo"], f"{where} startup_sdo")))
    return NodeConfig(name=name, role=role, node_id=node_id, eds=eds, vendor_id=vendor_id,
                      product_code=product_code, device_type=device_type, mandatory=raw["mandatory"],
                      heartbeat_period_s=heartbeat, heartbeat_timeout_s=timeout, startup_sdo=sdos,
                      tpdos=tpdos, rpdos=rpdos, od=od)


def _import_eds(eds: Path, node_id: int, where: str) -> ObjectDictionary:
    if not eds.is_file():
        raise RigError(f"{where} eds: {eds} not found")
    try:
        return canopen.import_od(str(eds), node_id)
    except Exception as exc:   # configparser and python-canopen raise many kinds
        raise RigError(f"{where} eds: {eds} cannot be read by canopen.import_od: {exc}") from exc


def _list(value: Any, where: str) -> Sequence[Mapping[str, Any]]:
    if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
        raise RigError(f"{where}: must be a list of tables")
    return value


def _pdo(raw: Mapping[str, Any], direction: str, role: str, node_id: int, od: ObjectDictionary,
         where: str) -> PdoConfig:
    _check_keys(raw, _PDO_KEYS, where)
    if "number" not in raw or "mapping" not in raw:
        raise RigError(f"{where}: number and mapping are required")
    number = _int(raw["number"], f"{where} number", 1, 512)
    comm = (0x1800 if direction == "tpdo" else 0x1400) + number - 1
    if comm not in od:
        raise RigError(f"{where} number: {number}: the EDS has no {direction.upper()} {number} "
                       f"(no object {comm:#06x})")
    default_type = 1 if direction == "tpdo" else 255
    ttype = _int(raw.get("transmission_type", default_type), f"{where} transmission_type", 0, 255)
    if direction == "tpdo" and ttype != 1:
        raise RigError(f"{where} transmission_type: {ttype}: the loops need synchronous transmit "
                       f"PDOs that answer every SYNC (transmission type 1)")
    if direction == "rpdo" and ttype not in RPDO_TRANSMISSION_TYPES:
        raise RigError(f"{where} transmission_type: {ttype}: a receive PDO is synchronous "
                       f"(0-240) or event driven (254, 255)")
    if "cob_id" in raw:
        cob_id = _int(raw["cob_id"], f"{where} cob_id", 0x001, 0x7FF)
    elif number <= 4:
        cob_id = (0x180 if direction == "tpdo" else 0x200) + 0x100 * (number - 1) + node_id
    else:
        raise RigError(f"{where}: PDO {number} is outside the predefined connection set: give its cob_id")
    mapping = []
    for j, entry in enumerate(_list(raw["mapping"], f"{where} mapping")):
        w = f"{where} mapping #{j + 1}"
        _check_keys(entry, _MAPPING_KEYS, w)
        if "index" not in entry:
            raise RigError(f"{w}: index missing")
        index = _int(entry["index"], f"{w} index", 0x0001, 0xFFFF)
        subindex = _int(entry.get("subindex", 0), f"{w} subindex", 0, 255)
        scale, offset = entry.get("scale", 1.0), entry.get("offset", 0.0)
        for key, value in (("scale", scale), ("offset", offset)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise RigError(f"{w} {key}: must be a finite number, got {value!r}")
        if scale == 0:
            raise RigError(f"{w} scale: must not be 0")
        try:
            var = find_variable(od, index, subindex)
        except PdoMappingError as exc:
            raise RigError(f"{w}: {exc}") from None
        if direction == "rpdo" and not var.writable:
            raise RigError(f"{w}: {index:#06x} sub {subindex} ({var.name}) is read-only, a receive "
                           f"PDO writes it")
        mapping.append(MappedObject(index, subindex, object_channel(role, index, subindex),
                                    float(scale), float(offset)))
    if not mapping:
        raise RigError(f"{where} mapping: empty")
    try:
        codec = PdoCodec(od, [(m.index, m.subindex) for m in mapping], f"{where} ({cob_id:#x})")
    except PdoMappingError as exc:
        raise RigError(str(exc)) from None
    for m in mapping:
        if direction == "tpdo" and m.channel in COMMAND_CHANNELS:
            raise RigError(f"{where}: {m.index:#06x} is the valve's command, a transmit PDO cannot carry it")
        if direction == "rpdo" and m.channel is not None and m.channel not in COMMAND_CHANNELS:
            raise RigError(f"{where}: {m.index:#06x} carries {m.channel}, a value the node sends, "
                           f"not one it receives")
    return PdoConfig(direction=direction, number=number, cob_id=cob_id, transmission_type=ttype,
                     mapping=tuple(mapping), codec=codec)


def _startup_sdo(raw: Mapping[str, Any], od: ObjectDictionary, where: str) -> StartupSdo:
    _check_keys(raw, _SDO_KEYS, where)
    if "index" not in raw or "value" not in raw:
        raise RigError(f"{where}: index and value are required")
    index = _int(raw["index"], f"{where} index", 0x0001, 0xFFFF)
    subindex = _int(raw.get("subindex", 0), f"{where} subindex", 0, 255)
    try:
        var = find_variable(od, index, subindex)
    except PdoMappingError as exc:
        raise RigError(f"{where}: {exc}") from None
    if not var.writable:
        raise RigError(f"{where}: {index:#06x} sub {subindex} ({var.name}) is read-only")
    value = raw["value"]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RigError(f"{where} value: must be a number, got {value!r}")
    if var.data_type not in (canopen.objectdictionary.REAL32, canopen.objectdictionary.REAL64):
        if not isinstance(value, int):
            raise RigError(f"{where} value: {var.name} is an integer object, got {value!r}")
        limits = _integer_limits(var)
        if limits is not None and not limits[0] <= value <= limits[1]:
            raise RigError(f"{where} value: {value} is outside {var.name}'s range {limits[0]}..{limits[1]}")
    return StartupSdo(index, subindex, value)


def _integer_limits(var) -> tuple[int, int] | None:
    """(min, max) of an integer object's data type, None if the codec does not know its type."""
    code = STRUCT_CODES.get(var.data_type)
    if code is None:
        return None
    return MappedVariable(var.index, var.subindex, var.name, var.data_type, code).limits


def _check_rig(nodes: Sequence[NodeConfig], master: MasterConfig, where: str) -> None:
    ids = [n.node_id for n in nodes]
    if len(set(ids)) != len(ids):
        raise RigError(f"{where}: node IDs repeat: {ids}")
    if master.node_id in ids:
        raise RigError(f"{where}: [master] node_id {master.node_id} is also a node's")
    names = [n.name for n in nodes]
    if len(set(names)) != len(names):
        raise RigError(f"{where}: node names repeat: {names}")
    roles = [n.role for n in nodes]
    for role in ROLES:
        if roles.count(role) > 1:
            raise RigError(f"{where}: {roles.count(role)} nodes have role {role!r}, one may")
    missing = [r for r in REQUIRED_ROLES if r not in roles]
    if missing:
        raise RigError(f"{where}: no node with role {missing} (a rig needs {list(REQUIRED_ROLES)})")
    # the COB-IDs CANopen's other services use on this bus (CiA 301 predefined connection set)
    seen: dict[int, str] = {0x000: "NMT", 0x080: "SYNC", 0x700 + master.node_id: "the master's heartbeat"}
    for n in nodes:
        seen.update({0x080 + n.node_id: f"{n.label}'s EMCY", 0x580 + n.node_id: f"{n.label}'s SDO answers",
                     0x600 + n.node_id: f"{n.label}'s SDO requests",
                     0x700 + n.node_id: f"{n.label}'s heartbeat"})
    for n in nodes:
        for p in (*n.tpdos, *n.rpdos):
            label = f"{n.label} {p.label}"
            if p.cob_id in seen:
                raise RigError(f"{where}: COB-ID {p.cob_id:#x} of {label} is already {seen[p.cob_id]}'s")
            seen[p.cob_id] = label
    required = {"valve": ("control_word", "u_v", "status_word"), "encoder": ("q",),
                "p1": ("p1",), "p2": ("p2",), "ps": ("ps",)}
    for node in nodes:
        for channel in required[node.role]:
            if node.pdo(channel) is None:
                raise RigError(f"{where} node {node.name!r}: no PDO maps its {channel} "
                               f"({_channel_objects(node.role, channel)})")
        for pdo in node.tpdos:
            if not node.mandatory and pdo.channels:
                raise RigError(f"{where} node {node.name!r}: a node whose PDOs the loop reads is "
                               f"mandatory (mandatory = false)")


def _channel_objects(role: str, channel: str) -> str:
    found = [f"{i:#06x} sub {s}" for (r, i, s), c in OBJECT_CHANNELS.items() if r == role and c == channel]
    return " or ".join(found)
