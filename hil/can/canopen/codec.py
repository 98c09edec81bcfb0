"""A PDO's frame encoded and decoded in one step, from the object dictionary of its node.

python-canopen's per-variable path (``pdo_map["name"].raw = x``, then ``transmit()``)
works an object at a time, each through its own struct, phys conversion and map update.
:class:`PdoCodec` compiles one mapping into one ``struct.Struct`` (types from the node's
EDS, never from code: 0x6004 is INTEGER32 on one encoder and UNSIGNED32 on another) and
encodes or decodes the whole frame at once. ``hil bench-hil --rig`` measures both paths.

Only byte-aligned objects of 8, 16, 32 or 64 bits (and BOOLEAN as one byte) map; a
mapping this cannot compile raises :class:`PdoMappingError` when the rig file is loaded.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

from canopen import objectdictionary as od_types
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable

from hil.errors import ProtocolError

#: struct codes of the CANopen data types a PDO can carry here.
STRUCT_CODES = {
    od_types.BOOLEAN: "?", od_types.INTEGER8: "b", od_types.UNSIGNED8: "B",
    od_types.INTEGER16: "h", od_types.UNSIGNED16: "H", od_types.INTEGER32: "i",
    od_types.UNSIGNED32: "I", od_types.INTEGER64: "q", od_types.UNSIGNED64: "Q",
    od_types.REAL32: "f", od_types.REAL64: "d",
}
TYPE_NAMES = {
    od_types.BOOLEAN: "BOOLEAN", od_types.INTEGER8: "INTEGER8", od_types.UNSIGNED8: "UNSIGNED8",
    od_types.INTEGER16: "INTEGER16", od_types.UNSIGNED16: "UNSIGNED16",
    od_types.INTEGER32: "INTEGER32", od_types.UNSIGNED32: "UNSIGNED32",
    od_types.INTEGER64: "INTEGER64", od_types.UNSIGNED64: "UNSIGNED64",
    od_types.REAL32: "REAL32", od_types.REAL64: "REAL64",
}
FLOAT_CODES = frozenset("fd")


class PdoMappingError(ProtocolError):
    """A PDO mapping that cannot be used: an object the dictionary lacks, not mappable,
    of a type a PDO cannot carry here, or longer than 8 bytes in all."""


class PdoLengthError(ProtocolError):
    """A received PDO whose length is not its mapping's (the two ends are configured apart)."""


def find_variable(od: ObjectDictionary, index: int, subindex: int) -> ODVariable:
    """The variable ``index:subindex`` of ``od``.

    Raises:
        PdoMappingError: the dictionary has no such object.
    """
    try:
        obj = od[index]
        if isinstance(obj, (ODRecord, ODArray)):
            obj = obj[subindex]
        elif subindex != 0:
            raise KeyError(subindex)
    except KeyError:
        raise PdoMappingError(f"object {index:#06x} sub {subindex} is not in the object dictionary") from None
    return obj


@dataclass(frozen=True, slots=True)
class MappedVariable:
    """One object of a PDO mapping, as the codec sees it."""

    index: int
    subindex: int
    name: str
    data_type: int
    code: str
    """Its struct code ('h', 'I', 'f', ...)."""

    @property
    def bits(self) -> int:
        return struct.calcsize("<" + self.code) * 8

    @property
    def mapping_entry(self) -> int:
        """The 32-bit entry of a mapping parameter (0x1600/0x1A00 sub n): index, sub, bits."""
        return self.index << 16 | self.subindex << 8 | self.bits

    @property
    def type_name(self) -> str:
        return TYPE_NAMES.get(self.data_type, hex(self.data_type))

    @property
    def integer(self) -> bool:
        return self.code not in FLOAT_CODES and self.code != "?"

    @property
    def limits(self) -> tuple[int, int] | None:
        """(min, max) of an integer type, None for REAL and BOOLEAN."""
        if not self.integer:
            return None
        bits = self.bits
        if self.code.islower():
            return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        return 0, (1 << bits) - 1


class PdoCodec:
    """The frame of one PDO mapping, encoded and decoded with one ``struct.Struct``.

    Args:
        od: the node's object dictionary (from its EDS).
        entries: (index, subindex) of each mapped object, in frame order.
        name: how errors name this PDO (e.g. ``"encoder TPDO1 (0x183)"``).

    Raises:
        PdoMappingError: see :class:`PdoMappingError`.
    """

    def __init__(self, od: ObjectDictionary, entries: Sequence[tuple[int, int]], name: str,
                 *, require_mappable: bool = True) -> None:
        self.name = name
        variables = []
        for index, subindex in entries:
            var = find_variable(od, index, subindex)
            code = STRUCT_CODES.get(var.data_type)
            if code is None:
                raise PdoMappingError(f"{name}: {index:#06x} sub {subindex} ({var.name}) has data type "
                                      f"{var.data_type:#x}, which a PDO cannot carry here")
            if require_mappable and not var.pdo_mappable:
                raise PdoMappingError(f"{name}: {index:#06x} sub {subindex} ({var.name}) is not "
                                      f"PDO-mappable (PDOMapping=0 in its EDS)")
            variables.append(MappedVariable(index, subindex, var.name, var.data_type, code))
        self.variables: tuple[MappedVariable, ...] = tuple(variables)
        self.struct = struct.Struct("<" + "".join(v.code for v in variables))
        if self.struct.size > 8:
            raise PdoMappingError(f"{name}: its mapping is {self.struct.size} bytes, a classic "
                                  f"CAN PDO carries at most 8")
        self.size = self.struct.size
        self._unpack = self.struct.unpack
        self._pack = self.struct.pack
        self._limits = tuple(v.limits for v in variables)

    def decode(self, data: bytes | bytearray) -> tuple:
        """The raw values of one frame, in mapping order.

        Raises:
            PdoLengthError: the frame is not the mapping's length.
        """
        if len(data) != self.size:
            raise PdoLengthError(f"{self.name}: {len(data)} data bytes, its mapping has {self.size}")
        return self._unpack(data)

    def encode(self, values: Sequence[float | int]) -> bytes:
        """The frame of raw values in mapping order (integers rounded and held to their type's range).

        Raises:
            ProtocolError: a value is not finite where an integer is mapped.
        """
        if len(values) != len(self._limits):
            raise ProtocolError(f"{self.name}: {len(values)} values for a mapping of {len(self._limits)} objects")
        out = []
        for value, limits in zip(values, self._limits):
            if limits is None:
                out.append(value)
                continue
            if not math.isfinite(value):
                raise ProtocolError(f"{self.name}: {value!r} cannot be sent as an integer")
            n = round(value)
            lo, hi = limits
            out.append(lo if n < lo else min(n, hi))
        return self._pack(*out)

    def __repr__(self) -> str:
        return f"PdoCodec({self.name!r}, {[f'{v.index:#06x}:{v.subindex}' for v in self.variables]})"
