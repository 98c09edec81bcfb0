"""The vcan tier: python-can's ``socketcan`` interface on a real ``vcan0``.

Run where vcan0 exists (natively, or inside the VM of ``tools/vcan_vm.py`` through
``test_in_vm.py``; see ``conftest.py``):

* the controller node (``hil run``) and the plant emulator (``python -m plant_emulator``)
  as two processes in lockstep over vcan0, against the offline run of the same case; the
  CANopen pair (``hil demo --rig -i socketcan -c vcan0``) likewise, in one process;
* kernel-side CAN filters (``CAN_RAW_FILTER``) on the receivers;
* heartbeats from the kernel's broadcast manager (``send_periodic`` on socketcan);
* CAN error frames, which vcan carries, counted and never returned by the receivers.

Files that must survive a test (logs, the run directory, timings) go to
``$VCAN_VM_RESULTS/<test>`` in the VM and to ``tmp_path`` natively.
"""

from __future__ import annotations

import concurrent.futures
import glob
import json
import math
import socket
import struct
import time
from pathlib import Path

import can
import pytest
from can.interfaces.socketcan import constants as sc
from can.interfaces.socketcan.socketcan import CyclicSendTask
from can.interfaces.socketcan.utils import pack_filters

from controller.params import load_paper_scenario
from hil.can.busconfig import open_bus
from hil.can.native import protocol
from hil.can.native.heartbeat import HeartbeatSender
from hil.can.native.links import controller_can_filters
from hil.can.native.realtime_link import RealtimeCanLink
from hil.can.native.receiver import FrameReceiver, RejectReason
from hil.loops.offline import run_offline
from plant_emulator.node import EmulatorNode, receive_filters
from tests.vcan.support import (
    CHANNEL,
    Child,
    python_module,
    results_root,
    socketcan_bus,
)

pytestmark = pytest.mark.vcan

SOCKETCAN = {"interface": "socketcan", "channel": CHANNEL}

LOCKSTEP_DURATION_S = 0.5
"""Simulated seconds of the two-process lockstep run (1000 ticks at 0.5 ms). Shorter than
the paper's 20 s: in the VM (TCG) a lockstep tick takes ~20 ms of wall time (both
processes, 5 frames, controller and plant steps), so 0.5 s of plant time is ~20 s of wall
(1 s was; the suite's 15 minutes are the budget)."""
RMS_TOLERANCE = 0.10
"""The HIL issue's tolerance: RMS tracking error within 10 % of the offline run."""

CAN_ERR_CRTL = 0x004
"""linux/can/error.h: error class "controller problems" (details in data[1])."""
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_MASK = 0x1FFFFFFF


def _recv_until(bus: can.BusABC, stop, timeout_s: float) -> list[can.Message]:
    """Frames from ``bus`` until ``stop(frames)`` is true or the timeout passes."""
    frames: list[can.Message] = []
    deadline = time.monotonic() + timeout_s
    while not stop(frames):
        left = deadline - time.monotonic()
        if left <= 0:
            break
        msg = bus.recv(min(left, 0.2))
        if msg is not None:
            frames.append(msg)
    return frames


def _socket_queue_empty(bus: can.BusABC) -> bool:
    """Nothing is waiting in the bus's raw socket (non-blocking peek)."""
    try:
        bus.socket.recv(sc.CANFD_MTU, socket.MSG_PEEK | socket.MSG_DONTWAIT)
    except BlockingIOError:
        return True
    return False


# --------------------------------------------------------------------------- lockstep, two processes


