"""``hil rig check``: against the emulated rig in a thread on a private virtual channel."""

from __future__ import annotations

import threading
import uuid

import can
import pytest

from controller.params import load_paper_scenario
from hil.can.canopen.rig import load_rig, shipped_rig_path
from hil.cli import main as hil_main
from plant_emulator.rig import RigEmulatorNode


@pytest.fixture
def emulated_rig():
    """Start the emulated rig (with the given RigEmulatorNode options) on a fresh channel."""
    started = []

    def start(**kwargs) -> str:
        channel = f"test-rig-check-{uuid.uuid4().hex[:8]}"
        bus = can.Bus(interface="virtual", channel=channel)
        node = RigEmulatorNode(bus, load_paper_scenario(), load_rig(shipped_rig_path()), **kwargs)
        stop = threading.Event()
        thread = threading.Thread(target=node.run, args=(stop,), daemon=True)
        thread.start()
        started.append((bus, node, stop, thread))
        return channel

    yield start
    for bus, node, stop, thread in started:
        stop.set()
        thread.join(5.0)
        node.close()
        bus.shutdown()


def _check(channel: str, *extra: str) -> int:
    return hil_main(["rig", "check", str(shipped_rig_path()), "-i", "virtual", "-c", channel,
                     "--heartbeat-window-s", "0.35", *extra])


def test_rig_check_of_the_emulated_rig_finds_nothing_wrong(emulated_rig, tmp_path, capsys):
    status = _check(emulated_rig(), "--log", str(tmp_path / "check.blf"))
    out = capsys.readouterr().out
    assert status == 0, out
    assert "PROBLEM" not in out and out.rstrip().endswith("rig emulated: OK")
    for node in ("valve (node 1)", "encoder (node 2)", "p1 (node 3)", "p2 (node 4)", "ps (node 5)"):
        assert f"{node}: booted" in out and f"{node}: heartbeat every" in out
    assert "valve (node 1): TPDO1 (0x181) mapping 0x60410010, 0x63010110, transmission type 1, enabled" in out
    assert "valve (node 1): status word 0x0009 (DISABLED)" in out          # not enabled by a check
    assert "ps (node 5): ps = 2.1e+07 Pa (raw 210000 at 0x9130 sub 1)" in out   # 210 bar, 3 decimals
    assert "1073741824 units per revolution" in out
    with can.LogReader(tmp_path / "check.blf") as reader:
        frames = list(reader)
    assert any(f.arbitration_id == 0x000 and bytes(f.data) == b"\x82\x00" for f in frames)
    assert not any(f.arbitration_id == 0x000 and f.data[0] == 0x01 for f in frames)   # no NMT start


@pytest.mark.slow
def test_rig_check_names_each_problem_on_one_line(emulated_rig, capsys):
    status = _check(emulated_rig(absent=("p2",), product_codes={"p1": 0x999}))
    out = capsys.readouterr().out
    problems = [line for line in out.splitlines() if line.startswith("PROBLEM")]
    assert status == 1
    assert problems == [
        "PROBLEM p2 (node 4): no boot-up message within 5 s of the NMT reset (check its power, node ID, "
        "bit rate and wiring)",
        "PROBLEM p1 (node 3): product code 0x00000999, the rig file expects 0x00000404 "
        "(EDS arcbf-transducer-cia404-real32.eds)",
    ]
    assert out.rstrip().endswith("rig emulated: 2 problem(s)")


def test_rig_check_reports_a_mapping_the_device_refuses_with_its_abort_code(emulated_rig, tmp_path, capsys):
    import shutil
    rig = shipped_rig_path()
    shutil.copytree(rig.parent / "eds", tmp_path / "eds")
    text = rig.read_text().replace("{ index = 0x6132, subindex = 1, value = 3 }",
                                   "{ index = 0x6132, subindex = 1, value = 12 }")
    (tmp_path / "rig.toml").write_text(text)
    channel = emulated_rig()
    status = hil_main(["rig", "check", str(tmp_path / "rig.toml"), "-i", "virtual", "-c", channel,
                       "--heartbeat-window-s", "0.2"])
    out = capsys.readouterr().out
    assert status == 1
    assert ("PROBLEM ps (node 5): writing startup SDO (0x6132 sub 1) = 12 refused with SDO abort "
            "0x06090031 (Value of parameter written too high)") in out
