"""``plant-emulator`` / ``python -m plant_emulator``: the truth plant behind the CAN bus.

Runs :class:`plant_emulator.node.emulator.EmulatorNode` until stopped: SIGINT or SIGTERM ends it
cleanly (log closed, bus shut down, exit status 0), as does ``--duration-s``. Errors the
toolkit raises on purpose (a bad scenario or option, a bus that cannot be opened) end it
with a one-line message and exit status 2.

Examples::

    plant-emulator -i virtual -c hil                         # lockstep (in-process bus only)
    python -m can_remote -i virtual -H 127.0.0.1 -p 54701    # a hub for two processes
    plant-emulator --mode realtime -i remote -c ws://127.0.0.1:54701/ --log emu.blf
    plant-emulator --mode lockstep -i socketcan -c vcan0 --eps 2e-5 --valve-mode deadzone
    plant-emulator --rig hil/rigs/emulated.toml -i remote -c ws://127.0.0.1:54701/   # CANopen devices

With ``--rig FILE`` the emulator is the rig file's CANopen devices instead
(:mod:`plant_emulator.rig`: a CiA 408 valve, a CiA 406 encoder, CiA 404 transducers, each
a ``canopen.LocalNode`` from its EDS); lockstep is then one period per SYNC, and
``--command-timeout-s`` is the valve's RPDO watchdog. The bus defaults to the rig file's
``[bus]``; ``-i``/``-c`` override it.

``--rt-priority N`` (real time) serves in SCHED_FIFO at N, taken once the node is built,
just before it serves: a start-up at SCHED_FIFO (imports, numba's cache, the scenario, a
second or more of CPU) used up the kernel's real-time budget (RT throttling: 0.95 s a
second) and was stopped for the rest of that second, about 50 ms, just after its first
frames. Measured with the priority set from outside at its start (``hil bench-hil``,
native, beside two busy processes): 2 of 5 runs FAULTed on a 52-54 ms gap in the
emulator's frames 50 ms after the controller went active.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
from pathlib import Path

from controller.errors import ArcHilError, ConfigError
from controller.params import VALVE_MODES, Scenario, load_scenario, paper_scenario_path
from hil.can.hub import set_fifo
from hil.can.busconfig import (
    DEAD_PEER_S,
    add_bus_arguments,
    bus_config_from_args,
    open_bus,
    safe_shutdown,
)
from plant_emulator.faults import load_fault_schedule
from plant_emulator.node import (
    FAULT_RECOVERY_POLICIES,
    TIMING_MODES,
    EmulatorNode,
    receive_filters,
)

PROG = "plant-emulator"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Hydraulic-arm truth plant as a CAN node: answers valve commands with sensor "
                    "frames, in lockstep (one control period per command) or in real time.")
    parser.add_argument("--scenario", type=Path, default=None,
                        help=f"scenario TOML file (default: the shipped {paper_scenario_path().name})")
    parser.add_argument("--case", help="study case whose valve (mode, first eps) the truth valve takes")
    parser.add_argument("--eps", type=float, metavar="M", help="truth valve epsilon in metres")
    parser.add_argument("--valve-mode", choices=VALVE_MODES, help="truth valve: underlap or overlap")
    parser.add_argument("--mode", choices=sorted(TIMING_MODES), default="lockstep",
                        help="timing mode (default lockstep)")
    parser.add_argument("--period-s", type=float, help="control period in s (default: the scenario's)")
    parser.add_argument("--sensor-rate-hz", type=float, default=1000.0,
                        help="real time: sensor frame rate (default 1000)")
    parser.add_argument("--command-timeout-s", type=float, default=None,
                        help="valve to neutral and fault after this long without a command "
                             "(wall clock; default 0.1 in real time, a real valve's, and the "
                             f"dead-peer {DEAD_PEER_S:g} s in lockstep; 'inf' disables)")
    parser.add_argument("--republish-s", type=float, default=0.05,
                        help="lockstep: re-send the waiting sample set this often (default 0.05)")
    parser.add_argument("--fault-recovery", choices=FAULT_RECOVERY_POLICIES, default="fault_reset",
                        help="what clears a valve fault: a fault_reset command (default) or also enable")
    parser.add_argument("--log", type=Path, metavar="PATH",
                        help="CAN log of every frame sent and received (.blf, .asc, .log, ...)")
    parser.add_argument("--duration-s", type=float, help="stop after this much plant time")
    parser.add_argument("--faults", type=Path, metavar="FILE",
                        help="inject the faults of this schedule (TOML [[fault]] entries: start_s, "
                             "duration_s, kind, parameters; see plant_emulator/faults.py)")
    parser.add_argument("--rt-priority", type=int, default=0, metavar="N",
                        help="real time: serve in SCHED_FIFO at priority N, taken once the node "
                             "is built (needs CAP_SYS_NICE; default 0: normal scheduling)")
    parser.add_argument("--rig", type=Path, metavar="FILE",
                        help="be the CANopen devices of this rig file (hil/rigs/emulated.toml) "
                             "instead of the native protocol's emulator node")
    add_bus_arguments(parser)
    return parser


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario with the truth valve the options ask for.

    Raises:
        ConfigError: unreadable scenario, unknown case, or a negative epsilon.
    """
    scenario = load_scenario(args.scenario if args.scenario is not None else paper_scenario_path())
    eps, mode = scenario.valve.eps_m, scenario.valve.mode
    if args.case is not None:
        case = scenario.case(args.case)
        eps, mode = case.eps_m[0], case.valve_mode
    if args.eps is not None:
        eps = args.eps
    if args.valve_mode is not None:
        mode = args.valve_mode
    if not (math.isfinite(eps) and eps >= 0.0):
        raise ConfigError(f"--eps must be a finite width >= 0 m, got {eps!r}")
    return scenario.with_valve(eps, mode)


