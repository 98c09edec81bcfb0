"""The seam between a control loop and "the plant side".

A loop only ever calls :meth:`PlantLink.read` (the freshest sensor sample) and
:meth:`PlantLink.write` (a valve command), as ros2_control's hardware interface. The
in-process link (:mod:`hil.loops.inprocess`) runs the truth plant directly (offline
runs); the CAN links (:mod:`hil.can.native`) put a bus between the same two calls, so
swapping the transport swaps nothing else. This module is only the seam's types: the
transports import it, and it imports nothing of theirs.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

from controller.types import Measurement, ValveCommand


class PlantTruth(NamedTuple):
    """What only an emulator knows: the true bristle state z and the true theta, and the
    arm's true angle, rate and acceleration and the spool position at the sample's time
    (NaN where the link does not know them), against which a rig's sensors and estimates
    are judged."""

    z_rad: float
    theta: tuple[float, ...]
    q_rad: float = math.nan
    dq_rad_s: float = math.nan
    ddq_rad_s2: float = math.nan
    spool_position_m: float = math.nan


class SensorSample(NamedTuple):
    """A measurement with the plant time it was taken at; ``truth`` where the link knows it.

    ``spool_position_m`` is the valve's spool position x_v where the valve reports it (a
    CiA 408 valve's spool actual value), NaN otherwise.
    """

    t_s: float
    measurement: Measurement
    truth: PlantTruth | None = None
    spool_position_m: float = math.nan


class PlantLink(Protocol):
    """What a control loop needs from the plant side."""

    def read(self) -> SensorSample:
        """The freshest valid sensor sample."""

    def write(self, command: ValveCommand) -> None:
        """Send a valve command (in lockstep, this also lets the plant advance one period)."""

    def close(self) -> None:
        """Release the link; safe to call twice."""
