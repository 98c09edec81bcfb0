"""The commissioning report: ``commission.json`` (every check, its figures and the fixes) and
``commission.png`` (the pulses: the command and the spool, the angle, the pressures, each
against the scenario's plant under the same commands)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from controller.params import Scenario
from hil.commissioning.checks import Check, Evidence
from hil.commissioning.program import PulsePlan
from hil.node.rundir import json_safe


def write_report(json_path: Path, figure_path: Path, checks: list[Check], evidence: Evidence, fixes: list,
                 scenario: Scenario, plan: PulsePlan, meta: dict[str, Any]) -> Path | None:
    """Write both files; returns the figure's path (None if matplotlib could not draw it)."""
    report = {
        **meta,
        "ok": all(c.ok for c in checks),
        "problems": [c.name for c in checks if not c.ok],
        "checks": [c.as_dict() for c in checks],
        "fixes": [{"check": f.check, "description": f.description,
                   "rig_edits": [list(e) for e in f.rig_edits], "scenario_keys": f.scenario_keys} for f in fixes],
        "plan": {"windows_s": plan.windows(), "pulse_v": plan.pulse_fraction * scenario.valve.u_max_v,
                 "max_excursion_deg": math.degrees(plan.max_excursion_rad)},
        "channels_corrected": evidence.corrected,
        "samples": len(evidence.t_rel_s),
    }
    json_path.write_text(json.dumps(json_safe(report), indent=2) + "\n")
    try:
        _figure(figure_path, checks, evidence, scenario)
    except ImportError:
        return None
    return figure_path


def _figure(path: Path, checks: list[Check], ev: Evidence, scenario: Scenario) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, log, twin = ev.t_rel_s, ev.raw or ev.log, ev.twin
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    ax = axes[0]
    ax.plot(t, log["u_v"], color="k", lw=1, label="u [V]")
    if np.isfinite(log["x_v_m"]).any():
        k = 1.0 / scenario.valve.spool_gain_m_per_v
        ax.plot(t, log["x_v_m"] * k, lw=1, label="spool x_v / k_i [V], measured")
        ax.plot(t, twin["x_v_m"] * k, "--", lw=1, label="spool, the scenario's")
    ax.set_ylabel("command")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[1]
    ax.plot(t, np.degrees(log["q_rad"]), lw=1, label="q measured")
    ax.plot(t, np.degrees(twin["q_rad"]), "--", lw=1, label="q, the scenario's plant")
    ax.set_ylabel("angle [deg]")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[2]
    for ch in ("p1", "p2"):
        line, = ax.plot(t, log[f"{ch}_pa"] / 1e6, lw=1, label=f"{ch.upper()} measured")
        ax.plot(t, twin[f"{ch}_pa"] / 1e6, "--", lw=1, color=line.get_color(), label=f"{ch.upper()}, the scenario's")
    ax.set_ylabel("pressure [MPa]")
    if ev.corrected:
        ax.set_title("as received; the checks found " + ", ".join(
            f"{a.upper()} carrying {b.upper()}" for a, b in ev.corrected.items()), fontsize=9)
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    ax = axes[3]
    if np.isfinite(log["ps_pa"]).any():
        ax.plot(t, log["ps_pa"] / 1e6, lw=1, label="Ps measured")
    ax.axhline(scenario.supply.supply_pressure_pa / 1e6, ls="--", color="k", lw=1, label="supply, the scenario's")
    ax.set_ylabel("supply [MPa]")
    ax.set_xlabel("time from the first sample [s]")
    ax.legend(loc="upper right", fontsize=8)
    for ax in axes:
        for name, (a, b) in ev.windows.items():
            if name.startswith("pulse"):
                ax.axvspan(a, b, color="0.9", zorder=0)
        ax.grid(True, lw=0.3)
    problems = [c.name for c in checks if not c.ok]
    fig.suptitle("hil commission: " + ("no problem" if not problems else "PROBLEM: " + ", ".join(problems)),
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
