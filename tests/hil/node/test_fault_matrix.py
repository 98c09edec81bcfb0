"""``hil faults``: the whole fault-injection matrix (hil/node/fault_matrix.py), on every CI run.

Each row is a short lockstep run, in two worker processes (``--jobs 2``: about half a minute
in all here, against 57 s one by one; telemetry on a sixth):
every fault kind is detected by its reason with the safe command in the same period, or
ridden through and counted, and every row's CAN log and telemetry file are complete.
"""

from __future__ import annotations

import pytest

import json

from hil import cli
from hil.node.fault_matrix import ROWS


@pytest.mark.slow
def test_every_row_of_the_fault_matrix_is_as_it_should_be(tmp_path, capsys):
    status = cli.main(["faults", "--out", str(tmp_path), "--rrd-every", "6", "--jobs", "2"])
    out = capsys.readouterr().out
    print(out)
    rows = json.loads((tmp_path / "faults.json").read_text())
    bad = [(r["name"], r["problems"]) for r in rows if not r["ok"]]
    assert status == 0 and not bad, bad
    assert len(rows) == len(ROWS) >= 16
    assert len({r["name"].split(",")[0] for r in rows}) >= 16          # kinds, not just rows
    by_name = {r["name"]: r for r in rows}
    # detected rows: the safe command answered the very period of the detection
    for r in rows:
        if r["expect"] == "detect" and r["name"] != "ENOBUFS, persistent":
            assert r["safe_in_same_period"] is True, r["name"]
        assert r["can_log_complete"] and r["telemetry_complete"] is not False, r["name"]
    assert sum(r["telemetry_complete"] is True for r in rows) >= len(rows) // 6     # the sixth with it
    assert by_name["spike q"]["reason"] == "angle_step" and by_name["spike q"]["latency_periods"] == 0
    assert by_name["bad CRC, single"]["counted"] >= 1 and by_name["bad CRC, single"]["exit_status"] == 0
    assert by_name["ENOBUFS, transient"]["counted"] == 3
    assert by_name["controller killed"]["neutral_after_s"] is not None
    assert by_name["CANopen: SDO abort at bring-up"]["reason"] == "ConfigurationError"
    assert f"{len(ROWS)} of {len(ROWS)} rows as they should be" in (tmp_path / "faults.txt").read_text()


def test_hil_faults_exits_1_when_a_row_falls_short(tmp_path, monkeypatch, capsys):
    """A row whose expectation cannot be met (a single bad CRC expected to be detected) fails the command."""
    import dataclasses

    from hil.node import fault_matrix
    wrong = dataclasses.replace(next(r for r in ROWS if r.name == "bad CRC, single"), expect="detect",
                                reasons=("sensor_timeout",))
    monkeypatch.setattr(fault_matrix, "ROWS", (wrong,))
    monkeypatch.setattr("hil.commands.faults.ROWS", (wrong,))
    status = cli.main(["faults", "--out", str(tmp_path), "--no-rrd"])     # one by one, in this process
    assert status == 1
    assert "FAILS: not detected" in capsys.readouterr().out


def test_hil_faults_refuses_no_jobs(tmp_path, capsys):
    assert cli.main(["faults", "--out", str(tmp_path), "--jobs", "0"]) == 2
    assert "--jobs must be >= 1" in capsys.readouterr().err
