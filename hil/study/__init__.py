"""The paper's study, offline: its runs, what they write, and its figures.

:mod:`.runs` lists and runs the study's and the sweep's closed loops in a process pool
(each an offline run of :mod:`hil.loops.offline`), :mod:`.report` writes ``metrics.json``
and the table, :mod:`.figures` draws the paper's Figures 3-10 and the sweep with
matplotlib, and :mod:`.reproduce` is ``hil reproduce-paper`` as one call (the study's
recording for the viewer is :func:`hil.telemetry.write_study_rrd`).

Imports allowed: controller.errors, controller.params, hil.loops.offline, hil.loops.recording,
    hil.loops.guard, hil.telemetry
Imports forbidden: can, cantools, canopen
"""
