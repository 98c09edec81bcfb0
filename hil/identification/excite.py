"""``hil excite``: a run that makes every parameter ``hil identify`` fits identifiable.

The motion is :func:`controller.motion.excitation_for`: a move to the middle of the workspace,
then a multi-sine of five frequencies (0.05 .. 1.3 Hz) within 35 % of the valve's rate and the
cylinder's acceleration, checked like any motion before it runs. The PID tracks it
(:data:`controller.motion.EXCITATION_CONTROLLER`: the model-based laws limit-cycled on arms far from
their scenario); the run directory holds the recording (``recording.arrows``) and
``metrics.json`` as ``hil run``'s do.

Here the plant is the emulator's in process (offline, lockstep at the scenario's period), with
``truth`` standing for an arm other than the scenario's. On a rig the same motion runs with
``hil run --excite`` over the bus.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from controller.motion import EXCITATION_CONTROLLER, excitation_for
from controller.params import Scenario
from hil.loops.offline import run_offline
from hil.node.rundir import RecordingWriter, RunDirectory

#: Default length of the multi-sine [s] (the move to the middle comes first).
EXCITATION_S = 40.0


def run_excitation(scenario: Scenario, out: Path, *, truth: Scenario | None = None,
                   duration_s: float = EXCITATION_S, controller: str = EXCITATION_CONTROLLER) -> Path:
    """Run the excitation offline and write its run directory under ``out``; returns it.

    Raises:
        TrajectoryError: the excitation does not fit the arm (it is checked first).
    """
    motion = excitation_for(scenario, duration_s)
    length = motion.duration_s(scenario.initial.q_rad) + 0.5
    result = run_offline(scenario, scenario.cases[0], controller, length, trajectory=motion,
                         truth=truth)
    rundir = RunDirectory.create(out, controller, "excite")
    writer = RecordingWriter(rundir.recording_path)
    writer(result.recording.data.T.copy())
    writer.close()
    rundir.write_metrics({"outcome": "completed", "kind": "excitation", "duration_s": length,
                          **{k: (v if math.isfinite(v) else None) for k, v in result.metrics.items()}})
    (rundir.path / "excitation.json").write_text(json.dumps({
        "scenario": scenario.name, "truth": None if truth is None else truth.name,
        "multisine_s": duration_s, "controller": controller}, indent=1))
    return rundir.path
