"""Tests for hil/can/canopen/rig.py: the rig file loaded, node keys over [defaults], and every
mistake a RigError naming its key."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from controller.errors import ConfigError
from hil.can.canopen.rig import RigError, RigFile, load_rig, shipped_rig_path
from tools import write_eds

RIGS_DIR = Path(__file__).resolve().parents[3] / "hil" / "rigs"
EDS_DIR = RIGS_DIR / "eds"


def _shipped_text() -> str:
    """The shipped rig file's text, its EDS paths made absolute (a temp copy loads them)."""
    text = shipped_rig_path().read_text()
    assert text.count('eds = "eds/') == 5
    return text.replace('eds = "eds/', f'eds = "{EDS_DIR.as_posix()}/')


def _edit(text: str, old: str, new: str) -> str:
    """``text`` with its one ``old`` replaced (fails if the shipped file no longer has it once)."""
    assert text.count(old) == 1, f"{old!r} occurs {text.count(old)} times in the rig file"
    return text.replace(old, new)


def _node_block(text: str, name: str) -> tuple[int, int]:
    """Start and end of the ``[[node]]`` table (with its PDOs) named ``name``."""
    start = text.index(f'[[node]]\nname = "{name}"\n')
    end = text.find("\n[[node]]\n", start + 1)
    return start, len(text) if end < 0 else end + 1


def _in_node(text: str, name: str, old: str, new: str) -> str:
    """``text`` with ``old`` replaced by ``new`` inside node ``name`` only (once)."""
    start, end = _node_block(text, name)
    return text[:start] + _edit(text[start:end], old, new) + text[end:]


def _without_node(text: str, name: str) -> str:
    start, end = _node_block(text, name)
    return text[:start] + text[end:]


def _load(tmp_path: Path, text: str) -> RigFile:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return load_rig(path)


def _refused(tmp_path: Path, text: str, *patterns: str) -> str:
    """Load ``text`` expecting a RigError whose message matches every pattern; the message."""
    with pytest.raises(RigError) as info:
        _load(tmp_path, text)
    message = str(info.value)
    for pattern in patterns:
        assert re.search(pattern, message), f"{pattern!r} not in {message!r}"
    return message


# ------------------------------------------------------------------ the shipped rig


@pytest.fixture(scope="module")
def shipped() -> RigFile:
    return load_rig(shipped_rig_path())


def test_shipped_rig_path_is_the_emulated_rig_file():
    """shipped_rig_path() names hil/rigs/emulated.toml, and other names their own file."""
    assert shipped_rig_path() == shipped_rig_path("emulated")
    assert shipped_rig_path().resolve() == (RIGS_DIR / "emulated.toml").resolve()
    assert shipped_rig_path("other").name == "other.toml"


def test_shipped_rig_loads_with_its_five_nodes(shipped):
    """The emulated rig has the valve, encoder and three transducers at node IDs 1-5."""
    assert shipped.name == "emulated"
    assert [(n.name, n.role, n.node_id) for n in shipped.nodes] == [
        ("valve", "valve", 1), ("encoder", "encoder", 2), ("p1", "p1", 3), ("p2", "p2", 4),
        ("ps", "ps", 5)]
    assert [n.profile for n in shipped.nodes] == [408, 406, 404, 404, 404]
    assert shipped.valve is shipped.node("valve")
    assert shipped.node("nope") is None
    assert all(n.eds.is_file() and n.eds.parent.resolve() == EDS_DIR.resolve() for n in shipped.nodes)


def test_shipped_rig_channels_are_what_its_transmit_pdos_carry(shipped):
    """channels lists the TPDOs' channels only (the valve's command is an RPDO's)."""
    assert shipped.channels == ("status_word", "x_v", "q", "dq", "ddq", "p1", "p2", "ps")
    valve = shipped.valve
    assert [p.label for p in valve.rpdos] == ["RPDO1 (0x201)"]
    assert valve.rpdos[0].channels == ("control_word", "u_v")
    assert not valve.rpdos[0].synchronous and valve.rpdos[0].transmission_type == 255


