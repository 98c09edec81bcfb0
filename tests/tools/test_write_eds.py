"""Tests for tools/write_eds.py: the shipped EDS files are its output, load with python-canopen,
and hold the objects the profiles and hil/rigs/emulated.toml use."""

from __future__ import annotations

from pathlib import Path

import canopen
import pytest
from canopen import objectdictionary as odt

from tools import write_eds

EDS_DIR = Path(__file__).resolve().parents[2] / "hil" / "rigs" / "eds"
SHIPPED = sorted(EDS_DIR.glob("*.eds"))
PROFILE_IN_NAME = {"cia408": 408, "cia406": 406, "cia404": 404}


def _od(name: str, node_id: int = 1):
    return canopen.import_od(str(EDS_DIR / name), node_id)


def _profile_named(path: Path) -> int:
    found = [p for key, p in PROFILE_IN_NAME.items() if key in path.name]
    assert len(found) == 1, path.name
    return found[0]


# ------------------------------------------------------------------ the shipped files


def test_shipped_files_are_the_tools_output():
    """--check finds every shipped file the same as what write_eds writes."""
    assert write_eds.main(["--check"]) == 0


def test_the_shipped_files_are_the_five_devices():
    """hil/rigs/eds holds one file per device write_eds knows, and nothing else."""
    assert {p.name for p in SHIPPED} == {make().file_name for make in write_eds.DEVICES}
    assert len(SHIPPED) == 5


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_eds_loads_with_its_device_type_and_identity(path):
    """Each loads with canopen.import_od; 0x1000's low 16 bits are the profile the name says;
    0x1018 gives the placeholder vendor and the product code [DeviceInfo] does."""
    od = canopen.import_od(str(path), 3)
    assert od.device_information.vendor_number == write_eds.VENDOR_ID == 0x00A5C0DE
    device_type = od[0x1000]
    assert device_type.data_type == odt.UNSIGNED32 and not device_type.writable
    assert device_type.default & 0xFFFF == _profile_named(path)
    identity = od[0x1018]
    assert isinstance(identity, odt.ODRecord)
    assert identity[1].default == 0x00A5C0DE
    assert identity[2].default == od.device_information.product_number
    assert {1, 2, 3, 4} <= set(identity.subindices)
    assert 0x1001 in od and 0x1017 in od and od[0x1017].writable


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_default_pdo_cob_ids_follow_the_node_id(path):
    """The PDO COB-IDs are $NODEID-relative: node 7's TPDO1 is 0x187."""
    od = canopen.import_od(str(path), 7)
    assert od[0x1800][1].default == 0x187
    assert od[0x1800][2].default == 1                # synchronous, every SYNC


# ------------------------------------------------------------------ the valve


@pytest.fixture(scope="module")
def valve():
    return _od("arcbf-valve-cia408.eds")


def test_valve_has_the_cia408_objects(valve):
    """Control and status word, device (control) mode, spool setpoint, actual, reference, hold."""
    for index in (0x6040, 0x6041, 0x6042, 0x6043, 0x6300, 0x6301, 0x6311, 0x6314):
        assert index in valve, hex(index)
    assert valve[0x6040].data_type == odt.UNSIGNED16 and valve[0x6040].writable
    assert valve[0x6041].data_type == odt.UNSIGNED16 and not valve[0x6041].writable
    assert valve[0x6300][1].data_type == odt.INTEGER16 and valve[0x6300][1].pdo_mappable
    assert valve[0x6301][1].data_type == odt.INTEGER16 and not valve[0x6301][1].writable
    assert valve[0x6311][1].default == 16384
    assert valve[0x6314].writable


def test_valve_default_pdo_mappings(valve):
    """RPDO1 maps control word + setpoint, TPDO1 status word + spool actual (16 bits each)."""
    assert valve[0x1600][0].default == 2
    assert [valve[0x1600][i].default for i in (1, 2, 3)] == [0x60400010, 0x63000110, 0]
    assert valve[0x1A00][0].default == 2
    assert [valve[0x1A00][i].default for i in (1, 2, 3)] == [0x60410010, 0x63010110, 0]
    assert valve[0x1400][2].default == 255 and valve[0x1400][1].default == 0x201


