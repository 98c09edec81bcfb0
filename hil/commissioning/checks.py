"""The commissioning checks: a pulse run's samples against the scenario's model, one verdict each.

Given the log of :class:`~hil.commissioning.program.PulseProgram` and the scenario,
:func:`judge` returns one :class:`Check` per question (:data:`CHECK_NAMES`):

* ``envelope``: the pulses ran as planned (no abort).
* ``channels``: each pressure channel is the one it claims to be. In the first
  ``onset_s`` of the positive pulse (from rest) P1 rises, P2 falls and the supply does not
  move: the sign of each channel names it (P1 and P2 swapped, the supply on a chamber's
  port).
* ``polarity``: u > 0 moves q the scenario's way. The sign of the angle's response against
  the scenario's plant (:mod:`hil.commissioning.twin`) with the pressures' patterns tells an
  encoder counting backwards from a valve whose ports are reversed.
* ``scale``: how far the angle moves against how far the scenario's plant moves it under
  the same commands: the flow the spool's opening and the cylinder's area give. The valve's
  flow gain and the arm's load are only known to some tens of percent, so a ratio inside
  ``1 / scale_tolerance .. scale_tolerance`` is OK; a power of two outside it is a wrong
  count per revolution.
* ``supply``: the supply transducer at rest against the scenario's supply pressure.
* ``balance``: the gravity balance at rest, P1 A1 - P2 A2 = m g L4 cos(q + beta0) / (dx_p/dq),
  against the transducers' accuracy class, the friction band and ``load_tolerance``: a
  transducer offset, or a load that is not the scenario's.
* ``latency``: the angle against the acceleration the pressures give (eq. 5, physically
  simultaneous), by cross-correlation of the two rates, against the same lag in the
  scenario's plant (its encoder latency and transducer lag); each pressure's onset after a
  command step against the scenario's plant's (its valve delay, spool and transducer lag
  included).
* ``spool``: where the valve reports its spool (CiA 408 0x6301, the native ValveSpool
  frame): f_n, zeta and the delay fitted to the commands, against the scenario's [spool].

In real time the two timing checks (``latency``, the spool's) read the host as much as the
rig: a loop that missed its deadlines, or an emulated rig that missed its sensor deadlines,
shifts the samples against the commands by milliseconds (measured: the emulated rig in
this process starved to 12-55 % missed sensor deadlines gave "the angle +5.6 ms late" and
a spool delay of 5.6 periods on a rig with neither). :func:`host_timing_problem` names such
a run from the node's metrics, and :func:`judge` then leaves both checks unjudged (SKIP,
with the host's figures) rather than blaming a cable; the other checks do not depend on
the timing and are judged.

Pure computation (numpy, scipy.optimize); no bus, no files.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.model import dxp_dq_m_per_rad
from controller.params import Scenario
from hil.commissioning.program import PulsePlan
from hil.commissioning.twin import at_rest, predict

#: A pressure's first departure after a command step counts as its latency only where the
#: scenario's plant departs this soon (s): later, the chamber's compliance sets it.
ONSET_HORIZON_S = 0.015

#: The checks :func:`judge` makes, in the order it reports them.
CHECK_NAMES = ("envelope", "channels", "polarity", "scale", "supply", "balance", "latency", "spool")


@dataclass(frozen=True)
class Tolerances:
    """What the checks let pass. Pressures in Pa, times in s, ratios plain."""

    onset_s: float = 0.04
    """The window after the valve starts moving in which the pressures' signs are read."""
    scale_tolerance: float = 1.4
    """The angle's response against the scenario's may be this many times larger or smaller
    (the valve's flow gain and the arm's load are known to some tens of percent)."""
    load_tolerance: float = 0.02
    """The gravity load at rest may differ from the scenario's by this fraction."""
    latency_tolerance_s: float = 0.005
    """A channel may be this much later (or earlier) than the scenario says."""
    spool_frequency_tolerance: float = 0.15
    """The spool's fitted f_n may differ from the scenario's by this fraction."""
    spool_damping_tolerance: float = 0.25
    """And its zeta by this much (absolute)."""
    supply_tolerance_fs: float = 0.005
    """The supply may read off its nominal by this fraction of full scale beyond the class."""
    delay_tolerance_periods: float = 0.5
    """The spool's fitted delay may differ from the scenario's by this many periods (lockstep)."""
    realtime_delay_tolerance_periods: float = 2.5
    """In real time: a sample's age and a command's wait for its SYNC add to the delay the
    loop sees (the emulated rig in process: 0.3-1.7 periods over the scenario's one, eight
    runs)."""
    realtime_miss_limit: float = 0.05
    """In real time: beyond this share of missed deadlines (the loop's, or an emulated
    rig's sensor deadlines) or of periods without a fresh sample, the timing checks judge
    the host, not the rig, and are left unjudged (:func:`host_timing_problem`)."""


