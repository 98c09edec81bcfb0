"""The plant emulator as a rig of CANopen devices: the loop that serves them.

:class:`RigEmulatorNode` builds one :mod:`~plant_emulator.rig.devices` device per node of
a rig file, on one :class:`~hil.can.canopen.network.LoggedNetwork`, and serves the bus in
one thread: every frame received is logged and handed to python-canopen's dispatch
(``Network.notify``: SDO server, NMT, receive PDOs), SYNC (0x080) included, which the node
answers itself. At start every device boots (boot-up message, PRE-OPERATIONAL) and waits
for the master.

Lockstep (``mode="lockstep"``): one SYNC is one period. On SYNC k the plant is advanced
one period under the valve input the last receive PDO set (not on the first SYNC: that is
t = 0), sampled at t_k = k * period through the scenario's sensor model, and the devices'
synchronous transmit PDOs go out with that sample. The controller answers with the
valve's receive PDO, which sets the input for the next period, exactly the order of the
offline loop.

Real time (``mode="realtime"``): the plant integrates against the wall clock in fixed
RK4 sub-steps (at most one behind); a SYNC samples it now and the transmit PDOs go out; a
receive PDO changes the valve input from the moment it arrives.

Both: the valve's RPDO watchdog (``rpdo_timeout_s`` of wall time without a receive PDO
while ACTIVE) trips FAULT_REACTION with EMCY 0x8250 (default: a real valve's 0.1 s in real
time; in lockstep the dead-peer timeout :data:`hil.can.busconfig.DEAD_PEER_S`, since the
plant waits for the controller); heartbeats per 0x1017; every frame sent or received goes
to ``log_path`` (python-can's writer by suffix).

Heartbeats in lockstep are in plant time once the first SYNC has come: a device's 0x1017
period counts on the clock ``wall time of SYNC 0 + plant time``, which stands still while
the pair waits, so a busy or stopped host sends no burst and skips no beat, and the master
(which judges the ages on the same clock, :class:`~hil.can.canopen.links.CanopenLockstepLink`)
sees the same heartbeats at the same ticks in every run. A device out of OPERATIONAL, which
does not answer the SYNC, beats at once instead (what it would have sent while the master
waited). Before SYNC 0 (boot, the SDO configuration) they are in wall time, as on a rig.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import can

from controller.errors import ConfigError
from controller.params import Scenario
from hil.can.busconfig import DEAD_PEER_S, TRANSPORT_ERRORS
from hil.can.canopen.network import LoggedNetwork
from hil.can.canopen.rig import RigFile
from hil.errors import TransportError
from plant_emulator.faults import FaultInjector, FaultSchedule
from plant_emulator.plant import HydraulicArmPlant
from plant_emulator.serving import ServedNode
from plant_emulator.rig.devices import EmulatedDevice, EmulatedValve, make_device
from plant_emulator.sensors import SensorModel

SYNC_COB_ID = 0x080
MODES = ("lockstep", "realtime")
REALTIME_RPDO_TIMEOUT_S = 0.1
"""The valve's RPDO watchdog in real time [s of wall time], a real valve's."""


class RigEmulatorNode(ServedNode):
    """The truth plant behind the rig's CANopen devices (see the module docstring).

    Args:
        bus: the bus (the node never opens or shuts it down).
        scenario: truth plant, sensors and timing.
        rig: the rig file whose nodes the emulator plays.
        mode: ``"lockstep"`` or ``"realtime"``.
        period_s: the control period (one SYNC in lockstep) [s]; default the scenario's.
        rpdo_timeout_s: wall time without a receive PDO before an ACTIVE valve faults [s];
            default 0.1 in real time, :data:`~hil.can.busconfig.DEAD_PEER_S` in lockstep.
        log_path: python-can log file of every frame sent and received.
        absent: names of rig nodes the emulator does not play (a test's missing device).
        product_codes: node name -> product code its 0x1018 reports instead of the EDS's.
        clock: monotonic wall clock [s].

    Raises:
        ConfigError: an unknown mode, a non-positive period or timeout, an unknown node
            name, or a log file that cannot be created.
    """

    def __init__(self, bus: can.BusABC, scenario: Scenario, rig: RigFile, *, mode: str = "lockstep",
                 period_s: float | None = None, rpdo_timeout_s: float | None = None,
                 log_path: str | Path | None = None, absent: tuple[str, ...] = (),
                 product_codes: Mapping[str, int] | None = None,
                 clock: Callable[[], float] = time.perf_counter,
                 faults: FaultSchedule | None = None) -> None:
        if mode not in MODES:
            raise ConfigError(f"unknown emulator mode {mode!r}; modes are {list(MODES)}")
        self.period_s = scenario.timing.control_period_s if period_s is None else float(period_s)
        if rpdo_timeout_s is None:
            rpdo_timeout_s = DEAD_PEER_S if mode == "lockstep" else REALTIME_RPDO_TIMEOUT_S
        for name, value in (("period_s", self.period_s), ("rpdo_timeout_s", rpdo_timeout_s)):
            if not (value > 0.0):
                raise ConfigError(f"emulator {name} must be > 0, got {value!r}")
        names = {n.name for n in rig.nodes}
        self.injector = FaultInjector(faults or ())
        fault_nodes = {f["node"] for f in self.injector.faults if "node" in f.params}
        unknown = sorted((set(absent) | set(product_codes or {}) | fault_nodes) - names)
        if unknown:
            raise ConfigError(f"rig {rig.name!r} has no node(s) {unknown}; its nodes are {sorted(names)}")
        self.bus, self.scenario, self.rig, self.mode = bus, scenario, rig, mode
        self.rpdo_timeout_s = float(rpdo_timeout_s)
        self.substeps = scenario.timing.plant_substeps
        self._clock = clock
        self._log = None
        self.log_path = None if log_path is None else Path(log_path)
        if self.log_path is not None:
            try:
                self._log = can.Logger(self.log_path)
            except (OSError, ValueError) as exc:
                raise ConfigError(f"cannot write CAN log {self.log_path}: {exc}") from exc
        self.network = LoggedNetwork(bus, self._log)
        self.plant = HydraulicArmPlant(scenario)
        self.sensors = SensorModel(scenario.sensors)
        self.sample: dict[str, float] = {}
        v = scenario.valve
        self.devices: dict[str, EmulatedDevice] = {}
        for config in rig.nodes:
            if config.name in absent:
                continue
            device = make_device(config, self.network, self.sample, u_max_v=v.u_max_v,
                                 stroke_m=v.spool_gain_m_per_v * v.u_max_v,
                                 product_code=(product_codes or {}).get(config.name))
            device.set_clock(self._clock)
            self.devices[config.name] = device
        self.valve: EmulatedValve | None = next(
            (d for d in self.devices.values() if isinstance(d, EmulatedValve)), None)
        self.network.subscribe(SYNC_COB_ID, self._on_sync)
        self.tick = 0
        self._synced = False
        self._sync0_wall = 0.0
        self._t0 = 0.0
        self._steps = 0
        self._h = self.period_s / self.substeps
        self.counts = {"syncs": 0, "frames_received": 0, "malformed_frames": 0}
        self._started = False
        self._init_serving()
        self._truth_sample()

    # ------------------------------------------------------------------ running

    def start(self) -> None:
        """Boot every device (boot-up, PRE-OPERATIONAL); idempotent."""
        if self._started:
            return
        self._started = True
        now = self._clock()
        self._t0 = now
        for device in self.devices.values():
            device.boot(now)

    def step_once(self, timeout_s: float) -> bool:
        """Receive one frame (waiting at most ``timeout_s``), handle it, do what is due.

        Raises:
            TransportError: the bus failed.
        """
        self.start()
        msg = self._recv(timeout_s)
        now = self._clock()
        if msg is not None:
            self._handle(msg, now)
        if self.mode == "realtime":
            self._hold_until(now)
        if self.injector:
            self._device_faults()
        if self.valve is not None:
            self._take_waiting_frames(lambda waiting: self._handle(waiting, now),
                                      lambda: self.valve.overdue(now, self.rpdo_timeout_s))
            self.valve.watchdog(now, self.rpdo_timeout_s)
        beat_now = self._sync0_wall + self.plant.t if self.mode == "lockstep" and self._synced else now
        for device in self.devices.values():
            device.poll(beat_now)
        return msg is not None

    def _recv(self, timeout_s: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout_s)
        except TRANSPORT_ERRORS as exc:
            raise TransportError(f"rig emulator: receiving from the bus failed: {exc}") from exc

    def _handle(self, msg: can.Message, now: float) -> None:
        self.counts["frames_received"] += 1
        if self._log is not None:
            self._log(msg)
        if self.mode == "realtime":
            self._hold_until(now)
        if not msg.is_error_frame and not msg.is_remote_frame:
            try:
                self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
            except TransportError:
                raise
            except Exception:        # a malformed request python-canopen's dispatch chokes on:
                self.counts["malformed_frames"] += 1     # a device ignores it, it does not die

    #: The longest single wait of :meth:`run`'s passes.
    max_wait_s = 0.01

    def _finished(self, duration_s: float) -> bool:
        return self.plant.t >= duration_s * (1.0 - 1e-12)

    def _release(self) -> None:
        """The log (the network's sends stop going to it)."""
        if self._log is not None:
            log, self._log = self._log, None
            self.network.log = None
            log.stop()

    # ------------------------------------------------------------------ plant and SYNC

    def _truth_sample(self) -> None:
        """Before the first SYNC: the plant's state itself (an SDO read of a process value, as
        ``hil rig check`` makes, gets it), so the sensor model's random draws stay those of the
        offline run, one per SYNC."""
        q, dq, p1, p2, _z = self.plant.state
        s = self.sample
        s["q"], s["dq"], s["ddq"] = q, dq, self.plant.acceleration()
        s["p1"], s["p2"], s["ps"] = p1, p2, self.scenario.supply.supply_pressure_pa
        s["x_v"] = self.plant.spool_position_m

    def _measure(self) -> None:
        m = self.sensors.measure(self.plant)
        s = self.sample
        s["q"], s["dq"], s["ddq"] = m.q_rad, m.dq_rad_s, m.ddq_rad_s2
        s["p1"], s["p2"], s["ps"] = m.p1_pa, m.p2_pa, m.ps_pa
        s["x_v"] = self.plant.spool_position_m
        if self.injector:
            self.injector.measurement(self.plant.t, s)

    def _device_faults(self) -> None:
        """The schedule's CANopen device faults (heartbeat loss, EMCY, drop to PRE-OPERATIONAL)."""
        t = self.plant.t
        for kind, name, params, first in self.injector.device_faults(t):
            device = self.devices.get(name)
            if device is None:
                continue
            if kind == "heartbeat_loss":
                device.heartbeat_muted = True
            elif kind == "emcy" and first:
                device.send_emcy(params["code"])
            elif kind == "nmt_preop" and first:
                device.enter_pre_operational()
        for kind, name in self.injector.ended_device_faults(t):
            if kind == "heartbeat_loss" and name in self.devices:
                self.devices[name].heartbeat_muted = False

    @property
    def u_v(self) -> float:
        """The valve input the plant is driven with now [V]; with a fault schedule this also
        sets the truth plant of now (the supply pressure, a leak, a load change)."""
        if self.injector:
            self.injector.drive_plant(self.plant.t, self.plant)
        return 0.0 if self.valve is None else self.valve.valve.u_v

    def _hold_until(self, now: float) -> None:
        """Real time: advance the plant to wall time ``now`` in whole sub-steps."""
        target = int((now - self._t0) / self._h)
        n = target - self._steps
        if n > 0:
            self.plant.advance(self.u_v, n * self._h, n)
            self._steps = target
            self.plant.t = target * self._h

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        self.counts["syncs"] += 1
        if self.mode == "lockstep":
            if not self._synced:                      # heartbeats in plant time from here on,
                self._sync0_wall = self._clock()      # each a whole period after SYNC 0
                for device in self.devices.values():
                    device.rephase_heartbeat(self._sync0_wall)
            if self._synced:
                self.plant.advance(self.u_v, self.period_s, self.substeps)
                self.tick += 1
                self.plant.t = self.tick * self.period_s
            self._synced = True
        self._measure()
        for device in self.devices.values():
            device.on_sync()
        if self.mode == "lockstep":
            beat_now = self._sync0_wall + self.plant.t
            for device in self.devices.values():
                device.beat_if_silent(beat_now)

    # ------------------------------------------------------------------ statistics

    @property
    def stats(self) -> dict[str, Any]:
        return {"mode": self.mode, "protocol": "canopen", "rig": self.rig.name,
                "ticks": self.tick, "plant_time_s": self.plant.t, **self.counts,
                "frames_sent": self.network.frames_sent,
                "pressure_clamps": self.plant.counters.pressure_clamps,
                "faults_injected": dict(self.injector.counts),
                "devices": {name: d.stats() for name, d in self.devices.items()}}
