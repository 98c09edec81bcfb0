"""Worst-case CAN bus load of a rig's CANopen frame set (``hil busload --rig FILE``).

Per control period: one SYNC (0 bytes), every transmit PDO the scenario's sensor set needs
(the valve's status PDO always), and the valve's receive PDO. At their own rate: each
node's heartbeat (1 byte every ``heartbeat_period_s``) and the master's. Frame times are
:mod:`hil.can.frame_timing`'s (every stuff bit counted); the table and its verdict are
the native protocol's (:func:`hil.can.native.busload.format_table`).
"""

from __future__ import annotations

from collections.abc import Iterable

from controller.errors import ConfigError
from hil.can.canopen.links import SYNC_COB_ID, enabled_tpdos
from hil.can.canopen.rig import RigFile
from hil.can.frame_timing import (
    BusConfig,
    classic_frame_bits,
    fd_frame_bits,
    format_bitrate,
    frame_time_s,
)
from hil.can.native.busload import (
    DEFAULT_LOAD_LIMIT,
    BusLoadTable,
    FrameLoad,
    format_table,
)


def frame_set(rig: RigFile, channels: Iterable[str], control_rate_hz: float) -> list[tuple[str, int, int, float]]:
    """(name, COB-ID, payload bytes, frames per second) of what the rig puts on the bus.

    Raises:
        ConfigError: a non-positive rate.
    """
    if not control_rate_hz > 0:
        raise ConfigError(f"control rate must be > 0 Hz, got {control_rate_hz}")
    rows = [("SYNC", SYNC_COB_ID, 0, float(control_rate_hz))]
    for node, pdo in enabled_tpdos(rig, channels):
        rows.append((f"{node.name} {pdo.label.split(' ')[0]}", pdo.cob_id, pdo.codec.size, float(control_rate_hz)))
    valve = rig.valve
    for pdo in valve.rpdos:
        rows.append((f"{valve.name} {pdo.label.split(' ')[0]}", pdo.cob_id, pdo.codec.size, float(control_rate_hz)))
    for node in rig.nodes:
        rows.append((f"{node.name} heartbeat", 0x700 + node.node_id, 1, 1.0 / node.heartbeat_period_s))
    rows.append(("master heartbeat", 0x700 + rig.master.node_id, 1, 1.0 / rig.master.heartbeat_period_s))
    return rows


def bus_load(rows: list[tuple[str, int, int, float]], bus: BusConfig) -> BusLoadTable:
    out = []
    for name, cob_id, size, rate in rows:
        if bus.fd:
            fd = fd_frame_bits(size, extended_id=bus.extended_id)
            nominal, data, payload = fd.nominal_bits, fd.data_bits, fd.payload_bytes
        else:
            nominal, data, payload = classic_frame_bits(size, extended_id=bus.extended_id), 0, size
        t = frame_time_s(size, bus)
        out.append(FrameLoad(name=name, frame_id=cob_id, payload_bytes=payload, worst_case_bits=nominal + data,
                             nominal_bits=nominal, data_bits=data, frame_time_s=t, rate_hz=rate, load=rate * t))
    return BusLoadTable(bus=bus, rows=tuple(out))


def report(rig: RigFile, channels: Iterable[str], control_rate_hz: float, bus: BusConfig, *,
           limit: float = DEFAULT_LOAD_LIMIT) -> tuple[str, bool]:
    """What ``hil busload --rig`` prints, and whether the frame set fits in ``limit``: the
    table, the highest control rate that fits and the classic bit rate the rate needs."""
    if not 0 < limit <= 1:
        raise ConfigError(f"the load limit must lie in (0, 1], got {limit!r}")
    channels = tuple(channels)
    rows = frame_set(rig, channels, control_rate_hz)
    table = bus_load(rows, bus)
    per_period = bus_load([r for r in rows if r[3] == control_rate_hz], bus).total_load / control_rate_hz
    fixed = table.total_load - per_period * control_rate_hz
    max_rate = max(0.0, (limit - fixed) / per_period)
    classic_bits = sum(rate * classic_frame_bits(size) for _n, _i, size, rate in rows)
    need = classic_bits / limit
    classic = f"classic CAN >= {format_bitrate(need)}" + (
        " (above the 1 Mbit/s classic CAN allows)" if need > 1_000_000 else "")
    lines = [
        f"Frame set: CANopen rig {rig.name}, control rate {control_rate_hz:g} Hz (one SYNC per period), "
        f"sensor channels {', '.join(channels)}",
        format_table(table, limit=limit),
        f"highest control rate within {limit * 100:g} %: {max_rate:.0f} Hz on {bus.describe()}",
        f"{control_rate_hz:g} Hz within {limit * 100:g} % needs {classic}",
    ]
    return "\n".join(lines), table.total_load <= limit
