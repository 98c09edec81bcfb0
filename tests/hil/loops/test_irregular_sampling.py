"""The valve-aware ARCBF on the rig rides irregular sampling when the samples' times are
true: what a busy host does to a real-time loop (periods that come late or are skipped, a
sample handed over twice) costs it next to nothing in tracking and sets off no guard. A
real-time run that tracked 30-65x worse had samples whose values were older than their
stamps (the hub's stamps, docs/desk.md), not irregular ones: this holds the law's side."""

from __future__ import annotations

import random

import pytest

from controller.params import load_scenario
from controller.registry import make_controller
from hil.loops.guard import guarded
from hil.loops.inprocess import InProcessLink
from hil.loops.lockstep import run_lockstep
from hil.loops.metrics import tracking_metrics
from hil.loops.motion_files import case_reference
from hil.loops.recording import Recorder
from plant_emulator.plant import HydraulicArmPlant
from plant_emulator.sensors import SensorModel

RIG = "controller/scenarios/rig.toml"
SECONDS = 5.0


class IrregularLink(InProcessLink):
    """Each period lasts ``1 +- jitter`` periods, a share ``long_share`` of them 1-3 periods
    more (a stall), and a share ``repeat_share`` of the reads hand back the last sample
    (no new frame): the plant moves on meanwhile under the command held."""

    def __init__(self, *args, jitter: float, long_share: float, repeat_share: float, seed: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.jitter, self.long_share, self.repeat_share = jitter, long_share, repeat_share
        self.rng = random.Random(seed)
        self.last = None

    def read(self):
        if self.last is not None and self.rng.random() < self.repeat_share:
            return self.last
        self.last = super().read()
        return self.last

    def write(self, command):
        h = self.period_s * (1.0 + self.rng.uniform(-self.jitter, self.jitter))
        if self.rng.random() < self.long_share:
            h += self.period_s * self.rng.choice((1, 2, 3))
        self.plant.advance(command.u_v, h, max(1, round(self.substeps * h / self.period_s)))


def _rms_and_trip(**irregular):
    scenario = load_scenario(RIG)
    case = scenario.cases[0]
    controller = guarded(make_controller("ARCBF", scenario, case_reference(case, scenario)), scenario, "watch")
    plant = HydraulicArmPlant(scenario)
    link = IrregularLink(plant, SensorModel(scenario.sensors), scenario.timing.control_period_s,
                         scenario.timing.plant_substeps, **irregular)
    recorder = Recorder()
    run_lockstep(controller, link, int(round(SECONDS / link.period_s)) + 1, recorder)
    rec = recorder.finish()
    return tracking_metrics(rec["t_s"], rec.tracking_error_rad())["rms_deg"], controller.trip


@pytest.mark.parametrize("irregular", [
    dict(jitter=0.5, long_share=0.3, repeat_share=0.0),
    dict(jitter=0.3, long_share=0.15, repeat_share=0.15),
], ids=["late-and-long-periods", "and-repeated-samples"])
def test_irregular_true_time_samples_cost_the_valve_aware_law_next_to_nothing(irregular):
    regular, regular_trip = _rms_and_trip(jitter=0.0, long_share=0.0, repeat_share=0.0, seed=1)
    rms, trip = _rms_and_trip(**irregular, seed=1)
    assert regular_trip is None and trip is None
    assert rms <= 1.15 * regular, (rms, regular)
