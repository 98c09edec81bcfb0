"""The control loops: read -> step -> write, the seam to the plant side, and supervision.

A loop talks to "the plant side" only through the :class:`~.link.PlantLink` seam
(:mod:`.link`): the truth plant in process (:mod:`.inprocess`) or a CAN link
(:mod:`hil.can.native`), which implements the seam without this package knowing it.
:mod:`.lockstep` runs one period per iteration (offline runs, :mod:`.offline`, and
lockstep over a bus, supervised); :mod:`.realtime` runs against absolute deadlines with
:mod:`.clock` and keeps :mod:`.timing` statistics. :mod:`.supervisor` is the state
machine (inactive, active, fault) that decides whether commands go out;
:mod:`.plausibility` refuses samples that cannot be physical;
:mod:`.recording` keeps one row per period and :mod:`.metrics` turns it into the
tracking metrics; :mod:`.motion_files` reads motion tables (CSV) and sequences (TOML); :mod:`.compiled` is the
offline loop compiled whole (issue 22; it knows the estimator's and the valve-aware law's arrays,
hence their modules). Telemetry is reached through the :class:`~.telemetry_sink.TelemetrySink`
seam only: a loop never imports Rerun or a bus.

Imports allowed: controller.errors, controller.types, controller.params, controller.registry,
    controller.trajectory, controller.motion, controller.model, controller.arc, controller.pid,
    controller.estimation, controller.valve_aware, controller.kernels, controller.jit, hil.errors,
    plant_emulator.plant,
    plant_emulator.sensors, plant_emulator.faults, plant_emulator.kernels
Imports forbidden: can, cantools, canopen, rerun
"""
