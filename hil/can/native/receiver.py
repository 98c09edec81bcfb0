"""Receiving frames of the native protocol: check, decode, count, never return a bad one.

:class:`FrameReceiver` checks a received frame against the DBC and E2E profile 2
(:mod:`hil.can.native.protocol`) and either returns it as :class:`Decoded` or
rejects and counts it. The measurement a sample set's frames make is
:meth:`hil.can.native.sensor_set.SensorSet.measurement`.

Receiver policy (checks in this order; the first failure is the reason):

1. error frame -> ``error_frame``; remote frame -> ``remote_frame``;
   an identifier that is not in the DBC (or an extended one, or one not
   received by the node the receiver was made for) -> ``unknown_id``.
2. ``dlc`` or data length differs from the DBC length -> ``wrong_length``.
3. CRC does not match -> ``bad_crc``.
4. Alive counter (max delta 1, stricter than profile 2's configurable
   MaxDeltaCounter): the first frame of a message after construction or
   :meth:`FrameReceiver.reset` is accepted and synchronises. Then the counter
   must be the previous one + 1 (mod 16). The same counter again ->
   ``repeated_counter`` (state unchanged). Any other jump ->
   ``skipped_counter``; the receiver resynchronises to that counter, so the
   frame after it is accepted again. A frame with a bad CRC or length never
   touches the counter state.
5. A raw value outside its signal's DBC ``[min|max]`` -> ``out_of_range``.
   Such a frame passed the CRC and counter checks, so it does advance the
   counter state (the sender really sent it in sequence).

A rejected frame is never returned.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import can
from cantools.database.errors import DecodeError

from hil.can.native.e2e import check_profile2_crc
from hil.can.native.protocol import (
    COUNTER_MODULUS,
    COUNTER_SIGNAL,
    MessageSpec,
    database,
    message_spec,
    message_specs,
)
from hil.errors import ProtocolError


class RejectReason(enum.StrEnum):
    """Why :meth:`FrameReceiver.accept` did not return a frame."""

    ERROR_FRAME = "error_frame"
    REMOTE_FRAME = "remote_frame"
    UNKNOWN_ID = "unknown_id"
    WRONG_LENGTH = "wrong_length"
    BAD_CRC = "bad_crc"
    REPEATED_COUNTER = "repeated_counter"
    SKIPPED_COUNTER = "skipped_counter"
    OUT_OF_RANGE = "out_of_range"


MESSAGE_REJECT_REASONS = (
    RejectReason.WRONG_LENGTH,
    RejectReason.BAD_CRC,
    RejectReason.REPEATED_COUNTER,
    RejectReason.SKIPPED_COUNTER,
    RejectReason.OUT_OF_RANGE,
)
"""Reasons counted per message (the others have no message to count under)."""


@dataclass(frozen=True, slots=True)
class Decoded:
    """One accepted frame.

    Attributes:
        name: DBC message name.
        values: payload signals in SI units (DBC units); enumerated signals as
            their integer value (see :meth:`label`). E2E signals are left out.
        counter: the frame's alive counter.
        timestamp_s: ``can.Message.timestamp`` of the received frame.
    """

    name: str
    values: Mapping[str, float | int]
    counter: int
    timestamp_s: float

    def __getitem__(self, signal: str) -> float | int:
        return self.values[signal]

    def label(self, signal: str) -> str:
        """DBC label (VAL_) of an enumerated signal's value, e.g. ``"fault"``.

        Raises:
            ProtocolError: the signal has no labels.
        """
        choices = message_spec(self.name).message.get_signal_by_name(signal).choices
        if not choices:
            raise ProtocolError(f"{self.name}.{signal} is not an enumerated signal")
        return str(choices[int(self.values[signal])])


@dataclass(frozen=True, slots=True)
class Rejection:
    """The last frame :class:`FrameReceiver` rejected, for diagnostics."""

    name: str | None
    reason: RejectReason
    detail: str
    timestamp_s: float


@dataclass(frozen=True, slots=True)
class ReceiverCounts:
    """A snapshot of a receiver's counters.

    Attributes:
        accepted: accepted frames per message name.
        rejected: per message name, rejected frames per reason (every reason
            of :data:`MESSAGE_REJECT_REASONS` present, zero included).
        unknown_ids: frames with an identifier the receiver does not know, per
            identifier.
        error_frames: error frames seen.
        remote_frames: remote frames seen.
    """

    accepted: Mapping[str, int]
    rejected: Mapping[str, Mapping[str, int]]
    unknown_ids: Mapping[int, int]
    error_frames: int
    remote_frames: int

    def by_reason(self) -> Mapping[str, int]:
        """Rejected frames per reason over all messages, every reason present."""
        totals = {reason: 0 for reason in RejectReason}
        for per_reason in self.rejected.values():
            for reason, n in per_reason.items():
                totals[RejectReason(reason)] += n
        totals[RejectReason.UNKNOWN_ID] += sum(self.unknown_ids.values())
        totals[RejectReason.ERROR_FRAME] += self.error_frames
        totals[RejectReason.REMOTE_FRAME] += self.remote_frames
        return MappingProxyType(totals)

    @property
    def total_rejected(self) -> int:
        """Every frame not returned, whatever the reason."""
        return sum(self.by_reason().values())


class FrameReceiver:
    """Checks received frames against the DBC and E2E profile 2; see the module docstring.

    Args:
        node: if given ("CONTROLLER" or "EMULATOR"), only messages the DBC lists
            this node as a receiver of are known; others count as ``unknown_id``.
    """

    def __init__(self, node: str | None = None) -> None:
        db = database()
        if node is not None and node not in {n.name for n in db.nodes}:
            raise ProtocolError(f"unknown node {node!r}; the DBC has {[n.name for n in db.nodes]}")
        self.node = node
        self._by_id: dict[int, MessageSpec] = {
            spec.frame_id: spec
            for spec in message_specs().values()
            if node is None or node in spec.message.receivers
        }
        self._last_counter: dict[str, int] = {}
        self._accepted: dict[str, int] = {spec.name: 0 for spec in self._by_id.values()}
        self._rejected: dict[str, dict[RejectReason, int]] = {
            spec.name: {reason: 0 for reason in MESSAGE_REJECT_REASONS} for spec in self._by_id.values()
        }
        self._unknown_ids: dict[int, int] = {}
        self._error_frames = 0
        self._remote_frames = 0
        self.last_rejection: Rejection | None = None

    @property
    def known_messages(self) -> tuple[str, ...]:
        """Names of the messages this receiver accepts."""
        return tuple(spec.name for spec in self._by_id.values())

    def reset(self, name: str | None = None) -> None:
        """Forget the alive-counter state of ``name`` (or of every message), e.g. after a reconnect.

        The next frame of that message is accepted to resynchronise. Counts are kept.
        """
        if name is None:
            self._last_counter.clear()
        else:
            self._last_counter.pop(message_spec(name).name, None)

    @property
    def counts(self) -> ReceiverCounts:
        """A snapshot of the accepted and rejected counts."""
        return ReceiverCounts(
            accepted=MappingProxyType(dict(self._accepted)),
            rejected=MappingProxyType(
                {name: MappingProxyType(dict(per_reason)) for name, per_reason in self._rejected.items()}
            ),
            unknown_ids=MappingProxyType(dict(self._unknown_ids)),
            error_frames=self._error_frames,
            remote_frames=self._remote_frames,
        )

    def accept(self, msg: can.Message) -> Decoded | None:
        """Check one received frame; return it decoded, or count why not and return None."""
        if msg.is_error_frame:
            self._error_frames += 1
            self._note(None, RejectReason.ERROR_FRAME, "error frame", msg)
            return None
        if msg.is_remote_frame:
            self._remote_frames += 1
            self._note(None, RejectReason.REMOTE_FRAME, f"remote frame id {msg.arbitration_id:#x}", msg)
            return None
        spec = None if msg.is_extended_id else self._by_id.get(msg.arbitration_id)
        if spec is None:
            self._unknown_ids[msg.arbitration_id] = self._unknown_ids.get(msg.arbitration_id, 0) + 1
            kind = "extended" if msg.is_extended_id else "standard"
            self._note(None, RejectReason.UNKNOWN_ID, f"{kind} id {msg.arbitration_id:#x}", msg)
            return None

        data = bytes(msg.data)
        if msg.dlc != spec.length_bytes or len(data) != spec.length_bytes:
            return self._reject(
                spec,
                RejectReason.WRONG_LENGTH,
                f"dlc {msg.dlc}, {len(data)} bytes, expected {spec.length_bytes}",
                msg,
            )
        try:
            raw = spec.message.decode(data, decode_choices=False, scaling=False)
        except DecodeError as err:  # pragma: no cover - the length is already right
            return self._reject(spec, RejectReason.WRONG_LENGTH, str(err), msg)

        counter = int(raw[COUNTER_SIGNAL])
        if not check_profile2_crc(data, spec.data_ids[counter]):
            return self._reject(spec, RejectReason.BAD_CRC, f"crc {data[0]:#04x} does not match", msg)

        last = self._last_counter.get(spec.name)
        if last is not None:
            delta = (counter - last) % COUNTER_MODULUS
            if delta == 0:
                return self._reject(spec, RejectReason.REPEATED_COUNTER, f"counter {counter} again", msg)
            if delta != 1:
                self._last_counter[spec.name] = counter  # resynchronise: the next frame is accepted
                return self._reject(
                    spec,
                    RejectReason.SKIPPED_COUNTER,
                    f"counter {counter} after {last} ({delta - 1} missing)",
                    msg,
                )
        self._last_counter[spec.name] = counter

        for signal in spec.signals:
            value = raw[signal.name]
            if not signal.raw_min <= value <= signal.raw_max:
                dbc_signal = spec.message.get_signal_by_name(signal.name)
                scaled = dbc_signal.conversion.raw_to_scaled(value, decode_choices=False)
                return self._reject(
                    spec,
                    RejectReason.OUT_OF_RANGE,
                    f"{signal.name} = {scaled} outside [{dbc_signal.minimum}|{dbc_signal.maximum}]",
                    msg,
                )

        values = {
            name: conversion.raw_to_scaled(raw[name], decode_choices=False)
            for name, conversion in spec.conversions
        }
        self._accepted[spec.name] += 1
        return Decoded(
            name=spec.name,
            values=MappingProxyType(values),
            counter=counter,
            timestamp_s=msg.timestamp,
        )

    def _reject(self, spec: MessageSpec, reason: RejectReason, detail: str, msg: can.Message) -> None:
        self._rejected[spec.name][reason] += 1
        self._note(spec.name, reason, detail, msg)

    def _note(self, name: str | None, reason: RejectReason, detail: str, msg: can.Message) -> None:
        self.last_rejection = Rejection(name=name, reason=reason, detail=detail, timestamp_s=msg.timestamp)
