"""Commissioning: before any ARC run, a few small valve pulses tell whether the rig is the scenario.

:mod:`~hil.commissioning.program` is the pulse program (the controller's ``step``
contract, run by the node's loops over either protocol); :mod:`~hil.commissioning.twin`
what the scenario's plant would have measured under the same commands;
:mod:`~hil.commissioning.checks` the verdicts (polarity, channel assignment, scale,
supply, the gravity balance, latency, the spool's dynamics); :mod:`~hil.commissioning.fixes`
a corrected rig file or scenario fragment where a fix is unambiguous;
:mod:`~hil.commissioning.report` the report (JSON and a figure) in the run directory;
:mod:`~hil.commissioning.run` ``hil commission`` end to end.

Imports allowed: controller, hil.errors, hil.loops, hil.node, hil.can.canopen.rig, plant_emulator.plant,
    plant_emulator.sensors, plant_emulator.faults
Imports forbidden: canopen, rerun
"""