def test_shipped_rig_pdos_use_the_predefined_connection_set(shipped):
    """COB-IDs default to 0x180/0x280 + node ID (TPDO1/2) and 0x200 + node ID (RPDO1)."""
    cob_ids = {(n.name, p.direction, p.number): p.cob_id for n in shipped.nodes for p in (*n.tpdos, *n.rpdos)}
    assert cob_ids == {
        ("valve", "rpdo", 1): 0x201, ("valve", "tpdo", 1): 0x181, ("encoder", "tpdo", 1): 0x182,
        ("encoder", "tpdo", 2): 0x282, ("p1", "tpdo", 1): 0x183, ("p2", "tpdo", 1): 0x184,
        ("ps", "tpdo", 1): 0x185}
    assert all(p.transmission_type == 1 and p.synchronous for n in shipped.nodes for p in n.tpdos)


def test_shipped_rig_scales_map_raw_values_to_si(shipped):
    """16384 setpoint counts are 10 V of u_v; 2^30 encoder counts one revolution; 1 bar 1e5 Pa."""
    _, u_v = shipped.valve.pdo("u_v")
    assert u_v.to_si(16384) == pytest.approx(10.0)
    assert u_v.to_raw(10.0) == pytest.approx(16384)
    _, q = shipped.node("encoder").pdo("q")
    assert q.to_si(2 ** 30) == pytest.approx(2 * 3.141592653589793)
    _, p1 = shipped.node("p1").pdo("p1")
    assert p1.to_si(2.0) == pytest.approx(2.0e5)
    _, ps = shipped.node("ps").pdo("ps")
    assert ps.to_si(1000) == pytest.approx(1.0e5)          # 1000 counts of 0.001 bar


def test_shipped_rig_reads_master_bus_defaults_and_startup_sdos(shipped):
    """[master], [bus], [defaults] and startup_sdo come through as the file gives them."""
    assert shipped.master.node_id == 127 and shipped.master.sync_period_s is None
    assert shipped.master.sync_source == "producer"
    assert dict(shipped.bus) == {"interface": "virtual", "channel": "arcbf-rig", "bitrate": 1000000}
    assert all(n.vendor_id == 0x00A5C0DE and n.mandatory for n in shipped.nodes)
    assert all((n.heartbeat_period_s, n.heartbeat_timeout_s) == (0.1, 0.35) for n in shipped.nodes)
    assert [(s.index, s.subindex, s.value) for s in shipped.valve.startup_sdo] == [
        (0x6042, 0, 1), (0x6043, 0, 2), (0x6314, 0, 0)]
    assert shipped.node("p1").startup_sdo == ()


def test_a_copy_of_the_shipped_rig_loads_the_same(tmp_path, shipped):
    """The test helper's copy (absolute EDS paths) is the shipped rig: the baseline of the edits."""
    rig = _load(tmp_path, _shipped_text())
    assert rig.nodes == shipped.nodes and rig.master == shipped.master


def test_a_node_key_overrides_the_defaults(tmp_path):
    """A key a [[node]] gives wins over [defaults]; the other nodes keep the default."""
    text = _edit(_shipped_text(), "heartbeat_timeout_s = 0.35", "heartbeat_timeout_s = 0.5")
    text = _in_node(text, "encoder", 'role = "encoder"\n', 'role = "encoder"\nheartbeat_timeout_s = 0.9\n')
    rig = _load(tmp_path, text)
    assert {n.name: n.heartbeat_timeout_s for n in rig.nodes} == {
        "valve": 0.5, "encoder": 0.9, "p1": 0.5, "p2": 0.5, "ps": 0.5}


def test_a_default_reaches_the_nodes_that_do_not_override_it(tmp_path):
    """[defaults] mandatory = false with the valve overriding it: the encoder (next in the file)
    keeps the default, and a node the loop reads cannot be optional, so it is refused by name."""
    text = _edit(_shipped_text(), "mandatory = true\n", "mandatory = false\n")
    text = _in_node(text, "valve", 'role = "valve"\n', 'role = "valve"\nmandatory = true\n')
    _refused(tmp_path, text, "node 'encoder'", "mandatory")


# ------------------------------------------------------------------ refused: keys


def test_unknown_top_level_key_is_refused(tmp_path):
    """A table the format does not know is named."""
    _refused(tmp_path, _shipped_text() + "\n[extras]\nfoo = 1\n", r"unknown key\(s\) \['extras'\]")


