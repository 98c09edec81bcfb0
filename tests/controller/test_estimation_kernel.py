"""The compiled Kalman filter and ESO (controller.kernels.estimator_update behind
controller.estimation.KalmanEstimator, LinearEso) against the readable ones of
tests/controller/reference_estimation.py: the same Measurement, the same signals and the same
errors, bit for bit, over the methods, the acceleration models, the pressure observer on its
spool model or on the reported spool, NaN channels, repeated and skipped instants."""

from __future__ import annotations

import dataclasses
import math
import random

import pytest

from controller.errors import MeasurementError
from controller.estimation import KalmanEstimator, LinearEso
from controller.registry import make_controller
from controller.trajectory import PaperTrajectory
from controller.types import Measurement
from tests.controller.reference_estimation import ReferenceEso, ReferenceKalman

PAIRS = {"kalman": (KalmanEstimator, ReferenceKalman), "eso": (LinearEso, ReferenceEso)}


def _pair(rig, method: str, model: str, observer_hz: float, ddq_from: str = "estimator", law=None):
    params = dataclasses.replace(rig.estimation, method=method, acceleration_model=model,
                                 pressure_observer_hz=observer_hz, ddq_from=ddq_from)
    compiled, reference = PAIRS[method]
    a, b = compiled(rig, params), reference(rig, params)
    if law is not None:
        assert a.use_estimates_of(law) == b.use_estimates_of(law)
    return a, b


def _samples(rig, seed: int, n: int = 400, spool_reported: bool = False):
    """(t, raw, u_prev): an arm swinging, 20-bit counts, noisy pressures; NaN rate and
    acceleration (a rig), now and then a measured rate, a repeated and a skipped instant."""
    rng = random.Random(seed)
    period = rig.timing.control_period_s
    count = 2.0 * math.pi / 2 ** 20
    t = 0.0
    for k in range(n):
        if k not in (50, 51):
            t += period * (3 if k == 120 else 1)
        q = round((0.02 * math.sin(3.0 * t) + 1e-5 * rng.random()) / count) * count
        p1 = 9.0e6 + 2.0e5 * math.sin(5.0 * t) + rng.gauss(0.0, 6.7e3)
        p2 = 3.0e6 + rng.gauss(0.0, 6.7e3)
        dq = 0.06 * math.cos(3.0 * t) if k % 97 == 5 else math.nan
        x_v = 1e-5 * math.sin(7.0 * t) if spool_reported and k % 13 else math.nan
        yield t, Measurement(q, dq, math.nan, p1, p2, math.nan if k % 2 else 21.0e6, x_v), rng.uniform(-3, 3)


def _run(a, b, samples, law=None, rng=None) -> int:
    n = 0
    for t, raw, u in samples:
        if law is not None:                                    # the law's estimates move
            law.theta_hat = [v * (1.0 + 0.01 * rng.uniform(-1, 1)) for v in law.theta_hat]
            law.z_hat = [rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3)]
        ma, mb = a.update(t, raw, u), b.update(t, raw, u)
        assert tuple(ma) == tuple(mb) or all(x == y or (x != x and y != y) for x, y in zip(ma, mb)), n
        sa, sb = a.signals, b.signals
        assert all(x == y or (x != x and y != y) for x, y in zip(sa, sb)), n
        n += 1
    return n


@pytest.mark.parametrize("method", ["kalman", "eso"])
@pytest.mark.parametrize("model", ["none", "nominal"])
@pytest.mark.parametrize("observer_hz", [0.0, 17.8])
def test_the_compiled_estimator_is_the_readable_one_bit_for_bit(rig, method, model, observer_hz):
    a, b = _pair(rig, method, model, observer_hz)
    assert _run(a, b, _samples(rig, 1)) == 400
    a.reset()
    b.reset()
    assert _run(a, b, _samples(rig, 2, 100, spool_reported=True)) == 100


@pytest.mark.parametrize("ddq_from", ["estimator", "model"])
def test_the_adaptive_model_takes_the_laws_estimates_as_the_readable_one(rig, ddq_from):
    law = make_controller("ARCBF", dataclasses.replace(rig, estimation=dataclasses.replace(
        rig.estimation, method="none")), PaperTrajectory(rig.case("case1").trajectory))
    a, b = _pair(rig, "kalman", "adaptive", 17.8, ddq_from, law=law)
    assert _run(a, b, _samples(rig, 3, 200), law=law, rng=random.Random(4)) == 200


def test_the_static_valve_and_the_pid_without_estimates(rig):
    """[arc.valve] static: the observer runs on k_i u; a PID gives no theta_hat."""
    static = dataclasses.replace(rig, arc=dataclasses.replace(
        rig.arc, valve=dataclasses.replace(rig.arc.valve, model="static")))
    pid = make_controller("PID", static, PaperTrajectory(rig.case("case1").trajectory))
    a, b = _pair(static, "kalman", "adaptive", 17.8, law=pid)
    assert _run(a, b, _samples(static, 5, 150)) == 150


BAD = [
    ("q not finite", lambda m: m._replace(q_rad=math.nan)),
    ("P1 not finite", lambda m: m._replace(p1_pa=math.inf)),
    ("P2 out of range", lambda m: m._replace(p2_pa=-2.0e7)),
    ("a jump", lambda m: m._replace(q_rad=m.q_rad + 0.5)),
]


@pytest.mark.parametrize("what,bad", BAD, ids=[b[0] for b in BAD])
def test_bad_samples_give_the_same_error(rig, what, bad):
    a, b = _pair(rig, "kalman", "nominal", 17.8)
    samples = list(_samples(rig, 6, 20))
    _run(a, b, samples[:10])
    t, raw, u = samples[10]
    messages = []
    for est in (a, b):
        with pytest.raises(MeasurementError) as err:
            est.update(t, bad(raw), u)
        messages.append(str(err.value))
    assert messages[0] == messages[1]


def test_time_backwards_and_a_first_time_not_finite_give_the_same_error(rig):
    a, b = _pair(rig, "kalman", "nominal", 0.0)
    raw = next(iter(_samples(rig, 7, 1)))[1]
    for t in (math.nan, math.inf):
        messages = []
        for est in (a, b):
            with pytest.raises(MeasurementError) as err:
                est.update(t, raw)
            messages.append(str(err.value))
        assert messages[0] == messages[1]
    a.update(1.0, raw), b.update(1.0, raw)
    messages = []
    for est in (a, b):
        with pytest.raises(MeasurementError) as err:
            est.update(0.5, raw)
        messages.append(str(err.value))
    assert messages[0] == messages[1]
