"""The CAN frame protocol between controller and plant emulator.

Every frame layout lives in ``arcbf.dbc`` (beside this module) and is encoded
and decoded by cantools; this module adds what a DBC cannot hold:

* the AUTOSAR E2E profile 2 data IDs (:data:`E2E_DATA_ID_BASE`),
* SI-typed encode helpers (``encode_*``) that encode with ``strict=True`` and
  then apply the profile 2 CRC-8 (:mod:`hil.can.native.e2e`: cantools'
  ``autosar.end_to_end`` arithmetic from a table, held equal to it by a test),
* :class:`AliveCounter` for senders, and
* the checked message specifications (:func:`message_spec`) the receiver
  (:class:`hil.can.native.receiver.FrameReceiver`) decodes and checks with.

E2E profile 2, as used here (AUTOSAR E2E Protocol Specification, profile 2):
``crc`` is byte 0, ``alive_counter`` the low nibble of byte 1; the CRC-8
(polynomial 0x2F, AUTOSAR variant) runs over bytes 1..n-1 followed by one data
ID byte, and the data ID is taken from a 16-entry DataIDList indexed by the
frame's alive counter. The DBC's layout is checked against these positions when
it is loaded.

How a received frame is checked, and what is counted, is in
:mod:`hil.can.native.receiver`.
"""

from __future__ import annotations

import importlib.resources
import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from types import MappingProxyType

import can
import cantools
from cantools.database.can.database import Database
from cantools.database.can.message import Message
from cantools.database.can.signal import Signal
from cantools.database.conversion import BaseConversion
from cantools.database.errors import EncodeError

from hil.can.native.e2e import apply_profile2_crc
from hil.errors import ProtocolError

DBC_RESOURCE = "arcbf.dbc"
"""Name of the DBC file inside the ``hil.can.native`` package."""

CRC_SIGNAL = "crc"
COUNTER_SIGNAL = "alive_counter"
E2E_SIGNALS = frozenset({CRC_SIGNAL, COUNTER_SIGNAL})
COUNTER_MODULUS = 16
"""The profile 2 alive counter is 4 bits: 0..15, then 0 again."""

E2E_DATA_ID_BASE: Mapping[str, int] = MappingProxyType(
    {
        "ValveCommand": 0x10,
        "ArmEncoder": 0x20,
        "ArmAcceleration": 0x30,
        "Pressures": 0x40,
        "LockstepTick": 0x50,
        "ValveStatus": 0x60,
        "ControllerHeartbeat": 0x70,
        "EmulatorHeartbeat": 0x80,
        "ArmAngle": 0x90,
        "ChamberPressures": 0xA0,
        "ValveSpool": 0xB0,
    }
)
"""E2E profile 2 data IDs, which a DBC cannot hold.

Profile 2 uses a DataIDList of 16 data IDs per message, indexed by the alive
counter. Here ``DataIDList[counter] = E2E_DATA_ID_BASE[name] + counter``; the
bases are 16 apart, so every (message, counter) pair has its own data ID and a
payload of one message received under another's identifier fails the CRC.
Both nodes must use this table; changing it is a protocol change.
"""

VALVE_COMMAND_TICK_MODULUS = 1 << 16
LOCKSTEP_TICK_MODULUS = 1 << 28
UPTIME_MODULUS = 1 << 32




# --------------------------------------------------------------------------
# Loading and checking the DBC


@dataclass(frozen=True, slots=True)
class SignalSpec:
    """A signal's name and its DBC range in raw (unscaled) units."""

    name: str
    raw_min: int
    raw_max: int


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """A DBC message checked against the E2E profile 2 layout, with what encoding and
    decoding need precomputed."""

    name: str
    frame_id: int
    length_bytes: int
    message: Message
    data_ids: tuple[int, ...]
    signals: tuple[SignalSpec, ...]  # every signal, E2E ones included
    payload_signals: frozenset[str]  # what a caller of encode() supplies
    integral_signals: frozenset[str]  # factor 1, offset 0: the SI value must be an integer
    conversions: tuple[tuple[str, BaseConversion], ...]  # raw -> SI, payload signals only


