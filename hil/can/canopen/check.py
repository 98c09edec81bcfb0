"""``hil rig check``: bring a rig up as far as is safe and say what is wrong, one line each.

:func:`check_rig` does the master's bring-up (:mod:`.master`) without the two steps that
move anything: no NMT start, the valve not enabled. It reports, node by node, whether it
answered its boot-up, its device type and identity against the rig file, its PDO mappings
as the node holds them after they were written (a refused write with its SDO abort code
and meaning), one sample of each process value read by SDO and scaled to SI units, its
heartbeat period measured on the bus against the one configured, and for the encoder
whether the rig file's scale agrees with its units per revolution (0x6001). Every
problem is one line in :attr:`RigCheck.problems`; the rig is left PRE-OPERATIONAL.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from controller.errors import ArcHilError
from hil.can.canopen.master import RigMaster
from hil.can.canopen.profiles import valve_state
from hil.can.canopen.rig import RigFile

#: How long the heartbeats are listened to for their periods [s].
HEARTBEAT_WINDOW_S = 1.0


@dataclass
class RigCheck:
    """What :func:`check_rig` found: report lines and problems (one line each)."""

    lines: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    samples: dict[str, float] = field(default_factory=dict)
    """channel -> its value in SI units (rad, Pa, m)."""
    heartbeat_periods_s: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems


def check_rig(bus: can.BusABC, rig: RigFile, *, log=None, emit: Callable[[str], None] = lambda s: None,
              heartbeat_window_s: float = HEARTBEAT_WINDOW_S) -> RigCheck:
    """Check ``rig`` on ``bus`` (see the module docstring)."""
    result = RigCheck()

    def say(line: str) -> None:
        result.lines.append(line)
        emit(line)

    def problem(line: str) -> None:
        result.problems.append(line)
        say(f"PROBLEM {line}")

    master = RigMaster(bus, rig, log=log, emit=say)
    configured = []
    master.start_service()
    try:
        try:
            master.boot()
        except ArcHilError as exc:
            for line in str(exc).split("; "):
                problem(line)
        for n in master.present:
            say(f"{n.label}: booted")
        for config in master.present:
            try:
                master.check_identity(config)
                ident = master.result.identities[config.name]
                say(f"{config.label}: device type {ident['device_type']:#010x} (CiA {config.profile}), "
                    f"vendor {ident['vendor_id']:#010x}, product {ident['product_code']:#010x}: as the rig file says")
            except ArcHilError as exc:
                problem(str(exc))
                continue
            try:
                master.configure(config)
                for pdo in master.result.pdos.get(config.name, []):
                    say(f"{config.label}: {pdo['pdo']} mapping {', '.join(pdo['mapping'])}, "
                        f"transmission type {pdo['transmission_type']}, "
                        f"{'enabled' if pdo['enabled'] else 'disabled'} (read back)")
            except ArcHilError as exc:
                problem(str(exc))
                continue
            configured.append(config)
            _sample(master, config, result, say, problem)
        _heartbeats(master, configured, result, say, problem, heartbeat_window_s)
    finally:
        master.stop_service()
    say(f"rig {rig.name}: " + ("OK" if result.ok else f"{len(result.problems)} problem(s)"))
    return result


def _sample(master: RigMaster, config, result: RigCheck, say, problem) -> None:
    """One SDO read of each mapped process value, in SI units; the encoder's scale vs 0x6001."""
    for pdo in config.tpdos:
        for m in pdo.mapping:
            if m.channel is None:
                continue
            try:
                raw = master.read(config, m.index, m.subindex, m.channel)
            except ArcHilError as exc:
                problem(str(exc))
                continue
            if m.channel == "status_word":
                say(f"{config.label}: status word {raw:#06x} ({valve_state(raw)})")
                continue
            si = m.to_si(raw)
            result.samples[m.channel] = si
            say(f"{config.label}: {m.channel} = {si:.6g} {_unit(m.channel)} (raw {raw!r} at "
                f"{m.index:#06x} sub {m.subindex})")
            if not math.isfinite(si):
                problem(f"{config.label}: {m.channel} reads {raw!r}, not a finite value")
    if config.role == "encoder":
        q = config.pdo("q")
        try:
            upr = master.read(config, 0x6001, 0, "measuring units per revolution")
        except ArcHilError as exc:
            problem(str(exc))
            return
        if q is not None and upr:
            expected = 2.0 * math.pi / upr
            scale = q[1].scale
            say(f"{config.label}: {upr} units per revolution: {expected:.6g} rad per count")
            if not math.isclose(scale, expected, rel_tol=1e-6):
                problem(f"{config.label}: the rig file scales q by {scale:.9g} rad per count, but 0x6001 = "
                        f"{upr} units per revolution means {expected:.9g}")


def _heartbeats(master: RigMaster, nodes, result: RigCheck, say, problem, window_s: float) -> None:
    """Listen ``window_s`` to the heartbeat of each configured node and compare its period
    with the producer time written to 0x1017."""
    times: dict[int, list[float]] = {n.node_id: [] for n in nodes}

    def on_heartbeat(can_id: int, data: bytes, timestamp: float) -> None:
        if can_id - 0x700 in times:
            times[can_id - 0x700].append(time.monotonic())

    if not nodes:
        return
    for n in nodes:
        master.network.subscribe(0x700 + n.node_id, on_heartbeat)
    time.sleep(window_s)
    for n in nodes:
        master.network.unsubscribe(0x700 + n.node_id, on_heartbeat)
        t = times[n.node_id]
        if len(t) < 2:
            problem(f"{n.label}: {len(t)} heartbeat(s) in {window_s:g} s, producer time "
                    f"{n.heartbeat_period_s:g} s configured")
            continue
        period = statistics.median(b - a for a, b in zip(t, t[1:]))
        result.heartbeat_periods_s[n.name] = period
        say(f"{n.label}: heartbeat every {period * 1e3:.1f} ms (configured {n.heartbeat_period_s * 1e3:g} ms, "
            f"consumer time {n.heartbeat_timeout_s * 1e3:g} ms)")
        if period > n.heartbeat_timeout_s:
            problem(f"{n.label}: heartbeat every {period * 1e3:.1f} ms, longer than its consumer time "
                    f"{n.heartbeat_timeout_s * 1e3:g} ms: a run would fault")


def _unit(channel: str) -> str:
    return {"q": "rad", "dq": "rad/s", "ddq": "rad/s^2", "p1": "Pa", "p2": "Pa", "ps": "Pa", "x_v": "m"}.get(channel, "")