def test_lockstep_controller_and_emulator_processes_match_the_offline_run(tmp_path: Path) -> None:
    """``hil run`` and ``python -m plant_emulator`` in lockstep on vcan0: ARCBF, Case 1,
    eps = 1e-5 m, RMS tracking error within 10 % of the offline run over the same time,
    with real CAN error frames on the bus for 20 ms (``plant-emulator --faults``: the
    kernel-CAN part of ``hil faults``), ridden through and counted by the controller.
    (The detection of a dropout, which needs no kernel CAN, is the fault matrix's.)

    The wall-clock limits are widened for the slow VM (lockstep makes the VM's speed
    irrelevant to the result, not to the watchdogs): the emulator's valve watchdog
    ``--command-timeout-s 30`` (default 0.1 s) and the controller's
    ``--lockstep-timeout-s 30`` (default 1 s). The emulator re-sends a waiting sample set
    after ``--republish-s 0.5`` (default 0.05 s): vcan loses no frame, and under TCG a
    tick often takes over 50 ms, so the default would mostly add load.
    """
    out = results_root(tmp_path, "lockstep")
    duration = LOCKSTEP_DURATION_S
    scenario = load_paper_scenario().with_valve(1e-5, "backlash")
    schedule = out / "faults.toml"
    schedule.write_text('[[fault]]\nstart_s = 0.02\nduration_s = 0.02\nkind = "error_frames"\nper_period = 2\n')
    wall0 = time.monotonic()
    # Both processes start at once (the handshake is race-free: the emulator repeats
    # sample set 0 until a controller answers), and the offline reference is computed
    # meanwhile in this process: lockstep keeps one of the two processes waiting.
    emulator = Child(python_module(
        "plant_emulator", "--mode", "lockstep", "-i", "socketcan", "-c", CHANNEL,
        "--case", "case1", "--eps", "1e-5", "--log", str(out / "emu.blf"),
        "--command-timeout-s", "30", "--republish-s", "0.5", "--faults", str(schedule)))
    controller = None
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        try:
            controller = Child(python_module(
                "hil.cli", "run", "--mode", "lockstep", "-i", "socketcan", "-c", CHANNEL,
                "--controller", "ARCBF", "--case", "case1", "--eps", "1e-5",
                "--duration-s", f"{duration:g}", "--out", str(out / "run"),
                "--lockstep-timeout-s", "30", "--startup-timeout-s", "120",
                # No Rerun worker: starting it takes tens of seconds in the VM (Python ~40x
                # slower), long enough for the emulator's re-sends and heartbeats to overflow
                # the idle socket's receive queue, which the receiver then rightly counts
                # as skipped counters. Telemetry has its own tests.
                "--no-rrd"))
            reference = pool.submit(run_offline, scenario, scenario.case("case1"), "ARCBF", duration)
            emulator.wait_for_line("plant-emulator: lockstep", timeout_s=300)
            status = controller.wait(timeout_s=1500)
            wall = time.monotonic() - wall0
            print(controller.output)
            assert status == 0, controller.output
        finally:
            if controller is not None:
                controller.kill()
            emu_status = emulator.terminate()
        offline = reference.result()
    print(emulator.output)
    assert emu_status == 0, emulator.output
    assert "timeouts 0" in emulator.output

    (metrics_path,) = glob.glob(str(out / "run" / "*" / "metrics.json"))
    metrics = json.loads(Path(metrics_path).read_text())
    period = metrics["period_s"]
    assert metrics["outcome"] == "completed"
    assert metrics["samples_recorded"] == round(duration / period) + 1
    # Every frame the controller received was valid but the error frames (ridden through,
    # counted), the emulator's kernel-sent heartbeats included (a skipped or repeated alive
    # counter would be a rejection).
    assert metrics["rejections"].get("error_frame", 0) >= 2
    assert {k: n for k, n in metrics["rejections"].items() if n and k != "error_frame"} == {}
    assert metrics["link"]["accepted"].get("EmulatorHeartbeat", 0) >= 1

    rms_hil, rms_off = metrics["rms_deg"], offline.metrics["rms_deg"]
    ratio = rms_hil / rms_off
    timing = metrics["timing"]
    summary = {
        "duration_s": duration, "ticks": timing["steps"], "ticks_per_wall_s": timing["ticks_per_wall_s"],
        "tick_wall_p50_s": timing["tick_wall_p50_s"], "tick_wall_p99_s": timing["tick_wall_p99_s"],
        "processes_wall_s": wall, "rms_deg_hil": rms_hil, "rms_deg_offline": rms_off,
        "rms_ratio": ratio, "offline_wall_s": offline.wall_s,
    }
    (out / "lockstep_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"lockstep on {CHANNEL}: {timing['steps']} ticks, {timing['ticks_per_wall_s']:.1f} ticks/s "
          f"wall; RMS {rms_hil:.6g} deg vs offline {rms_off:.6g} deg (ratio {ratio:.4f})")
    assert math.isfinite(rms_hil) and abs(ratio - 1.0) <= RMS_TOLERANCE

    # Both nodes' heartbeats came from the kernel: a node's log holds no heartbeat of its
    # own (kernel-sent frames never pass through it; its filters keep its own IDs out).
    # Replayed through a fresh receiver, every frame the emulator received is valid: the
    # commands and the controller's kernel-sent heartbeats, whose counters never skip.
    # (Received and sent frames are told apart by ID: python-can's socketcan marks a
    # frame looped back from another local socket is_rx=False, so on vcan all look sent.)
    assert metrics["link"]["heartbeat"] == "kernel"
    emu_inputs = {f["can_id"] for f in receive_filters()}
    emu_rx = FrameReceiver(node="EMULATOR")
    emu_log = list(can.LogReader(str(out / "emu.blf")))
    for msg in emu_log:
        if msg.arbitration_id in emu_inputs:
            assert emu_rx.accept(msg) is not None, emu_rx.last_rejection
    accepted = emu_rx.counts.accepted
    assert accepted["ValveCommand"] >= metrics["samples_recorded"]
    assert accepted["ControllerHeartbeat"] >= 1
    assert _frame_id("EmulatorHeartbeat") not in {m.arbitration_id for m in emu_log}
    ctl_log = can.LogReader(str(Path(metrics_path).parent / "can.blf"))
    assert _frame_id("ControllerHeartbeat") not in {m.arbitration_id for m in ctl_log}


