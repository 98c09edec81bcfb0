"""Identification of the arm's own numbers from logged runs (``hil excite``, ``hil identify``).

:mod:`.excite` runs the excitation (:func:`controller.motion.excitation_for`) and writes its run
directory; :mod:`.fit` reads run directories' recordings (only what a rig measures: q, P1,
P2, the command and the spool position) and fits the design model's parameters by least
squares on the project's own model equations, eqs. (5)-(9) and (14)-(19).

Imports allowed: controller, hil.loops, hil.node.rundir, plant_emulator.kernels
Imports forbidden: can, cantools, canopen, rerun
"""
