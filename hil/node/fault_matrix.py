"""``hil faults``: every fault kind injected on purpose, and what the controller node did.

Each row of :data:`ROWS` is one short lockstep run of the controller node against the
emulator in this process over python-can's ``virtual`` bus (:func:`hil.node.demo.run_demo`),
with one fault schedule (:mod:`plant_emulator.faults`), or a proxy between the controller
and its bus (a controller killed, a full transmit queue), or an edited rig file (an SDO
abort at bring-up). The scenario is the paper's with sensor noise (so a frozen channel can
be told from a still one), Case 1, ARCBF; faults start at :data:`INJECT_S`.

A row expects one of:

* ``detect``: the supervisor latches FAULT with one of the row's reasons; the safe command
  goes out in the period the fault is detected (the first ValveCommand with mode
  safe_stop answers that tick, and no normal command answers it or a later one);
* ``ride``: the run completes without a fault, and the fault was injected (counted);
* ``emulator``: the emulator's own watchdog takes the valve to neutral (the controller is gone);
* ``bring_up``: the controller node refuses to start with the named error.

Every row also checks that ``can.blf`` and ``telemetry.rrd`` are complete up to the end of
the run (the BLF has the frames metrics.json counts; the .rrd reads back, to the last
period recorded), and notes the exit status. :func:`run_matrix` writes ``faults.json`` and
``faults.txt`` (the table) and returns the rows; ``hil faults`` exits 1 when a row falls short.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from controller.errors import ArcHilError
from controller.params import Scenario, load_paper_scenario
from hil.can.canopen.rig import shipped_rig_path
from hil.can.native import protocol
from hil.node.demo import run_demo
from hil.node.options import NodeOptions
from hil.telemetry.rrd import read_rrd
from plant_emulator.faults import Fault, fault, schedule

#: Plant time every row's fault begins [s].
INJECT_S = 0.3
#: Controller time of a row's run [s] (longer where a fault takes time to show).
DURATION_S = 0.8
VALVE_COMMAND_ID = protocol.database().get_message_by_name("ValveCommand").frame_id


@dataclass(frozen=True)
class Row:
    """One fault and what it must lead to."""

    name: str
    expect: str
    """``detect``, ``ride``, ``emulator`` or ``bring_up`` (see the module docstring)."""
    faults: tuple[Fault, ...] = ()
    reasons: tuple[str, ...] = ()
    """Supervisor reasons that count as detected (``bring_up``: the error class name)."""
    protocol: str = "native"
    duration_s: float = DURATION_S
    bus_proxy: str | None = None
    """``"kill"``: the controller's frames stop at INJECT_S; ``"enobufs_once"`` /
    ``"enobufs"``: its sends fail with ENOBUFS three times / from then on."""
    rig_edit: tuple[str, str] | None = None
    description: str = ""


def _f(kind: str, duration_s: float = math.inf, **params: Any) -> tuple[Fault, ...]:
    return (fault(kind, INJECT_S, duration_s, **params),)


ONE_PERIOD = 0.0005
ROWS: tuple[Row, ...] = (
    Row("dropout q", "detect", _f("dropout", channel="q"), ("sensor_timeout",),
        description="the encoder's frames stop"),
    Row("dropout all", "detect", _f("dropout", channel="all"), ("sensor_timeout",)),
    Row("frozen q", "detect", _f("frozen", channel="q"), ("frozen_channel",),
        description="encoder frames keep coming, the angle stuck"),
    Row("frozen p1", "detect", _f("frozen", channel="p1"), ("frozen_channel",)),
    Row("bias q", "detect", _f("bias", channel="q", value=0.02), ("angle_step",)),
    Row("drift p1", "detect", _f("drift", channel="p1", rate=40e6), ("pressure_range", "flow_residual")),
    Row("spike q", "detect", _f("spike", channel="q", value=0.01), ("angle_step",)),
    Row("out of range p2", "detect", _f("out_of_range", channel="p2", value=35e6), ("pressure_range",)),
    Row("bad CRC, persistent", "detect", _f("bad_crc", message="ArmEncoder"), ("sensor_timeout",)),
    Row("bad CRC, single", "ride", _f("bad_crc", message="ArmEncoder", count=1)),
    Row("repeated counter, persistent", "detect", _f("repeated_counter", message="Pressures"),
        ("sensor_timeout",)),
    Row("repeated counter, single", "ride", _f("repeated_counter", message="Pressures", count=1)),
    Row("skipped counter, single", "ride", _f("skipped_counter", message="ArmEncoder", count=1)),
    Row("delay burst within the timeout", "ride", _f("delay", 0.02, delay_s=0.005)),
    Row("delay beyond the timeout", "detect", _f("delay", ONE_PERIOD, delay_s=1.0), ("sensor_timeout",)),
    Row("jitter burst", "ride", _f("jitter", 0.05, max_s=0.003)),
    Row("error frames", "ride", _f("error_frames", 0.05, per_period=2)),
    Row("bus off", "detect", _f("bus_off", 0.4), ("sensor_timeout",)),
    Row("babbling node on 0x001", "ride", _f("babbling", 0.05, can_id=0x001, per_period=20)),
    Row("valve reports a fault", "detect", _f("valve_fault", fault_code="overpressure"), ("valve_fault",)),
    Row("stuck spool", "detect", _f("stuck_spool"), ("tracking_limit", "flow_residual"), duration_s=6.0),
    Row("supply pressure lost", "detect", _f("supply_loss", pressure_pa=2e6), ("supply_collapse",)),
    Row("P1/P2 swapped", "detect", _f("swapped", channel="p1", other="p2"), ("model_residual", "flow_residual"),
        description="a cable on the wrong port: well-formed, fresh, in range (issue 20)"),
    Row("encoder reversed", "detect", _f("inverted", channel="q"), ("flow_residual", "model_residual")),
    Row("load +20 %", "ride", _f("load_change", factor=1.2),
        description="a payload within what the model allows: a disturbance, not a fault"),
    Row("emulator killed", "detect", _f("emulator_killed"), ("sensor_timeout",)),
    Row("controller killed", "emulator", bus_proxy="kill",
        description="the controller's frames stop: the emulator's watchdog takes the valve to neutral"),
    Row("ENOBUFS, transient", "ride", bus_proxy="enobufs_once"),
    Row("ENOBUFS, persistent", "detect", (), ("transport_error",), bus_proxy="enobufs"),
    Row("CANopen: heartbeat loss", "detect", _f("heartbeat_loss", node="p2"), ("device_fault",),
        protocol="canopen"),
    Row("CANopen: EMCY", "detect", _f("emcy", node="encoder", code=0x8120), ("device_fault",),
        protocol="canopen"),
    Row("CANopen: node to PRE-OPERATIONAL", "detect", _f("nmt_preop", node="p1"), ("device_fault",),
        protocol="canopen"),
    Row("CANopen: SDO abort at bring-up", "bring_up", (), ("ConfigurationError",), protocol="canopen",
        rig_edit=("{ index = 0x6042, subindex = 0, value = 1 }", "{ index = 0x6042, subindex = 0, value = 2 }")),
)


#: The subset over the python-can-remote hub: the emulator a second process (``plant-emulator
#: --faults``), killed for real, and the hub itself dying (``hil faults --hub``).
HUB_ROWS: tuple[Row, ...] = (
    Row("hub: dropout all", "detect", _f("dropout", channel="all"), ("sensor_timeout",), protocol="hub",
        duration_s=2.0),
    Row("hub: bad CRC, single", "ride", _f("bad_crc", message="ArmEncoder", count=1), protocol="hub",
        duration_s=1.0),
    Row("hub: emulator process killed (SIGKILL)", "detect", (), ("sensor_timeout",), protocol="hub",
        duration_s=5.0, bus_proxy="kill_emulator"),
    Row("hub: the hub dies", "detect", (), ("transport_error", "sensor_timeout"), protocol="hub",
        duration_s=5.0, bus_proxy="kill_hub"),
)


def write_schedule(path: Path, faults: Sequence[Fault]) -> Path:
    """A schedule as the TOML ``load_fault_schedule`` reads (what a hub row gives its emulator)."""
    lines = []
    for f in faults:
        lines.append("[[fault]]")
        lines.append(f"start_s = {f.start_s!r}")
        if math.isfinite(f.duration_s):
            lines.append(f"duration_s = {f.duration_s!r}")
        lines.append(f'kind = "{f.kind}"')
        for key, value in f.params.items():
            lines.append(f'{key} = "{value}"' if isinstance(value, str) else f"{key} = {value!r}")
        lines.append("")
    path.write_text("\n".join(lines))
    return path


def run_hub_row(row: Row, out: Path, *, telemetry: bool = True) -> RowResult:
    """One hub row: the hub and the emulator as processes (``plant-emulator --faults``), the
    controller here, the paper scenario; ``kill_emulator`` / ``kill_hub`` SIGKILL that process
    1.5 s of wall time into the run."""
    import signal
    import subprocess
    import sys
    import threading

    from hil.can.busconfig import open_bus, safe_shutdown
    from hil.can.hub import HUB_HOST, child_env, free_port, stop_process, wait_for_port
    from hil.can.native.links import controller_can_filters
    from hil.node.run import run_controller_node

    out.mkdir(parents=True, exist_ok=True)
    options = NodeOptions(mode="lockstep", duration_s=row.duration_s, out=out, rt_priority=None,
                          lockstep_timeout_s=0.5, startup_timeout_s=20.0, no_rrd=not telemetry)
    period = load_paper_scenario().timing.control_period_s
    start = time.monotonic()
    port = free_port()
    url = f"ws://{HUB_HOST}:{port}/"
    hub_log, emu_log = open(out / "hub.log", "wb"), open(out / "emulator.log", "wb")
    hub = subprocess.Popen([sys.executable, "-m", "hil.can.hub_server", "-i", "virtual", "-H", HUB_HOST, "-p", str(port)],
                           stdout=hub_log, stderr=subprocess.STDOUT, env=child_env())
    emu = bus = None
    try:
        wait_for_port(port, 15.0, hub)
        cmd = [sys.executable, "-m", "plant_emulator", "--mode", "lockstep", "-i", "remote", "-c", url,
               "--eps", "1e-5", "--valve-mode", "backlash", "--command-timeout-s", "2"]
        if row.faults:
            cmd += ["--faults", str(write_schedule(out / "faults.toml", row.faults))]
        emu = subprocess.Popen(cmd, stdout=emu_log, stderr=subprocess.STDOUT, env=child_env())
        victim = {"kill_emulator": emu, "kill_hub": hub}.get(row.bus_proxy or "")
        bus = open_bus({"interface": "remote", "channel": url}, can_filters=controller_can_filters())
        if victim is not None:
            threading.Timer(1.5, lambda: victim.send_signal(signal.SIGKILL)).start()
        result = run_controller_node(bus, options, emit=lambda text: None)
    finally:
        safe_shutdown(bus)
        for proc in (emu, hub):
            if proc is not None:
                stop_process(proc)
        hub_log.close()
        emu_log.close()
    wall = time.monotonic() - start
    return _evaluate(row, result, {}, 1, period, telemetry, wall)


def matrix_scenario() -> Scenario:
    """The paper's scenario with sensor noise: 2e-6 rad on q, 2e-5 rad/s on dq, 2e-4 rad/s^2
    on ddq, 5 kPa on the pressures (a frozen channel must be distinguishable from a still one)."""
    paper = load_paper_scenario()
    sensors = dataclasses.replace(paper.sensors, angle_noise_rad=2e-6, rate_noise_rad_s=2e-5,
                                  accel_noise_rad_s2=2e-4, pressure_noise_pa=5e3, seed=7)
    return dataclasses.replace(paper, sensors=sensors)


class _ProxyBus(can.BusABC):
    """Between the controller and its bus: ``kill`` drops its frames from a plant time on,
    ``enobufs*`` fails its sends with ENOBUFS (python-can's CanOperationError, errno 105)."""

    def __init__(self, bus: can.BusABC, mode: str, armed: Callable[[], bool]) -> None:
        self._bus, self._mode, self._armed = bus, mode, armed
        self._failures_left = 3 if mode == "enobufs_once" else math.inf
        self.channel_info = f"{bus.channel_info} behind a fault proxy ({mode})"
        self.dropped = 0
        self.refused = 0
        super().__init__(channel=None)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._armed():
            if self._mode == "kill":
                self.dropped += 1
                return
            if self._failures_left > 0:
                self._failures_left -= 1
                self.refused += 1
                raise can.CanOperationError("Failed to transmit: No buffer space available", 105)
        self._bus.send(msg, timeout)

    def _recv_internal(self, timeout: float | None):
        return self._bus._recv_internal(timeout)

    def recv(self, timeout: float | None = None):
        return self._bus.recv(timeout)

    def shutdown(self) -> None:
        super().shutdown()
        self._bus.shutdown()


@dataclass
class RowResult:
    """One row of the table."""

    name: str
    expect: str
    detected: bool
    reason: str | None
    latency_periods: int | None
    safe_in_same_period: bool | None
    neutral_after_s: float | None
    can_log_complete: bool
    telemetry_complete: bool | None
    exit_status: int
    injected: int
    counted: int
    """What the controller's link counted of it (frames rejected, incomplete sets, send retries)."""
    ok: bool
    problems: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    run_directory: str = ""

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _commands(frames: list[can.Message]) -> list[tuple[int, str, float]]:
    """(tick, mode, time) of every ValveCommand in a log."""
    out = []
    db = protocol.database()
    message = db.get_message_by_frame_id(VALVE_COMMAND_ID)
    for f in frames:
        if f.arbitration_id != VALVE_COMMAND_ID or f.is_error_frame:
            continue
        try:
            d = message.decode(bytes(f.data), decode_choices=True)
        except Exception:           # a corrupt frame in the log: not a command
            continue
        out.append((int(d["tick"]), str(d["mode"]), f.timestamp))
    return out


def run_row(row: Row, out: Path, scenario: Scenario, *, telemetry: bool = True) -> RowResult:
    """Run one row (see the module docstring) in ``out/<row>``."""
    out.mkdir(parents=True, exist_ok=True)
    rig = None
    if row.protocol == "canopen":
        rig = shipped_rig_path()
        if row.rig_edit is not None:
            shutil.copytree(rig.parent / "eds", out / "eds", dirs_exist_ok=True)
            text = rig.read_text()
            old, new = row.rig_edit
            edited = out / "rig.toml"
            edited.write_text(text.replace(old, new))
            rig = edited
    period = scenario.timing.control_period_s
    options = NodeOptions(mode="lockstep", duration_s=row.duration_s, out=out, rt_priority=None,
                          lockstep_timeout_s=0.25, startup_timeout_s=5.0, no_rrd=not telemetry, rig=rig)
    emulator: list[Any] = []
    proxy: list[_ProxyBus] = []

    def armed() -> bool:
        return bool(emulator) and emulator[0].plant.t >= INJECT_S

    def wrap(bus: can.BusABC) -> can.BusABC:
        p = _ProxyBus(bus, row.bus_proxy, armed)
        proxy.append(p)
        return p

    start = time.monotonic()
    problems: list[str] = []
    try:
        result = run_demo(options, emit=lambda text: None, faults=schedule(*row.faults), scenario=scenario,
                          command_timeout_s=0.3, wrap_controller_bus=wrap if row.bus_proxy else None,
                          on_emulator=emulator.append)
    except ArcHilError as exc:
        wall = time.monotonic() - start
        name = type(exc).__name__
        ok = row.expect == "bring_up" and name in row.reasons
        rundirs = sorted(p for p in out.iterdir() if p.is_dir() and (p / "can.blf").exists())
        log_ok = bool(rundirs) and _blf_readable(rundirs[-1] / "can.blf")
        if not log_ok:
            problems.append("no readable can.blf")
        if not ok:
            problems.append(f"refused to start: {name}: {exc}")
        return RowResult(row.name, row.expect, True, name, None, None, None, log_ok, None, 2,
                         0, 0, ok and log_ok, problems, wall, str(rundirs[-1]) if rundirs else "")
    wall = time.monotonic() - start
    emu = result.metrics.get("emulator", {})
    injected = sum(emu.get("faults_injected", {}).values())
    if row.bus_proxy and proxy:
        injected += proxy[0].dropped + proxy[0].refused
    return _evaluate(row, result, emu, injected, period, telemetry, wall)


def _evaluate(row: Row, result, emu: dict[str, Any], injected: int, period: float, telemetry: bool,
              wall: float) -> RowResult:
    """A finished row's run against what it expects (see the module docstring)."""
    problems: list[str] = []
    m = result.metrics
    sup = m["supervisor"]
    detected = m["outcome"] == "fault"
    reason = sup["fault_reason"]
    inject_tick = math.ceil(INJECT_S / period - 1e-9)
    fault_t = next((e["t_s"] for e in sup["events"] if e["to_state"] == "fault"), None)
    latency = None if fault_t is None else round(fault_t / period) - inject_tick

    frames = _read_blf(result.rundir.can_log_path)
    log_ok = frames is not None and len(frames) == m["can_log"]["frames"]
    if not log_ok:
        problems.append("can.blf does not hold the frames metrics.json counts")
    tele_ok = None
    if telemetry:
        tele_ok = _telemetry_complete(result.rundir.path / "telemetry.rrd", m["controller_time_s"])
        if not tele_ok:
            problems.append("telemetry.rrd does not read back to the last period")

    safe_same = None
    if detected and frames is not None and fault_t is not None and row.bus_proxy not in ("enobufs", "kill_hub"):
        # (a bus that refuses every frame, or a hub that is gone, carries no safe command either:
        # not asked of those rows)
        k = round(fault_t / period)
        if row.protocol in ("native", "hub"):
            commands = _commands(frames)
            safe_same = (any(tick == k and mode == "safe_stop" for tick, mode, _t in commands)
                         and not any(tick >= k and mode == "normal" for tick, mode, _t in commands))
        else:   # CANopen: the valve's RPDO with control word DISABLED after the last ACTIVE one
            words = [int.from_bytes(bytes(f.data[:2]), "little") for f in frames if f.arbitration_id == 0x201]
            actives = sum(1 for w in words if w == 0x0007)
            safe_same = actives == k and len(words) > k and words[k] == 0x0001
    neutral = None
    events = emu.get("valve_events", []) if row.expect in ("detect", "emulator") else []
    after = [e for e in events if e[1] >= INJECT_S - 1e-9 and e[2] != "active"]
    if after:
        neutral = max(0.0, after[0][1] - INJECT_S)
    elif row.protocol == "canopen" and detected:
        valve = emu.get("devices", {}).get("valve", {})
        neutral = 0.0 if valve.get("valve_state") in ("DISABLED", "FAULT_HOLD") else None

    if row.expect == "detect":
        if not detected:
            problems.append(f"not detected (outcome {m['outcome']})")
        elif reason not in row.reasons:
            problems.append(f"detected as {reason}, expected {'/'.join(row.reasons)}")
        if detected and safe_same is False:
            problems.append("the safe command did not answer the period of the detection")
    elif row.expect == "ride":
        if detected:
            problems.append(f"faulted ({reason}: {sup['operator_message']}) where it should ride through")
        if injected == 0:
            problems.append("the fault never acted")
    elif row.expect == "emulator":
        timeouts = emu.get("command_timeouts", 0)
        if not timeouts:
            problems.append("the emulator's watchdog did not trip")
        if neutral is None:
            problems.append("the valve did not go to neutral")
    link = m["link"]
    counted = int(link.get("total_rejected", 0) + link.get("send_retries", 0) + link.get("incomplete_sets", 0))
    ok = not problems and log_ok and (tele_ok is not False)
    return RowResult(row.name, row.expect, detected, reason, latency, safe_same, neutral, log_ok, tele_ok,
                     result.exit_status, injected, counted, ok, problems, wall, str(result.rundir.path))


def _read_blf(path: Path) -> list[can.Message] | None:
    try:
        with can.LogReader(str(path)) as reader:
            return list(reader)
    except Exception:
        return None


def _blf_readable(path: Path) -> bool:
    return _read_blf(path) is not None


def _telemetry_complete(path: Path, controller_time_s: float) -> bool:
    try:
        entities = read_rrd(path, recover=False)
    except ArcHilError:
        return False
    q = entities.get("/arm/q") or next((e for k, e in entities.items() if k.endswith("/q")), None)
    if q is None:
        times = [float(e.time_s.max()) for e in entities.values() if len(e.time_s)]
        last = max(times, default=-1.0)
    else:
        last = float(q.time_s.max())
    return last >= controller_time_s - 0.01


def format_table(results: Sequence[RowResult]) -> str:
    head = (f"{'fault':<34} {'expect':<8} {'detected':<8} {'reason':<18} {'latency':>7} {'safe':>5} "
            f"{'neutral s':>9} {'acted':>6} {'counted':>7} {'logs':>5} {'exit':>4}  verdict")
    lines = [head, "-" * len(head)]
    for r in results:
        safe = "-" if r.safe_in_same_period is None else ("yes" if r.safe_in_same_period else "NO")
        neutral = "-" if r.neutral_after_s is None else f"{r.neutral_after_s:.4f}"
        latency = "-" if r.latency_periods is None else str(r.latency_periods)
        logs = "ok" if r.can_log_complete and r.telemetry_complete is not False else "NO"
        verdict = "ok" if r.ok else "FAILS: " + "; ".join(r.problems)
        lines.append(f"{r.name:<34} {r.expect:<8} {'yes' if r.detected else 'no':<8} {r.reason or '-'!s:<18} "
                     f"{latency:>7} {safe:>5} {neutral:>9} {r.injected:>6} {r.counted:>7} {logs:>5} "
                     f"{r.exit_status:>4}  {verdict}")
    n_ok = sum(r.ok for r in results)
    lines.append(f"{n_ok} of {len(results)} rows as they should be "
                 f"({len({r.name.split(',')[0] for r in results})} fault kinds)")
    return "\n".join(lines)


def _row_directory(out: Path, i: int, row: Row) -> Path:
    name = row.name.replace(' ', '-').replace(',', '').replace(':', '').replace('(', '').replace(')', '')
    return out / f"{i:02d}-{name}"


def _run_one(row: Row, where: Path, with_telemetry: bool, scenario: Scenario | None = None) -> RowResult:
    """One row (a hub row over the hub); in a worker process of ``jobs > 1`` too."""
    if row.protocol == "hub":
        return run_hub_row(row, where, telemetry=with_telemetry)
    return run_row(row, where, scenario if scenario is not None else matrix_scenario(),
                   telemetry=with_telemetry)


def run_matrix(out: Path, *, rows: Sequence[Row] = ROWS, telemetry: bool = True, telemetry_every: int = 1,
               emit: Callable[[str], None] = print, jobs: int = 1) -> list[RowResult]:
    """Every row in ``out`` (hub rows with :func:`run_hub_row`); writes ``faults.json`` and
    ``faults.txt``; returns the results in the rows' order. ``telemetry_every``: telemetry on
    every N-th row only (the Rerun worker's start is most of a short row's time).

    ``jobs > 1`` runs the rows in that many worker processes (spawned: each imports the
    project once), a row a process at a time. Every row is a lockstep run, whose outcome
    does not depend on the host's load, so the rows give what they give one by one; the
    lines are emitted as rows finish.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = [(row, _row_directory(out, i, row), telemetry and i % telemetry_every == 0)
             for i, row in enumerate(rows)]

    def line(row: Row, r: RowResult) -> str:
        return (f"hil faults: {row.name}: {'ok' if r.ok else 'FAILS: ' + '; '.join(r.problems)} "
                f"({r.wall_s:.1f} s)")

    results: list[RowResult | None] = [None] * len(tasks)
    if jobs <= 1 or len(tasks) <= 1:
        scenario = matrix_scenario()
        for i, (row, where, with_telemetry) in enumerate(tasks):
            results[i] = _run_one(row, where, with_telemetry, scenario)
            emit(line(row, results[i]))
    else:
        import concurrent.futures
        import multiprocessing

        context = multiprocessing.get_context("spawn")     # no fork of a process with threads
        with concurrent.futures.ProcessPoolExecutor(max_workers=min(jobs, len(tasks)),
                                                    mp_context=context) as pool:
            futures = {pool.submit(_run_one, row, where, with_telemetry): i
                       for i, (row, where, with_telemetry) in enumerate(tasks)}
            for future in concurrent.futures.as_completed(futures):
                i = futures[future]
                results[i] = future.result()
                emit(line(tasks[i][0], results[i]))
    done = [r for r in results if r is not None]
    (out / "faults.json").write_text(json.dumps([r.as_dict() for r in done], indent=2) + "\n")
    table = format_table(done)
    (out / "faults.txt").write_text(table + "\n")
    return done