def _frame_id(name: str) -> int:
    return protocol.database().get_message_by_name(name).frame_id


# --------------------------------------------------------------------------- kernel-side filters


@pytest.mark.parametrize("node, filters", [("CONTROLLER", controller_can_filters()),
                                           ("EMULATOR", receive_filters())],
                         ids=["controller", "emulator"])
def test_receive_filters_are_in_the_kernel(node: str, filters: list[dict]) -> None:
    ids = {f["can_id"] for f in filters}
    c = {name: protocol.AliveCounter() for name in protocol.message_names()}
    # Every DBC message once (the other node's included), an ID no one knows, and one
    # frame the node receives last, so that once it arrived every earlier frame did too.
    frames = [
        protocol.encode_valve_command(1.0, True, "normal", 0, c["ValveCommand"].next()),
        protocol.encode_heartbeat("CONTROLLER", "active", 0, c["ControllerHeartbeat"].next()),
        protocol.encode_arm_encoder(0.1, 0.01, c["ArmEncoder"].next()),
        protocol.encode_arm_acceleration(0.5, c["ArmAcceleration"].next()),
        protocol.encode_pressures(5e6, 3e6, 21e6, c["Pressures"].next()),
        protocol.encode_lockstep_tick(0, c["LockstepTick"].next()),
        protocol.encode_valve_status("active", "none", 0, c["ValveStatus"].next()),
        protocol.encode_heartbeat("EMULATOR", "active", 0, c["EmulatorHeartbeat"].next()),
        can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),
        can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=True),  # extended 0x110
    ]
    last = next(m for m in frames if m.arbitration_id in ids and not m.is_extended_id)
    frames.remove(last)
    frames.append(last)
    expected = [m for m in frames if m.arbitration_id in ids and not m.is_extended_id]

    with open_bus(SOCKETCAN, can_filters=filters) as rx, socketcan_bus() as everything, \
            socketcan_bus() as tx:
        assert rx._is_filtered, "python-can fell back to filtering in software"
        packed = pack_filters(filters)
        installed = rx.socket.getsockopt(sc.SOL_CAN_RAW, sc.CAN_RAW_FILTER, len(packed))
        assert installed == packed, "the kernel holds the node's filters"
        for msg in frames:
            tx.send(msg)
        # The unfiltered socket sees all of them: they really were on vcan0.
        seen = _recv_until(everything, lambda got: len(got) >= len(frames), 10.0)
        assert len(seen) == len(frames)
        receiver = FrameReceiver(node=node)
        got = _recv_until(rx, lambda got: len(got) >= len(expected), 10.0)
        assert [m.arbitration_id for m in got] == [m.arbitration_id for m in expected]
        assert _socket_queue_empty(rx), "a filtered frame reached the socket"
        assert rx.recv(0.2) is None
        for msg in got:
            assert receiver.accept(msg) is not None, receiver.last_rejection
    counts = receiver.counts
    assert dict(counts.unknown_ids) == {} and counts.total_rejected == 0
    assert sum(counts.accepted.values()) == len(expected)


