"""Tests for plant_emulator/faults.py: the fault-schedule loader and the FaultInjector."""

from __future__ import annotations

import math
import textwrap

import pytest

from controller.errors import ConfigError
from plant_emulator.faults import (
    CHANNELS,
    KINDS,
    Fault,
    FaultInjector,
    FaultSchedule,
    FaultScheduleError,
    fault,
    load_fault_schedule,
    schedule,
)

MESSAGE_CHANNELS = {"ArmEncoder": ("q", "dq"), "Pressures": ("p1", "p2", "ps")}


def _write(tmp_path, text: str, name: str = "faults.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def _entry(kind: str, start_s: object = 0.5, **keys: object) -> str:
    """One [[fault]] table in TOML (values given as TOML literals)."""
    lines = ["[[fault]]", f"kind = {kind}", *(f"{k} = {v}" for k, v in keys.items())]
    if start_s is not None:
        lines.insert(2, f"start_s = {start_s}")
    return "\n".join(lines) + "\n"


def _injector(*faults: Fault) -> FaultInjector:
    return FaultInjector(schedule(*faults), message_channels=MESSAGE_CHANNELS)


# --------------------------------------------------------------------------- loader: valid


def test_valid_schedule_loads_sorted_by_start_with_defaults(tmp_path):
    """Entries come back sorted by start_s, with their parameters and the kind's defaults
    filled, and an omitted duration_s is math.inf."""
    path = _write(tmp_path, """
        [[fault]]
        start_s = 1.5
        duration_s = 0.2
        kind = "bias"
        channel = "p1"
        value = 1.0e5

        [[fault]]
        start_s = 0.25
        kind = "bad_crc"

        [[fault]]
        start_s = 0.75
        duration_s = 0.1
        kind = "babbling"
        can_id = 0x010
    """)
    sched = load_fault_schedule(path)
    assert isinstance(sched, FaultSchedule) and sched
    assert [f.kind for f in sched.faults] == ["bad_crc", "babbling", "bias"]
    assert [f.start_s for f in sched.faults] == [0.25, 0.75, 1.5]
    crc, babble, bias = sched.faults
    assert dict(crc.params) == {"message": "ArmEncoder", "count": 0}
    assert crc.duration_s == math.inf and crc.end_s == math.inf
    assert dict(babble.params) == {"can_id": 0x010, "per_period": 20}
    assert babble.duration_s == pytest.approx(0.1)
    assert dict(bias.params) == {"channel": "p1", "value": 1.0e5}
    assert bias.end_s == pytest.approx(1.7)
    assert sched.first_start_s == 0.25
    assert sched.source == str(path)


def test_empty_schedule_file_loads_as_empty(tmp_path):
    """A file without entries is an empty (falsy) schedule whose first start is inf."""
    sched = load_fault_schedule(_write(tmp_path, "# nothing\n"))
    assert not sched and sched.faults == ()
    assert sched.first_start_s == math.inf


def test_fault_helper_checks_like_the_loader():
    """fault() builds the same checked Fault as a schedule entry and refuses the same errors."""
    f = fault("emcy", 0.1, 0.2, node="valve")
    assert f.kind == "emcy" and f.start_s == 0.1 and f.duration_s == 0.2
    assert dict(f.params) == {"node": "valve", "code": 0x5000}
    assert f["node"] == "valve"
    with pytest.raises(FaultScheduleError, match="fault\\(\\)"):
        fault("bias", 0.1, channel="q")


def test_every_kind_with_its_required_parameters_loads():
    """Each kind of KINDS is accepted by fault() given plausible required parameters."""
    sample = {"channel": "q", "value": 1.0, "rate": 0.1, "delay_s": 0.001, "max_s": 0.002,
              "node": "valve", "other": "p1", "factor": 2.0, "latency_s": 0.02}
    for kind, (required, optional) in KINDS.items():
        f = fault(kind, 0.0, **{k: sample[k] for k in required})
        assert set(f.params) == set(required) | set(optional)


# --------------------------------------------------------------------------- loader: errors


def test_fault_schedule_error_is_a_config_error():
    """FaultScheduleError subclasses controller.errors.ConfigError."""
    assert issubclass(FaultScheduleError, ConfigError)


def test_missing_file_is_named(tmp_path):
    """A missing file raises FaultScheduleError naming the path."""
    path = tmp_path / "nope.toml"
    with pytest.raises(FaultScheduleError, match="not found") as exc:
        load_fault_schedule(path)
    assert str(path) in str(exc.value)


def test_toml_syntax_error_is_named(tmp_path):
    """Broken TOML raises FaultScheduleError naming the path (not a raw TOMLDecodeError)."""
    path = _write(tmp_path, "[[fault]\nstart_s = \n")
    with pytest.raises(FaultScheduleError) as exc:
        load_fault_schedule(path)
    assert str(path) in str(exc.value)


def test_unknown_top_level_key_is_refused(tmp_path):
    """A top-level key other than 'fault' is refused and named."""
    path = _write(tmp_path, "faults = 1\n" + _entry('"bus_off"'))
    with pytest.raises(FaultScheduleError, match="faults") as exc:
        load_fault_schedule(path)
    assert "unknown key" in str(exc.value)


def test_fault_not_a_list_of_tables_is_refused(tmp_path):
    """fault = 3 (not [[fault]] tables) is refused."""
    with pytest.raises(FaultScheduleError, match=r"\[\[fault\]\]"):
        load_fault_schedule(_write(tmp_path, "fault = 3\n"))


# (entry text, words the message must contain)
BAD_ENTRIES = {
    "unknown kind": (_entry('"meteor"'), ["kind", "meteor"]),
    "missing kind": ("[[fault]]\nstart_s = 0.5\n", ["kind"]),
    "missing start_s": (_entry('"bus_off"', start_s=None), ["start_s", "missing"]),
    "negative start_s": (_entry('"bus_off"', start_s=-0.1), ["start_s", ">= 0"]),
    "start_s a string": (_entry('"bus_off"', start_s='"0.5"'), ["start_s", "number"]),
    "start_s a boolean": (_entry('"bus_off"', start_s="true"), ["start_s", "number"]),
    "start_s nan": (_entry('"bus_off"', start_s="nan"), ["start_s", "finite"]),
    "start_s inf": (_entry('"bus_off"', start_s="inf"), ["start_s", "finite"]),
    "zero duration_s": (_entry('"bus_off"', duration_s=0.0), ["duration_s", "> 0"]),
    "negative duration_s": (_entry('"bus_off"', duration_s=-1.0), ["duration_s", "> 0"]),
    "nan duration_s": (_entry('"bus_off"', duration_s="nan"), ["duration_s", "finite"]),
    "bias without value": (_entry('"bias"', channel='"q"'), ["value", "missing"]),
    "dropout without channel": (_entry('"dropout"'), ["channel", "missing"]),
    "unknown parameter": (_entry('"bias"', channel='"q"', value=1.0, rate=2.0), ["rate", "unknown"]),
    "parameter of another kind": (_entry('"bus_off"', channel='"q"'), ["channel", "unknown"]),
    "unknown channel": (_entry('"bias"', channel='"x"', value=1.0), ["channel", "'x'"]),
    "all for a value fault": (_entry('"frozen"', channel='"all"'), ["channel", "'all'"]),
    "nan value": (_entry('"bias"', channel='"q"', value="nan"), ["value", "finite"]),
    "inf value": (_entry('"spike"', channel='"q"', value="inf"), ["value", "finite"]),
    "inf rate": (_entry('"drift"', channel='"q"', rate="-inf"), ["rate", "finite"]),
    "boolean value": (_entry('"bias"', channel='"q"', value="true"), ["value", "number"]),
    "string value": (_entry('"out_of_range"', channel='"q"', value='"big"'), ["value", "number"]),
    "zero delay_s": (_entry('"delay"', delay_s=0.0), ["delay_s", "> 0"]),
    "negative max_s": (_entry('"jitter"', max_s=-0.001), ["max_s", "> 0"]),
    "zero pressure_pa": (_entry('"supply_loss"', pressure_pa=0), ["pressure_pa", "> 0"]),
    "fractional count": (_entry('"bad_crc"', count=1.5), ["count"]),
    "negative count": (_entry('"bad_crc"', count=-1), ["count"]),
    "boolean count": (_entry('"skipped_counter"', count="true"), ["count"]),
    "zero per_period": (_entry('"error_frames"', per_period=0), ["per_period"]),
    "fractional seed": (_entry('"jitter"', max_s=0.001, seed=0.5), ["seed"]),
    "can_id above 0x7FF": (_entry('"babbling"', can_id="0x800"), ["can_id", "2048"]),
    "negative can_id": (_entry('"babbling"', can_id=-1), ["can_id"]),
    "boolean can_id": (_entry('"babbling"', can_id="true"), ["can_id"]),
    "emcy code 0": (_entry('"emcy"', node='"valve"', code=0), ["code", "0x0001"]),
    "emcy code above 0xFFFF": (_entry('"emcy"', node='"valve"', code="0x10000"), ["code", "65536"]),
    "node not a string": (_entry('"nmt_preop"', node=3), ["node"]),
    "message not a string": (_entry('"bad_crc"', message=1), ["message"]),
    "fault_code not a string": (_entry('"valve_fault"', fault_code=7), ["fault_code"]),
    "swapped with itself": (_entry('"swapped"', channel='"p1"', other='"p1"'), ["differ", "p1"]),
    "swapped with no such channel": (_entry('"swapped"', channel='"p1"', other='"p3"'), ["other", "'p3'"]),
    "scale by zero": (_entry('"scale"', channel='"q"', factor=0.0), ["factor", "nonzero"]),
    "zero latency_s": (_entry('"latency"', channel='"q"', latency_s=0.0), ["latency_s", "> 0"]),
    "a shrinking leak": (_entry('"leak"', rate=-1e-12), ["rate", ">= 0"]),
    "a negative mass": (_entry('"load_change"', factor=-1.5), ["factor", "> 0"]),
}


@pytest.mark.parametrize("case", sorted(BAD_ENTRIES))
def test_bad_entry_is_refused_naming_entry_and_key(tmp_path, case):
    """A bad second entry raises FaultScheduleError whose one-line message names the file,
    the entry (#2) and the offending key."""
    text, words = BAD_ENTRIES[case]
    path = _write(tmp_path, _entry('"bus_off"', start_s=0.0) + "\n" + text)
    with pytest.raises(FaultScheduleError) as exc:
        load_fault_schedule(path)
    msg = str(exc.value)
    assert str(path) in msg and "#2" in msg, msg
    for word in words:
        assert word in msg, (word, msg)
    assert "\n" not in msg


def test_all_channel_is_allowed_for_dropout_and_every_channel_for_value_faults():
    """'all' is a dropout channel; every CHANNELS entry is accepted by the value faults."""
    assert fault("dropout", 0.0, channel="all")["channel"] == "all"
    for ch in CHANNELS:
        assert fault("frozen", 0.0, channel=ch)["channel"] == ch
        assert fault("dropout", 0.0, channel=ch)["channel"] == ch


def test_boundary_values_are_accepted():
    """The edges of the ranges are valid: start 0, can_id 0x7FF, EMCY 0xFFFF, count 0, inf duration."""
    assert fault("bus_off", 0.0).start_s == 0.0
    assert fault("babbling", 0.0, can_id=0x7FF)["can_id"] == 0x7FF
    assert fault("emcy", 0.0, node="n", code=0xFFFF)["code"] == 0xFFFF
    assert fault("bad_crc", 0.0, count=0)["count"] == 0
    assert fault("bus_off", 0.0, math.inf).duration_s == math.inf


# --------------------------------------------------------------------------- injector: values


def test_empty_injector_is_falsy_and_changes_nothing():
    """No faults: falsy, values untouched, frames sent, never silent, no delay or extras."""
    inj = FaultInjector()
    assert not inj
    assert not FaultInjector(FaultSchedule())
    values = {"q": 0.1, "p1": 2e6}
    for t in (0.0, 1.0, 100.0):
        inj.measurement(t, values)
        assert values == {"q": 0.1, "p1": 2e6}
        assert inj.frame_action(t, "ArmEncoder") is None
        assert not inj.silent(t) and not inj.killed(t)
        assert inj.delay_s(t) == 0.0
        assert inj.extra_frames(t) == []
        assert inj.valve_fault(t) is None and not inj.spool_stuck(t)
        assert inj.supply_pressure_pa(t, 21e6) == 21e6
        assert inj.device_faults(t) == [] and inj.ended_device_faults(t) == []
    assert inj.counts == {}


def test_nonempty_injector_is_truthy():
    """An injector with one fault is truthy."""
    assert FaultInjector([fault("bus_off", 1.0)])


def test_frozen_keeps_the_first_value_while_active_then_stops():
    """frozen: the first value seen while active is repeated until end_s, then values pass."""
    inj = _injector(fault("frozen", 0.25, 0.25, channel="q"))
    out = []
    for t, q in ((0.0, 1.0), (0.25, 2.0), (0.375, 3.0), (0.49, 4.0), (0.5, 5.0), (0.625, 6.0)):
        v = {"q": q, "dq": q}
        inj.measurement(t, v)
        out.append(v["q"])
        assert v["dq"] == q
    assert out == [1.0, 2.0, 2.0, 2.0, 5.0, 6.0]
    assert inj.counts == {"frozen": 3}


def test_bias_adds_its_value_in_its_window():
    """bias: value + bias inside [start, end), untouched outside."""
    inj = _injector(fault("bias", 1.0, 1.0, channel="p1", value=5e5))
    for t, expected in ((0.5, 1e6), (1.0, 1.5e6), (1.99, 1.5e6), (2.0, 1e6)):
        v = {"p1": 1e6}
        inj.measurement(t, v)
        assert v["p1"] == pytest.approx(expected), t


def test_drift_adds_rate_times_time_since_start():
    """drift: value + rate * (t - start_s)."""
    inj = _injector(fault("drift", 2.0, channel="q", rate=0.01))
    for t, expected in ((1.0, 0.5), (2.0, 0.5), (3.0, 0.51), (12.0, 0.6)):
        v = {"q": 0.5}
        inj.measurement(t, v)
        assert v["q"] == pytest.approx(expected), t


def test_spike_without_duration_acts_on_one_sample_only():
    """spike without duration_s: only the first sample at or after its start gets the spike."""
    inj = _injector(fault("spike", 0.1, channel="dq", value=3.0))
    out = []
    for t in (0.05, 0.1005, 0.101, 0.2, 5.0):
        v = {"dq": 1.0}
        inj.measurement(t, v)
        out.append(v["dq"])
    assert out == [1.0, 4.0, 1.0, 1.0, 1.0]
    assert inj.counts == {"spike": 1}


def test_spike_with_duration_acts_on_every_sample_in_its_window():
    """spike with duration_s: every sample in [start, end) gets the spike."""
    inj = _injector(fault("spike", 0.1, 0.01, channel="dq", value=3.0))
    out = []
    for t in (0.099, 0.1, 0.105, 0.1099, 0.11, 0.2):
        v = {"dq": 1.0}
        inj.measurement(t, v)
        out.append(v["dq"])
    assert out == [1.0, 4.0, 4.0, 4.0, 1.0, 1.0]


def test_out_of_range_replaces_the_value():
    """out_of_range: the measured value replaced by the fault's value while active."""
    inj = _injector(fault("out_of_range", 0.0, 1.0, channel="ps", value=-9e9))
    v = {"ps": 21e6, "p1": 1e6}
    inj.measurement(0.5, v)
    assert v == {"ps": -9e9, "p1": 1e6}
    v = {"ps": 21e6}
    inj.measurement(1.0, v)
    assert v == {"ps": 21e6}


def test_channel_absent_from_the_values_is_left_alone():
    """A value fault on a channel the dict lacks adds nothing and is not counted."""
    inj = _injector(fault("bias", 0.0, channel="ddq", value=1.0),
                    fault("out_of_range", 0.0, channel="ps", value=1.0))
    v = {"q": 0.1, "p1": 2e6}
    inj.measurement(0.5, v)
    assert v == {"q": 0.1, "p1": 2e6}
    assert inj.counts == {}


def test_several_value_faults_compose():
    """A bias and a drift on the same channel both act."""
    inj = _injector(fault("bias", 0.0, channel="q", value=1.0), fault("drift", 1.0, channel="q", rate=2.0))
    v = {"q": 0.0}
    inj.measurement(2.0, v)
    assert v["q"] == pytest.approx(3.0)


# --------------------------------------------------------------------------- injector: frames


def test_dropout_of_a_channel_drops_only_the_message_carrying_it():
    """dropout of q drops ArmEncoder (which carries q) and not Pressures, inside its window."""
    inj = _injector(fault("dropout", 1.0, 0.5, channel="q"))
    assert inj.frame_action(0.9, "ArmEncoder") is None
    assert inj.frame_action(1.0, "ArmEncoder") == "drop"
    assert inj.frame_action(1.2, "Pressures") is None
    assert inj.frame_action(1.49, "ArmEncoder") == "drop"
    assert inj.frame_action(1.5, "ArmEncoder") is None
    assert inj.counts == {"dropout": 2}


def test_dropout_of_a_pressure_drops_pressures_only():
    """dropout of ps drops Pressures and not ArmEncoder."""
    inj = _injector(fault("dropout", 0.0, channel="ps"))
    assert inj.frame_action(0.1, "Pressures") == "drop"
    assert inj.frame_action(0.1, "ArmEncoder") is None


def test_dropout_all_drops_every_message():
    """dropout 'all' drops every message, even one not in message_channels."""
    inj = _injector(fault("dropout", 0.0, channel="all"))
    for msg in ("ArmEncoder", "Pressures", "Whatever"):
        assert inj.frame_action(0.1, msg) == "drop"


@pytest.mark.parametrize("kind", ["bad_crc", "repeated_counter", "skipped_counter"])
def test_frame_fault_with_count_acts_on_exactly_that_many_frames_of_its_message(kind):
    """count=2: exactly two frames of the named message are hit, none of another message."""
    inj = _injector(fault(kind, 0.0, message="Pressures", count=2))
    actions = []
    for k in range(6):
        assert inj.frame_action(0.1 + k * 0.001, "ArmEncoder") is None
        actions.append(inj.frame_action(0.1 + k * 0.001, "Pressures"))
    assert actions == [kind, kind, None, None, None, None]
    assert inj.counts == {kind: 2}


def test_frame_fault_count_zero_acts_on_every_frame_while_active():
    """count=0 (the default): every frame of the message while active, none after end_s."""
    inj = _injector(fault("bad_crc", 0.0, 0.1))
    actions = [inj.frame_action(k * 0.01, "ArmEncoder") for k in range(15)]
    assert actions == ["bad_crc"] * 10 + [None] * 5
    assert inj.counts == {"bad_crc": 10}


def test_frame_fault_defaults_to_arm_encoder():
    """A bad_crc without message acts on ArmEncoder, not on Pressures."""
    inj = _injector(fault("bad_crc", 0.0))
    assert inj.frame_action(0.0, "Pressures") is None
    assert inj.frame_action(0.0, "ArmEncoder") == "bad_crc"


def test_frame_fault_waits_for_its_start():
    """A counted frame fault before its start hits nothing and keeps its count for later."""
    inj = _injector(fault("repeated_counter", 1.0, count=1))
    assert [inj.frame_action(t, "ArmEncoder") for t in (0.0, 0.5, 0.999)] == [None] * 3
    assert inj.frame_action(1.0, "ArmEncoder") == "repeated_counter"
    assert inj.frame_action(1.001, "ArmEncoder") is None


# --------------------------------------------------------------------------- injector: silence, delays, extras


def test_bus_off_is_silent_only_within_its_window():
    """bus_off: silent() inside [start, end), not before or after; killed() never."""
    inj = _injector(fault("bus_off", 1.0, 0.5))
    assert [inj.silent(t) for t in (0.5, 1.0, 1.3, 1.5, 2.0)] == [False, True, True, False, False]
    assert not any(inj.killed(t) for t in (0.5, 1.0, 2.0))


def test_emulator_killed_is_silent_and_killed_from_its_start_on():
    """emulator_killed without duration: silent() and killed() from start_s on, not before."""
    inj = _injector(fault("emulator_killed", 1.0))
    assert not inj.silent(0.99) and not inj.killed(0.99)
    for t in (1.0, 2.0, 1e6):
        assert inj.silent(t) and inj.killed(t)


def test_killed_holds_past_the_duration():
    """killed() stays true after the end of a duration-limited emulator_killed (a dead
    process does not come back)."""
    inj = _injector(fault("emulator_killed", 1.0, 0.1))
    assert not inj.killed(0.5)
    assert inj.killed(1.05) and inj.killed(1.2) and inj.killed(100.0)


def test_killed_emulator_stays_silent_past_its_duration():
    """silent() agrees with killed(): a killed emulator stays silent past any duration_s."""
    inj = _injector(fault("emulator_killed", 1.0, 0.1))
    assert inj.silent(1.05)
    assert inj.killed(1.2)
    assert inj.silent(1.2)


def test_delay_sums_the_active_delays():
    """delay_s: the delays of the active delay faults add up; zero outside them."""
    inj = _injector(fault("delay", 0.0, 1.0, delay_s=0.002), fault("delay", 0.5, 1.0, delay_s=0.003))
    assert inj.delay_s(0.2) == pytest.approx(0.002)
    assert inj.delay_s(0.7) == pytest.approx(0.005)
    assert inj.delay_s(1.2) == pytest.approx(0.003)
    assert inj.delay_s(2.0) == 0.0
    assert inj.counts == {"delay": 4}


def test_jitter_draws_within_bounds_and_is_reproducible():
    """jitter: each draw in [0, max_s], not constant; the same seed repeats the sequence,
    another seed gives another."""
    def draws(seed):
        inj = _injector(fault("jitter", 0.0, max_s=0.004, seed=seed))
        return [inj.delay_s(k * 0.001) for k in range(200)]

    a, b, c = draws(7), draws(7), draws(8)
    assert all(0.0 <= d <= 0.004 for d in a)
    assert len(set(a)) > 100 and max(a) > 0.003 and min(a) < 0.001
    assert a == b
    assert a != c


def test_extra_frames_babbling_and_error_frames():
    """babbling gives (can_id, per_period) each period, error_frames gives error frames,
    both only within their window."""
    inj = _injector(fault("babbling", 0.0, 1.0, can_id=0x005, per_period=7),
                    fault("error_frames", 0.5, 1.0, per_period=3))
    assert inj.extra_frames(0.1) == [("babbling", 0x005, 7)]
    assert inj.extra_frames(0.2) == [("babbling", 0x005, 7)]
    assert sorted(inj.extra_frames(0.7)) == [("babbling", 0x005, 7), ("error", 0, 3)]
    assert inj.extra_frames(1.2) == [("error", 0, 3)]
    assert inj.extra_frames(1.6) == []
    assert inj.counts == {"babbling": 3, "error_frames": 2}


def test_babbling_defaults():
    """babbling without parameters floods CAN ID 0x001 with 20 frames a period."""
    assert _injector(fault("babbling", 0.0)).extra_frames(0.0) == [("babbling", 0x001, 20)]


def test_bus_off_gives_one_error_frame_at_its_start_only():
    """bus_off: extra_frames gives one error frame the first time it is asked in the window,
    nothing after."""
    inj = _injector(fault("bus_off", 1.0, 1.0))
    assert inj.extra_frames(0.5) == []
    assert inj.extra_frames(1.0) == [("error", 0, 1)]
    assert inj.extra_frames(1.001) == []
    assert inj.extra_frames(1.5) == []


def test_bus_off_error_frame_survives_a_silent_query_first():
    """The bus-off error frame does not depend on whether silent() was asked first at the
    same plant time (the emulator asks silent() before extra_frames())."""
    inj = _injector(fault("bus_off", 1.0, 1.0))
    assert inj.silent(1.0)
    assert inj.extra_frames(1.0) == [("error", 0, 1)]


# --------------------------------------------------------------------------- injector: valve, plant, devices


def test_valve_fault_reports_its_code_once():
    """valve_fault: its fault_code the first time asked in its window, then None."""
    inj = _injector(fault("valve_fault", 1.0, fault_code="spool_position"))
    assert inj.valve_fault(0.5) is None
    assert inj.valve_fault(1.0) == "spool_position"
    assert inj.valve_fault(1.1) is None
    assert inj.valve_fault(5.0) is None
    assert inj.counts == {"valve_fault": 1}


def test_valve_fault_default_code():
    """valve_fault defaults to 'overpressure'."""
    assert _injector(fault("valve_fault", 0.0)).valve_fault(0.0) == "overpressure"


def test_spool_stuck_within_its_window():
    """stuck_spool: spool_stuck() true inside [start, end) only."""
    inj = _injector(fault("stuck_spool", 1.0, 0.5))
    assert [inj.spool_stuck(t) for t in (0.9, 1.0, 1.4, 1.5)] == [False, True, True, False]


def test_supply_pressure_is_the_lower_of_nominal_and_fault_while_active():
    """supply_loss: min(nominal, pressure_pa) while active, nominal otherwise."""
    inj = _injector(fault("supply_loss", 1.0, 1.0, pressure_pa=5e6))
    assert inj.supply_pressure_pa(0.5, 21e6) == 21e6
    assert inj.supply_pressure_pa(1.5, 21e6) == 5e6
    assert inj.supply_pressure_pa(1.5, 3e6) == 3e6
    assert inj.supply_pressure_pa(2.0, 21e6) == 21e6
    assert _injector(fault("supply_loss", 0.0)).supply_pressure_pa(0.0, 21e6) == 2e6


def test_counts_per_kind_are_recorded():
    """.counts holds, per kind, how often it acted."""
    inj = _injector(fault("bias", 0.0, channel="q", value=1.0), fault("dropout", 0.0, channel="p1"),
                    fault("stuck_spool", 0.0), fault("supply_loss", 0.0))
    for k in range(4):
        t = k * 0.001
        inj.measurement(t, {"q": 0.0})
        inj.frame_action(t, "Pressures")
        inj.spool_stuck(t)
    inj.supply_pressure_pa(0.0, 21e6)
    assert inj.counts == {"bias": 4, "dropout": 4, "stuck_spool": 4, "supply_loss": 1}
    assert set(inj.started) == {0, 1, 2, 3}


def test_device_faults_first_only_once():
    """device_faults: (kind, node, params, first) while active, first True only the first time."""
    inj = _injector(fault("heartbeat_loss", 1.0, 1.0, node="valve"),
                    fault("emcy", 1.5, 0.1, node="encoder", code=0x8130),
                    fault("nmt_preop", 3.0, node="pressure"))
    assert inj.device_faults(0.5) == []
    first = inj.device_faults(1.0)
    assert first == [("heartbeat_loss", "valve", {"node": "valve"}, True)]
    assert inj.device_faults(1.2) == [("heartbeat_loss", "valve", {"node": "valve"}, False)]
    both = inj.device_faults(1.55)
    assert both == [("heartbeat_loss", "valve", {"node": "valve"}, False),
                    ("emcy", "encoder", {"node": "encoder", "code": 0x8130}, True)]
    assert inj.device_faults(1.58)[1][3] is False
    assert inj.device_faults(3.0) == [("nmt_preop", "pressure", {"node": "pressure"}, True)]
    assert inj.counts == {"heartbeat_loss": 1, "emcy": 1, "nmt_preop": 1}


def test_ended_device_faults_after_their_end_only():
    """ended_device_faults lists (kind, node) of device faults that acted, once t >= end_s;
    not before, and not a fault that never acted."""
    inj = _injector(fault("heartbeat_loss", 1.0, 1.0, node="valve"),
                    fault("nmt_preop", 1.0, 0.5, node="encoder"),
                    fault("emcy", 5.0, 0.1, node="pressure"))
    inj.device_faults(1.0)
    assert inj.ended_device_faults(1.2) == []
    assert inj.ended_device_faults(1.5) == [("nmt_preop", "encoder")]
    assert inj.ended_device_faults(2.0) == [("heartbeat_loss", "valve"), ("nmt_preop", "encoder")]
    assert inj.ended_device_faults(10.0) == [("heartbeat_loss", "valve"), ("nmt_preop", "encoder")]


# --------------------------------------------------------------------------- a rig's commissioning mistakes


def _values(t: float) -> dict[str, float]:
    return {"q": 0.1 + t, "dq": 1.0, "p1": 9e6, "p2": 3e6, "ps": 21e6}


def test_swapped_exchanges_two_channels_in_its_window():
    inj = _injector(fault("swapped", 1.0, 1.0, channel="p1", other="p2"))
    for t, expected in ((0.5, (9e6, 3e6)), (1.0, (3e6, 9e6)), (1.9, (3e6, 9e6)), (2.0, (9e6, 3e6))):
        v = _values(t)
        inj.measurement(t, v)
        assert (v["p1"], v["p2"]) == expected, t


def test_scale_multiplies_and_inverted_reverses_about_the_start():
    inj = _injector(fault("scale", 1.0, channel="q", factor=2.0))
    readings = []
    for t in (0.9, 1.0, 1.5):
        v = _values(t)
        inj.measurement(t, v)
        readings.append(v["q"])
    assert readings == pytest.approx([1.0, 1.1, 1.1 + 2 * 0.5])   # continuous, then twice as far
    inj = _injector(fault("inverted", 1.0, channel="q"))
    readings = []
    for t in (0.9, 1.0, 1.1, 1.5):
        v = _values(t)
        inj.measurement(t, v)
        readings.append(v["q"])
    # continuous at the start (1.1 rad), then moving the other way as fast
    assert readings == pytest.approx([1.0, 1.1, 1.0, 0.6])


def test_latency_gives_the_value_of_latency_s_ago_including_from_before_its_start():
    inj = _injector(fault("latency", 1.0, channel="q", latency_s=0.02))
    out = {}
    for k in range(1200):                              # 1 kHz; a lockstep re-send doubles a sample
        t = k * 1e-3
        for _ in range(2 if k % 7 == 0 else 1):
            v = _values(t)
            inj.measurement(t, v)
        out[k] = v["q"]
    assert out[999] == pytest.approx(0.1 + 0.999)                  # before: as it is
    for k in (1000, 1005, 1100, 1199):
        assert out[k] == pytest.approx(0.1 + (k - 20) * 1e-3), k   # 20 periods late
    assert inj.counts["latency"] >= 200


def test_latency_on_the_first_sample_gives_the_oldest_it_has():
    inj = _injector(fault("latency", 0.0, channel="p1", latency_s=0.05))
    v = {"p1": 5e6}
    inj.measurement(0.0, v)
    assert v["p1"] == 5e6


def test_leak_and_load_change_drive_the_truth_plant(paper):
    from plant_emulator.plant import HydraulicArmPlant

    plant = HydraulicArmPlant(paper)
    mass0, leak0 = plant.mass_kg, plant.leakage_m3_per_s_pa
    inj = _injector(fault("load_change", 1.0, 1.0, factor=1.5), fault("leak", 0.5, rate=1e-12))
    inj.drive_plant(0.2, plant)
    assert (plant.mass_kg, plant.leakage_m3_per_s_pa) == (mass0, leak0)
    inj.drive_plant(1.5, plant)
    assert plant.mass_kg == pytest.approx(1.5 * mass0)
    assert plant.leakage_m3_per_s_pa == pytest.approx(leak0 + 1e-12)
    inj.drive_plant(2.5, plant)                        # the load is off again, the leak grows on
    assert plant.mass_kg == mass0 and plant.leakage_m3_per_s_pa == pytest.approx(leak0 + 2e-12)
    assert inj.counts["load_change"] == 1 and inj.counts["leak"] == 2


def test_a_load_change_moves_the_arm_the_way_gravity_says(paper):
    """Valve closed (u = 0), the arm held by the chamber pressures: 50 % more mass pulls it
    down; the scenario's mass leaves it where it was."""
    from plant_emulator.plant import HydraulicArmPlant

    q = {}
    for factor in (1.0, 1.5):
        plant = HydraulicArmPlant(paper)
        inj = _injector(fault("load_change", 0.0, factor=factor))
        for _ in range(200):
            inj.drive_plant(plant.t, plant)
            plant.advance(0.0, 5e-4, 4)
        q[factor] = plant.state[0]
    assert q[1.5] < q[1.0] - 1e-4
    with pytest.raises(ValueError, match="mass"):
        HydraulicArmPlant(paper).change_truth(mass_kg=-1.0)
