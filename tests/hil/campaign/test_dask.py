"""The Dask engine on a LocalCluster of two workers on 127.0.0.1: the same table as the local
engine to the last digit, and a worker killed mid-campaign loses and repeats nothing."""

from __future__ import annotations

import os
import signal

import pyarrow.parquet as pq
import pytest

pytest.importorskip("distributed", reason="the dask extra is not installed")

from hil.campaign.engines import DaskEngine  # noqa: E402
from hil.campaign.runner import run_campaign  # noqa: E402
from hil.campaign.spec import CampaignError, load_campaign  # noqa: E402
from hil.campaign.store import EXECUTION_COLUMNS, TABLE_NAME, read_journal  # noqa: E402

from .conftest import write_small  # noqa: E402


def _result_columns(table):
    return table.drop([c for c in EXECUTION_COLUMNS if c in table.column_names])


@pytest.fixture(scope="module")
def cluster_engine():
    engine = DaskEngine(None, 2)
    yield engine
    engine.close()


@pytest.mark.slow
def test_the_cluster_listens_on_loopback_only(cluster_engine):
    import psutil

    assert cluster_engine.address.startswith("tcp://127.0.0.1:")
    workers = cluster_engine.client.scheduler_info()["workers"]
    assert len(workers) == 2 and all(a.startswith("tcp://127.0.0.1:") for a in workers)
    here = psutil.Process()
    processes = [here, *here.children(recursive=True)]      # the nannies and their workers
    listening = [c.laddr for p in processes for c in p.net_connections(kind="inet")
                 if c.status == psutil.CONN_LISTEN]
    assert len(listening) >= 4 and all(addr.ip == "127.0.0.1" for addr in listening), listening


def test_same_table_as_the_local_engine_to_the_last_digit(cluster_engine, small_campaign_dir,
                                                          tmp_path, quiet):
    reference, campaign = small_campaign_dir
    summary = run_campaign(campaign, tmp_path / "dask", cluster_engine, emit=quiet)
    assert summary.ok == len(campaign.runs)
    table = pq.read_table(tmp_path / "dask" / TABLE_NAME)
    assert _result_columns(table).equals(_result_columns(pq.read_table(reference / TABLE_NAME)))
    workers = set(table.column("worker").to_pylist())
    assert len(workers) == 2 and os.getpid() not in {int(w.split(":")[1]) for w in workers}


@pytest.mark.slow
def test_a_worker_killed_mid_campaign_loses_and_repeats_nothing(cluster_engine, tmp_path, quiet):
    campaign = load_campaign(write_small(tmp_path, samples=8, duration=0.5))
    pids = list(cluster_engine.client.run(os.getpid).values())
    killed = []

    class Killing:
        name = "dask"
        workers = 2

        def run(self, runs, done):
            def done_and_kill(row):
                done(row)
                if not killed:
                    os.kill(pids[0], signal.SIGKILL)
                    killed.append(pids[0])
            cluster_engine.run(runs, done_and_kill)

    summary = run_campaign(campaign, tmp_path / "out", Killing(), emit=quiet)
    assert killed
    assert summary.ok == len(campaign.runs) and summary.lost == 0
    table = pq.read_table(tmp_path / "out" / TABLE_NAME)
    assert table.column("run_id").to_pylist() == [r.run_id for r in campaign.runs]
    assert sorted(read_journal(tmp_path / "out").column("run_id").to_pylist()) == \
        sorted(r.run_id for r in campaign.runs)                # no run journaled twice


def test_no_scheduler_at_the_address_is_a_clear_error():
    with pytest.raises(CampaignError, match="no Dask scheduler answers at tcp://127.0.0.1:9"):
        DaskEngine("tcp://127.0.0.1:9", connect_timeout_s=1.0)


def test_the_command_line_on_a_running_scheduler(cluster_engine, tmp_path, capsys):
    from hil.cli import main
    path = write_small(tmp_path, samples=2, duration=0.25)
    assert main(["campaign", "run", str(path), "--out", str(tmp_path / "out"), "--engine", "dask",
                 "--scheduler", cluster_engine.address]) == 0
    assert "on the dask engine (2 workers)" in capsys.readouterr().out
    assert cluster_engine.client.status == "running"          # the cluster is not the command's


def test_a_result_recomputed_after_its_worker_died_is_a_row_not_a_loss(monkeypatch):
    """A run that finished on a worker killed before its result was gathered is computed again
    elsewhere: as_completed hands its future over while it is pending again, and it then
    finishes without an error. That is the run's row (CI once recorded it as 'lost (dask:
    NoneType: None)')."""
    import distributed

    class Recomputed:
        key, status = "arcbf-run-x", "pending"

        def exception(self):
            return None                      # Future.exception() waits, then: no error

        def result(self):
            return {"run_id": "x", "status": "ok"}

        def release(self):
            pass

        def done(self):
            return True

    class Client:
        def submit(self, fn, run, loop, key, pure):
            return Recomputed()

    engine = DaskEngine.__new__(DaskEngine)
    engine.client, engine.loop = Client(), "auto"
    monkeypatch.setattr(distributed, "as_completed", lambda futures: iter(futures))
    rows = []
    engine.run([type("Run", (), {"run_id": "x"})()], rows.append)
    assert rows == [{"run_id": "x", "status": "ok"}]
