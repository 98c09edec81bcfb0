"""``hil margins``: the stability-margin map of a scenario's controllers (issue 19).

A rig's valve and arm are never quite the file's. The map runs each controller against truth
plants around the scenario, the controller keeping the scenario as its design model:

* the valve the rig really has: the spool's natural frequency, damping and transport delay
  (``[spool]``, the truth's valve), on a grid and, with ``random``, at points drawn in the box;
* the arm's mismatch, one key at a time by a factor: the inertia, the mass, the viscous
  friction, the bulk modulus and the valve's flow gain (``plant.`` keys: the plant only);
* arms drawn as ``hil identify-bench`` draws them (every drawn key 20-50 % up or down, by seed):
  the mismatch aim is no limit cycle there (saturated < 1 %, u's power above 20 Hz < 1 %)
  and an RMS no worse than the PID's.

Sample 0 is the scenario as it is: each controller's nominal point. A point lies inside a
controller's region when the run is saturated for at most :data:`MAX_SATURATED` of its periods
and its RMS is at most :data:`MAX_RMS_RATIO` times the nominal one. The runs go through the
campaign engine (:mod:`hil.campaign.engines`: a local pool or Dask) into a campaign directory,
resumable like any campaign; the map is ``margins.parquet`` (a row per point and controller,
with the derived columns) and ``margins.png`` (per controller, the RMS ratio to nominal over
f_n x delay for each damping, and over key x factor for the arm, crossed where outside).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from controller.errors import ConfigError
from controller.params import load_scenario_mapping, with_motion_paths_resolved
from hil.campaign.engines import Engine
from hil.campaign.runner import CampaignSummary, run_campaign
from hil.campaign.spec import (
    CONTROLLERS,
    Campaign,
    CampaignError,
    Choice,
    Parameter,
    get_path,
    latin_hypercube,
    runs_of_points,
    shipped_scenario_path,
)

#: Inside a controller's region: saturated at most this share of the run ...
MAX_SATURATED = 0.01
#: ... and an RMS at most this many times its nominal RMS.
MAX_RMS_RATIO = 2.0
#: The margin aim against the PID: the ARC variants' RMS at most this share of the PID's.
PID_RMS_SHARE = 1.0 / 3.0

FN, ZETA, DELAY = "spool.natural_frequency_hz", "spool.damping_ratio", "spool.transport_delay_periods"
SPOOL_ON = "spool.enabled"
#: The arm's mismatch: (parameter path, the scenario key it scales, its name in the map).
ARM_KEYS = (("plant.arm.inertia_kg_m2", "arm.inertia_kg_m2", "inertia"),
            ("plant.arm.mass_kg", "arm.mass_kg", "mass"),
            ("truth.sigma2_nm_s_per_rad", "truth.sigma2_nm_s_per_rad", "friction sigma2"),
            ("truth.bulk_modulus_pa", "truth.bulk_modulus_pa", "bulk modulus"),
            ("plant.valve.flow_gain_m2_per_s_sqrt_pa", "valve.flow_gain_m2_per_s_sqrt_pa", "flow gain k_q"))
#: The keys an identify-bench arm draws beyond :data:`ARM_KEYS` (every point sets them too).
DRAWN_EXTRA = (("truth.sigma0_nm_per_rad", "truth.sigma0_nm_per_rad"),
               ("truth.leakage_m3_per_s_pa", "truth.leakage_m3_per_s_pa"))
#: The mismatch aim against the PID on a drawn arm: no worse.
DRAWN_PID_SHARE = 1.0
#: What kind of point a row is: the scenario itself, the valve grid, the box drawn, the arm by a
#: factor, an arm drawn as identify-bench draws them.
KINDS = ("nominal", "valve", "random", "arm", "drawn")


@dataclass(frozen=True)
class MarginAxes:
    """The points of a map: the valve grid, random points in its box, the arm's factors."""

    natural_frequency_hz: tuple[float, ...] = (25.0, 35.0, 50.0, 70.0, 100.0)
    damping_ratio: tuple[float, ...] = (0.5, 0.7, 1.0)
    delay_periods: tuple[int, ...] = (0, 1, 2)
    arm_factors: tuple[float, ...] = (0.6, 0.8, 1.25, 1.5)
    random_points: int = 0
    seed: int = 19
    drawn_seeds: tuple[int, ...] = (1, 2, 3, 4, 5)

    def check(self) -> None:
        """Raises CampaignError on an empty or out-of-range axis."""
        for name, values, lo in (("natural frequency", self.natural_frequency_hz, 0.0),
                                 ("damping", self.damping_ratio, 0.0),
                                 ("arm factor", self.arm_factors, 0.0)):
            if any(not (math.isfinite(v) and v > lo) for v in values):
                raise CampaignError(f"margins: every {name} must be > {lo:g}, got {list(values)}")
        if any(d < 0 for d in self.delay_periods):
            raise CampaignError(f"margins: delays must be >= 0 periods, got {list(self.delay_periods)}")
        if not (self.natural_frequency_hz and self.damping_ratio and self.delay_periods):
            raise CampaignError("margins: the valve grid needs at least one value on each axis")
        if self.random_points < 0:
            raise CampaignError(f"margins: random points must be >= 0, got {self.random_points}")