def test_unknown_node_key_is_refused(tmp_path):
    """A node key the format does not know is named, with the node."""
    text = _in_node(_shipped_text(), "encoder", 'role = "encoder"\n', 'role = "encoder"\ncolour = "red"\n')
    _refused(tmp_path, text, "node 'encoder'", r"\['colour'\]")


def test_unknown_defaults_key_is_refused(tmp_path):
    """[defaults] takes node keys only."""
    text = _edit(_shipped_text(), "mandatory = true\n", "mandatory = true\nspeed = 3\n")
    _refused(tmp_path, text, r"\[defaults\]", r"\['speed'\]")


def test_missing_node_id_is_refused(tmp_path):
    """node_id is required and has no default."""
    text = _in_node(_shipped_text(), "p1", "node_id = 3\n", "")
    _refused(tmp_path, text, "node 'p1'", "node_id missing")


@pytest.mark.parametrize("node_id", [0, 128, -1])
def test_node_id_outside_1_to_127_is_refused(tmp_path, node_id):
    """CANopen node IDs are 1..127."""
    text = _in_node(_shipped_text(), "p1", "node_id = 3\n", f"node_id = {node_id}\n")
    _refused(tmp_path, text, "node 'p1' node_id", r"outside 1\.\.127")


def test_node_id_must_be_an_integer(tmp_path):
    """A node ID given as text is refused, not coerced."""
    text = _in_node(_shipped_text(), "p1", "node_id = 3\n", 'node_id = "3"\n')
    _refused(tmp_path, text, "node 'p1' node_id", "integer")


def test_unknown_role_is_refused(tmp_path):
    """Roles are valve, encoder, p1, p2, ps."""
    text = _in_node(_shipped_text(), "ps", 'role = "ps"\n', 'role = "pump"\n')
    _refused(tmp_path, text, "node 'ps' role", "'pump'")


def test_device_type_of_another_profile_is_refused(tmp_path):
    """A valve is CiA 408: device_type 0x194 (CiA 404) is refused."""
    text = _in_node(_shipped_text(), "valve", "device_type = 0x00000198", "device_type = 0x00000194")
    _refused(tmp_path, text, "node 'valve' device_type", "profile 404", "408")


def test_product_code_other_than_the_eds_is_refused(tmp_path):
    """The rig file's product_code must be the one its EDS gives."""
    text = _in_node(_shipped_text(), "valve", "product_code = 0x00000408", "product_code = 0x00000409")
    _refused(tmp_path, text, "node 'valve' product_code", "0x409", "arcbf-valve-cia408.eds", "0x408")


def test_vendor_id_other_than_the_eds_is_refused(tmp_path):
    """vendor_id is checked against the EDS as product_code is."""
    text = _in_node(_shipped_text(), "ps", 'role = "ps"\n', 'role = "ps"\nvendor_id = 0x1234\n')
    _refused(tmp_path, text, "node 'ps' vendor_id", "0x1234")


def test_missing_eds_file_is_refused(tmp_path):
    """An EDS path that does not exist is named."""
    text = _in_node(_shipped_text(), "encoder", "arcbf-encoder-cia406.eds", "no-such-encoder.eds")
    _refused(tmp_path, text, "node 'encoder' eds", "no-such-encoder.eds", "not found")


def test_eds_paths_are_relative_to_the_rig_file(tmp_path):
    """A relative EDS path is looked up beside the rig file, not in the working directory."""
    text = shipped_rig_path().read_text()
    _refused(tmp_path, text, "node 'valve' eds", re.escape(str(tmp_path / "eds")), "not found")


def test_unreadable_eds_is_refused(tmp_path):
    """An EDS canopen.import_od cannot read is a RigError, not python-canopen's exception."""
    bad = tmp_path / "bad.eds"
    bad.write_text("this is not an EDS\n[\n")
    text = _in_node(_shipped_text(), "encoder", f"{EDS_DIR.as_posix()}/arcbf-encoder-cia406.eds",
                    bad.as_posix())
    _refused(tmp_path, text, "node 'encoder' eds", "bad.eds")


# ------------------------------------------------------------------ refused: PDOs


