"""The whole HIL loop in one process (``hil demo``): the emulator node beside the controller node.

The plant-emulator node runs in a thread and the controller node in the calling thread,
over python-can's ``virtual`` interface (a private channel), or over a bus given by its
python-can settings (``bus_config``: e.g. vcan0, each node on its own socket, the frames
through the kernel). Lockstep by default: the
result reproduces the offline run. The run directory (``can.blf``, ``metrics.json``,
``summary.txt``) is written under ``options.out``, with the emulator's statistics added to
``metrics.json``.
"""

from __future__ import annotations

import threading
import uuid
from collections.abc import Callable
from typing import Any

import can

from hil.can.busconfig import DEAD_PEER_S, open_bus, safe_shutdown
from hil.can.canopen.links import rig_can_filters
from hil.can.canopen.rig import load_rig
from hil.can.native.links import controller_can_filters
from controller.params import Scenario
from hil.errors import TransportError
from hil.node.options import NodeOptions, node_scenario
from plant_emulator.faults import FaultSchedule
from hil.node.run import NodeResult, prepare_controller_node, run_controller_node


#: Real time in one process: the emulator's valve watchdog [s of wall time].
ONE_PROCESS_COMMAND_TIMEOUT_S = 0.5


def run_demo(options: NodeOptions, *, stop_event: threading.Event | None = None,
             command_timeout_s: float | None = None, emit=print, faults: FaultSchedule | None = None,
             scenario: Scenario | None = None,
             wrap_controller_bus: Callable[[can.BusABC], can.BusABC] | None = None,
             on_emulator: Callable[[object], None] | None = None,
             emulator_scenario: Scenario | None = None, controller: Any | None = None,
             bus_config: dict[str, Any] | None = None) -> NodeResult:
    """Emulator thread + controller over a private ``virtual`` channel; returns the NodeResult.

    ``bus_config`` (python-can settings, :func:`hil.can.busconfig.open_bus`) puts both nodes
    on that bus instead, each with its own connection and filters (``hil demo -i socketcan
    -c vcan0``). The bus must carry nothing else of the two nodes' IDs.

    ``command_timeout_s`` is the emulator's valve watchdog (wall time); by default the
    dead-peer :data:`~hil.can.busconfig.DEAD_PEER_S` in lockstep (a busy or stopped host
    changes nothing in a lockstep run) and :data:`ONE_PROCESS_COMMAND_TIMEOUT_S` in real
    time (in one process the controller shares the interpreter with the emulator, so a
    little more than a real valve's 0.1 s keeps a scheduling hiccup from tripping it).

    ``faults`` is the emulator's fault schedule (:mod:`plant_emulator.faults`); ``scenario``
    replaces the options' scenario file on both sides; ``wrap_controller_bus`` puts a proxy
    between the controller and its bus (``hil faults``: a controller killed, a full transmit
    queue); ``on_emulator`` is called with the emulator node before it starts.
    ``emulator_scenario`` is the truth the emulator plays where it is not the controller's
    scenario (an arm or valve not quite the file's, another sensor seed); ``controller`` runs
    instead of the options' law (:func:`~hil.node.run.prepare_controller_node`).
    """
    from plant_emulator.node import EmulatorNode, receive_filters

    if command_timeout_s is None:
        command_timeout_s = DEAD_PEER_S if options.mode == "lockstep" else ONE_PROCESS_COMMAND_TIMEOUT_S
    stop = stop_event if stop_event is not None else threading.Event()
    scenario = node_scenario(options) if scenario is None else scenario.with_valve(options.eps_m,
                                                                                   options.valve_mode)
    truth = scenario if emulator_scenario is None else emulator_scenario.with_valve(options.eps_m,
                                                                                 options.valve_mode)
    channel = f"hil-demo-{uuid.uuid4().hex[:8]}"

    def bus(filters: list[dict] | None) -> can.BusABC:
        if bus_config is None:
            return can.Bus(interface="virtual", channel=channel, can_filters=filters)
        return open_bus(bus_config, can_filters=filters)

    period_s = options.period_s if options.mode == "lockstep" else None
    rig = load_rig(options.rig) if options.rig is not None else None
    if rig is not None:
        emulator_filters, controller_filters = None, rig_can_filters(rig)
    else:
        emulator_filters, controller_filters = receive_filters(), controller_can_filters()
    emulator_bus = bus(emulator_filters)
    try:
        controller_bus = bus(controller_filters)
    except BaseException:
        safe_shutdown(emulator_bus)
        raise
    if rig is not None:
        from plant_emulator.rig import RigEmulatorNode

        node = RigEmulatorNode(emulator_bus, truth, rig, mode=options.mode,
                               period_s=period_s if options.mode == "lockstep" else 1.0 / options.rate_hz,
                               rpdo_timeout_s=command_timeout_s, faults=faults)
    else:
        node = EmulatorNode(emulator_bus, truth, mode=options.mode, period_s=period_s,
                            sensor_rate_hz=options.rate_hz, command_timeout_s=command_timeout_s,
                            faults=faults)
    if on_emulator is not None:
        on_emulator(node)
    if wrap_controller_bus is not None:
        controller_bus = wrap_controller_bus(controller_bus)
    emulator_stop = threading.Event()
    errors: list[BaseException] = []

    def serve() -> None:
        try:
            node.run(emulator_stop)
        except BaseException as exc:  # reported after the controller stops
            errors.append(exc)

    # The node first (its telemetry worker takes a second or two to start), then the plant.
    try:
        prepared = prepare_controller_node(options, emit=emit, scenario=scenario, controller=controller)
    except BaseException:
        safe_shutdown(controller_bus)
        safe_shutdown(emulator_bus)
        raise
    thread = threading.Thread(target=serve, name="plant-emulator", daemon=True)
    thread.start()
    try:
        result = run_controller_node(controller_bus, options, stop_event=stop, emit=emit,
                                     extra_metrics={"demo": {"channel": channel if bus_config is None
                                                             else str(bus_config.get("channel"))}},
                                     prepared=prepared)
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
    if options.rig is not None:
        result.metrics["demo"]["rig"] = str(options.rig)
    result.rundir.write_metrics(result.metrics)
    return result
