"""``hil campaign report``: the distribution of the tracking error per controller, and the worst runs.

From a campaign directory's table (:func:`hil.campaign.store.read_table`):

* per controller, the RMS and max |e| over its finished runs: p50, p95 and the worst, with
  the counts of ok, failed and lost runs;
* for ARCBF against each other controller, over the (sample, case) pairs that both ran:
  the share where ARCBF's RMS is lower (a failed run of the other counts as a win, a failed
  ARCBF as a loss) and by how much: the median and the smallest ratio of the other's RMS to
  ARCBF's;
* the five worst runs of each controller with their IDs and sampled values (failed first);
* PNG plots: the RMS against each sampled parameter, and the distribution per controller.

Everything is written to ``DIR/report/`` (``report.txt``, ``report.json``, the PNGs).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hil.campaign.spec import CONTROLLERS  # noqa: E402
from hil.campaign.store import read_plan, read_table  # noqa: E402

REPORT_DIR = "report"
COLORS = {"ARCBF": "tab:red", "ARCF": "tab:blue", "ARCB": "tab:green", "PID": "tab:gray"}
#: The controller the campaign signs off, compared with each of the others.
REFERENCE = "ARCBF"
WORST_SHOWN = 5


@dataclass(frozen=True)
class ControllerStats:
    """The error distribution of one controller's runs (degrees)."""

    controller: str
    ok: int
    failed: int
    lost: int
    rms_p50: float
    rms_p95: float
    rms_worst: float
    max_p50: float
    max_p95: float
    max_worst: float


def _percentiles(values: np.ndarray) -> tuple[float, float, float]:
    if values.size == 0:
        return math.nan, math.nan, math.nan
    p50, p95 = np.percentile(values, [50.0, 95.0])
    return float(p50), float(p95), float(values.max())


def controller_stats(rows: list[dict[str, Any]], controller: str) -> ControllerStats:
    """The distribution of ``controller``'s finished runs; a run whose error is not finite
    counts as failed."""
    mine = [r for r in rows if r["controller"] == controller]
    ok = [r for r in mine if math.isfinite(_rms_or_inf(r))]
    lost = sum(r["status"] == "lost" for r in mine)
    rms = np.array([r["rms_deg"] for r in ok])
    mx = np.array([r["max_abs_deg"] for r in ok])
    return ControllerStats(controller, len(ok), len(mine) - len(ok) - lost, lost,
                           *_percentiles(rms), *_percentiles(mx))


@dataclass(frozen=True)
class Comparison:
    """ARCBF against one other controller over the pairs both ran."""

    other: str
    pairs: int
    wins: int
    ratio_median: float
    ratio_min: float

    @property
    def share(self) -> float:
        return self.wins / self.pairs if self.pairs else math.nan


def _rms_or_inf(row: dict[str, Any]) -> float:
    v = row["rms_deg"]
    return v if row["status"] == "ok" and v is not None and math.isfinite(v) else math.inf


def compare(rows: list[dict[str, Any]], other: str) -> Comparison:
    """ARCBF against ``other`` on every (sample, case) where both have a row that is not lost."""
    ref = {(r["sample"], r["case"]): r for r in rows if r["controller"] == REFERENCE
           and r["status"] != "lost"}
    oth = {(r["sample"], r["case"]): r for r in rows if r["controller"] == other
           and r["status"] != "lost"}
    keys = sorted(set(ref) & set(oth))
    wins, ratios = 0, []
    for key in keys:
        a, b = _rms_or_inf(ref[key]), _rms_or_inf(oth[key])
        wins += a < b
        if math.isfinite(a) and math.isfinite(b) and a > 0:
            ratios.append(b / a)
    r = np.array(ratios)
    return Comparison(other, len(keys), wins, float(np.median(r)) if r.size else math.nan,
                      float(r.min()) if r.size else math.nan)


