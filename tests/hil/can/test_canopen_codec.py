"""Tests for hil/can/canopen/codec.py: a PDO's frame in one struct step, types from the EDS."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import canopen
import pytest

from hil.can.canopen.codec import (
    PdoCodec,
    PdoLengthError,
    PdoMappingError,
    find_variable,
)
from hil.errors import ProtocolError

EDS_DIR = Path(__file__).resolve().parents[3] / "hil" / "rigs" / "eds"
VALVE_RPDO1 = [(0x6040, 0), (0x6300, 1)]
VALVE_TPDO1 = [(0x6041, 0), (0x6301, 1)]


@pytest.fixture(scope="module")
def valve_od():
    return canopen.import_od(str(EDS_DIR / "arcbf-valve-cia408.eds"), 1)


@pytest.fixture(scope="module")
def encoder_od():
    return canopen.import_od(str(EDS_DIR / "arcbf-encoder-cia406.eds"), 2)


@pytest.fixture(scope="module")
def encoder_u32_od():
    return canopen.import_od(str(EDS_DIR / "arcbf-encoder-cia406-u32.eds"), 2)


@pytest.fixture(scope="module")
def valve_rpdo(valve_od):
    return PdoCodec(valve_od, VALVE_RPDO1, "valve RPDO1 (0x201)")


# ------------------------------------------------------------------ round trips


def test_valve_rpdo_is_u16_control_word_then_int16_setpoint(valve_rpdo):
    """The valve's RPDO1 compiles to '<Hh' (4 bytes) from its EDS, with its mapping entries."""
    assert [v.code for v in valve_rpdo.variables] == ["H", "h"]
    assert valve_rpdo.size == 4 and valve_rpdo.struct.format == "<Hh"
    assert [v.mapping_entry for v in valve_rpdo.variables] == [0x60400010, 0x63000110]
    assert [v.type_name for v in valve_rpdo.variables] == ["UNSIGNED16", "INTEGER16"]


@pytest.mark.parametrize("values", [(0x000F, -8192), (0x0001, 0), (0xFFFF, 16384), (0x0007, -32768)])
def test_valve_rpdo_round_trips(valve_rpdo, values):
    """encode then decode gives the values back; the frame is little-endian, in mapping order."""
    frame = valve_rpdo.encode(values)
    assert frame == struct.pack("<Hh", *values)
    assert valve_rpdo.decode(frame) == values


def test_valve_tpdo_decodes_status_word_and_spool_position(valve_od):
    """The valve's TPDO1 frame b'\\x0f\\x00\\x00\\xc0' is status 0xF, spool -16384."""
    codec = PdoCodec(valve_od, VALVE_TPDO1, "valve TPDO1")
    assert codec.decode(b"\x0f\x00\x00\xc0") == (0x000F, -16384)
    assert codec.decode(bytearray(codec.encode([0x000B, 123]))) == (0x000B, 123)


def test_encoder_tpdos_round_trip(encoder_od):
    """The encoder's position (INTEGER32) and its REAL32 rate and acceleration round-trip."""
    position = PdoCodec(encoder_od, [(0x6004, 0)], "encoder TPDO1")
    assert position.size == 4
    for counts in (0, 1, -1, 2 ** 30, -(2 ** 31), 2 ** 31 - 1):
        assert position.decode(position.encode([counts])) == (counts,)
    rates = PdoCodec(encoder_od, [(0x2000, 0), (0x2001, 0)], "encoder TPDO2")
    assert [v.code for v in rates.variables] == ["f", "f"] and rates.size == 8
    assert rates.decode(rates.encode([1.5, -2.25])) == (1.5, -2.25)
    rate, = rates.decode(rates.encode([0.1, 0.0]))[:1]
    assert rate == pytest.approx(0.1, rel=1e-7) and rate != 0.1     # REAL32, not a double


# ------------------------------------------------------------------ types from the EDS


def test_position_type_comes_from_the_eds(encoder_od, encoder_u32_od):
    """0x6004 is INTEGER32 ('i') in one encoder's EDS and UNSIGNED32 ('I') in the other's."""
    signed = PdoCodec(encoder_od, [(0x6004, 0)], "i32")
    unsigned = PdoCodec(encoder_u32_od, [(0x6004, 0)], "u32")
    assert signed.variables[0].code == "i" and unsigned.variables[0].code == "I"
    assert signed.decode(b"\xff\xff\xff\xff") == (-1,)
    assert unsigned.decode(b"\xff\xff\xff\xff") == (4294967295,)
    assert signed.variables[0].limits == (-(2 ** 31), 2 ** 31 - 1)
    assert unsigned.variables[0].limits == (0, 2 ** 32 - 1)


# ------------------------------------------------------------------ lengths


