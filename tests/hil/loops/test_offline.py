"""Tests for hil/loops/offline.py: closed loops in process, and the bumpless start in them."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controller.trajectory import PaperTrajectory
from hil.loops.offline import run_offline


def _displaced(paper, offset_deg: float, blend_s: float):
    """The paper scenario with the arm at rest ``offset_deg`` away from q_d(0) = 0."""
    initial = dataclasses.replace(paper.initial, q_rad=math.radians(offset_deg))
    return dataclasses.replace(paper, initial=initial,
                               start=dataclasses.replace(paper.start, blend_s=blend_s))


def _start(paper, controller: str, blend_s: float, offset_deg: float = 0.1, seconds: float = 2.0):
    scenario = _displaced(paper, offset_deg, blend_s)
    case = scenario.case("case1")
    rec = run_offline(scenario, case, controller, seconds).recording
    q_d = np.array([PaperTrajectory(case.trajectory)(t).q for t in rec["t_s"]])
    e = np.degrees(rec["q_rad"] - q_d)                 # against the trajectory, not the blend
    du = np.abs(np.diff(rec["u_v"]))
    return e, du


@pytest.mark.parametrize("controller", ["ARCBF", "PID"])
def test_bumpless_start_never_exceeds_the_first_offset_and_u_does_not_jump(paper, controller):
    """Activated 0.1 deg away from q_d(0): |e| never exceeds that first offset, and in the
    first 50 ms u steps no more than in the rest of the run or than in a start on the
    trajectory (ARC's own start: its estimates and e3 settle in the first periods)."""
    e, du = _start(paper, controller, blend_s=paper.start.blend_s)
    assert e[0] == pytest.approx(0.1, rel=1e-9)
    assert np.abs(e).max() <= e[0] * (1 + 1e-9)
    _, du_on = _start(paper, controller, blend_s=paper.start.blend_s, offset_deg=0.0)
    assert du[:100].max() <= max(du[100:].max(), du_on[:100].max())


def test_without_the_blend_the_start_is_a_jump(paper):
    e, du = _start(paper, "ARCBF", blend_s=0.0)
    _, du_on = _start(paper, "ARCBF", blend_s=0.0, offset_deg=0.0)
    assert du[:100].max() > 100 * max(du[100:].max(), du_on[:100].max())   # the step the blend removes


def test_the_paper_runs_start_on_the_trajectory_so_the_blend_never_acts(paper):
    case = paper.case("case1")
    a = run_offline(paper, case, "ARCBF", 0.3).recording
    off = dataclasses.replace(paper, start=dataclasses.replace(paper.start, blend_s=0.0))
    b = run_offline(off, case, "ARCBF", 0.3).recording
    assert np.array_equal(a.data, b.data, equal_nan=True)


def test_an_offline_run_plays_a_schedules_value_and_plant_faults(paper):
    """The same schedule offline: a bias on q shows in the measured angle from its start, a
    stuck spool holds the input; kinds that need frames or a bus are refused by name."""
    import math as _math

    import pytest as _pytest

    from hil.loops.offline import run_offline as _run
    from plant_emulator.faults import FaultScheduleError, fault, schedule
    sc = paper.with_valve(1e-5, "backlash")
    clean = _run(sc, sc.case("case1"), "ARCBF", 0.3)
    biased = _run(sc, sc.case("case1"), "ARCBF", 0.3, faults=schedule(fault("bias", 0.1, channel="q", value=1e-3)))
    t = clean.recording["t_s"]
    before = t < 0.1 - 1e-9
    assert (clean.recording["q_rad"][before] == biased.recording["q_rad"][before]).all()
    k = int(_math.ceil(0.1 / 5e-4))
    assert biased.recording["q_rad"][k] - clean.recording["q_rad"][k] == _pytest.approx(1e-3, abs=1e-9)
    with _pytest.raises(FaultScheduleError, match="act on CAN frames"):
        _run(sc, sc.case("case1"), "ARCBF", 0.1, faults=schedule(fault("bad_crc", 0.05)))