def _raw_bound(message: Message, signal: Signal, bound: float) -> int:
    """The raw value of a DBC range bound, which must lie on the signal's resolution grid."""
    raw = (bound - signal.offset) / signal.scale
    nearest = round(raw)
    if not math.isclose(raw, nearest, rel_tol=1e-9, abs_tol=1e-6):
        raise ProtocolError(
            f"{message.name}.{signal.name}: bound {bound} is not a multiple of the factor {signal.scale}"
        )
    return nearest


def _check_e2e_layout(message: Message) -> None:
    """Raise ProtocolError unless ``message`` puts crc and counter where profile 2 wants them."""
    expected = {CRC_SIGNAL: (0, 8), COUNTER_SIGNAL: (8, 4)}
    for name, (start, length) in expected.items():
        try:
            signal = message.get_signal_by_name(name)
        except KeyError as err:
            raise ProtocolError(f"{message.name}: DBC has no {name!r} signal (E2E profile 2)") from err
        if (
            signal.start != start
            or signal.length != length
            or signal.byte_order != "little_endian"
            or signal.is_signed
            or signal.scale != 1
            or signal.offset != 0
        ):
            raise ProtocolError(
                f"{message.name}: signal {name!r} must be unsigned, little-endian, "
                f"start bit {start}, {length} bits for E2E profile 2"
            )


def _message_spec(message: Message) -> MessageSpec:
    if message.is_extended_frame or message.is_fd or message.is_container or message.is_multiplexed():
        raise ProtocolError(f"{message.name}: only plain classic CAN frames with standard IDs are supported")
    if not 2 <= message.length <= 8:
        raise ProtocolError(f"{message.name}: length {message.length} outside 2..8 bytes")
    _check_e2e_layout(message)
    try:
        base = E2E_DATA_ID_BASE[message.name]
    except KeyError as err:
        raise ProtocolError(f"{message.name}: no E2E data ID in E2E_DATA_ID_BASE") from err
    data_ids = tuple(base + k for k in range(COUNTER_MODULUS))
    if not all(0 <= d <= 0xFF for d in data_ids):
        raise ProtocolError(f"{message.name}: E2E data IDs {data_ids[0]}..{data_ids[-1]} exceed one byte")

    signals = []
    for signal in message.signals:
        if signal.minimum is None or signal.maximum is None:
            raise ProtocolError(f"{message.name}.{signal.name}: DBC gives no [min|max] range")
        raw_min = _raw_bound(message, signal, signal.minimum)
        raw_max = _raw_bound(message, signal, signal.maximum)
        if signal.is_signed:
            lo, hi = -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
        else:
            lo, hi = 0, (1 << signal.length) - 1
        if raw_min < lo or raw_max > hi:
            raise ProtocolError(
                f"{message.name}.{signal.name}: range [{signal.minimum}|{signal.maximum}] "
                f"does not fit {signal.length} bits"
            )
        signals.append(SignalSpec(name=signal.name, raw_min=raw_min, raw_max=raw_max))
    payload = [signal for signal in message.signals if signal.name not in E2E_SIGNALS]
    return MessageSpec(
        name=message.name,
        frame_id=message.frame_id,
        length_bytes=message.length,
        message=message,
        data_ids=data_ids,
        signals=tuple(signals),
        payload_signals=frozenset(s.name for s in payload),
        integral_signals=frozenset(s.name for s in payload if s.scale == 1 and s.offset == 0),
        conversions=tuple((s.name, s.conversion) for s in payload),
    )


def load_database(dbc_text: str) -> Database:
    """Parse DBC text with cantools (``strict=True``) and check it fits this protocol.

    Returns:
        The cantools database.

    Raises:
        ProtocolError: the DBC does not parse, a message lacks the E2E profile 2
            crc/counter layout or a data ID, a range is missing, does not fit
            its bits or is not a multiple of its factor, or the data IDs of two
            messages collide.
    """
    return _load(dbc_text)[0]


def _load(dbc_text: str) -> tuple[Database, Mapping[str, MessageSpec]]:
    try:
        db = cantools.database.load_string(dbc_text, database_format="dbc", strict=True)
    except cantools.database.Error as err:
        raise ProtocolError(f"cannot load the protocol DBC: {err}") from err
    specs = {m.name: _message_spec(m) for m in db.messages}
    seen: dict[int, str] = {}
    for spec in specs.values():
        for data_id in spec.data_ids:
            if data_id in seen:
                raise ProtocolError(f"E2E data ID {data_id:#04x} used by {seen[data_id]} and {spec.name}")
            seen[data_id] = spec.name
    return db, MappingProxyType(specs)


