"""Runs side by side: their signals overlaid in one recording, and a table of their metrics.

Each run is a run directory (its one ``.rrd`` and ``metrics.json``) or an ``.rrd`` file
(with the ``metrics.json`` beside it, if any). Its signals are read back from its
recording (:func:`hil.telemetry.rrd.read_rrd`, in the recording's units: degrees, bar,
volts) and aligned on controller time: each run's ``time`` starts at its first tracking
sample, and each keeps its own sample rate (runs at 1 kHz and 500 Hz overlay on the same
axis). In the comparison's recording run ``LABEL`` goes under ``/LABEL/...`` with the run
layout's paths (``/LABEL/tracking/e``), and :func:`compare_blueprint` gives one
time-series view per signal group (:data:`SIGNAL_GROUPS`) with one series per run, named
by its label and drawn in its colour. The metrics table (:func:`metrics_table`) lists the
runs' metrics with each run's ratio to the first.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from hil.errors import TelemetryError
from hil.telemetry import blueprint as layout
from hil.telemetry.entities import seconds_to_ns
from hil.telemetry.rrd import EntityData, find_rrd, read_rrd

#: The file of a run directory that holds its metrics (:mod:`hil.node.rundir` writes it).
METRICS_NAME = "metrics.json"
#: Entity of the comparison's metrics table (a markdown document).
TABLE_ENTITY = "/compare"
#: Run colours, in order (matplotlib's tab10 without its grey).
RUN_COLORS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189),
              (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207))
#: Sample intervals this far apart (relative) count as different rates.
RATE_TOLERANCE = 0.01


class CompareError(TelemetryError):
    """Runs that cannot be compared: a path that is not a run, a run without a recording,
    fewer than two runs."""


@dataclass(frozen=True)
class Signal:
    """One entity of a run's recording and the names of its components."""

    source: str
    names: tuple[str, ...]


@dataclass(frozen=True)
class SignalGroup:
    """One view of the comparison: its title and the signals every run contributes to it."""

    title: str
    signals: tuple[Signal, ...]

    def series_names(self, label: str, signal: Signal) -> list[str]:
        """A run's series names: its label alone where the view has one series per run."""
        if len(self.signals) == 1 and len(signal.names) == 1:
            return [label]
        return [f"{label} {n}" for n in signal.names]


#: What the comparison overlays: tracking, command, pressures, then the adaptation.
TRACKING_GROUPS = (
    SignalGroup("Tracking error e (deg)", (Signal(layout.E, ("e",)),)),
    SignalGroup("Angle q and reference q_d (deg)", (Signal(layout.Q, ("q",)),
                                                    Signal(layout.Q_D, ("q_d",)))),
    SignalGroup("Valve command u (V)", (Signal(layout.CONTROL, ("u",)),)),
    SignalGroup("Chamber pressures P1, P2 (bar)", (Signal(layout.PRESSURE, ("P1", "P2")),)),
    SignalGroup("Load pressure P_L (bar)", (Signal(layout.P_L, ("P_L",)),)),
    SignalGroup("Valve command change u(k) - u(k-1) (mV)", (Signal(layout.VALVE_DU, ("du",)),)),
)
ADAPTATION_GROUPS = tuple(
    SignalGroup(f"theta_hat{i} = {layout.THETA_NAMES[i - 1]}", (Signal(f"{path}/hat", (f"theta{i}",)),))
    for i, path in enumerate(layout.THETA, start=1)
) + (SignalGroup("Friction z_hat1, z_hat2 (rad)", (Signal(layout.Z_HAT, ("z_hat1", "z_hat2")),)),)
SIGNAL_GROUPS = TRACKING_GROUPS + ADAPTATION_GROUPS

#: The metrics the table lists (metrics.json's keys), where a run has them.
TABLE_METRICS = ("rms_deg", "max_abs_deg", "mean_abs_deg", "rms_last10s_deg", "max_last10s_deg",
                 "du_mean_abs_mv", "u_power_above_20hz", "spool_travel_mm_per_s", "wall_s")