HOST_TIMING_CHECKS = ("latency", "spool")
"""The checks a starved real-time run leaves unjudged (:func:`host_timing_problem`)."""


def host_timing_problem(metrics: dict[str, Any], tolerances: Tolerances | None = None) -> str | None:
    """Why a real-time run's timing cannot judge the rig's, from the controller node's
    metrics (its ``timing``; an emulated rig's ``emulator``), or None where it can."""
    tol = tolerances if tolerances is not None else Tolerances()
    limit = tol.realtime_miss_limit
    reasons = []
    timing = metrics.get("timing") or {}
    miss = timing.get("deadline_miss_rate")
    if isinstance(miss, (int, float)) and miss > limit:
        reasons.append(f"the loop missed {100 * miss:.1f} % of its deadlines")
    samples, repeated = timing.get("samples"), timing.get("repeated_samples")
    if isinstance(samples, int) and samples > 0 and isinstance(repeated, int) and repeated / samples > limit:
        reasons.append(f"{100 * repeated / samples:.1f} % of its periods had no fresh sample")
    emulator = metrics.get("emulator") or {}
    ticks, missed = emulator.get("ticks"), emulator.get("missed_sensor_deadlines")
    if isinstance(ticks, int) and ticks > 0 and isinstance(missed, int) and missed / ticks > limit:
        reasons.append(f"the emulated rig missed {100 * missed / ticks:.1f} % of its sensor deadlines")
    if not reasons:
        return None
    return (", ".join(reasons) + f" (over {100 * limit:g} %): the timing is the host's; run it again "
            f"on a quieter host (hil doctor) or in lockstep")


@dataclass(frozen=True)
class Check:
    """One verdict: ``ok``, a one-line finding, the fix where there is one, and the figures."""

    name: str
    ok: bool
    finding: str
    fix: str | None = None
    values: dict[str, Any] = field(default_factory=dict)
    skipped: bool = False
    """Not judged (a channel the rig lacks, an aborted program): counts as OK."""

    def line(self) -> str:
        """``name: OK finding`` or ``name: PROBLEM finding -> fix``."""
        verdict = "SKIP" if self.skipped else ("OK" if self.ok else "PROBLEM")
        text = f"{self.name:9s} {verdict:7s} {self.finding}"
        return text + (f"; fix: {self.fix}" if self.fix and not self.ok else "")

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "ok": self.ok, "skipped": self.skipped, "finding": self.finding,
                "fix": self.fix, "values": self.values}


@dataclass
class Evidence:
    """What the checks computed on the way, for the report's figure and JSON."""

    t_rel_s: np.ndarray
    log: dict[str, np.ndarray]
    twin: dict[str, np.ndarray]
    windows: dict[str, tuple[float, float]]
    corrected: dict[str, str] = field(default_factory=dict)
    """Measured channel -> what it was found to carry (a swap undone for the later checks)."""
    raw: dict[str, np.ndarray] = field(default_factory=dict)
    """The log as received (``log`` is it with what the checks found undone)."""


# --------------------------------------------------------------------------- helpers


def _sign(delta: float, threshold: float) -> int:
    return 0 if not math.isfinite(delta) or abs(delta) < threshold else (1 if delta > 0 else -1)


#: How each pressure moves as the valve opens positive, in the scenario's plant.
PATTERNS = {"p1": 1, "p2": -1, "ps": 0}


def _mean(x: np.ndarray, mask: np.ndarray) -> float:
    sel = x[mask]
    sel = sel[np.isfinite(sel)]
    return float(sel.mean()) if len(sel) else math.nan


def _noise(x: np.ndarray, mask: np.ndarray) -> float:
    """Sample-to-sample noise of ``x`` in ``mask`` (std of the first difference / sqrt 2)."""
    sel = x[mask]
    sel = sel[np.isfinite(sel)]
    return float(np.std(np.diff(sel)) / math.sqrt(2.0)) if len(sel) > 2 else 0.0


def _onset_delta(x: np.ndarray, t: np.ndarray, start_s: float, window_s: float) -> float:
    """How far ``x`` moved from just before ``start_s`` (its last 20 ms) to the end of the
    window after it (its last 10 ms)."""
    before = (t >= start_s - 0.02) & (t < start_s)
    after = (t >= start_s + window_s - 0.01) & (t < start_s + window_s)
    return _mean(x, after) - _mean(x, before)


