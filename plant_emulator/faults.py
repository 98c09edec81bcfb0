"""Faults on purpose: a schedule of faults (TOML) and the injector the emulator consults.

A schedule is a list of faults, each a start time, a duration, a kind and its parameters::

    [[fault]]
    start_s = 0.5            # plant time the fault begins [s]
    duration_s = 0.2         # how long it lasts [s]; omitted: to the end of the run
    kind = "dropout"         # one of KINDS
    channel = "q"            # the kind's parameters (see KINDS)

Loaded by :func:`load_fault_schedule` into frozen dataclasses; every problem is a
:class:`FaultScheduleError` naming the file, the entry and the key. The same schedule
drives the emulator node (``plant-emulator --faults FILE``), ``hil demo --faults FILE``
and the matrix of ``hil faults``.

:class:`FaultInjector` answers the emulator's questions at plant time ``t``: what a
measured value becomes (frozen, bias, drift, spike, out of range; and a rig's commissioning
mistakes, which stay well-formed, fresh and in range: two channels swapped, a wrong scale, a
latency, a reversed direction), whether a frame goes out
and how (dropped, bad CRC, repeated or skipped alive counter), whether the node is silent
(bus off, process killed), how long a sample set is delayed, which extra frames go out
(babbling, error frames), what the valve does (reports a fault, a stuck spool) and what the
truth plant is (the supply pressure, a leak growing, a load change). Pure logic: no bus, no clock of its own; the random draws (jitter) come
from a seeded generator.
"""

from __future__ import annotations

import math
import random
import tomllib
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller.errors import ConfigError

#: The measured channels a value fault may act on ("all": every one, for dropout).
CHANNELS = ("q", "dq", "ddq", "p1", "p2", "ps")

#: kind -> (required parameters, optional parameters with defaults). Values are SI.
KINDS: Mapping[str, tuple[tuple[str, ...], Mapping[str, Any]]] = {
    # sensor values
    "dropout": (("channel",), {}),                        # frames carrying the channel not sent ("all": none)
    "frozen": (("channel",), {}),                         # frames keep coming, the value stuck
    "bias": (("channel", "value"), {}),                   # value + bias
    "drift": (("channel", "rate"), {}),                   # value + rate * (t - start)
    "spike": (("channel", "value"), {}),                  # value + spike (one sample unless duration_s)
    "out_of_range": (("channel", "value"), {}),           # the value replaced by an impossible one
    # a rig's commissioning mistakes: well-formed, fresh, in range (issue 20)
    "swapped": (("channel", "other"), {}),                # two channels exchanged (a cable on the wrong port)
    "scale": (("channel", "factor"), {}),                 # moves factor x as far from its start (a wrong scale)
    "latency": (("channel", "latency_s"), {}),            # the value latency_s of plant time late (a buffering gateway)
    "inverted": (("channel",), {}),                       # the direction reversed about the value at the start
    # frames
    # (count: that many frames, then the fault is spent; 0: every frame while it is active.
    #  A lockstep emulator re-sends a waiting sample set while plant time stands still, so a
    #  single bad frame is count = 1, not a short duration.)
    "bad_crc": ((), {"message": "ArmEncoder", "count": 0}),           # frames with a corrupt CRC
    "repeated_counter": ((), {"message": "ArmEncoder", "count": 0}),  # alive counter not advanced
    "skipped_counter": ((), {"message": "ArmEncoder", "count": 0}),   # alive counter advanced twice
    "delay": (("delay_s",), {}),                          # every sample set sent delay_s late (wall)
    "jitter": (("max_s",), {"seed": 0}),                  # each sample set late by U(0, max_s) (wall)
    "error_frames": ((), {"per_period": 1}),              # CAN error frames besides the traffic
    "bus_off": ((), {}),                                  # the node sends nothing (after one error frame)
    "babbling": ((), {"can_id": 0x001, "per_period": 20}),  # a node flooding a high-priority ID
    # the node, the valve, the plant
    "emulator_killed": ((), {}),                          # silent to the end: frames and heartbeats stop
    "valve_fault": ((), {"fault_code": "overpressure"}),  # the valve reports a latched fault
    "stuck_spool": ((), {}),                              # the spool stays where it is
    "supply_loss": ((), {"pressure_pa": 2.0e6}),          # the supply collapses to pressure_pa
    "leak": (("rate",), {}),                              # the leakage C_t grows by rate (m^3/(s Pa) per s)
    "load_change": (("factor",), {}),                     # the arm's mass times factor (a payload; a disturbance)
    # CANopen devices (plant-emulator --rig): the node by its rig-file name
    "heartbeat_loss": (("node",), {}),                    # the node's heartbeat stops (it still works)
    "emcy": (("node",), {"code": 0x5000}),                # the node sends an EMCY once
    "nmt_preop": (("node",), {}),                         # the node drops to PRE-OPERATIONAL
}
#: The kinds only the CANopen emulator plays.
CANOPEN_KINDS = ("heartbeat_loss", "emcy", "nmt_preop")
#: The kinds that act on measured values (:meth:`FaultInjector.measurement`).
VALUE_KINDS = ("frozen", "bias", "drift", "spike", "out_of_range", "swapped", "scale", "latency", "inverted")
#: The kinds that change the truth plant (:meth:`FaultInjector.plant_changes`).
PLANT_KINDS = ("supply_loss", "leak", "load_change")
#: Frame kinds and the messages they may name (the native protocol's sensor frames).
FRAME_KINDS = ("bad_crc", "repeated_counter", "skipped_counter")


