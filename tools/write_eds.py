"""Write the EDS files of the emulated rig's devices into ``hil/rigs/eds/`` (or check them).

Usage::

    python -m tools.write_eds            # (re)write the shipped files
    python -m tools.write_eds --check    # exit 1 if a shipped file differs from what this writes

The devices are the ones ``plant-emulator --rig`` plays and ``hil/rigs/emulated.toml``
configures: a CiA 408 valve, a CiA 406 encoder (0x6004 INTEGER32, and a variant with an
UNSIGNED32 0x6004, as the encoders on the market differ) and CiA 404 pressure
transducers (0x6130 REAL32 in bar, or 0x9130 INTEGER32 with decimal digits 0x6132). The
vendor ID 0x00A5C0DE is this project's placeholder, not one CiA assigned: no real device
has it. Objects follow the profiles as ``shared/references/rig-devices.md`` records them;
what the profiles leave to the maker (0x2000 and 0x2001 of the encoder) says so in its
name. Every file loads with ``canopen.import_od`` (a test checks it, and that the shipped
files are this tool's output).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

OUT_DIR = Path(__file__).resolve().parents[1] / "hil" / "rigs" / "eds"
VENDOR_ID = 0x00A5C0DE
VENDOR_NAME = "arcbf-hil emulated devices (placeholder vendor ID, not CiA-assigned)"

# CANopen data types (CiA 301)
BOOLEAN, INTEGER8, INTEGER16, INTEGER32, UNSIGNED8, UNSIGNED16, UNSIGNED32, REAL32 = (
    0x1, 0x2, 0x3, 0x4, 0x5, 0x6, 0x7, 0x8)
VISIBLE_STRING = 0x9


@dataclass(frozen=True)
class Var:
    name: str
    data_type: int
    access: str = "ro"
    default: str = "0"
    pdo: bool = False


@dataclass(frozen=True)
class Obj:
    index: int
    name: str
    var: Var | None = None
    subs: Sequence[tuple[int, Var]] = ()
    record: bool = True

    @property
    def is_var(self) -> bool:
        return self.var is not None


@dataclass
class Device:
    file_name: str
    product_name: str
    product_code: int
    description: str
    device_type: int
    objects: list[Obj] = field(default_factory=list)
    rpdos: int = 0
    tpdos: int = 0


def _u8(name: str, default: str, access: str = "ro") -> Var:
    return Var(name, UNSIGNED8, access, default)


def communication_objects(device: Device, heartbeat_ms: int = 0) -> list[Obj]:
    """0x1000, 0x1001, 0x1017, 0x1018 and the PDO parameters (mapped as the profile's defaults)."""
    objs = [
        Obj(0x1000, "Device type", Var("Device type", UNSIGNED32, "ro", f"0x{device.device_type:08X}")),
        Obj(0x1001, "Error register", Var("Error register", UNSIGNED8, "ro", "0")),
        Obj(0x1017, "Producer heartbeat time", Var("Producer heartbeat time", UNSIGNED16, "rw",
                                                   str(heartbeat_ms))),
        Obj(0x1018, "Identity object", subs=(
            (0, _u8("Highest sub-index supported", "4")),
            (1, Var("Vendor-ID", UNSIGNED32, "ro", f"0x{VENDOR_ID:08X}")),
            (2, Var("Product code", UNSIGNED32, "ro", f"0x{device.product_code:08X}")),
            (3, Var("Revision number", UNSIGNED32, "ro", "0x00010000")),
            (4, Var("Serial number", UNSIGNED32, "ro", "0x00000001")),
        )),
    ]
    return objs


def pdo_objects(kind: str, number: int, mapping: Sequence[int]) -> list[Obj]:
    """The communication and mapping parameters of one PDO (``kind`` "rpdo" or "tpdo")."""
    n = number - 1
    if kind == "rpdo":
        comm, mapp, base, ttype = 0x1400 + n, 0x1600 + n, 0x200 + 0x100 * n, "255"
        comm_subs = ((0, _u8("Highest sub-index supported", "2")),
                     (1, Var("COB-ID used by RPDO", UNSIGNED32, "rw", f"$NODEID+0x{base:X}")),
                     (2, _u8("Transmission type", ttype, "rw")))
        label = "RPDO"
    else:
        comm, mapp, base, ttype = 0x1800 + n, 0x1A00 + n, 0x180 + 0x100 * n, "1"
        comm_subs = ((0, _u8("Highest sub-index supported", "5")),
                     (1, Var("COB-ID used by TPDO", UNSIGNED32, "rw", f"$NODEID+0x{base:X}")),
                     (2, _u8("Transmission type", ttype, "rw")),
                     (3, Var("Inhibit time", UNSIGNED16, "rw", "0")),
                     (5, Var("Event timer", UNSIGNED16, "rw", "0")))
        label = "TPDO"
    map_subs = [(0, _u8("Number of mapped objects", str(len(mapping)), "rw"))]
    for i in range(8):
        entry = mapping[i] if i < len(mapping) else 0
        map_subs.append((i + 1, Var(f"Mapped object {i + 1}", UNSIGNED32, "rw", f"0x{entry:08X}")))
    return [Obj(comm, f"{label}{number} communication parameter", subs=comm_subs),
            Obj(mapp, f"{label}{number} mapping parameter", subs=tuple(map_subs))]


def entry(index: int, subindex: int, bits: int) -> int:
    return index << 16 | subindex << 8 | bits


def valve() -> Device:
    d = Device("arcbf-valve-cia408.eds", "Emulated proportional valve (CiA 408)", 0x00000408,
               "CiA 408 proportional valve with on-board electronics, spool position control, "
               "as plant-emulator --rig plays it", device_type=408, rpdos=1, tpdos=1)
    d.objects = [
        *communication_objects(d),
        *pdo_objects("rpdo", 1, [entry(0x6040, 0, 16), entry(0x6300, 1, 16)]),
        *pdo_objects("tpdo", 1, [entry(0x6041, 0, 16), entry(0x6301, 1, 16)]),
        Obj(0x6040, "Control word", Var("Control word", UNSIGNED16, "rw", "0", pdo=True)),
        Obj(0x6041, "Status word", Var("Status word", UNSIGNED16, "ro", "0", pdo=True)),
        Obj(0x6042, "Device mode", Var("Device mode", INTEGER8, "rw", "1")),
        Obj(0x6043, "Device control mode", Var("Device control mode", INTEGER8, "rw", "2")),
        Obj(0x6300, "Spool position setpoint", subs=(
            (0, _u8("Highest sub-index supported", "1")),
            (1, Var("Spool position setpoint value", INTEGER16, "rw", "0", pdo=True)))),
        Obj(0x6301, "Spool position actual value", subs=(
            (0, _u8("Highest sub-index supported", "1")),
            (1, Var("Spool position actual value", INTEGER16, "ro", "0", pdo=True)))),
        Obj(0x6311, "Spool position reference value", subs=(
            (0, _u8("Highest sub-index supported", "1")),
            (1, Var("Spool position reference value", INTEGER16, "ro", "16384")))),
        Obj(0x6314, "Spool position hold setpoint", Var("Spool position hold setpoint", INTEGER16, "rw", "0")),
    ]
    return d


def encoder(position_type: int, file_name: str, product_code: int) -> Device:
    kind = "INTEGER32" if position_type == INTEGER32 else "UNSIGNED32"
    d = Device(file_name, f"Emulated absolute encoder (CiA 406, position {kind})", product_code,
               f"CiA 406 multi-turn absolute encoder, position value 0x6004 {kind}. 0x2000 and "
               "0x2001 are manufacturer objects of the emulator only (no CiA 406 encoder gives "
               "rate and acceleration): only the paper's ideal sensor set maps them",
               device_type=406, tpdos=2)
    d.objects = [
        *communication_objects(d),
        *pdo_objects("tpdo", 1, [entry(0x6004, 0, 32)]),
        *pdo_objects("tpdo", 2, [entry(0x2000, 0, 32), entry(0x2001, 0, 32)]),
        Obj(0x2000, "Emulator only: angular rate", Var("Emulator only: angular rate rad/s", REAL32, "ro",
                                                        "0", pdo=True)),
        Obj(0x2001, "Emulator only: angular acceleration",
            Var("Emulator only: angular acceleration rad/s2", REAL32, "ro", "0", pdo=True)),
        Obj(0x6000, "Operating parameters", Var("Operating parameters", UNSIGNED16, "rw", "0")),
        Obj(0x6001, "Measuring units per revolution",
            Var("Measuring units per revolution", UNSIGNED32, "rw", "0x40000000")),
        Obj(0x6002, "Total measuring range in measuring units",
            Var("Total measuring range in measuring units", UNSIGNED32, "rw", "0x00000000")),
        Obj(0x6004, "Position value", Var("Position value", position_type, "ro", "0", pdo=True)),
        Obj(0x6030, "Speed value", subs=(
            (0, _u8("Highest sub-index supported", "1")),
            (1, Var("Speed value channel 1", INTEGER16, "ro", "0", pdo=True)))),
    ]
    return d


def transducer(variant: str) -> Device:
    if variant == "real32":
        d = Device("arcbf-transducer-cia404-real32.eds", "Emulated pressure transducer (CiA 404, REAL32)",
                   0x00000404, "CiA 404 pressure transducer, process value 0x6130 sub 1 REAL32 in bar",
                   device_type=404, tpdos=1)
        d.objects = [
            *communication_objects(d),
            *pdo_objects("tpdo", 1, [entry(0x6130, 1, 32)]),
            Obj(0x6130, "AI input PV", subs=(
                (0, _u8("Highest sub-index supported", "1")),
                (1, Var("AI input PV 1", REAL32, "ro", "0", pdo=True)))),
            Obj(0x6131, "AI physical unit PV", subs=(
                (0, _u8("Highest sub-index supported", "1")),
                (1, Var("AI physical unit PV 1 (informational)", UNSIGNED32, "rw", "0")))),
        ]
        return d
    d = Device("arcbf-transducer-cia404-int32.eds", "Emulated pressure transducer (CiA 404, INTEGER32)",
               0x00001404, "CiA 404 pressure transducer, process value 0x9130 sub 1 INTEGER32 in bar "
               "with 0x6132 decimal digits", device_type=404, tpdos=1)
    d.objects = [
        *communication_objects(d),
        *pdo_objects("tpdo", 1, [entry(0x9130, 1, 32)]),
        Obj(0x6131, "AI physical unit PV", subs=(
            (0, _u8("Highest sub-index supported", "1")),
            (1, Var("AI physical unit PV 1 (informational)", UNSIGNED32, "rw", "0")))),
        Obj(0x6132, "AI decimal digits PV", subs=(
            (0, _u8("Highest sub-index supported", "1")),
            (1, _u8("AI decimal digits PV 1", "3", "rw")))),
        Obj(0x9130, "AI input PV integer", subs=(
            (0, _u8("Highest sub-index supported", "1")),
            (1, Var("AI input PV 1 integer", INTEGER32, "ro", "0", pdo=True)))),
    ]
    return d


DEVICES = (valve, lambda: encoder(INTEGER32, "arcbf-encoder-cia406.eds", 0x00000406),
           lambda: encoder(UNSIGNED32, "arcbf-encoder-cia406-u32.eds", 0x00001406),
           lambda: transducer("real32"), lambda: transducer("int32"))


def _var_lines(section: str, var: Var) -> list[str]:
    return [f"[{section}]", f"ParameterName={var.name}", "ObjectType=0x7", f"DataType=0x{var.data_type:04X}",
            f"AccessType={var.access}", f"DefaultValue={var.default}", f"PDOMapping={int(var.pdo)}", ""]


def render(device: Device) -> str:
    """The EDS text of one device (stable: no dates, so the output is reproducible)."""
    lines = [
        "[FileInfo]", f"FileName={device.file_name}", "FileVersion=1", "FileRevision=0", "EDSVersion=4.0",
        f"Description={device.description}", "CreatedBy=tools/write_eds.py (arcbf-hil)", "",
        "[DeviceInfo]", f"VendorName={VENDOR_NAME}", f"VendorNumber=0x{VENDOR_ID:08X}",
        f"ProductName={device.product_name}", f"ProductNumber=0x{device.product_code:08X}",
        "RevisionNumber=0x00010000", "OrderCode=",
        *(f"BaudRate_{b}=1" for b in (125, 250, 500, 1000)),
        "SimpleBootUpMaster=0", "SimpleBootUpSlave=1", "Granularity=8", "DynamicChannelsSupported=0",
        "GroupMessaging=0", f"NrOfRXPDO={device.rpdos}", f"NrOfTXPDO={device.tpdos}", "LSS_Supported=0", "",
        "[DummyUsage]", *(f"Dummy000{i}=0" for i in range(1, 8)), "",
    ]
    mandatory = [o for o in device.objects if o.index in (0x1000, 0x1001, 0x1018)]
    manufacturer = [o for o in device.objects if 0x2000 <= o.index < 0x6000]
    optional = [o for o in device.objects if o not in mandatory and o not in manufacturer]
    for title, objs in (("MandatoryObjects", mandatory), ("OptionalObjects", optional),
                        ("ManufacturerObjects", manufacturer)):
        lines += [f"[{title}]", f"SupportedObjects={len(objs)}",
                  *(f"{i}=0x{o.index:04X}" for i, o in enumerate(objs, 1)), ""]
    for obj in sorted(device.objects, key=lambda o: o.index):
        section = f"{obj.index:04X}"
        if obj.is_var:
            lines += _var_lines(section, obj.var)
            continue
        lines += [f"[{section}]", f"ParameterName={obj.name}", "ObjectType=0x9", f"SubNumber={len(obj.subs)}", ""]
        for sub, var in obj.subs:
            lines += _var_lines(f"{section}sub{sub:X}", var)
    return "\r\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare instead of writing; exit 1 on a difference")
    parser.add_argument("--out", type=Path, default=OUT_DIR)
    args = parser.parse_args(argv)
    differ = []
    if not args.check:
        args.out.mkdir(parents=True, exist_ok=True)
    for make in DEVICES:
        device = make()
        text = render(device)
        path = args.out / device.file_name
        if args.check:
            if not path.is_file() or path.read_bytes() != text.encode("ascii"):
                differ.append(path)
        else:
            path.write_bytes(text.encode("ascii"))
            print(f"wrote {path}")
    for path in differ:
        print(f"differs from tools/write_eds.py's output: {path}", file=sys.stderr)
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