def test_mapping_an_object_not_in_the_eds_is_refused(tmp_path):
    """A mapped object the node's EDS lacks is named with its PDO and mapping entry."""
    text = _in_node(_shipped_text(), "encoder", "{ index = 0x6004, subindex = 0,",
                    "{ index = 0x6005, subindex = 0,")
    _refused(tmp_path, text, "node 'encoder' tpdo #1 mapping #1", "0x6005", "not in the object dictionary")


def test_tpdo_transmission_type_other_than_1_is_refused(tmp_path):
    """Transmit PDOs must answer every SYNC (type 1)."""
    text = _in_node(_shipped_text(), "p1", "number = 1\n", "number = 1\n  transmission_type = 255\n")
    _refused(tmp_path, text, "node 'p1' tpdo #1 transmission_type", "255")


@pytest.mark.parametrize("ttype", [241, 253])
def test_rpdo_transmission_type_reserved_is_refused(tmp_path, ttype):
    """Receive PDOs are synchronous (0-240) or event driven (254, 255), nothing between."""
    text = _in_node(_shipped_text(), "valve", "transmission_type = 255", f"transmission_type = {ttype}")
    _refused(tmp_path, text, "node 'valve' rpdo #1 transmission_type", str(ttype))


def test_rpdo_mapping_a_read_only_object_is_refused(tmp_path):
    """A receive PDO writes its objects: the read-only status word cannot be one."""
    text = _in_node(_shipped_text(), "valve", "{ index = 0x6040, subindex = 0 },",
                    "{ index = 0x6041, subindex = 0 },")
    _refused(tmp_path, text, "node 'valve' rpdo #1 mapping #1", "0x6041", "read-only")


def test_tpdo_carrying_the_valve_command_is_refused(tmp_path):
    """The control word is the controller's: a transmit PDO of the valve cannot carry it."""
    text = _in_node(_shipped_text(), "valve", "{ index = 0x6041, subindex = 0 },",
                    "{ index = 0x6040, subindex = 0 },")
    _refused(tmp_path, text, "node 'valve' tpdo #1", "0x6040", "command")


def test_mapping_longer_than_8_bytes_is_refused(tmp_path):
    """A classic CAN PDO carries 8 bytes: 0x6004 + 0x2000 + 0x2001 is 12."""
    text = _in_node(_shipped_text(), "encoder", "{ index = 0x2000, subindex = 0 },",
                    "{ index = 0x6004, subindex = 0 }, { index = 0x2000, subindex = 0 },")
    _refused(tmp_path, text, "node 'encoder' tpdo #2", "12 bytes", "8")


def test_pdo_number_the_eds_lacks_is_refused(tmp_path):
    """A transducer's EDS has one TPDO: TPDO 2 has no communication parameter 0x1801."""
    text = _in_node(_shipped_text(), "p2", "number = 1\n", "number = 2\n")
    _refused(tmp_path, text, "node 'p2' tpdo #1 number", "0x1801")


def test_pdo_beyond_the_connection_set_needs_a_cob_id(tmp_path):
    """Only PDOs 1-4 have a default COB-ID: a TPDO5 (its EDS has one) needs its cob_id."""
    device = write_eds.transducer("real32")
    device.objects += write_eds.pdo_objects("tpdo", 5, [write_eds.entry(0x6130, 1, 32)])
    eds = tmp_path / "transducer-tpdo5.eds"
    eds.write_bytes(write_eds.render(device).encode("ascii"))
    text = _in_node(_shipped_text(), "p2", "number = 1\n", "number = 5\n")
    text = _in_node(text, "p2", f"{EDS_DIR.as_posix()}/arcbf-transducer-cia404-real32.eds", eds.as_posix())
    _refused(tmp_path, text, "node 'p2' tpdo #1", "PDO 5", "cob_id")
    rig = _load(tmp_path, _in_node(text, "p2", "number = 5\n", "number = 5\n  cob_id = 0x384\n"))
    assert [(p.number, p.cob_id) for p in rig.node("p2").tpdos] == [(5, 0x384)]


# ------------------------------------------------------------------ refused: the rig as a whole


def test_duplicate_node_ids_are_refused(tmp_path):
    """Two nodes cannot share an ID."""
    text = _in_node(_shipped_text(), "p2", "node_id = 4\n", "node_id = 3\n")
    _refused(tmp_path, text, "node IDs repeat", r"\[1, 2, 3, 3, 5\]")


