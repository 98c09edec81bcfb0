"""The plant-emulator CAN node: the truth plant behind the bus.

The node only wraps the model (:class:`~plant_emulator.plant.HydraulicArmPlant`, the
truth plant of eqs. (1)-(19) integrated by RK4 under a zero-order hold, and
:class:`~plant_emulator.sensors.SensorModel`): it receives ``ValveCommand`` frames, drives
the emulated valve with them (:mod:`.valve`), advances the plant (:mod:`.timing`) and
sends the sensor frames of the native protocol (:mod:`.frames`). The bus is passed in as a :class:`can.BusABC`; only the command line
(``python -m plant_emulator``) builds one. Two timing modes, chosen from
:data:`TIMING_MODES`:

Lockstep handshake (``mode="lockstep"``)
----------------------------------------
Plant time is ``t_k = k * period`` (``period`` = ``scenario.timing.control_period_s``
unless ``period_s`` overrides it). The node holds *sample set k*:

1. Sample set k is the sensor set's frames (:mod:`hil.can.native.sensor_set`; for the
   paper's ideal set ``ArmEncoder``, ``ArmAcceleration``, ``Pressures``) measured at ``t_k``
   (``SensorModel``, each value clipped to its DBC signal range like a saturating sensor,
   every clip counted in ``stats["sensor_saturations"]``), then ``ValveStatus`` if it is
   due (every 10 ms of plant time, i.e. every ``round(0.01 / period)`` ticks, and in the
   first set after a command changed the valve state), then ``LockstepTick(tick=k)`` last.
   The acceleration is the plant's ddq at ``t_k`` under the input held over the period
   just ended (what an accelerometer reads), exactly as the offline ``InProcessLink``.
   Sample set 0 goes out at :meth:`EmulatorNode.start`.
2. A ``ValveCommand`` accepted by the :class:`~hil.can.native.receiver.FrameReceiver` whose
   ``tick == k mod 65536`` is *taken*: the valve input becomes ``u = command_v`` if
   ``enable = 1`` and ``mode`` is ``normal`` or ``fault_reset``, else ``u = 0``
   (``enable = 0`` or ``safe_stop``: valve disabled); ``command_v`` is clipped to
   ``+-scenario.valve.u_max_v`` (counted as ``command_clips``). The plant advances one
   period under that u (RK4 at ``scenario.timing.plant_substeps`` sub-steps, zero-order
   hold), ``t`` is put back on the grid (``(k + 1) * period``), ``k += 1`` and sample set
   k + 1 goes out. While the valve is in fault the plant still advances, with u = 0, so
   the handshake (and the controller's view of the fault) stays alive.
3. A valid ``ValveCommand`` with any other tick is ignored and counted as
   ``stale_commands`` (e.g. the controller re-sending command k - 1 after a republish
   it had already answered).
4. While waiting for the command of tick k the node re-sends sample set k (the same
   values, fresh alive counters, no ``ValveStatus``) every ``republish_s`` of wall time
   (counted as ``republishes``). Start-up is race-free (set 0 repeats until a controller
   answers) and a lost frame costs one republish period. The controller re-sends its last
   command when it sees a ``LockstepTick`` it has already answered.

A run is a function of the commands alone: the same commands give the same frames
(heartbeats, and republishes or timeouts caused by a slow peer, aside).

Real time (``mode="realtime"``)
-------------------------------
The plant integrates against the wall clock (``time.perf_counter``): at every wake-up it
is advanced to the elapsed wall time in fixed RK4 sub-steps of ``period / substeps``
(plant time stays on that grid, at most one sub-step behind the wall). The three sensor
frames go out at ``sensor_rate_hz`` against absolute deadlines (sleep in ``bus.recv``,
then a short spin of :attr:`EmulatorNode.spin_s`); a missed deadline is skipped, not
burst (``missed_sensor_deadlines``). The freshest valid ``ValveCommand`` is applied from
the moment it is received (the plant is first integrated up to that moment under the old
input); its tick is ignored. No ``LockstepTick`` is sent. ``ValveStatus`` goes out every
10 ms of plant time and immediately on a change of state.

Both modes
----------
* ``EmulatorHeartbeat`` every 100 ms of wall time (``node_state`` inactive, active or
  fault from the valve state; ``stopping`` once from :meth:`EmulatorNode.close`), sent by
  :class:`hil.can.native.heartbeat.HeartbeatSender`: on python-can's ``socketcan`` bus by the kernel's
  broadcast manager (``send_periodic`` of 16 frames, one per alive counter; a state change
  is a ``modify_data``, and ``uptime_ms`` is that of the last change), elsewhere from the
  node's loop. ``stats["heartbeat"]`` says which (``"kernel"`` or ``"software"``).
* Command timeout (a valve's watchdog): while the valve is active (driven by an enabled
  command), no taken command for ``command_timeout_s`` of wall time puts it in fault
  (default: a real valve's 0.1 s in real time; in lockstep, where the plant waits for the
  command, the dead-peer timeout :data:`hil.can.busconfig.DEAD_PEER_S`, so a busy or
  stopped host changes nothing and a controller that is gone is still caught):
  u = 0 (neutral), ``ValveStatus`` state=fault fault_code=command_timeout, sent at once;
  counted as ``command_timeouts``. In real time the plant keeps integrating with u = 0.
  A disabled valve (before the first command, or after a safe-stop or disabling command)
  is already neutral and the watchdog is not armed: a controller may start late, and one
  that disabled the valve at the end of its run may go quiet. Commands taken while in
  fault do not drive the valve.
* Fault recovery policy (``fault_recovery``, :mod:`.valve`): ``"fault_reset"`` (default,
  latched like a real valve): only a taken command with ``mode = fault_reset`` clears the
  fault; that same command is then applied like a normal one (u = command_v if enable = 1).
  ``"enable"``: a taken command with ``enable = 1`` (normal or fault_reset) also clears it.
* A frame rejected by the receiver (bad CRC, repeated or skipped alive counter, wrong
  length, out-of-range value, unknown id) is never applied; counts per reason are in
  ``stats["commands_rejected"]`` (ValveCommand) and ``stats["frames_rejected"]`` (all).
* Every frame sent or received (rejected ones included; kernel-sent heartbeats, which
  never pass through the node, excepted) is written to ``log_path`` if given, by suffix
  through :func:`can.Logger` (``.blf``, ``.asc``, ``.log``, ...), and the file is closed
  by :meth:`EmulatorNode.close`, so :class:`can.LogReader` and ``python -m can.player``
  read it completely.

Thread use: :meth:`EmulatorNode.run` runs in one thread (the command line's main thread,
or a thread beside the controller in ``hil demo`` and the tests); :meth:`close` and
:attr:`stats` may be called from another one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from controller.errors import ConfigError
from controller.params import Scenario
from hil.can.busconfig import DEAD_PEER_S, TRANSPORT_ERRORS
from hil.can.native import protocol
from hil.can.native.heartbeat import HeartbeatSender
from hil.can.native.receiver import Decoded, FrameReceiver
from hil.can.native.sensor_set import MESSAGE_CHANNELS, sensor_set
from hil.errors import TransportError
from plant_emulator.faults import FaultInjector, FaultSchedule
from plant_emulator.node.frames import EmulatorFrames
from plant_emulator.node.timing import TIMING_MODES
from plant_emulator.node.valve import EmulatedValve
from plant_emulator.plant import HydraulicArmPlant
from plant_emulator.serving import ServedNode
from plant_emulator.sensors import SensorModel

HEARTBEAT_PERIOD_S = 0.1
"""EmulatorHeartbeat cycle in wall time (DBC GenMsgCycleTime 100 ms)."""
REALTIME_COMMAND_TIMEOUT_S = 0.1
"""The valve's command watchdog in real time [s of wall time], a real valve's."""


class EmulatorNode(ServedNode):
    """The truth plant as a CAN node (see the module docstring for the protocol).

    Args:
        bus: the bus to talk on; the node never opens or shuts it down.
        scenario: truth parameters (``scenario.valve`` is the truth valve), sensors, timing.
        mode: ``"lockstep"`` or ``"realtime"`` (:data:`~.timing.TIMING_MODES`).
        period_s: control period [s]; default ``scenario.timing.control_period_s``.
        sensor_rate_hz: real time only: sensor frame rate [Hz].
        command_timeout_s: wall time without a taken command before an active valve faults [s]
            (``math.inf`` disables the watchdog); default :data:`REALTIME_COMMAND_TIMEOUT_S`
            in real time, :data:`~hil.can.busconfig.DEAD_PEER_S` in lockstep.
        republish_s: lockstep only: wall time between re-sends of a sample set [s].
        log_path: python-can log file of every frame sent and received (format by suffix).
        fault_recovery: ``"fault_reset"`` or ``"enable"`` (:data:`~.valve.FAULT_RECOVERY_POLICIES`).
        heartbeat_period_s: wall time between EmulatorHeartbeat frames [s].
        clock: monotonic wall clock [s]; tests pass a simulated one.

    Raises:
        ConfigError: an unknown mode or policy, a non-positive period, rate or timeout,
            or a log file that cannot be created.
    """

    def __init__(
        self,
        bus: can.BusABC,
        scenario: Scenario,
        *,
        mode: str = "lockstep",
        period_s: float | None = None,
        sensor_rate_hz: float = 1000.0,
        command_timeout_s: float | None = None,
        republish_s: float = 0.05,
        log_path: str | Path | None = None,
        fault_recovery: str = "fault_reset",
        heartbeat_period_s: float = HEARTBEAT_PERIOD_S,
        clock: Callable[[], float] = time.perf_counter,
        faults: FaultSchedule | None = None,
    ) -> None:
        self._log: can.io.generic.MessageWriter | None = None
        self._init_serving()
        try:
            timing_cls = TIMING_MODES[mode]
        except KeyError:
            raise ConfigError(f"unknown emulator mode {mode!r}; modes are {sorted(TIMING_MODES)}") from None
        if command_timeout_s is None:
            command_timeout_s = DEAD_PEER_S if timing_cls.name == "lockstep" else REALTIME_COMMAND_TIMEOUT_S
        self.valve = EmulatedValve(scenario.valve.u_max_v, fault_recovery)
        self.period_s = scenario.timing.control_period_s if period_s is None else float(period_s)
        for name, value in (("period_s", self.period_s), ("sensor_rate_hz", sensor_rate_hz),
                            ("command_timeout_s", command_timeout_s), ("republish_s", republish_s),
                            ("heartbeat_period_s", heartbeat_period_s)):
            if not value > 0.0:  # NaN fails too
                raise ConfigError(f"emulator {name} must be > 0, got {value!r}")
        if not math.isfinite(self.period_s) or not math.isfinite(sensor_rate_hz):
            raise ConfigError("emulator period_s and sensor_rate_hz must be finite")

        self.bus = bus
        self.scenario = scenario
        self.substeps = scenario.timing.plant_substeps
        self.sensor_rate_hz = float(sensor_rate_hz)
        self.command_timeout_s = float(command_timeout_s)
        self.republish_s = float(republish_s)
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.fault_recovery = fault_recovery
        self.log_path = None if log_path is None else Path(log_path)
        self._clock = clock

        self.plant = HydraulicArmPlant(scenario)
        self.sensors = SensorModel(scenario.sensors)
        self.receiver = FrameReceiver(node="EMULATOR")
        frames = sensor_set(scenario.sensors.channels, scenario.spool.enabled)
        self.injector = FaultInjector(
            faults or (), {name: [ch for _sig, ch in MESSAGE_CHANNELS[name]] for name in frames.messages})
        self.faults = faults
        self._stuck_u: float | None = None
        #: (tick, plant time, state) at every change of the valve's state (for ``hil faults``).
        self.valve_events: list[tuple[int, float, str]] = []
        self._valve_state_seen = "disabled"
        self.frames = EmulatorFrames(self.plant, self.sensors, frames, self.injector)
        self._timing = timing_cls(self)
        self.mode = timing_cls.name
        self.spin_s = timing_cls.spin_s

        #: Lockstep: the tick k whose sample set is out; real time: sensor sets sent.
        self.tick = 0
        self.last_command_tick = 0

        self._counters = {key: 0 for key in (
            "commands_taken", "stale_commands", "command_timeouts", "frames_received",
            "sample_sets_sent", "republishes", "missed_sensor_deadlines", "controller_heartbeats",
            "log_frames", "silenced_sets", "extra_frames")}
        self._sent = {name: 0 for name in (*protocol.message_names(), "extra")}
        self._started = False
        self._last_command_wall: float | None = None
        self._heartbeat = HeartbeatSender(
            bus, "EMULATOR", self.heartbeat_period_s, node_state=self.valve.node_state,
            send=lambda msg: self._send(msg, "EmulatorHeartbeat"), clock=clock)

        if self.log_path is not None:
            try:
                self._log = can.Logger(self.log_path)
            except (OSError, ValueError) as exc:
                raise ConfigError(f"cannot write CAN log {self.log_path}: {exc}") from exc

    # ------------------------------------------------------------------ the valve

    @property
    def valve_state(self) -> str:
        """The emulated valve's state: "disabled", "active" or "fault" (DBC ValveStatus labels)."""
        return self.valve.state

    @property
    def fault_code(self) -> str:
        """The latched fault, "none" unless :attr:`valve_state` is "fault"."""
        return self.valve.fault_code

    @property
    def u_v(self) -> float:
        """The valve input the plant is driven with now [V] (a stuck spool: the input it
        stuck at); with a fault schedule this also sets the truth plant of now (the supply
        pressure, a leak, a load change)."""
        injector = self.injector
        if not injector:
            return self.valve.u_v
        t = self.plant.t
        injector.drive_plant(t, self.plant)
        if injector.spool_stuck(t):
            if self._stuck_u is None:
                self._stuck_u = self.valve.u_v
            return self._stuck_u
        self._stuck_u = None
        return self.valve.u_v

    # ------------------------------------------------------------------ running

    def start(self) -> None:
        """Send the first frames (lockstep: sample set 0) and start the timers; idempotent.

        Raises:
            TransportError: the bus refused a frame.
        """
        if self._started:
            return
        self._started = True
        now = self._clock()
        self._timing.start(now)
        self._due(self._clock())

    def step_once(self, timeout_s: float | None = None) -> bool:
        """One pass of the node's loop.

        Waits for one frame until the next thing falls due (at most ``timeout_s``; 0 only
        polls), handles it, then does whatever is due (republish, sensor frames, status,
        heartbeat, command timeout). Starts the node first if needed.

        Returns:
            True if a frame was received.

        Raises:
            TransportError: the bus failed to send or receive.
        """
        self.start()
        now = self._clock()
        deadline = min(self._timing.next_deadline(), self._heartbeat.next_due_s,
                       self._watchdog_deadline())
        if timeout_s is not None:
            deadline = min(deadline, now + timeout_s)
        msg = self._recv(deadline - now)
        if msg is not None:
            self._on_frame(msg)
        self._due(self._clock())
        return msg is not None

    def _finished(self, duration_s: float) -> bool:
        return self._timing.finished(duration_s)

    def _release(self) -> None:
        """A last heartbeat (``stopping``, sent only if the node started), then the log."""
        try:
            self._heartbeat.stop("stopping")
        except TransportError:
            pass  # the bus is gone; the log still closes
        if self._log is not None:
            log, self._log = self._log, None
            log.stop()

    # ------------------------------------------------------------------ statistics

    @property
    def stats(self) -> dict[str, Any]:
        """A snapshot of what the node did: commands, rejections, timeouts, frames, clamps."""
        counts = self.receiver.counts
        rejected = {str(r): n for r, n in counts.rejected.get("ValveCommand", {}).items()}
        c = self._counters
        return {
            "mode": self.mode,
            "ticks": self.tick,
            "plant_time_s": self.plant.t,
            "valve_state": self.valve_state,
            "fault_code": self.fault_code,
            "u_v": self.u_v,
            "commands_accepted": counts.accepted.get("ValveCommand", 0),
            "commands_taken": c["commands_taken"],
            "commands_rejected": rejected,
            "commands_rejected_total": sum(rejected.values()),
            "stale_commands": c["stale_commands"],
            "command_timeouts": c["command_timeouts"],
            "fault_resets": self.valve.fault_resets,
            "command_clips": self.valve.command_clips,
            "controller_heartbeats": c["controller_heartbeats"],
            "heartbeat": self._heartbeat.mode,
            "frames_received": c["frames_received"],
            "frames_rejected": {str(r): n for r, n in counts.by_reason().items()},
            "frames_sent": dict(self._sent),
            "sample_sets_sent": c["sample_sets_sent"],
            "republishes": c["republishes"],
            "missed_sensor_deadlines": c["missed_sensor_deadlines"],
            "sensor_saturations": dict(self.frames.saturations),
            "sensor_saturations_total": sum(self.frames.saturations.values()),
            "pressure_clamps": self.plant.counters.pressure_clamps,
            "log_frames": c["log_frames"],
            "faults_injected": dict(self.injector.counts),
            "silenced_sets": c["silenced_sets"],
            "extra_frames": c["extra_frames"],
            "valve_events": list(self.valve_events),
        }

    # ------------------------------------------------------------------ internals

    def _watchdog_deadline(self) -> float:
        if self._last_command_wall is None or self.valve.state != "active":
            return math.inf                 # nothing to guard: the valve is neutral already
        return self._last_command_wall + self.command_timeout_s

    def _recv(self, wait_s: float) -> can.Message | None:
        """Sleep in ``bus.recv`` until the spin window, then poll (keeps the GIL free)."""
        try:
            if wait_s > self.spin_s:
                return self.bus.recv(wait_s - self.spin_s)
            msg = self.bus.recv(0.0)
            if msg is None and wait_s > 0.0:
                time.sleep(0)
            return msg
        except TRANSPORT_ERRORS as exc:
            raise TransportError(f"EMULATOR node: receiving from the bus failed: {exc}") from exc

    def _on_frame(self, msg: can.Message) -> None:
        self._counters["frames_received"] += 1
        if self._log is not None:
            self._log(msg)
            self._counters["log_frames"] += 1
        frame = self.receiver.accept(msg)
        if frame is None:
            return  # rejected and counted by the receiver; never applied
        if frame.name == "ValveCommand":
            self._on_command(frame)
        elif frame.name == "ControllerHeartbeat":
            self._counters["controller_heartbeats"] += 1

    def _on_command(self, frame: Decoded) -> None:
        if not self._timing.take(frame):
            self._counters["stale_commands"] += 1
            return
        now = self._clock()
        self._counters["commands_taken"] += 1
        self._last_command_wall = now
        self.last_command_tick = int(frame["tick"])
        before = self.valve.state
        self.valve.command(frame.label("mode"), bool(frame["enable"]), float(frame["command_v"]))
        self._note_valve()
        self._timing.after_command(now, self.valve.state != before)

    def _due(self, now: float) -> None:
        injector = self.injector
        if injector:
            code = injector.valve_fault(self.plant.t)
            if code is not None:
                self.valve.trip(code)
                self._note_valve()
                self.send_status()
            if injector.killed(self.plant.t):
                return                          # a dead process: no watchdog, no heartbeat
        self._take_waiting_frames(self._on_frame, lambda: now >= self._watchdog_deadline())
        if now >= self._watchdog_deadline():
            self._counters["command_timeouts"] += 1
            self._timing.hold_until(now)  # the old input held until the timeout
            self.valve.trip("command_timeout")
            self._note_valve()
            self.send_status()
        self._timing.due(now)
        self._heartbeat.set_state(self.valve.node_state, now)
        self._heartbeat.poll(now)

    # ------------------------------------------------------------------ for the timing modes

    def now(self) -> float:
        """The node's monotonic wall clock [s]."""
        return self._clock()

    def count(self, key: str, n: int = 1) -> None:
        """Add ``n`` to the counter ``key`` of :attr:`stats` (republishes, missed deadlines)."""
        self._counters[key] += n

    def measure(self) -> None:
        """Sample the plant now (clipped to the frames' ranges); the next sample set sends it."""
        self.frames.measure()

    def send_sample_set(self, *, status: bool, tick: bool) -> None:
        """Send the last sample's sensor frames, then ValveStatus (``status``) and
        LockstepTick (``tick``) with the node's tick.

        Raises:
            TransportError: the bus refused a frame. ProtocolError: a value does not encode.
        """
        injector = self.injector
        if injector:
            t = self.plant.t
            for kind, can_id, n in injector.extra_frames(t):     # (bus off: its error frame first)
                for _ in range(n):
                    self._send_extra(kind, can_id)
            if injector.silent(t):
                self._counters["silenced_sets"] += 1
                return
            delay = injector.delay_s(t)
            if delay > 0.0:
                time.sleep(delay)
        now = time.time()
        for name, msg in self.frames.sensor_frames(now):
            self._send(msg, name)
        if status:
            self.send_status()
        if tick:
            self._send(self.frames.lockstep_tick(self.tick, now), "LockstepTick")
        self._counters["sample_sets_sent"] += 1

    def _note_valve(self) -> None:
        state = self.valve.state
        if state != self._valve_state_seen:
            self._valve_state_seen = state
            self.valve_events.append((self.tick, self.plant.t, state))

    def _send_extra(self, kind: str, can_id: int) -> None:
        """A fault's extra frame: a CAN error frame, or a babbling node's frame on ``can_id``."""
        if kind == "error":
            msg = can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8), is_extended_id=False)
        else:
            msg = can.Message(arbitration_id=can_id, data=bytes((self._counters["extra_frames"] + i) & 0xFF
                                                                for i in range(8)), is_extended_id=False)
        self._counters["extra_frames"] += 1
        self._send(msg, "extra")

    def send_status(self) -> None:
        """Send ValveStatus now.

        Raises:
            TransportError: the bus refused it.
        """
        if self.injector and self.injector.silent(self.plant.t):
            return
        self._send(self.frames.valve_status(self.valve, self.last_command_tick, time.time()),
                   "ValveStatus")

    def _send(self, msg: can.Message, name: str) -> None:
        msg.is_rx = False
        try:
            self.bus.send(msg)
        except TRANSPORT_ERRORS as exc:
            raise TransportError(f"EMULATOR node: sending {name} failed: {exc}") from exc
        self._sent[name] += 1
        if self._log is not None:
            self._log(msg)
            self._counters["log_frames"] += 1
