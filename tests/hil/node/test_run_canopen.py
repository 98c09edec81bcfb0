"""The controller node over CANopen (``hil run --rig``, ``hil demo --rig``) against the
emulated rig (plant_emulator.rig), in one process over python-can's ``virtual`` bus.

Lockstep: one SYNC is one period, so a run is a function of the frames alone and is
compared with the offline run. The failure tests inject one fault each into the emulated
devices (or put a third party's frame on the bus) and check the named error or the FAULT
it latches, the safe command (control word DISABLED) after it, and that the controller's
CAN log holds every frame a sniffer on the same bus saw go to or from it.
"""

from __future__ import annotations

import json
import math
import shutil
import threading
import time
import uuid
from collections import Counter
from pathlib import Path

import can
import numpy as np
import pytest

from controller.params import load_scenario, paper_scenario_path
from hil import cli
from hil.can.canopen.master import ConfigurationError, IdentityError, NodeMissingError
from hil.can.canopen.rig import load_rig, shipped_rig_path
from hil.loops.offline import run_offline
from hil.loops.supervisor import State
from hil.node.demo import run_demo
from hil.node.options import NodeOptions
from hil.node.run import run_controller_node
from hil.telemetry.rrd import read_rrd
from plant_emulator.rig import RigEmulatorNode

RIG = shipped_rig_path()
RIG_SCENARIO = paper_scenario_path().with_name("rig.toml")
VALVE_RPDO = 0x201
CW_DISABLED = 0x0001


def _read_blf(path: Path) -> list[can.Message]:
    with can.LogReader(path) as reader:
        return list(reader)


class Pair:
    """The emulated rig in a thread and a sniffer, on one private virtual channel."""

    def __init__(self, scenario, rig_path: Path = RIG, **emulator_kwargs) -> None:
        self.channel = f"test-canopen-{uuid.uuid4().hex[:8]}"
        self.rig = load_rig(rig_path)
        self.emulator_bus = can.Bus(interface="virtual", channel=self.channel)
        self.controller_bus = can.Bus(interface="virtual", channel=self.channel)
        self.sniffer_bus = can.Bus(interface="virtual", channel=self.channel)
        self.third_party = can.Bus(interface="virtual", channel=self.channel)
        self.sniffed: list[can.Message] = []
        self.sniffer = can.Notifier(self.sniffer_bus, [self.sniffed.append], timeout=0.02)
        self.node = RigEmulatorNode(self.emulator_bus, scenario, self.rig, **emulator_kwargs)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.node.run, args=(self.stop,), daemon=True)
        self.thread.start()

    def at_plant_time(self, t_s: float, action) -> threading.Thread:
        """Run ``action()`` once the plant reaches ``t_s`` (from a helper thread)."""
        def wait() -> None:
            while self.node.plant.t < t_s and not self.stop.is_set():
                time.sleep(0.002)
            if not self.stop.is_set():
                action()
        thread = threading.Thread(target=wait, daemon=True)
        thread.start()
        return thread

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.node.close()
        time.sleep(0.05)
        self.sniffer.stop()
        for bus in (self.emulator_bus, self.controller_bus, self.sniffer_bus, self.third_party):
            bus.shutdown()

    def controller_frames(self) -> list[can.Message]:
        """What the sniffer saw that the controller sent or was sent to it (everything but
        the third party's frames)."""
        return self.sniffed


def _options(tmp_path: Path, duration_s: float, rig: Path = RIG, mode: str = "lockstep",
             **kw) -> NodeOptions:
    return NodeOptions(mode=mode, duration_s=duration_s, out=tmp_path, rt_priority=None,
                       rig=rig, no_rrd=True, **kw)


def _run(pair: Pair, options: NodeOptions):
    return run_controller_node(pair.controller_bus, options, emit=lambda text: None)


