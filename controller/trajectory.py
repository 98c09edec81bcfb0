"""Reference trajectories x_1d(t) with the derivatives the backstepping design needs.

Assumption 1 asks for x_1d in C^3; the paper's cases are
q_d(t) = A (1 - cos(omega t)) (1 - exp(-lambda t)) (Section 4).

Bumpless start (:func:`start_from`, :class:`BlendedStart`): a controller activated while
the arm is away from q_d(t0) tracks a reference that starts at the measured angle and
blends into the trajectory over ``blend_s`` with a degree-7 smoothstep, so the reference
stays C^3 and its first three derivatives are continuous at both ends of the blend.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

from controller import kernels
from controller.errors import TrajectoryError
from controller.model import chamber_volumes_m3
from controller.params import ArmParams, CylinderParams, TrajectoryParams


class ReferenceSample(NamedTuple):
    """x_1d and its first three time derivatives at one instant (rad, rad/s, rad/s^2, rad/s^3)."""

    q: float
    dq: float
    ddq: float
    dddq: float


class Reference(Protocol):
    """What a controller tracks: x_1d and its derivatives at time t (s)."""

    def __call__(self, t: float) -> ReferenceSample: ...


class PaperTrajectory:
    """q_d(t) = A (1 - cos(omega t)) (1 - exp(-lambda t)), zero for t < 0."""

    def __init__(self, params: TrajectoryParams):
        self.params = params
        self._a = params.amplitude_rad
        self._w = params.omega_rad_s
        self._lam = params.ramp_rate_per_s

    def __call__(self, t: float) -> ReferenceSample:
        """The reference and its derivatives at time ``t`` (s) (compiled:
        :func:`controller.kernels.paper_sample`, which the laws' kernels also evaluate)."""
        return ReferenceSample(*_paper_sample(float(t), self._a, self._w, self._lam, 3.0))

    def bounds_rad(self, duration_s: float, samples: int = 2001) -> tuple[float, float]:
        """(min, max) of q_d over [0, duration_s], sampled."""
        values = [self(duration_s * i / (samples - 1)).q for i in range(samples)]
        return min(values), max(values)


def check_in_workspace(trajectory: PaperTrajectory, duration_s: float, arm: ArmParams,
                       cyl: CylinderParams) -> None:
    """Raise TrajectoryError unless q_d stays in [q_min, q_max] with positive chamber volumes.

    Raises:
        TrajectoryError: naming the bound that is crossed and the angle in degrees.
    """
    lo, hi = trajectory.bounds_rad(duration_s)
    if lo < arm.q_min_rad or hi > arm.q_max_rad:
        raise TrajectoryError(
            f"trajectory spans {math.degrees(lo):.3f} .. {math.degrees(hi):.3f} deg, outside the "
            f"workspace {math.degrees(arm.q_min_rad):.3f} .. {math.degrees(arm.q_max_rad):.3f} deg")
    for q in (lo, hi):
        v1, v2 = chamber_volumes_m3(q, arm, cyl)
        if v1 <= 0.0 or v2 <= 0.0:
            raise TrajectoryError(
                f"at q = {math.degrees(q):.3f} deg a chamber volume is not positive "
                f"(V1 = {v1:.3e} m^3, V2 = {v2:.3e} m^3): the cylinder is out of stroke")


def smoothstep7(tau: float) -> tuple[float, float, float, float]:
    """s(tau) = 1 - (35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7) on [0, 1] and its first three
    derivatives in tau: s(0) = 1, s(1) = 0, and the three derivatives are zero at both ends
    (compiled: :func:`controller.kernels.smoothstep7`)."""
    return _smoothstep7(float(tau))


_smoothstep7 = kernels.smoothstep7
_paper_sample = kernels.paper_sample
_blend = kernels.blend
kernels.warm_references()                 # compiled or loaded at import, never inside a loop


class BlendedStart:
    """``reference`` shifted by ``offset_rad`` at ``t0_s``, the shift blended to zero over
    ``blend_s``: x_r(t) = x_d(t) + offset s((t - t0) / blend_s), s of :func:`smoothstep7`.

    The shift and its derivatives (offset s^(k) / blend_s^k) vanish with s, so x_r is C^3
    and equals x_d from t0 + blend_s on; it lies between x_d(t) and x_d(t) + offset.
    """

    def __init__(self, reference: Reference, offset_rad: float, t0_s: float, blend_s: float):
        if not blend_s > 0.0:
            raise ValueError("blend_s must be > 0")
        self.reference, self.offset_rad = reference, offset_rad
        self.t0_s, self.blend_s = t0_s, blend_s

    def __call__(self, t: float) -> ReferenceSample:
        ref = self.reference(t)
        return ReferenceSample(*_blend(float(t), float(ref.q), float(ref.dq), float(ref.ddq),
                                       float(ref.dddq), self.offset_rad, self.t0_s, self.blend_s))


def start_from(reference: Reference, t0_s: float, q_rad: float, blend_s: float) -> Reference:
    """The reference a controller activated at ``t0_s`` with the arm at ``q_rad`` tracks.

    A reference that starts wherever the arm is (it has ``anchored(t0_s, q_rad)``: hold,
    move-to, a motion sequence, :mod:`controller.motion`) is anchored there. Otherwise:
    ``reference`` itself when the arm is on it (or ``blend_s`` is 0), else a
    :class:`BlendedStart` from the measured angle (bumpless start)."""
    anchored = getattr(reference, "anchored", None)
    if anchored is not None:
        return anchored(t0_s, q_rad)
    offset = q_rad - reference(t0_s).q
    if blend_s <= 0.0 or offset == 0.0 or not math.isfinite(offset):
        return reference
    return BlendedStart(reference, offset, t0_s, blend_s)