# ------------------------------------------------------------------ the encoders


@pytest.mark.parametrize("name, position_type", [("arcbf-encoder-cia406.eds", odt.INTEGER32),
                                                 ("arcbf-encoder-cia406-u32.eds", odt.UNSIGNED32)])
def test_encoder_objects(name, position_type):
    """0x6001 resolution, 0x6004 position of the variant's type, 0x6030 sub 1 speed, and the
    emulator's own REAL32 rate and acceleration 0x2000/0x2001, named as emulator-only."""
    od = _od(name, 2)
    assert od[0x6001].data_type == odt.UNSIGNED32 and od[0x6001].default == 0x40000000
    assert od[0x6004].data_type == position_type and od[0x6004].pdo_mappable
    assert od[0x6030][1].data_type == odt.INTEGER16
    for index in (0x2000, 0x2001):
        assert od[index].data_type == odt.REAL32 and od[index].pdo_mappable
        assert "Emulator only" in od[index].name
    assert [od[0x1A00][1].default, od[0x1A01][1].default, od[0x1A01][2].default] == [
        0x60040020, 0x20000020, 0x20010020]


def test_encoder_variants_differ_in_product_code():
    """The two encoders are two products (the rig file's product_code tells them apart)."""
    codes = {_od(n).device_information.product_number
             for n in ("arcbf-encoder-cia406.eds", "arcbf-encoder-cia406-u32.eds")}
    assert codes == {0x406, 0x1406}


# ------------------------------------------------------------------ the transducers


def test_real32_transducer_objects():
    """0x6130 sub 1 REAL32 process value, mapped by TPDO1, and 0x6131 sub 1 its unit."""
    od = _od("arcbf-transducer-cia404-real32.eds")
    assert od[0x6130][1].data_type == odt.REAL32 and od[0x6130][1].pdo_mappable
    assert 0x6131 in od and 1 in od[0x6131]
    assert od[0x1A00][1].default == 0x61300120


def test_int32_transducer_objects():
    """0x9130 sub 1 INTEGER32 process value with 0x6132 sub 1 decimal digits, 0x6131 sub 1 unit."""
    od = _od("arcbf-transducer-cia404-int32.eds")
    assert od[0x9130][1].data_type == odt.INTEGER32 and od[0x9130][1].pdo_mappable
    assert od[0x6132][1].writable and od[0x6132][1].default == 3
    assert 0x6131 in od and 1 in od[0x6131]
    assert 0x6130 not in od
    assert od[0x1A00][1].default == 0x91300120


# ------------------------------------------------------------------ writing and checking


def test_written_files_check_clean_and_an_altered_one_does_not(tmp_path, capsys):
    """--out writes the five files; --check --out finds them clean; altering or removing one
    makes --check return 1 and name it."""
    out = tmp_path / "eds"
    assert write_eds.main(["--out", str(out)]) == 0
    written = sorted(out.glob("*.eds"))
    assert [p.name for p in written] == [p.name for p in SHIPPED]
    assert all(p.read_bytes() == (EDS_DIR / p.name).read_bytes() for p in written)
    assert write_eds.main(["--check", "--out", str(out)]) == 0
    capsys.readouterr()

    victim = out / "arcbf-valve-cia408.eds"
    original = victim.read_bytes()
    victim.write_bytes(original.replace(b"DefaultValue=16384", b"DefaultValue=16383"))
    assert victim.read_bytes() != original
    assert write_eds.main(["--check", "--out", str(out)]) == 1
    assert "arcbf-valve-cia408.eds" in capsys.readouterr().err

    victim.write_bytes(original)
    assert write_eds.main(["--check", "--out", str(out)]) == 0
    (out / "arcbf-encoder-cia406.eds").unlink()
    assert write_eds.main(["--check", "--out", str(out)]) == 1


def test_render_is_reproducible():
    """render() is stable (no dates): two renders of a device are the same text, CRLF lines."""
    for make in write_eds.DEVICES:
        first, second = write_eds.render(make()), write_eds.render(make())
        assert first == second and "\r\n" in first
        first.encode("ascii")
