"""The ``hil campaign`` command line: run, report, rerun; exit statuses and one-line errors."""

from __future__ import annotations

import json

from hil.cli import main
from tests.hil.campaign.conftest import write_small


def test_run_report_rerun_from_the_command_line(tmp_path, capsys):
    path = write_small(tmp_path, samples=2, duration=0.25)
    out = tmp_path / "out"
    assert main(["campaign", "run", str(path), "--out", str(out), "--jobs", "2"]) == 0
    text = capsys.readouterr().out
    assert "2 samples x 1 case(s) x 2 controller(s) = 4 runs" in text and "4 ok, 0 failed" in text
    assert main(["campaign", "run", str(path), "--out", str(out)]) == 0
    assert "4 done before, 0 to run" in capsys.readouterr().out
    assert main(["campaign", "report", str(out), "--no-figures"]) == 0
    assert "ARCBF lower RMS in 2/2" in capsys.readouterr().out
    run_id = json.loads((out / "plan.json").read_text())["runs"][0]["run_id"]
    assert main(["campaign", "rerun", str(out), run_id]) == 0
    assert "to the last digit" in capsys.readouterr().out


def test_shipped_campaign_with_overrides(tmp_path, capsys):
    out = tmp_path / "rob"
    assert main(["campaign", "run", "--out", str(out), "--samples", "1", "--duration-s", "0.1"]) == 0
    assert "'robustness': 1 samples x 2 case(s) x 4 controller(s) = 8 runs" in capsys.readouterr().out


def test_errors_are_one_line_with_status_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[campaign]\nname = "x"\n')
    assert main(["campaign", "run", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "missing ['scenario', 'cases', 'controllers', 'samples', 'seed']" in capsys.readouterr().err
    assert main(["campaign", "report", str(tmp_path)]) == 2
    assert "not a campaign directory" in capsys.readouterr().err
    assert main(["campaign", "run", str(write_small(tmp_path)), "--out", str(tmp_path / "o"),
                 "--scheduler", "tcp://127.0.0.1:8786"]) == 2
    assert "--scheduler needs --engine dask" in capsys.readouterr().err
