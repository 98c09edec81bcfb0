"""A campaign directory: its plan, the results journal, and the consolidated Parquet table.

Layout of ``DIR``:

* ``plan.json``: the campaign as run: its base scenario (the parsed TOML), the sampled
  parameters, and every run's ID, sample, case, controller, duration and sampled values.
  ``hil campaign rerun`` and ``report`` read it; a later ``campaign run`` into the same
  directory must have the same plan (the same runs), or it is refused.
* ``parts/part-NNNNNN.parquet``: the journal. Rows are written as runs finish, a few at a
  time (every :data:`FLUSH_ROWS` rows or :data:`FLUSH_INTERVAL_S` seconds), each part
  written to a temporary name and renamed, so a killed campaign loses at most the rows not
  yet flushed, and those runs are simply run again.
* ``runs.parquet``: the table, one row per run of the plan in plan order (the last journal
  row of each run wins: a lost run run again later), written when a campaign run ends.

The table's columns: ``run_id``, ``sample``, ``case``, ``controller``, ``duration_s``, one
column per sampled parameter (its dotted path), the study's tracking metrics in degrees and
the command's chatter (:data:`hil.campaign.execute.METRIC_KEYS`), ``pressure_clamps``,
``saturated_fraction``, ``guard`` and ``guard_t_s`` (the controller guard's first trip, watched
only: its reason and time), ``residual`` and ``residual_t_s`` (the residual monitor's first
alarm, watched only), ``status`` (ok, failed, lost), ``error``, then what differs from one
execution to the next
(:data:`EXECUTION_COLUMNS`: wall times, the worker, the attempts).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import pyarrow as pa
import pyarrow.parquet as pq

from hil.campaign.execute import METRIC_KEYS
from hil.campaign.spec import (
    Campaign,
    CampaignError,
    CampaignRun,
    Choice,
    Integers,
    Parameter,
    run_id_of,
    run_mappings,
)

PLAN_NAME = "plan.json"
TABLE_NAME = "runs.parquet"
PARTS_DIR = "parts"
LOCK_NAME = ".lock"
PLAN_FORMAT = 1
#: A part is written after this many finished runs ...
FLUSH_ROWS = 50
#: ... or this long after the first row not yet written.
FLUSH_INTERVAL_S = 2.0
#: Columns that differ between two executions of the same run (left out when tables are compared).
EXECUTION_COLUMNS = ("loop_wall_s", "wall_s", "worker", "attempts")


def _parameter_type(p: Parameter) -> pa.DataType:
    d = p.distribution
    if isinstance(d, Integers):
        return pa.int64()
    if isinstance(d, Choice):
        first = d.values[0]
        if isinstance(first, bool):
            return pa.bool_()
        if isinstance(first, int):
            return pa.int64()
        if isinstance(first, str):
            return pa.string()
    return pa.float64()


def table_schema(parameters: tuple[Parameter, ...]) -> pa.Schema:
    """The results table's schema for a campaign with these sampled parameters."""
    fields = [("run_id", pa.string()), ("sample", pa.int64()), ("case", pa.string()),
              ("controller", pa.string()), ("duration_s", pa.float64())]
    fields += [(p.path, _parameter_type(p)) for p in parameters]
    fields += [(k, pa.float64()) for k in METRIC_KEYS]
    fields += [("pressure_clamps", pa.int64()), ("saturated_fraction", pa.float64()),
               ("guard", pa.string()), ("guard_t_s", pa.float64()),
               ("residual", pa.string()), ("residual_t_s", pa.float64()),
               ("status", pa.string()), ("error", pa.string()),
               ("loop_wall_s", pa.float64()), ("wall_s", pa.float64()), ("worker", pa.string()),
               ("attempts", pa.int64())]
    return pa.schema(fields)


# ------------------------------------------------------------------------------ the plan