def test_master_node_id_taken_by_a_node_is_refused(tmp_path):
    """The master's node ID is not a node's."""
    text = _edit(_shipped_text(), "node_id = 127", "node_id = 5")
    _refused(tmp_path, text, r"\[master\] node_id 5")


def test_cob_id_clash_between_nodes_is_refused(tmp_path):
    """A cob_id another node's PDO uses (p1's TPDO1, 0x183) is refused, naming both."""
    text = _in_node(_shipped_text(), "encoder", "number = 2\n", "number = 2\n  cob_id = 0x183\n")
    _refused(tmp_path, text, "COB-ID 0x183", r"encoder \(node 2\)", r"p1 \(node 3\)")


@pytest.mark.parametrize("node, anchor, cob_id", [
    ("encoder", "number = 2\n", 0x182),                 # its TPDO2 on its own TPDO1's COB-ID
    ("valve", "transmission_type = 255\n", 0x181),      # its RPDO1 on its own TPDO1's COB-ID
])
def test_cob_id_clash_within_one_node_is_refused(tmp_path, node, anchor, cob_id):
    """Two PDOs of one node on one COB-ID are a clash too."""
    text = _in_node(_shipped_text(), node, anchor, f"{anchor}  cob_id = {cob_id:#x}\n")
    _refused(tmp_path, text, f"COB-ID {cob_id:#x}")


@pytest.mark.parametrize("cob_id", [0x080, 0x081, 0x581, 0x601, 0x701, 0x77F])
def test_cob_id_of_another_canopen_service_is_refused(tmp_path, cob_id):
    """A PDO on SYNC's (0x80), a node's EMCY, SDO or heartbeat COB-ID, or the master's
    heartbeat (0x77F), would clash with that service on the bus."""
    text = _in_node(_shipped_text(), "encoder", "number = 2\n", f"number = 2\n  cob_id = {cob_id:#x}\n")
    _refused(tmp_path, text, f"{cob_id:#x}")


def test_repeated_pdo_number_is_refused(tmp_path):
    """A node's TPDO numbers are distinct."""
    text = _in_node(_shipped_text(), "encoder", "number = 2\n", "number = 1\n")
    _refused(tmp_path, text, "node 'encoder'", r"tpdo numbers repeat: \[1, 1\]")


def test_zero_scale_is_refused(tmp_path):
    """A scale of 0 would make every value 0 (and to_raw divide by it)."""
    text = _in_node(_shipped_text(), "p1", "scale = 1.0e5", "scale = 0")
    _refused(tmp_path, text, "node 'p1' tpdo #1 mapping #1 scale")


def test_startup_sdo_to_a_read_only_object_is_refused(tmp_path):
    """A startup SDO writes its object: 0x6311 sub 1 (reference value) is read-only."""
    text = _edit(_shipped_text(), "{ index = 0x6314, subindex = 0, value = 0 }",
                 "{ index = 0x6311, subindex = 1, value = 0 }")
    _refused(tmp_path, text, "node 'valve' startup_sdo #3", "read-only")


def test_startup_sdo_value_outside_its_type_is_refused(tmp_path):
    """0x6042 is INTEGER8: a value of 1000 cannot be written (refused on load, not at bring-up)."""
    text = _edit(_shipped_text(), "{ index = 0x6042, subindex = 0, value = 1 }",
                 "{ index = 0x6042, subindex = 0, value = 1000 }")
    _refused(tmp_path, text, "node 'valve' startup_sdo #1")


def test_missing_required_role_is_refused(tmp_path):
    """A rig needs valve, encoder, p1 and p2: without p2 it is refused, naming p2."""
    _refused(tmp_path, _without_node(_shipped_text(), "p2"), r"no node with role \['p2'\]")


def test_ps_is_optional(tmp_path):
    """The supply-pressure transducer is not a required role."""
    rig = _load(tmp_path, _without_node(_shipped_text(), "ps"))
    assert [n.role for n in rig.nodes] == ["valve", "encoder", "p1", "p2"]
    assert "ps" not in rig.channels


def test_two_nodes_of_one_role_are_refused(tmp_path):
    """One node per role."""
    text = _in_node(_shipped_text(), "p2", 'role = "p2"\n', 'role = "p1"\n')
    _refused(tmp_path, text, "2 nodes have role 'p1'")


