"""``hil identify-bench``: the identification's aims, measured on an arm drawn from a seed.

The truth is the scenario with each of :data:`DRAWN`'s parameters moved 20-50 % up or down
(the direction and size drawn from the seed), so the emulator's arm is not the one the scenario
describes. Then, as a user on day one would: ``hil excite`` with the scenario (offline against
that arm, through the scenario's own sensors and estimator), ``hil identify`` of the run with
the scenario as the known side, and ARCBF on Case 1 with three design models against the same
arm: the identified scenario, the scenario with the true values (what identification at its
best could give), and the scenario as it was (no identification).

The aims (issue 14): inertia, gravity term (the mass), flow gain k_q and bulk modulus within
5 %, the viscous friction sigma2 within 10 %, and ARCBF with the identified scenario within
:data:`RMS_RATIO_AIM` times its RMS with the true values (1.2 on the paper's scenario, 2 on
the rig's).
"""

from __future__ import annotations

import copy
import math
import random
import tempfile
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

from controller.params import Scenario, load_scenario, load_scenario_mapping
from hil.identification.excite import EXCITATION_S, run_excitation
from hil.identification.fit import Estimate, Identification, apply, identify
from hil.loops.offline import run_offline

#: key -> how far the truth may be from the scenario: each drawn 20-50 % up or down.
DRAWN = ("arm.inertia_kg_m2", "arm.mass_kg", "truth.sigma0_nm_per_rad",
         "truth.sigma2_nm_s_per_rad", "truth.bulk_modulus_pa", "truth.leakage_m3_per_s_pa",
         "valve.flow_gain_m2_per_s_sqrt_pa")
#: Relative spread of the drawn truth.
DRAWN_SPREAD = (0.2, 0.5)
#: Aim per key: the largest relative error of the identified value.
VALUE_AIMS = {"arm.inertia_kg_m2": 0.05, "arm.mass_kg": 0.05,
              "valve.flow_gain_m2_per_s_sqrt_pa": 0.05, "truth.bulk_modulus_pa": 0.05,
              "truth.sigma2_nm_s_per_rad": 0.10}
#: Aim: ARCBF's RMS with the identified scenario over its RMS with the true values, by scenario
#: name (any other: the rig's, the looser).
RMS_RATIO_AIM = {"paper": 1.2, "rig": 2.0}
#: The tracking run: Case 1 for this long [s].
TRACKING_S = 10.0


def drawn_truth_mapping(mapping: dict, seed: int) -> dict:
    """``mapping`` (a parsed scenario) with every :data:`DRAWN` value moved 20-50 % up or down."""
    rng = random.Random(seed)
    out = copy.deepcopy(mapping)
    for key in DRAWN:
        table, name = key.split(".")
        sign = rng.choice((-1.0, 1.0))
        out[table][name] = float(out[table][name]) * (1.0 + sign * rng.uniform(*DRAWN_SPREAD))
    out["scenario"]["name"] = f"{mapping['scenario']['name']}-drawn-{seed}"
    return out


def true_values(truth: Scenario, keys=DRAWN) -> dict[str, float]:
    """The scenario's value of each key (``table.name``; default: every :data:`DRAWN` one)."""
    return {key: float(getattr(getattr(truth, key.split(".")[0]), key.split(".")[1])) for key in keys}