@dataclass(frozen=True)
class Plan:
    """``plan.json`` read back: enough to list, rebuild and rerun every run."""

    name: str
    source: str
    digest: str
    parameters: tuple[tuple[str, str], ...]
    """(dotted path, the distribution in words) of each sampled parameter."""
    base_mapping: Mapping[str, Any]
    runs: tuple[dict[str, Any], ...]

    def run(self, run_id: str) -> CampaignRun:
        """The run whose ID is or starts with ``run_id``, its scenario rebuilt and checked.

        Raises:
            CampaignError: no run, or several, match; or the rebuilt run has another ID
                (the plan was edited).
        """
        found = [r for r in self.runs if r["run_id"].startswith(run_id)] if run_id else []
        if len(found) != 1:
            what = "no run" if not found else f"{len(found)} runs"
            raise CampaignError(f"campaign {self.name!r}: {what} with ID {run_id!r}")
        r = found[0]
        values = tuple((path, value) for path, value in r["values"])
        mapping, plant_mapping = run_mappings(self.base_mapping, values, f"run {r['run_id']}")
        rebuilt = run_id_of(mapping, r["case"], r["controller"], r["duration_s"], plant_mapping)
        if rebuilt != r["run_id"]:
            raise CampaignError(f"run {r['run_id']}: its specification in {PLAN_NAME} hashes to "
                                f"{rebuilt}: the plan was changed")
        return CampaignRun(r["run_id"], r["sample"], r["case"], r["controller"], r["duration_s"],
                           values, mapping, plant_mapping)

    @property
    def parameter_paths(self) -> tuple[str, ...]:
        return tuple(path for path, _ in self.parameters)


def plan_document(campaign: Campaign) -> dict[str, Any]:
    return {"format": PLAN_FORMAT, "name": campaign.name, "source": campaign.source,
            "scenario_source": campaign.scenario_source, "digest": campaign.plan_digest,
            "samples": campaign.samples, "seed": campaign.seed,
            "duplicate_samples": campaign.duplicate_samples,
            "parameters": [{"path": p.path, "distribution": p.distribution.describe()}
                           for p in campaign.parameters],
            "base_mapping": campaign.base_mapping,
            "runs": [{"run_id": r.run_id, "sample": r.sample, "case": r.case,
                      "controller": r.controller, "duration_s": r.duration_s,
                      "values": [list(v) for v in r.values]} for r in campaign.runs]}


def read_plan(directory: Path) -> Plan:
    """The plan of the campaign directory ``directory``.

    Raises:
        CampaignError: no readable plan.json there.
    """
    path = Path(directory) / PLAN_NAME
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise CampaignError(f"{directory}: not a campaign directory (no {PLAN_NAME}; "
                            f"'hil campaign run FILE --out {directory}' makes one)") from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise CampaignError(f"{path}: unreadable: {exc}") from exc
    if doc.get("format") != PLAN_FORMAT:
        raise CampaignError(f"{path}: plan format {doc.get('format')!r}, expected {PLAN_FORMAT}")
    return Plan(name=doc["name"], source=doc["source"], digest=doc["digest"],
                parameters=tuple((p["path"], p["distribution"]) for p in doc["parameters"]),
                base_mapping=doc["base_mapping"], runs=tuple(doc["runs"]))


# ------------------------------------------------------------------------------ the journal


def read_journal(directory: Path) -> pa.Table | None:
    """Every row of the journal, oldest part first (None when there is none)."""
    parts = sorted((Path(directory) / PARTS_DIR).glob("part-*.parquet"))
    if not parts:
        return None
    tables = [pq.read_table(p) for p in parts]
    return pa.concat_tables(tables, promote_options="default")


def latest_rows(journal: pa.Table | None) -> dict[str, int]:
    """Run ID -> index of its last row in ``journal``."""
    if journal is None:
        return {}
    return {run_id: i for i, run_id in enumerate(journal.column("run_id").to_pylist())}


