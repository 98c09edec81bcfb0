"""What the emulator node puts on the bus: the plant measured into sensor frames, and its status.

:class:`EmulatorFrames` samples the plant through the sensor model, clips each value to
its DBC signal's range like a saturating sensor (every clip counted), and encodes the
native protocol's frames with their own alive counters: the sensor set's frames
(:mod:`hil.can.native.sensor_set`: ArmEncoder, ArmAcceleration, Pressures for the paper's
ideal set; ArmAngle, Pressures and ValveSpool on a rig's), LockstepTick and ValveStatus.
It encodes; the node sends.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import can

from hil.can.native import protocol
from hil.can.native.sensor_set import SensorSet
from plant_emulator.faults import FaultInjector
from plant_emulator.node.valve import EmulatedValve
from plant_emulator.plant import HydraulicArmPlant
from plant_emulator.sensors import SensorModel


def sensor_bounds(sensor_set: SensorSet) -> tuple[tuple[str, str, str, float, float], ...]:
    """(message, signal, channel, minimum, maximum) of every value ``sensor_set``'s frames
    carry, from the DBC."""
    db = protocol.database()
    bounds = []
    for message, signal, channel in sensor_set.signals():
        sig = db.get_message_by_name(message).get_signal_by_name(signal)
        bounds.append((message, signal, channel, float(sig.minimum), float(sig.maximum)))
    return tuple(bounds)


def receive_filters() -> list[dict[str, Any]]:
    """python-can ``can_filters`` for the frames the emulator receives (per the DBC).

    Pass them to the bus constructor (python-can-remote ignores ``set_filters`` later).
    """
    return [
        {"can_id": m.frame_id, "can_mask": 0x7FF, "extended": False}
        for m in protocol.database().messages
        if "EMULATOR" in m.receivers
    ]


class EmulatorFrames:
    """The emulator's sensor, tick and status frames (see the module docstring).

    Args:
        plant: the truth plant it measures.
        sensors: the sensor model between plant and frames.
        sensor_set: which frames carry the sample (the scenario's sensor set; the paper's
            ArmEncoder, ArmAcceleration, Pressures by default): a channel the set lacks
            puts no frame on the bus.
    """

    def __init__(self, plant: HydraulicArmPlant, sensors: SensorModel,
                 sensor_set: SensorSet | None = None, injector: FaultInjector | None = None) -> None:
        self.plant, self.sensors = plant, sensors
        self.injector = injector if injector else None
        self.sensor_set = sensor_set if sensor_set is not None else SensorSet()
        self._bounds = sensor_bounds(self.sensor_set)
        self._counter = {name: protocol.AliveCounter() for name in protocol.message_names()}
        #: Clips per sensor signal (a value beyond its DBC range).
        self.saturations = {signal: 0 for _m, signal, _c, _lo, _hi in self._bounds}
        self._sample: dict[str, dict[str, float]] = {}

    def measure(self) -> None:
        """Sample the plant now and clip each value to its signal's range (a saturating sensor)."""
        m = self.sensors.measure(self.plant)
        channels = {"q": m.q_rad, "dq": m.dq_rad_s, "ddq": m.ddq_rad_s2, "p1": m.p1_pa,
                    "p2": m.p2_pa, "ps": m.ps_pa}
        if self.sensor_set.spool:
            channels["x_v"] = self.plant.spool_position_m
        if self.injector is not None:
            self.injector.measurement(self.plant.t, channels)     # faults on purpose, before the clip
        sample: dict[str, dict[str, float]] = {}
        for message, signal, channel, lo, hi in self._bounds:
            value = channels[channel]
            if value < lo:
                value = lo
                self.saturations[signal] += 1
            elif value > hi:
                value = hi
                self.saturations[signal] += 1
            # a NaN passes and is refused by the encoder (ProtocolError)
            sample.setdefault(message, {})[signal] = value
        self._sample = sample

    def sensor_frames(self, timestamp_s: float) -> Iterator[tuple[str, can.Message]]:
        """The last measured sample as (message name, frame), the set's frames in order, each
        encoded as it is asked for (a frame that fails to encode stops the set after the
        ones before it, which are out by then).

        Raises:
            ProtocolError: a value does not encode (e.g. NaN).
        """
        c = self._counter
        injector = self.injector
        for name, values in self._sample.items():
            action = None if injector is None else injector.frame_action(self.plant.t, name)
            if action == "drop":
                continue
            if action == "repeated_counter":
                counter = (c[name].value - 1) % protocol.COUNTER_MODULUS     # the last one again
            else:
                if action == "skipped_counter":
                    c[name].next()
                counter = c[name].next()
            msg = protocol.encode(name, values, counter, timestamp_s=timestamp_s)
            if action == "bad_crc":
                msg.data[0] ^= 0xFF                                        # byte 0 is the E2E CRC
            yield name, msg

    def lockstep_tick(self, tick: int, timestamp_s: float) -> can.Message:
        """LockstepTick(tick): the sample set of period ``tick`` is out."""
        return protocol.encode_lockstep_tick(tick, self._counter["LockstepTick"].next(),
                                             timestamp_s=timestamp_s)

    def valve_status(self, valve: EmulatedValve, last_command_tick: int,
                     timestamp_s: float) -> can.Message:
        """ValveStatus of ``valve``, echoing the tick of the last taken command."""
        return protocol.encode_valve_status(valve.state, valve.fault_code, last_command_tick,
                                            self._counter["ValveStatus"].next(),
                                            timestamp_s=timestamp_s)
