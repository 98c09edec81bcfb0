"""The commissioning program: a few small open-loop valve pulses, with the ``step`` contract.

The arm rests with the spool centred, then the valve gets a positive pulse, a rest, the
same pulse negative and a last rest (:class:`PulsePlan`). Open loop on purpose: a PID
would hold the arm through a reversed encoder by driving it away, and the checks want the
valve's and the arm's own response to a known command. The program keeps to a safe
envelope: the moment the angle leaves ``max_excursion_rad`` of where it rested, or comes
within ``workspace_margin_rad`` of the workspace's ends, or a sample is not finite, the
spool goes back to neutral for the rest of the run and :attr:`PulseProgram.aborted` says
why. Every sample and command is kept (:attr:`PulseProgram.log`) for the checks
(:mod:`hil.commissioning.checks`).

Pure computation: the loop (offline, lockstep over a bus, real time) calls :meth:`step`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.errors import ConfigError
from controller.params import Scenario
from controller.types import Measurement, ValveCommand

#: The columns of :attr:`PulseProgram.log`, in order.
LOG_COLUMNS = ("t_s", "u_v", "q_rad", "p1_pa", "p2_pa", "ps_pa", "x_v_m")


@dataclass(frozen=True)
class PulsePlan:
    """The pulses and the envelope they keep to. Times in seconds from the first sample."""

    rest_s: float = 0.5
    """The first rest (offsets, the gravity balance, the noise)."""
    pulse_fraction: float = 0.15
    """Pulse amplitude as a fraction of the valve's u_max (0.15 of 10 V: 1.5 V, 15 % of the
    spool's stroke: the arm moves ~0.5 deg/s on the shipped rig)."""
    pulse_s: float = 0.3
    """Length of each pulse."""
    settle_s: float = 0.5
    """Rest after each pulse (the spool back in neutral, the pressures settling)."""
    max_excursion_rad: float = math.radians(2.0)
    """The arm may move this far from where it rested; beyond it the valve goes to neutral."""
    workspace_margin_rad: float = math.radians(2.0)
    """Nor may it come closer than this to either end of the workspace."""

    def check(self) -> None:
        """Raises ConfigError on an unusable plan."""
        for name in ("rest_s", "pulse_s", "settle_s", "max_excursion_rad", "workspace_margin_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"commissioning {name} must be > 0, got {value!r}")
        if not 0.0 < self.pulse_fraction <= 0.5:
            raise ConfigError(f"commissioning pulse_fraction must be in (0, 0.5], got {self.pulse_fraction!r}")

    @property
    def duration_s(self) -> float:
        """The whole program: rest, pulse, settle, pulse, settle."""
        return self.rest_s + 2.0 * (self.pulse_s + self.settle_s)

    def windows(self) -> dict[str, tuple[float, float]]:
        """Each phase's (start, end) in seconds from the first sample."""
        a = self.rest_s
        b = a + self.pulse_s
        c = b + self.settle_s
        d = c + self.pulse_s
        return {"rest": (0.0, a), "pulse+": (a, b), "settle+": (b, c), "pulse-": (c, d),
                "settle-": (d, d + self.settle_s)}

    def command_v(self, t_rel_s: float, u_max_v: float) -> float:
        """The planned command at ``t_rel_s`` after the first sample (before any abort)."""
        w = self.windows()
        u = self.pulse_fraction * u_max_v
        if w["pulse+"][0] <= t_rel_s < w["pulse+"][1]:
            return u
        if w["pulse-"][0] <= t_rel_s < w["pulse-"][1]:
            return -u
        return 0.0


class PulseProgram:
    """The commissioning pulses as a controller: ``step(t, measurement) -> ValveCommand``."""

    name = "commission"

    def __init__(self, scenario: Scenario, plan: PulsePlan | None = None):
        self.scenario = scenario
        self.plan = plan if plan is not None else PulsePlan()
        self.plan.check()
        arm = scenario.arm
        self._q_lo = arm.q_min_rad + self.plan.workspace_margin_rad
        self._q_hi = arm.q_max_rad - self.plan.workspace_margin_rad
        self._u_max = scenario.valve.u_max_v
        self.reset()

    def reset(self) -> None:
        self._rows: list[tuple[float, ...]] = []
        self._t0: float | None = None
        self._q_rest: float | None = None
        self.aborted: str | None = None
        """Why the program went to neutral early (None: it ran as planned)."""
        self.aborted_t_s: float | None = None

    @property
    def signals(self) -> None:
        """No law's signals: the recorder keeps the command and the samples."""
        return None

    @property
    def t0_s(self) -> float | None:
        """The first sample's time (the plan's zero)."""
        return self._t0

    def step(self, t: float, measurement: Measurement) -> ValveCommand:
        m = measurement
        if self._t0 is None:
            self._t0 = t
        rel = t - self._t0
        q = m.q_rad
        if self.aborted is None:
            if not (math.isfinite(q) and math.isfinite(m.p1_pa) and math.isfinite(m.p2_pa)):
                self._abort(t, f"a sample that is not finite at {rel:.3f} s")
            else:
                if self._q_rest is None:
                    self._q_rest = q
                if abs(q - self._q_rest) > self.plan.max_excursion_rad:
                    self._abort(t, f"the arm moved {math.degrees(q - self._q_rest):+.2f} deg from rest "
                                   f"(the envelope is +-{math.degrees(self.plan.max_excursion_rad):.1f} deg)")
                elif not self._q_lo <= q <= self._q_hi:
                    self._abort(t, f"the angle {math.degrees(q):.2f} deg is within "
                                   f"{math.degrees(self.plan.workspace_margin_rad):.1f} deg of the workspace's end")
        u = 0.0 if self.aborted is not None else self.plan.command_v(rel, self._u_max)
        self._rows.append((t, u, q, m.p1_pa, m.p2_pa, m.ps_pa, m.x_v_m))
        return ValveCommand(u)

    def _abort(self, t: float, why: str) -> None:
        self.aborted, self.aborted_t_s = why, t

    @property
    def log(self) -> dict[str, np.ndarray]:
        """Every step's time, command and sample, by :data:`LOG_COLUMNS`."""
        data = np.array(self._rows, dtype=float).reshape(-1, len(LOG_COLUMNS))
        return {name: data[:, i].copy() for i, name in enumerate(LOG_COLUMNS)}
