"""What a loop needs from telemetry: a seam, so that the loops never import Rerun.

:class:`hil.telemetry.Telemetry` is the implementation (a ring shared with a worker
process that owns the Rerun stream); a loop given ``telemetry=None`` builds nothing.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

from controller.types import Measurement, ValveCommand
from hil.loops.link import SensorSample


class TelemetrySink(Protocol):
    """Where a loop pushes each period; see :class:`hil.telemetry.Telemetry`."""

    def push(self, sample: SensorSample, command: ValveCommand, signals: Any,
             timing: Mapping[str, float] | None = None, can: Mapping[str, Any] | None = None,
             tick: int | None = None, law_input: Measurement | None = None,
             supervision: Mapping[str, float] | None = None) -> None:
        """One period (and, with an estimator in front of the law, what the law stepped
        with; every few periods the supervisor's values, e.g. the residuals against their
        bounds): never blocks, never raises."""

    @property
    def backlog(self) -> int:
        """Periods pushed and not yet taken by the sink's writer."""

    def wait_for_logger(self, max_backlog: int, timeout_s: float = 10.0) -> None:
        """Block until the backlog is at most ``max_backlog`` (loops faster than real time)."""

    def event(self, t_s: float, text: str, level: str = "info") -> None:
        """A text event at plant time ``t_s``."""
