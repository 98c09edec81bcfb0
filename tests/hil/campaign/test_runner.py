"""``hil campaign run`` on the local engine: the table, resuming, a worker killed, the CI campaign."""

from __future__ import annotations

import math
import os
import signal

import pyarrow.parquet as pq
import pytest

from hil.campaign.engines import LocalEngine, make_engine
from hil.campaign.execute import METRIC_KEYS, execute_run
from hil.campaign.runner import run_campaign
from hil.campaign.spec import CampaignError, CampaignRun, load_campaign
from hil.campaign.store import EXECUTION_COLUMNS, PARTS_DIR, TABLE_NAME, read_journal, read_plan

from .conftest import write_small


def _result_columns(table):
    return table.drop([c for c in EXECUTION_COLUMNS if c in table.column_names])


def test_table_has_one_row_per_run_in_plan_order_with_the_sampled_values(small_campaign_dir):
    out, campaign = small_campaign_dir
    table = pq.read_table(out / TABLE_NAME)
    assert table.column("run_id").to_pylist() == [r.run_id for r in campaign.runs]
    rows = table.to_pylist()
    for run, row in zip(campaign.runs, rows):
        assert row["status"] == "ok" and row["error"] is None
        assert row["controller"] == run.controller and row["sample"] == run.sample
        for path, value in run.values:
            assert row[path] == value
        assert all(math.isfinite(row[k]) and row[k] > 0 for k in METRIC_KEYS)
        assert row["wall_s"] > 0 and row["attempts"] == 1
    arcbf = [r["rms_deg"] for r in rows if r["controller"] == "ARCBF"]
    pid = [r["rms_deg"] for r in rows if r["controller"] == "PID"]
    assert max(arcbf) < min(pid)                      # the paper's ranking holds per sample
    assert read_plan(out).digest == campaign.plan_digest


def test_a_row_equals_the_same_run_in_this_process(small_campaign_dir):
    out, campaign = small_campaign_dir
    row = pq.read_table(out / TABLE_NAME).to_pylist()[1]
    again = execute_run(campaign.runs[1])
    assert {k: again[k] for k in METRIC_KEYS} == {k: row[k] for k in METRIC_KEYS}


def test_restarting_skips_what_is_done(small_campaign_dir, quiet):
    out, campaign = small_campaign_dir
    parts = len(list((out / PARTS_DIR).glob("*.parquet")))
    summary = run_campaign(campaign, out, LocalEngine(1), emit=quiet)
    assert summary.skipped == len(campaign.runs) and summary.done == 0
    assert len(list((out / PARTS_DIR).glob("*.parquet"))) == parts


def test_an_interrupted_campaign_resumes_without_losing_or_repeating_a_run(tmp_path, quiet,
                                                                            small_campaign_dir):
    reference, _ = small_campaign_dir
    campaign = load_campaign(write_small(tmp_path))
    out = tmp_path / "out"

    class Interrupting(LocalEngine):
        def run(self, runs, done):
            seen = []

            def stop_after_three(row):
                done(row)
                seen.append(row)
                if len(seen) == 3:
                    raise KeyboardInterrupt
            super().run(runs, stop_after_three)

    with pytest.raises(KeyboardInterrupt):
        run_campaign(campaign, out, Interrupting(2), emit=quiet)
    first = read_journal(out)
    assert first.num_rows == 3                         # flushed on the way out
    summary = run_campaign(campaign, out, LocalEngine(2), emit=quiet)
    assert summary.skipped == 3 and summary.ok == len(campaign.runs) - 3
    table = pq.read_table(out / TABLE_NAME)
    ids = table.column("run_id").to_pylist()
    assert ids == [r.run_id for r in campaign.runs]
    journal_ids = read_journal(out).column("run_id").to_pylist()
    assert sorted(journal_ids) == sorted(ids)           # every run journaled exactly once
    assert _result_columns(table).equals(_result_columns(pq.read_table(reference / TABLE_NAME)))


