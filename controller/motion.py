"""Motion a user asks for, beyond the paper's sine: hold, point-to-point moves, tables, sequences.

Every reference here keeps the contract of :class:`controller.trajectory.Reference`: q_d and
its first three derivatives at t (ARC's alpha_2_dot needs the third). Those that start from
wherever the arm is when the controller is activated are *anchored* there (:meth:`anchored`,
called by :func:`controller.trajectory.start_from` at the first step):

* :class:`Hold`: stay at the angle of activation.
* :class:`PointToPoint`: from the angle of activation to a target with the degree-7
  rest-to-rest profile s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7, whose first three
  derivatives are zero at both ends (C^3, the jerk bounded and continuous), its duration the
  shortest that keeps |dq| <= v_max, |ddq| <= a_max and |dddq| <= j_max; then it holds.
* :class:`PiecewisePolynomial`: a table's spline (degree 5, fitted from a CSV by
  :mod:`hil.loops.motion_files`) as plain-float polynomial pieces, on its own time axis.
* :class:`MotionSequence`: the above one after the other, each segment anchored where the
  previous one ends.

:func:`check_motion` checks a reference against what the arm and its valve can do before a
run: the workspace and the chamber volumes, the rate against the flow the valve passes at full
command and supply pressure, the acceleration against the torque the cylinder can make at the
load. A reference that cannot be followed is a :class:`~controller.errors.TrajectoryError`
naming the time and the limit.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from controller import kernels
from controller.errors import TrajectoryError
from controller.model import arm_geometry, full_opening_flow_m3_s
from controller.params import Scenario
from controller.trajectory import Reference, ReferenceSample, smoothstep7

_AT_REST = ReferenceSample(0.0, 0.0, 0.0, 0.0)


def _profile(tau: float) -> tuple[float, float, float, float]:
    """s(tau) and its first three derivatives (in tau) of the degree-7 rest-to-rest profile:
    one minus the bumpless start's :func:`~controller.trajectory.smoothstep7`."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    s0, s1, s2, s3 = smoothstep7(tau)
    return 1.0 - s0, -s1, -s2, -s3


#: Peaks of the profile's derivatives on [0, 1]: s' at tau = 1/2 (35/16); |s''| at
#: tau = (5 -+ sqrt 5) / 10, where the jerk is zero; |s'''| at tau = 1/2 (52.5). A test checks
#: them on a dense grid.
PROFILE_PEAK_VELOCITY = 35.0 / 16.0
PROFILE_PEAK_ACCELERATION = _profile((5.0 - math.sqrt(5.0)) / 10.0)[2]
PROFILE_PEAK_JERK = 52.5


