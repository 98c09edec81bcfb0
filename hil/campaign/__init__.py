"""Robustness campaigns: many offline runs over sampled truths, on this machine or a Dask cluster.

:mod:`.spec` loads a campaign file (a base scenario, cases, controllers, distributions over
dotted scenario keys) and draws its Latin-hypercube samples into runs, each with a stable ID;
:mod:`.execute` is one run (the unit of work of every engine); :mod:`.engines` runs them in a
local process pool or on a ``dask.distributed`` cluster; :mod:`.store` journals the results
to Parquet as they finish and consolidates the table; :mod:`.runner` is ``hil campaign run``
(resume, retries, progress); :mod:`.report` is ``hil campaign report``; :mod:`.rerun` replays
one run with its telemetry; :mod:`.bench` measures the engines' overhead and scaling;
:mod:`.margins` is ``hil margins`` (the stability-margin map) and :mod:`.tune` ``hil tune``
(robust gains), both on the same engines.

Imports allowed: controller.errors, controller.params, controller.trajectory, controller.motion,
    hil.loops.offline, hil.loops.motion_files, hil.loops.metrics,
    hil.identification.bench,
    hil.telemetry
Imports forbidden: can, cantools, canopen
"""
