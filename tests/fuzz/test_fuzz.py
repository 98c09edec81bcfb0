"""Fuzzing with Hypothesis: whatever arrives, the receivers, decoders and loaders give a
result or one of the project's named errors, never a traceback from inside them.

* the native protocol's FrameReceiver (any ID, length, bytes, flags);
* CANopen: a PDO codec's decode, the controller link's handling of any frame, and an
  emulated device's SDO server answering any request;
* the scenario, rig file and fault schedule loaders, on random text and on mutations of
  the shipped files.
"""

from __future__ import annotations

import math

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.errors import ArcHilError, ConfigError
from controller.params import load_paper_scenario, load_scenario, paper_scenario_path
from hil.can.canopen.codec import PdoLengthError
from hil.can.canopen.links import CanopenLockstepLink
from hil.can.canopen.network import LoggedNetwork
from hil.can.canopen.rig import load_rig, shipped_rig_path
from hil.can.native.receiver import FrameReceiver
from hil.errors import ProtocolError
from plant_emulator.faults import load_fault_schedule
from plant_emulator.rig import RigEmulatorNode

SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

frames = st.builds(
    lambda arbitration_id, extended, data, error, remote: can.Message(
        arbitration_id=arbitration_id if extended else arbitration_id & 0x7FF, is_extended_id=extended,
        data=data, is_error_frame=error, is_remote_frame=remote and not error),
    st.integers(0, 0x1FFFFFFF), st.booleans(), st.binary(max_size=8), st.booleans(), st.booleans())


@SETTINGS
@given(st.lists(frames, max_size=30))
def test_the_native_receiver_never_raises(messages):
    receiver = FrameReceiver(node="CONTROLLER")
    for msg in messages:
        decoded = receiver.accept(msg)
        assert decoded is None or all(math.isfinite(v) for v in decoded.values.values())
    counts = receiver.counts
    assert sum(counts.accepted.values()) + counts.total_rejected == len(messages)


RIG = load_rig(shipped_rig_path())


@SETTINGS
@given(st.binary(max_size=12))
def test_a_pdo_codec_decodes_or_names_the_length(data):
    for node in RIG.nodes:
        for pdo in (*node.tpdos, *node.rpdos):
            try:
                values = pdo.codec.decode(data)
            except PdoLengthError:
                assert len(data) != pdo.codec.size
            else:
                assert len(values) == len(pdo.mapping)


@SETTINGS
@given(st.lists(frames, max_size=30))
def test_the_canopen_link_takes_any_frame(messages):
    bus = can.Bus(interface="virtual", channel="fuzz-canopen-link")
    try:
        link = CanopenLockstepLink(bus, RIG, LoggedNetwork(bus), ("q", "dq", "ddq", "p1", "p2", "ps"), 5e-4)
        for msg in messages:
            try:
                link._handle(msg)
            except PdoLengthError:
                assert msg.arbitration_id in link.tpdos
        try:
            link.supervise()
        except ArcHilError as exc:           # an EMCY or a heartbeat state among the frames: named
            assert str(exc)
    finally:
        bus.shutdown()


@pytest.fixture(scope="module")
def emulated_rig():
    bus = can.Bus(interface="virtual", channel="fuzz-sdo")
    sender = can.Bus(interface="virtual", channel="fuzz-sdo")
    node = RigEmulatorNode(bus, load_paper_scenario(), RIG)
    node.start()
    while node.step_once(0.01):              # the boot-ups
        pass
    yield node, sender
    node.close()
    sender.shutdown()
    bus.shutdown()


@SETTINGS
@given(st.binary(min_size=0, max_size=8), st.sampled_from([1, 2, 3, 5]))
def test_an_emulated_devices_sdo_server_answers_any_request(emulated_rig, request, node_id):
    """The emulated devices' SDO servers (python-canopen's, behind the devices' checks) answer
    any request with a response or an abort, or ignore it as malformed; the emulator goes on."""
    node, sender = emulated_rig
    malformed = node.counts["malformed_frames"]
    sender.send(can.Message(arbitration_id=0x600 + node_id, data=request, is_extended_id=False))
    assert node.step_once(0.5)
    replies = []                             # the answer, and any heartbeat (a request may have
    while (msg := sender.recv(0.0)) is not None:     # set 0x1017: a heartbeat in the same step)
        replies.append(msg)
    answered = sum(msg.arbitration_id == 0x580 + node_id for msg in replies)
    assert answered in (0, 1) and answered + (node.counts["malformed_frames"] - malformed) <= 1


def _mutations(text: str):
    lines = text.splitlines()
    return st.one_of(
        st.text(max_size=300),
        st.builds(lambda i, j: "\n".join(lines[:i] + lines[i + j:]), st.integers(0, len(lines)), st.integers(1, 5)),
        st.builds(lambda i, c: text[:i] + c + text[i + 1:], st.integers(0, len(text) - 1),
                  st.sampled_from(list("=[]{}\"'#,.0-9xz \n"))),
    )


def _loads_or_names(load, path, text) -> None:
    path.write_text(text)
    try:
        load(path)
    except ConfigError as exc:
        assert str(exc)
    except ProtocolError as exc:          # a rig file's PDO mapping refused by its codec: named too
        assert str(exc)


@SETTINGS
@given(_mutations(paper_scenario_path().read_text()))
@pytest.mark.slow
def test_the_scenario_loader_gives_a_scenario_or_a_named_error(tmp_path, text):
    _loads_or_names(load_scenario, tmp_path / "scenario.toml", text)


@SETTINGS
@given(_mutations(shipped_rig_path().read_text().replace('"eds/', f'"{shipped_rig_path().parent}/eds/')))
@pytest.mark.slow
def test_the_rig_loader_gives_a_rig_or_a_named_error(tmp_path, text):
    _loads_or_names(load_rig, tmp_path / "rig.toml", text)


SCHEDULE = """[[fault]]
start_s = 0.3
duration_s = 0.2
kind = "dropout"
channel = "q"

[[fault]]
start_s = 0.5
kind = "bad_crc"
message = "Pressures"
count = 2
"""


@SETTINGS
@given(_mutations(SCHEDULE))
def test_the_fault_schedule_loader_gives_a_schedule_or_a_named_error(tmp_path, text):
    _loads_or_names(load_fault_schedule, tmp_path / "faults.toml", text)


def test_hil_fuzz_reports_no_crash_and_the_residual(tmp_path, capsys):
    import json

    from hil import cli
    status = cli.main(["fuzz", "--frames", "20000", "--seed", "5", "--json", str(tmp_path / "fuzz.json")])
    out = capsys.readouterr().out
    figures = json.loads((tmp_path / "fuzz.json").read_text())
    assert status == 0 and figures["crashes"] == 0 and "crashes: 0" in out
    assert figures["frames"] == 20000 and figures["valid_frames"] == 20000
    assert figures["random_frames_on_receive_ids_of_the_right_length"] > 500
    # accepted corrupt frames stay within a few times the E2E residual (1/256 per unseen message)
    assert figures["random_accepted_rate"] < 4 / 256
    assert figures["caught_by_plausibility"] <= figures["corrupt_angle_frames"]
