"""Per-period timing statistics of a loop: jitter, compute, work, latency, deadline misses."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Per-period values a series keeps (50 s at 1 kHz, so a long run's memory is flat from its
#: first minute); beyond, a uniform sample of them.
RESERVOIR_CAPACITY = 50_000


class Reservoir(list):
    """A list of per-period values that stops growing at ``capacity`` (:data:`RESERVOIR_CAPACITY`):
    past it, each new value replaces a kept one with probability capacity / n (Vitter's
    algorithm R), so the kept ones stay a uniform sample of the run and memory stays flat on a
    long run. The replacement slot comes from a hash of n, the same in every series, so series
    appended once per period together (a tick and its value) stay aligned. ``n``, the exact
    ``max_value`` and ``sum_value`` cover every value appended (the values that left the list
    are counted as they leave, so that no append walks it); a run shorter than ``capacity``
    keeps them all.
    """

    def __init__(self, iterable=(), capacity: int = RESERVOIR_CAPACITY) -> None:
        super().__init__(iterable)
        self.capacity = capacity
        self.n = len(self)
        self._gone_max = -math.inf        # the finite values no longer in the list: dropped or
        self._gone_sum = 0.0              # replaced, counted as they leave; the list's own are
        self._gone_n = 0                  # counted when asked (at the end of a run)

    def append(self, value) -> None:
        # O(1) and no more than a list's append until the list is full. It once took max, sum
        # and count over the full list in the append that filled it: 12 series of 50,000
        # values stalled one period of every long real-time run by 146 ms at 50 s, and the
        # valve's watchdog faulted.
        n = self.n
        self.n = n + 1
        if n < self.capacity:
            list.append(self, value)
            return
        j = (((n + 1) * 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF) % (n + 1)
        if j < self.capacity:
            self._count_gone(self[j])
            list.__setitem__(self, j, value)
        else:
            self._count_gone(value)

    def _count_gone(self, value) -> None:
        if value - value == 0.0:                     # finite (inf - inf and nan - nan are nan)
            self._gone_sum += value
            self._gone_n += 1
            if value > self._gone_max:
                self._gone_max = value

    def totals(self) -> tuple[int, float, float]:
        """(count, sum, max) of the finite values appended (max -inf if none). Walks the
        list: for the end of a run, not for the loop."""
        kept = [v for v in self if isinstance(v, (int, float)) and math.isfinite(v)]
        return (len(kept) + self._gone_n, float(sum(kept)) + self._gone_sum,
                max(max(kept, default=-math.inf), self._gone_max))

    @property
    def n_finite(self) -> int:
        return self.totals()[0]

    @property
    def sum_value(self) -> float:
        return self.totals()[1]

    @property
    def max_value(self) -> float:
        return self.totals()[2]

    def __setitem__(self, key, value) -> None:       # slice assignment (tests) keeps the figures true
        super().__setitem__(key, value)
        if isinstance(key, slice):
            self.__init__(list(self), self.capacity)


def quantiles(values: list[float]) -> dict[str, float]:
    """p50, p99, max and mean of the finite ``values`` (NaN each if there are none). For a
    :class:`Reservoir` past its capacity, p50 and p99 come from its uniform sample, max and
    mean from every value."""
    a = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if a.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "mean": math.nan}
    out = {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
           "max": float(a.max()), "mean": float(a.mean())}
    if isinstance(values, Reservoir) and values.n > len(values):
        count, total, largest = values.totals()
        if count:
            out["max"] = float(largest)
            out["mean"] = total / count
    return out


@dataclass
class TimingStats:
    """Per-period timing of a real-time run (seconds; ``summary()`` adds fractions of the period)."""

    period_s: float
    jitter_s: list[float] = field(default_factory=Reservoir)
    compute_s: list[float] = field(default_factory=Reservoir)
    read_s: list[float] = field(default_factory=Reservoir)
    step_s: list[float] = field(default_factory=Reservoir)
    write_s: list[float] = field(default_factory=Reservoir)
    housekeeping_s: list[float] = field(default_factory=Reservoir)
    record_s: list[float] = field(default_factory=Reservoir)
    """Recording and telemetry of an ACTIVE period (after the command went out)."""
    work_s: list[float] = field(default_factory=Reservoir)
    """Everything the loop thread did in a period: compute, record/telemetry, housekeeping."""
    latency_s: list[float] = field(default_factory=Reservoir)
    cycle_ticks: list[int] = field(default_factory=Reservoir)
    """The period index k of each ``jitter_s``/``work_s`` entry (every cycle)."""
    compute_ticks: list[int] = field(default_factory=Reservoir)
    """The period index k of each ``compute_s``/``record_s``/``latency_s`` entry (the
    periods that computed and sent a command)."""
    cycles: int = 0
    overruns: int = 0
    skipped_periods: int = 0
    phase_shift_s: float = 0.0
    """The phase lock's moves of the deadline grid, summed [s]."""
    longest_late_s: float = 0.0
    """The latest wake-up after its deadline [s], skipped periods included (``jitter_s``
    holds the lateness after the skip, under a period)."""

    @property
    def deadline_misses(self) -> int:
        """Cycles that ended after the next deadline plus periods skipped altogether."""
        return self.overruns + self.skipped_periods

    @property
    def miss_rate(self) -> float:
        scheduled = self.cycles + self.skipped_periods
        return self.deadline_misses / scheduled if scheduled else math.nan

    def summary(self) -> dict[str, object]:
        p = self.period_s
        out: dict[str, object] = {
            "period_s": p, "cycles": self.cycles, "overruns": self.overruns,
            "skipped_periods": self.skipped_periods, "deadline_misses": self.deadline_misses,
            "deadline_miss_rate": self.miss_rate, "phase_shift_s": self.phase_shift_s,
        }
        for name, values in (("jitter", self.jitter_s), ("compute", self.compute_s),
                             ("read", self.read_s), ("step", self.step_s), ("write", self.write_s),
                             ("housekeeping", self.housekeeping_s), ("record", self.record_s),
                             ("work", self.work_s), ("latency", self.latency_s)):
            q = quantiles(values)
            for key, v in q.items():
                out[f"{name}_{key}_s"] = v
                out[f"{name}_{key}_frac"] = v / p
        return out


