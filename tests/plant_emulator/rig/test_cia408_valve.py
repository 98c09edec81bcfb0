"""Tests for plant_emulator/rig/valve.py: the emulated valve's CiA 408 device state machine."""

from __future__ import annotations

import pytest

from hil.can.canopen.profiles import EMCY_RPDO_TIMEOUT, valve_state
from plant_emulator.rig.valve import Cia408Valve

U_MAX = 10.0


def _valve(*control_words: int) -> Cia408Valve:
    """A powered valve that has received ``control_words`` in turn."""
    valve = Cia408Valve(U_MAX)
    valve.power_on()
    for cw in control_words:
        valve.command(cw)
    return valve


def _faulted(*control_words: int) -> Cia408Valve:
    """An ACTIVE valve tripped by an RPDO timeout and settled into FAULT_HOLD, then ``control_words``."""
    valve = _valve(0x7)
    valve.hold_counts = 4096
    assert valve.trip(EMCY_RPDO_TIMEOUT)
    valve.settle()
    for cw in control_words:
        valve.command(cw)
    return valve


# ------------------------------------------------------------------ power on and the control word


def test_it_starts_not_ready_and_power_on_makes_it_disabled():
    """Before power_on NOT_READY (status 0x0, commands ignored); after it DISABLED (0x9)."""
    valve = Cia408Valve(U_MAX)
    assert (valve.state, valve.status_word) == ("NOT_READY", 0x0)
    valve.command(0x7)
    assert valve.state == "NOT_READY" and valve.u_v == 0.0
    valve.power_on()
    assert (valve.state, valve.status_word, valve.fault_code) == ("DISABLED", 0x9, 0)
    assert valve_state(valve.status_word) == "DISABLED"


@pytest.mark.parametrize("cw, state, status", [
    (0x1, "DISABLED", 0x9), (0x3, "HOLD", 0xB), (0x7, "ACTIVE", 0xF),
    (0x0, "DISABLED", 0x9),            # D clear demands NOT_READY: the valve stays disabled
    (0x5, "DISABLED", 0x9),            # M without H is not ACTIVE
    (0xFF07, "ACTIVE", 0xF),           # bits above R do not matter
])
def test_control_word_selects_the_state(cw, state, status):
    """D -> DISABLED, D+H -> HOLD, D+H+M -> ACTIVE, each with its status-word bits."""
    valve = _valve(cw)
    assert (valve.state, valve.status_word) == (state, status)
    assert valve_state(valve.status_word) == state


def test_it_walks_up_and_down():
    """DISABLED -> HOLD -> ACTIVE -> HOLD -> DISABLED, one control word each."""
    valve = _valve()
    seen = []
    for cw in (0x1, 0x3, 0x7, 0x3, 0x1):
        valve.command(cw)
        seen.append(valve.status_word)
    assert seen == [0x9, 0xB, 0xF, 0xB, 0x9]


def test_power_on_resets_a_running_valve():
    """power_on from ACTIVE (or a fault) is DISABLED with setpoint and fault cleared."""
    valve = _valve(0x7)
    valve.set_setpoint(1000)
    valve.power_on()
    assert (valve.state, valve.setpoint_counts, valve.u_v) == ("DISABLED", 0, 0.0)
    faulted = _faulted()
    faulted.power_on()
    assert (faulted.state, faulted.fault_code) == ("DISABLED", 0)


# ------------------------------------------------------------------ u_v and the setpoint


@pytest.mark.parametrize("counts", [16384, -16384, 8192, 1, 0])
def test_u_v_is_the_setpoint_in_active(counts):
    """In ACTIVE u_v = setpoint_counts * u_max / 16384."""
    valve = _valve(0x7)
    valve.set_setpoint(counts)
    assert valve.u_v == pytest.approx(counts * U_MAX / 16384)


def test_u_v_is_the_hold_setpoint_in_hold_and_neutral_when_disabled():
    """HOLD drives the hold setpoint, not the bus setpoint; DISABLED is neutral (0)."""
    valve = _valve(0x3)
    valve.set_setpoint(16384)
    valve.hold_counts = -4096
    assert valve.u_v == pytest.approx(-2.5)
    valve.command(0x7)
    assert valve.u_v == pytest.approx(10.0)
    valve.command(0x1)
    assert valve.u_v == 0.0


def test_set_setpoint_clamps_to_full_stroke_and_counts_clips():
    """Setpoints beyond +-16384 are held to it, each counted; in-range ones are not."""
    valve = _valve(0x7)
    valve.set_setpoint(20000)
    assert valve.setpoint_counts == 16384 and valve.u_v == pytest.approx(U_MAX)
    valve.set_setpoint(-32768)
    assert valve.setpoint_counts == -16384 and valve.u_v == pytest.approx(-U_MAX)
    valve.set_setpoint(16384)
    valve.set_setpoint(-16384)
    assert valve.setpoint_clips == 2