def main(argv: list[str] | None = None) -> int:
    """Run the emulator node; returns the exit status."""
    args = build_parser().parse_args(argv)
    stop = threading.Event()
    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[signum] = signal.signal(signum, lambda _sig, _frame: stop.set())
        except ValueError:  # not the main thread (main() called from a test's thread)
            pass
    bus = None
    try:
        scenario = scenario_from_args(args)
        config = bus_config_from_args(args)
        faults = load_fault_schedule(args.faults) if args.faults is not None else None
        if args.rig is not None:
            return _run_rig(args, scenario, config, stop, faults)
        bus = open_bus(config, can_filters=receive_filters())
        with EmulatorNode(bus, scenario, mode=args.mode, period_s=args.period_s,
                          sensor_rate_hz=args.sensor_rate_hz,
                          command_timeout_s=args.command_timeout_s, republish_s=args.republish_s,
                          log_path=args.log, fault_recovery=args.fault_recovery, faults=faults) as node:
            valve = scenario.valve
            print(f"{PROG}: {node.mode}, period {node.period_s * 1e3:g} ms, "
                  f"{valve.mode} valve eps {valve.eps_m:g} m, scenario {scenario.name}, "
                  f"bus {bus.channel_info}"
                  + (f", sensors {node.sensor_rate_hz:g} Hz" if node.mode == "realtime" else "")
                  + (f", log {args.log}" if args.log else "") + _priority_text(args)
                  + "; SIGINT/SIGTERM to stop", flush=True)
            stats = node.run(stop, duration_s=args.duration_s)
        print(f"{PROG}: stopped: {format_stats(stats)}", flush=True)
        return 0
    except ArcHilError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr, flush=True)
        return 2
    finally:
        safe_shutdown(bus)
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _run_rig(args: argparse.Namespace, scenario: Scenario, config: dict, stop: threading.Event,
             faults=None) -> int:
    """``--rig``: the rig file's CANopen devices on the rig's bus (``-i``/``-c`` override it)."""
    from hil.can.canopen.rig import load_rig
    from plant_emulator.rig import RigEmulatorNode

    rig = load_rig(args.rig)
    bus = open_bus({**rig.bus, **config})
    try:
        with RigEmulatorNode(bus, scenario, rig, mode=args.mode, period_s=args.period_s,
                             rpdo_timeout_s=args.command_timeout_s, log_path=args.log,
                             faults=faults) as node:
            print(f"{PROG}: CANopen rig {rig.name}, {node.mode}, period {node.period_s * 1e3:g} ms, "
                  f"nodes " + ", ".join(f"{n.name} {n.node_id}" for n in rig.nodes)
                  + f", bus {bus.channel_info}" + (f", log {args.log}" if args.log else "")
                  + _priority_text(args) + "; SIGINT/SIGTERM to stop", flush=True)
            stats = node.run(stop, duration_s=args.duration_s)
        print(f"{PROG}: stopped: {stats['syncs']} SYNCs, plant t {stats['plant_time_s']:.4f} s, "
              f"frames sent {stats['frames_sent']}, received {stats['frames_received']}, valve "
              f"{stats['devices'].get('valve', {}).get('valve_state', '-')}", flush=True)
        return 0
    finally:
        safe_shutdown(bus)


def _priority_text(args: argparse.Namespace) -> str:
    """Take ``--rt-priority`` now (real time; see the module docstring); what the start line says."""
    if args.mode != "realtime" or not args.rt_priority:
        return ""
    if set_fifo(0, args.rt_priority):                # pid 0: this thread, and those it starts
        return f", SCHED_FIFO {args.rt_priority}"
    return f", SCHED_FIFO {args.rt_priority} refused (needs CAP_SYS_NICE): normal scheduling"


def format_stats(stats: dict) -> str:
    """One line of the node's statistics."""
    rejected = ", ".join(f"{k} {v}" for k, v in stats["commands_rejected"].items() if v) or "none"
    return (f"{stats['ticks']} ticks, plant t {stats['plant_time_s']:.4f} s, "
            f"commands taken {stats['commands_taken']} (rejected {stats['commands_rejected_total']}: "
            f"{rejected}; stale {stats['stale_commands']}), timeouts {stats['command_timeouts']}, "
            f"valve {stats['valve_state']}, republishes {stats['republishes']}, "
            f"missed deadlines {stats['missed_sensor_deadlines']}, "
            f"sensor saturations {stats['sensor_saturations_total']}, "
            f"pressure clamps {stats['pressure_clamps']}, frames logged {stats['log_frames']}")