def _assert_log_complete(frames: list[can.Message], pair: Pair) -> None:
    """Every frame the sniffer saw on the bus up to the log's last one is in the controller's
    CAN log (the third party's too): nothing lost."""
    last = max(f.timestamp for f in frames)
    seen = Counter((f.arbitration_id, bytes(f.data)) for f in pair.sniffed if f.timestamp <= last)
    logged = Counter((f.arbitration_id, bytes(f.data)) for f in frames)
    missing = seen - logged
    assert not missing, f"{sum(missing.values())} frames on the bus are not in the log: {list(missing)[:5]}"
    assert sum(seen.values()) > 0.99 * len(frames)


# ------------------------------------------------------------------------------ closed loop


@pytest.mark.slow
def test_canopen_lockstep_reproduces_the_offline_run_and_stops_the_rig(paper, tmp_path):
    """ARCBF, Case 1, eps = 1e-5, 5 s over CANopen: RMS within 1 % of the offline run; the
    run ends ACTIVE -> HOLD -> DISABLED with every node STOPPED; the log is complete."""
    offline = run_offline(paper.with_valve(1e-5, "backlash"), paper.case("case1"), "ARCBF", 5.0)
    pair = Pair(paper.with_valve(1e-5, "backlash"))
    try:
        result = _run(pair, _options(tmp_path, 5.0))
        time.sleep(0.1)
        devices = pair.node.stats["devices"]
    finally:
        pair.close()
    m = result.metrics
    print(f"CANopen lockstep: RMS {m['rms_deg']:.6g} deg, offline {offline.metrics['rms_deg']:.6g} deg, "
          f"{m['timing']['ticks_per_wall_s']:.0f} ticks/s")
    assert result.state is State.INACTIVE and m["outcome"] == "completed", m["supervisor"]
    assert m["samples_recorded"] == len(offline.recording) == 10001
    assert m["rms_deg"] == pytest.approx(offline.metrics["rms_deg"], rel=0.01)
    assert m["max_abs_deg"] == pytest.approx(offline.metrics["max_abs_deg"], rel=0.02)
    assert m["rig"]["booted"] == ["valve", "encoder", "p1", "p2", "ps"]
    assert m["rig"]["stop"] == "valve DISABLED, nodes STOPPED"
    assert devices["valve"]["valve_state"] == "DISABLED"
    assert all(d["nmt_state"] == 4 for d in devices.values())          # NMT stop
    assert m["link"]["emcy"] == [] and m["link"]["total_rejected"] == 0
    frames = _read_blf(result.rundir.can_log_path)
    assert len(frames) == m["can_log"]["frames"]
    _assert_log_complete(frames, pair)
    rpdos = [f for f in frames if f.arbitration_id == VALVE_RPDO]
    assert len(rpdos) == 10001 + 1                 # one per period, then HOLD
    assert int.from_bytes(rpdos[-1].data[:2], "little") == 0x0003
    on_disk = json.loads((result.rundir.path / "metrics.json").read_text())
    assert on_disk["rms_deg"] == pytest.approx(m["rms_deg"])


def _large_heap(full_collection_s: float) -> list:
    """Objects enough that a full garbage collection takes ``full_collection_s`` here (a long
    test session's heap: a collection that took 0.78 s once faulted every CANopen run on its
    heartbeat consumer time). Lists, which the collector always tracks, a million at a time."""
    import gc
    gc.disable()                                   # no collections while it is built
    try:
        heap = [[[i] for i in range(1_000_000)]]
        start = time.perf_counter()
        gc.collect()
        per_million_s = time.perf_counter() - start
        while len(heap) < 60:
            while len(heap) < min(60, math.ceil(1.2 * full_collection_s / per_million_s)):
                heap.append([[i] for i in range(1_000_000)])
            start = time.perf_counter()
            gc.collect()
            took_s = time.perf_counter() - start
            if took_s >= full_collection_s:
                break
            per_million_s = took_s / len(heap)
    finally:
        gc.enable()
    return heap