@pytest.mark.parametrize("frame", [b"", b"\x01\x00\x00", b"\x01\x00\x00\x00\x00", bytes(8)])
def test_wrong_length_frame_raises_pdo_length_error(valve_rpdo, frame):
    """A frame not 4 bytes long for a 4-byte mapping is a PdoLengthError naming the PDO."""
    with pytest.raises(PdoLengthError, match=rf"valve RPDO1 \(0x201\): {len(frame)} data bytes"):
        valve_rpdo.decode(frame)


def test_pdo_errors_are_protocol_errors():
    """PdoLengthError and PdoMappingError are hil.errors.ProtocolError (the loops catch those)."""
    assert issubclass(PdoLengthError, ProtocolError)
    assert issubclass(PdoMappingError, ProtocolError)


# ------------------------------------------------------------------ encoding integers


@pytest.mark.parametrize("given, sent", [
    (40000, 32767), (-40000, -32768), (32767, 32767), (1e12, 32767), (-1e12, -32768),
    (2.6, 3), (-2.6, -3), (100.4, 100), (-0.4, 0),
])
def test_int16_values_are_rounded_and_clamped(valve_rpdo, given, sent):
    """An INT16 value is rounded to the nearest integer and held to -32768..32767."""
    assert valve_rpdo.decode(valve_rpdo.encode([1, given])) == (1, sent)


def test_unsigned_values_are_clamped_to_their_range(valve_rpdo, encoder_u32_od):
    """A negative value sent as UNSIGNED16 is 0, one above it 65535; UNSIGNED32 likewise."""
    assert valve_rpdo.decode(valve_rpdo.encode([-5, 0])) == (0, 0)
    assert valve_rpdo.decode(valve_rpdo.encode([70000, 0])) == (65535, 0)
    u32 = PdoCodec(encoder_u32_od, [(0x6004, 0)], "u32")
    assert u32.decode(u32.encode([2 ** 32 + 5])) == (2 ** 32 - 1,)
    assert u32.decode(u32.encode([-1])) == (0,)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_integer_raises_protocol_error(valve_rpdo, bad):
    """NaN or inf cannot be an integer: ProtocolError naming the PDO, not a struct error."""
    with pytest.raises(ProtocolError, match="valve RPDO1"):
        valve_rpdo.encode([bad, 0])
    with pytest.raises(ProtocolError, match="valve RPDO1"):
        valve_rpdo.encode([1, bad])


def test_non_finite_real_is_sent_as_is(encoder_od):
    """A REAL32 object carries NaN and inf (only integers refuse them)."""
    rates = PdoCodec(encoder_od, [(0x2000, 0), (0x2001, 0)], "encoder TPDO2")
    rate, acc = rates.decode(rates.encode([math.nan, -math.inf]))
    assert math.isnan(rate) and acc == -math.inf


@pytest.mark.parametrize("values", [(1,), (1, 2, 3)])
def test_wrong_number_of_values_raises_protocol_error(valve_rpdo, values):
    """encode wants one value per mapped object."""
    with pytest.raises(ProtocolError):
        valve_rpdo.encode(values)


# ------------------------------------------------------------------ mappings refused


@pytest.mark.parametrize("index, subindex", [(0x7000, 0), (0x6300, 2), (0x6040, 1)])
def test_object_not_in_the_dictionary_raises_pdo_mapping_error(valve_od, index, subindex):
    """A mapped object (or sub-index) the EDS lacks is a PdoMappingError naming it."""
    with pytest.raises(PdoMappingError, match=f"{index:#06x} sub {subindex} is not in the object dictionary"):
        PdoCodec(valve_od, [(0x6040, 0), (index, subindex)], "valve RPDO1")
    with pytest.raises(PdoMappingError):
        find_variable(valve_od, index, subindex)


def test_object_not_pdo_mappable_raises_pdo_mapping_error(valve_od):
    """0x6042 (device mode) has PDOMapping=0 in the valve's EDS: refused, unless asked not to check."""
    with pytest.raises(PdoMappingError, match="0x6042 sub 0 .*not PDO-mappable"):
        PdoCodec(valve_od, [(0x6042, 0)], "valve RPDO2")
    codec = PdoCodec(valve_od, [(0x6042, 0)], "valve SDO view", require_mappable=False)
    assert codec.variables[0].code == "b" and codec.decode(b"\xff") == (-1,)


def test_mapping_over_8_bytes_raises_pdo_mapping_error(encoder_od):
    """0x6004 + 0x2000 + 0x2001 is 12 bytes, more than a classic CAN frame's 8."""
    with pytest.raises(PdoMappingError, match="12 bytes"):
        PdoCodec(encoder_od, [(0x6004, 0), (0x2000, 0), (0x2001, 0)], "encoder TPDO9")
    assert PdoCodec(encoder_od, [(0x2000, 0), (0x2001, 0)], "8 bytes fit").size == 8


def test_find_variable_returns_the_eds_variable(valve_od):
    """find_variable reads a plain variable at sub 0 and a record's sub-index."""
    assert find_variable(valve_od, 0x6040, 0).name == "Control word"
    assert find_variable(valve_od, 0x6300, 1).data_type == canopen.objectdictionary.INTEGER16