class CampaignStore:
    """The campaign directory while ``hil campaign run`` writes it (a context manager).

    Opening takes an exclusive lock on the directory (a second campaign into it is refused),
    writes ``plan.json`` or checks the one there, and reads what the journal holds.

    Raises:
        CampaignError: the directory holds another campaign, or is in use.
    """

    def __init__(self, directory: Path, campaign: Campaign) -> None:
        self.directory = Path(directory)
        self.campaign = campaign
        self.schema = table_schema(campaign.parameters)
        self._pending: list[dict[str, Any]] = []
        self._pending_since = 0.0
        self._lock_file = None
        self.rows_written = 0

    def __enter__(self) -> "CampaignStore":
        self.directory.mkdir(parents=True, exist_ok=True)
        (self.directory / PARTS_DIR).mkdir(exist_ok=True)
        self._lock_file = open(self.directory / LOCK_NAME, "w")
        try:
            fcntl.flock(self._lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            self._lock_file.close()
            raise CampaignError(f"{self.directory}: another 'hil campaign run' is writing "
                                f"here") from exc
        plan_path = self.directory / PLAN_NAME
        if plan_path.exists():
            plan = read_plan(self.directory)
            if plan.digest != self.campaign.plan_digest:
                self.close()
                raise CampaignError(
                    f"{self.directory} holds campaign {plan.name!r} with other runs (plan "
                    f"{plan.digest}, this one {self.campaign.plan_digest}): give another --out, "
                    f"or the same file, --samples and --duration-s as before")
        else:
            tmp = plan_path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(plan_document(self.campaign), indent=1, allow_nan=False))
            os.replace(tmp, plan_path)
        self._next_part = 1 + max((int(p.stem.split("-")[1]) for p in
                                   (self.directory / PARTS_DIR).glob("part-*.parquet")), default=0)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Flush what is pending and release the directory (safe to call twice)."""
        if self._lock_file is None:
            return
        try:
            self.flush()
        finally:
            self._lock_file.close()
            self._lock_file = None

    def finished(self) -> dict[str, str]:
        """Run ID -> status of the last journal row of each run of this plan."""
        journal = read_journal(self.directory)
        if journal is None:
            return {}
        ids = set(r.run_id for r in self.campaign.runs)
        statuses = journal.column("status").to_pylist()
        return {run_id: statuses[i] for run_id, i in latest_rows(journal).items() if run_id in ids}

    def add(self, row: dict[str, Any]) -> None:
        """Queue a finished run's row; written with the next part."""
        if not self._pending:
            self._pending_since = time.monotonic()
        self._pending.append(row)
        if len(self._pending) >= FLUSH_ROWS or \
                time.monotonic() - self._pending_since >= FLUSH_INTERVAL_S:
            self.flush()

    def flush(self) -> None:
        """Write the queued rows as one journal part (atomically: a temporary name, renamed)."""
        if not self._pending:
            return
        columns = {name: [row.get(name) for row in self._pending] for name in self.schema.names}
        table = pa.table(columns, schema=self.schema)
        path = self.directory / PARTS_DIR / f"part-{self._next_part:06d}.parquet"
        tmp = path.with_suffix(".parquet.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, path)
        self._next_part += 1
        self.rows_written += len(self._pending)
        self._pending = []

    def consolidate(self) -> pa.Table:
        """Write ``runs.parquet``: the last row of every run of the plan that has one, in plan
        order. Returns the table."""
        self.flush()
        return consolidate(self.directory, tuple(r.run_id for r in self.campaign.runs), self.schema)


def consolidate(directory: Path, run_ids: tuple[str, ...], schema: pa.Schema) -> pa.Table:
    """``runs.parquet`` of ``directory`` from its journal: one row per run of ``run_ids`` that
    has one, in that order, the last row of each."""
    journal = read_journal(directory)
    if journal is None:
        table = schema.empty_table()
    else:
        last = latest_rows(journal)
        table = journal.take([last[i] for i in run_ids if i in last]).cast(schema)
    path = Path(directory) / TABLE_NAME
    tmp = path.with_suffix(".parquet.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return table


def read_table(directory: Path) -> pa.Table:
    """The campaign's table: ``runs.parquet``, consolidated afresh from the journal when the
    journal is newer (a campaign still running, or killed).

    Raises:
        CampaignError: not a campaign directory, or no run has finished yet.
    """
    directory = Path(directory)
    plan = read_plan(directory)
    table_path = directory / TABLE_NAME
    parts = list((directory / PARTS_DIR).glob("part-*.parquet"))
    newest_part = max((p.stat().st_mtime for p in parts), default=-math.inf)
    if table_path.exists() and table_path.stat().st_mtime >= newest_part:
        table = pq.read_table(table_path)
    else:
        journal = read_journal(directory)
        if journal is None:
            raise CampaignError(f"{directory}: no run has finished yet")
        last = latest_rows(journal)
        table = journal.take([last[r["run_id"]] for r in plan.runs if r["run_id"] in last])
    if table.num_rows == 0:
        raise CampaignError(f"{directory}: no run has finished yet")
    return table
