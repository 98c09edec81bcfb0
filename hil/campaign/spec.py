"""A campaign file and the runs it stands for.

A campaign file (TOML) names a base scenario, the cases and controllers to run, how many
samples to draw with which seed, and distributions over any scenario key by its dotted path::

    [campaign]
    name = "robustness"
    scenario = "paper"               # a shipped scenario ("paper", "rig") or a path
    cases = ["case1", "case2"]
    controllers = ["ARCBF", "ARCF", "ARCB", "PID"]
    samples = 100
    seed = 2021
    duration_s = 20.0                # optional: default each case's own
    within_theta_bounds = true       # optional: every sampled truth inside eq. (21)'s box

    [parameters]
    "truth.sigma0_nm_per_rad" = { distribution = "uniform", low = 1.0e5, high = 5.0e6 }
    "arm.mass_kg" = { distribution = "uniform", low = 0.8, high = 1.2, relative = true }
    "truth.bulk_modulus_pa" = { distribution = "loguniform", low = 3.0e8, high = 1.5e9 }
    "supply.supply_pressure_pa" = { distribution = "normal", mean = 21.0e6, std = 1.0e6 }
    "valve.mode" = ["backlash", "deadzone"]              # a list: each value equally likely
    "sensors.seed" = { distribution = "integers", low = 0, high = 1000000 }

Samples are a Latin hypercube (:class:`scipy.stats.qmc.LatinHypercube`) of the parameters'
quantiles, mapped through each distribution's inverse CDF. Every sample is built into its
scenario when the file is loaded: a value outside the scenario's valid ranges (the checks of
:func:`controller.params.load_scenario_mapping`), a trajectory that leaves the workspace, or
(with ``within_theta_bounds``) a truth outside [theta_min, theta_max] is a
:class:`CampaignError` naming the sample and the key, before anything runs.

A key under ``plant.`` (``"plant.arm.inertia_kg_m2"``) is set in the truth plant's scenario
only: the controller keeps the base scenario's value as its design model, as on a rig whose
arm or valve is not the one in the file. (Keys the controller never reads, ``[truth]`` and
``[spool]``, are the plant's anyway.)

Each (sample, case, controller) is one :class:`CampaignRun`. Its ID is a hash of its full
specification (the scenario as run, the case, the controller, the duration), so the same run
has the same ID whatever the campaign it is in; samples that draw the same specification run
once. The campaign's valve is the scenario's ``[valve]`` table after the samples' overrides:
the cases' own ``eps_m`` and ``valve_mode`` lists (the paper study's) are not used.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from scipy import stats
from scipy.stats import qmc

from controller.errors import ArcHilError, ConfigError, TrajectoryError
from controller.motion import check_motion
from controller.params import Scenario, load_scenario_mapping, with_motion_paths_resolved
from controller.trajectory import start_from
from hil.loops.motion_files import case_reference

#: Controllers a campaign may name (those of the study).
CONTROLLERS = ("ARCBF", "ARCF", "ARCB", "PID")
#: Keys of the ``[campaign]`` table: required, then optional.
REQUIRED_KEYS = ("name", "scenario", "cases", "controllers", "samples", "seed")
OPTIONAL_KEYS = ("duration_s", "within_theta_bounds")
#: Most samples a campaign may draw (a typo guard: 10^6 runs is days of a cluster).
MAX_SAMPLES = 100_000
#: Version of the run specification in the ID hash: bump when what a run means changes.
SPEC_VERSION = 1
#: A parameter path under this prefix is set in the truth plant's scenario only.
PLANT_PREFIX = "plant."


class CampaignError(ArcHilError):
    """A campaign file, its samples or a campaign directory is unusable (the message says where)."""


# ------------------------------------------------------------------------------ distributions


@dataclass(frozen=True)
class Uniform:
    """Uniform on [low, high]."""

    low: float
    high: float

    def ppf(self, u: np.ndarray) -> list[float]:
        return [float(x) for x in self.low + u * (self.high - self.low)]

    def describe(self) -> str:
        return f"uniform {self.low:g} .. {self.high:g}"


@dataclass(frozen=True)
class LogUniform:
    """log-uniform on [low, high], 0 < low."""

    low: float
    high: float

    def ppf(self, u: np.ndarray) -> list[float]:
        lo, hi = math.log(self.low), math.log(self.high)
        return [float(x) for x in np.exp(lo + u * (hi - lo))]

    def describe(self) -> str:
        return f"log-uniform {self.low:g} .. {self.high:g}"


@dataclass(frozen=True)
class Normal:
    """Normal of ``mean`` and ``std``, truncated to [low, high] when they are given."""

    mean: float
    std: float
    low: float = -math.inf
    high: float = math.inf

    def ppf(self, u: np.ndarray) -> list[float]:
        a, b = (self.low - self.mean) / self.std, (self.high - self.mean) / self.std
        return [float(x) for x in stats.truncnorm.ppf(u, a, b, loc=self.mean, scale=self.std)]

    def describe(self) -> str:
        bounds = "" if math.isinf(self.low) and math.isinf(self.high) else \
            f", within {self.low:g} .. {self.high:g}"
        return f"normal {self.mean:g} +- {self.std:g}{bounds}"


@dataclass(frozen=True)
class Integers:
    """Integers low..high, both included, equally likely."""

    low: int
    high: int

    def ppf(self, u: np.ndarray) -> list[int]:
        n = self.high - self.low + 1
        return [int(self.low + min(n - 1, int(x * n))) for x in u]

    def describe(self) -> str:
        return f"integers {self.low} .. {self.high}"


@dataclass(frozen=True)
class Choice:
    """One of ``values``, equally likely."""

    values: tuple[Any, ...]

    def ppf(self, u: np.ndarray) -> list[Any]:
        n = len(self.values)
        return [self.values[min(n - 1, int(x * n))] for x in u]

    def describe(self) -> str:
        return "one of " + ", ".join(repr(v) for v in self.values)


Distribution = Uniform | LogUniform | Normal | Integers | Choice

#: Distribution name -> (class, required keys, optional keys); ``relative`` is allowed with each
#: numeric one and multiplies its numbers by the base scenario's value of the key.
DISTRIBUTIONS: dict[str, tuple[type, tuple[str, ...], tuple[str, ...]]] = {
    "uniform": (Uniform, ("low", "high"), ()),
    "loguniform": (LogUniform, ("low", "high"), ()),
    "normal": (Normal, ("mean", "std"), ("low", "high")),
    "integers": (Integers, ("low", "high"), ()),
    "choice": (Choice, ("values",), ()),
}


def parse_distribution(spec: Any, base_value: Any, where: str) -> Distribution:
    """The distribution of one ``[parameters]`` entry (a table, or a list of values).

    Raises:
        CampaignError: unknown distribution, missing or unknown keys, bad numbers.
    """
    if isinstance(spec, list):
        spec = {"distribution": "choice", "values": spec}
    if not isinstance(spec, Mapping):
        raise CampaignError(f"{where}: expected a table {{ distribution = ... }} or a list of "
                            f"values, got {spec!r}")
    kind = spec.get("distribution")
    if kind not in DISTRIBUTIONS:
        raise CampaignError(f"{where}.distribution: must be one of {sorted(DISTRIBUTIONS)}, "
                            f"got {kind!r}")
    cls, required, optional = DISTRIBUTIONS[kind]
    allowed = {"distribution", *required, *optional} | ({"relative"} if kind != "choice" else set())
    unknown = sorted(set(spec) - allowed)
    if unknown:
        raise CampaignError(f"{where}: unknown key(s) {unknown} for {kind!r}; expected "
                            f"{sorted(allowed - {'distribution'})}")
    missing = [k for k in required if k not in spec]
    if missing:
        raise CampaignError(f"{where}: {kind!r} needs {missing}")
    if kind == "choice":
        values = spec["values"]
        if not isinstance(values, list) or not values:
            raise CampaignError(f"{where}.values: expected a non-empty list, got {values!r}")
        if len({type(v) for v in values}) != 1 or isinstance(values[0], (list, dict)):
            raise CampaignError(f"{where}.values: expected numbers, strings or booleans of one "
                                f"type, got {values!r}")
        return Choice(tuple(values))
    relative = spec.get("relative", False)
    if not isinstance(relative, bool):
        raise CampaignError(f"{where}.relative: expected true or false, got {relative!r}")
    scale = 1.0
    if relative:
        if isinstance(base_value, bool) or not isinstance(base_value, (int, float)):
            raise CampaignError(f"{where}.relative: the base scenario has no number at this key "
                                f"(got {base_value!r}) to scale")
        scale = float(base_value)
    numbers = {}
    for key in (*required, *optional):
        if key not in spec:
            continue
        value = spec[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise CampaignError(f"{where}.{key}: expected a finite number, got {value!r}")
        if kind == "integers" and not isinstance(value, int):
            raise CampaignError(f"{where}.{key}: 'integers' needs whole numbers, got {value!r}")
        numbers[key] = value if kind == "integers" else float(value) * scale
    if kind == "integers" and relative:
        raise CampaignError(f"{where}.relative: not with 'integers'")
    if "low" in numbers and "high" in numbers and not numbers["low"] < numbers["high"]:
        raise CampaignError(f"{where}: low must be < high, got {numbers['low']!r} and "
                            f"{numbers['high']!r}")
    if kind == "loguniform" and numbers["low"] <= 0.0:
        raise CampaignError(f"{where}.low: 'loguniform' needs low > 0, got {numbers['low']!r}")
    if kind == "normal":
        if numbers["std"] <= 0.0:
            raise CampaignError(f"{where}.std: must be > 0, got {numbers['std']!r}")
        lo, hi = numbers.get("low", -math.inf), numbers.get("high", math.inf)
        if not lo < numbers["mean"] < hi:
            raise CampaignError(f"{where}.mean: must lie within low .. high")
    return cls(**numbers)


# ------------------------------------------------------------------------------ the campaign


@dataclass(frozen=True)
class Parameter:
    """One sampled scenario key: its dotted path and distribution."""

    path: str
    distribution: Distribution


@dataclass(frozen=True)
class CampaignRun:
    """One closed-loop run of a campaign: a sampled scenario, a case, a controller.

    ``mapping`` is the whole scenario as run (the base file's tables with the sample's
    values set), so a worker needs nothing else; ``values`` are the sampled values by path.
    ``plant_mapping`` is the truth plant's scenario where the sample sets ``plant.`` keys
    (None: the plant is ``mapping``'s).
    """

    run_id: str
    sample: int
    case: str
    controller: str
    duration_s: float
    values: tuple[tuple[str, Any], ...]
    mapping: Mapping[str, Any]
    plant_mapping: Mapping[str, Any] | None = None

    def label(self) -> str:
        return f"{self.run_id} sample {self.sample} {self.case} {self.controller}"


@dataclass(frozen=True)
class Campaign:
    """A loaded campaign file: what to run, and every run (:attr:`runs`, in table order)."""

    name: str
    source: str
    scenario_source: str
    base_mapping: Mapping[str, Any]
    cases: tuple[str, ...]
    controllers: tuple[str, ...]
    samples: int
    seed: int
    duration_s: float | None
    within_theta_bounds: bool
    parameters: tuple[Parameter, ...]
    runs: tuple[CampaignRun, ...]
    duplicate_samples: int
    """Samples whose specification another sample drew too (they run once)."""

    @property
    def parameter_paths(self) -> tuple[str, ...]:
        return tuple(p.path for p in self.parameters)

    def run(self, run_id: str) -> CampaignRun:
        """The run whose ID is or starts with ``run_id``.

        Raises:
            CampaignError: no run, or more than one, matches.
        """
        found = [r for r in self.runs if r.run_id.startswith(run_id)] if run_id else []
        if len(found) != 1:
            what = "no run" if not found else f"{len(found)} runs"
            raise CampaignError(f"campaign {self.name!r}: {what} with ID {run_id!r}")
        return found[0]

    @property
    def plan_digest(self) -> str:
        """A hash of every run's ID: two campaigns with the same digest run the same runs."""
        return hashlib.sha256("\n".join(r.run_id for r in self.runs).encode()).hexdigest()[:16]


def shipped_scenario_path(name: str) -> Path | None:
    """``controller/scenarios/NAME.toml`` if the package ships it, else None."""
    path = Path(str(resources.files("controller") / "scenarios" / f"{name}.toml"))
    return path if path.is_file() else None


def shipped_campaign_path(name: str) -> Path:
    """``hil/campaign/campaigns/NAME.toml``, a campaign file shipped with the package."""
    return Path(str(resources.files("hil.campaign") / "campaigns" / f"{name}.toml"))


def run_id_of(mapping: Mapping[str, Any], case: str, controller: str, duration_s: float,
              plant_mapping: Mapping[str, Any] | None = None) -> str:
    """The stable ID of a run: a hash of its whole specification (16 hex digits); a plant
    other than the design's is part of it."""
    spec = {"version": SPEC_VERSION, "scenario": mapping, "case": case,
            "controller": controller, "duration_s": duration_s}
    if plant_mapping is not None:
        spec["plant"] = plant_mapping
    text = json.dumps(spec, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def get_path(mapping: Mapping[str, Any], path: str) -> Any:
    node: Any = mapping
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def set_path(mapping: dict[str, Any], path: str, value: Any, where: str) -> None:
    """Set ``mapping[a][b][c] = value`` for ``path = "a.b.c"``, making missing tables.

    Raises:
        CampaignError: a part of the path is a value, not a table, or the path is a list.
    """
    parts = path.split(".")
    node = mapping
    for i, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise CampaignError(f"{where}: {'.'.join(parts[:i + 1])!r} is not a table in the "
                                f"scenario (it holds {child!r})")
        node = child
    node[parts[-1]] = value


def with_values(base: Mapping[str, Any], values: tuple[tuple[str, Any], ...], where: str) -> dict:
    """A deep copy of ``base`` with each (path, value) set."""
    mapping = copy.deepcopy(dict(base))
    for path, value in values:
        set_path(mapping, path, value, f"{where} {path!r}")
    return mapping


def run_mappings(base: Mapping[str, Any], values: tuple[tuple[str, Any], ...],
                 where: str) -> tuple[dict, dict | None]:
    """(the design scenario, the plant's or None) of a sample: ``plant.`` paths set in the
    plant's only."""
    design = tuple((p, v) for p, v in values if not p.startswith(PLANT_PREFIX))
    plant = tuple((p[len(PLANT_PREFIX):], v) for p, v in values if p.startswith(PLANT_PREFIX))
    mapping = with_values(base, design, where)
    return mapping, (with_values(mapping, plant, where) if plant else None)


def base_path(path: str) -> str:
    """The scenario key a parameter path sets (``plant.`` left off)."""
    return path[len(PLANT_PREFIX):] if path.startswith(PLANT_PREFIX) else path


def latin_hypercube(n_dims: int, n_samples: int, seed: int) -> np.ndarray:
    if n_dims == 0:
        return np.zeros((n_samples, 0))
    try:
        sampler = qmc.LatinHypercube(d=n_dims, rng=seed)
    except TypeError:                                   # scipy < 1.15 calls it seed
        sampler = qmc.LatinHypercube(d=n_dims, seed=seed)
    return sampler.random(n_samples)


def check_sample(scenario: Scenario, cases: tuple[str, ...], duration_s: float | None,
                 within_theta_bounds: bool, where: str, plant: Scenario | None = None) -> None:
    """What a sample's scenario must satisfy beyond its own ranges.

    Raises:
        CampaignError: a case's trajectory leaves the workspace or asks for more than the
            valve and the cylinder give (:func:`controller.motion.check_motion`), or a truth
            lies outside eq. (21)'s box with ``within_theta_bounds``.
    """
    for name in cases:
        case = scenario.case(name)
        try:
            check_motion(start_from(case_reference(case, scenario), 0.0, scenario.initial.q_rad, 0.0),
                         0.0, duration_s or case.duration_s, scenario, "its trajectory")
        except TrajectoryError as exc:
            raise CampaignError(f"{where}: case {name!r}: {exc}") from exc
    if within_theta_bounds:
        truth = plant if plant is not None else scenario
        theta = truth.truth.theta(truth.valve)
        names = ("sigma0", "sigma1", "sigma1 + sigma2", "k_t beta", "beta", "C_t beta")
        for i, (lo, x, hi) in enumerate(zip(scenario.arc.theta_min, theta, scenario.arc.theta_max)):
            if not lo <= x <= hi:
                raise CampaignError(f"{where}: true theta[{i}] ({names[i]}) = {x:g} lies outside "
                                    f"eq. (21)'s [theta_min, theta_max] = [{lo:g}, {hi:g}] "
                                    f"(within_theta_bounds = true)")


def _table(data: Mapping[str, Any], key: str, source: str) -> Mapping[str, Any]:
    table = data.get(key, {})
    if not isinstance(table, Mapping):
        raise CampaignError(f"{source}: [{key}] must be a table")
    return table


def load_campaign_mapping(data: Mapping[str, Any], source: str, base_dir: Path,
                          *, samples: int | None = None, duration_s: float | None = None) -> Campaign:
    """A :class:`Campaign` from a parsed campaign file (``samples`` and ``duration_s``, when
    given, override the file's).

    Raises:
        CampaignError: a bad key or value, or a sample outside the scenario's valid ranges.
    """
    unknown = sorted(set(data) - {"campaign", "parameters"})
    if unknown:
        raise CampaignError(f"{source}: unknown table(s) {unknown}; expected ['campaign', 'parameters']")
    head = _table(data, "campaign", source)
    if not head:
        raise CampaignError(f"{source}: missing the [campaign] table")
    unknown = sorted(set(head) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if unknown:
        raise CampaignError(f"{source}: [campaign] unknown key(s) {unknown}; expected "
                            f"{list(REQUIRED_KEYS + OPTIONAL_KEYS)}")
    missing = [k for k in REQUIRED_KEYS if k not in head]
    if missing:
        raise CampaignError(f"{source}: [campaign] missing {missing}")
    where = f"{source}: [campaign]"
    name = head["name"]
    if not isinstance(name, str) or not name:
        raise CampaignError(f"{where} name: expected a non-empty string, got {name!r}")
    scenario_ref = head["scenario"]
    if not isinstance(scenario_ref, str):
        raise CampaignError(f"{where} scenario: expected a name or a path, got {scenario_ref!r}")
    scenario_path = shipped_scenario_path(scenario_ref) if "/" not in scenario_ref and \
        not scenario_ref.endswith(".toml") else None
    if scenario_path is None:
        scenario_path = (base_dir / scenario_ref).resolve()
    try:
        base_mapping = with_motion_paths_resolved(
            tomllib.loads(scenario_path.read_text(encoding="utf-8")), scenario_path.parent)
    except OSError as exc:
        raise CampaignError(f"{where} scenario: cannot read {scenario_path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{where} scenario: {scenario_path} is not valid TOML: {exc}") from exc
    try:
        base = load_scenario_mapping(base_mapping, str(scenario_path))
    except ConfigError as exc:
        raise CampaignError(f"{where} scenario: {exc}") from exc

    def names(key: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
        value = head[key]
        if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
            raise CampaignError(f"{where} {key}: expected a non-empty list of names, got {value!r}")
        bad = [v for v in value if v not in allowed]
        if bad or len(set(value)) != len(value):
            raise CampaignError(f"{where} {key}: {bad or 'repeated names'}; choose from {list(allowed)}")
        return tuple(value)

    cases = names("cases", tuple(c.name for c in base.cases))
    controllers = names("controllers", CONTROLLERS)
    n = head["samples"] if samples is None else samples
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_SAMPLES:
        raise CampaignError(f"{where} samples: expected an integer 1 .. {MAX_SAMPLES}, got {n!r}")
    seed = head["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise CampaignError(f"{where} seed: expected an integer >= 0, got {seed!r}")
    duration = head.get("duration_s") if duration_s is None else duration_s
    if duration is not None and (isinstance(duration, bool) or not isinstance(duration, (int, float))
                                 or not 0.0 < duration <= 3600.0):
        raise CampaignError(f"{where} duration_s: expected seconds in (0, 3600], got {duration!r}")
    duration = None if duration is None else float(duration)
    within = head.get("within_theta_bounds", False)
    if not isinstance(within, bool):
        raise CampaignError(f"{where} within_theta_bounds: expected true or false, got {within!r}")

    parameters = tuple(
        Parameter(path, parse_distribution(spec, get_path(base_mapping, base_path(path)),
                                           f"{source}: [parameters] {path!r}"))
        for path, spec in _table(data, "parameters", source).items())
    for p in parameters:
        key = base_path(p.path)
        if not key or any(not part for part in key.split(".")):
            raise CampaignError(f"{source}: [parameters] {p.path!r}: not a dotted key path")
        if key.split(".")[0] in ("scenario", "case", "sweep"):
            raise CampaignError(f"{source}: [parameters] {p.path!r}: the [{key.split('.')[0]}] "
                                f"table cannot be sampled")

    quantiles = latin_hypercube(len(parameters), n, seed)
    columns = [p.distribution.ppf(quantiles[:, i]) for i, p in enumerate(parameters)]
    points = [tuple((p.path, columns[i][k]) for i, p in enumerate(parameters)) for k in range(n)]
    runs, duplicates = runs_of_points(base_mapping, points, cases, controllers, duration, within,
                                      source)
    return Campaign(name=name, source=source, scenario_source=str(scenario_path),
                    base_mapping=base_mapping, cases=cases, controllers=controllers, samples=n,
                    seed=seed, duration_s=duration, within_theta_bounds=within,
                    parameters=parameters, runs=tuple(runs), duplicate_samples=duplicates)


def runs_of_points(base_mapping: Mapping[str, Any], points: list[tuple[tuple[str, Any], ...]],
                   cases: tuple[str, ...], controllers: tuple[str, ...], duration: float | None,
                   within: bool, source: str) -> tuple[list[CampaignRun], int]:
    """The runs of each point (its values by path) for every case and controller, each point
    built into its scenario(s) and checked; and how many points repeated an earlier one.

    Raises:
        CampaignError: a point's scenario fails its checks (:func:`check_sample`).
    """
    runs: list[CampaignRun] = []
    seen: set[str] = set()
    duplicates = 0
    for k, values in enumerate(points):
        sample_where = f"{source}: sample {k}"
        mapping, plant_mapping = run_mappings(base_mapping, values, sample_where)
        try:
            scenario = load_scenario_mapping(mapping, sample_where)
            plant = (load_scenario_mapping(plant_mapping, f"{sample_where} (the plant)")
                     if plant_mapping is not None else None)
        except ConfigError as exc:
            shown = ", ".join(f"{path} = {value!r}" for path, value in values)
            raise CampaignError(f"{exc} (sampled {shown})") from exc
        check_sample(scenario, cases, duration, within, sample_where, plant)
        sample_runs = []
        for case in cases:
            run_duration = duration if duration is not None else scenario.case(case).duration_s
            for controller in controllers:
                run_id = run_id_of(mapping, case, controller, run_duration, plant_mapping)
                sample_runs.append(CampaignRun(run_id, k, case, controller, run_duration,
                                               values, mapping, plant_mapping))
        if sample_runs[0].run_id in seen:
            duplicates += 1
            continue
        seen.update(r.run_id for r in sample_runs)
        runs.extend(sample_runs)
    return runs, duplicates


def load_campaign(path: str | Path, *, samples: int | None = None,
                  duration_s: float | None = None) -> Campaign:
    """Load a campaign file (see the module docstring).

    Raises:
        CampaignError: the file cannot be read, is not TOML, or fails a check.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CampaignError(f"cannot read campaign file {path}: {exc.strerror}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{path}: not valid TOML: {exc}") from exc
    return load_campaign_mapping(data, str(path), path.resolve().parent, samples=samples,
                                 duration_s=duration_s)
