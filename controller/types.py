"""Values that cross the controller's boundary: what it measures and what it commands."""

from __future__ import annotations

import math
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
        x_v_m: the valve's spool position x_v where the valve reports it (CiA 408 0x6301
            spool actual value, the native ValveSpool frame); NaN where it does not. The
            paper's laws do not read it; the valve-aware law ([arc.valve]) corrects its spool
            observer with it.
    """

    q_rad: float
    dq_rad_s: float
    ddq_rad_s2: float
    p1_pa: float
    p2_pa: float
    ps_pa: float
    x_v_m: float = math.nan


class ValveCommand(NamedTuple):
    """A valve command: input voltage u and whether it was clipped to the valve range."""

    u_v: float
    saturated: bool = False