@pytest.mark.slow
def test_a_large_heap_does_not_fault_the_bring_up_on_heartbeats(paper, tmp_path):
    """The collector's full collection (it holds the interpreter: the rig's heartbeats wait)
    comes before the bring-up, not between it and the first SYNC."""
    rig = load_rig(RIG)
    heap = _large_heap(1.5 * rig.valve.heartbeat_timeout_s)
    pair = Pair(paper)
    try:
        result = _run(pair, _options(tmp_path, 0.5))
    finally:
        pair.close()
        del heap
    assert result.metrics["outcome"] == "completed", result.metrics["supervisor"]
    # the controller never fell silent for a consumer time: NMT, SYNC, SDO requests, RPDOs
    # and its heartbeat, from the bring-up's first frame to the run's last
    sent_ids = {0x000, 0x080, 0x700 + rig.master.node_id} | {0x600 + n.node_id for n in rig.nodes} \
        | {pdo.cob_id for n in rig.nodes for pdo in n.rpdos}
    sent = [f.timestamp for f in pair.sniffed if f.arbitration_id in sent_ids]
    assert len(sent) > 500 and max(np.diff(sent)) < rig.valve.heartbeat_timeout_s


@pytest.mark.slow
def test_heartbeats_queued_before_the_first_sync_count(paper, tmp_path, monkeypatch):
    """A pause between the bring-up and the first SYNC while the devices go on (here the loop's
    collection made to take 0.5 s, the consumer time 0.35 s): the heartbeats that came in it
    are taken before their ages are judged."""
    import gc as gc_module

    import hil.loops.clock as clock

    collect = gc_module.collect

    def slow_collect(*args):
        time.sleep(0.5)
        return collect(*args)

    monkeypatch.setattr(clock.gc, "collect", slow_collect)
    pair = Pair(paper)
    try:
        result = _run(pair, _options(tmp_path, 0.5))
    finally:
        pair.close()
    assert result.metrics["outcome"] == "completed", result.metrics["supervisor"]


@pytest.mark.slow
def test_demo_rig_matches_the_native_demo(tmp_path):
    """``hil demo --rig`` and ``hil demo``, same scenario and case, 3 s: RMS within 2 %, the same
    run directory files; the valve's status word and spool show in the link's counters."""
    native = run_demo(NodeOptions(mode="lockstep", duration_s=3.0, out=tmp_path / "native",
                                  rt_priority=None), emit=lambda text: None)
    rig = run_demo(NodeOptions(mode="lockstep", duration_s=3.0, out=tmp_path / "rig",
                               rt_priority=None, rig=RIG), emit=lambda text: None)
    print(f"demo RMS: native {native.metrics['rms_deg']:.6g} deg, CANopen {rig.metrics['rms_deg']:.6g} deg")
    assert rig.metrics["outcome"] == native.metrics["outcome"] == "completed", (
        rig.metrics["supervisor"], native.metrics["supervisor"])
    assert rig.metrics["rms_deg"] == pytest.approx(native.metrics["rms_deg"], rel=0.02)
    assert {p.name for p in rig.rundir.path.iterdir()} == {p.name for p in native.rundir.path.iterdir()}
    assert rig.metrics["link"]["valve"]["status_word"] == 0x000F            # ACTIVE, last seen
    assert rig.metrics["emulator"]["protocol"] == "canopen"
    # the valve's status word, its spool actual value and the nodes' NMT states in Rerun
    entities = read_rrd(rig.rundir.path / "telemetry.rrd")
    status = entities["/can/valve/status_word"]
    assert len(status.time_s) >= 25 and set(np.asarray(status.values).ravel()) == {15.0}
    assert set(np.asarray(entities["/can/nmt_states/encoder"].values).ravel()) == {5.0}
    spool = np.asarray(entities["/valve/spool"].values)
    assert spool.shape[0] >= 2000 and np.isfinite(spool).all() and np.abs(spool).max() > 1e-5


