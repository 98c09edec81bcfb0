"""Values that cross the controller's boundary: what it measures and what it commands."""

from __future__ import annotations

from typing import NamedTuple


class Measurement(NamedTuple):
    """One sample of the arm's sensors, SI units.

    Attributes:
        q_rad: arm angle q = x1.
        dq_rad_s: arm angular rate x2.
        ddq_rad_s2: arm angular acceleration (the paper assumes it is measured).
        p1_pa: forward (cap-side) chamber pressure P1 = x3.
        p2_pa: return (rod-side) chamber pressure P2 = x4.
        ps_pa: supply pressure.
    """

    q_rad: float
    dq_rad_s: float
    ddq_rad_s2: float
    p1_pa: float
    p2_pa: float
    ps_pa: float


class ValveCommand(NamedTuple):
    """A valve command: input voltage u and whether it was clipped to the valve range."""

    u_v: float
    saturated: bool = False
