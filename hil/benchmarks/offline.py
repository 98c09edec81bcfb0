"""The offline benchmark (``hil benchmark``): controller compute per step and closed-loop speed.

Measured in one run and reported as ratios (step time per control period, simulated
seconds per wall second, telemetry's cost per control period), as absolute timings on a
shared 2-core machine are noisy. Telemetry's own time per period (the timing dict and the
push, :func:`measure_telemetry`) may take at most 5 % of a control period
(:data:`TELEMETRY_PERIOD_BUDGET`): what a real-time loop has to spare for it, whatever the compute costs (a ratio of the
compute with telemetry on against off grew from 1.05 to 1.5 when the laws were compiled and the
compute shrank, the telemetry unchanged). :mod:`hil.benchmarks.realtime` measures the same in
the real-time loop over the bus.

Every controller of the registry is timed, the law alone beside the whole step where an
estimator is in front (``[estimation]``); the closed loop is also timed as campaigns run it
(:func:`hil.loops.offline.run_offline`: the compiled loop of :mod:`hil.loops.compiled` beside
the Python loop, recording off and recording on; on the scenario given and on the shipped rig
scenario, whose closed loop issue 22 aims at 150x real time, 40x recording on) and a campaign's runs per
minute (the shipped robustness campaign's first runs, whole, in this process, by either loop).
Since issue 22 the laws' and the Kalman filter's arithmetic is compiled
(:mod:`controller.kernels`); the plain-Python laws they replaced live in tests/ only (which
``hil`` does not import), so the report sets the compiled numbers beside the Python law's as
measured on the commit before the change (:data:`PYTHON_LAW_US`), with that measurement's
date: a ratio across days on this host is good to a factor of 2-3. The loops are both in
``hil``, and are measured side by side.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from pathlib import Path

from controller import kernels
from controller.errors import ConfigError
from controller.registry import CONTROLLERS, make_controller
from controller.trajectory import PaperTrajectory
from hil.loops.inprocess import InProcessLink
from hil.loops.offline import run_offline
from plant_emulator.plant import HydraulicArmPlant
from plant_emulator.sensors import SensorModel

#: Telemetry's own time per period (the mean) may be at most this share of a control period
#: (``hil benchmark``'s judgement).
TELEMETRY_PERIOD_BUDGET = 0.05
#: The on/off ratio of the mean work per period that :mod:`hil.benchmarks.realtime` judges a
#: real-time loop's telemetry by (``hil benchmark`` reports the offline ratio, and no longer
#: judges by it: offline the compute is the compiled law and plant, a few us).
TELEMETRY_BUDGET = 1.10

#: The plain-Python laws' step medians (us) on the commit before they were compiled (a9d20fb),
#: per scenario and controller: the whole step with its signals read and, behind an estimator,
#: the law alone; measured by the same method as :func:`measure` on this 2-core host,
#: alternating with the compiled laws (see :data:`PYTHON_LAW_MEASURED`).
PYTHON_LAW_US: dict[tuple[str, str], tuple[float, float | None]] = {
    ("paper", "ARCBF"): (27.1, None), ("paper", "PID"): (5.2, None),
    ("rig", "ARCBF"): (72.3, 52.6), ("rig", "PID"): (25.0, 6.8),
}
PYTHON_LAW_MEASURED = "2026-12-21, two rounds interleaved with the compiled law's"


def _shipped_rig():
    """The shipped rig scenario (controller/scenarios/rig.toml), None where it is not installed."""
    from controller.params import load_scenario, paper_scenario_path

    path = paper_scenario_path().with_name("rig.toml")
    return load_scenario(path) if path.exists() else None


def _percentile(sorted_values: list[float], q: float) -> float:
    return sorted_values[min(len(sorted_values) - 1, int(q * len(sorted_values)))]


def _warm_plant(scenario) -> None:
    """Load the plant's compiled kernels (0.3 s the first time in a process) outside the timing."""
    plant = HydraulicArmPlant(scenario)
    plant.advance(0.0, scenario.timing.control_period_s, scenario.timing.plant_substeps)
    plant.acceleration()


