"""Which frames carry a sensor set's channels, and the measurement a set of frames makes.

A scenario's sensor set (``[sensors] channels``, of q, dq, ddq, p1, p2, ps) decides what the
emulator sends each period and what the controller's links wait for, so that a rig's set
(an encoder, P1, P2, Ps) puts no frame on the bus for a channel it does not have:

=================  ===========================  ==================================
channel(s)         frame                        when
=================  ===========================  ==================================
q, dq              ArmEncoder (angle, rate)     the set has a rate channel
q                  ArmAngle (angle, 1e-9 rad)   it has none (an encoder alone)
ddq                ArmAcceleration              it has an accelerometer
p1, p2, ps         Pressures                    it has Ps
p1, p2             ChamberPressures             it has no Ps
x_v                ValveSpool                   the valve reports its spool position
=================  ===========================  ==================================

The paper's ideal set is ArmEncoder, ArmAcceleration and Pressures, as it always was. A
channel the set lacks is NaN in the :class:`~controller.types.Measurement` (an estimator in
front of the controller fills it). Both nodes build their :class:`SensorSet` from the same
scenario.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from controller.types import Measurement
from hil.can.native.receiver import Decoded
from hil.errors import ProtocolError

#: The channels of a Measurement, in its field order.
CHANNELS = ("q", "dq", "ddq", "p1", "p2", "ps")
#: (signal, channel) of each sensor frame; "x_v" is the spool position (a Measurement's x_v_m).
MESSAGE_CHANNELS: Mapping[str, tuple[tuple[str, str], ...]] = {
    "ArmEncoder": (("angle_rad", "q"), ("rate_rad_s", "dq")),
    "ArmAngle": (("angle_rad", "q"),),
    "ArmAcceleration": (("accel_rad_s2", "ddq"),),
    "Pressures": (("p1_pa", "p1"), ("p2_pa", "p2"), ("ps_pa", "ps")),
    "ChamberPressures": (("p1_pa", "p1"), ("p2_pa", "p2")),
    "ValveSpool": (("spool_position_m", "x_v"),),
}
#: The channels every set has.
REQUIRED_CHANNELS = ("q", "p1", "p2")


@dataclass(frozen=True)
class SensorSet:
    """The sensor frames of one sensor set.

    Args:
        channels: the set's channels (of :data:`CHANNELS`; q, p1 and p2 required).
        spool: the valve reports its spool position (a ValveSpool frame per period).

    Raises:
        ProtocolError: an unknown or missing required channel.
    """

    channels: tuple[str, ...] = CHANNELS
    spool: bool = False

    def __post_init__(self) -> None:
        unknown = [c for c in self.channels if c not in CHANNELS]
        missing = [c for c in REQUIRED_CHANNELS if c not in self.channels]
        if unknown or missing:
            raise ProtocolError(f"sensor set {list(self.channels)}: unknown channels {unknown}, "
                                f"missing required {missing}")

    @property
    def messages(self) -> tuple[str, ...]:
        """The frames of one sample set, in the order the emulator sends them."""
        ch = self.channels
        names = ["ArmEncoder" if "dq" in ch else "ArmAngle"]
        if "ddq" in ch:
            names.append("ArmAcceleration")
        names.append("Pressures" if "ps" in ch else "ChamberPressures")
        if self.spool:
            names.append("ValveSpool")
        return tuple(names)

    @property
    def angle_message(self) -> str:
        """The frame that carries q (its receive time is the sample's time)."""
        return self.messages[0]

    def signals(self) -> tuple[tuple[str, str, str], ...]:
        """(message, signal, channel) of every value the set's frames carry."""
        return tuple((name, signal, channel) for name in self.messages
                     for signal, channel in MESSAGE_CHANNELS[name])

    def measurement(self, frames: Mapping[str, Decoded]) -> Measurement:
        """The Measurement of one sample set's frames (by message name); NaN where the set
        has no channel (its spool position ``x_v_m`` where the valve reports it).

        Raises:
            ProtocolError: a frame of the set is missing.
        """
        values = dict.fromkeys(CHANNELS, math.nan)
        for name in self.messages:
            try:
                frame = frames[name]
            except KeyError:
                raise ProtocolError(f"sample set without its {name} frame") from None
            for signal, channel in MESSAGE_CHANNELS[name]:
                if channel in values:
                    values[channel] = float(frame[signal])
        return Measurement(q_rad=values["q"], dq_rad_s=values["dq"], ddq_rad_s2=values["ddq"],
                           p1_pa=values["p1"], p2_pa=values["p2"], ps_pa=values["ps"],
                           x_v_m=self.spool_position_m(frames))

    def spool_position_m(self, frames: Mapping[str, Decoded]) -> float:
        """x_v of the set's ValveSpool frame, NaN if the valve does not report it."""
        frame = frames.get("ValveSpool") if self.spool else None
        return math.nan if frame is None else float(frame["spool_position_m"])


def sensor_set(channels: Sequence[str], spool: bool) -> SensorSet:
    """The :class:`SensorSet` of a scenario's ``[sensors] channels`` and spool (with
    ``[spool] enabled`` the emulated valve reports its spool position)."""
    return SensorSet(tuple(channels), bool(spool))