@pytest.mark.parametrize("timeout", [0.1, 0.05])
def test_heartbeat_timeout_not_above_the_period_is_refused(tmp_path, timeout):
    """The consumer time must exceed the producer time (0.1 s)."""
    text = _in_node(_shipped_text(), "p1", 'role = "p1"\n', f'role = "p1"\nheartbeat_timeout_s = {timeout}\n')
    _refused(tmp_path, text, "node 'p1' heartbeat_timeout_s", "heartbeat_period_s")


def test_toml_syntax_error_is_a_rig_error(tmp_path):
    """A file TOML cannot parse is a RigError (a ConfigError) naming the file."""
    message = _refused(tmp_path, _shipped_text() + "\n[[node]\nname = \n", "rig.toml")
    assert issubclass(RigError, ConfigError) and message


def test_missing_rig_file_is_a_rig_error(tmp_path):
    """A path that does not exist is a RigError naming it."""
    with pytest.raises(RigError, match="not found"):
        load_rig(tmp_path / "absent.toml")


@pytest.mark.parametrize("key, value", [("name", '"x"'), ("node_id", "9")])
def test_per_node_keys_in_defaults_are_refused(tmp_path, key, value):
    """name and node_id are per node: [defaults] cannot give them."""
    text = _edit(_shipped_text(), "mandatory = true\n", f"mandatory = true\n{key} = {value}\n")
    _refused(tmp_path, text, r"\[defaults\]", f"{key} is per node")


def test_unknown_sync_source_is_refused(tmp_path):
    """sync_source is producer or loop."""
    text = _edit(_shipped_text(), 'sync_source = "producer"', 'sync_source = "timer"')
    _refused(tmp_path, text, r"\[master\] sync_source", "'timer'")


# ------------------------------------------------------------------ check_channels, sync_period_s


def test_check_channels_accepts_what_the_tpdos_carry(shipped):
    """Every channel a sensor set reads on the shipped rig passes."""
    shipped.check_channels(["q", "dq", "ddq", "p1", "p2", "ps", "x_v"])
    shipped.check_channels([])


def test_check_channels_refuses_a_channel_no_tpdo_carries(shipped):
    """u_v is on the valve's RPDO, not a TPDO: a sensor set cannot read it."""
    with pytest.raises(RigError, match=r"\['u_v'\]"):
        shipped.check_channels(["q", "u_v"])


def test_check_channels_refuses_a_channel_an_edited_rig_dropped(tmp_path):
    """Without the encoder's TPDO2 the rig carries no dq: a sensor set reading it is refused."""
    start, end = _node_block(_shipped_text(), "encoder")
    text = _shipped_text()
    block = text[start:end]
    block = block[:block.index("  [[node.tpdo]]                  # the emulator's")] + "\n"
    rig = _load(tmp_path, text[:start] + block + text[end:])
    assert "dq" not in rig.channels and "q" in rig.channels
    rig.check_channels(["q", "p1", "p2"])
    with pytest.raises(RigError, match=r"\['dq', 'ddq'\]"):
        rig.check_channels(["q", "dq", "ddq"])


def test_sync_period_defaults_to_the_control_period(shipped):
    """Without [master] sync_period_s the SYNC period is the control period."""
    assert shipped.sync_period_s(0.001) == 0.001
    assert shipped.sync_period_s(0.0005) == 0.0005


def test_sync_period_other_than_the_control_period_is_refused(tmp_path):
    """A given sync_period_s must equal the control period (one SYNC, one period)."""
    text = _edit(_shipped_text(), "# sync_period_s = 0.001", "sync_period_s = 0.002")
    rig = _load(tmp_path, text)
    assert rig.master.sync_period_s == 0.002
    assert rig.sync_period_s(0.002) == 0.002
    with pytest.raises(RigError, match="sync_period_s"):
        rig.sync_period_s(0.001)


@pytest.mark.parametrize("value", ["0", "-0.001", '"fast"'])
def test_sync_period_must_be_a_positive_time(tmp_path, value):
    """sync_period_s, if given, is a time > 0."""
    text = _edit(_shipped_text(), "# sync_period_s = 0.001", f"sync_period_s = {value}")
    _refused(tmp_path, text, r"\[master\] sync_period_s")
