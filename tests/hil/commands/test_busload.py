"""Tests for hil/commands/busload.py: ``hil busload`` prints the table and exits by the verdict."""

from __future__ import annotations

import argparse

import pytest

from controller.params import paper_scenario_path
from hil.can.native import busload
from hil.cli import main as hil_main
from hil.commands import busload as busload_command


def test_main_prints_the_table_and_exits_0_when_it_fits(capsys: pytest.CaptureFixture[str]) -> None:
    assert hil_main(["busload"]) == 0
    out = capsys.readouterr().out
    for name in (*busload.CONTROL_PERIOD_MESSAGES, *busload.FIXED_RATE_MESSAGES):
        assert name in out
    assert "total" in out and "fits in 60 % of the bus" in out
    assert "highest control rate within 60 %: 1249 Hz" in out


def test_main_exits_1_when_2khz_does_not_fit_classic(capsys: pytest.CaptureFixture[str]) -> None:
    assert hil_main(["busload", "--rate-hz", "2000"]) == 1
    out = capsys.readouterr().out
    assert "does NOT fit" in out and "above the 1 Mbit/s classic CAN allows" in out


def test_main_fd(capsys: pytest.CaptureFixture[str]) -> None:
    assert hil_main(["busload", "--rate-hz", "2000", "--lockstep", "--fd", "--data-bitrate", "5000000"]) == 0
    out = capsys.readouterr().out
    assert "CAN FD 1 Mbit/s / 5 Mbit/s data" in out and "LockstepTick" in out


def test_main_exits_2_on_inconsistent_options(capsys: pytest.CaptureFixture[str]) -> None:
    assert hil_main(["busload", "--data-bitrate", "5000000"]) == 2
    assert "FD" in capsys.readouterr().err


def test_register_adds_a_busload_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="hil")
    busload_command.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["busload", "--rate-hz", "1000", "--bitrate", "1000000", "--lockstep"])
    assert args.func(args) == 0
    assert "LockstepTick" in capsys.readouterr().out


def test_busload_rig_counts_sync_pdos_and_heartbeats(capsys):
    """``hil busload --rig``: one SYNC, the TPDOs the sensor set needs and the valve's RPDO per
    period, heartbeats at their own rate; the paper's set at 1 kHz does not fit 60 % of 1 Mbit/s."""
    from hil.can.canopen.rig import shipped_rig_path
    status = hil_main(["busload", "--rig", str(shipped_rig_path()), "--rate-hz", "500"])
    out = capsys.readouterr().out
    assert status == 0
    assert "SYNC                  0x80     0              55" in out
    assert "encoder TPDO2        0x282     8             135" in out       # rate and acceleration
    assert out.count("heartbeat") == 6
    # 500 Hz: 55 + 6 * 95 + 135 bits per period, 6 heartbeats of 65 bits at 10 Hz
    total = (500 * (55 + 6 * 95 + 135) + 60 * 65) / 1e6 * 100          # % of 1 Mbit/s
    assert out.splitlines()[-4].split() == ["total", f"{total:.2f}"]
    status = hil_main(["busload", "--rig", str(shipped_rig_path()), "--rate-hz", "1000"])
    assert status == 1 and "highest control rate within 60 %: 784 Hz" in capsys.readouterr().out


def test_busload_rig_with_the_rig_scenario_leaves_rate_and_acceleration_out(capsys):
    from hil.can.canopen.rig import shipped_rig_path
    status = hil_main(["busload", "--rig", str(shipped_rig_path()), "--scenario",
                       str(paper_scenario_path().with_name("rig.toml")), "--rate-hz", "900"])
    out = capsys.readouterr().out
    assert status == 0 and "TPDO2" not in out
