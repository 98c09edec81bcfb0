"""``hil campaign run``: a campaign's runs on an engine into its directory, resumable.

What the directory's journal already holds is skipped: a run with an ``ok`` or ``failed``
row is done (a failed run fails again: the runs are deterministic); a ``lost`` one (its
workers died) is run again. Rows are journaled as runs finish, so an interrupted campaign
(Ctrl-C, a killed command, a lost machine) continues where it stopped when the same
command is given again. Progress goes to ``emit`` at most every :data:`PROGRESS_INTERVAL_S`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.campaign.engines import Engine
from hil.campaign.spec import Campaign
from hil.campaign.store import TABLE_NAME, CampaignStore

#: Seconds between two progress lines.
PROGRESS_INTERVAL_S = 5.0


@dataclass
class CampaignSummary:
    """What one ``campaign run`` did."""

    total: int
    skipped: int
    ok: int = 0
    failed: int = 0
    lost: int = 0
    wall_s: float = 0.0
    simulated_s: float = 0.0
    table_path: Path | None = None
    errors: list[str] = field(default_factory=list)

    @property
    def done(self) -> int:
        return self.ok + self.failed + self.lost


def _duration_text(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"
    if seconds >= 60:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds} s"


class Progress:
    """Progress lines: done of total, failed, runs per second and the time left."""

    def __init__(self, total: int, emit: Callable[[str], None],
                 interval_s: float = PROGRESS_INTERVAL_S) -> None:
        self.total, self.emit, self.interval_s = total, emit, interval_s
        self.start = time.monotonic()
        self.last = -math.inf
        self.done = self.failed = self.lost = 0

    def update(self, row: dict[str, Any]) -> None:
        self.done += 1
        self.failed += row["status"] == "failed"
        self.lost += row["status"] == "lost"
        now = time.monotonic()
        if now - self.last >= self.interval_s or self.done == self.total:
            self.last = now
            self.emit(self.line(now))

    def line(self, now: float | None = None) -> str:
        elapsed = (now or time.monotonic()) - self.start
        rate = self.done / elapsed if elapsed > 0 else math.nan
        left = (self.total - self.done) / rate if rate > 0 else math.inf
        lost = f", {self.lost} lost" if self.lost else ""
        return (f"  {self.done}/{self.total} done, {self.failed} failed{lost}, "
                f"{rate:.2f} runs/s, {_duration_text(elapsed)} elapsed, "
                f"~{_duration_text(left)} left")


def run_campaign(campaign: Campaign, out: Path, engine: Engine, *,
                 emit: Callable[[str], None] = print) -> CampaignSummary:
    """Run what ``out`` does not hold yet of ``campaign`` on ``engine``; write the table.

    Raises:
        CampaignError: ``out`` holds another campaign, or another command is writing it.
    """
    with CampaignStore(out, campaign) as store:
        finished = store.finished()
        todo = [r for r in campaign.runs if finished.get(r.run_id) not in ("ok", "failed")]
        summary = CampaignSummary(total=len(campaign.runs), skipped=len(campaign.runs) - len(todo))
        dup = (f"; {campaign.duplicate_samples} samples drew the specification of another and run "
               f"once" if campaign.duplicate_samples else "")
        emit(f"campaign {campaign.name!r}: {campaign.samples} samples x {len(campaign.cases)} "
             f"case(s) x {len(campaign.controllers)} controller(s) = {len(campaign.runs)} runs{dup}; "
             f"{summary.skipped} done before, {len(todo)} to run on the {engine.name} engine "
             f"({engine.workers} workers), into {out}")
        progress = Progress(len(todo), emit)
        start = time.monotonic()

        def done(row: dict[str, Any]) -> None:
            store.add(row)
            status = row["status"]
            if status == "ok":
                summary.ok += 1
                summary.simulated_s += row["duration_s"]
            elif status == "failed":
                summary.failed += 1
                summary.errors.append(f"{row['run_id']}: {row['error']}")
            else:
                summary.lost += 1
                summary.errors.append(f"{row['run_id']}: lost ({row['error']})")
            progress.update(row)

        try:
            if todo:
                engine.run(todo, done)
        finally:
            summary.wall_s = time.monotonic() - start
            table = store.consolidate()
            summary.table_path = out / TABLE_NAME
        rate = summary.simulated_s / summary.wall_s if summary.wall_s > 0 else math.nan
        emit(f"campaign {campaign.name!r}: {summary.ok} ok, {summary.failed} failed, "
             f"{summary.lost} lost in {_duration_text(summary.wall_s)} "
             f"({rate:.1f} simulated s per wall s); {table.num_rows} of {summary.total} runs in "
             f"{summary.table_path}")
        for line in summary.errors[:10]:
            emit(f"  {line}")
        if len(summary.errors) > 10:
            emit(f"  ... and {len(summary.errors) - 10} more (the table's error column)")
        return summary