def _timed_run(scenario, controller_name: str, n: int, law_only: bool) -> tuple[list[int], float]:
    """``n`` periods of Case 1 in the closed loop: the ns of each period's whole step with its
    signals read, or with ``law_only`` of the law's own step and signals behind the estimator
    (a scenario with one only; the rig's pair, which steps in one call, then takes two, the
    estimator's update and the law's step); and the wall time of the whole run (s)."""
    trajectory = PaperTrajectory(scenario.cases[0].trajectory)
    controller = make_controller(controller_name, scenario, trajectory)
    period = scenario.timing.control_period_s
    link = InProcessLink(HydraulicArmPlant(scenario), SensorModel(scenario.sensors), period,
                         scenario.timing.plant_substeps)
    times: list[int] = []
    clock = time.perf_counter_ns
    step = controller.step
    if law_only:
        inner = controller.controller
        law_step = inner.step

        def timed(t, m):
            t0 = clock()
            command = law_step(t, m)
            inner.signals
            times.append(clock() - t0)
            return command

        inner.step = timed
        controller.controller = inner       # the pair then steps in two calls, the law's timed
        start = time.perf_counter()
        for _ in range(n):
            sample = link.read()
            command = step(sample.t_s, sample.measurement)
            controller.signals
            link.write(command)
    else:
        start = time.perf_counter()
        for _ in range(n):
            sample = link.read()
            t0 = clock()
            command = step(sample.t_s, sample.measurement)
            controller.signals
            times.append(clock() - t0)
            link.write(command)
    return times, time.perf_counter() - start


def measure(scenario, controller_name: str, seconds: float) -> dict[str, float]:
    """Closed loop on Case 1 at the scenario's eps: per-step controller time and the RTF.

    ``step_*`` is the controller's whole step (the estimator in front where the scenario has
    one) with its signals read, as every loop reads them each period (the recorder, telemetry;
    the compiled laws build them on that read); ``law_median_us`` the law's own step and
    signals behind the estimator (NaN without one), timed in a second run of its own so that
    its clock does not count in the whole step's."""
    _warm_plant(scenario)
    period = scenario.timing.control_period_s
    n = int(round(seconds / period))
    step_ns, wall = _timed_run(scenario, controller_name, n, law_only=False)
    has_estimator = scenario.estimation.method != "none"      # make_controller wraps the law
    law_ns = _timed_run(scenario, controller_name, n, law_only=True)[0] if has_estimator else []
    step_us = sorted(x / 1000.0 for x in step_ns)
    median = statistics.median(step_us)
    law = statistics.median(law_ns) / 1000.0 if law_ns else math.nan
    return {"controller": controller_name, "steps": n,
            "step_median_us": median, "step_p99_us": _percentile(step_us, 0.99),
            "step_median_per_period": median * 1e-6 / period,
            "step_p99_per_period": _percentile(step_us, 0.99) * 1e-6 / period,
            "law_median_us": law, "estimator_median_us": median - law if law_ns else math.nan,
            "closed_loop_real_time_factor": n * period / wall}


def measure_offline_loop(scenario, controller_name: str, seconds: float) -> dict[str, float]:
    """:func:`hil.loops.offline.run_offline` on Case 1 as campaigns run it (the residual monitor
    watching): simulated seconds per wall second of its loop by the compiled loop (NaN where it
    cannot run the scenario) and by the Python loop, recording off (``rtf_compiled``,
    ``rtf_recording_off``) and recording on, every row a Recording (``rtf_recording_on_compiled``,
    ``rtf_recording_on``: the study's runs, which keep theirs for the figures), one after the
    other."""
    case = scenario.cases[0]
    kw = dict(residuals="watch")
    run_offline(scenario, case, controller_name, 0.05, record=False, **kw)    # imports, kernels
    rtf = {}
    for record in (False, True):
        try:
            fast = run_offline(scenario, case, controller_name, seconds, record=record, loop="compiled", **kw)
            rtf[record] = seconds / fast.wall_s
        except ConfigError:
            rtf[record] = math.nan
    off = run_offline(scenario, case, controller_name, seconds, record=False, loop="python", **kw)
    on = run_offline(scenario, case, controller_name, seconds, record=True, loop="python", **kw)
    return {"controller": controller_name, "seconds": seconds,
            "rtf_compiled": rtf[False], "rtf_recording_off": seconds / off.wall_s,
            "rtf_recording_on_compiled": rtf[True], "rtf_recording_on": seconds / on.wall_s}