# ------------------------------------------------------------------ the enable input


def test_without_the_enable_input_it_stays_disabled():
    """enable_input False: 0x7 (and 0x3) leave it DISABLED, u_v neutral."""
    valve = _valve()
    valve.set_enable_input(False)
    valve.set_setpoint(8000)
    for cw in (0x7, 0x3):
        valve.command(cw)
        assert (valve.state, valve.u_v) == ("DISABLED", 0.0)
    valve.set_enable_input(True)
    valve.command(0x7)
    assert valve.state == "ACTIVE"


@pytest.mark.parametrize("cw", [0x7, 0x3])
def test_dropping_the_enable_input_falls_back_to_disabled(cw):
    """set_enable_input(False) in ACTIVE or HOLD is DISABLED at once (not a fault)."""
    valve = _valve(cw)
    valve.set_enable_input(False)
    assert (valve.state, valve.status_word, valve.u_v, valve.in_fault) == ("DISABLED", 0x9, 0.0, False)


# ------------------------------------------------------------------ faults


def test_trip_enters_fault_reaction_then_settle_fault_hold():
    """trip(0x8250) -> FAULT_REACTION (0x7, neutral); settle() -> FAULT_HOLD (0x3, hold setpoint)."""
    valve = _valve(0x7)
    valve.set_setpoint(16384)
    valve.hold_counts = 4096
    assert valve.trip(0x8250) is True
    assert (valve.state, valve.status_word, valve.fault_code, valve.in_fault) == (
        "FAULT_REACTION", 0x7, 0x8250, True)
    assert valve.u_v == 0.0
    valve.settle()
    assert (valve.state, valve.status_word, valve.fault_code) == ("FAULT_HOLD", 0x3, 0x8250)
    assert valve.u_v == pytest.approx(2.5)
    valve.settle()
    assert valve.state == "FAULT_HOLD"


def test_settle_outside_a_fault_reaction_does_nothing():
    """settle() moves FAULT_REACTION on only."""
    valve = _valve(0x7)
    valve.settle()
    assert valve.state == "ACTIVE"


@pytest.mark.parametrize("cw", [0x1, 0x3, 0x7, 0x0])
def test_control_words_without_a_reset_edge_are_ignored_in_a_fault(cw):
    """In FAULT_HOLD the D/H/M bits do nothing: the fault stays latched."""
    valve = _faulted(cw)
    assert (valve.state, valve.fault_code, valve.fault_resets) == ("FAULT_HOLD", 0x8250, 0)


def test_control_words_are_ignored_in_fault_reaction_too():
    """FAULT_REACTION ignores an enabling control word as FAULT_HOLD does."""
    valve = _valve(0x7)
    valve.trip(0x8250)
    valve.command(0x7)
    assert valve.state == "FAULT_REACTION"


def test_a_rising_reset_edge_clears_the_fault():
    """0x1 then 0x9 (bit 3 rising) clears the fault: DISABLED, fault_code 0, one reset."""
    valve = _faulted(0x1, 0x9)
    assert (valve.state, valve.status_word, valve.fault_code, valve.fault_resets) == (
        "DISABLED", 0x9, 0, 1)
    assert valve.u_v == 0.0
    valve.command(0x7)
    assert valve.state == "ACTIVE"


def test_holding_the_reset_bit_does_not_reset_again():
    """Bit 3 held set (0x9 twice) through a new trip is no new edge: the new fault stays."""
    valve = _faulted(0x1, 0x9)
    assert valve.fault_resets == 1
    valve.command(0x9)
    assert valve.trip(0x8130)
    valve.command(0x9)
    assert (valve.state, valve.fault_code, valve.fault_resets) == ("FAULT_REACTION", 0x8130, 1)
    valve.command(0x1)
    valve.command(0x9)
    assert (valve.state, valve.fault_resets) == ("DISABLED", 2)


def test_a_reset_bit_set_before_the_trip_needs_a_new_edge():
    """The control word before the fault counts: bit 3 already set when it trips is no edge."""
    valve = _valve(0x9)
    valve.trip(0x8250)
    valve.command(0x9)
    assert valve.state == "FAULT_REACTION" and valve.fault_resets == 0


def test_trip_while_in_a_fault_returns_false_and_keeps_the_first_code():
    """A second trip in FAULT_REACTION or FAULT_HOLD is refused and the first code stays latched."""
    valve = _valve(0x7)
    assert valve.trip(0x8250) is True
    assert valve.trip(0x8130) is False
    valve.settle()
    assert valve.trip(0x8130) is False
    assert (valve.state, valve.fault_code) == ("FAULT_HOLD", 0x8250)