class FaultScheduleError(ConfigError):
    """A fault schedule that cannot be used (the message names the file, entry and key)."""


@dataclass(frozen=True)
class Fault:
    """One scheduled fault (see the module docstring)."""

    kind: str
    start_s: float
    duration_s: float = math.inf
    params: Mapping[str, Any] = field(default_factory=dict)

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t_s: float) -> bool:
        """Active at plant time ``t_s`` (a spike without a duration: the first sample at or
        after its start only, which :class:`FaultInjector` tracks)."""
        return self.start_s <= t_s < self.end_s

    def __getitem__(self, key: str) -> Any:
        return self.params[key]


@dataclass(frozen=True)
class FaultSchedule:
    """The faults of a run, in start order."""

    faults: tuple[Fault, ...] = ()
    source: str = "<none>"

    def __bool__(self) -> bool:
        return bool(self.faults)

    @property
    def first_start_s(self) -> float:
        return min((f.start_s for f in self.faults), default=math.inf)


def fault(kind: str, start_s: float, duration_s: float = math.inf, **params: Any) -> Fault:
    """One checked fault (what a schedule's entry becomes).

    Raises:
        FaultScheduleError: an unknown kind, parameter or channel, a bad time.
    """
    return _fault({"kind": kind, "start_s": start_s, "duration_s": duration_s, **params}, "fault()")


def schedule(*faults: Fault, source: str = "<code>") -> FaultSchedule:
    return FaultSchedule(tuple(sorted(faults, key=lambda f: f.start_s)), source)


def load_fault_schedule(path: str | Path) -> FaultSchedule:
    """Load and check a fault schedule (TOML, ``[[fault]]`` entries).

    Raises:
        FaultScheduleError: unreadable, unknown keys or kinds, missing parameters, bad values.
    """
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise FaultScheduleError(f"fault schedule {path} not found") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise FaultScheduleError(f"fault schedule {path}: {exc}") from exc
    unknown = sorted(set(data) - {"fault"})
    if unknown:
        raise FaultScheduleError(f"{path}: unknown key(s) {unknown}; a schedule has [[fault]] entries")
    entries = data.get("fault", [])
    if not isinstance(entries, list) or not all(isinstance(e, Mapping) for e in entries):
        raise FaultScheduleError(f"{path}: [[fault]] must be a list of tables")
    faults = [_fault(e, f"{path} [[fault]] #{i + 1}") for i, e in enumerate(entries)]
    return schedule(*faults, source=str(path))


