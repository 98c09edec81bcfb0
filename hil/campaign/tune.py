"""``hil tune``: robust gains, the scenario's RMS minimised with the box of rig uncertainty as
constraints (issue 19).

The box is a set of truth plants around the scenario, as the margin map draws them
(:mod:`hil.campaign.margins`): the scenario itself, the corners of the spool's f_n x zeta x
delay grid, and arms drawn 20-50 % away as ``hil identify-bench`` draws them. A candidate is a
set of the law's tunable values (:data:`TUNABLES`: k1, k2, k3, the lumped disturbances' rates,
the estimator's process noise and pressure observer), each searched on a log scale within its
bounds. Its cost is the worst RMS of the scenario's cases (the accuracy the rig is bought for),
times a penalty where a run breaks a constraint, each the issue's aim:

* any run: saturated for more than 1 % of it, or u's power above 20 Hz above 1 %;
* the scenario's runs: mean |du| above ``max_du_mv`` (default: 5 times the PID's in the same
  case, measured first);
* the valve's corners: an RMS above a third of the PID's at the same point (the margin aim);
  the drawn arms: above the PID's (the mismatch aim); the PID is run over the box first;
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


#: The margin aim: on the valve's corners, the RMS at most this share of the PID's there.
VALVE_PID_SHARE = 1.0 / 3.0
#: The mismatch aim: on a drawn arm, no worse than the PID.
ARM_PID_SHARE = 1.0


@dataclass(frozen=True)
class BoxPoint:
    """A truth plant of the box: a label, what it sets (``plant.`` keys: the plant only), the
    aim against the PID at it (None: the scenario itself, whose RMS is the cost), and the
    cases it runs (None: every case of the tuning)."""

    label: str
    values: tuple[tuple[str, Any], ...]
    pid_share: float | None = None
    cases: tuple[str, ...] | None = None


def default_box(base: dict, first_case: str = "case1") -> list[BoxPoint]:
    """The scenario (every case), the corners of the margin map's valve box (25 and 100 Hz,
    zeta 0.5 and 1, 0 and 2 periods of delay; the slow ones) and the five arms identify-bench
    draws (seeds 1-5), these in ``first_case`` only, as the margin map and the bench run them."""
    from hil.identification.bench import DRAWN, drawn_truth_mapping

    points = [BoxPoint("the scenario", ())]
    for f, z, d in ((25.0, 0.5, 2), (25.0, 1.0, 2), (25.0, 1.0, 0), (100.0, 0.5, 0), (100.0, 1.0, 2)):
        points.append(BoxPoint(f"f_n {f:g} Hz, zeta {z:g}, delay {d}",
                               ((SPOOL_ON, True), (FN, f), (ZETA, z), (DELAY, d)),
                               VALVE_PID_SHARE, (first_case,)))
    for seed in range(1, 6):
        drawn = drawn_truth_mapping(base, seed)
        points.append(BoxPoint(f"an arm drawn with seed {seed}",
                               tuple((f"plant.{key}", get_path(drawn, key)) for key in DRAWN),
                               ARM_PID_SHARE, (first_case,)))
    return points


@dataclass
class Evaluation:
    """A candidate's cost and what made it."""

    values: dict[str, float]
    cost: float
    rms_deg: float
    """The worst RMS of the scenario's cases (the objective)."""
    worst_saturated: float
    worst_u_power_above_20hz: float
    du_mv: float
    """The largest mean |du| of the scenario's runs."""
    worst_share_of_pid: float
    """The largest RMS / the PID's over the box's other points."""
    failed: int
    broken: int
    """Runs that broke a constraint."""
    per_run: list[dict[str, Any]] = field(default_factory=list)

    @property
    def meets_constraints(self) -> bool:
        return self.failed == 0 and self.broken == 0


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
        self.box = box if box is not None else default_box(self.base, self.cases[0])
        self.cache = RowCache(cache_dir)
        self.evaluations: list[Evaluation] = []
        self.pid = self._pid_rows()
        self.max_du_mv = {case: (max_du_mv if max_du_mv is not None
                                 else PID_DU_FACTOR * self.pid[(case, self.box[0].label)]["du_mean_abs_mv"])
                          for case in self.cases}

    # ------------------------------------------------------------------ runs

    def runs_of(self, values: dict[str, float], controller: str | None = None
              ) -> list[tuple[BoxPoint, CampaignRun]]:
        design = with_values(self.base, tuple(values.items()), "tune")
        runs: list[tuple[BoxPoint, CampaignRun]] = []
        for point in self.box:
            cases = tuple(c for c in (point.cases or self.cases) if c in self.cases)
            point_runs, _ = runs_of_points(design, [point.values], cases,
                                           (controller or self.controller,), self.duration_s, False,
                                           f"tune: {point.label}")
            runs.extend((point, r) for r in point_runs)
        return runs

    def _execute(self, runs: list[CampaignRun]) -> dict[str, dict[str, Any]]:
        todo = {r.run_id: r for r in runs if r.run_id not in self.cache.rows}
        if todo:
            got: list[dict[str, Any]] = []
            self.engine.run(list(todo.values()), got.append)
            self.cache.add(got)
        return {r.run_id: self.cache.rows.get(r.run_id, {"status": "lost", "error": "no row"})
                for r in runs}

    def _pid_rows(self) -> dict[tuple[str, str], dict[str, Any]]:
        """The PID over the box: (case, point label) -> its row (the constraints' references)."""
        runs = self.runs_of({}, "PID")
        rows = self._execute([r for _, r in runs])
        out = {}
        for point, run in runs:
            row = rows[run.run_id]
            if row.get("status") != "ok":
                raise CampaignError(f"tune: the PID's run at {point.label}, {run.case} did not finish: "
                                    f"{row.get('error')}")
            out[(run.case, point.label)] = row
        return out

    # ------------------------------------------------------------------ cost

    def cost(self, values: dict[str, float], rows: dict[str, dict[str, Any]],
             runs: list[tuple[BoxPoint, CampaignRun]]) -> Evaluation:
        per_run = []
        rms = sat = hf = du = share_worst = 0.0
        failed = broken = 0
        excess = 0.0
        for point, run in runs:
            r = rows[run.run_id]
            entry = {"case": run.case, "point": point.label, **{k: r.get(k) for k in (
                "status", "rms_deg", "saturated_fraction", "u_power_above_20hz", "du_mean_abs_mv", "error")}}
            per_run.append(entry)
            if r.get("status") != "ok" or r.get("rms_deg") is None or not math.isfinite(r["rms_deg"]):
                failed += 1
                continue
            over = [max(0.0, r["saturated_fraction"] - MAX_SATURATED) / MAX_SATURATED,
                    max(0.0, r["u_power_above_20hz"] - MAX_U_POWER_ABOVE_20HZ) / MAX_U_POWER_ABOVE_20HZ]
            sat, hf = max(sat, r["saturated_fraction"]), max(hf, r["u_power_above_20hz"])
            if point.pid_share is None:                      # the scenario: the objective
                rms = max(rms, r["rms_deg"])
                du = max(du, r["du_mean_abs_mv"])
                bound = self.max_du_mv[run.case]
                over.append(max(0.0, r["du_mean_abs_mv"] - bound) / bound)
            else:
                share = r["rms_deg"] / self.pid[(run.case, point.label)]["rms_deg"]
                entry["share_of_pid"] = share
                share_worst = max(share_worst, share)
                over.append(max(0.0, share / point.pid_share - 1.0))
            broken += any(o > 0.0 for o in over)
            excess += sum(over)
        cost = FAILED_COST * failed + rms * (1.0 + PENALTY * excess)
        return Evaluation(values=values, cost=cost, rms_deg=rms, worst_saturated=sat,
                          worst_u_power_above_20hz=hf, du_mv=du, worst_share_of_pid=share_worst,
                          failed=failed, broken=broken, per_run=per_run)

    def evaluate(self, candidates: Sequence[dict[str, float]]) -> list[Evaluation]:
        """Every candidate's runs in one batch on the engine, then their costs."""
        batches = [self.runs_of(v) for v in candidates]
        rows = self._execute([r for b in batches for _, r in b])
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
            self.emit(f"  batch {generation[0]}: {len(xs)} candidates, best so far "
                      f"{describe(best)}; {time.monotonic() - start:.0f} s")
            return [e.cost for e in evals]

        x0 = [math.log10(v) for v in self.current().values()]
        differential_evolution(lambda x: self.evaluate([self.values_of(x)])[0].cost, bounds,
                               x0=x0, popsize=popsize, maxiter=maxiter, seed=seed, polish=False,
                               updating="deferred", workers=batch_map, init="latinhypercube", tol=0.0)
        return min(self.evaluations, key=lambda e: e.cost)

    def refine(self, rounds: int = 6, step: float = 2.0, shrink: float = 0.5) -> Evaluation:
        """A compass search from the best so far: every tunable up and down by ``step`` (a
        factor, on the log scale within its bounds), all 2 x N candidates one batch on the
        engine; the best that improves becomes the centre, else the step shrinks. Where the
        evolution's population is small against the box's narrow feasible region, this finds
        the nearby better points it leaves (measured on the rig scenario)."""
        best = min(self.evaluations, key=lambda e: e.cost)
        log_step = math.log10(step)
        for r in range(rounds):
            candidates = []
            for path, (lo, hi) in self.tunables.items():
                for sign in (1.0, -1.0):
                    v = dict(best.values)
                    v[path] = min(hi, max(lo, v[path] * 10.0 ** (sign * log_step)))
                    if v[path] != best.values[path]:
                        candidates.append(v)
            evals = self.evaluate(candidates)
            top = min(evals, key=lambda e: e.cost)
            if top.cost < best.cost:
                best = top
            else:
                log_step *= shrink
            self.emit(f"  refine {r + 1}: step x{10.0 ** log_step:.3g}, best {describe(best)}")
        return best


