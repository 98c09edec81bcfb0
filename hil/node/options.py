"""The controller node's options (those of ``hil run``) as a frozen dataclass, and their parser."""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

from controller.errors import ConfigError
from controller.motion import EXCITATION_CONTROLLER
from controller.params import VALVE_MODES, Scenario, load_paper_scenario, load_scenario
from controller.registry import CONTROLLERS
from hil.can.busconfig import DEAD_PEER_S
from hil.can.native.realtime_link import DRAIN_MODES
from hil.loops.clock import check_core
from hil.loops.guard import POLICIES
from hil.loops.residuals import RESIDUAL_POLICIES
from hil.telemetry import add_telemetry_arguments

MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class NodeOptions:
    """What a controller-node run needs besides the bus (the ``hil run`` options)."""

    mode: str = "lockstep"
    controller: str = "ARCBF"
    case: str = "case1"
    eps_m: float = 1e-5
    valve_mode: str = "backlash"
    duration_s: float = 5.0
    rate_hz: float = 1000.0
    """Real time: loop rate."""
    period_s: float | None = None
    """Lockstep: plant period (default the scenario's)."""
    sensor_timeout_s: float = 0.05
    """Real time: maximum age of a sensor frame."""
    sample_wait: float = 0.25
    """Real time: the synchronous cycle's window, a fraction of the period: a read with no
    sample newer than the last waits this long for one (0: the freshest at once)."""
    lockstep_timeout_s: float = DEAD_PEER_S
    """Lockstep: wall time to wait for a tick before the emulator counts as gone (the
    dead-peer timeout; the emulator re-sends every ~50 ms). A slow or stopped host is not
    a dead peer: the plant waits for the controller in lockstep."""
    startup_timeout_s: float = 10.0
    """How long to wait for the emulator's first frames."""
    scenario: Path | None = None
    out: Path = Path("runs")
    rt_priority: int | None = 50
    """Real time: SCHED_FIFO priority of the loop thread (None/0: normal scheduling)."""
    cpu: int | None = None
    """Real time: the core the loop thread runs on alone (an isolated one on a rig PC); the
    telemetry worker is kept off it. None: wherever the scheduler puts it."""
    drain: str = "poll"
    spin_s: float = 200e-6
    no_rrd: bool = False
    """Telemetry: no ``telemetry.rrd`` in the run directory (it is written by default)."""
    viewer: bool = False
    """Telemetry: spawn the Rerun viewer live."""
    connect: str | None = None
    """Telemetry: stream to a running Rerun viewer or server at this loopback URL."""
    serve_grpc: int | None = None
    """Telemetry: host a Rerun gRPC server on 127.0.0.1 at this port."""
    telemetry_every: int = 1
    """Telemetry: log every N-th period."""
    rig: Path | None = None
    """The rig file (CANopen device profiles); None: the project's native DBC protocol."""
    plausibility: bool = True
    """Refuse samples that cannot be physical (:mod:`hil.loops.plausibility`); False: off."""
    telemetry_full_s: float = 600.0
    """Telemetry: every period for this long, then every 10th (a long run's .rrd stays readable)."""
    can_log_part_mb: float = 100.0
    """The CAN log rotates into parts of this size (MB)."""
    disk_budget_mb: float = 20_000.0
    """The run directory's disk budget (MB): old CAN log parts go first, then the run stops."""
    hold: bool = False
    """Hold the arm where it is at activation instead of the case's trajectory."""
    move_to_deg: float | None = None
    """Move to this angle (deg) with the point-to-point profile at activation, then hold."""
    v_max_deg_s: float | None = None
    """The move's rate limit (deg/s; default half of what the valve gives)."""
    a_max_deg_s2: float | None = None
    """The move's acceleration limit (deg/s^2; default half of what the cylinder gives)."""
    j_max_deg_s3: float | None = None
    """The move's jerk limit (deg/s^3; default 10 times the acceleration limit per second)."""
    motion: Path | None = None
    """A motion file instead of the case's trajectory: a .csv table or a .toml sequence."""
    excite: bool = False
    """The identification excitation (``hil excite``'s motion) instead of the case's trajectory."""
    fallback: str = "pid"
    """The controller guard's policy (:data:`hil.loops.guard.POLICIES`): hand the valve to the
    PID bumplessly, hold the spool in neutral, fault, only watch, or no guard."""
    residuals: str = "fault"
    """The residual monitor's policy (:data:`hil.loops.residuals.RESIDUAL_POLICIES`): FAULT
    with the safe command at an alarm, only watch, or no monitor."""

    def check(self) -> None:
        """Raises ConfigError on an unusable option."""
        if self.mode not in MODES:
            raise ConfigError(f"--mode must be one of {MODES}, got {self.mode!r}")
        if self.valve_mode not in VALVE_MODES:
            raise ConfigError(f"--valve-mode must be one of {VALVE_MODES}, got {self.valve_mode!r}")
        if not (math.isfinite(self.eps_m) and self.eps_m >= 0.0):
            raise ConfigError(f"--eps must be a finite width >= 0 m, got {self.eps_m!r}")
        for name in ("duration_s", "rate_hz", "sensor_timeout_s", "lockstep_timeout_s",
                     "startup_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"--{name.replace('_', '-')} must be > 0, got {value!r}")
        if not (math.isfinite(self.sample_wait) and 0.0 <= self.sample_wait < 1.0):
            raise ConfigError(f"--sample-wait must be a fraction of the period in [0, 1), got {self.sample_wait!r}")
        if self.period_s is not None and not (math.isfinite(self.period_s) and self.period_s > 0.0):
            raise ConfigError(f"--period-s must be > 0, got {self.period_s!r}")
        for name in ("can_log_part_mb", "disk_budget_mb", "telemetry_full_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"--{name.replace('_', '-')} must be > 0, got {value!r}")
        if self.fallback not in POLICIES:
            raise ConfigError(f"--fallback must be one of {POLICIES}, got {self.fallback!r}")
        if self.residuals not in RESIDUAL_POLICIES:
            raise ConfigError(f"--residuals must be one of {RESIDUAL_POLICIES}, got {self.residuals!r}")
        if self.cpu is not None:
            if self.mode != "realtime":
                raise ConfigError("--cpu pins the real-time loop: give it with --mode realtime")
            check_core(self.cpu)
        if self.drain not in DRAIN_MODES:
            raise ConfigError(f"--drain must be one of {DRAIN_MODES}, got {self.drain!r}")
        motions = [name for name, given in (("--hold", self.hold), ("--move-to", self.move_to_deg is not None),
                                            ("--motion", self.motion is not None),
                                            ("--excite", self.excite)) if given]
        if len(motions) > 1:
            raise ConfigError(f"{' and '.join(motions)}: give one motion")
        limits = [v for v in (self.v_max_deg_s, self.a_max_deg_s2, self.j_max_deg_s3) if v is not None]
        if limits and self.move_to_deg is None:
            raise ConfigError("--v-max, --a-max and --j-max go with --move-to")


def node_scenario(options: NodeOptions) -> Scenario:
    """The scenario of a run, with the truth valve of the options."""
    scenario = load_scenario(options.scenario) if options.scenario else load_paper_scenario()
    return scenario.with_valve(options.eps_m, options.valve_mode)


def add_node_arguments(parser: argparse.ArgumentParser, defaults: NodeOptions = NodeOptions()) -> None:
    """The controller-node options shared by ``hil run`` and ``hil bench-hil``."""
    d = defaults
    parser.add_argument("--mode", choices=MODES, default=d.mode, help=f"timing mode (default {d.mode})")
    parser.add_argument("--controller", default=None, choices=sorted(CONTROLLERS),
                        help=f"control law (default {d.controller}; with --excite, {EXCITATION_CONTROLLER}: "
                             "before identification the model-based laws are not to be trusted)")
    parser.add_argument("--case", default=d.case, help=f"study case (default {d.case})")
    parser.add_argument("--eps", type=float, default=d.eps_m, metavar="M",
                        help=f"valve epsilon in metres (default {d.eps_m:g}); the emulator must match")
    parser.add_argument("--valve-mode", choices=VALVE_MODES, default=d.valve_mode,
                        help=f"valve underlap or overlap (default {d.valve_mode})")
    parser.add_argument("--duration-s", type=float, default=d.duration_s,
                        help=f"controller time to run (default {d.duration_s:g})")
    parser.add_argument("--rate-hz", type=float, default=d.rate_hz,
                        help=f"real time: loop rate (default {d.rate_hz:g})")
    parser.add_argument("--period-s", type=float, default=d.period_s,
                        help="lockstep: plant period (default: the scenario's control period)")
    parser.add_argument("--sensor-timeout-s", type=float, default=d.sensor_timeout_s,
                        help=f"real time: safe state when a sensor frame is older (default {d.sensor_timeout_s:g})")
    parser.add_argument("--sample-wait", type=float, default=d.sample_wait, metavar="FRACTION",
                        help="real time: a read with no sample newer than the last waits this "
                             "fraction of the period for one, the synchronous cycle (default "
                             f"{d.sample_wait:g}; 0: take the freshest at once)")
    parser.add_argument("--lockstep-timeout-s", type=float, default=d.lockstep_timeout_s,
                        help=f"lockstep: safe state when a tick does not come within this wall time, "
                             f"a dead peer (default {d.lockstep_timeout_s:g})")
    parser.add_argument("--startup-timeout-s", type=float, default=d.startup_timeout_s,
                        help=f"wait this long for the emulator's first frames (default {d.startup_timeout_s:g})")
    parser.add_argument("--scenario", type=Path, default=d.scenario,
                        help="scenario TOML file (default: the shipped paper scenario)")
    parser.add_argument("--out", type=Path, default=d.out, help=f"root of run directories (default {d.out})")
    parser.add_argument("--rt-priority", type=int, default=d.rt_priority, metavar="N",
                        help=f"real time: SCHED_FIFO priority of the loop thread, 0 for none "
                             f"(default {d.rt_priority}; needs CAP_SYS_NICE, else normal priority)")
    parser.add_argument("--cpu", type=int, default=d.cpu, metavar="N",
                        help="real time: run the loop thread on core N alone (an isolated core on "
                             "a rig PC: isolcpus, hil doctor); the telemetry worker is kept off it "
                             "(default: no pinning)")
    parser.add_argument("--drain", choices=DRAIN_MODES, default=d.drain,
                        help="real time: take frames with recv(timeout=0) in the loop (poll, default) "
                             "or from a python-can Notifier thread")
    parser.add_argument("--spin-s", type=float, default=d.spin_s,
                        help=f"real time: busy-wait this last part of each period (default {d.spin_s:g})")
    parser.add_argument("--rig", type=Path, default=d.rig, metavar="FILE",
                        help="speak CANopen to the devices of this rig file (hil/rigs/emulated.toml "
                             "is the emulator's); default: the native DBC protocol")
    parser.add_argument("--telemetry-full-s", type=float, default=d.telemetry_full_s, metavar="S",
                        help=f"telemetry: every period for this long, then every 10th "
                             f"(default {d.telemetry_full_s:g} s)")
    parser.add_argument("--can-log-part-mb", type=float, default=d.can_log_part_mb, metavar="MB",
                        help=f"rotate the CAN log into parts of this size (default {d.can_log_part_mb:g} MB)")
    parser.add_argument("--disk-budget-mb", type=float, default=d.disk_budget_mb, metavar="MB",
                        help=f"the run directory's disk budget: the oldest CAN log parts are deleted "
                             f"beyond it, then the run stops (default {d.disk_budget_mb:g} MB)")
    parser.add_argument("--fallback", choices=POLICIES, default=d.fallback,
                        help="what the controller guard does when the law goes wrong (a limit cycle, "
                             "sustained saturation, an adaptation pinned at a bound): pid (default: "
                             "the PID takes over bumplessly), hold (spool to neutral), fault, watch "
                             "(log only), off (no guard)")
    parser.add_argument("--residuals", choices=RESIDUAL_POLICIES, default=d.residuals,
                        help="the model-residual monitor (the force balance of eq. 5, the chamber's "
                             "flow balance): fault (default: FAULT with the safe command when the rig "
                             "does not do what the model says: P1/P2 swapped, a wrong scale, a reversed "
                             "encoder, a lag), watch (log only), off")
    parser.add_argument("--no-plausibility", action="store_true",
                        help="do not check samples for plausibility (angle steps, pressure range, "
                             "frozen channels, supply collapse, tracking limit)")
    motion = parser.add_argument_group("motion (instead of the case's trajectory)")
    motion.add_argument("--hold", action="store_true",
                        help="hold the arm where it is when the controller is activated")
    motion.add_argument("--move-to", type=float, default=None, metavar="DEG",
                        help="move to this angle at activation (jerk-limited, smooth to the third "
                             "derivative), then hold")
    motion.add_argument("--v-max", type=float, default=None, metavar="DEG_S",
                        help="--move-to's rate limit (default: half of what the valve gives)")
    motion.add_argument("--a-max", type=float, default=None, metavar="DEG_S2",
                        help="--move-to's acceleration limit (default: half of what the cylinder gives)")
    motion.add_argument("--j-max", type=float, default=None, metavar="DEG_S3",
                        help="--move-to's jerk limit (default: 10/s times the acceleration limit)")
    motion.add_argument("--motion", type=Path, default=None, metavar="FILE",
                        help="a motion file: a .csv table (t_s, q_deg) or a .toml sequence of moves, "
                             "holds and tables (hil/loops/motion_files.py)")
    motion.add_argument("--excite", action="store_true",
                        help="the excitation for hil identify: a move to the middle of the workspace, "
                             "then a multi-sine within the valve's and the cylinder's limits")
    add_telemetry_arguments(parser)


def options_from_args(args: argparse.Namespace) -> NodeOptions:
    excite = getattr(args, "excite", False)
    controller = args.controller or (EXCITATION_CONTROLLER if excite else NodeOptions.controller)
    return NodeOptions(mode=args.mode, controller=controller, case=args.case, eps_m=args.eps,
                       valve_mode=args.valve_mode, duration_s=args.duration_s, rate_hz=args.rate_hz,
                       period_s=args.period_s, sensor_timeout_s=args.sensor_timeout_s,
                       sample_wait=args.sample_wait, lockstep_timeout_s=args.lockstep_timeout_s,
                       startup_timeout_s=args.startup_timeout_s, scenario=args.scenario, out=args.out,
                       rt_priority=args.rt_priority or None, cpu=args.cpu, drain=args.drain,
                       spin_s=args.spin_s, no_rrd=args.no_rrd, viewer=args.viewer, connect=args.connect,
                       serve_grpc=args.serve_grpc, telemetry_every=args.telemetry_every,
                       rig=getattr(args, "rig", None),
                       plausibility=not getattr(args, "no_plausibility", False),
                       can_log_part_mb=getattr(args, "can_log_part_mb", NodeOptions.can_log_part_mb),
                       telemetry_full_s=getattr(args, "telemetry_full_s", NodeOptions.telemetry_full_s),
                       disk_budget_mb=getattr(args, "disk_budget_mb", NodeOptions.disk_budget_mb),
                       hold=getattr(args, "hold", False), move_to_deg=getattr(args, "move_to", None),
                       v_max_deg_s=getattr(args, "v_max", None), a_max_deg_s2=getattr(args, "a_max", None),
                       j_max_deg_s3=getattr(args, "j_max", None), motion=getattr(args, "motion", None),
                       excite=getattr(args, "excite", False),
                       fallback=getattr(args, "fallback", NodeOptions.fallback),
                       residuals=getattr(args, "residuals", NodeOptions.residuals))