# --------------------------------------------------------------------------- heartbeats from the kernel


def _node_state(msg: can.Message) -> str:
    decoded = FrameReceiver().accept(msg)
    assert decoded is not None
    return decoded.label("node_state")


def test_heartbeats_come_from_the_kernels_broadcast_manager() -> None:
    period = 0.05
    n = 20                                        # > 16: the counter wraps 15 -> 0
    with socketcan_bus() as tx, open_bus(SOCKETCAN, can_filters=controller_can_filters()) as rx:
        sender = HeartbeatSender(tx, "EMULATOR", period, node_state="inactive")
        assert sender.mode == "kernel"
        t0 = time.monotonic()
        sender.start()
        assert isinstance(sender.task, CyclicSendTask), type(sender.task)  # a BCM task
        assert sender.software_sent == 0
        # Nothing in this process sends: the test only reads for n periods and a margin.
        frames = _recv_until(rx, lambda got: len(got) >= n, n * period + 2.0)
        elapsed = time.monotonic() - t0
        receiver = FrameReceiver(node="CONTROLLER")
        decoded = [receiver.accept(m) for m in frames]
        assert len(frames) >= n, f"{len(frames)} heartbeats in {elapsed:.2f} s"
        assert all(d is not None for d in decoded), receiver.last_rejection
        counters = [d.counter for d in decoded]
        assert counters[:n] == [k % 16 for k in range(n)]
        assert {d.label("node_state") for d in decoded} == {"inactive"}
        assert {d["uptime_ms"] for d in decoded} == {0}           # fixed frames: uptime of start
        gaps = [b.timestamp - a.timestamp for a, b in zip(frames, frames[1:])]
        assert sorted(gaps)[len(gaps) // 2] == pytest.approx(period, rel=0.2)

        # A state change is a modify_data: the cycle goes on without a counter skip.
        time.sleep(0.3)
        sender.set_state("active")
        assert sender.modifications == 1
        more = _recv_until(rx, lambda got: sum(_node_state(m) == "active" for m in got) >= 5,
                           5 * period + 2.0)
        decoded = [receiver.accept(m) for m in more]
        assert all(d is not None for d in decoded), receiver.last_rejection
        states = [d.label("node_state") for d in decoded]
        assert "active" in states and states[-1] == "active"
        first_active = states.index("active")
        assert all(s == "active" for s in states[first_active:])
        uptimes = {d["uptime_ms"] for d in decoded[first_active:]}
        assert len(uptimes) == 1 and uptimes.pop() >= 300        # uptime of the modify_data

        # stop("stopping"): the kernel sends the final state, then nothing more.
        sender.stop("stopping")
        sender.stop("stopping")                                  # idempotent
        tail = _recv_until(rx, lambda got: False, 4 * period)
        decoded = [receiver.accept(m) for m in tail]
        assert all(d is not None for d in decoded), receiver.last_rejection
        assert decoded and decoded[-1].label("node_state") == "stopping"
        assert rx.recv(3 * period) is None, "the kernel task was deleted"
        assert receiver.counts.total_rejected == 0


def test_a_bus_shut_down_first_leaves_the_heartbeat_stop_harmless() -> None:
    with socketcan_bus() as rx:
        tx = socketcan_bus()
        sender = HeartbeatSender(tx, "CONTROLLER", 0.05)
        sender.start()
        assert rx.recv(1.0) is not None
        tx.shutdown()                     # python-can stops the stored BCM task itself
        sender.stop("stopping")
        sender.stop()
        while rx.recv(0.0) is not None:
            pass
        assert rx.recv(0.3) is None


# --------------------------------------------------------------------------- error frames


def _error_frame() -> can.Message:
    data = bytearray(8)
    data[1] = CAN_ERR_CRTL_RX_WARNING
    return can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, is_extended_id=False,
                       dlc=8, data=bytes(data))


