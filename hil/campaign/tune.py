"""``hil tune``: robust gains, the worst RMS over a box of rig uncertainty minimised (issue 19).

The box is a set of truth plants around the scenario, as the margin map draws them
(:mod:`hil.campaign.margins`): the scenario itself, the corners of the spool's f_n x zeta x
delay grid, and arms off by a factor or drawn 20-50 % away as ``hil identify-bench`` draws them.
A candidate is a set of the law's tunable values (:data:`TUNABLES`: k1, k2, k3, the lumped
disturbances' rates, the estimator's process noise and pressure observer, the spool loop's
command filter), each searched on a log scale within its bounds. Its cost is the worst RMS over
every (case, box point) run, times a penalty where a run breaks a constraint:

* saturated for more than 1 % of the run, or u's power above 20 Hz above 1 %;
* mean |du| above ``max_du_mv`` (default: 5 times the PID's at the scenario, measured first);
* a run that fails (diverges, is refused) costs :data:`FAILED_COST`.

The search is SciPy's ``differential_evolution`` (seeded, deferred updating); its ``workers``
is a map that runs every candidate's runs of a generation as one batch on the campaign engine
(a local pool or Dask), so a generation costs (candidates x runs) / workers. Every row is kept
in ``--out``'s cache (Parquet parts), by run ID: the same command again, after an interruption,
replays the finished evaluations from it.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from controller.params import load_scenario_mapping, scenario_toml
from hil.campaign.engines import Engine
from hil.campaign.margins import DELAY, FN, SPOOL_ON, ZETA, scenario_mapping
from hil.campaign.spec import CampaignError, CampaignRun, get_path, runs_of_points, with_values

#: The values a tuning searches, each (scenario path, lower bound, upper bound), on a log scale.
TUNABLES: dict[str, tuple[float, float]] = {
    "arc.k1_per_s": (3.0, 100.0),
    "arc.k2_pa_s_per_rad": (5.0e6, 5.0e8),
    "arc.k3_per_s": (2.0, 100.0),
    "arc.disturbance.gamma_d1n_pa_per_rad": (1.0e8, 5.0e10),
    "arc.disturbance.gamma_d2n_per_s2": (1.0, 1.0e4),
    "estimation.jerk_rms_rad_s3": (0.1, 3.0),
    "estimation.pressure_observer_hz": (5.0, 100.0),
}
#: What else ``--tune`` may name (not searched unless asked: on the rig scenario inverting the
#: spool up to 100 Hz gave the same RMS and three times the chatter).
OPTIONAL_TUNABLES: dict[str, tuple[float, float]] = {
    "arc.valve.filter_frequency_hz": (20.0, 200.0),
    "arc.valve.spool_feedback": (0.01, 3.0),
}
#: The cost of a candidate one of whose runs failed (diverged, refused) [deg].
FAILED_COST = 10.0
#: Constraints: the most saturated share and share of u's power above 20 Hz a run may have.
MAX_SATURATED = 0.01
MAX_U_POWER_ABOVE_20HZ = 0.01
#: The chatter constraint's default: this many times the PID's mean |du| at the scenario.
PID_DU_FACTOR = 5.0
#: A constraint broken by x (its share over the limit) multiplies the cost by 1 + this x.
PENALTY = 20.0


@dataclass(frozen=True)
class BoxPoint:
    """A truth plant of the box: a label and what it sets (``plant.`` keys: the plant only)."""

    label: str
    values: tuple[tuple[str, Any], ...]


def default_box(base: dict) -> list[BoxPoint]:
    """The scenario, the corners of the margin map's valve box (25 and 100 Hz, zeta 0.5 and 1,
    0 and 2 periods of delay, the slow ones), and two arms drawn as identify-bench draws them."""
    from hil.identification.bench import DRAWN, drawn_truth_mapping

    points = [BoxPoint("the scenario", ())]
    for f, z, d in ((25.0, 0.5, 2), (25.0, 1.0, 2), (25.0, 1.0, 0), (100.0, 0.5, 0), (100.0, 1.0, 2)):
        points.append(BoxPoint(f"f_n {f:g} Hz, zeta {z:g}, delay {d}",
                               ((SPOOL_ON, True), (FN, f), (ZETA, z), (DELAY, d))))
    for seed in (3, 4):
        drawn = drawn_truth_mapping(base, seed)
        points.append(BoxPoint(f"an arm drawn with seed {seed}",
                               tuple((f"plant.{key}", get_path(drawn, key)) for key in DRAWN)))
    return points


@dataclass
class Evaluation:
    """A candidate's cost and what made it."""

    values: dict[str, float]
    cost: float
    worst_rms_deg: float
    worst_saturated: float
    worst_u_power_above_20hz: float
    worst_du_mv: float
    failed: int
    per_run: list[dict[str, Any]] = field(default_factory=list)