@pytest.mark.slow
def test_rig_scenario_over_canopen_reproduces_its_offline_run(tmp_path):
    """The rig scenario (encoder and pressures only, a lagging spool, 1 kHz) over CANopen: no
    rate or acceleration PDO is enabled, and the run tracks like the offline run.

    Within 5 %, not 1 %: this closed loop (retuned gains, 50 Hz spool, Kalman estimator)
    carries any difference forward. The first command differs by 6e-7 V (a REAL32 pressure
    is 0.3 Pa off the double), and after 2 s RMS differs by 1.6 %; the native protocol's run
    differs by 2.5 %, and the offline run with the CANopen quantisers applied in process by
    1.0 % (measured 2026-12-15). The paper scenario, which does not amplify them, is held to 1 %.
    """
    rig_scenario = paper_scenario_path().with_name("rig.toml")
    scenario = load_scenario(rig_scenario)
    case = scenario.case("case1")
    offline = run_offline(scenario.with_valve(case.eps_m[0], case.valve_mode), case, "ARCBF", 2.0)
    pair = Pair(scenario.with_valve(case.eps_m[0], case.valve_mode))
    try:
        result = _run(pair, _options(tmp_path, 2.0, scenario=rig_scenario,
                                     eps_m=case.eps_m[0], valve_mode=case.valve_mode))
    finally:
        pair.close()
    m = result.metrics
    # over the bus the error is on the measured angle (the emulator's truth does not cross it):
    # compare it with the offline run's on the measured angle. Its encoder count (3.4e-4 deg,
    # 1e-4 deg RMS of quantisation) is a good part of the valve-aware law's 2.4e-4 deg on the
    # true angle
    offline_measured = float(np.degrees(np.sqrt(np.mean(offline.recording["e_rad"] ** 2))))
    print(f"rig scenario over CANopen: RMS {m['rms_deg']:.6g} deg, offline {offline_measured:.6g} "
          f"(on the true angle {offline.metrics['rms_deg']:.6g})")
    assert m["outcome"] == "completed", m["supervisor"]
    assert m["rms_deg"] == pytest.approx(offline_measured, rel=0.05)
    enabled = [p for node in m["rig"]["pdos"].values() for p in node if p["enabled"]]
    assert not any(p["mapping"] == ["0x20000020", "0x20010020"] for p in enabled)   # no rate, no accel


# ------------------------------------------------------------------------------ bring-up failures


def _edited_rig(tmp_path: Path, old: str, new: str) -> Path:
    shutil.copytree(RIG.parent / "eds", tmp_path / "eds")
    text = RIG.read_text()
    assert old in text
    path = tmp_path / "edited.toml"
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.slow
def test_a_missing_node_at_boot_is_named_and_the_log_kept(paper, tmp_path):
    pair = Pair(paper, absent=("p2",))
    try:
        with pytest.raises(NodeMissingError, match=r"p2 \(node 4\): no boot-up message"):
            _run(pair, _options(tmp_path, 1.0, startup_timeout_s=1.0))
    finally:
        pair.close()
    (rundir,) = tmp_path.iterdir()
    frames = _read_blf(rundir / "can.blf")
    reset = next(i for i, f in enumerate(frames)
                 if f.arbitration_id == 0x000 and bytes(f.data) == b"\x82\x00")   # reset communication
    booted = {f.arbitration_id for f in frames[reset:] if f.arbitration_id > 0x700 and bytes(f.data) == b"\x00"}
    assert booted == {0x701, 0x702, 0x703, 0x705}
    _assert_log_complete(frames, pair)


def test_a_wrong_product_code_is_named(paper, tmp_path):
    pair = Pair(paper, product_codes={"p1": 0x0999})
    try:
        with pytest.raises(IdentityError, match=r"p1 \(node 3\): product code 0x00000999, the rig file "
                                                r"expects 0x00000404"):
            _run(pair, _options(tmp_path, 1.0))
    finally:
        pair.close()


def test_an_sdo_abort_during_configuration_names_the_code_and_its_meaning(paper, tmp_path):
    rig = _edited_rig(tmp_path, "{ index = 0x6042, subindex = 0, value = 1 }",
                      "{ index = 0x6042, subindex = 0, value = 2 }")
    pair = Pair(paper, rig)
    try:
        with pytest.raises(ConfigurationError, match=r"valve \(node 1\): writing startup SDO \(0x6042 sub 0\) "
                                                     r"= 2 refused with SDO abort 0x06090030 \(Value range"):
            _run(pair, _options(tmp_path / "runs", 1.0, rig=rig))
    finally:
        pair.close()


# ------------------------------------------------------------------------------ faults mid-run