@cache
def _packaged() -> tuple[Database, Mapping[str, MessageSpec]]:
    return _load(importlib.resources.files("hil.can.native").joinpath(DBC_RESOURCE).read_text(encoding="utf-8"))


def database() -> Database:
    """The protocol DBC shipped in this package, loaded and checked once."""
    return _packaged()[0]


def message_specs() -> Mapping[str, MessageSpec]:
    """The checked specification of every message of the shipped DBC, by name."""
    return _packaged()[1]


def message_spec(name: str) -> MessageSpec:
    """The checked specification of message ``name``.

    Raises:
        ProtocolError: no such message.
    """
    try:
        return message_specs()[name]
    except KeyError as err:
        raise ProtocolError(f"unknown message {name!r}; the DBC has {sorted(message_specs())}") from err


def message_names() -> tuple[str, ...]:
    """Names of every message in the DBC, in DBC order."""
    return tuple(message_specs())


def data_id(name: str, counter: int) -> int:
    """E2E profile 2 data ID of message ``name`` for alive counter value ``counter``."""
    return message_spec(name).data_ids[_check_counter(counter)]


# --------------------------------------------------------------------------
# Sending


class AliveCounter:
    """A sender's 4-bit E2E alive counter: 0, 1, ..., 15, 0, ...

    One instance per message a node sends.
    """

    __slots__ = ("_value",)

    def __init__(self, start: int = 0) -> None:
        self._value = _check_counter(start)

    @property
    def value(self) -> int:
        """The counter the next call to :meth:`next` returns."""
        return self._value

    def next(self) -> int:
        """Return the counter for the frame about to be sent and advance (mod 16)."""
        value = self._value
        self._value = (value + 1) % COUNTER_MODULUS
        return value


def _check_counter(counter: int) -> int:
    if isinstance(counter, bool) or not isinstance(counter, int) or not 0 <= counter < COUNTER_MODULUS:
        raise ProtocolError(f"alive counter must be an int in 0..{COUNTER_MODULUS - 1}, got {counter!r}")
    return counter


def encode(
    name: str,
    signals: Mapping[str, float | int | str],
    counter: int,
    *,
    timestamp_s: float = 0.0,
) -> can.Message:
    """Encode message ``name`` from SI signal values and protect it with E2E profile 2.

    Args:
        name: DBC message name.
        signals: every payload signal of the message (all but ``crc`` and
            ``alive_counter``), in the DBC's units (SI); an enumerated signal
            takes its DBC label or its integer value.
        counter: alive counter 0..15 (see :class:`AliveCounter`).
        timestamp_s: stored in the returned message.

    Returns:
        A classic CAN data frame with a standard identifier.

    Raises:
        ProtocolError: unknown message or signal, missing signal, bad counter,
            a non-finite or non-integral value, or a value outside its
            signal's range (the message names the signal, bound and value).
    """
    spec = message_spec(name)
    _check_counter(counter)
    given = set(signals)
    if given & E2E_SIGNALS:
        raise ProtocolError(
            f"{name}: {sorted(given & E2E_SIGNALS)} are set by the E2E layer, not by the caller"
        )
    if given != spec.payload_signals:
        missing = sorted(spec.payload_signals - given)
        extra = sorted(given - spec.payload_signals)
        raise ProtocolError(f"{name}: missing signals {missing}, unknown signals {extra}")
    for signal, value in signals.items():
        if isinstance(value, str):
            continue
        if not math.isfinite(value):
            raise ProtocolError(f"{name}.{signal}: value {value!r} is not finite")
        if signal in spec.integral_signals and value != int(value):
            raise ProtocolError(f"{name}.{signal}: value {value!r} is not an integer")
    data = dict(signals)
    data[CRC_SIGNAL] = 0
    data[COUNTER_SIGNAL] = counter
    try:
        payload = spec.message.encode(data, strict=True)
    except EncodeError as err:
        raise ProtocolError(f"cannot encode {name}: {err}") from err
    except KeyError as err:  # an enumerated signal given a label the DBC does not define
        raise ProtocolError(f"cannot encode {name}: no such label {err}") from err
    protected = apply_profile2_crc(payload, spec.data_ids[counter])
    return can.Message(
        timestamp=timestamp_s,
        arbitration_id=spec.frame_id,
        is_extended_id=False,
        dlc=spec.length_bytes,
        data=bytes(protected),
    )