def measure_campaign(runs: int = 4) -> dict[str, float]:
    """The shipped robustness campaign's first ``runs`` runs (20 s each), one after the other in
    this process, as a worker executes them (:func:`hil.campaign.execute.execute_run`): runs per
    minute per core by the compiled loop and by the Python loop, and whether their rows agree."""
    from hil.campaign.execute import execute_run, warm_up
    from hil.campaign.spec import load_campaign, shipped_campaign_path

    campaign = load_campaign(shipped_campaign_path("robustness"))
    todo = list(campaign.runs[:runs])
    warm_up()
    out: dict[str, float] = {"runs": len(todo)}
    rows = {}
    for loop in ("auto", "python"):
        start = time.perf_counter()
        rows[loop] = [execute_run(r, loop) for r in todo]
        out[f"runs_per_min_{'compiled' if loop == 'auto' else 'python'}"] = (
            60.0 * len(todo) / (time.perf_counter() - start))
    skip = {"wall_s", "loop_wall_s", "worker", "attempts"}

    def same(a, b) -> bool:
        return all(a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]) for k in a if k not in skip)

    out["rows_identical"] = all(same(a, b) for a, b in zip(rows["auto"], rows["python"]))
    out["campaign_runs"] = len(campaign.runs)
    return out


def measure_telemetry(scenario, seconds: float, block: int = 250) -> dict[str, float]:
    """ARCBF on Case 1 offline, telemetry off and on in alternate blocks of ``block`` periods.

    The compute per period is what the loops report as ``compute_s``: read + step + write
    (offline, read samples the sensors and write integrates the plant). "On" adds what the
    loop does for telemetry: the timing dict and :meth:`hil.telemetry.Telemetry.push`,
    while the worker process sends to an .rrd as in a run. Alternating blocks in one closed
    loop keep the load of a shared machine out of the ratio. Reported: the on/off ratios of
    the mean (the budget, 1.10: it carries every push) and of the median; the telemetry's
    own time per period, also against the controller step alone (the strictest
    denominator); and one push in a tight loop.
    """
    import tempfile

    from hil.telemetry import TelemetryConfig, open_telemetry

    case = scenario.cases[0]
    period = scenario.timing.control_period_s
    n = int(round(seconds / period))
    clock = time.perf_counter_ns
    controller = make_controller("ARCBF", scenario, PaperTrajectory(case.trajectory))
    link = InProcessLink(HydraulicArmPlant(scenario), SensorModel(scenario.sensors), period,
                         scenario.timing.plant_substeps)
    off: list[int] = []
    on: list[int] = []
    step: list[int] = []
    telemetry_ns: list[int] = []
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "bench.rrd"
        tel = open_telemetry(TelemetryConfig(rrd_path=rrd), name="benchmark", scenario=scenario)
        with tel:
            push = tel.push
            for k in range(2 * n):
                t0 = clock()
                sample = link.read()
                t1 = clock()
                command = controller.step(sample.t_s, sample.measurement)
                t2 = clock()
                link.write(command)
                t3 = clock()
                step.append(t2 - t1)
                if (k // block) % 2:
                    push(sample, command, controller.signals,
                         {"read_s": (t1 - t0) * 1e-9, "step_s": (t2 - t1) * 1e-9,
                          "write_s": (t3 - t2) * 1e-9, "compute_s": (t3 - t0) * 1e-9}, None, k)
                    t4 = clock()
                    on.append(t4 - t0)
                    telemetry_ns.append(t4 - t3)
                else:
                    off.append(t3 - t0)
                if k & 1023 == 1023:
                    tel.wait_for_logger(8192)           # as the offline loop does
            signals = controller.signals
            timing = {"read_s": 1e-5, "step_s": 1e-5, "write_s": 1e-5, "compute_s": 1e-5}
            tel.wait_for_logger(0)
            t0 = clock()
            for k in range(2 * n, 2 * n + 2000):       # one push, hot, into the same ring
                push(sample, command, signals, timing, None, k)
            push_ns = (clock() - t0) / 2000
        rrd_bytes = rrd.stat().st_size
    med_off, med_on = statistics.median(off), statistics.median(on)
    mean_off, mean_on = statistics.fmean(off), statistics.fmean(on)
    tel_mean = statistics.fmean(telemetry_ns)
    return {"periods_each": len(on), "off_median_us": med_off / 1e3, "on_median_us": med_on / 1e3,
            "off_mean_us": mean_off / 1e3, "on_mean_us": mean_on / 1e3,
            "median_ratio": med_on / med_off, "mean_ratio": mean_on / mean_off,
            "telemetry_mean_us": tel_mean / 1e3,
            "telemetry_per_step": tel_mean / statistics.fmean(step),
            "push_us": push_ns / 1e3, "dropped_rows": tel.dropped_rows,
            "rrd_bytes_per_s": rrd_bytes / ((2 * n + 2000) * period)}


def run_benchmark(scenario, seconds: float, *, telemetry: bool = True, campaign_runs: int = 4,
                  emit: Callable[[str], None] = print) -> tuple[list[dict], bool]:
    """``hil benchmark``: :func:`measure` every controller, :func:`measure_offline_loop` ARCBF and
    PID (on ``scenario`` and, when it is another, on the shipped rig scenario: the closed loop
    issue 22 aims at 150x real time), :func:`measure_campaign` (``campaign_runs`` runs; 0: skip), then (``telemetry``)
    :func:`measure_telemetry`; ``emit`` gets the report's lines as they are measured.
    Returns the results (as the ``--json`` file holds them) and whether telemetry stayed
    within :data:`TELEMETRY_PERIOD_BUDGET` of a control period."""
    period_ms = scenario.timing.control_period_s * 1e3
    results: list[dict] = [measure(scenario, name, seconds) for name in CONTROLLERS]
    estimator = scenario.estimation.method
    emit(f"control period {period_ms:.3f} ms, {seconds:g} simulated s per controller "
         f"(Case 1, eps = {scenario.valve.eps_m:g} m, RK4 x{scenario.timing.plant_substeps}; "
         f"scenario {scenario.name!r}"
         + ("" if estimator == "none" else f", each step with the {estimator} estimator in front")
         + ")")
    emit(f"{'controller':<10} {'median us':>10} {'p99 us':>9} {'median/period':>14} "
         f"{'p99/period':>11} {'law us':>7} {'closed-loop RTF':>16}")
    for r in results:
        emit(f"{r['controller']:<10} {r['step_median_us']:10.1f} {r['step_p99_us']:9.1f} "
             f"{r['step_median_per_period']:14.1%} {r['step_p99_per_period']:11.1%} "
             f"{r['law_median_us']:7.1f} {r['closed_loop_real_time_factor']:15.2f}x")
    emit("compiled (controller.kernels" + ("" if kernels.COMPILED else ", NOT compiled: NUMBA_DISABLE_JIT")
         + "): the ARC laws, the valve-aware step, the spool model, the command filter, the PID, "
           "the pressure observer, the Kalman filter and ESO, the paper's reference (the Kalman "
           "filter or ESO in front of the valve-aware law in one call); Python: the other "
           "estimators (difference, savgol, levant), the motion references")
    before = [(r, PYTHON_LAW_US.get((scenario.name, r["controller"]))) for r in results]
    before = [(r, b) for r, b in before if b is not None]
    if before:
        emit(f"the plain-Python law before (a9d20fb, measured {PYTHON_LAW_MEASURED}; a ratio "
             f"across days here is good to 2-3x):")
        for r, (step_us, law_us) in before:
            text = f"  {r['controller']:<8} step {step_us:6.1f} us -> {r['step_median_us']:5.1f} us " \
                   f"({step_us / r['step_median_us']:.1f}x)"
            if law_us is not None and math.isfinite(r["law_median_us"]):
                text += f", law {law_us:6.1f} us -> {r['law_median_us']:5.1f} us " \
                        f"({law_us / r['law_median_us']:.1f}x)"
            emit(text)
    rig = None if scenario.name == "rig" else _shipped_rig()
    for where, sc in (("", scenario), ("the rig scenario's ", rig)):
        if sc is None:
            continue
        for name in ("ARCBF", "PID"):
            loop = measure_offline_loop(sc, name, seconds)
            compiled_text = (f"{loop['rtf_compiled']:.0f}x compiled (hil.loops.compiled), "
                             if math.isfinite(loop["rtf_compiled"]) else
                             "the compiled loop cannot run this scenario (hil.loops.compiled.eligible), ")
            on_text = (f"{loop['rtf_recording_on_compiled']:.0f}x compiled, "
                       if math.isfinite(loop["rtf_recording_on_compiled"]) else "")
            emit(f"{where or ''}closed loop as campaigns run it (run_offline, {name}, Case 1"
                 + (f", {sc.timing.control_period_s * 1e3:g} ms period" if where else "")
                 + f", real time per core): {compiled_text}{loop['rtf_recording_off']:.1f}x by the Python "
                   f"loop recording off; recording on {on_text}{loop['rtf_recording_on']:.1f}x by the "
                   f"Python loop")
            results.append({"rig_offline_loop" if where else "offline_loop": loop})
    if campaign_runs:
        c = measure_campaign(campaign_runs)
        emit(f"the robustness campaign's first {c['runs']} runs (20 s each) in one process: "
             f"{c['runs_per_min_compiled']:.0f} runs per minute per core compiled, "
             f"{c['runs_per_min_python']:.0f} by the Python loop; rows identical: {c['rows_identical']} "
             f"(its {c['campaign_runs']} runs on 2 cores: ~{c['campaign_runs'] / (2 * c['runs_per_min_compiled']):.1f} min "
             f"compiled, ~{c['campaign_runs'] / (2 * c['runs_per_min_python']):.1f} min Python)")
        results.append({"campaign": c})
    within = True
    if telemetry:
        t = measure_telemetry(scenario, seconds)
        share = t["telemetry_mean_us"] * 1e-3 / period_ms
        t["telemetry_per_period"] = share
        emit(f"telemetry (ARCBF): {t['telemetry_mean_us']:.2f} us a period, {share:.2%} of the "
             f"{period_ms:g} ms control period (budget {TELEMETRY_PERIOD_BUDGET:.0%}); compute = read + "
             f"step + write per period, mean {t['on_mean_us']:.1f} us on / {t['off_mean_us']:.1f} us off "
             f"= {t['mean_ratio']:.3f}, median {t['median_ratio']:.3f}")
        emit(f"  telemetry {t['telemetry_per_step']:.1%} of the controller step alone; one push, hot, "
             f"{t['push_us']:.2f} us; .rrd {t['rrd_bytes_per_s'] / 1e6:.2f} MB per simulated s")
        results.append({"controller": "ARCBF", "telemetry": t})
        if share > TELEMETRY_PERIOD_BUDGET:
            emit(f"telemetry takes more than {TELEMETRY_PERIOD_BUDGET:.0%} of a control period")
            within = False
    return results, within