@dataclass(frozen=True)
class MotionLimits:
    """Limits of a point-to-point move: |dq| <= v_max, |ddq| <= a_max, |dddq| <= j_max."""

    v_max_rad_s: float
    a_max_rad_s2: float
    j_max_rad_s3: float

    def __post_init__(self) -> None:
        for name in ("v_max_rad_s", "a_max_rad_s2", "j_max_rad_s3"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise TrajectoryError(f"move limit {name} must be a positive number, got {value!r}")

    def duration_s(self, distance_rad: float) -> float:
        """The shortest duration of the profile over ``distance_rad`` within the limits."""
        d = abs(distance_rad)
        if d == 0.0:
            return 0.0
        return max(PROFILE_PEAK_VELOCITY * d / self.v_max_rad_s,
                   math.sqrt(PROFILE_PEAK_ACCELERATION * d / self.a_max_rad_s2),
                   (PROFILE_PEAK_JERK * d / self.j_max_rad_s3) ** (1.0 / 3.0))


class Move:
    """The degree-7 profile from ``q0_rad`` at ``t0_s`` to ``q1_rad`` in ``duration_s``, then at rest."""

    def __init__(self, t0_s: float, q0_rad: float, q1_rad: float, duration_s: float):
        self.t0_s, self.q0_rad, self.q1_rad, self.duration_s = t0_s, q0_rad, q1_rad, duration_s
        self.end_s = t0_s + duration_s
        self._d = q1_rad - q0_rad

    def __call__(self, t: float) -> ReferenceSample:
        if t <= self.t0_s or self.duration_s == 0.0:
            return ReferenceSample(self.q0_rad if t <= self.t0_s else self.q1_rad, 0.0, 0.0, 0.0)
        T = self.duration_s
        s0, s1, s2, s3 = _profile((t - self.t0_s) / T)
        d = self._d
        return ReferenceSample(self.q0_rad + d * s0, d * s1 / T, d * s2 / (T * T), d * s3 / (T * T * T))


class Held:
    """At rest at ``q_rad`` (from any time on)."""

    def __init__(self, q_rad: float):
        self.q_rad = q_rad
        self._sample = ReferenceSample(q_rad, 0.0, 0.0, 0.0)

    def __call__(self, t: float) -> ReferenceSample:
        return self._sample


class Hold:
    """Hold the arm where it is when the controller is activated (``hil run --hold``)."""

    def __call__(self, t: float) -> ReferenceSample:      # before activation: nothing to hold
        return _AT_REST

    def anchored(self, t0_s: float, q0_rad: float) -> Reference:
        return Held(q0_rad)

    def duration_s(self, q0_rad: float) -> float:
        return 0.0


class PointToPoint:
    """Move from the angle of activation to ``target_rad`` within ``limits``, dwell, then hold
    (``hil run --move-to``); before activation it stands for a move from rest at 0."""

    def __init__(self, target_rad: float, limits: MotionLimits, dwell_s: float = 0.0):
        if not math.isfinite(target_rad):
            raise TrajectoryError(f"move target must be a finite angle, got {target_rad!r}")
        if not (math.isfinite(dwell_s) and dwell_s >= 0.0):
            raise TrajectoryError(f"dwell must be >= 0 s, got {dwell_s!r}")
        self.target_rad, self.limits, self.dwell_s = target_rad, limits, dwell_s

    def __call__(self, t: float) -> ReferenceSample:
        return self.anchored(0.0, 0.0)(t)

    def anchored(self, t0_s: float, q0_rad: float) -> Move:
        return Move(t0_s, q0_rad, self.target_rad, self.limits.duration_s(self.target_rad - q0_rad))

    def duration_s(self, q0_rad: float) -> float:
        """The move's length from ``q0_rad`` with its dwell."""
        return self.limits.duration_s(self.target_rad - q0_rad) + self.dwell_s


class PiecewisePolynomial:
    """q_d(t) from polynomial pieces: on [breaks[i], breaks[i+1]], sum_k c[i][k] (t - breaks[i])^(n-k)
    (highest power first, as scipy's PPoly), plain floats. Before the first break it is at rest
    at the start, after the last at rest at the end (a table's own time axis starts at 0)."""

    def __init__(self, breaks: tuple[float, ...], coefficients: tuple[tuple[float, ...], ...]):
        if len(breaks) < 2 or len(coefficients) != len(breaks) - 1:
            raise TrajectoryError("a piecewise polynomial needs n + 1 breaks for n pieces")
        if any(not b1 > b0 for b0, b1 in zip(breaks, breaks[1:])):
            raise TrajectoryError("the breaks of a piecewise polynomial must increase")
        self.breaks, self.coefficients = tuple(breaks), tuple(tuple(c) for c in coefficients)
        self._first = self._evaluate(0, 0.0)
        q_end = self._evaluate(len(self.coefficients) - 1, self.breaks[-1] - self.breaks[-2]).q
        self._last = ReferenceSample(q_end, 0.0, 0.0, 0.0)

    @property
    def start_s(self) -> float:
        return self.breaks[0]

    @property
    def end_s(self) -> float:
        return self.breaks[-1]

    def _evaluate(self, i: int, x: float) -> ReferenceSample:
        c = self.coefficients[i]
        return ReferenceSample(_horner_derivative(c, x, 0), _horner_derivative(c, x, 1),
                               _horner_derivative(c, x, 2), _horner_derivative(c, x, 3))

    def __call__(self, t: float) -> ReferenceSample:
        if t <= self.breaks[0]:
            return ReferenceSample(self._first.q, 0.0, 0.0, 0.0) if t < self.breaks[0] else self._first
        if t >= self.breaks[-1]:
            return self._last
        i = bisect.bisect_right(self.breaks, t) - 1
        return self._evaluate(i, t - self.breaks[i])


def _horner_derivative(c: tuple[float, ...], x: float, order: int) -> float:
    """The ``order``-th derivative at ``x`` of the polynomial with coefficients ``c`` (highest first)."""
    n = len(c) - 1
    value = 0.0
    for k, a in enumerate(c[: n + 1 - order]):
        p = n - k
        factor = 1.0
        for j in range(order):
            factor *= p - j
        value = value * x + a * factor
    return value


@dataclass(frozen=True)
class Segment:
    """One segment of a :class:`MotionSequence`: a move, a hold or a table (``reference``)."""

    kind: str                    # "move", "hold", "table" or "excite"
    reference: "PointToPoint | PiecewisePolynomial | MultiSine | None" = None
    hold_s: float = 0.0


class AnchoredSequence:
    """A :class:`MotionSequence` laid out from (t0, q0): segment k on [starts[k], starts[k+1])."""

    def __init__(self, pieces: list[tuple[float, float, Reference]]):
        self.pieces = pieces            # (start time, end time, reference in plant time)
        self.starts = [p[0] for p in pieces]
        self.end_s = pieces[-1][1]
        self._last = pieces[-1][2]

    def __call__(self, t: float) -> ReferenceSample:
        i = bisect.bisect_right(self.starts, t) - 1
        if i < 0:
            return self.pieces[0][2](t)
        return self.pieces[i][2](t)


class _Shifted:
    """``reference`` on its own time axis, started at plant time ``t0_s``."""

    def __init__(self, reference: Reference, t0_s: float):
        self.reference, self.t0_s = reference, t0_s

    def __call__(self, t: float) -> ReferenceSample:
        return self.reference(t - self.t0_s)


#: A table segment must start within this of where the sequence is (angle, rad; rate, rad/s;
#: acceleration, rad/s^2): q, dq and ddq continuous; dddq may step, as the paper's start does.
JOIN_TOLERANCE = (1e-6, 1e-5, 1e-3)


class MotionSequence:
    """Segments one after the other, each anchored where the previous one ends."""

    def __init__(self, segments: list[Segment], name: str = "sequence"):
        if not segments:
            raise TrajectoryError(f"{name}: a motion sequence needs at least one segment")
        self.segments, self.name = list(segments), name

    def __call__(self, t: float) -> ReferenceSample:
        return self.anchored(0.0, 0.0)(t)

    def anchored(self, t0_s: float, q0_rad: float) -> AnchoredSequence:
        """The sequence from ``q0_rad`` at ``t0_s``.

        Raises:
            TrajectoryError: a table segment does not start where the sequence is (angle, rate
                and acceleration within :data:`JOIN_TOLERANCE`).
        """
        pieces: list[tuple[float, float, Reference]] = []
        t, q = t0_s, q0_rad
        state = ReferenceSample(q0_rad, 0.0, 0.0, 0.0)
        for k, seg in enumerate(self.segments):
            if seg.kind == "move":
                move = seg.reference.anchored(t, q)
                end = move.end_s + seg.reference.dwell_s
                pieces.append((t, end, move))
            elif seg.kind == "hold":
                end = t + seg.hold_s
                pieces.append((t, end, Held(q)))
            elif seg.kind == "excite":
                excitation = seg.reference.anchored(t, q)
                end = t + excitation.duration_s
                pieces.append((t, end, excitation))
            else:
                table = seg.reference
                shifted = _Shifted(table, t - table.start_s)
                first = table(table.start_s)
                for name, now, then, tol in zip(("angle", "rate", "acceleration"),
                                               (state.q, state.dq, state.ddq),
                                               (first.q, first.dq, first.ddq), JOIN_TOLERANCE):
                    if abs(now - then) > tol:
                        raise TrajectoryError(
                            f"{self.name}: segment {k + 1} (table) starts at {name} {then:.6g} but the "
                            f"sequence is at {now:.6g} there (t = {t:.3f} s); put a move before it")
                end = t + table.end_s - table.start_s
                pieces.append((t, end, shifted))
            state = pieces[-1][2](end)
            t, q = end, state.q
        return AnchoredSequence(pieces)

    def duration_s(self, q0_rad: float) -> float:
        return self.anchored(0.0, q0_rad).end_s


# ------------------------------------------------------------------------------ feasibility


class ArmLimits:
    """What the arm and its valve can do at an angle (from the scenario's design model)."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        v, sup, cyl, arm = scenario.valve, scenario.supply, scenario.cylinder, scenario.arm
        self._rod_speed = full_opening_flow_m3_s(v, sup) / max(cyl.area1_m2, cyl.area2_m2)
        self._force_up = sup.supply_pressure_pa * cyl.area1_m2 - sup.return_pressure_pa * cyl.area2_m2
        self._force_down = sup.return_pressure_pa * cyl.area1_m2 - sup.supply_pressure_pa * cyl.area2_m2
        self._mgl = arm.mass_kg * arm.gravity_m_s2 * arm.l4_m

    def rate_limit_rad_s(self, q_rad: float, lever: float | None = None) -> float:
        """|dq| at full command and the whole supply drop through one orifice: k_q (k_i u_max +
        |eps|) sqrt(Ps - Pr) / (max(A1, A2) dx_p/dq). An upper bound: no valve does better.
        ``lever`` is dx_p/dq at ``q_rad`` if the caller has it."""
        if lever is None:
            lever = arm_geometry(q_rad, self.scenario.arm, self.scenario.cylinder)[0]
        return self._rod_speed / max(abs(lever), 1e-12)

    def acceleration_range_rad_s2(self, q_rad: float, lever: float | None = None) -> tuple[float, float]:
        """(lowest, highest) ddq the cylinder can give at ``q_rad`` with the load (eq. 5, no
        friction): the torque with P1 = Ps, P2 = Pr up and P1 = Pr, P2 = Ps down, less gravity."""
        arm = self.scenario.arm
        if lever is None:
            lever = arm_geometry(q_rad, arm, self.scenario.cylinder)[0]
        gravity = self._mgl * math.cos(q_rad + arm.beta0_rad)
        a = (lever * self._force_down - gravity) / arm.inertia_kg_m2
        b = (lever * self._force_up - gravity) / arm.inertia_kg_m2
        return (a, b) if a <= b else (b, a)


#: Samples per second of a reference in :func:`check_motion` (at least 2001 in all).
CHECK_RATE_HZ = 100.0


def check_motion(reference: Reference, t0_s: float, duration_s: float, scenario: Scenario,
                 what: str = "trajectory") -> None:
    """Raise unless ``reference`` can be followed over [t0, t0 + duration]: inside the workspace
    with positive chamber volumes, |dq| within :meth:`ArmLimits.rate_limit_rad_s`, ddq within
    :meth:`ArmLimits.acceleration_range_rad_s2`.

    Raises:
        TrajectoryError: naming the first time a limit is crossed, the value and the limit.
    """
    arm, cyl = scenario.arm, scenario.cylinder
    limits = ArmLimits(scenario)
    n = max(2001, int(duration_s * CHECK_RATE_HZ) + 1)
    first = 0
    R = kernels.reference_parameters(reference)
    if R[kernels.R_KIND] != kernels.R_PYTHON:
        # the paper's sine (blended or not): every sample checked by the compiled loop, the
        # first it refuses (if any) again below for the message
        P = kernels.new_array(kernels.A_COUNT, 0.0)
        P[kernels.A_Q0], P[kernels.A_L13] = arm.q0_rad, arm.l1_m * arm.l3_m
        P[kernels.A_LSQ], P[kernels.A_L2] = arm.l1_m ** 2 + arm.l3_m ** 2, arm.l2_m
        P[kernels.A_V01], P[kernels.A_A1] = cyl.v01_m3, cyl.area1_m2
        P[kernels.A_V02], P[kernels.A_A2] = cyl.v02_m3, cyl.area2_m2
        first = kernels.motion_first_violation(
            R, float(t0_s), float(duration_s), n, arm.q_min_rad, arm.q_max_rad, P, limits._rod_speed,
            limits._force_down, limits._force_up, limits._mgl, arm.beta0_rad, arm.inertia_kg_m2)
        if first < 0:
            return
    for i in range(first, n):
        t = t0_s + duration_s * i / (n - 1)
        ref = reference(t)
        q = ref.q
        if not math.isfinite(ref.q + ref.dq + ref.ddq + ref.dddq):
            raise TrajectoryError(f"{what}: not finite at t = {t:.3f} s: {ref}")
        if not arm.q_min_rad <= q <= arm.q_max_rad:
            raise TrajectoryError(
                f"{what}: at t = {t:.3f} s q_d = {math.degrees(q):.3f} deg is outside the workspace "
                f"{math.degrees(arm.q_min_rad):.3f} .. {math.degrees(arm.q_max_rad):.3f} deg")
        lever, _slope, v1, v2 = arm_geometry(q, arm, cyl)
        if v1 <= 0.0 or v2 <= 0.0:
            raise TrajectoryError(f"{what}: at t = {t:.3f} s (q_d = {math.degrees(q):.3f} deg) a "
                                  f"chamber volume is not positive: the cylinder is out of stroke")
        rate = limits.rate_limit_rad_s(q, lever)
        if abs(ref.dq) > rate:
            raise TrajectoryError(
                f"{what}: at t = {t:.3f} s |dq_d| = {math.degrees(abs(ref.dq)):.3f} deg/s exceeds "
                f"{math.degrees(rate):.3f} deg/s, what the valve passes at full command and supply "
                f"pressure there")
        lo, hi = limits.acceleration_range_rad_s2(q, lever)
        if not lo <= ref.ddq <= hi:
            raise TrajectoryError(
                f"{what}: at t = {t:.3f} s ddq_d = {math.degrees(ref.ddq):.3f} deg/s^2 is outside "
                f"{math.degrees(lo):.3f} .. {math.degrees(hi):.3f} deg/s^2, what the cylinder's "
                f"torque gives with this load there")


def move_limits_for(scenario: Scenario, v_max_rad_s: float | None = None,
                    a_max_rad_s2: float | None = None, j_max_rad_s3: float | None = None,
                    share: float = 0.5) -> MotionLimits:
    """Limits of a move: those given, the others ``share`` of what the arm can do (the lowest
    rate limit and the smallest magnitude of the acceleration range over the workspace), the
    jerk 10 times the acceleration per second."""
    limits = ArmLimits(scenario)
    arm = scenario.arm
    qs = [arm.q_min_rad + (arm.q_max_rad - arm.q_min_rad) * i / 64 for i in range(65)]
    v = v_max_rad_s if v_max_rad_s is not None else share * min(limits.rate_limit_rad_s(q) for q in qs)
    a_cap = min(min(-lo, hi) for lo, hi in (limits.acceleration_range_rad_s2(q) for q in qs))
    a = a_max_rad_s2 if a_max_rad_s2 is not None else share * a_cap
    j = j_max_rad_s3 if j_max_rad_s3 is not None else 10.0 * a
    return MotionLimits(v, a, j)


# ------------------------------------------------------------------------------ excitation


class MultiSine:
    """An excitation for identification (``hil excite``): q_d = q_c + r(t) sum_k a_k sin(w_k t +
    phi_k), faded in and out over ``fade_s`` by the degree-7 profile r (so q_d stays C^3 and
    starts and ends at rest at q_c), anchored where the arm is at activation."""

    def __init__(self, amplitudes_rad: tuple[float, ...], omegas_rad_s: tuple[float, ...],
                 phases_rad: tuple[float, ...], duration_s: float, fade_s: float,
                 center_rad: float | None = None):
        if not (len(amplitudes_rad) == len(omegas_rad_s) == len(phases_rad) >= 1):
            raise TrajectoryError("a multi-sine needs as many amplitudes, frequencies and phases")
        if not 0.0 < 2.0 * fade_s <= duration_s:
            raise TrajectoryError(f"a multi-sine's fades (2 x {fade_s:g} s) must fit in its "
                                  f"{duration_s:g} s")
        self.terms = tuple(zip(amplitudes_rad, omegas_rad_s, phases_rad))
        self.duration_s, self.fade_s, self.center_rad = duration_s, fade_s, center_rad
        self.t0_s = 0.0
        self._offset = sum(a * math.sin(p) for a, _w, p in self.terms)

    def anchored(self, t0_s: float, q0_rad: float) -> "MultiSine":
        out = MultiSine(*zip(*self.terms), self.duration_s, self.fade_s,
                        q0_rad if self.center_rad is None else self.center_rad)
        out.t0_s = t0_s
        return out

    def __call__(self, t: float) -> ReferenceSample:
        c = self.center_rad or 0.0
        tau = t - self.t0_s
        if tau <= 0.0 or tau >= self.duration_s:
            return ReferenceSample(c, 0.0, 0.0, 0.0)
        # the sum, less its value at t0 so that q_d starts exactly at the centre
        s0 = s1 = s2 = s3 = 0.0
        for a, w, p in self.terms:
            sn, cs = math.sin(w * tau + p), math.cos(w * tau + p)
            s0 += a * sn
            s1 += a * w * cs
            s2 -= a * w * w * sn
            s3 -= a * w * w * w * cs
        s0 -= self._offset
        # the fade: r rises over the first fade_s and falls over the last (Leibniz's rule)
        f = self.fade_s
        if tau < f:
            r0, r1, r2, r3 = _profile(tau / f)
        elif tau > self.duration_s - f:
            r0, r1, r2, r3 = _profile((self.duration_s - tau) / f)
            r1, r3 = -r1, -r3
        else:
            r0, r1, r2, r3 = 1.0, 0.0, 0.0, 0.0
        r1, r2, r3 = r1 / f, r2 / (f * f), r3 / (f * f * f)
        return ReferenceSample(c + r0 * s0, r1 * s0 + r0 * s1,
                               r2 * s0 + 2.0 * r1 * s1 + r0 * s2,
                               r3 * s0 + 3.0 * r2 * s1 + 3.0 * r1 * s2 + r0 * s3)


#: Frequencies of the excitation [Hz]: slow sweeps for gravity and friction, faster ones for
#: inertia and the pressure dynamics.
EXCITATION_HZ = (0.05, 0.13, 0.31, 0.7, 1.3)


#: The law an excitation runs with unless told otherwise (``hil excite``, ``hil run --excite``).
#: On an arm 20-50 % away from its scenario, the rig scenario's ARCBF limit-cycled at 27 Hz
#: through the excitation (8 V RMS of command, saturated 42-67 % of the time on three draws);
#: its PID, tuned with margins and no model, tracked within 0.1 deg and never saturated.
EXCITATION_CONTROLLER = "PID"


def excitation_for(scenario: Scenario, duration_s: float = 40.0, share: float = 0.35) -> MotionSequence:
    """``hil excite``'s motion: a move to the middle of the workspace, then a multi-sine about it
    that excites every parameter ``hil identify`` fits, within ``share`` of the valve's rate
    and the cylinder's acceleration: equal rate amplitude per frequency, Schroeder phases."""
    limits = move_limits_for(scenario, share=share)
    arm = scenario.arm
    c = 0.5 * (arm.q_min_rad + arm.q_max_rad)
    room = 0.8 * min(c - arm.q_min_rad, arm.q_max_rad - c)
    n = len(EXCITATION_HZ)
    omegas = tuple(2.0 * math.pi * f for f in EXCITATION_HZ)
    v = limits.v_max_rad_s / n            # each term the same rate amplitude: the sum's peak <= n v
    amplitudes = [v / w for w in omegas]
    scale = min(1.0, room / sum(amplitudes),
                limits.a_max_rad_s2 / sum(a * w * w for a, w in zip(amplitudes, omegas)))
    amplitudes = tuple(a * scale for a in amplitudes)
    phases = tuple(-math.pi * k * (k - 1) / n for k in range(1, n + 1))
    sine = MultiSine(amplitudes, omegas, phases, duration_s, min(2.0, duration_s / 4))
    return MotionSequence([Segment("move", PointToPoint(c, limits, dwell_s=1.0)),
                           Segment("excite", sine)], name="excitation")
