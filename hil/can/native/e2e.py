"""AUTOSAR E2E profile 2's CRC-8 over a payload and its data ID, from a table.

The arithmetic of ``cantools.autosar.end_to_end`` (``compute_profile2_crc``: CRC-8H2F,
polynomial 0x2F, initial value and output XOR 0xFF, not reflected, over bytes 1.. of the
payload then the data ID), which computes it bit by bit through ``crccheck``: 11 us a
frame on an idle host here, and in a real-time loop under load about a quarter of the
controller thread's time (py-spy, ``hil demo --mode realtime`` on rig.toml: 287 of 1100
samples holding the interpreter). A byte at a time from a 256-entry table gives the same
byte at a tenth of the cost; tests/hil/can/native/test_e2e.py holds the two equal.
"""

from __future__ import annotations

POLYNOMIAL = 0x2F
INITIAL = 0xFF
XOR_OUT = 0xFF


def _table() -> tuple[int, ...]:
    rows = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ POLYNOMIAL) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        rows.append(crc)
    return tuple(rows)


TABLE = _table()


def profile2_crc(payload: bytes, data_id: int) -> int:
    """The profile 2 CRC of ``payload`` (its byte 0, the CRC's place, left out) and ``data_id``."""
    table = TABLE
    crc = INITIAL
    for byte in payload[1:]:
        crc = table[crc ^ byte]
    return table[crc ^ (data_id & 0xFF)] ^ XOR_OUT


def apply_profile2_crc(payload: bytes, data_id: int) -> bytes:
    """``payload`` with its CRC in byte 0."""
    return bytes((profile2_crc(payload, data_id),)) + bytes(payload[1:])


def check_profile2_crc(payload: bytes, data_id: int) -> bool:
    """Whether byte 0 of ``payload`` is its CRC."""
    return len(payload) >= 2 and payload[0] == profile2_crc(payload, data_id)
