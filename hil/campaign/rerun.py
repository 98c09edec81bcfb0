"""``hil campaign rerun DIR ID``: one run of a campaign again, exactly, with its telemetry.

The run's scenario is rebuilt from ``plan.json`` (its ID is checked against the rebuilt
specification), run offline with Rerun telemetry into ``DIR/reruns/ID/telemetry.rrd``, and its
metrics are compared with the campaign table's row, which they must equal to the last digit
(the runs are deterministic). ``viewer`` then opens the recording in the Rerun viewer.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from controller.params import load_scenario_mapping
from hil.campaign.execute import METRIC_KEYS, TRACKING_METRIC_KEYS
from hil.campaign.store import read_plan, read_table
from hil.loops.offline import run_offline
from hil.telemetry import TelemetryConfig, open_telemetry

RERUNS_DIR = "reruns"


@dataclass(frozen=True)
class RerunResult:
    run_id: str
    metrics: dict[str, float]
    table_metrics: dict[str, float] | None
    rrd_path: Path

    @property
    def matches(self) -> bool | None:
        """Whether every metric equals the table's (None: the table has no finished row)."""
        if self.table_metrics is None:
            return None
        return all(_same(self.metrics[k], self.table_metrics[k]) for k in self.compared_keys)

    @property
    def compared_keys(self) -> tuple[str, ...]:
        """The metrics the table has (a table written before the command metrics has none)."""
        table = self.table_metrics or {}
        return tuple(k for k in METRIC_KEYS if k in TRACKING_METRIC_KEYS or table.get(k) is not None)


def _same(a: float | None, b: float | None) -> bool:
    a = math.nan if a is None else a
    b = math.nan if b is None else b
    return a == b or (math.isnan(a) and math.isnan(b))


def rerun(directory: Path, run_id: str, *, viewer: bool = False,
          emit: Callable[[str], None] = print) -> RerunResult:
    """Run ``run_id`` of the campaign in ``directory`` again (see the module docstring).

    Raises:
        CampaignError: no such run, or the plan was changed. TelemetryError: the viewer.
    """
    directory = Path(directory)
    plan = read_plan(directory)
    run = plan.run(run_id)
    scenario = load_scenario_mapping(run.mapping, f"run {run.run_id}")
    out = directory / RERUNS_DIR / run.run_id
    out.mkdir(parents=True, exist_ok=True)
    rrd = out / "telemetry.rrd"
    values = ", ".join(f"{path} = {value!r}" for path, value in run.values)
    emit(f"rerun {run.label()}: {values or 'the base scenario'}")
    telemetry = open_telemetry(TelemetryConfig(rrd_path=rrd), name=f"campaign {plan.name} {run.run_id}",
                               scenario=scenario,
                               description=f"campaign {plan.name!r}, run {run.label()}: {values}")
    with telemetry:
        result = run_offline(scenario, scenario.case(run.case), run.controller, run.duration_s,
                             telemetry=telemetry,
                             truth=(load_scenario_mapping(run.plant_mapping, f"run {run.run_id} (the plant)")
                                    if run.plant_mapping is not None else None))
    metrics = {k: float(result.metrics[k]) for k in METRIC_KEYS}
    row = next((r for r in read_table(directory).to_pylist() if r["run_id"] == run.run_id), None)
    table = {k: row.get(k) for k in METRIC_KEYS} if row is not None and row["status"] != "lost" else None
    outcome = RerunResult(run.run_id, metrics, table, rrd)
    (out / "metrics.json").write_text(json.dumps(
        {"run_id": run.run_id, "metrics": {k: v if math.isfinite(v) else None for k, v in metrics.items()},
         "matches_table": outcome.matches}, indent=1))
    emit(f"  RMS {metrics['rms_deg']:.6e} deg, max |e| {metrics['max_abs_deg']:.6e} deg; "
         f"telemetry {rrd}")
    if outcome.matches is None:
        emit("  the campaign table has no finished row of this run to compare with")
    elif outcome.matches:
        emit("  the same metrics as the campaign table, to the last digit")
    else:
        diffs = ", ".join(f"{k} {metrics[k]!r} against {table[k]!r}" for k in outcome.compared_keys
                          if not _same(metrics[k], table[k]))
        emit(f"  DIFFERENT from the campaign table: {diffs}")
    if viewer:
        from hil.telemetry.viewer import review
        review(rrd, emit=emit)
    return outcome
