"""The offline side of the :class:`~hil.loops.link.PlantLink` seam: the truth plant in process."""

from __future__ import annotations

from controller.types import Measurement, ValveCommand
from hil.loops.link import PlantTruth, SensorSample
from plant_emulator.faults import (
    FRAME_KINDS,
    FaultInjector,
    FaultSchedule,
    FaultScheduleError,
)
from plant_emulator.plant import HydraulicArmPlant
from plant_emulator.sensors import SensorModel

#: Fault kinds an offline run cannot play: they act on frames, the bus, the nodes or a device.
OFFLINE_REFUSED = frozenset({*FRAME_KINDS, "dropout", "delay", "jitter", "error_frames", "bus_off", "babbling",
                             "emulator_killed", "valve_fault", "heartbeat_loss", "emcy", "nmt_preop"})


class InProcessLink:
    """Offline link: the plant integrates one control period per command, in this process.

    With ``faults`` (a schedule, :mod:`plant_emulator.faults`), the value faults (frozen,
    bias, drift, spike, out of range), a stuck spool and a supply loss act as on the emulator;
    kinds that need frames or a bus are refused.

    The measurement has the spool position (``x_v_m``) where the valve reports it ([spool]
    enabled, as the emulator sends it). Each sample carries the plant's truth: z and theta,
    q and dq, the spool position, and ddq where the sensor set does not measure it exactly
    (an ideal accelerometer's reading is the truth; the plant's ddq costs a model evaluation
    per period otherwise).
    """

    def __init__(self, plant: HydraulicArmPlant, sensors: SensorModel, period_s: float,
                 substeps: int, faults: FaultSchedule | None = None):
        self.plant, self.sensors = plant, sensors
        self.injector = None
        if faults:
            framed = sorted({f.kind for f in faults.faults} & OFFLINE_REFUSED)
            if framed:
                raise FaultScheduleError(f"{faults.source}: {framed} act on CAN frames, the bus or a "
                                         f"device; an offline run has none (run it with hil demo --faults)")
            self.injector = FaultInjector(faults)
            self._stuck_u: float | None = None
        self.period_s, self.substeps = period_s, substeps
        self._steps = 0
        p = getattr(sensors, "params", None)          # another sensor model: no such promise
        self._accel_is_truth = (p is not None and "ddq" in p.channels
                                and p.accel_noise_rad_s2 == 0.0 and p.accel_step_rad_s2 == 0.0)
        # the valve reports its spool position where the emulator's does (a ValveSpool frame
        # with [spool] enabled, hil.can.native.sensor_set)
        self._spool_reported = plant.scenario.spool.enabled

    def read(self) -> SensorSample:
        plant = self.plant
        m = self.sensors.measure(plant)
        if self.injector is not None:
            values = {"q": m.q_rad, "dq": m.dq_rad_s, "ddq": m.ddq_rad_s2, "p1": m.p1_pa, "p2": m.p2_pa,
                      "ps": m.ps_pa}
            self.injector.measurement(plant.t, values)
            m = Measurement(q_rad=values["q"], dq_rad_s=values["dq"], ddq_rad_s2=values["ddq"],
                            p1_pa=values["p1"], p2_pa=values["p2"], ps_pa=values["ps"])
        if self._spool_reported:
            m = m._replace(x_v_m=plant.spool_position_m)
        q, dq = plant.state[0], plant.state[1]
        ddq = m.ddq_rad_s2 if self._accel_is_truth else plant.acceleration()
        return SensorSample(t_s=plant.t, measurement=m, spool_position_m=plant.spool_position_m,
                            truth=PlantTruth(z_rad=plant.z, theta=plant.true_theta, q_rad=q,
                                             dq_rad_s=dq, ddq_rad_s2=ddq,
                                             spool_position_m=plant.spool_position_m))

    def write(self, command: ValveCommand) -> None:
        self._steps += 1
        u = command.u_v
        injector = self.injector
        if injector is not None:
            t = self.plant.t
            injector.drive_plant(t, self.plant)
            if injector.spool_stuck(t):
                self._stuck_u = u if self._stuck_u is None else self._stuck_u
                u = self._stuck_u
            else:
                self._stuck_u = None
        self.plant.advance(u, self.period_s, self.substeps)
        # Keep plant time on the control grid exactly (no drift from summing sub-steps).
        self.plant.t = self._steps * self.period_s

    def close(self) -> None:
        pass

    def __enter__(self) -> InProcessLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
