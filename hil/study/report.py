"""What the study writes: ``metrics.json`` and the table of the paper's runs."""

from __future__ import annotations

import json
from pathlib import Path

from controller.params import Scenario
from hil.study.runs import RunOutcome


def write_metrics(path: Path, scenario: Scenario, study: list[RunOutcome], sweep: list[RunOutcome],
                  wall_total_s: float, jobs: int) -> dict:
    """Write metrics.json: ``runs`` (the paper's study), ``sweep`` and run information."""
    doc = {
        "scenario": scenario.name,
        "control_period_s": scenario.timing.control_period_s,
        "plant_substeps": scenario.timing.plant_substeps,
        "jobs": jobs,
        "wall_total_s": round(wall_total_s, 3),
        "runs": [o.as_json() for o in study],
        "sweep": [o.as_json() for o in sweep],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)
    return doc


def format_table(study: list[RunOutcome]) -> str:
    """The study's metrics as a fixed-width table: the tracking error (degrees), the saturated
    share, and the command's chatter (mean |du| per period in mV, the share of u's power above
    20 Hz)."""
    head = (f"{'case':<6} {'valve':<9} {'eps m':>7} {'ctrl':<6} {'max|e|':>10} {'mean|e|':>10} "
            f"{'RMS e':>10} {'max10s':>10} {'RMS10s':>10} {'sat %':>6} {'|du| mV':>8} "
            f"{'>20Hz %':>8} {'wall s':>7}")
    lines = [head, "-" * len(head)]
    nan = float("nan")
    for o in study:
        m, s = o.metrics, o.spec
        lines.append(f"{s.case:<6} {s.valve_mode:<9} {s.eps_m:7.0e} {s.controller:<6} "
                     f"{m['max_abs_deg']:10.3e} {m['mean_abs_deg']:10.3e} {m['rms_deg']:10.3e} "
                     f"{m['max_last10s_deg']:10.3e} {m['rms_last10s_deg']:10.3e} "
                     f"{100.0 * o.saturated_fraction:6.2f} {m.get('du_mean_abs_mv', nan):8.3f} "
                     f"{100.0 * m.get('u_power_above_20hz', nan):8.3f} {o.wall_s:7.2f}")
    return "\n".join(lines)