def _onset_time(x: np.ndarray, t: np.ndarray, start_s: float, threshold: float, horizon_s: float) -> float:
    """The first time after ``start_s`` that ``x`` has left its value before it by ``threshold``
    (linear interpolation between samples); NaN if it does not within ``horizon_s``."""
    base = _mean(x, (t >= start_s - 0.02) & (t < start_s))
    idx = np.nonzero((t >= start_s) & (t < start_s + horizon_s))[0]
    prev = None
    for i in idx:
        d = abs(x[i] - base)
        if d >= threshold:
            if prev is None:
                return float(t[i])
            d0 = abs(x[prev] - base)
            frac = (threshold - d0) / (d - d0) if d != d0 else 1.0
            return float(t[prev] + frac * (t[i] - t[prev]))
        prev = i
    return math.nan


def _dead_time(x: np.ndarray, t: np.ndarray, start_s: float, low: float, high: float) -> float:
    """Where the line through ``x``'s crossings of ``low`` and ``high`` (away from its value
    before ``start_s``) meets that value: the response's dead time, to first order
    independent of how fast it rises."""
    t1, t2 = _onset_time(x, t, start_s, low, 0.2), _onset_time(x, t, start_s, high, 0.2)
    if not (math.isfinite(t1) and math.isfinite(t2)) or t2 <= t1:
        return t1
    return t1 - (t2 - t1) * low / (high - low)


def _gain(measured: np.ndarray, predicted: np.ndarray) -> float:
    """Least-squares gain g in measured ~ g predicted (both as deviations)."""
    ok = np.isfinite(measured) & np.isfinite(predicted)
    den = float(predicted[ok] @ predicted[ok])
    return float(measured[ok] @ predicted[ok] / den) if den > 0.0 else math.nan


def _lag_s(a: np.ndarray, b: np.ndarray, period_s: float, max_lag: int, min_lag: int) -> tuple[float, float]:
    """The lag (s) by which ``a`` follows ``b`` at the cross-correlation's peak, refined between
    samples by a parabola, and the correlation there."""
    a = a - a.mean()
    b = b - b.mean()
    best, best_c, cs = 0, -math.inf, {}
    for lag in range(min_lag, max_lag + 1):
        if lag >= 0:
            x, y = a[lag:], b[:len(b) - lag]
        else:
            x, y = a[:lag], b[-lag:]
        den = math.sqrt(float(x @ x) * float(y @ y))
        c = float(x @ y) / den if den > 0 else 0.0
        cs[lag] = c
        if c > best_c:
            best, best_c = lag, c
    frac = 0.0
    if min_lag < best < max_lag:
        c0, c1, c2 = cs[best - 1], cs[best], cs[best + 1]
        den = c0 - 2.0 * c1 + c2
        frac = 0.5 * (c0 - c2) / den if den < 0 else 0.0
    return (best + frac) * period_s, best_c


def _power_of_two(ratio: float) -> int | None:
    """n where |ratio| is within 5 % of 2**n, n != 0 (a wrong count per revolution)."""
    if not math.isfinite(ratio) or ratio == 0.0:
        return None
    n = round(math.log2(abs(ratio)))
    return n if n != 0 and abs(abs(ratio) / 2.0 ** n - 1.0) < 0.05 else None


def on_period_grid(log: dict[str, np.ndarray], period_s: float) -> dict[str, np.ndarray]:
    """``log`` on the control period's grid from its first sample: as it is where it is on it
    already (lockstep); else (real time: late periods, repeated samples) the samples
    interpolated linearly onto it and each step's command in its nearest slot, held to the
    next."""
    t = log["t_s"]
    if len(t) < 2 or np.all(np.abs(np.diff(t) - period_s) <= 1e-6 * period_s):
        return log
    grid = t[0] + period_s * np.arange(int(np.floor((t[-1] - t[0]) / period_s + 1e-9)) + 1)
    out = {"t_s": grid}
    # a command belongs to the grid slot nearest its step (a step late by less than half a
    # period is still its period's); a slot without a step holds the command before it
    held = np.clip(np.searchsorted(t, grid + 0.5 * period_s, side="right") - 1, 0, len(t) - 1)
    out["u_v"] = log["u_v"][held]
    for name, x in log.items():
        if name in out:
            continue
        ok = np.isfinite(x)
        out[name] = np.interp(grid, t[ok], x[ok]) if ok.sum() >= 2 else np.full(len(grid), np.nan)
    return out


# --------------------------------------------------------------------------- the spool fit