def test_error_frames_are_received_counted_and_never_returned() -> None:
    """python-can's socketcan bus subscribes to every error class by default
    (``CAN_RAW_ERR_FILTER = CAN_ERR_MASK`` unless ``ignore_rx_error_frames=True``), and
    the error mask is apart from the ID filters: a node's filtered bus gets them too."""
    c = protocol.AliveCounter()
    with open_bus(SOCKETCAN, can_filters=controller_can_filters()) as rx, \
            socketcan_bus(ignore_rx_error_frames=True) as deaf, socketcan_bus() as tx:
        err_mask = struct.unpack("=I", rx.socket.getsockopt(sc.SOL_CAN_RAW, sc.CAN_RAW_ERR_FILTER, 4))[0]
        assert err_mask == CAN_ERR_MASK
        tx.send(protocol.encode_arm_encoder(0.1, 0.0, c.next()))
        tx.send(_error_frame())
        tx.send(protocol.encode_arm_encoder(0.1, 0.0, c.next()))
        got = _recv_until(rx, lambda got: len(got) >= 3, 10.0)
        assert [m.is_error_frame for m in got] == [False, True, False]
        err = got[1]
        assert err.arbitration_id == CAN_ERR_CRTL and err.data[1] == CAN_ERR_CRTL_RX_WARNING

        receiver = FrameReceiver(node="CONTROLLER")
        returned = [receiver.accept(m) for m in got]
        assert returned[1] is None and receiver.counts.error_frames == 1
        assert receiver.last_rejection.reason is RejectReason.ERROR_FRAME
        assert [d.counter for d in returned if d is not None] == [0, 1]  # counter state untouched
        assert receiver.counts.by_reason()[RejectReason.ERROR_FRAME] == 1

        deaf_got = _recv_until(deaf, lambda got: len(got) >= 2, 5.0)
        assert [m.is_error_frame for m in deaf_got] == [False, False]
        assert deaf.recv(0.2) is None


def test_error_frames_reach_the_controller_link_and_the_emulator_node_as_counts() -> None:
    paper = load_paper_scenario()
    with open_bus(SOCKETCAN, can_filters=controller_can_filters()) as ctl_bus, \
            open_bus(SOCKETCAN, can_filters=receive_filters()) as emu_bus, socketcan_bus() as tx:
        link = RealtimeCanLink(ctl_bus, sensor_timeout_s=1.0)
        with EmulatorNode(emu_bus, paper, mode="lockstep", command_timeout_s=math.inf,
                          republish_s=1e6) as node:
            node.start()                              # sample set 0 (and a kernel heartbeat)
            assert node.stats["heartbeat"] == "kernel"
            tx.send(_error_frame())
            deadline = time.monotonic() + 10.0
            while node.stats["frames_rejected"]["error_frame"] < 1 and time.monotonic() < deadline:
                node.step_once(0.1)
            assert node.stats["frames_rejected"]["error_frame"] == 1
            assert node.stats["commands_taken"] == 0 and node.tick == 0
            deadline = time.monotonic() + 10.0
            while link.counts.error_frames < 1 and time.monotonic() < deadline:
                link.drain_for(0.1)
            sample = link.read()                      # the set-0 frames were kept, error aside
            assert sample.measurement.ps_pa > 0
        counts = link.counts
        assert counts.error_frames == 1
        assert counts.total_rejected == 1 and dict(counts.unknown_ids) == {}
        link.close()


# --------------------------------------------------------------------------- CANopen on socketcan


def _slow_machine_rig(tmp_path: Path) -> Path:
    """The emulated rig with its timeouts widened for the VM (Python ~40x slower there): SDO
    answers within 5 s, boot-ups within 120 s, heartbeats checked against 10 s."""
    import shutil

    from hil.can.canopen.rig import shipped_rig_path
    rig = shipped_rig_path()
    shutil.copytree(rig.parent / "eds", tmp_path / "eds", dirs_exist_ok=True)
    text = rig.read_text()
    for old, new in (("boot_timeout_s = 5.0", "boot_timeout_s = 120.0"), ("sdo_timeout_s = 0.3", "sdo_timeout_s = 5.0"),
                     ("heartbeat_timeout_s = 0.35", "heartbeat_timeout_s = 10.0")):
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "vm-rig.toml"
    path.write_text(text)
    return path