@dataclass
class MarginPoint:
    """One point of the map: its kind, what it sets, and the values of every parameter."""

    kind: str
    label: str
    values: tuple[tuple[str, Any], ...]


def scenario_mapping(ref: str) -> tuple[dict, str]:
    """(the parsed scenario, its path) of a shipped scenario's name or a file's path.

    Raises:
        CampaignError: unreadable, not TOML, or not a valid scenario.
    """
    path = shipped_scenario_path(ref) if "/" not in ref and not ref.endswith(".toml") else None
    path = path or Path(ref).resolve()
    try:
        mapping = with_motion_paths_resolved(tomllib.loads(Path(path).read_text(encoding="utf-8")),
                                             Path(path).parent)
        load_scenario_mapping(mapping, str(path))
    except OSError as exc:
        raise CampaignError(f"margins: cannot read scenario {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"margins: {path} is not valid TOML: {exc}") from exc
    except ConfigError as exc:
        raise CampaignError(f"margins: {exc}") from exc
    return mapping, str(path)


def margin_points(base: dict, axes: MarginAxes) -> list[MarginPoint]:
    """Every point of the map, sample 0 the scenario itself. Every point sets every
    parameter (the valve keys, the spool on, each arm key), so the table has one column each."""
    axes.check()
    scenario = load_scenario_mapping(base, "margins")
    spool = scenario.spool
    nominal_valve = ((SPOOL_ON, spool.enabled), (FN, spool.natural_frequency_hz),
                     (ZETA, spool.damping_ratio), (DELAY, spool.transport_delay_periods))
    arm_nominal = tuple((path, float(get_path(base, key))) for path, key, _ in ARM_KEYS) + \
        tuple((path, float(get_path(base, key))) for path, key in DRAWN_EXTRA)
    points = [MarginPoint("nominal", "the scenario", nominal_valve + arm_nominal)]
    for z in axes.damping_ratio:
        for d in axes.delay_periods:
            for f in axes.natural_frequency_hz:
                points.append(MarginPoint(
                    "valve", f"f_n {f:g} Hz, zeta {z:g}, delay {d}",
                    ((SPOOL_ON, True), (FN, float(f)), (ZETA, float(z)), (DELAY, int(d))) + arm_nominal))
    if axes.random_points:
        u = latin_hypercube(3, axes.random_points, axes.seed)
        f_lo, f_hi = min(axes.natural_frequency_hz), max(axes.natural_frequency_hz)
        z_lo, z_hi = min(axes.damping_ratio), max(axes.damping_ratio)
        d_lo, d_hi = min(axes.delay_periods), max(axes.delay_periods)
        for a, b, c in u:
            f = float(f_lo * (f_hi / f_lo) ** a)           # log-uniform in f_n
            z = float(z_lo + b * (z_hi - z_lo))
            d = int(d_lo + min(d_hi - d_lo, int(c * (d_hi - d_lo + 1))))
            points.append(MarginPoint("random", f"f_n {f:.1f} Hz, zeta {z:.2f}, delay {d} (drawn)",
                                      ((SPOOL_ON, True), (FN, f), (ZETA, z), (DELAY, d)) + arm_nominal))
    for i, (path, _key, name) in enumerate(ARM_KEYS):
        for k in axes.arm_factors:
            values = list(arm_nominal)
            values[i] = (path, arm_nominal[i][1] * k)
            points.append(MarginPoint("arm", f"{name} x {k:g}", nominal_valve + tuple(values)))
    if axes.drawn_seeds:
        from hil.identification.bench import drawn_truth_mapping

        keys = [(path, key) for path, key, _ in ARM_KEYS] + list(DRAWN_EXTRA)
        for seed in axes.drawn_seeds:
            drawn = drawn_truth_mapping(base, seed)
            values = tuple((path, float(get_path(drawn, key))) for path, key in keys)
            points.append(MarginPoint("drawn", f"an arm drawn with seed {seed}", nominal_valve + values))
    return points


def margin_campaign(scenario_ref: str, axes: MarginAxes, *, case: str = "case1",
                    controllers: tuple[str, ...] = ("ARCBF", "PID"),
                    duration_s: float = 10.0) -> tuple[Campaign, list[MarginPoint]]:
    """The map's runs as a campaign (its directory resumable as any campaign's).

    Raises:
        CampaignError: an unknown scenario, case or controller, or a point that fails its checks.
    """
    bad = [c for c in controllers if c not in CONTROLLERS]
    if bad or not controllers:
        raise CampaignError(f"margins: controllers {bad or '(none)'}; choose from {list(CONTROLLERS)}")
    if not 0.0 < duration_s <= 3600.0:
        raise CampaignError(f"margins: duration {duration_s!r} s must be in (0, 3600]")
    base, path = scenario_mapping(scenario_ref)
    scenario = load_scenario_mapping(base, path)
    if case not in [c.name for c in scenario.cases]:
        raise CampaignError(f"margins: scenario {scenario.name!r} has no case {case!r}; it has "
                            f"{[c.name for c in scenario.cases]}")
    points = margin_points(base, axes)
    paths = [p for p, _ in points[0].values]
    parameters = tuple(Parameter(p, Choice(tuple(sorted({dict(pt.values)[p] for pt in points},
                                                        key=lambda v: (str(type(v)), v)))))
                       for p in paths)
    runs, duplicates = runs_of_points(base, [pt.values for pt in points], (case,), tuple(controllers),
                                      duration_s, False, f"margins of {path}")
    campaign = Campaign(name="margins", source=f"hil margins --scenario {scenario_ref}",
                        scenario_source=path, base_mapping=base, cases=(case,),
                        controllers=tuple(controllers), samples=len(points), seed=axes.seed,
                        duration_s=duration_s, within_theta_bounds=False, parameters=parameters,
                        runs=tuple(runs), duplicate_samples=duplicates)
    return campaign, points


# ------------------------------------------------------------------------------ the map


@dataclass
class ControllerMargins:
    """One controller's map, summed up."""

    controller: str
    nominal_rms_deg: float
    points: int
    inside: int
    worst_saturated: float
    worst_ratio: float
    worst_label: str
    worst_u_power_above_20hz: float
    max_share_of_pid: float = math.nan
    """The largest RMS / the PID's RMS at the same point of the valve's box (NaN without a PID run)."""
    share_label: str = ""
    drawn_points: int = 0
    drawn_worst_saturated: float = math.nan
    drawn_worst_u_power_above_20hz: float = math.nan
    drawn_max_share_of_pid: float = math.nan
    """On the drawn arms: the largest saturated share, u's power above 20 Hz, RMS / the PID's."""


@dataclass
class MarginMap:
    rows: list[dict[str, Any]]
    summaries: list[ControllerMargins]
    figure: Path | None = None
    table: Path | None = None
    lines: list[str] = field(default_factory=list)


def analyse(table: pa.Table, points: list[MarginPoint]) -> MarginMap:
    """The map's rows (a row per point and controller with the derived columns) and summaries."""
    rows = table.to_pylist()
    # a point the same as an earlier one ran once (the campaign drops repeats): it shares its rows
    have = {r["sample"] for r in rows}
    first: dict[tuple, int] = {}
    for i, point in enumerate(points):
        key = tuple(point.values)
        if i not in have and key in first:
            rows += [{**r, "sample": i} for r in rows if r["sample"] == first[key]]
        first.setdefault(key, i)
    nominal = {r["controller"]: r["rms_deg"] for r in rows if r["sample"] == 0}
    pid = {r["sample"]: r["rms_deg"] for r in rows if r["controller"] == "PID"}
    out = []
    for r in rows:
        point = points[r["sample"]]
        nom = nominal.get(r["controller"], math.nan)
        rms = r["rms_deg"] if r["rms_deg"] is not None else math.nan
        sat = r["saturated_fraction"] if r["saturated_fraction"] is not None else math.nan
        ratio = rms / nom if nom and math.isfinite(nom) else math.nan
        inside = r["status"] == "ok" and sat <= MAX_SATURATED and ratio <= MAX_RMS_RATIO
        p = pid.get(r["sample"])
        out.append({**r, "kind": point.kind, "label": point.label, "rms_ratio_to_nominal": ratio,
                    "inside": bool(inside),
                    "rms_share_of_pid": rms / p if p and math.isfinite(rms) else math.nan})
    summaries = []
    for ctrl in dict.fromkeys(r["controller"] for r in out):
        mine = [r for r in out if r["controller"] == ctrl]
        worst = max(mine, key=lambda r: (-1.0 if math.isnan(r["rms_ratio_to_nominal"]) else 0.0,
                                         _nan_high(r["rms_ratio_to_nominal"])))
        shares = [r for r in mine if math.isfinite(r["rms_share_of_pid"]) and r["kind"] in
                  ("nominal", "valve", "random")] if ctrl != "PID" else []
        top = max(shares, key=lambda r: r["rms_share_of_pid"]) if shares else None
        drawn = [r for r in mine if r["kind"] == "drawn"]
        summaries.append(ControllerMargins(
            controller=ctrl, nominal_rms_deg=nominal.get(ctrl, math.nan), points=len(mine),
            inside=sum(r["inside"] for r in mine),
            worst_saturated=max(_nan_high(r["saturated_fraction"]) for r in mine),
            worst_ratio=_nan_high(worst["rms_ratio_to_nominal"]), worst_label=worst["label"],
            worst_u_power_above_20hz=max(_nan_high(r.get("u_power_above_20hz")) for r in mine),
            max_share_of_pid=top["rms_share_of_pid"] if top else math.nan,
            share_label=top["label"] if top else "",
            drawn_points=len(drawn),
            drawn_worst_saturated=max((_nan_high(r["saturated_fraction"]) for r in drawn), default=math.nan),
            drawn_worst_u_power_above_20hz=max((_nan_high(r.get("u_power_above_20hz")) for r in drawn),
                                               default=math.nan),
            drawn_max_share_of_pid=max((_nan_high(r["rms_share_of_pid"]) for r in drawn
                                        if ctrl != "PID"), default=math.nan)))
    return MarginMap(rows=out, summaries=summaries)


def _nan_high(x: float | None) -> float:
    """NaN or None (a failed run) counts as the worst."""
    return math.inf if x is None or (isinstance(x, float) and math.isnan(x)) else x


#: Chatter in a run: u's power above 20 Hz at most this share (the aim everywhere).
MAX_U_POWER_ABOVE_20HZ = 0.01


def aims_missed(s: ControllerMargins) -> list[str]:
    """The margin aims an ARC variant's map misses (none for the PID: it is the yardstick):
    saturated at most 1 % and u's power above 20 Hz at most 1 % at every point, an RMS at most
    a third of the PID's over the valve's box and no worse than the PID's on a drawn arm. The
    region (within twice the nominal RMS) describes the map; it is not an aim."""
    if s.controller == "PID":
        return []
    missed = []
    if s.worst_saturated > MAX_SATURATED or (s.drawn_points and s.drawn_worst_saturated > MAX_SATURATED):
        missed.append(f"saturated above {100 * MAX_SATURATED:g} %")
    if (s.worst_u_power_above_20hz > MAX_U_POWER_ABOVE_20HZ
            or (s.drawn_points and s.drawn_worst_u_power_above_20hz > MAX_U_POWER_ABOVE_20HZ)):
        missed.append(f"u's power above 20 Hz above {100 * MAX_U_POWER_ABOVE_20HZ:g} %")
    if math.isfinite(s.max_share_of_pid) and s.max_share_of_pid > PID_RMS_SHARE:
        missed.append(f"RMS above {PID_RMS_SHARE:.3f} x the PID's in the valve's box")
    if math.isfinite(s.drawn_max_share_of_pid) and s.drawn_max_share_of_pid > DRAWN_PID_SHARE:
        missed.append("RMS above the PID's on a drawn arm")
    return missed


def summary_lines(m: MarginMap) -> list[str]:
    lines = [f"inside a region: saturated <= {100 * MAX_SATURATED:g} % and RMS <= "
             f"{MAX_RMS_RATIO:g} x the controller's own at the scenario"]
    for s in m.summaries:
        pid = (f"; RMS at most {s.max_share_of_pid:.3f} x the PID's (at {s.share_label}; aim "
               f"<= {PID_RMS_SHARE:.3f})" if math.isfinite(s.max_share_of_pid) else "")
        lines.append(f"{s.controller:<6} nominal RMS {s.nominal_rms_deg:.3e} deg: {s.inside}/{s.points} "
                     f"points inside; worst saturated {100 * s.worst_saturated:.1f} %, worst RMS "
                     f"{s.worst_ratio:.2f} x nominal (at {s.worst_label}), worst u power above "
                     f"20 Hz {100 * s.worst_u_power_above_20hz:.2f} %{pid}")
        if s.drawn_points:
            vs_pid = (f", RMS at most {s.drawn_max_share_of_pid:.3f} x the PID's (aim <= "
                      f"{DRAWN_PID_SHARE:g})" if math.isfinite(s.drawn_max_share_of_pid) else "")
            lines.append(f"{'':<6} on {s.drawn_points} arms drawn as identify-bench draws them: saturated at "
                         f"most {100 * s.drawn_worst_saturated:.2f} %, u power above 20 Hz at most "
                         f"{100 * s.drawn_worst_u_power_above_20hz:.2f} % (aims < 1 %){vs_pid}")
        if s.controller != "PID":
            missed = aims_missed(s)
            lines.append(f"{'':<6} aims: " + ("met" if not missed else "MISSED: " + "; ".join(missed)))
    return lines


def draw(m: MarginMap, axes: MarginAxes, path: Path) -> Path:
    """margins.png: per controller a row of heatmaps, log2 of the RMS ratio to nominal (0 at
    nominal, 1 at the region's edge), crossed where a point is outside the region."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    controllers = [s.controller for s in m.summaries]
    n_z = len(axes.damping_ratio)
    arm_panel = bool(axes.arm_factors)
    cols = n_z + int(arm_panel)
    fig, grid = plt.subplots(len(controllers), cols, figsize=(4.2 * cols, 3.6 * len(controllers)),
                             squeeze=False, layout="constrained")
    fns, delays = list(axes.natural_frequency_hz), list(axes.delay_periods)
    arm_names = [name for _, _, name in ARM_KEYS]
    image = None
    for row_i, ctrl in enumerate(controllers):
        mine = [r for r in m.rows if r["controller"] == ctrl]
        for zi, z in enumerate(axes.damping_ratio):
            ax = grid[row_i][zi]
            cells = np.full((len(delays), len(fns)), np.nan)
            outside = []
            for r in mine:
                if r["kind"] != "valve" or r[ZETA] != z:
                    continue
                i, j = delays.index(r[DELAY]), fns.index(r[FN])
                ratio = r["rms_ratio_to_nominal"]
                cells[i, j] = math.log2(ratio) if ratio and math.isfinite(ratio) else 4.0
                if not r["inside"]:
                    outside.append((j, i))
            image = ax.imshow(cells, origin="lower", cmap="RdYlGn_r", vmin=-1.0, vmax=3.0, aspect="auto")
            for j, i in outside:
                ax.plot(j, i, "kx", markersize=14, markeredgewidth=2)
            ax.set_xticks(range(len(fns)), [f"{f:g}" for f in fns])
            ax.set_yticks(range(len(delays)), [str(d) for d in delays])
            ax.set_xlabel("spool f_n (Hz)")
            ax.set_ylabel("delay (periods)")
            ax.set_title(f"{ctrl}: zeta {z:g}")
        if not arm_panel:
            continue
        ax = grid[row_i][n_z]
        factors = list(axes.arm_factors)
        cells = np.full((len(arm_names), len(factors)), np.nan)
        outside = []
        for r in mine:
            if r["kind"] != "arm":
                continue
            name, _, k = r["label"].rpartition(" x ")
            i, j = arm_names.index(name), factors.index(float(k))
            ratio = r["rms_ratio_to_nominal"]
            cells[i, j] = math.log2(ratio) if ratio and math.isfinite(ratio) else 4.0
            if not r["inside"]:
                outside.append((j, i))
        ax.imshow(cells, origin="lower", cmap="RdYlGn_r", vmin=-1.0, vmax=3.0, aspect="auto")
        for j, i in outside:
            ax.plot(j, i, "kx", markersize=14, markeredgewidth=2)
        ax.set_xticks(range(len(factors)), [f"x{k:g}" for k in factors])
        ax.set_yticks(range(len(arm_names)), arm_names)
        ax.set_title(f"{ctrl}: the arm (plant only)")
    if image is not None:
        fig.colorbar(image, ax=grid.ravel().tolist(), shrink=0.8,
                     label="log2 RMS / nominal RMS (x: outside the region)")
    fig.suptitle("Stability margins: the RMS against the controller's own at the scenario\n"
                 f"x: outside the region (saturated > {100 * MAX_SATURATED:g} % or RMS > "
                 f"{MAX_RMS_RATIO:g} x nominal)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def run_margins(scenario_ref: str, out: Path, engine: Engine, axes: MarginAxes, *,
                case: str = "case1", controllers: tuple[str, ...] = ("ARCBF", "PID"),
                duration_s: float = 10.0, figure: bool = True,
                emit: Callable[[str], None] = print) -> tuple[MarginMap, CampaignSummary]:
    """Run the map into ``out`` (resumable), then write margins.parquet and margins.png."""
    campaign, points = margin_campaign(scenario_ref, axes, case=case, controllers=controllers,
                                       duration_s=duration_s)
    summary = run_campaign(campaign, Path(out), engine, emit=emit)
    table = pq.read_table(Path(out) / "runs.parquet")
    result = analyse(table, points)
    result.table = Path(out) / "margins.parquet"
    pq.write_table(pa.Table.from_pylist(result.rows), result.table)
    if figure:
        result.figure = draw(result, axes, Path(out) / "margins.png")
    result.lines = summary_lines(result)
    return result, summary
