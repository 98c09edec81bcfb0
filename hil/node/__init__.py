"""The controller node: what ``hil run``, ``hil demo`` and ``hil bench-hil`` assemble and run.

:mod:`.options` holds the node's options (a frozen dataclass and its parser), :mod:`.run`
builds a node (scenario, controller, supervisor, telemetry, run directory) and runs it on
a bus in lockstep or real time, :mod:`.rundir` is the run directory it writes, and
:mod:`.demo` runs the plant-emulator node beside it in one process.

This is where the parts meet, so it may import every library package of ``hil`` and the
emulator's nodes (native and CANopen); nothing below it imports it.

Imports allowed: controller, hil.errors, hil.can, hil.loops, hil.telemetry, plant_emulator.node,
    plant_emulator.rig, plant_emulator.faults
Imports forbidden: canopen
"""