def _fault_run(paper, tmp_path, inject, *, duration_s: float = 3.0, at_s: float = 0.3):
    pair = Pair(paper)
    try:
        pair.at_plant_time(at_s, lambda: inject(pair))
        result = _run(pair, _options(tmp_path, duration_s))
        time.sleep(0.05)
    finally:
        pair.close()
    m = result.metrics
    assert result.state is State.FAULT and m["outcome"] == "fault"
    assert result.exit_status == 1
    assert at_s - 0.01 <= m["controller_time_s"] < duration_s, m["supervisor"]
    frames = _read_blf(result.rundir.can_log_path)
    assert len(frames) == m["can_log"]["frames"]
    safe = [f for f in frames if f.arbitration_id == VALVE_RPDO
            and int.from_bytes(f.data[:2], "little") == CW_DISABLED]
    assert safe, "no safe command (control word DISABLED) went out"
    # not left enabled: disabled, or in its fault reaction or hold (the RPDO watchdog may trip the
    # reaction just before the pair closes, on a busy host, before the next period ends it)
    assert pair.node.devices["valve"].valve.state in ("DISABLED", "FAULT_REACTION", "FAULT_HOLD")
    return m, frames, pair


def test_heartbeat_loss_mid_run_latches_fault(paper, tmp_path):
    def mute(pair):
        pair.node.devices["p2"].heartbeat_muted = True
    m, frames, pair = _fault_run(paper, tmp_path, mute)
    assert m["supervisor"]["fault_reason"] == "device_fault"
    assert "p2 (node 4): no heartbeat for" in m["supervisor"]["operator_message"] or \
        any("p2 (node 4): no heartbeat for" in e["message"] for e in m["supervisor"]["events"])
    _assert_log_complete(frames, pair)


def test_an_emcy_latches_fault_with_its_meaning(paper, tmp_path):
    m, frames, pair = _fault_run(paper, tmp_path, lambda pair: pair.node.devices["encoder"].send_emcy(0x8120))
    assert m["supervisor"]["fault_reason"] == "device_fault"
    assert m["link"]["emcy"][0] == {"node": "encoder", "code": "0x8120", "meaning": "CAN in error passive mode",
                                    "register": 1}
    assert any(f.arbitration_id == 0x082 for f in frames)
    _assert_log_complete(frames, pair)


def test_the_valve_status_word_leaving_active_latches_fault(paper, tmp_path):
    m, frames, pair = _fault_run(paper, tmp_path,
                                 lambda pair: pair.node.devices["valve"].valve.set_enable_input(False))
    assert m["supervisor"]["fault_reason"] == "valve_fault"
    assert any("DISABLED (CiA 408), not ACTIVE" in e["message"] for e in m["supervisor"]["events"])
    _assert_log_complete(frames, pair)


def test_a_node_sent_to_pre_operational_by_someone_else_latches_fault(paper, tmp_path):
    def third_party(pair):
        pair.third_party.send(can.Message(arbitration_id=0x000, data=[0x80, 3], is_extended_id=False))
    m, frames, pair = _fault_run(paper, tmp_path, third_party)
    assert m["supervisor"]["fault_reason"] == "device_fault"
    assert any("p1 (node 3) left OPERATIONAL: its heartbeat says PRE-OPERATIONAL" in e["message"]
               for e in m["supervisor"]["events"])
    assert any(f.arbitration_id == 0x000 and bytes(f.data) == b"\x80\x03" for f in frames)  # logged
    _assert_log_complete(frames, pair)


def test_a_malformed_pdo_latches_fault(paper, tmp_path):
    def third_party(pair):
        pair.third_party.send(can.Message(arbitration_id=0x182, data=[1, 2, 3], is_extended_id=False))
    m, frames, pair = _fault_run(paper, tmp_path, third_party)
    assert m["supervisor"]["fault_reason"] == "transport_error"
    assert any("3 data bytes, its mapping has 4" in e["message"] for e in m["supervisor"]["events"])
    assert m["link"]["rejected_by_reason"]["pdo_length"] == 1            # the frame that faulted, counted
    assert any(f.arbitration_id == 0x182 and len(f.data) == 3 for f in frames)
    _assert_log_complete(frames, pair)


