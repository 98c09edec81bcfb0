"""The controller guard on issue 19's limit-cycling case, measured (README "The controller
guard").

The case: rig.toml as it was before the valve-aware law (the static law of eq. 19), with the
paper's gains k1 = 200, k2 = 5e7, k3 = 80, against the rig's 50 Hz spool with one period of
delay: a limit cycle that saturates from a few tens of ms. The tool runs Case 1 at eps = 1e-5 m
(backlash) offline three times: unguarded (``watch``: the trip is noted, the law goes on),
guarded (``pid``: the hand-over), and the PID alone, and prints

* the first saturation of the unguarded run, and the guard's trip (time, reason, message);
* the trip's delay after the first saturation (aim: at most 0.2 s) and |e| at the switch (aim:
  below 0.01 deg);
* the guarded run's RMS and max |e|, and its RMS after ``--settle-s`` against the PID's over the
  same seconds (aim: the PID's accuracy), and the guarded run's saturated share.

Exit status 0 when the three aims hold, 1 otherwise.

Run: python tools/guard_check.py [--duration-s 8] [--settle-s 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.params import Scenario, load_scenario  # noqa: E402
from hil.loops.offline import run_offline  # noqa: E402

R = dataclasses.replace
#: Issue 19's aims for the guard.
MAX_TRIP_DELAY_S = 0.2
MAX_ERROR_AT_SWITCH_DEG = 0.01
PID_RMS_TOLERANCE = 0.10


def paper_gains_static(rig: Scenario) -> Scenario:
    """rig.toml with the static law, the paper's gains, no lumped disturbances, no pressure
    observer: the limit-cycling case of issue 19."""
    arc = R(rig.arc, k1_per_s=200.0, k2_pa_s_per_rad=5e7, k3_per_s=80.0,
            valve=R(rig.arc.valve, model="static"),
            disturbance=R(rig.arc.disturbance, gamma_d1n_pa_per_rad=0.0, gamma_d2n_per_s2=0.0))
    return R(rig, arc=arc, estimation=R(rig.estimation, pressure_observer_hz=0.0)).with_valve(1e-5, "backlash")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", type=Path,
                        default=Path(__file__).resolve().parents[1] / "controller" / "scenarios" / "rig.toml")
    parser.add_argument("--duration-s", type=float, default=8.0)
    parser.add_argument("--settle-s", type=float, default=5.0,
                        help="the PID's accuracy is compared from this time on")
    args = parser.parse_args(argv)
    scenario = paper_gains_static(load_scenario(args.scenario))
    case = scenario.case("case1")

    watched = run_offline(scenario, case, "ARCBF", args.duration_s, fallback="watch")
    sat = watched.recording["saturated"] > 0
    if not sat.any():
        print("the unguarded law never saturated: not the limit-cycling case")
        return 1
    first_saturation = float(watched.recording["t_s"][np.argmax(sat)])
    print(f"unguarded ARCBF (paper gains, static law): first saturation at {first_saturation:.3f} s, "
          f"saturated {100 * watched.saturated_fraction:.0f} % of {args.duration_s:g} s, "
          f"RMS {watched.metrics['rms_deg']:.3g} deg")

    guarded = run_offline(scenario, case, "ARCBF", args.duration_s, fallback="pid")
    trip = guarded.guard
    if trip is None:
        print("the guard did not trip")
        return 1
    rec = guarded.recording
    t, e_deg = rec["t_s"], np.degrees(rec.tracking_error_rad())
    e_switch = float(abs(e_deg[min(np.searchsorted(t, trip.t_s), len(t) - 1)]))
    delay = trip.t_s - first_saturation
    print(f"guard: {trip.reason} at {trip.t_s:.3f} s ({delay * 1e3:+.0f} ms from the first saturation; "
          f"aim <= {MAX_TRIP_DELAY_S * 1e3:.0f} ms): {trip.message}")
    print(f"  |e| at the switch {e_switch:.2e} deg (aim < {MAX_ERROR_AT_SWITCH_DEG:g}), "
          f"PID from {trip.u_in_force_v:+.3f} V")

    pid = run_offline(scenario, case, "PID", args.duration_s)
    e_pid = np.degrees(pid.recording.tracking_error_rad())
    late = t >= args.settle_s
    rms = float(np.sqrt(np.mean(e_deg[late] ** 2)))
    rms_pid = float(np.sqrt(np.mean(e_pid[late] ** 2)))
    print(f"guarded run: RMS {guarded.metrics['rms_deg']:.3g} deg, max |e| {np.abs(e_deg).max():.3g} deg, "
          f"saturated {100 * guarded.saturated_fraction:.1f} %")
    print(f"  after {args.settle_s:g} s: RMS {rms:.3g} deg, the PID alone {rms_pid:.3g} deg "
          f"(ratio {rms / rms_pid:.3f}; aim within {100 * PID_RMS_TOLERANCE:.0f} %)")
    ok = (delay <= MAX_TRIP_DELAY_S and e_switch < MAX_ERROR_AT_SWITCH_DEG
          and abs(rms / rms_pid - 1.0) <= PID_RMS_TOLERANCE)
    print("aims:", "met" if ok else "MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