class RowCache:
    """Rows by run ID, kept in Parquet parts under a directory (a tuning's memory)."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.rows: dict[str, dict[str, Any]] = {}
        for part in sorted(self.directory.glob("part-*.parquet")):
            for row in pq.read_table(part).to_pylist():
                self.rows[row["run_id"]] = row
        self._next = 1 + max((int(p.stem.split("-")[1]) for p in self.directory.glob("part-*.parquet")),
                             default=0)

    def add(self, rows: Sequence[dict[str, Any]]) -> None:
        rows = [r for r in rows if r["status"] != "lost"]      # a lost run is tried again
        if not rows:
            return
        keys = ("run_id", "case", "controller", "status", "error", "rms_deg", "max_abs_deg",
                "saturated_fraction", "du_mean_abs_mv", "u_power_above_20hz",
                "spool_travel_mm_per_s")
        table = pa.Table.from_pylist([{k: r.get(k) for k in keys} for r in rows])
        path = self.directory / f"part-{self._next:06d}.parquet"
        tmp = path.with_suffix(".parquet.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, path)
        self._next += 1
        for r in rows:
            self.rows[r["run_id"]] = {k: r.get(k) for k in keys}


class Tuner:
    """The tuning of one scenario (see the module docstring).

    Args:
        scenario_ref: a shipped scenario's name or a path.
        engine: where the runs execute.
        cache_dir: the row cache.
        cases: the scenario's cases every candidate runs.
        duration_s: seconds per run.
        box: the truth plants (default :func:`default_box`).
        tunables: path -> (low, high) of what is searched (default :data:`TUNABLES`).
        max_du_mv: the chatter constraint (None: 5 x the PID's at the scenario).
    """

    def __init__(self, scenario_ref: str, engine: Engine, cache_dir: Path, *,
                 cases: tuple[str, ...] = ("case1", "case2"), duration_s: float = 8.0,
                 box: list[BoxPoint] | None = None, tunables: dict[str, tuple[float, float]] | None = None,
                 controller: str = "ARCBF", max_du_mv: float | None = None,
                 emit: Callable[[str], None] = print) -> None:
        self.base, self.source = scenario_mapping(scenario_ref)
        scenario = load_scenario_mapping(self.base, self.source)
        missing = [c for c in cases if c not in [k.name for k in scenario.cases]]
        if missing:
            raise CampaignError(f"tune: scenario {scenario.name!r} has no case(s) {missing}")
        if not scenario.arc.valve.dynamic and any(p.startswith("arc.valve.") for p in (tunables or TUNABLES)):
            tunables = {p: b for p, b in (tunables or TUNABLES).items() if not p.startswith("arc.valve.")}
        if scenario.estimation.method == "none":
            tunables = {p: b for p, b in (tunables or TUNABLES).items() if not p.startswith("estimation.")}
        self.tunables = dict(tunables or TUNABLES)
        for path, (lo, hi) in self.tunables.items():
            if not 0.0 < lo < hi:
                raise CampaignError(f"tune: {path}: bounds ({lo!r}, {hi!r}) must satisfy 0 < low < high")
        self.engine, self.emit = engine, emit
        self.cases, self.duration_s, self.controller = tuple(cases), duration_s, controller
        self.box = box if box is not None else default_box(self.base)
        self.cache = RowCache(cache_dir)
        self.evaluations: list[Evaluation] = []
        self.max_du_mv = max_du_mv if max_du_mv is not None else self._pid_du_mv()

    # ------------------------------------------------------------------ runs

    def _runs(self, values: dict[str, float], controller: str | None = None,
              box: list[BoxPoint] | None = None) -> list[CampaignRun]:
        design = with_values(self.base, tuple(values.items()), "tune")
        runs: list[CampaignRun] = []
        for point in box or self.box:
            point_runs, _ = runs_of_points(design, [point.values], self.cases,
                                           (controller or self.controller,), self.duration_s, False,
                                           f"tune: {point.label}")
            runs.extend(point_runs)
        return runs

    def _execute(self, runs: list[CampaignRun]) -> dict[str, dict[str, Any]]:
        todo = {r.run_id: r for r in runs if r.run_id not in self.cache.rows}
        if todo:
            got: list[dict[str, Any]] = []
            self.engine.run(list(todo.values()), got.append)
            self.cache.add(got)
        return {r.run_id: self.cache.rows.get(r.run_id, {"status": "lost", "error": "no row"})
                for r in runs}

    def _pid_du_mv(self) -> float:
        runs = self._runs({}, "PID", [self.box[0]])
        rows = self._execute(runs)
        du = [r.get("du_mean_abs_mv") for r in rows.values() if r.get("status") == "ok"]
        if not du:
            raise CampaignError("tune: the PID's run at the scenario failed; give --max-du-mv")
        return PID_DU_FACTOR * max(du)

    # ------------------------------------------------------------------ cost

    def cost(self, values: dict[str, float], rows: dict[str, dict[str, Any]],
             runs: list[CampaignRun]) -> Evaluation:
        per_run = []
        worst = {"rms": 0.0, "sat": 0.0, "hf": 0.0, "du": 0.0}
        failed = 0
        excess = 0.0
        for run in runs:
            r = rows[run.run_id]
            label = next((p.label for p in self.box if tuple(p.values) == run.values), "?")
            per_run.append({"case": run.case, "point": label, **{k: r.get(k) for k in (
                "status", "rms_deg", "saturated_fraction", "u_power_above_20hz", "du_mean_abs_mv", "error")}})
            if r.get("status") != "ok" or r.get("rms_deg") is None or not math.isfinite(r["rms_deg"]):
                failed += 1
                continue
            worst["rms"] = max(worst["rms"], r["rms_deg"])
            worst["sat"] = max(worst["sat"], r["saturated_fraction"])
            worst["hf"] = max(worst["hf"], r["u_power_above_20hz"])
            worst["du"] = max(worst["du"], r["du_mean_abs_mv"])
            excess += max(0.0, r["saturated_fraction"] - MAX_SATURATED) / MAX_SATURATED
            excess += max(0.0, r["u_power_above_20hz"] - MAX_U_POWER_ABOVE_20HZ) / MAX_U_POWER_ABOVE_20HZ
            excess += max(0.0, r["du_mean_abs_mv"] - self.max_du_mv) / self.max_du_mv
        cost = FAILED_COST * failed + worst["rms"] * (1.0 + PENALTY * excess)
        return Evaluation(values=values, cost=cost, worst_rms_deg=worst["rms"], worst_saturated=worst["sat"],
                          worst_u_power_above_20hz=worst["hf"], worst_du_mv=worst["du"], failed=failed,
                          per_run=per_run)

    def evaluate(self, candidates: Sequence[dict[str, float]]) -> list[Evaluation]:
        """Every candidate's runs in one batch on the engine, then their costs."""
        batches = [self._runs(v) for v in candidates]
        rows = self._execute([r for b in batches for r in b])
        out = [self.cost(v, rows, b) for v, b in zip(candidates, batches)]
        self.evaluations.extend(out)
        return out

    # ------------------------------------------------------------------ the search

    def values_of(self, x: Sequence[float]) -> dict[str, float]:
        return {path: float(10.0 ** xi) for path, xi in zip(self.tunables, x)}

    def current(self) -> dict[str, float]:
        """The scenario's own values of the tunables (clipped into the bounds)."""
        out = {}
        for path, (lo, hi) in self.tunables.items():
            v = get_path(self.base, path)
            v = float(v) if isinstance(v, (int, float)) and v else math.sqrt(lo * hi)
            out[path] = min(hi, max(lo, v))
        return out

    def search(self, *, popsize: int = 5, maxiter: int = 8, seed: int = 19) -> Evaluation:
        """differential_evolution over the tunables' log10; returns the best evaluation."""
        from scipy.optimize import differential_evolution

        bounds = [(math.log10(lo), math.log10(hi)) for lo, hi in self.tunables.values()]
        start = time.monotonic()
        generation = [0]

        def batch_map(func: Callable, xs) -> list[float]:
            xs = list(xs)
            evals = self.evaluate([self.values_of(x) for x in xs])
            best = min(self.evaluations, key=lambda e: e.cost)
            generation[0] += 1
            self.emit(f"  batch {generation[0]}: {len(xs)} candidates, best so far cost "
                      f"{best.cost:.4g} (worst RMS {best.worst_rms_deg:.3e} deg, saturated "
                      f"{100 * best.worst_saturated:.1f} %, >20 Hz {100 * best.worst_u_power_above_20hz:.2f} %, "
                      f"|du| {best.worst_du_mv:.2f} mV); {time.monotonic() - start:.0f} s")
            return [e.cost for e in evals]

        x0 = [math.log10(v) for v in self.current().values()]
        differential_evolution(lambda x: self.evaluate([self.values_of(x)])[0].cost, bounds,
                               x0=x0, popsize=popsize, maxiter=maxiter, seed=seed, polish=False,
                               updating="deferred", workers=batch_map, init="latinhypercube", tol=0.0)
        return min(self.evaluations, key=lambda e: e.cost)


def fragment_text(best: Evaluation, hand: Evaluation, tuner: Tuner) -> str:
    """The scenario fragment of the best candidate, with what it was measured to do."""
    tables: dict[str, dict[str, float]] = {}
    for path, value in best.values.items():
        table, _, key = path.rpartition(".")
        tables.setdefault(table, {})[key] = value
    lines = [f"# hil tune --scenario {tuner.source}: the worst RMS over {len(tuner.box)} truth plants x "
             f"{len(tuner.cases)} case(s) ({', '.join(tuner.cases)}), {tuner.duration_s:g} s each, minimised",
             f"# subject to saturated <= {100 * MAX_SATURATED:g} %, u power above 20 Hz <= "
             f"{100 * MAX_U_POWER_ABOVE_20HZ:g} %, mean |du| <= {tuner.max_du_mv:.3g} mV in every run.",
             f"# tuned:   worst RMS {best.worst_rms_deg:.4e} deg, saturated {100 * best.worst_saturated:.2f} %, "
             f">20 Hz {100 * best.worst_u_power_above_20hz:.3f} %, |du| {best.worst_du_mv:.3g} mV, "
             f"{best.failed} failed (cost {best.cost:.4g})",
             f"# as given: worst RMS {hand.worst_rms_deg:.4e} deg, saturated {100 * hand.worst_saturated:.2f} %, "
             f">20 Hz {100 * hand.worst_u_power_above_20hz:.3f} %, |du| {hand.worst_du_mv:.3g} mV, "
             f"{hand.failed} failed (cost {hand.cost:.4g})",
             "# the box: " + "; ".join(p.label for p in tuner.box), ""]
    for table, keys in tables.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {_toml_number(v)}" for k, v in keys.items()]
        lines.append("")
    return "\n".join(lines)


def _toml_number(v: float) -> str:
    return f"{v:.4g}" if "e" in f"{v:.4g}" or "." in f"{v:.4g}" else f"{v:.4g}.0"


def apply_fragment(base: dict, values: dict[str, float]) -> dict:
    """The scenario with the tuned values set."""
    return with_values(base, tuple(values.items()), "tune")


def report_document(best: Evaluation, hand: Evaluation, tuner: Tuner) -> dict[str, Any]:
    def ev(e: Evaluation) -> dict[str, Any]:
        return {"values": e.values, "cost": e.cost, "worst_rms_deg": e.worst_rms_deg,
                "worst_saturated": e.worst_saturated, "worst_u_power_above_20hz": e.worst_u_power_above_20hz,
                "worst_du_mv": e.worst_du_mv, "failed": e.failed, "runs": e.per_run}
    return {"scenario": tuner.source, "cases": list(tuner.cases), "duration_s": tuner.duration_s,
            "box": [{"label": p.label, "values": [list(v) for v in p.values]} for p in tuner.box],
            "tunables": {k: list(v) for k, v in tuner.tunables.items()}, "max_du_mv": tuner.max_du_mv,
            "evaluations": len(tuner.evaluations), "best": ev(best), "as_given": ev(hand)}


def write_outputs(out: Path, best: Evaluation, hand: Evaluation, tuner: Tuner,
                  scenario_out: Path | None = None) -> list[Path]:
    """The fragment (``out``), its report (``out`` with .json) and, with ``scenario_out``, the
    whole scenario with the tuned values, checked before it is written."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(fragment_text(best, hand, tuner))
    report = out.with_suffix(".json")
    report.write_text(json.dumps(report_document(best, hand, tuner), indent=1, allow_nan=True))
    written = [out, report]
    if scenario_out is not None:
        mapping = apply_fragment(tuner.base, best.values)
        load_scenario_mapping(mapping, str(scenario_out))
        Path(scenario_out).write_text(scenario_toml(mapping))
        written.append(Path(scenario_out))
    return written
