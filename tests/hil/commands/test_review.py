"""Tests for hil/commands/review.py (``hil review``): the entities listed without a display, one-
line errors, the viewer opened on the .rrd and its blueprint.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from hil.cli import main as hil_main
from hil.telemetry import blueprint as layout
from hil.telemetry import read_rrd
from tests.hil.telemetry.browser import ServedCommand
from tests.hil.telemetry.support import cut_mid_frame


def test_review_print_lists_the_entities_and_time_range(arcbf_run, capsys):
    path, _, _ = arcbf_run
    assert hil_main(["review", str(path.parent), "--print"]) == 0
    out = capsys.readouterr().out
    assert "1 recording(s), 1 blueprint(s)" in out and "time 0.000 .. 2.000 s" in out
    for entity in (layout.E, layout.PRESSURE, f"{layout.ARM}/boom", layout.EVENTS):
        assert entity in out


def test_review_fails_with_one_line_without_rrd_or_display(arcbf_run, tmp_path, monkeypatch,
                                                           capsys):
    path, _, _ = arcbf_run
    assert hil_main(["review", str(tmp_path)]) == 2
    assert "holds no .rrd" in capsys.readouterr().err
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert hil_main(["review", str(path)]) == 2
    err = capsys.readouterr().err
    assert "no display" in err and err.count("\n") == 1
    monkeypatch.setenv("DISPLAY", ":99")                  # a display that is not there
    assert hil_main(["review", str(path)]) == 2
    err = capsys.readouterr().err
    assert "viewer exited at start-up" in err and err.count("\n") == 1


def _fake_viewer(tmp_path, monkeypatch) -> Path:
    """A stand-in ``rerun`` that writes its arguments to the returned file and runs 3.5 s."""
    argv_file = tmp_path / "argv"
    fake = tmp_path / "rerun"
    fake.write_text(f"#!/bin/sh\necho \"$@\" > {argv_file}\nsleep 3.5\n")
    fake.chmod(0o755)
    monkeypatch.setenv("RERUN_CLI_PATH", str(fake))
    monkeypatch.setenv("DISPLAY", ":0")
    return argv_file


@pytest.mark.slow
def test_review_opens_the_rrd_and_its_blueprint(arcbf_run, tmp_path, monkeypatch):
    path, _, _ = arcbf_run
    argv_file = _fake_viewer(tmp_path, monkeypatch)
    assert hil_main(["review", str(path.parent)]) == 0
    argv = argv_file.read_text().split()
    assert argv[:2] == ["--bind", "127.0.0.1"]
    assert str(path) in argv and str(path.with_suffix(".rbl")) in argv


@pytest.mark.slow
def test_review_of_a_file_cut_by_a_kill_lists_its_whole_frames(arcbf_run, tmp_path, monkeypatch,
                                                                capsys):
    path, _, _ = arcbf_run
    cut = tmp_path / "killed" / "telemetry.rrd"
    cut.parent.mkdir()
    cut.write_bytes(cut_mid_frame(path.read_bytes()))     # a frame cut short, as by a kill
    assert hil_main(["review", str(cut.parent), "--print"]) == 0
    out = capsys.readouterr().out
    assert "1 recording(s), 1 blueprint(s)" in out and layout.E in out
    argv_file = _fake_viewer(tmp_path, monkeypatch)
    assert hil_main(["review", str(cut)]) == 0
    out = capsys.readouterr().out
    opened = Path(argv_file.read_text().split()[-1])      # no .rbl beside it: the file is last
    if opened == cut:                                      # a Rerun that reads cut files itself (0.46)
        assert "repaired" not in out
    else:                                                  # one that refuses them (0.41): a copy
        assert "opening a repaired copy" in out
        assert opened.name == cut.name and opened.stat().st_size < cut.stat().st_size
    assert layout.E in read_rrd(opened)


def test_review_web_refuses_a_taken_port_in_one_line(arcbf_run, capsys):
    import socket

    path, _, _ = arcbf_run
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert hil_main(["review", str(path.parent), "--web", "--port", str(port)]) == 2
    err = capsys.readouterr().err
    assert f"port {port} on 127.0.0.1 is taken" in err and err.count("\n") == 1


@pytest.mark.slow
def test_review_web_shows_the_run_in_a_headless_browser_and_stops_on_ctrl_c(arcbf_run):
    """``hil review RUN --web`` in a child process, its page opened in headless Chromium: the
    plot panes draw the run's series in their colours (the tracking error's red, P1's blue),
    which the viewer's own frame and empty panes never use (the same blueprint served without
    the recording draws none of them); Ctrl-C then stops the server."""
    from hil.telemetry.web import port_is_free
    from tests.hil.telemetry.browser import Browser, chromium_or_skip, wait_for_colors
    from tests.hil.telemetry.support import listen_address

    chromium_or_skip()
    path, _, _ = arcbf_run
    series = [(214, 39, 40), (31, 119, 180)]              # e, P1 (hil.telemetry.entities)
    with Browser() as browser, ServedCommand(["review", str(path.parent), "--web", "--port", "0"]) as served:
        web, grpc = (int(p) for p in re.findall(r"127\.0\.0\.1(?::|%3A)(\d+)", served.url))
        assert listen_address(web) == listen_address(grpc) == "127.0.0.1"
        _, counts = wait_for_colors(browser, served.url, series)
        assert min(counts) >= 150, f"the run's series are not drawn: {counts} pixels"
        assert served.interrupt() == 0
    assert served.lines[-1].endswith("stopped")
    assert f"    ssh -N -L {web}:127.0.0.1:{web} -L {grpc}:127.0.0.1:{grpc} user@rig-pc" in served.lines
    assert port_is_free(web) and port_is_free(grpc)      # the server went with it