def worst_runs(rows: list[dict[str, Any]], controller: str, n: int = WORST_SHOWN) -> list[dict]:
    """The ``n`` worst runs of ``controller``: failed ones first, then by RMS."""
    mine = [r for r in rows if r["controller"] == controller and r["status"] != "lost"]
    return sorted(mine, key=lambda r: (-_rms_or_inf(r), r["run_id"]))[:n]


@dataclass(frozen=True)
class CampaignReport:
    name: str
    runs: int
    stats: tuple[ControllerStats, ...]
    comparisons: tuple[Comparison, ...]
    worst: dict[str, list[dict[str, Any]]]
    parameters: tuple[tuple[str, str], ...]
    figures: tuple[Path, ...]
    lines: tuple[str, ...]


def _fmt(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.3e}"


def _values_text(row: dict[str, Any], paths: tuple[str, ...]) -> str:
    parts = []
    for p in paths:
        v = row.get(p)
        parts.append(f"{p.split('.')[-1]}={v:.4g}" if isinstance(v, float) else f"{p.split('.')[-1]}={v}")
    return " ".join(parts)


def report_lines(report_name: str, rows: list[dict[str, Any]], stats: tuple[ControllerStats, ...],
                 comparisons: tuple[Comparison, ...], worst: dict[str, list[dict]],
                 parameters: tuple[tuple[str, str], ...]) -> list[str]:
    lines = [f"campaign {report_name!r}: {len(rows)} runs"]
    for path, dist in parameters:
        lines.append(f"  {path}: {dist}")
    lines.append("")
    lines.append(f"{'controller':<10} {'ok':>5} {'failed':>6} {'lost':>4}   "
                 f"{'RMS p50':>9} {'RMS p95':>9} {'RMS worst':>9}   "
                 f"{'max p50':>9} {'max p95':>9} {'max worst':>9}  (deg)")
    for s in stats:
        lines.append(f"{s.controller:<10} {s.ok:5d} {s.failed:6d} {s.lost:4d}   "
                     f"{_fmt(s.rms_p50):>9} {_fmt(s.rms_p95):>9} {_fmt(s.rms_worst):>9}   "
                     f"{_fmt(s.max_p50):>9} {_fmt(s.max_p95):>9} {_fmt(s.max_worst):>9}")
    if comparisons:
        lines.append("")
        lines.append(f"{REFERENCE} against each other controller, per (sample, case):")
        for c in comparisons:
            lines.append(f"  vs {c.other:<5}: {REFERENCE} lower RMS in {c.wins}/{c.pairs} "
                         f"({c.share:.1%}); RMS ratio {c.other}/{REFERENCE} median "
                         f"{c.ratio_median:.2f}, smallest {c.ratio_min:.2f}")
    paths = tuple(p for p, _ in parameters)
    for controller, runs in worst.items():
        if not runs:
            continue
        lines.append("")
        lines.append(f"worst {len(runs)} runs of {controller} (hil campaign rerun DIR ID):")
        for r in runs:
            what = f"RMS {_fmt(r['rms_deg'])} max {_fmt(r['max_abs_deg'])} deg" \
                if r["status"] == "ok" else f"FAILED {r['error']}"
            lines.append(f"  {r['run_id']} sample {r['sample']:<4} {r['case']:<6} {what}  "
                         f"{_values_text(r, paths)}")
    return lines