def test_a_killed_worker_is_replaced_and_its_run_retried(tmp_path, quiet, small_campaign_dir):
    reference, _ = small_campaign_dir
    campaign = load_campaign(write_small(tmp_path))
    engine = LocalEngine(2)
    pools: list[list[int]] = []
    engine.on_pool = pools.append
    killed = []

    def kill_one_worker(row):
        if not killed:
            os.kill(pools[0][0], signal.SIGKILL)
            killed.append(pools[0][0])

    class Killing(LocalEngine):
        def run(self, runs, done):
            def done_and_kill(row):
                done(row)
                kill_one_worker(row)
            engine.run(runs, done_and_kill)

    summary = run_campaign(campaign, tmp_path / "out", Killing(2), emit=quiet)
    assert killed and engine.worker_deaths >= 1 and len(pools) >= 2
    assert summary.ok == len(campaign.runs) and summary.lost == 0
    table = pq.read_table(tmp_path / "out" / TABLE_NAME)
    assert table.column("run_id").to_pylist() == [r.run_id for r in campaign.runs]
    assert max(table.column("attempts").to_pylist()) >= 2          # the run on the dead worker
    assert _result_columns(table).equals(_result_columns(pq.read_table(reference / TABLE_NAME)))


def test_another_campaign_into_the_same_directory_is_refused(small_campaign_dir, tmp_path, quiet):
    out, _ = small_campaign_dir
    other = load_campaign(write_small(tmp_path, samples=3))
    with pytest.raises(CampaignError, match="with other runs"):
        run_campaign(other, out, LocalEngine(1), emit=quiet)


def test_a_run_that_fails_is_a_row_with_its_error(small_campaign_dir):
    _, campaign = small_campaign_dir
    run = campaign.runs[0]
    broken = CampaignRun(run.run_id, run.sample, run.case, run.controller, run.duration_s, run.values,
                         {**run.mapping, "valve": {**run.mapping["valve"], "u_max_v": -1.0}})
    row = execute_run(broken)
    assert row["status"] == "failed" and "u_max_v" in row["error"]
    assert all(math.isnan(row[k]) for k in METRIC_KEYS)


def test_engine_choice_errors():
    with pytest.raises(CampaignError, match="unknown engine"):
        make_engine("slurm")
    with pytest.raises(CampaignError, match="--scheduler needs --engine dask"):
        make_engine("local", scheduler="tcp://127.0.0.1:8786")


@pytest.mark.slow
def test_fifty_runs_of_two_seconds_on_the_local_engine(tmp_path, quiet):
    """The issue's CI campaign: 50 runs of 2 s, all finished, one row each."""
    campaign = load_campaign(write_small(tmp_path, samples=25, duration=2.0))
    assert len(campaign.runs) == 50
    summary = run_campaign(campaign, tmp_path / "out", LocalEngine(2), emit=quiet)
    assert summary.ok == 50 and summary.failed == summary.lost == 0
    table = pq.read_table(tmp_path / "out" / TABLE_NAME)
    assert table.num_rows == 50 and len(set(table.column("run_id").to_pylist())) == 50


@pytest.mark.slow
def test_a_killed_command_resumes_where_it_stopped(tmp_path):
    """SIGKILL of ``hil campaign run`` itself (no chance to flush): the same command again
    finishes the campaign; every run is in the table once."""
    import subprocess
    import sys
    import time

    path = write_small(tmp_path, samples=60, duration=0.5)      # 120 runs: a part after 50
    out = tmp_path / "out"
    command = [sys.executable, "-m", "hil.cli", "campaign", "run", str(path), "--out", str(out),
               "--jobs", "2"]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.monotonic() + 60.0
    while not list((out / PARTS_DIR).glob("part-*.parquet")) and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)                 # the command and its workers
    proc.wait()
    journaled = read_journal(out).num_rows
    campaign = load_campaign(path)
    assert 0 < journaled < len(campaign.runs)
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert f"{journaled} done before" in done.stdout
    table = pq.read_table(out / TABLE_NAME)
    assert table.column("run_id").to_pylist() == [r.run_id for r in campaign.runs]
    assert sorted(read_journal(out).column("run_id").to_pylist()) == sorted(r.run_id for r in campaign.runs)