def _number(value: Any, where: str, *, positive: bool = False, allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FaultScheduleError(f"{where}: must be a number, got {value!r}")
    v = float(value)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise FaultScheduleError(f"{where}: must be finite, got {value!r}")
    if positive and not v > 0:
        raise FaultScheduleError(f"{where}: must be > 0, got {value!r}")
    return v


def _fault(raw: Mapping[str, Any], where: str) -> Fault:
    kind = raw.get("kind")
    if kind not in KINDS:
        raise FaultScheduleError(f"{where} kind: must be one of {sorted(KINDS)}, got {kind!r}")
    where = f"{where} ({kind})"
    required, optional = KINDS[kind]
    allowed = {"kind", "start_s", "duration_s", *required, *optional}
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise FaultScheduleError(f"{where}: unknown key(s) {unknown}; {kind} takes {sorted(allowed - {'kind'})}")
    if "start_s" not in raw:
        raise FaultScheduleError(f"{where}: start_s missing")
    start = _number(raw["start_s"], f"{where} start_s")
    if start < 0:
        raise FaultScheduleError(f"{where} start_s: must be >= 0, got {start!r}")
    duration = _number(raw.get("duration_s", math.inf), f"{where} duration_s", positive=True, allow_inf=True)
    params = dict(optional)
    for key in required:
        if key not in raw:
            raise FaultScheduleError(f"{where}: {key} missing")
    for key in (*required, *optional):
        if key in raw:
            params[key] = raw[key]
    for key in ("channel", "other"):
        if key in params:
            allowed_channels = (*CHANNELS, "all") if kind == "dropout" else CHANNELS
            if params[key] not in allowed_channels:
                raise FaultScheduleError(f"{where} {key}: must be one of {list(allowed_channels)}, "
                                         f"got {params[key]!r}")
    if kind == "swapped" and params["channel"] == params["other"]:
        raise FaultScheduleError(f"{where}: channel and other must differ, both {params['channel']!r}")
    for key in ("value", "rate"):
        if key in params:
            params[key] = _number(params[key], f"{where} {key}")
    if kind == "leak" and params["rate"] < 0:
        raise FaultScheduleError(f"{where} rate: a leak grows, must be >= 0, got {params['rate']!r}")
    if "factor" in params:
        params["factor"] = _number(params["factor"], f"{where} factor")
        if params["factor"] == 0 or (kind == "load_change" and params["factor"] < 0):
            raise FaultScheduleError(f"{where} factor: must be nonzero (a mass: > 0), got {params['factor']!r}")
    for key in ("delay_s", "max_s", "pressure_pa", "latency_s"):
        if key in params:
            params[key] = _number(params[key], f"{where} {key}", positive=True)
    for key in ("per_period", "seed", "count"):
        if key in params:
            value = params[key]
            if isinstance(value, bool) or not isinstance(value, int) or value < 0 or (
                    key == "per_period" and value == 0):
                raise FaultScheduleError(f"{where} {key}: must be a whole number >= 0 (per_period > 0), "
                                         f"got {value!r}")
    if "can_id" in params:
        cid = params["can_id"]
        if isinstance(cid, bool) or not isinstance(cid, int) or not 0 <= cid <= 0x7FF:
            raise FaultScheduleError(f"{where} can_id: must be an 11-bit identifier, got {cid!r}")
    if "node" in params and not isinstance(params["node"], str):
        raise FaultScheduleError(f"{where} node: must be a rig file's node name, got {params['node']!r}")
    if "code" in params:
        code = params["code"]
        if isinstance(code, bool) or not isinstance(code, int) or not 0 < code <= 0xFFFF:
            raise FaultScheduleError(f"{where} code: must be an EMCY error code 0x0001..0xFFFF, got {code!r}")
    if "message" in params and not isinstance(params["message"], str):
        raise FaultScheduleError(f"{where} message: must be a message name, got {params['message']!r}")
    if "fault_code" in params and not isinstance(params["fault_code"], str):
        raise FaultScheduleError(f"{where} fault_code: must be a DBC fault label, got {params['fault_code']!r}")
    return Fault(kind=kind, start_s=start, duration_s=duration, params=params)


class FaultInjector:
    """What the schedule does at plant time ``t`` (see the module docstring).

    Args:
        faults: the schedule (an empty one injects nothing).
        message_channels: message name -> the channels its frame carries (which frames a
            dropout of a channel drops).
    """

    def __init__(self, faults: FaultSchedule | Iterable[Fault] = (),
                 message_channels: Mapping[str, Iterable[str]] | None = None) -> None:
        self.faults = tuple(faults.faults if isinstance(faults, FaultSchedule) else faults)
        self.message_channels = {k: tuple(v) for k, v in (message_channels or {}).items()}
        self._frozen: dict[int, float] = {}
        self._history: dict[int, deque[tuple[float, float]]] = {}
        self._nominal: tuple[float, float, float] | None = None
        self._plant_kinds = any(f.kind in ("leak", "load_change") for f in self.faults)
        self._spiked: set[int] = set()
        self._frames_hit: dict[int, int] = {}
        self._bus_off_announced: set[int] = set()
        self._rngs = {i: random.Random(f.params.get("seed", 0)) for i, f in enumerate(self.faults)}
        self.counts: dict[str, int] = {}
        self.started: dict[int, float] = {}
        """Index of each fault that has acted -> the plant time it first did."""

    def __bool__(self) -> bool:
        return bool(self.faults)

    def _active(self, t: float, *kinds: str):
        for i, f in enumerate(self.faults):
            if f.kind in kinds and f.active(t):
                yield i, f

    def _count(self, i: int, f: Fault, t: float, n: int = 1) -> None:
        self.counts[f.kind] = self.counts.get(f.kind, 0) + n
        self.started.setdefault(i, t)

    # ------------------------------------------------------------------ values

    def measurement(self, t: float, values: dict[str, float]) -> None:
        """Apply the value faults active at ``t`` to ``values`` (channel -> SI), in place, in
        the schedule's order. A latency fault keeps its channel's values from before its start
        (what the gateway had buffered), as taken here, before any other fault."""
        for i, f in enumerate(self.faults):
            if f.kind == "latency" and f["channel"] in values and t < f.end_s:
                self._remember(i, f, t, values[f["channel"]])
        for i, f in self._active(t, *VALUE_KINDS):
            ch = f["channel"]
            if ch not in values:
                continue
            kind = f.kind
            if kind == "swapped":
                other = f["other"]
                if other not in values:
                    continue
                values[ch], values[other] = values[other], values[ch]
            elif kind == "scale":
                v0 = self._frozen.setdefault(i, values[ch])
                values[ch] = v0 + f["factor"] * (values[ch] - v0)
            elif kind == "latency":
                values[ch] = self._late_value(i, t - f["latency_s"] + 1e-9)   # a grid's rounding
            elif kind == "inverted":
                values[ch] = 2.0 * self._frozen.setdefault(i, values[ch]) - values[ch]
            elif kind == "frozen":
                values[ch] = self._frozen.setdefault(i, values[ch])
            elif kind == "bias":
                values[ch] += f["value"]
            elif kind == "drift":
                values[ch] += f["rate"] * (t - f.start_s)
            elif kind == "spike":
                if math.isinf(f.duration_s):
                    if i in self._spiked:
                        continue
                    self._spiked.add(i)
                values[ch] += f["value"]
            else:
                values[ch] = f["value"]
            self._count(i, f, t)

    def _remember(self, i: int, f: Fault, t: float, value: float) -> None:
        """One sample of a latency fault's channel (a lockstep re-send at the same t: once)."""
        history = self._history.setdefault(i, deque())
        if history and t <= history[-1][0]:
            return
        history.append((t, value))
        keep = t - f["latency_s"] + 1e-9
        while len(history) > 1 and history[1][0] <= keep:
            history.popleft()

    def _late_value(self, i: int, t_then: float) -> float:
        """The channel's value at the latest sample at or before ``t_then`` (before the first
        sample: the first)."""
        history = self._history[i]
        value = history[0][1]
        for ts, v in history:
            if ts > t_then:
                break
            value = v
        return value

    # ------------------------------------------------------------------ frames

    def frame_action(self, t: float, message: str) -> str | None:
        """What happens to a sensor frame of ``message`` now: ``"drop"``, ``"bad_crc"``,
        ``"repeated_counter"``, ``"skipped_counter"`` or None (sent as it is)."""
        for i, f in self._active(t, "dropout", *FRAME_KINDS):
            if f.kind == "dropout":
                ch = f["channel"]
                if ch == "all" or ch in self.message_channels.get(message, ()):
                    self._count(i, f, t)
                    return "drop"
            elif f["message"] == message:
                count = f.params.get("count", 0)
                if count and self._frames_hit.get(i, 0) >= count:
                    continue
                self._frames_hit[i] = self._frames_hit.get(i, 0) + 1
                self._count(i, f, t)
                return f.kind
        return None

    def silent(self, t: float) -> bool:
        """The node sends nothing now (bus off, or the process killed)."""
        for i, f in enumerate(self.faults):
            if (f.kind == "bus_off" and f.active(t)) or (f.kind == "emulator_killed" and t >= f.start_s):
                self._count(i, f, t)
                return True
        return False

    def killed(self, t: float) -> bool:
        """The emulator process is dead from now on (its heartbeats stop too)."""
        return any(f.kind == "emulator_killed" and t >= f.start_s for f in self.faults)

    def delay_s(self, t: float) -> float:
        """How late (wall time) the sample set of now goes out."""
        delay = 0.0
        for i, f in self._active(t, "delay", "jitter"):
            delay += f["delay_s"] if f.kind == "delay" else self._rngs[i].uniform(0.0, f["max_s"])
            self._count(i, f, t)
        return delay

    def extra_frames(self, t: float) -> list[tuple[str, int, int]]:
        """Frames besides the traffic now: (kind, CAN ID, count); ``"error"`` for error frames."""
        out = []
        for i, f in self._active(t, "babbling", "error_frames", "bus_off"):
            if f.kind == "babbling":
                out.append(("babbling", f["can_id"], f["per_period"]))
            elif f.kind == "error_frames":
                out.append(("error", 0, f["per_period"]))
            elif i not in self._bus_off_announced:
                self._bus_off_announced.add(i)
                out.append(("error", 0, 1))                    # bus off: one error frame at its start
            self._count(i, f, t, 0 if f.kind == "bus_off" else 1)
        return out

    # ------------------------------------------------------------------ valve and plant

    def valve_fault(self, t: float) -> str | None:
        """A fault code the valve reports from now on (latched by the valve), None if none."""
        for i, f in self._active(t, "valve_fault"):
            if i not in self.started:
                self._count(i, f, t)
                return f["fault_code"]
        return None

    def spool_stuck(self, t: float) -> bool:
        for i, f in self._active(t, "stuck_spool"):
            self._count(i, f, t)
            return True
        return False

    def device_faults(self, t: float) -> list[tuple[str, str, Mapping[str, Any], bool]]:
        """The CANopen device faults of now: (kind, node, params, first time)."""
        out = []
        for i, f in self._active(t, *CANOPEN_KINDS):
            first = i not in self.started
            self._count(i, f, t, 1 if first else 0)
            out.append((f.kind, f["node"], f.params, first))
        return out

    def ended_device_faults(self, t: float) -> list[tuple[str, str]]:
        """(kind, node) of the CANopen device faults that acted and are over at ``t``."""
        return [(f.kind, f["node"]) for i, f in enumerate(self.faults)
                if f.kind in CANOPEN_KINDS and i in self.started and t >= f.end_s]

    def supply_pressure_pa(self, t: float, nominal_pa: float) -> float:
        for i, f in self._active(t, "supply_loss"):
            self._count(i, f, t)
            return min(nominal_pa, f["pressure_pa"])
        return nominal_pa

    def mass_kg(self, t: float, nominal_kg: float) -> float:
        """The arm's mass now (a load change: nominal times its factor)."""
        for i, f in self._active(t, "load_change"):
            self._count(i, f, t)
            return nominal_kg * f["factor"]
        return nominal_kg

    def leakage_m3_per_s_pa(self, t: float, nominal: float) -> float:
        """The cylinder's internal leakage C_t now (a leak: growing at its rate since its start)."""
        leak = nominal
        for i, f in self._active(t, "leak"):
            self._count(i, f, t)
            leak += f["rate"] * (t - f.start_s)
        return leak

    def drive_plant(self, t: float, plant: Any) -> None:
        """Set the truth plant (a :class:`~plant_emulator.plant.HydraulicArmPlant`) to what the
        schedule makes it at ``t``: its supply pressure, mass and leakage, against the values it
        had at the first call (the scenario's)."""
        if self._nominal is None:
            self._nominal = (plant.supply_pressure_pa, plant.mass_kg, plant.leakage_m3_per_s_pa)
        ps0, mass0, leak0 = self._nominal
        ps = self.supply_pressure_pa(t, ps0)
        if ps != plant.supply_pressure_pa:
            plant.supply_pressure_pa = ps
        if self._plant_kinds:
            plant.change_truth(mass_kg=self.mass_kg(t, mass0),
                               leakage_m3_per_s_pa=self.leakage_m3_per_s_pa(t, leak0))
