"""Benchmarks that print ratios measured in one run (absolute timings here are noisy).

:mod:`.offline` is ``hil benchmark``: the controller's compute per step against the
control period, the closed loop's real-time factor and telemetry's cost, offline.
:mod:`.realtime` is ``hil bench-hil``: the real-time loop at 1 kHz over the two-process
loopback hub against the emulator in a second process, with telemetry on and off in
alternate blocks of one run.

Imports allowed: controller, hil.errors, hil.can, hil.loops, hil.node, hil.telemetry,
    hil.campaign.execute, hil.campaign.spec, plant_emulator.plant, plant_emulator.sensors
Imports forbidden: canopen
"""
