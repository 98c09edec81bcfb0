"""Motion files: a table of (t, q) from a CSV, or a sequence of moves, holds and tables in TOML.

A **CSV** has a header with ``t_s`` and ``q_deg`` (or ``q_rad``) columns and one row per
sample, times strictly increasing. It becomes a smoothing spline of degree 5
(``scipy.interpolate.make_splrep``/``UnivariateSpline``, k = 5), so q_d, dq_d, ddq_d and
dddq_d exist everywhere. Its smoothing is chosen from the file's own noise: the noise's
standard deviation is estimated from the fifth differences of q (for white noise they have a
variance of 252 sigma^2; a smooth curve's are far smaller), and the spline may leave the
samples by that much (s = n sigma^2). A noise-free table is interpolated. The spline's pieces are handed to the
controller as plain floats (:class:`controller.motion.PiecewisePolynomial`).

A **sequence** (TOML) lists segments in order::

    [[segment]]
    move_to_deg = 20.0            # a point-to-point move from wherever the arm is
    v_max_deg_s = 2.0             # optional limits (default: half of what the arm can do)
    a_max_deg_s2 = 10.0
    j_max_deg_s3 = 100.0
    dwell_s = 1.0                 # optional: stay there this long

    [[segment]]
    hold_s = 2.0                  # stay where the sequence is

    [[segment]]
    table = "lift.csv"            # a CSV table (path relative to this file); it must start
                                  # where the sequence is, at rest or moving as it moves

Raises :class:`~controller.errors.TrajectoryError` with the file and the row or segment.
"""

from __future__ import annotations

import csv
import math
import tomllib
from pathlib import Path

import numpy as np

from controller.errors import TrajectoryError
from controller.motion import (
    MotionLimits,
    MotionSequence,
    PiecewisePolynomial,
    PointToPoint,
    Segment,
    move_limits_for,
)
from controller.params import Scenario, StudyCase
from controller.trajectory import PaperTrajectory, Reference

#: Fewest rows of a table (a degree-5 spline needs 6).
MIN_TABLE_ROWS = 6