def spool_response(commands_v: np.ndarray, spool_gain_m_per_v: float, f_n_hz: float, zeta: float,
                   delay_periods: float, period_s: float, oversample: int = 1) -> np.ndarray:
    """x_v at each sample of a linear second-order spool (f_n, zeta) whose command k_i u acts
    ``delay_periods`` late (to 1 / ``oversample`` of a period), zero-order hold over each
    period: the sample k taken before command k acts, as the loop does."""
    from scipy.linalg import expm
    from scipy.signal import lfilter

    h = period_s / oversample
    wn = 2.0 * math.pi * f_n_hz
    a = np.array([[0.0, 1.0], [-wn * wn, -2.0 * zeta * wn]])
    m = expm(np.block([[a, np.array([[0.0], [wn * wn]])], [np.zeros((1, 3))]]) * h)
    phi, gam = m[:2, :2], m[:2, 2]
    # x_{j+1} = phi x_j + gam c_j, sample x_j[0]: as a filter of c,
    # (gam0 z^-1 + (phi01 gam1 - phi11 gam0) z^-2) / (1 - tr(phi) z^-1 + det(phi) z^-2)
    num = [0.0, gam[0], phi[0, 1] * gam[1] - phi[1, 1] * gam[0]]
    den = [1.0, -(phi[0, 0] + phi[1, 1]), phi[0, 0] * phi[1, 1] - phi[0, 1] * phi[1, 0]]
    fine = np.repeat(np.asarray(commands_v, dtype=float), oversample)
    shift = int(round(delay_periods * oversample))
    xc = spool_gain_m_per_v * np.concatenate([np.zeros(shift), fine])[:len(fine)]
    return lfilter(num, den, xc)[::oversample]


#: The fractional delay's resolution in :func:`fit_spool` (a tenth of a period).
DELAY_OVERSAMPLE = 10


def fit_spool(commands_v: np.ndarray, x_v_m: np.ndarray, spool_gain_m_per_v: float, period_s: float,
              max_delay_periods: int = 5, start_hz: tuple[float, ...] = (20.0, 60.0)) -> dict[str, float]:
    """f_n, zeta and the delay that best explain the reported spool positions: least squares
    over f_n and zeta from each start for each whole-period delay, then the delay refined to a
    tenth of a period within one period of the best (a real-time loop's delay is not whole)."""
    from scipy.optimize import least_squares

    ok = np.isfinite(x_v_m)

    def fit_at(d: float, starts, oversample: int) -> dict[str, float]:
        best: dict[str, float] | None = None
        for f0, z0 in starts:
            def residual(p: np.ndarray) -> np.ndarray:
                return (spool_response(commands_v, spool_gain_m_per_v, p[0], p[1], d, period_s,
                                       oversample) - x_v_m)[ok]
            fit = least_squares(residual, x0=[f0, z0], bounds=([2.0, 0.05], [0.45 / period_s, 5.0]),
                                x_scale=[10.0, 0.1])
            rms = float(np.sqrt(np.mean(fit.fun ** 2)))
            if best is None or rms < best["rms_m"]:
                best = {"f_n_hz": float(fit.x[0]), "zeta": float(fit.x[1]), "delay_periods": float(d),
                        "rms_m": rms}
        assert best is not None
        return best

    whole = min((fit_at(d, [(f, 0.7) for f in start_hz], 1) for d in range(max_delay_periods + 1)),
                key=lambda f: f["rms_m"])
    best = whole
    start = [(whole["f_n_hz"], whole["zeta"])]
    for i in range(-DELAY_OVERSAMPLE + 1, DELAY_OVERSAMPLE):
        d = whole["delay_periods"] + i / DELAY_OVERSAMPLE
        if i == 0 or d < 0.0:
            continue
        fit = fit_at(d, start, DELAY_OVERSAMPLE)
        if fit["rms_m"] < best["rms_m"] * (1.0 - 1e-9):
            best = fit
    return best


# --------------------------------------------------------------------------- judging