def format_timing(summary: dict[str, object]) -> str:
    """Human-readable lines of :meth:`TimingStats.summary` (fractions of the period)."""
    s = summary
    p_ms = float(s["period_s"]) * 1e3

    def line(name: str, label: str) -> str:
        return (f"{label:<22} p50 {float(s[f'{name}_p50_s']) * 1e6:8.1f} us ({float(s[f'{name}_p50_frac']):6.1%})"
                f"  p99 {float(s[f'{name}_p99_s']) * 1e6:8.1f} us ({float(s[f'{name}_p99_frac']):6.1%})"
                f"  max {float(s[f'{name}_max_s']) * 1e6:8.1f} us ({float(s[f'{name}_max_frac']):6.1%})")

    return "\n".join([
        f"period {p_ms:g} ms, {s['cycles']} cycles, deadline misses {s['deadline_misses']} "
        f"({float(s['deadline_miss_rate']):.3%}: {s['overruns']} overruns, "
        f"{s['skipped_periods']} skipped periods)",
        line("jitter", "period jitter"),
        line("compute", "compute (read+step+write)"),
        line("latency", "sensor-to-command"),
    ])


def name_longest_stall(sample_age_s: float, sender_gap_s: float, loop_late_s: float,
                       period_s: float) -> dict[str, object]:
    """Where a real-time run's longest stall was, from what the loop measured.

    ``sample_age_s``: the oldest angle sample a read met (the stall as the loop saw it);
    ``sender_gap_s``: the longest gap between two consecutive angle frames by their
    timestamps, every frame received (the emulator, or a device, not sending);
    ``loop_late_s``: the loop's longest stall (its latest wake-up, skipped periods
    included, or its longest cycle).
    The one that explains at least 70 % of the longest is named: ``"emulator"`` (it did not
    send), ``"loop"`` (it did not run), else ``"hub"`` (frames sent on time came late: the
    transport between them). Under two periods: ``"none"``.

    A frame's timestamp is its sender's send time on python-can's ``virtual`` bus (one
    process) and the controller's kernel receive time on SocketCAN (a gap on the bus). Over
    the python-can-remote hub it is the sender's send time too (:mod:`hil.can.hub_server`
    keeps the emulators' stamps), so ``"emulator"`` there is the emulator and ``"hub"``
    the hub, either side of it.
    """
    longest = max(sample_age_s, sender_gap_s, loop_late_s)
    if not longest >= 2.0 * period_s:
        where = "none"
    elif sender_gap_s >= 0.7 * longest:
        where = "emulator"
    elif loop_late_s >= 0.7 * longest:
        where = "loop"
    else:
        where = "hub"
    return {"where": where, "s": longest, "sample_age_s": sample_age_s, "sender_gap_s": sender_gap_s,
            "loop_late_s": loop_late_s}
