"""Sub-commands of the ``hil`` command line; each module has ``register(subparsers) -> None``.

A command is thin: its arguments, one call into the library, its output. No command
imports another: what two commands share lives in the library (:mod:`hil.node`,
:mod:`hil.benchmarks`, ...).

Imports allowed: controller.errors, controller.params, hil.errors, hil.can, hil.node,
    hil.study, hil.telemetry, hil.benchmarks, hil.campaign, hil.identification, hil.commissioning,
    plant_emulator.faults
Imports forbidden: canopen
Sibling imports: no
"""