def encode_valve_command(
    u_v: float, enable: bool, mode: str | int, tick: int, counter: int, *, timestamp_s: float = 0.0
) -> can.Message:
    """ValveCommand: valve input voltage ``u_v`` [V] (|u| <= 10 V) for period ``tick``.

    ``mode`` is ``"normal"``, ``"safe_stop"`` or ``"fault_reset"``; ``tick`` is
    sent modulo 2**16.
    """
    return encode(
        "ValveCommand",
        {
            "command_v": u_v,
            "enable": int(bool(enable)),
            "mode": mode,
            "tick": _modulo(tick, VALVE_COMMAND_TICK_MODULUS),
        },
        counter,
        timestamp_s=timestamp_s,
    )


def encode_valve_status(
    state: str | int,
    fault_code: str | int,
    last_command_tick: int,
    counter: int,
    *,
    timestamp_s: float = 0.0,
) -> can.Message:
    """ValveStatus: ``state`` disabled/active/fault and ``fault_code`` (DBC labels or values)."""
    return encode(
        "ValveStatus",
        {
            "state": state,
            "fault_code": fault_code,
            "last_command_tick": _modulo(last_command_tick, VALVE_COMMAND_TICK_MODULUS),
        },
        counter,
        timestamp_s=timestamp_s,
    )


def encode_arm_encoder(
    q_rad: float, dq_rad_s: float, counter: int, *, timestamp_s: float = 0.0
) -> can.Message:
    """ArmEncoder: arm angle q = x1 [rad] and rate x2 [rad/s]."""
    return encode(
        "ArmEncoder", {"angle_rad": q_rad, "rate_rad_s": dq_rad_s}, counter, timestamp_s=timestamp_s
    )


def encode_arm_acceleration(ddq_rad_s2: float, counter: int, *, timestamp_s: float = 0.0) -> can.Message:
    """ArmAcceleration: arm angular acceleration [rad/s^2]."""
    return encode("ArmAcceleration", {"accel_rad_s2": ddq_rad_s2}, counter, timestamp_s=timestamp_s)


def encode_pressures(
    p1_pa: float, p2_pa: float, ps_pa: float, counter: int, *, timestamp_s: float = 0.0
) -> can.Message:
    """Pressures: chamber pressures P1 = x3, P2 = x4 and supply Ps, absolute [Pa], 0..40 MPa."""
    return encode(
        "Pressures", {"p1_pa": p1_pa, "p2_pa": p2_pa, "ps_pa": ps_pa}, counter, timestamp_s=timestamp_s
    )


def encode_lockstep_tick(tick: int, counter: int, *, timestamp_s: float = 0.0) -> can.Message:
    """LockstepTick: the period whose sensor frames were just sent; ``tick`` sent modulo 2**28."""
    return encode(
        "LockstepTick", {"tick": _modulo(tick, LOCKSTEP_TICK_MODULUS)}, counter, timestamp_s=timestamp_s
    )


def encode_heartbeat(
    node: str, node_state: str | int, uptime_ms: int, counter: int, *, timestamp_s: float = 0.0
) -> can.Message:
    """ControllerHeartbeat or EmulatorHeartbeat (``node`` is "CONTROLLER" or "EMULATOR").

    ``uptime_ms`` is sent modulo 2**32.
    """
    names = {"CONTROLLER": "ControllerHeartbeat", "EMULATOR": "EmulatorHeartbeat"}
    try:
        name = names[node]
    except KeyError as err:
        raise ProtocolError(f"no heartbeat for node {node!r}; nodes are {sorted(names)}") from err
    return encode(
        name,
        {"node_state": node_state, "uptime_ms": _modulo(uptime_ms, UPTIME_MODULUS)},
        counter,
        timestamp_s=timestamp_s,
    )


def _modulo(value: int, modulus: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f"expected an int, got {value!r}")
    return value % modulus