def _figures(rows: list[dict[str, Any]], controllers: list[str],
             parameters: tuple[tuple[str, str], ...], out: Path) -> list[Path]:
    figures = []
    ok = [r for r in rows if r["status"] == "ok" and r["rms_deg"] is not None
          and math.isfinite(r["rms_deg"]) and r["rms_deg"] > 0]
    if not ok:
        return figures
    # the distribution per controller
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, title in ((axes[0], "rms_deg", "RMS error"), (axes[1], "max_abs_deg", "max |e|")):
        data = [[r[key] for r in ok if r["controller"] == c] for c in controllers]
        keep = [(c, d) for c, d in zip(controllers, data) if d]
        ax.boxplot([d for _, d in keep], whis=(5, 95))
        ax.set_xticks(range(1, len(keep) + 1), [c for c, _ in keep])
        for i, (c, d) in enumerate(keep, start=1):
            jitter = np.random.default_rng(i).uniform(-0.15, 0.15, len(d))
            ax.scatter(i + jitter, d, s=6, alpha=0.4, color=COLORS.get(c, "k"))
        ax.set_yscale("log")
        ax.set_ylabel(f"{title} [deg]")
        ax.set_title(f"{title} per controller (whiskers p5-p95)")
    path = out / "distribution.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    figures.append(path)
    # the RMS against each sampled parameter
    if parameters:
        n = len(parameters)
        cols = min(3, n)
        nrows = math.ceil(n / cols)
        fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.4 * nrows), squeeze=False)
        for ax, (path_key, dist) in zip(axes.flat, parameters):
            values = [r.get(path_key) for r in ok]
            categorical = any(isinstance(v, str | bool) for v in values)
            cats = sorted({str(v) for v in values}) if categorical else []
            for c in controllers:
                mine = [r for r in ok if r["controller"] == c]
                if not mine:
                    continue
                if categorical:
                    x = np.array([cats.index(str(r.get(path_key))) for r in mine], dtype=float)
                    x += np.random.default_rng(len(mine)).uniform(-0.2, 0.2, x.size)
                else:
                    x = np.array([r.get(path_key) for r in mine], dtype=float)
                ax.scatter(x, [r["rms_deg"] for r in mine], s=8, alpha=0.6,
                           color=COLORS.get(c, "k"), label=c)
            if categorical:
                ax.set_xticks(range(len(cats)), cats)
            elif dist.startswith("log-uniform"):
                ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(path_key)
            ax.set_ylabel("RMS error [deg]")
            ax.set_title(dist, fontsize=8)
        for ax in list(axes.flat)[n:]:
            ax.axis("off")
        axes.flat[0].legend(fontsize=7)
        path = out / "rms_vs_parameters.png"
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        figures.append(path)
    return figures


def _finite(obj: Any) -> Any:
    """``obj`` with every non-finite float as None (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def make_report(directory: Path, *, figures: bool = True) -> CampaignReport:
    """Compute the report of the campaign in ``directory`` and write it to ``DIR/report/``.

    Raises:
        CampaignError: not a campaign directory, or nothing has finished yet.
    """
    directory = Path(directory)
    plan = read_plan(directory)
    rows = read_table(directory).to_pylist()
    present = {r["controller"] for r in rows}
    controllers = [c for c in CONTROLLERS if c in present]
    stats = tuple(controller_stats(rows, c) for c in controllers)
    comparisons = tuple(compare(rows, c) for c in controllers if c != REFERENCE) \
        if REFERENCE in present else ()
    worst = {c: worst_runs(rows, c) for c in controllers}
    out = directory / REPORT_DIR
    out.mkdir(exist_ok=True)
    lines = report_lines(plan.name, rows, stats, comparisons, worst, plan.parameters)
    if len(rows) < len(plan.runs):
        lines.insert(1, f"  ({len(plan.runs) - len(rows)} of {len(plan.runs)} runs have not finished)")
    paths = tuple(_figures(rows, controllers, plan.parameters, out)) if figures else ()
    (out / "report.txt").write_text("\n".join(lines) + "\n")
    doc = {"name": plan.name, "runs": len(rows), "planned": len(plan.runs),
           "controllers": [s.__dict__ for s in stats],
           "comparisons": [{**c.__dict__, "share": c.share} for c in comparisons],
           "worst": {c: [r["run_id"] for r in w] for c, w in worst.items()}}
    (out / "report.json").write_text(json.dumps(_finite(doc), indent=1, allow_nan=False))
    return CampaignReport(plan.name, len(rows), stats, comparisons, worst, plan.parameters, paths,
                          tuple(lines))