def test_hil_run_rig_without_devices_fails_at_boot_with_a_clear_line(tmp_path, capsys):
    channel = f"test-canopen-{uuid.uuid4().hex[:6]}"
    rig = _edited_rig(tmp_path, "boot_timeout_s = 5.0", "boot_timeout_s = 0.2")
    status = cli.main(["run", "--rig", str(rig), "--duration-s", "0.1", "--out", str(tmp_path / "runs"),
                       "-i", "virtual", "-c", channel])
    err = capsys.readouterr().err
    assert status == 2
    assert "valve (node 1): no boot-up message within 0.2 s of the NMT reset" in err


#: A real-time run that missed more of its deadlines than this was starved by the host: what
#: faulted it first says nothing of the heartbeat's supervision.
STARVED_MISS_RATE = 0.5


def _heartbeat_loss_run(tmp_path):
    """One 3 s real-time run over CANopen whose encoder stops its heartbeat 0.3 s after the
    controller went active; (its metrics, its run directory)."""
    scenario = load_scenario(RIG_SCENARIO)
    case = scenario.case("case1")
    pair = Pair(scenario.with_valve(case.eps_m[0], case.valve_mode), mode="realtime", period_s=0.001)
    try:
        def mute_once_in_the_loop(text: str) -> None:      # not during a slow bring-up
            if "controller in the loop" in text:
                threading.Timer(0.3, lambda: setattr(pair.node.devices["encoder"], "heartbeat_muted", True)).start()
        result = run_controller_node(pair.controller_bus, _options(tmp_path, 3.0, mode="realtime", rate_hz=1000.0,
                                                                   sensor_timeout_s=0.2, scenario=RIG_SCENARIO,
                                                                   eps_m=case.eps_m[0], valve_mode=case.valve_mode),
                                     emit=mute_once_in_the_loop)
        time.sleep(0.05)
    finally:
        pair.close()
    return result.metrics, result.rundir


@pytest.mark.slow
def test_realtime_supervision_latches_fault_on_heartbeat_loss(tmp_path):
    """The real-time loop over CANopen (SYNC from python-canopen's producer) maps a node's
    lost heartbeat to FAULT device_fault, and the safe command goes out.

    With the rig scenario's valve-aware law, which holds its command over periods without a
    fresh sample, not the paper's gains, which limit-cycle when a busy host leaves such periods
    (as in test_run_motion's real-time hold): beside four busy processes (76-93 % of the
    deadlines missed) ARCBF's guard handed over to the PID in 5 of 8 runs, and in 1 the PID's
    limit cycle reached the 2 deg tracking limit before the encoder's heartbeat was missed
    (FAULT tracking_limit; so in 1 of 50 runs of tests/fuzz with this file). The valve-aware
    law (44-94 % missed) faulted on the encoder's heartbeat in 28 of 28, with one hand-over.
    A run the host starves (over half its deadlines missed: the pair shares one interpreter
    here) may fault on what the starving did first: beside a SCHED_FIFO job, 83.5 % missed,
    the command swung +-10 V and an estimated pressure passed 1.5 Ps (FAULT measurement_error
    at 0.49 s, before the heartbeat's 0.35 s consumer time had run out). Such a run is run
    again, once; a run that was not starved must fault on the heartbeat."""
    m, rundir = _heartbeat_loss_run(tmp_path / "first")
    starved = m["timing"]["deadline_miss_rate"] > STARVED_MISS_RATE
    if m["supervisor"]["fault_reason"] != "device_fault" and starved:
        m, rundir = _heartbeat_loss_run(tmp_path / "again")
    assert m["outcome"] == "fault" and m["supervisor"]["fault_reason"] == "device_fault", (
        m["supervisor"]["events"], m["timing"]["deadline_miss_rate"])
    assert any("encoder (node 2): no heartbeat for" in e["message"] for e in m["supervisor"]["events"])
    frames = _read_blf(rundir.can_log_path)
    assert any(f.arbitration_id == VALVE_RPDO and int.from_bytes(f.data[:2], "little") == CW_DISABLED
               for f in frames)
    assert m["rig"]["sync_source"] == "producer"
