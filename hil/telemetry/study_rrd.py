"""The study's recording: every run of ``hil reproduce-paper`` in one ``.rrd``, overlaid by case."""

from __future__ import annotations

import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from hil.telemetry import blueprint as layout
from hil.telemetry.table import COL_T, COL_TICK, RECORDING_COLUMNS


def table_from_recording(recording: Any, period_s: float) -> np.ndarray:
    """A :class:`hil.loops.recording.Recording` in the writer's row layout; tick = t / period."""
    cols = []
    for name in RECORDING_COLUMNS:
        if name is None:
            cols.append(np.rint(recording["t_s"] / period_s))
        else:
            cols.append(recording[name])
    return np.stack(cols, axis=1).astype(float)


def write_study_rrd(path: Path, outcomes: Iterable[Any], scenario: Any, *,
                    name: str = "paper", every_tracking: int = 2, every: int = 10) -> Path:
    """One recording of a study's runs (:class:`hil.study.runs.RunOutcome` with recordings).

    Each run goes under ``/CASE/epsEPS/CONTROLLER`` with the run layout (no 3D arm), its
    saturation onsets and a summary as events; the blueprint overlays the controllers of
    each (case, eps). q, q_d and e keep every ``every_tracking``-th row of the outcome's
    recording (2 ms in the study, whose recordings have 1 ms rows), the other series every
    ``every``-th (10 ms), and saturation is found on every row: the 12 runs of 20 s take
    about 30 MB. Written with a footer; ``.rbl`` beside it.
    """
    import rerun as rr

    from hil.telemetry.entities import CONTROLLER_COLORS, EntityWriter

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    runs = [o for o in outcomes if o.recording is not None and len(o.recording)]
    groups: list[tuple[str, str]] = []
    controllers: list[str] = []
    for o in runs:
        g = (o.spec.case, layout.eps_label(o.spec.eps_m))
        if g not in groups:
            groups.append(g)
        if o.spec.controller not in controllers:
            controllers.append(o.spec.controller)
    blueprint = layout.study_blueprint(groups, controllers)
    rec = rr.RecordingStream(layout.APPLICATION_ID, recording_id=uuid.uuid4().hex)
    try:
        rec.set_sinks(rr.FileSink(str(path), write_footer=True))
        rec.send_recording_name(name)
        rec.send_blueprint(blueprint)
        period = scenario.timing.control_period_s
        ratio = scenario.cylinder.area2_m2 / scenario.cylinder.area1_m2
        for o in runs:
            s = o.spec
            run_scenario = scenario.with_valve(s.eps_m, s.valve_mode)
            w = EntityWriter(rec, f"/{s.case}/{layout.eps_label(s.eps_m)}/{s.controller}",
                             spool_gain_m_per_v=scenario.valve.spool_gain_m_per_v,
                              geometry=None, area_ratio=ratio, label=s.controller,
                              color=CONTROLLER_COLORS.get(s.controller),
                              theta_bounds=None if s.controller == "PID" else
                              (scenario.arc.theta_min, scenario.arc.theta_max))
            if s.controller != "PID":
                w.truth_theta = run_scenario.truth.theta(run_scenario.valve)
            w.log_static()
            table = table_from_recording(o.recording, period)
            w.send_tracking(table[::every_tracking])
            w.saturation(table)
            w.send_table(table[::every], tracking=False, saturation=False)
            w.last_t, w.last_tick = float(table[-1, COL_T]), int(table[-1, COL_TICK])
            w.finish()
            m = o.metrics
            summary = (f"{s.label()}: RMS e = {m['rms_deg']:.4g} deg, max |e| = "
                       f"{m['max_abs_deg']:.4g} deg, saturated {o.saturated_fraction:.1%} of the periods")
            w.events.append((w.last_t, summary, "INFO"))
            w.send_events(w.events)
        rec.flush(timeout_sec=60.0)
    finally:
        rec.disconnect()
    blueprint.save(layout.APPLICATION_ID, str(path.with_suffix(".rbl")))
    return path
