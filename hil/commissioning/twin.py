"""What the scenario says a rig should have measured: its plant driven by the commands that went out.

:func:`predict` replays a run's command sequence, one per control period as the loop sent
it, into the scenario's own plant (:class:`~plant_emulator.plant.HydraulicArmPlant`, the
spool, its delay, the encoder's latency and the transducers' lag included) started at rest
where the rig rested, with the sensors' noise, quantisation and calibration errors left
out. The checks (:mod:`hil.commissioning.checks`) hold the rig's samples against it: a
channel that moves the other way, twice as far, later, or like another channel is a rig
that is not the scenario.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from controller.params import Scenario
from controller.types import ValveCommand
from hil.loops.inprocess import InProcessLink
from plant_emulator.plant import HydraulicArmPlant
from plant_emulator.sensors import SensorModel

#: The channels a prediction has.
TWIN_CHANNELS = ("q_rad", "p1_pa", "p2_pa", "ps_pa", "x_v_m")


def quiet_sensors(scenario: Scenario):
    """The scenario's sensor set without noise, quantisation or calibration error (its
    latency, sample instants and lag kept): what an ideal copy of the rig's sensors reads."""
    s = scenario.sensors
    return dataclasses.replace(
        s, angle_noise_rad=0.0, angle_step_rad=0.0, rate_noise_rad_s=0.0, rate_step_rad_s=0.0,
        accel_noise_rad_s2=0.0, accel_step_rad_s2=0.0, pressure_noise_pa=0.0, pressure_step_pa=0.0,
        encoder=dataclasses.replace(s.encoder, resolution_bits=0),
        gyro=dataclasses.replace(s.gyro, bias_sigma_rad_s=0.0),
        pressure=dataclasses.replace(s.pressure, accuracy_fs=0.0))


def at_rest(scenario: Scenario, q_rad: float, p2_pa: float, *, mass_factor: float = 1.0) -> Scenario:
    """``scenario`` starting at rest at ``q_rad`` with ``p2_pa`` in the return chamber (P1 from
    the static balance), its sensors quiet, its mass times ``mass_factor``; the angle is kept
    inside the workspace and P2 inside 0 .. the supply."""
    arm = scenario.arm
    q = min(max(q_rad, arm.q_min_rad), arm.q_max_rad) if math.isfinite(q_rad) else scenario.initial.q_rad
    ps = scenario.supply.supply_pressure_pa
    p2 = min(max(p2_pa, 0.0), ps) if math.isfinite(p2_pa) else scenario.initial.p2_pa
    return dataclasses.replace(
        scenario, initial=dataclasses.replace(scenario.initial, q_rad=q, p2_pa=p2, z_rad=0.0),
        arm=dataclasses.replace(arm, mass_kg=arm.mass_kg * mass_factor),
        sensors=quiet_sensors(scenario))


def predict(scenario: Scenario, commands_v: np.ndarray) -> dict[str, np.ndarray]:
    """The quiet sensors' samples of ``scenario``'s plant under ``commands_v`` (one per period,
    sample k taken before command k acts, as the loop does); arrays by :data:`TWIN_CHANNELS`."""
    plant = HydraulicArmPlant(scenario)
    link = InProcessLink(plant, SensorModel(scenario.sensors), scenario.timing.control_period_s,
                         scenario.timing.plant_substeps)
    out = np.empty((len(commands_v), len(TWIN_CHANNELS)))
    for k, u in enumerate(commands_v):
        m = link.read().measurement
        out[k] = (m.q_rad, m.p1_pa, m.p2_pa, m.ps_pa, m.x_v_m)
        link.write(ValveCommand(float(u)))
    return {name: out[:, i] for i, name in enumerate(TWIN_CHANNELS)}