def read_table_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(t [s], q [rad]) of a CSV table.

    Raises:
        TrajectoryError: unreadable, no t_s and q_deg/q_rad columns, a value that is not a
            finite number, times not strictly increasing, fewer than :data:`MIN_TABLE_ROWS` rows.
    """
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise TrajectoryError(f"cannot read the table {path}: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise TrajectoryError(f"{path}: not a text CSV file ({exc.reason})") from exc
    rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise TrajectoryError(f"{path}: empty; expected a header with t_s and q_deg (or q_rad)")
    header = [h.strip() for h in rows[0]]
    if "t_s" not in header or not ({"q_deg", "q_rad"} & set(header)):
        raise TrajectoryError(f"{path}: the header {header} needs t_s and q_deg (or q_rad)")
    it = header.index("t_s")
    iq, scale = (header.index("q_rad"), 1.0) if "q_rad" in header else \
        (header.index("q_deg"), math.pi / 180.0)
    t, q = [], []
    for n, row in enumerate(rows[1:], start=2):
        try:
            tv, qv = float(row[it]), float(row[iq])
        except (IndexError, ValueError):
            raise TrajectoryError(f"{path}: row {n}: expected numbers in t_s and "
                                  f"{header[iq]}, got {row}") from None
        if not (math.isfinite(tv) and math.isfinite(qv)):
            raise TrajectoryError(f"{path}: row {n}: not a finite number: {row}")
        if t and not tv > t[-1]:
            raise TrajectoryError(f"{path}: row {n}: t_s = {tv:g} does not follow {t[-1]:g}; the "
                                  f"times must increase")
        t.append(tv)
        q.append(qv * scale)
    if len(t) < MIN_TABLE_ROWS:
        raise TrajectoryError(f"{path}: {len(t)} row(s); a degree-5 spline needs at least "
                              f"{MIN_TABLE_ROWS}")
    return np.array(t), np.array(q)


def noise_estimate_rad(q: np.ndarray) -> float:
    """The standard deviation of white noise on ``q``, from its fifth differences (variance
    C(10, 5) sigma^2 = 252 sigma^2 for white noise; a smooth curve's fifth differences are far
    smaller), robustly (the median absolute deviation)."""
    d5 = np.diff(q, 5)
    if d5.size == 0:
        return 0.0
    return float(np.median(np.abs(d5 - np.median(d5))) / 0.6745 / math.sqrt(252.0))


def table_reference(t: np.ndarray, q: np.ndarray, source: str = "table") -> PiecewisePolynomial:
    """The degree-5 smoothing spline through (t, q) as plain-float polynomial pieces."""
    from scipy.interpolate import PPoly, UnivariateSpline

    sigma = noise_estimate_rad(q)
    smoothing = len(t) * sigma * sigma
    try:
        spline = UnivariateSpline(t, q, k=5, s=smoothing)
        pp = PPoly.from_spline(spline._eval_args)              # (t, c, k) of the B-spline
    except ValueError as exc:
        raise TrajectoryError(f"{source}: no spline through the table: {exc}") from exc
    x, c = pp.x, pp.c
    keep = [i for i in range(len(x) - 1) if x[i + 1] > x[i] and t[0] <= x[i] < t[-1]]
    breaks = tuple(float(x[i]) for i in keep) + (float(t[-1]),)
    coefficients = tuple(tuple(float(v) for v in c[:, i]) for i in keep)
    return PiecewisePolynomial(breaks, coefficients)


def load_table(path: str | Path) -> PiecewisePolynomial:
    """A CSV table as a reference (see the module docstring)."""
    t, q = read_table_csv(path)
    return table_reference(t, q, str(path))


_SEGMENT_KEYS = {"move_to_deg", "v_max_deg_s", "a_max_deg_s2", "j_max_deg_s3", "dwell_s",
                 "hold_s", "table"}


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise TrajectoryError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def load_sequence(path: str | Path, scenario: Scenario) -> MotionSequence:
    """A TOML motion sequence (see the module docstring); move limits not given are
    :func:`controller.motion.move_limits_for` the scenario's.

    Raises:
        TrajectoryError: unreadable, not TOML, unknown keys, a segment that is not exactly one
            of a move, a hold or a table.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise TrajectoryError(f"cannot read the motion file {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise TrajectoryError(f"{path}: not valid TOML: {exc}") from exc
    if set(data) != {"segment"} or not isinstance(data["segment"], list) or not data["segment"]:
        raise TrajectoryError(f"{path}: expected [[segment]] tables and nothing else, got {sorted(data)}")
    segments = []
    for k, seg in enumerate(data["segment"], start=1):
        where = f"{path}: [[segment]] #{k}"
        unknown = sorted(set(seg) - _SEGMENT_KEYS)
        if unknown:
            raise TrajectoryError(f"{where}: unknown key(s) {unknown}; expected {sorted(_SEGMENT_KEYS)}")
        kinds = [key for key in ("move_to_deg", "hold_s", "table") if key in seg]
        if len(kinds) != 1:
            raise TrajectoryError(f"{where}: give exactly one of move_to_deg, hold_s, table; got {kinds}")
        if kinds[0] == "move_to_deg":
            given = {name: math.radians(_number(seg[key], f"{where}.{key}")) if key in seg else None
                     for name, key in (("v", "v_max_deg_s"), ("a", "a_max_deg_s2"), ("j", "j_max_deg_s3"))}
            limits = move_limits_for(scenario, given["v"], given["a"], given["j"])
            segments.append(Segment("move", PointToPoint(
                math.radians(_number(seg["move_to_deg"], f"{where}.move_to_deg")), limits,
                _number(seg.get("dwell_s", 0.0), f"{where}.dwell_s"))))
            continue
        extra = sorted(set(seg) - {kinds[0]})
        if extra:
            raise TrajectoryError(f"{where}: {extra} only go with move_to_deg")
        if kinds[0] == "hold_s":
            hold = _number(seg["hold_s"], f"{where}.hold_s")
            if hold <= 0.0:
                raise TrajectoryError(f"{where}.hold_s: must be > 0, got {hold!r}")
            segments.append(Segment("hold", hold_s=hold))
        else:
            if not isinstance(seg["table"], str):
                raise TrajectoryError(f"{where}.table: expected a CSV path, got {seg['table']!r}")
            segments.append(Segment("table", load_table(path.parent / seg["table"])))
    return MotionSequence(segments, name=str(path))


def load_motion(path: str | Path, scenario: Scenario) -> Reference:
    """A motion file by its suffix: ``.csv`` a table, ``.toml`` a sequence."""
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        return load_table(path)
    if suffix == ".toml":
        return load_sequence(path, scenario)
    raise TrajectoryError(f"{path}: a motion file is a .csv table or a .toml sequence")


def case_reference(case: StudyCase, scenario: Scenario) -> Reference:
    """What a scenario case tracks: its motion file, or the paper's trajectory."""
    if case.motion:
        return load_motion(case.motion, scenario)
    return PaperTrajectory(case.trajectory)


def move_to(target_deg: float, scenario: Scenario, v_max_deg_s: float | None = None,
            a_max_deg_s2: float | None = None, j_max_deg_s3: float | None = None) -> PointToPoint:
    """``hil run --move-to``: a point-to-point move to ``target_deg``, limits in degrees."""
    rad = lambda v: None if v is None else math.radians(v)    # noqa: E731
    limits: MotionLimits = move_limits_for(scenario, rad(v_max_deg_s), rad(a_max_deg_s2),
                                           rad(j_max_deg_s3))
    return PointToPoint(math.radians(target_deg), limits)
