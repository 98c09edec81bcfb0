"""Motion beyond the paper's sine: the profile, moves, holds, tables, sequences, and the limits check."""

from __future__ import annotations

import math

import pytest

from controller.errors import TrajectoryError
from controller.motion import (
    PROFILE_PEAK_ACCELERATION,
    PROFILE_PEAK_JERK,
    PROFILE_PEAK_VELOCITY,
    ArmLimits,
    Hold,
    MotionLimits,
    MotionSequence,
    PiecewisePolynomial,
    PointToPoint,
    Segment,
    _profile,
    check_motion,
    move_limits_for,
)
from controller.trajectory import PaperTrajectory, start_from


def _assert_derivatives_consistent(reference, times, h=1e-5, rel=2e-3, abs_=1e-9):
    """Each derivative against a central difference of the one below it."""
    for t in times:
        lo, hi = reference(t - h), reference(t + h)
        mid = reference(t)
        for name, lower, value in (("dq", "q", mid.dq), ("ddq", "dq", mid.ddq), ("dddq", "ddq", mid.dddq)):
            fd = (getattr(hi, lower) - getattr(lo, lower)) / (2 * h)
            assert value == pytest.approx(fd, rel=rel, abs=abs_), (name, t)


def test_the_profile_peaks_are_the_constants():
    n = 200_001
    samples = [_profile(i / (n - 1)) for i in range(n)]
    assert max(abs(s[1]) for s in samples) == pytest.approx(PROFILE_PEAK_VELOCITY, rel=1e-9)
    assert max(abs(s[2]) for s in samples) == pytest.approx(PROFILE_PEAK_ACCELERATION, rel=1e-9)
    assert max(abs(s[3]) for s in samples) == pytest.approx(PROFILE_PEAK_JERK, rel=1e-9)
    assert _profile(0.0) == (0.0, 0.0, 0.0, 0.0) and _profile(1.0) == (1.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("limits", [MotionLimits(0.05, 1.0, 10.0), MotionLimits(1.0, 0.02, 10.0),
                                    MotionLimits(1.0, 1.0, 0.01)])
def test_a_move_keeps_its_limits_and_meets_the_binding_one(limits):
    move = PointToPoint(0.3, limits).anchored(1.0, 0.1)
    T = move.duration_s
    samples = [move(1.0 + T * i / 4000) for i in range(4001)]
    peaks = (max(abs(s.dq) for s in samples), max(abs(s.ddq) for s in samples),
             max(abs(s.dddq) for s in samples))
    bounds = (limits.v_max_rad_s, limits.a_max_rad_s2, limits.j_max_rad_s3)
    assert all(p <= b * (1 + 1e-6) for p, b in zip(peaks, bounds))
    assert max(p / b for p, b in zip(peaks, bounds)) == pytest.approx(1.0, rel=1e-3)
    assert move(0.5).q == 0.1 and move(1.0 + T + 3.0) == (0.3, 0.0, 0.0, 0.0)
    _assert_derivatives_consistent(move, [1.0 + T * f for f in (0.05, 0.3, 0.5, 0.77, 0.95)])


def test_hold_stays_where_it_is_anchored():
    held = start_from(Hold(), 2.0, 0.123, 0.5)
    assert held(2.0) == held(50.0) == (0.123, 0.0, 0.0, 0.0)


def test_start_from_anchors_a_move_at_the_measured_angle():
    move = start_from(PointToPoint(0.2, MotionLimits(0.1, 1.0, 10.0)), 3.0, -0.05, 0.5)
    assert move(3.0).q == -0.05 and move(100.0).q == 0.2


def test_piecewise_polynomial_derivatives_and_ends():
    # two cubic pieces of q = t^3 on [0, 1], [1, 2] (highest power first, local coordinates)
    pp = PiecewisePolynomial((0.0, 1.0, 2.0), ((1.0, 0.0, 0.0, 0.0), (1.0, 3.0, 3.0, 1.0)))
    for t in (0.3, 1.0, 1.7):
        s = pp(t)
        assert (s.q, s.dq, s.ddq, s.dddq) == pytest.approx((t ** 3, 3 * t * t, 6 * t, 6.0))
    assert pp(5.0) == (8.0, 0.0, 0.0, 0.0) and pp(-1.0).q == 0.0
    _assert_derivatives_consistent(pp, (0.4, 1.3, 1.9))
    with pytest.raises(TrajectoryError):
        PiecewisePolynomial((0.0, 0.0), ((1.0,),))


def _limits():
    return MotionLimits(0.05, 0.5, 5.0)


def test_a_sequence_chains_its_segments_where_each_ends():
    table = PiecewisePolynomial((0.0, 2.0), ((0.0, 0.0, 0.0, 0.0, 0.0, 0.2),))   # at rest at 0.2
    seq = MotionSequence([Segment("move", PointToPoint(0.2, _limits(), dwell_s=0.5)),
                          Segment("hold", hold_s=1.0), Segment("table", table),
                          Segment("move", PointToPoint(0.0, _limits()))])
    run = seq.anchored(1.0, 0.0)
    first = PointToPoint(0.2, _limits()).anchored(1.0, 0.0).duration_s
    assert run(1.0).q == 0.0 and run(1.0 + first).q == pytest.approx(0.2)
    assert run(1.0 + first + 0.5 + 0.9).q == pytest.approx(0.2)            # holding
    assert run(run.end_s + 1.0).q == pytest.approx(0.0)
    times = [1.0 + run.end_s * f for f in (0.1, 0.3, 0.6, 0.9)]
    _assert_derivatives_consistent(run, times)


def test_a_table_that_does_not_start_where_the_sequence_is_is_refused():
    table = PiecewisePolynomial((0.0, 2.0), ((0.0, 0.0, 0.0, 0.0, 0.0, 0.3),))
    seq = MotionSequence([Segment("move", PointToPoint(0.2, _limits())), Segment("table", table)])
    with pytest.raises(TrajectoryError, match="segment 2 \\(table\\) starts at angle 0.3"):
        seq.anchored(0.0, 0.0)


def test_the_check_refuses_a_move_the_valve_cannot_follow(paper):
    rate = min(ArmLimits(paper).rate_limit_rad_s(q) for q in (0.0, 0.5, 1.0))
    fast = PointToPoint(0.5, MotionLimits(3.0 * rate, 50.0, 500.0)).anchored(0.0, 0.0)
    with pytest.raises(TrajectoryError, match="exceeds .* what the valve passes at full command"):
        check_motion(fast, 0.0, fast.duration_s, paper, "move")
    slow = PointToPoint(0.5, move_limits_for(paper)).anchored(0.0, 0.0)
    check_motion(slow, 0.0, slow.duration_s, paper, "move")        # within: no error


def test_the_check_refuses_an_acceleration_the_cylinder_cannot_give(paper):
    lo, hi = ArmLimits(paper).acceleration_range_rad_s2(0.0)
    jolt = PointToPoint(0.001, MotionLimits(1e3, 10.0 * hi, 1e6)).anchored(0.0, 0.0)
    with pytest.raises(TrajectoryError, match="what the cylinder's torque gives"):
        check_motion(jolt, 0.0, jolt.duration_s, paper, "move")


def test_the_check_names_the_time_a_trajectory_leaves_the_workspace(paper):
    too_far = PaperTrajectory(type(paper.cases[0].trajectory)(amplitude_rad=0.7, omega_rad_s=0.15,
                                                              ramp_rate_per_s=0.1))
    with pytest.raises(TrajectoryError, match=r"at t = \d+\.\d+ s q_d = .* outside the workspace"):
        check_motion(too_far, 0.0, 30.0, paper, "case")


def test_the_paper_cases_pass_the_check(paper):
    for case in paper.cases:
        check_motion(PaperTrajectory(case.trajectory), 0.0, case.duration_s, paper, case.name)


def test_bad_limits_are_refused():
    with pytest.raises(TrajectoryError, match="v_max_rad_s"):
        MotionLimits(0.0, 1.0, 1.0)
    with pytest.raises(TrajectoryError, match="finite angle"):
        PointToPoint(math.nan, _limits())


def test_the_compiled_check_of_the_papers_sine_refuses_what_the_python_check_refuses(paper, monkeypatch):
    """check_motion's compiled samples (the paper's sine, blended or not) against its Python loop:
    the same first refusal, the same message, or none."""
    import random

    import numpy as np

    from controller import kernels
    from controller.errors import TrajectoryError
    from controller.motion import check_motion
    from controller.params import TrajectoryParams
    from controller.trajectory import PaperTrajectory, start_from

    def outcome(ref, duration):
        try:
            check_motion(ref, 0.0, duration, paper)
        except TrajectoryError as exc:
            return str(exc)
        return None

    rng = random.Random(5)
    compiled, python = [], []
    for i in range(40):
        tp = TrajectoryParams(amplitude_rad=rng.uniform(0.0, 0.6 if i % 2 else 0.05),
                              omega_rad_s=rng.uniform(0.1, 20.0), ramp_rate_per_s=rng.uniform(0.01, 3.0))
        ref = PaperTrajectory(tp)
        if i % 3 == 0:
            ref = start_from(ref, 0.0, rng.uniform(-0.05, 0.2), 1.0)
        duration = rng.uniform(0.5, 25.0)
        compiled.append(outcome(ref, duration))
        with monkeypatch.context() as m:
            m.setattr(kernels, "reference_parameters", lambda r: np.zeros(kernels.R_COUNT))
            python.append(outcome(ref, duration))
    assert compiled == python
    assert any(c is None for c in compiled) and any(c is not None for c in compiled)
