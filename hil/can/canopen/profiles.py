"""What the device profiles say, as far as this toolkit uses them: CiA 408 states and control
word, the objects that carry each channel, and what an EMCY or SDO abort code means.

Sources are in ``shared/references/rig-devices.md``: CiA 408 from Moog's ACV and RKP-D
manuals and Beckhoff's ST_CoE408 structures, CiA 406 from the TR-Electronic, Pepperl+Fuchs,
BEI, Lika and POSITAL manuals, CiA 404 from the esd, WIKA and HYDAC manuals, and CiA 301's
EMCY codes (0x8130 heartbeat error, 0x8210 PDO length error, 0x8250 RPDO timeout).
"""

from __future__ import annotations

from collections.abc import Mapping

from canopen.emcy import EmcyError
from canopen.nmt import NMT_STATES
from canopen.sdo import SdoAbortedError

# ------------------------------------------------------------------ device types (0x1000)

#: Device profile number (the low 16 bits of 0x1000) of each role.
PROFILE_OF_ROLE: Mapping[str, int] = {"valve": 408, "encoder": 406, "p1": 404, "p2": 404, "ps": 404}
#: The roles a rig file's nodes take; a channel of the same name is the value a transducer reads.
ROLES = tuple(PROFILE_OF_ROLE)
#: Roles every rig needs (the sensor set's q, P1 and P2, and the valve it commands).
REQUIRED_ROLES = ("valve", "encoder", "p1", "p2")


def profile_number(device_type: int) -> int:
    """The device profile (408, 406, 404, ...) of a 0x1000 device-type value."""
    return int(device_type) & 0xFFFF


# ------------------------------------------------------------------ CiA 408 state machine

#: Status word 0x6041 bits 0-3, R M H D (bit 3 ready, 2 active/M, 1 hold, 0 disabled).
STATUS_STATE_MASK = 0x000F
#: Device state of each value of the status word's bits 0-3 (older firmware: DEVICE_MODE_ACTIVE).
VALVE_STATES: Mapping[int, str] = {
    0x0: "NOT_READY", 0x8: "INIT", 0x9: "DISABLED", 0xB: "HOLD", 0xF: "ACTIVE",
    0x7: "FAULT_REACTION", 0x3: "FAULT_HOLD", 0x1: "FAULT_DISABLED",
}
#: The status-word bits 0-3 of each state (FAULT_INIT shares 0000 with NOT_READY).
STATE_BITS: Mapping[str, int] = {name: bits for bits, name in VALVE_STATES.items()}
FAULT_STATES = frozenset({"FAULT_REACTION", "FAULT_HOLD", "FAULT_DISABLED"})

#: Control word 0x6040 bits: D (bit 0), H (bit 1), M (bit 2), R (bit 3, fault reset on a
#: rising edge). D alone -> DISABLED, D+H -> HOLD, D+H+M -> ACTIVE.
CW_DISABLE = 0x0001
CW_HOLD = 0x0002
CW_ACTIVE = 0x0004
CW_RESET = 0x0008
CONTROL_WORDS: Mapping[str, int] = {
    "DISABLED": CW_DISABLE,
    "HOLD": CW_DISABLE | CW_HOLD,
    "ACTIVE": CW_DISABLE | CW_HOLD | CW_ACTIVE,
}

#: Spool setpoint 0x6300 sub 1 and actual value 0x6301 sub 1: 16384 = 100 % stroke
#: (0x6311 reference value's default).
FULL_STROKE_COUNTS = 16384


def valve_state(status_word: int) -> str:
    """The CiA 408 device state in a status word (``"UNKNOWN_0xN"`` for other bit patterns)."""
    bits = int(status_word) & STATUS_STATE_MASK
    return VALVE_STATES.get(bits, f"UNKNOWN_{bits:#x}")


def demanded_state(control_word: int) -> str:
    """The state a control word asks for: ACTIVE, HOLD, DISABLED or NOT_READY (D clear)."""
    cw = int(control_word)
    if not cw & CW_DISABLE:
        return "NOT_READY"
    if cw & CW_HOLD and cw & CW_ACTIVE:
        return "ACTIVE"
    if cw & CW_HOLD:
        return "HOLD"
    return "DISABLED"


# ------------------------------------------------------------------ what each object carries

#: (role, index, subindex) -> channel of the objects this toolkit reads or writes. Channels
#: q, dq, ddq, p1, p2, ps are a Measurement's; x_v the spool position; status_word,
#: control_word and u_v the valve's. dq and ddq are the emulated encoder's manufacturer
#: objects 0x2000 and 0x2001 (no CiA 406 encoder has them: only the paper's ideal sensor
#: set reads them).
OBJECT_CHANNELS: Mapping[tuple[str, int, int], str] = {
    ("valve", 0x6040, 0): "control_word",
    ("valve", 0x6300, 1): "u_v",
    ("valve", 0x6041, 0): "status_word",
    ("valve", 0x6301, 1): "x_v",
    ("encoder", 0x6004, 0): "q",
    ("encoder", 0x2000, 0): "dq",
    ("encoder", 0x2001, 0): "ddq",
    **{(role, index, 1): role for role in ("p1", "p2", "ps") for index in (0x6130, 0x9130)},
}
#: Channels written by the controller (the valve's receive PDO), the rest are read.
COMMAND_CHANNELS = ("control_word", "u_v")


def object_channel(role: str, index: int, subindex: int) -> str | None:
    """The channel an object carries on a node of ``role``, None if this toolkit does not use it."""
    return OBJECT_CHANNELS.get((role, int(index), int(subindex)))


# ------------------------------------------------------------------ codes and their meaning

#: CiA 301 EMCY codes the emulated devices send, with CiA 301's names.
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_PDO_LENGTH = 0x8210
EMCY_HEARTBEAT = 0x8130
_EMCY_NAMES = {
    0x8110: "CAN overrun (object lost)", 0x8120: "CAN in error passive mode",
    EMCY_HEARTBEAT: "life guard or heartbeat error", 0x8140: "recovered from bus off",
    EMCY_PDO_LENGTH: "PDO not processed due to length error", 0x8220: "PDO length exceeded",
    0x8240: "unexpected SYNC data length", EMCY_RPDO_TIMEOUT: "RPDO timeout",
}
#: Error register 0x1001 bits: generic (0) and communication (4).
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_COMMUNICATION = 0x10


def emcy_meaning(code: int) -> str:
    """What an EMCY error code means (CiA 301's name, else python-canopen's class of it)."""
    name = _EMCY_NAMES.get(int(code))
    if name is not None:
        return name
    return EmcyError(int(code), 0, b"", 0.0).get_desc() or "manufacturer specific"


def sdo_abort_meaning(code: int) -> str:
    """What an SDO abort code means (CiA 301, as python-canopen lists them)."""
    return SdoAbortedError.CODES.get(int(code), "unknown abort code")


def nmt_state_name(state: int) -> str:
    """The NMT state in a heartbeat's byte (toggle bit masked)."""
    return NMT_STATES.get(int(state) & 0x7F, f"UNKNOWN({int(state) & 0x7F})")


NMT_OPERATIONAL = 5
NMT_PRE_OPERATIONAL = 127
NMT_STOPPED = 4
NMT_BOOTUP = 0
