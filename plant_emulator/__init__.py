"""Stand-in for the real valve and arm: the truth plant, sensor models, and a CAN node.

The model is :mod:`.plant` (eqs. 1-19 with the truth parameters, RK4 under a zero-order
hold) and :mod:`.sensors` (what the encoder, accelerometer and transducers report); it
serves the offline loop, lockstep and real time alike. The CAN node that wraps it is the
subpackage :mod:`.node`. The model imports the controller's design model and parameters
only; nothing of ``hil``.

Imports allowed: controller.model, controller.params, controller.types, controller.errors,
    controller.jit, plant_emulator.node
Imports forbidden: can, cantools, canopen, rerun
"""