def describe(e: Evaluation) -> str:
    """One line of an evaluation."""
    return (f"cost {e.cost:.4g}: RMS {e.rms_deg:.3e} deg at the scenario, |du| {e.du_mv:.2f} mV; "
            f"over the box saturated {100 * e.worst_saturated:.1f} %, >20 Hz "
            f"{100 * e.worst_u_power_above_20hz:.2f} %, RMS {e.worst_share_of_pid:.3f} x the PID's; "
            f"{e.broken} run(s) breaking a constraint, {e.failed} failed")


def fragment_text(best: Evaluation, hand: Evaluation, tuner: Tuner) -> str:
    """The scenario fragment of the best candidate, with what it was measured to do."""
    tables: dict[str, dict[str, float]] = {}
    for path, value in best.values.items():
        table, _, key = path.rpartition(".")
        tables.setdefault(table, {})[key] = value
    bounds = ", ".join(f"{c} {b:.3g} mV" for c, b in tuner.max_du_mv.items())
    lines = [f"# hil tune --scenario {tuner.source}: the scenario's worst RMS over "
             f"{', '.join(tuner.cases)} ({tuner.duration_s:g} s runs) minimised, subject to, in every run",
             f"# of {len(tuner.box)} truth plants: saturated <= {100 * MAX_SATURATED:g} %, u power above "
             f"20 Hz <= {100 * MAX_U_POWER_ABOVE_20HZ:g} %; at the scenario mean |du| <= {bounds};",
             f"# on the valve's corners RMS <= {VALVE_PID_SHARE:.3g} x the PID's, on drawn arms <= "
             f"{ARM_PID_SHARE:g} x.",
             f"# tuned:    {describe(best)}",
             f"# as given: {describe(hand)}",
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
        return {"values": e.values, "cost": e.cost, "rms_deg": e.rms_deg, "du_mv": e.du_mv,
                "worst_saturated": e.worst_saturated, "worst_u_power_above_20hz": e.worst_u_power_above_20hz,
                "worst_share_of_pid": e.worst_share_of_pid, "broken": e.broken, "failed": e.failed,
                "runs": e.per_run}
    return {"scenario": tuner.source, "cases": list(tuner.cases), "duration_s": tuner.duration_s,
            "box": [{"label": p.label, "values": [list(v) for v in p.values], "pid_share": p.pid_share,
                     "cases": list(p.cases) if p.cases else None} for p in tuner.box],
            "tunables": {k: list(v) for k, v in tuner.tunables.items()}, "max_du_mv": tuner.max_du_mv,
            "pid": {f"{c} / {label}": {k: row.get(k) for k in ("rms_deg", "du_mean_abs_mv")}
                    for (c, label), row in tuner.pid.items()},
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