def test_canopen_lockstep_on_vcan0_matches_the_offline_run(tmp_path: Path) -> None:
    """``hil demo --rig -i socketcan -c vcan0``: the emulated devices and their master, each on
    its own socket, every frame through the kernel in lockstep (one SYNC per period):
    bring-up over socketcan, then 0.25 s of Case 1 within 1 % of the offline run, and the
    stop (valve DISABLED, NMT stop). One process, not two: under the VM's emulation a Python
    process takes about a minute to start, the native pair above already shows two processes
    on vcan0, and the CANopen pair as two processes runs over the hub on every host
    (tests/hil/node/test_crossprocess.py)."""
    from hil.node.demo import run_demo
    from hil.node.options import NodeOptions

    out = results_root(tmp_path, "canopen-lockstep")
    rig = _slow_machine_rig(out)
    duration = 0.25
    scenario = load_paper_scenario().with_valve(1e-5, "backlash")
    options = NodeOptions(mode="lockstep", duration_s=duration, out=out / "run", rt_priority=None,
                          no_rrd=True, rig=rig, lockstep_timeout_s=30.0, startup_timeout_s=120.0)
    result = run_demo(options, emit=print, command_timeout_s=30.0, bus_config=SOCKETCAN)
    metrics = result.metrics
    offline = run_offline(scenario, scenario.case("case1"), "ARCBF", duration)
    print(f"CANopen lockstep on {CHANNEL}: {metrics['timing']['ticks_per_wall_s']:.1f} ticks/s, RMS "
          f"{metrics['rms_deg']:.6g} deg vs offline {offline.metrics['rms_deg']:.6g} deg")
    assert metrics["outcome"] == "completed", metrics["supervisor"]
    assert metrics["demo"]["channel"] == CHANNEL
    assert metrics["rig"]["booted"] == ["valve", "encoder", "p1", "p2", "ps"]
    assert metrics["rig"]["stop"] == "valve DISABLED, nodes STOPPED"
    assert metrics["rms_deg"] == pytest.approx(offline.metrics["rms_deg"], rel=0.01)
    assert metrics["link"]["total_rejected"] == 0


def test_canopen_sync_from_the_kernels_broadcast_manager_is_answered_by_the_devices(tmp_path: Path) -> None:
    """python-canopen's SYNC producer on socketcan is a broadcast-manager task (the kernel
    sends SYNC); the emulated devices, brought up by the master, answer each with their
    synchronous TPDOs."""
    import threading

    from hil.can.canopen.links import rig_can_filters
    from hil.can.canopen.master import RigMaster
    from hil.can.canopen.rig import load_rig
    from plant_emulator.rig import RigEmulatorNode

    rig = load_rig(_slow_machine_rig(results_root(tmp_path, "canopen-sync")))
    emulator_bus, master_bus = socketcan_bus(), open_bus(SOCKETCAN, can_filters=rig_can_filters(rig))
    listener = socketcan_bus()
    node = RigEmulatorNode(emulator_bus, load_paper_scenario(), rig, mode="realtime", period_s=0.01,
                           rpdo_timeout_s=30.0)
    stop = threading.Event()
    thread = threading.Thread(target=node.run, args=(stop,), daemon=True)
    thread.start()
    master = RigMaster(master_bus, rig)
    try:
        master.bring_up()
        while listener.recv(0.0) is not None:
            pass
        master.start_sync(0.05)                                   # 20 Hz: the VM keeps up
        task = master.network.sync._task._task
        assert isinstance(task, CyclicSendTask), type(task)      # the kernel's broadcast manager
        frames = _recv_until(listener, lambda f: False, 2.0)
        master.stop_sync()
    finally:
        stop.set()
        thread.join(10.0)
        node.close()
        master.close()
        for bus in (emulator_bus, master_bus, listener):
            bus.shutdown()
    syncs = [f for f in frames if f.arbitration_id == 0x080]
    encoder = [f for f in frames if f.arbitration_id == 0x182]
    print(f"SYNC from the broadcast manager: {len(syncs)} in 2 s, encoder TPDO1 {len(encoder)}")
    assert 30 <= len(syncs) <= 50
    assert len(encoder) >= len(syncs) - 2