@dataclass
class BenchResult:
    scenario: str
    seed: int
    truth: dict[str, float]
    base: dict[str, float]
    identification: Identification
    rms_deg: dict[str, float]
    """ARCBF's RMS on Case 1 with design models "identified", "true" and "as shipped"."""
    excite_s: float
    identify_s: float

    @property
    def ratio(self) -> float:
        return self.rms_deg["identified"] / self.rms_deg["true"]

    @property
    def ratio_aim(self) -> float:
        return RMS_RATIO_AIM.get(self.scenario, RMS_RATIO_AIM["rig"])

    def error(self, key: str) -> float:
        """The estimate's relative error, identified or not (NaN: no value at all)."""
        return self.identification.estimate(key).value / self.truth[key] - 1.0

    def misses(self) -> list[str]:
        out = []
        for key, aim in VALUE_AIMS.items():
            err = self.error(key)
            if not self.identification.estimate(key).identified:
                out.append(f"{key}: not identified (aim within {aim:.0%})")
            elif not abs(err) <= aim:
                out.append(f"{key}: {err:+.2%} (aim within {aim:.0%})")
        if not self.ratio <= self.ratio_aim:
            out.append(f"ARCBF identified/true RMS {self.ratio:.3g} (aim <= {self.ratio_aim:g})")
        return out

    def table(self) -> str:
        lines = [f"identification bench: scenario {self.scenario}, truth drawn with seed {self.seed} "
                 f"(excite {self.excite_s:.1f} s, identify {self.identify_s:.1f} s wall)",
                 "",
                 f"{'key':34} {'truth/base':>10} {'truth':>11} {'identified':>11} {'error':>8} "
                 f"{'std':>7} {'aim':>5}  ok"]
        for e in self.identification.estimates:
            key = e.key
            aim = VALUE_AIMS.get(key)
            err = self.error(key)
            ok = "-" if aim is None else ("yes" if e.identified and abs(err) <= aim else "NO")
            lines.append(
                f"{key:34} {self.truth[key] / self.base[key] - 1.0:+10.0%} {self.truth[key]:11.4g} "
                f"{e.value:11.4g} {err:+8.2%} {e.rel_std:7.2%} {'' if aim is None else f'{aim:.0%}':>5}  "
                f"{ok}{'' if e.identified else ' (not identified)'}")
        r = self.rms_deg
        lines += ["", "ARCBF on case1, RMS error against the drawn arm:",
                  f"  identified scenario  {r['identified']:.4g} deg",
                  f"  true values          {r['true']:.4g} deg",
                  f"  scenario as shipped  {r['shipped']:.4g} deg",
                  f"  identified / true    {self.ratio:.3f} (aim <= {self.ratio_aim:g})"]
        lines += [""] + [f"note: {n}" for n in self.identification.notes]
        misses = self.misses()
        lines.append("all aims met" if not misses else "missed: " + "; ".join(misses))
        return "\n".join(lines)


def run_bench(scenario_path: Path, seed: int = 5, *, out: Path | None = None,
              excitation_s: float = EXCITATION_S, tracking_s: float = TRACKING_S) -> BenchResult:
    """Draw the arm, excite, identify, and track with the three design models.

    Raises:
        ConfigError: the scenario cannot be read or is invalid.
        TrajectoryError: the excitation does not fit the scenario's arm.
    """
    scenario = load_scenario(scenario_path)          # ConfigError: unreadable, not TOML, invalid
    mapping = tomllib.loads(Path(scenario_path).read_text(encoding="utf-8"))
    truth = load_scenario_mapping(drawn_truth_mapping(mapping, seed), f"{scenario_path} drawn with seed {seed}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(out) if out is not None else Path(tmp)
        t0 = time.perf_counter()
        run = run_excitation(scenario, root, truth=truth, duration_s=excitation_s)
        t1 = time.perf_counter()
        ident = identify([run], scenario)
        t2 = time.perf_counter()
    identified = load_scenario_mapping(apply(mapping, ident, scenario), "identified")
    exact = Identification([Estimate(k, v, 0.0, True) for k, v in true_values(truth).items()], [])
    true_design = load_scenario_mapping(apply(mapping, exact, scenario), "true values")
    case = scenario.cases[0]

    def rms(design: Scenario) -> float:
        return run_offline(design, design.case(case.name), "ARCBF", tracking_s,
                           truth=truth).metrics["rms_deg"]

    keys = [e.key for e in ident.estimates]
    return BenchResult(scenario.name, seed, true_values(truth, keys), true_values(scenario, keys), ident,
                       {"identified": rms(identified), "true": rms(true_design), "shipped": rms(scenario)},
                       t1 - t0, t2 - t1)