#: What the runs are (text), above the metrics.
TABLE_INFO = ("controller", "mode", "scenario", "case", "outcome")


@dataclass(frozen=True)
class ComparedRun:
    """One run read for a comparison (:func:`load_run`)."""

    label: str
    path: Path
    rrd: Path
    metrics: dict[str, Any]
    signals: dict[str, EntityData] = field(repr=False)
    t0_s: float
    period_s: float               # the recording's sample interval (its median), s

    @property
    def duration_s(self) -> float:
        t = self.signals[layout.E].time_s
        return float(t[-1] - t[0])

    @property
    def entity_prefix(self) -> str:
        return "/" + entity_label(self.label)


def entity_label(label: str) -> str:
    """``label`` as one entity-path part (characters other than letters, digits, ``_-.`` as ``_``)."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", label) or "_"


def read_metrics(path: Path) -> dict[str, Any]:
    """A ``metrics.json`` as one flat mapping: its top-level values, then those of its
    ``metrics`` (a campaign rerun's) and ``tracking`` sections where the top level lacks them.

    Raises:
        CompareError: the file is not JSON.
    """
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise CompareError(f"cannot read {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise CompareError(f"{path} is not a metrics file (not a JSON object)")
    flat = {k: v for k, v in data.items() if not isinstance(v, (dict, list))}
    for section in ("metrics", "tracking"):
        if isinstance(data.get(section), dict):
            for k, v in data[section].items():
                if not isinstance(v, (dict, list)):
                    flat.setdefault(k, v)
    return flat


def _default_label(path: Path, rrd: Path) -> str:
    if path.is_dir():
        return path.resolve().name
    return rrd.parent.resolve().name if rrd.stem == "telemetry" else rrd.stem


def load_run(path: Path, label: str | None = None) -> ComparedRun:
    """Read the run at ``path`` (a run directory, or an ``.rrd``) for a comparison.

    Raises:
        CompareError: ``path`` is not a run, the run has no recording, or its recording
            has no tracking error.
    """
    path = Path(path)
    if not path.exists():
        raise CompareError(f"{path}: no such run directory or .rrd file")
    if path.is_dir() and not any(path.glob("*.rrd")):
        if not (path / METRICS_NAME).is_file():
            raise CompareError(f"{path} is not a run directory (no {METRICS_NAME}, no .rrd)")
        raise CompareError(f"{path}: the run has no recording (no .rrd; was it made with "
                           f"--no-rrd?)")
    try:
        rrd = find_rrd(path)
    except TelemetryError as exc:
        raise CompareError(str(exc)) from exc
    metrics_path = rrd.parent / METRICS_NAME
    metrics = read_metrics(metrics_path) if metrics_path.is_file() else {}
    data = read_rrd(rrd)
    if layout.E not in data or len(data[layout.E].time_s) < 2:
        raise CompareError(f"{rrd} holds no tracking error {layout.E}: not the recording of a run")
    wanted = {s.source for g in SIGNAL_GROUPS for s in g.signals}
    signals = {k: v for k, v in data.items() if k in wanted}
    t = signals[layout.E].time_s
    return ComparedRun(label or _default_label(path, rrd), path, rrd, metrics, signals,
                       float(t[0]), float(np.median(np.diff(t))))


def unique_labels(labels: Sequence[str]) -> list[str]:
    """``labels`` with repeats made distinct (``name``, ``name-2``, ...), also as entity paths."""
    out: list[str] = []
    seen: set[str] = set()
    for label in labels:
        candidate, n = label, 1
        while entity_label(candidate) in seen:
            n += 1
            candidate = f"{label}-{n}"
        seen.add(entity_label(candidate))
        out.append(candidate)
    return out


def load_runs(paths: Sequence[Path], labels: Sequence[str] | None = None) -> list[ComparedRun]:
    """:func:`load_run` of each path, with distinct labels (the run directories' names).

    Raises:
        CompareError: fewer than two runs, or one that :func:`load_run` refuses.
    """
    if len(paths) < 2:
        raise CompareError(f"a comparison needs two runs or more (got {len(paths)})")
    runs = [load_run(p, labels[i] if labels else None) for i, p in enumerate(paths)]
    names = unique_labels([r.label for r in runs])
    return [dataclasses.replace(r, label=n) for n, r in zip(names, runs)]


def rates_differ(runs: Sequence[ComparedRun]) -> bool:
    """Whether the runs' sample intervals differ by more than :data:`RATE_TOLERANCE`."""
    periods = [r.period_s for r in runs]
    return max(periods) > min(periods) * (1.0 + RATE_TOLERANCE)


def run_color(i: int) -> tuple[int, int, int]:
    return RUN_COLORS[i % len(RUN_COLORS)]


def _lighter(rgb: tuple[int, int, int], k: int) -> tuple[int, int, int]:
    """The ``k``-th component's shade of a run's colour: the colour itself, then toward white."""
    f = min(0.3 * k, 0.75)
    return tuple(int(round(c + (255 - c) * f)) for c in rgb)


def compare_blueprint(runs: Sequence[ComparedRun]) -> rrb.Blueprint:
    """One time-series view per signal group, one series per run; the metrics on the right."""

    def view(group: SignalGroup) -> rrb.TimeSeriesView:
        contents = [f"{r.entity_prefix}{s.source}" for s in group.signals for r in runs]
        return rrb.TimeSeriesView(name=group.title, contents=contents)

    tabs = rrb.Tabs(
        rrb.Grid(*(view(g) for g in TRACKING_GROUPS), grid_columns=2,
                 name="Tracking, command, pressures"),
        rrb.Grid(*(view(g) for g in ADAPTATION_GROUPS), grid_columns=3,
                 name="Adaptation theta_hat, friction z_hat"),
    )
    side = rrb.TextDocumentView(name="Runs and metrics", origin=TABLE_ENTITY)
    return rrb.Blueprint(rrb.Horizontal(tabs, side, column_shares=[4.0, 1.6]),
                         rrb.TimePanel(timeline=layout.TIME, state="collapsed"),
                         collapse_panels=True)


def write_compare_rrd(runs: Sequence[ComparedRun], out: Path, *, name: str = "compare") -> Path:
    """The comparison's recording at ``out`` (with a footer) and its blueprint beside it (``.rbl``).

    Raises:
        CompareError: fewer than two runs. TelemetryError: ``out`` cannot be written.
    """
    if len(runs) < 2:
        raise CompareError(f"a comparison needs two runs or more (got {len(runs)})")
    out = Path(out)
    if any(out.resolve() == r.rrd.resolve() for r in runs):
        raise CompareError(f"--out {out} is the recording of a run compared: choose another file")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".rbl").touch()
    except OSError as exc:
        raise TelemetryError(f"cannot write the comparison {out}: {exc}") from exc
    blueprint = compare_blueprint(runs)
    rec = rr.RecordingStream(layout.APPLICATION_ID, recording_id=uuid.uuid4().hex)
    try:
        rec.set_sinks(rr.FileSink(str(out), write_footer=True))
        rec.send_recording_name(name)
        rec.send_blueprint(blueprint)
        rec.log(TABLE_ENTITY, rr.TextDocument(metrics_markdown(runs), media_type="text/markdown"),
                static=True)
        for i, run in enumerate(runs):
            color = run_color(i)
            for group in SIGNAL_GROUPS:
                for k, signal in enumerate(group.signals):
                    data = run.signals.get(signal.source)
                    if data is None or len(data.time_s) == 0:
                        continue
                    values = np.asarray(data.values, dtype=float)
                    width = 1 if values.ndim == 1 else values.shape[1]
                    names = group.series_names(run.label, signal)[:width]
                    colors = [_lighter(color, k + j) for j in range(len(names))]
                    path = run.entity_prefix + signal.source
                    rec.log(path, rr.SeriesLines(names=names, colors=colors), static=True)
                    if values.ndim == 2:
                        values = values[:, :len(names)]
                    rec.send_columns(
                        path, indexes=[rr.TimeColumn(layout.TIME,
                                                     duration=seconds_to_ns(data.time_s - run.t0_s))],
                        columns=rr.Scalars.columns(scalars=values))
        rec.flush(timeout_sec=60.0)
    finally:
        rec.disconnect()
    blueprint.save(layout.APPLICATION_ID, str(out.with_suffix(".rbl")))
    return out


# ---------------------------------------------------------------------------- the table

def _letter(i: int) -> str:
    return chr(ord("A") + i) if i < 26 else f"R{i + 1}"


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


def _fmt(value: Any) -> str:
    x = _number(value)
    if x is None:
        return "-" if value is None else str(value)
    if not math.isfinite(x):
        return str(x)
    return f"{x:.4g}"


def _ratio(value: Any, base: Any) -> str:
    x, b = _number(value), _number(base)
    if x is None or b is None or b == 0 or not (math.isfinite(x) and math.isfinite(b)):
        return "-"
    return f"{x / b:.3g}"


def table_rows(runs: Sequence[ComparedRun]) -> tuple[list[str], list[list[str]]]:
    """The table's header and rows: what each run is, then each metric with ratios to run A."""
    header = ["", _letter(0)]
    for i in range(1, len(runs)):
        header += [_letter(i), f"{_letter(i)}/{_letter(0)}"]
    rows: list[list[str]] = []

    def add(name: str, values: list[Any], ratios: bool) -> None:
        row = [name, _fmt(values[0])]
        for v in values[1:]:
            row += [_fmt(v), _ratio(v, values[0]) if ratios else ""]
        rows.append(row)

    for key in TABLE_INFO:
        values = [r.metrics.get(key) for r in runs]
        if any(v is not None for v in values):
            add(key, values, ratios=False)
    add("sample_ms", [r.period_s * 1e3 for r in runs], ratios=True)      # the recording's interval
    add("duration_s", [r.duration_s for r in runs], ratios=True)
    for key in TABLE_METRICS:
        values = [r.metrics.get(key) for r in runs]
        if any(_number(v) is not None for v in values):
            add(key, values, ratios=True)
    return header, rows


def metrics_table(runs: Sequence[ComparedRun]) -> str:
    """The runs (letter, label, path) and their metrics as aligned text, ratios to run A."""
    lines = ["runs:"]
    for i, r in enumerate(runs):
        lines.append(f"  {_letter(i)}  {r.label}  ({r.rrd})")
    if rates_differ(runs):
        periods = ", ".join(f"{_letter(i)} {r.period_s * 1e3:g} ms" for i, r in enumerate(runs))
        lines.append(f"note: the runs are sampled at different rates ({periods}); aligned on "
                     f"controller time, each at its own rate")
    header, rows = table_rows(runs)
    widths = [max(len(row[j]) for row in [header, *rows]) for j in range(len(header))]
    for row in [header, *rows]:
        cells = [row[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(row[1:], widths[1:])]
        lines.append("  ".join(cells).rstrip())
    return "\n".join(lines)


def metrics_markdown(runs: Sequence[ComparedRun]) -> str:
    """:func:`metrics_table` as markdown (the recording's ``/compare`` document)."""
    header, rows = table_rows(runs)
    legend = "\n".join(f"- **{_letter(i)}**: {r.label}" for i, r in enumerate(runs))
    head = "| " + " | ".join(header) + " |\n|" + "---|" * len(header) + "\n"
    body = "".join("| " + " | ".join(row) + " |\n" for row in rows)
    return f"# Runs\n\n{legend}\n\n{head}{body}"


def compare_runs(paths: Sequence[Path], out: Path, *, labels: Sequence[str] | None = None,
                 emit: Callable[[str], None] = print) -> list[ComparedRun]:
    """Read the runs at ``paths``, write their comparison to ``out`` (and ``.rbl``), print the table.

    Raises:
        CompareError: see :func:`load_runs`. TelemetryError: ``out`` cannot be written.
    """
    runs = load_runs(paths, labels)
    write_compare_rrd(runs, out)
    emit(metrics_table(runs))
    return runs