def judge(log: dict[str, np.ndarray], scenario: Scenario, plan: PulsePlan,
          aborted: str | None = None, tolerances: Tolerances | None = None,
          protocol: str = "canopen", realtime: bool = False,
          host_timing: str | None = None) -> tuple[list[Check], Evidence]:
    """Every check of a commissioning run (see the module docstring), and the evidence.

    ``log`` is :attr:`PulseProgram.log`; ``protocol`` (``canopen`` or ``native``) words the
    fixes; ``realtime``: the log comes from a real-time loop (the spool's delay judged so);
    ``host_timing``: why the run's timing is the host's (:func:`host_timing_problem`): the
    latency and spool checks are then not judged.
    """
    tol = tolerances if tolerances is not None else Tolerances()
    period = scenario.timing.control_period_s
    log = on_period_grid(log, period)
    u_sent = log["u_v"]
    t = log["t_s"] - log["t_s"][0]
    w = plan.windows()
    rest = t < w["rest"][1]
    dyn = t >= w["pulse+"][0]
    pulsed = bool(dyn.sum() > int(0.1 / period))       # at least 0.1 s of the pulses
    checks: list[Check] = []
    names = {"p1": "P1", "p2": "P2", "ps": "Ps", "q": "the encoder"}
    sensors = scenario.sensors
    fs = sensors.pressure.full_scale_pa or 2.0 * scenario.supply.supply_pressure_pa
    class_pa = sensors.pressure.accuracy_fs * fs

    # -- envelope
    checks.append(Check("envelope", aborted is None,
                        "the pulses ran within the envelope" if aborted is None else f"aborted: {aborted}",
                        fix=None if aborted is None else (
                            "the arm left its envelope: check the valve's and the encoder's polarity and scale"
                            if "from rest" in aborted or "workspace" in aborted
                            else "see the run directory's metrics.json and can.blf")))

    # -- the scenario's plant under the same commands, started where the rig rested
    def twin_from(p2_rest: float, q_first: float) -> dict[str, np.ndarray]:
        return predict(at_rest(scenario, q_first, p2_rest), log["u_v"])

    q_first = float(log["q_rad"][0])
    twin = twin_from(float(log["p2_pa"][0]), q_first)
    evidence = Evidence(t_rel_s=t, log=log, twin=twin, windows=w, raw=log)

    # -- channels: the pressures' signs in the first milliseconds of the positive pulse (from
    # rest; the negative one starts in the arm's ringing)
    delay_s = scenario.spool.transport_delay_periods * period
    on_plus = w["pulse+"][0] + delay_s
    twin_deltas = [abs(_onset_delta(twin[f"{ch}_pa"], t, on_plus, tol.onset_s)) for ch in ("p1", "p2")]
    patterns, deltas = {}, {}
    for ch in ("p1", "p2", "ps"):
        x = log[f"{ch}_pa"]
        if not np.isfinite(x).any():
            continue
        thr = max(2.5 * _noise(x, rest), 0.25 * min(twin_deltas), 0.5 * sensors.pressure_step_pa)
        deltas[ch] = _onset_delta(x, t, on_plus, tol.onset_s)
        patterns[ch] = _sign(deltas[ch], thr)
    carries = {ch: next((k for k, v in PATTERNS.items() if v == pat), "?") for ch, pat in patterns.items()}
    values = {"onset_deltas_pa": deltas, "signs": patterns, "carries": carries}
    dq_meas = log["q_rad"] - _mean(log["q_rad"], rest)
    dq_twin = twin["q_rad"] - _mean(twin["q_rad"], rest)
    g_q = _gain(dq_meas[dyn], dq_twin[dyn])
    permutation = sorted(carries.values()) == sorted(carries) and any(c != ch for ch, c in carries.items())
    valve_reversed = carries.get("p1") == "p2" and carries.get("p2") == "p1" and g_q < 0
    if not pulsed:
        checks.append(Check("channels", True, "no pulse ran", skipped=True, values=values))
    elif all(carries.get(ch) == ch for ch in patterns):
        checks.append(Check("channels", True, "P1 rises and P2 falls as the valve opens"
                            + (", Ps stays" if "ps" in patterns else ""), values=values))
    elif valve_reversed:
        # P1 falls, P2 rises and the arm goes down: the pressures are right for the motion
        checks.append(Check("channels", False, "the valve's ports are reversed: u > 0 lowers the arm, "
                                               "P1 falls and P2 rises", values=values,
                            fix="swap the valve's A and B lines, or negate the setpoint's scale (0x6300) "
                                "in the rig file" if protocol == "canopen" else
                                "swap the valve's A and B lines, or negate the command's sign"))
    else:
        wrong = [f"{names[ch]} moves as {names.get(c, 'no channel')} should" for ch, c in carries.items()
                 if c != ch]
        if permutation:
            pairs = [(ch, c) for ch, c in carries.items() if c != ch and ch < c]
            what = " and ".join(f"{names[a]}/{names[b]}" for a, b in pairs)
            fix = (f"swap the {what} node IDs in the rig file" if protocol == "canopen"
                   else f"swap the {what} transducers' cables (or their frames' IDs)")
            checks.append(Check("channels", False, f"{what} swapped: " + "; ".join(wrong), fix=fix,
                                values=values))
        else:
            checks.append(Check("channels", False, "; ".join(wrong), values=values,
                                fix="check the transducers' cabling, node IDs and scales"))
    # the later checks read the channels as found (a swap undone)
    if permutation and not valve_reversed and pulsed:
        log = dict(log, **{f"{c}_pa": evidence.log[f"{ch}_pa"] for ch, c in carries.items()})
        evidence.corrected = {ch: c for ch, c in carries.items() if c != ch}
        twin = twin_from(float(log["p2_pa"][0]), q_first)
        dq_twin = twin["q_rad"] - _mean(twin["q_rad"], rest)
        g_q = _gain(dq_meas[dyn], dq_twin[dyn])
        evidence.log, evidence.twin = log, twin

    # -- polarity (the arm's direction) and scale
    values = {"gain": g_q, "cause": None}
    if not pulsed:
        checks.append(Check("polarity", True, "no pulse ran", skipped=True, values=values))
        checks.append(Check("scale", True, "no pulse ran", skipped=True, values=values))
    else:
        if g_q > 0:
            checks.append(Check("polarity", True, f"u > 0 moves q up, as the scenario's plant "
                                                  f"(gain {g_q:+.2f})", values=values))
        elif valve_reversed:
            checks.append(Check("polarity", False, f"u > 0 moves q down (gain {g_q:+.2f}) and the "
                                                   f"pressures agree: the valve's ports, not the encoder",
                                fix="see channels", values={**values, "cause": "valve_reversed"}))
            log = dict(log, u_v=-log["u_v"])    # the later checks as if the ports were right
            twin = twin_from(float(log["p2_pa"][0]), q_first)
            dq_meas = -dq_meas
            evidence.twin = twin
        else:
            fix = ("the encoder counts backwards: negate the 0x6004 scale in the rig file (or set the "
                   "code sequence, CiA 406 0x6000 bit 0)" if protocol == "canopen"
                   else "the encoder counts backwards: reverse its code sequence (or negate its scale)")
            checks.append(Check("polarity", False, f"u > 0 moves q down (gain {g_q:+.2f}) while P1 rises "
                                                   f"and P2 falls: the encoder is reversed",
                                fix=fix, values={**values, "cause": "encoder_reversed"}))
            q0 = _mean(log["q_rad"], rest)
            log = dict(log, q_rad=2.0 * q0 - log["q_rad"])   # the later checks with it undone
            evidence.log = log
        g = abs(g_q)
        n = _power_of_two(g_q)
        values = {"ratio": g, "tolerance": tol.scale_tolerance, "power_of_two": n}
        if 1.0 / tol.scale_tolerance <= g <= tol.scale_tolerance:
            checks.append(Check("scale", True, f"the angle moves {g:.2f}x what the valve's flow and the "
                                               f"cylinder's area give (resolves a scale outside "
                                               f"{1 / tol.scale_tolerance:.2f}..{tol.scale_tolerance:.2f}x)",
                                values=values))
        else:
            fix = f"the encoder reads {g:.2f}x the arm's motion"
            if n is not None and protocol == "canopen":
                bits = scenario.sensors.encoder.resolution_bits
                fix = (f"the encoder counts 2^{n} times the units per revolution its scale assumes: set "
                       f"0x6001 to match the 0x6004 scale, or divide the scale by {2 ** n if n > 0 else 2.0 ** n:g}"
                       + (f" ({bits + n} bits, not {bits})" if bits else ""))
            elif n is not None:
                fix = f"the encoder's counts per revolution are off by 2^{n}: correct its scale"
            checks.append(Check("scale", False, f"the angle moves {g:.2f}x what the valve's flow and the "
                                                f"cylinder's area give (OK: {1 / tol.scale_tolerance:.2f}.."
                                                f"{tol.scale_tolerance:.2f}x)", fix=fix, values=values))

    # -- supply at rest
    ps_nominal = scenario.supply.supply_pressure_pa
    if "ps" in sensors.channels and np.isfinite(log["ps_pa"][rest]).any():
        ps_rest = _mean(log["ps_pa"], rest)
        allowed = class_pa + tol.supply_tolerance_fs * fs + 2.0 * sensors.pressure_step_pa
        off = ps_rest - ps_nominal
        values = {"rest_pa": ps_rest, "nominal_pa": ps_nominal, "offset_pa": off, "allowed_pa": allowed,
                  "offset_fs": off / fs}
        if abs(off) <= allowed:
            checks.append(Check("supply", True, f"Ps {ps_rest / 1e6:.3f} MPa at rest, the scenario's "
                                                f"{ps_nominal / 1e6:.3f} ({100 * off / fs:+.2f} % FS)", values=values))
        else:
            checks.append(Check("supply", False, f"Ps {ps_rest / 1e6:.3f} MPa at rest, the scenario's "
                                                 f"{ps_nominal / 1e6:.3f}: {100 * off / fs:+.2f} % FS "
                                                 f"(allowed {100 * allowed / fs:.2f} %)",
                                fix=(f"a Ps transducer offset of {off / 1e6:+.3f} MPa (the rig file's "
                                     f"offset of its mapping), or a supply set to {ps_rest / 1e6:.2f} MPa "
                                     f"(the scenario's [supply] supply_pressure_pa)"), values=values))
    else:
        checks.append(Check("supply", True, "the rig has no supply transducer", skipped=True))

    # -- the gravity balance at rest
    arm, cyl = scenario.arm, scenario.cylinder
    q_rest = _mean(log["q_rad"], rest)
    p1_rest, p2_rest = _mean(log["p1_pa"], rest), _mean(log["p2_pa"], rest)
    lever = dxp_dq_m_per_rad(q_rest if math.isfinite(q_rest) else scenario.initial.q_rad, arm)
    load_nm = arm.mass_kg * arm.gravity_m_s2 * arm.l4_m * math.cos(q_rest + arm.beta0_rad)
    load_p1 = load_nm / lever / cyl.area1_m2                     # the load as P1-pressure
    residual = p1_rest - p2_rest * cyl.area2_m2 / cyl.area1_m2 - load_p1
    band_nm = scenario.disturbance.amplitude_nm + scenario.truth.sigma0_nm_per_rad * max(
        abs(scenario.arc.z_min_rad), abs(scenario.arc.z_max_rad))
    allowed = (class_pa * (1.0 + cyl.area2_m2 / cyl.area1_m2) + 0.5 * sensors.pressure_step_pa
               + band_nm / lever / cyl.area1_m2 + tol.load_tolerance * abs(load_p1))
    values = {"p1_rest_pa": p1_rest, "p2_rest_pa": p2_rest, "q_rest_rad": q_rest, "load_as_p1_pa": load_p1,
              "residual_as_p1_pa": residual, "allowed_pa": allowed}
    if abs(residual) <= allowed:
        checks.append(Check("balance", True, f"P1 - P2 A2/A1 at rest {residual / 1e6:+.3f} MPa off the "
                                             f"gravity balance (allowed {allowed / 1e6:.3f}: the class, "
                                             f"friction, {100 * tol.load_tolerance:.0f} % load)", values=values))
    else:
        p2_equiv = -residual * cyl.area1_m2 / cyl.area2_m2
        checks.append(Check("balance", False, f"P1 - P2 A2/A1 at rest {residual / 1e6:+.3f} MPa off the "
                                              f"gravity balance (allowed {allowed / 1e6:.3f})",
                            fix=(f"a P1 offset of {residual / 1e6:+.3f} MPa ({100 * residual / fs:+.1f} % FS), "
                                 f"or a P2 offset of {p2_equiv / 1e6:+.3f} MPa ({100 * p2_equiv / fs:+.1f} % FS), "
                                 f"or a load {100 * residual / load_p1:+.0f} % off the scenario's mass "
                                 f"(hil identify): zero the transducers with the system vented"),
                            values=values))

    # -- latency: the angle against the pressures' acceleration; the pressures' onsets
    if host_timing is not None and pulsed:
        checks.append(Check(HOST_TIMING_CHECKS[0], True, f"not judged: {host_timing}", skipped=True))
    else:
        checks.append(_latency(log, twin, t, w, scenario, tol, rest, dyn, pulsed))

    # -- spool
    x_v = log["x_v_m"]
    if host_timing is not None and pulsed:
        checks.append(Check(HOST_TIMING_CHECKS[1], True, f"not judged: {host_timing}", skipped=True))
    elif scenario.spool.enabled and np.isfinite(x_v).mean() > 0.9 and pulsed:
        fit = fit_spool(u_sent, x_v, scenario.valve.spool_gain_m_per_v, period)
        sp = scenario.spool
        values = {**fit, "scenario_f_n_hz": sp.natural_frequency_hz, "scenario_zeta": sp.damping_ratio,
                  "scenario_delay_periods": sp.transport_delay_periods}
        df = fit["f_n_hz"] / sp.natural_frequency_hz - 1.0
        delay_tol = tol.realtime_delay_tolerance_periods if realtime else tol.delay_tolerance_periods
        bad = (abs(df) > tol.spool_frequency_tolerance
               or abs(fit["zeta"] - sp.damping_ratio) > tol.spool_damping_tolerance
               or abs(fit["delay_periods"] - sp.transport_delay_periods) > delay_tol)
        text = (f"f_n {fit['f_n_hz']:.1f} Hz ({100 * df:+.0f} %), zeta {fit['zeta']:.2f}, delay "
                f"{fit['delay_periods']:.1f} periods; the scenario's {sp.natural_frequency_hz:g} Hz, "
                f"{sp.damping_ratio:g}, {sp.transport_delay_periods}")
        checks.append(Check("spool", not bad, text, values=values,
                            fix=(f"[spool] and [arc.valve] natural_frequency_hz = {fit['f_n_hz']:.1f}, "
                                 f"damping_ratio = {fit['zeta']:.2f}, transport_delay_periods = "
                                 f"{round(fit['delay_periods'])} in the scenario (hil commission --fix)")
                            if bad else None))
    else:
        checks.append(Check("spool", True, "the valve does not report its spool (0x6301)", skipped=True))
    return checks, evidence


