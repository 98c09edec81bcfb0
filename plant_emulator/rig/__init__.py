"""The plant emulator as the rig's CANopen devices (``plant-emulator --rig FILE``).

Every node of a rig file becomes a :class:`canopen.LocalNode` built from the same EDS the
controller reads (its SDO server, object dictionary and EMCY producer), played by
:mod:`.devices`: the CiA 408 valve (its state machine, pure, in :mod:`.valve`), the CiA
406 encoder and the CiA 404 transducers, each converting the truth plant's measured
values into its own units. :mod:`.node` is the loop: it receives, serves SDO and NMT,
answers each SYNC with the synchronous transmit PDOs, and advances the plant one period
per SYNC (lockstep) or with the wall clock (real time).

Imports allowed: controller.errors, controller.params, controller.types, hil.errors,
    hil.can.busconfig, hil.can.canopen, plant_emulator.plant, plant_emulator.serving,
    plant_emulator.sensors, plant_emulator.faults
Imports forbidden: rerun, cantools
"""

from plant_emulator.rig.node import RigEmulatorNode

__all__ = ["RigEmulatorNode"]
