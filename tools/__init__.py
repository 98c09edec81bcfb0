"""Developer tools run as scripts: the PID tuning (``tune_pid.py``), the vcan VM (``vcan_vm.py``),
the comparison of the rate/acceleration estimators (``compare_estimators.py``) and the
controller guard on issue 19's limit cycle (``guard_check.py``).

Imports allowed: controller.model, controller.params, hil.loops.offline, plant_emulator.plant,
    controller.errors, controller.estimation, controller.registry, controller.trajectory,
    controller.types, hil.loops.inprocess, hil.loops.lockstep
Imports forbidden: rerun
"""