def _angle_after_pressures(log: dict[str, np.ndarray], scenario: Scenario,
                           dyn: np.ndarray) -> tuple[float, float]:
    """How late (s) the angle's acceleration (its second difference, smoothed) follows the one
    the pressures' torque gives (eq. 5 without friction, the load's trend taken out: only
    the shape matters; friction is a few percent of the torque that rings the arm), by
    cross-correlation over the pulses; and the correlation at that lag."""
    period = scenario.timing.control_period_s
    arm, cyl = scenario.arm, scenario.cylinder
    q = log["q_rad"]
    lever = np.array([dxp_dq_m_per_rad(float(x), arm) if math.isfinite(x) else math.nan for x in q])
    torque = (log["p1_pa"] * cyl.area1_m2 - log["p2_pa"] * cyl.area2_m2) * lever
    sel = dyn & np.isfinite(torque) & np.isfinite(q)
    if sel.sum() < 100:
        return math.nan, math.nan
    from scipy.signal import detrend

    smooth = np.ones(15) / 15.0
    a_p = detrend(np.convolve(torque[sel] / arm.inertia_kg_m2, smooth, mode="same"))
    a_q = np.convolve(np.gradient(np.gradient(q[sel], period), period), smooth, mode="same")
    a_q = detrend(np.convolve(a_q, smooth, mode="same"))
    a_p = np.convolve(a_p, smooth, mode="same")
    edge = len(smooth)
    max_lag = int(round(0.08 / period))
    return _lag_s(a_q[edge:-edge], a_p[edge:-edge], period, max_lag, -max_lag // 4)


def _latency(log, twin, t, w, scenario: Scenario, tol: Tolerances, rest, dyn, pulsed: bool) -> Check:
    """The latency check (see the module docstring)."""
    if not pulsed:
        return Check("latency", True, "no pulse ran", skipped=True)
    q_lag, q_corr = _angle_after_pressures(log, scenario, dyn)
    expected_q, _ = _angle_after_pressures(twin, scenario, dyn)
    enc = scenario.sensors.encoder
    values: dict[str, Any] = {"q_after_pressures_s": q_lag, "q_correlation": q_corr,
                              "q_expected_s": expected_q}
    problems, fixes = [], []
    # each pressure's dead time after the positive step (from rest), against the scenario's
    # plant's: the line through its crossings of two thresholds, back to where it left its rest
    # value (a chamber that builds pressure faster or slower crosses both sooner or later
    # alike); judged where the plant's own crosses both within ONSET_HORIZON_S (a slow
    # chamber's is set by its compliance, not a latency)
    start = w["pulse+"][0]
    for ch in ("p1", "p2"):
        x, y = log[f"{ch}_pa"], twin[f"{ch}_pa"]
        thr = max(5.0 * _noise(x, rest), 2.5 * scenario.sensors.pressure_step_pa, 1e3)
        t_twin = _dead_time(y, t, start, thr, 3.0 * thr)
        lag = math.nan
        if math.isfinite(t_twin) and _onset_time(y, t, start, 3.0 * thr, 0.2) - start <= ONSET_HORIZON_S:
            lag = _dead_time(x, t, start, thr, 3.0 * thr) - t_twin
        values[f"{ch}_onset_late_s"] = lag
        if math.isfinite(lag) and abs(lag) > tol.latency_tolerance_s:
            problems.append(f"{ch.upper()} answers the command step {1e3 * lag:+.1f} ms later than the "
                            f"scenario's plant")
            fixes.append(f"the {ch.upper()} transducer's frames are late (a gateway?), or the valve "
                         f"(compare with the spool check)")
    # the angle against the pressures: a late P1 makes the angle look early by as much
    p1_late = values["p1_onset_late_s"] if math.isfinite(values["p1_onset_late_s"]) else 0.0
    excess_q = q_lag - expected_q + p1_late
    values["q_late_s"] = excess_q
    values["q_late_problem"] = abs(excess_q) > tol.latency_tolerance_s
    if values["q_late_problem"]:
        problems.insert(0, f"the angle is {1e3 * excess_q:+.1f} ms later than the scenario's plant "
                           f"(its encoder latency {1e3 * enc.latency_s:g} ms)")
        fixes.insert(0, f"[sensors.encoder] latency_s = {max(0.0, enc.latency_s + excess_q):.4f} in the "
                        f"scenario, or find what buffers the encoder's frames")
    ok = not problems
    onsets = ", ".join(f"{ch.upper()} {1e3 * values[f'{ch}_onset_late_s']:+.1f} ms"
                       for ch in ("p1", "p2") if math.isfinite(values[f"{ch}_onset_late_s"]))
    finding = (f"the angle {1e3 * q_lag:+.1f} ms after the pressures (the scenario's plant: "
               f"{1e3 * expected_q:+.1f}); onsets off the scenario's plant: {onsets or 'none judged'}"
               if ok else "; ".join(problems))
    return Check("latency", ok, finding, fix="; ".join(fixes) if fixes else None, values=values)
