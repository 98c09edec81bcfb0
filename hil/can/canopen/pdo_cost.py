"""What a period's PDOs cost to decode and encode: this toolkit's one-step codec against
python-canopen's per-variable path (``hil bench-hil --rig`` prints both).

Per control period the controller decodes every enabled transmit PDO into SI values and
encodes the valve's receive PDO. python-canopen's way is the ``PdoMap``: ``on_message``
stores the frame, then each ``PdoVariable.raw`` decodes its own bytes; for the command,
each ``PdoVariable.raw = value`` packs its own bytes into the map's data.
:class:`~hil.can.canopen.codec.PdoCodec` does each frame in one ``struct`` call. Both are
timed on the same frames in one process, so the ratio is the figure (absolute times on a
shared machine are noisy).
"""

from __future__ import annotations

import time
from collections.abc import Iterable

import canopen

from hil.can.canopen.links import enabled_tpdos
from hil.can.canopen.rig import RigFile


def _period_frames(rig: RigFile, channels: Iterable[str]):
    tpdos = enabled_tpdos(rig, channels)
    frames = []
    for node, pdo in tpdos:
        raw = []
        for v in pdo.codec.variables:
            raw.append(1.5 if not v.integer else 3)
        frames.append((node, pdo, pdo.codec.encode(raw)))
    valve = rig.valve
    rpdo = next(p for p in valve.rpdos if "u_v" in p.channels)
    return frames, valve, rpdo


def measure(rig: RigFile, channels: Iterable[str], periods: int = 2000) -> dict[str, float]:
    """Mean cost per period [s] of decoding the period's TPDOs to SI and encoding the valve's
    RPDO, by :class:`PdoCodec` and by python-canopen's ``PdoMap``; and their ratio."""
    channels = tuple(channels)
    frames, valve, rpdo = _period_frames(rig, channels)
    # ---- python-canopen: a RemoteNode's maps, configured as the rig file says (no bus)
    maps = []
    for node, pdo, data in frames:
        remote = canopen.RemoteNode(node.node_id, node.od)
        pdo_map = remote.tpdo[pdo.number]
        pdo_map.clear()
        for m in pdo.mapping:
            pdo_map.add_variable(m.index, m.subindex)
        pdo_map.cob_id = pdo.cob_id
        maps.append((pdo_map, [(var, m.scale, m.offset) for var, m in zip(pdo_map.map, pdo.mapping)], data))
    remote_valve = canopen.RemoteNode(valve.node_id, valve.od)
    out_map = remote_valve.rpdo[rpdo.number]
    out_map.clear()
    for m in rpdo.mapping:
        out_map.add_variable(m.index, m.subindex)
    out_vars = list(out_map.map)

    def canopen_period() -> bytes:
        for pdo_map, slots, data in maps:
            pdo_map.on_message(pdo_map.cob_id, data, 0.0)
            for var, scale, offset in slots:
                (var.raw - offset) * scale
        out_vars[0].raw = 0x0007
        out_vars[1].raw = 1234
        return bytes(out_map.data)

    codecs = [(pdo.codec, [(m.scale, m.offset) for m in pdo.mapping], data) for _n, pdo, data in frames]
    out_codec = rpdo.codec

    def codec_period() -> bytes:
        for codec, slots, data in codecs:
            for (scale, offset), r in zip(slots, codec.decode(data)):
                (r - offset) * scale
        return out_codec.encode((0x0007, 1234))

    assert canopen_period() == codec_period()            # the same frame either way
    result = {}
    for name, fn in (("canopen", canopen_period), ("codec", codec_period)):
        fn()
        start = time.perf_counter()
        for _ in range(periods):
            fn()
        result[f"{name}_per_period_s"] = (time.perf_counter() - start) / periods
    result["ratio"] = result["canopen_per_period_s"] / result["codec_per_period_s"]
    result["tpdos_per_period"] = len(frames)
    return result
