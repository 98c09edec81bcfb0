"""``hil demo``: the whole HIL loop in one process, no setup.

The plant-emulator node runs in a thread and the controller node in the main thread, over
python-can's ``virtual`` interface (a private channel), on the paper's Case 1 with
eps = 1e-5 m (backlash), ARCBF. Lockstep by default: the result reproduces the offline
run. The run directory (``can.blf``, ``metrics.json``, ``summary.txt``) is written under
``--out`` and the summary printed.
"""

from __future__ import annotations

import argparse
import threading
import uuid
from pathlib import Path

import can

from hil.busconfig import safe_shutdown
from hil.canlink import controller_can_filters
from hil.commands.run import (
    MODES,
    NodeOptions,
    node_scenario,
    prepare_controller_node,
    run_controller_node,
    stop_on_signals,
)
from hil.errors import TransportError
from hil.telemetry import add_telemetry_arguments


def run_demo(options: NodeOptions, *, stop_event: threading.Event | None = None,
             command_timeout_s: float = 0.5, emit=print):
    """Emulator thread + controller over a private ``virtual`` channel; returns the NodeResult.

    ``command_timeout_s`` is the emulator's valve watchdog (wall time): in one process the
    controller shares the interpreter with the emulator, so a little more than the 0.1 s
    default keeps a scheduling hiccup from tripping it.
    """
    from plant_emulator.node import EmulatorNode, receive_filters

    stop = stop_event if stop_event is not None else threading.Event()
    scenario = node_scenario(options)
    channel = f"hil-demo-{uuid.uuid4().hex[:8]}"
    emulator_bus = can.Bus(interface="virtual", channel=channel, can_filters=receive_filters())
    controller_bus = can.Bus(interface="virtual", channel=channel, can_filters=controller_can_filters())
    emulator_stop = threading.Event()
    errors: list[BaseException] = []
    node = EmulatorNode(emulator_bus, scenario, mode=options.mode,
                        period_s=options.period_s if options.mode == "lockstep" else None,
                        sensor_rate_hz=options.rate_hz, command_timeout_s=command_timeout_s)

    def serve() -> None:
        try:
            node.run(emulator_stop)
        except BaseException as exc:  # reported after the controller stops
            errors.append(exc)

    # The node first (its telemetry worker takes a second or two to start), then the plant.
    try:
        prepared = prepare_controller_node(options, emit=emit)
    except BaseException:
        safe_shutdown(controller_bus)
        safe_shutdown(emulator_bus)
        raise
    thread = threading.Thread(target=serve, name="plant-emulator", daemon=True)
    thread.start()
    try:
        result = run_controller_node(controller_bus, options, stop_event=stop, emit=emit,
                                     extra_metrics={"demo": {"channel": channel}}, prepared=prepared)
    finally:
        if prepared.telemetry is not None:
            prepared.telemetry.close()           # closed by the run; here if it never ran
        emulator_stop.set()
        node.close()
        thread.join(5.0)
        emulator_stats = node.stats
        safe_shutdown(controller_bus)
        safe_shutdown(emulator_bus)
    if errors:
        raise TransportError(f"the emulator thread failed: {errors[0]}") from errors[0]
    result.metrics["emulator"] = emulator_stats
    result.rundir.write_metrics(result.metrics)
    return result


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``demo`` sub-command."""
    parser = subparsers.add_parser(
        "demo", help="controller and plant emulator in one process over the virtual bus",
        description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("runs"), help="root of run directories (default runs)")
    parser.add_argument("--duration-s", type=float, default=20.0,
                        help="controller time to run (default 20, the whole Case 1)")
    parser.add_argument("--mode", choices=MODES, default="lockstep", help="timing mode (default lockstep)")
    add_telemetry_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    options = NodeOptions(mode=args.mode, duration_s=args.duration_s, out=args.out,
                          rt_priority=None, startup_timeout_s=5.0, no_rrd=args.no_rrd,
                          viewer=args.viewer, connect=args.connect, serve_grpc=args.serve_grpc,
                          telemetry_every=args.telemetry_every)
    stop = threading.Event()
    with stop_on_signals(stop):
        result = run_demo(options, stop_event=stop, emit=lambda text: print(text, flush=True))
    return result.exit_status
