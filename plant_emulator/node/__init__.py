"""The plant emulator as a CAN node: the truth plant behind the bus, speaking the native protocol.

:mod:`.emulator` is the node (:class:`EmulatorNode`: its loop, the command watchdog, the
heartbeat, the CAN log, statistics); :mod:`.timing` its two timing modes (lockstep, real
time); :mod:`.valve` the emulated valve's electronics (state, latched fault, recovery
policy); :mod:`.frames` what it puts on the bus (the plant measured into sensor frames,
clipped to their ranges, and its status); :mod:`.cli` the ``plant-emulator`` command line,
which with ``--rig`` runs the CANopen devices of :mod:`plant_emulator.rig` instead.

It speaks :mod:`hil.can.native` and opens buses with :mod:`hil.can.busconfig`; it knows
no controller law, loop or telemetry.

Imports allowed: controller.errors, controller.params, hil.errors, hil.can.busconfig,
    hil.can.hub, hil.can.native.protocol, hil.can.native.receiver, hil.can.native.heartbeat,
    hil.can.native.sensor_set,
    plant_emulator.plant, plant_emulator.serving, plant_emulator.sensors, plant_emulator.faults,
    hil.can.canopen.rig,
    plant_emulator.rig
Imports forbidden: rerun, canopen
"""

from plant_emulator.node.emulator import HEARTBEAT_PERIOD_S, EmulatorNode
from plant_emulator.node.frames import receive_filters
from plant_emulator.node.timing import STATUS_PERIOD_S, TIMING_MODES
from plant_emulator.node.valve import FAULT_RECOVERY_POLICIES

__all__ = ["FAULT_RECOVERY_POLICIES", "HEARTBEAT_PERIOD_S", "STATUS_PERIOD_S", "TIMING_MODES",
           "EmulatorNode", "receive_filters"]
