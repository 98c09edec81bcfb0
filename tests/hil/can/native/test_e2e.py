"""The table-driven profile 2 CRC against cantools' own, byte for byte."""

from __future__ import annotations

import timeit

from cantools.autosar import end_to_end
from hypothesis import given, strategies as st

from hil.can.native import e2e


@given(st.binary(min_size=2, max_size=8), st.integers(0, 255))
def test_the_crc_is_cantools_own(payload, data_id):
    assert e2e.profile2_crc(payload, data_id) == end_to_end.compute_profile2_crc(payload, data_id)
    assert e2e.apply_profile2_crc(payload, data_id) == bytes(end_to_end.apply_profile2_crc(payload, data_id))
    assert e2e.check_profile2_crc(payload, data_id) == end_to_end.check_profile2_crc(payload, data_id)


def test_the_standard_check_value():
    """CRC-8/AUTOSAR of "123456789" is 0xDF (the catalogue's check value): payload byte 0 is
    the CRC's place, the data ID the last byte."""
    assert e2e.profile2_crc(b"\x00" + b"12345678", ord("9")) == 0xDF


def test_a_corrupted_byte_is_caught():
    frame = e2e.apply_profile2_crc(bytes([0, 3, 10, 20, 30, 40, 50, 60]), 0x55)
    assert e2e.check_profile2_crc(frame, 0x55)
    assert not e2e.check_profile2_crc(frame, 0x56)
    for i in range(1, 8):
        bad = bytearray(frame)
        bad[i] ^= 0x10
        assert not e2e.check_profile2_crc(bytes(bad), 0x55)
    assert not e2e.check_profile2_crc(b"\x00", 0x55)


def test_it_costs_less_than_cantools():
    """Measured in one run, a ratio (the host's speed cancels): at least 3x cheaper."""
    payload = bytes([0, 3, 10, 20, 30, 40, 50, 60])
    ours = min(timeit.repeat(lambda: e2e.profile2_crc(payload, 0x55), number=2000, repeat=5))
    theirs = min(timeit.repeat(lambda: end_to_end.compute_profile2_crc(payload, 0x55), number=2000, repeat=5))
    assert theirs / ours > 3.0, (theirs, ours)
