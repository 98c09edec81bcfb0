"""The pulse program: its plan, and the envelope it keeps to."""

from __future__ import annotations

import math

import pytest

from controller.errors import ConfigError
from controller.types import Measurement
from hil.commissioning.program import PulsePlan, PulseProgram
from plant_emulator.faults import fault, schedule
from tests.hil.commissioning.helpers import pulse_offline


def _m(q: float) -> Measurement:
    return Measurement(q, math.nan, math.nan, 9e6, 3e6, 21e6)


def test_the_plan_pulses_positive_then_negative(rig):
    plan = PulsePlan()
    u = rig.valve.u_max_v * plan.pulse_fraction
    w = plan.windows()
    assert plan.command_v(0.1, rig.valve.u_max_v) == 0.0
    assert plan.command_v(w["pulse+"][0] + 0.01, rig.valve.u_max_v) == u
    assert plan.command_v(w["pulse-"][0] + 0.01, rig.valve.u_max_v) == -u
    assert plan.command_v(plan.duration_s - 0.01, rig.valve.u_max_v) == 0.0


@pytest.mark.parametrize("bad", [{"pulse_s": 0.0}, {"pulse_fraction": 0.9}, {"rest_s": math.nan}])
def test_a_bad_plan_is_refused(rig, bad):
    with pytest.raises(ConfigError):
        PulseProgram(rig, PulsePlan(**bad))


def test_leaving_the_envelope_sends_the_spool_to_neutral_for_good(rig):
    program = PulseProgram(rig)
    t_pulse = program.plan.windows()["pulse+"][0] + 0.01
    program.step(0.0, _m(0.0))
    assert program.step(t_pulse, _m(0.0)).u_v > 0
    assert program.step(t_pulse + 0.001, _m(math.radians(2.5))).u_v == 0.0
    assert program.step(t_pulse + 0.002, _m(0.0)).u_v == 0.0
    assert "2.50 deg" in program.aborted


def test_a_sample_that_is_not_finite_aborts(rig):
    program = PulseProgram(rig)
    program.step(0.0, _m(0.0))
    assert program.step(0.6, _m(math.nan)).u_v == 0.0
    assert "not finite" in program.aborted


def test_a_runaway_encoder_scale_stays_inside_the_envelope(rig):
    """A scale of 20x makes the arm look as if it ran away: the program stops pulsing."""
    program = pulse_offline(rig, faults=schedule(fault("scale", 0.0, channel="q", factor=20.0)))
    assert program.aborted is not None and "from rest" in program.aborted
    log = program.log
    after = log["t_s"] >= program.aborted_t_s
    assert program.aborted_t_s < program.plan.windows()["pulse+"][1]       # in the first pulse
    assert (log["u_v"][after] == 0.0).all() and (log["u_v"] < 0).sum() == 0
