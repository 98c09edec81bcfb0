"""``hil fuzz --frames N``: random and mutated frames against the controller's receiver, and
what plausibility then catches.

A stream of valid sensor frames (ArmEncoder with a slowly moving angle, ArmAcceleration,
Pressures, each with its next alive counter) is fed to the controller's
:class:`~hil.can.native.receiver.FrameReceiver`; ``N`` frames are mixed in, half random (a
controller receive ID or another, a random length, random bytes, sometimes the error or
remote flag) and half mutations of the valid frame about to be sent (1-8 bits flipped, its
length changed, or its counter repeated or skipped). Reported:

* **crashes**: any exception out of ``accept`` (must be 0: a bad frame is a counted
  rejection, never a traceback);
* **accepted corrupt frames**: frames whose bytes are not a valid frame's but which passed
  the CRC-8 and the counter, by message, beside the AUTOSAR E2E profile 2 residual for a
  random frame on a receive ID of the right length (a CRC-8 match, 1/256, times the one
  counter value the receiver takes next, 1/16: 1/4096);
* **caught by plausibility**: of the accepted corrupt ArmEncoder frames, those whose angle
  (against the angle before it) or rate :class:`~hil.loops.plausibility.PlausibilityMonitor`
  refuses. A corruption of the low bits of the angle within one period's plausible motion
  cannot be told from motion and is not caught.

The random draws come from ``--seed``, so a run is reproducible.
"""

from __future__ import annotations

import math
import random
import time

import can

from controller.params import load_paper_scenario
from controller.types import Measurement
from hil.can.native import protocol
from hil.can.native.links import controller_rx_ids
from hil.can.native.receiver import FrameReceiver
from hil.loops.plausibility import ImplausibleSample, PlausibilityMonitor, limits_for

#: The E2E profile 2 residual of a random frame of the right ID and length: CRC-8 x counter.
THEORETICAL_RESIDUAL = 1.0 / 256.0 / 16.0
SENSOR_FRAMES = ("ArmEncoder", "ArmAcceleration", "Pressures")


def fuzz(frames: int, seed: int = 0) -> dict:
    """Feed ``frames`` random and mutated frames (see the module docstring); the figures."""
    rng = random.Random(seed)
    receiver = FrameReceiver(node="CONTROLLER")
    scenario = load_paper_scenario()
    period = scenario.timing.control_period_s
    monitor = PlausibilityMonitor(limits_for(scenario, period))
    counters = {name: protocol.AliveCounter() for name in SENSOR_FRAMES}
    rx_ids = controller_rx_ids()
    crashes: list[str] = []
    accepted_corrupt: dict[str, int] = {}
    random_on_rx = random_accepted = mutated = mutated_accepted = 0
    corrupt_angles = caught = 0
    valid_sent = 0
    last_q: float | None = None
    k = 0
    start = time.perf_counter()

    def valid(name: str) -> can.Message:
        t = k * period
        q = 0.05 * math.sin(0.5 * t)
        values = {"ArmEncoder": {"angle_rad": q, "rate_rad_s": 0.025 * math.cos(0.5 * t)},
                  "ArmAcceleration": {"accel_rad_s2": -0.0125 * math.sin(0.5 * t)},
                  "Pressures": {"p1_pa": 9e6 + 1e5 * math.sin(t), "p2_pa": 3e6, "ps_pa": 2.1e7}}[name]
        return protocol.encode(name, values, counters[name].next())

    def take(msg: can.Message) -> object:
        try:
            return receiver.accept(msg)
        except Exception as exc:                     # the one thing this benchmark is for
            crashes.append(f"{type(exc).__name__}: {exc} (id {msg.arbitration_id:#x}, data {bytes(msg.data).hex()})")
            return None

    frame_lengths = {(spec.frame_id, spec.length_bytes) for spec in protocol.message_specs().values()}

    def note_corrupt(decoded) -> None:
        """An accepted corrupt frame: counted by message; an angle frame put to plausibility."""
        nonlocal corrupt_angles, caught
        accepted_corrupt[decoded.name] = accepted_corrupt.get(decoded.name, 0) + 1
        if decoded.name == "ArmEncoder":
            corrupt_angles += 1
            caught += _caught(monitor, last_q, float(decoded["angle_rad"]), float(decoded["rate_rad_s"]),
                              k * period)

    injected = 0
    while injected < frames:
        name = SENSOR_FRAMES[k % len(SENSOR_FRAMES)]
        good = valid(name)
        roll = rng.random()
        if roll < 0.5:
            # a random frame, mostly on the controller's receive IDs
            arbitration_id = rng.choice(rx_ids) if rng.random() < 0.8 else rng.randrange(0x800)
            dlc = rng.randrange(9)
            msg = can.Message(arbitration_id=arbitration_id, data=bytes(rng.randrange(256) for _ in range(dlc)),
                              is_extended_id=False, is_error_frame=rng.random() < 0.02,
                              is_remote_frame=rng.random() < 0.02)
            injected += 1
            decoded = take(msg)
            if (arbitration_id, dlc) in frame_lengths and not msg.is_error_frame and not msg.is_remote_frame:
                random_on_rx += 1
                if decoded is not None:
                    random_accepted += 1
                    note_corrupt(decoded)
        else:
            data = bytearray(good.data)
            how = rng.random()
            if how < 0.6:
                for _ in range(rng.randint(1, 8)):
                    bit = rng.randrange(len(data) * 8)
                    data[bit // 8] ^= 1 << (bit % 8)
            elif how < 0.8:
                data = data[:rng.randrange(len(data))] if rng.random() < 0.5 else data + bytes([rng.randrange(256)])
            else:
                data[1] = (data[1] & 0xF0) | ((data[1] + rng.choice((-1, 1, 2, 5))) & 0x0F)   # the counter nibble
            msg = can.Message(arbitration_id=good.arbitration_id, data=bytes(data), is_extended_id=False)
            injected += 1
            mutated += 1
            if bytes(data) != bytes(good.data):
                decoded = take(msg)
                if decoded is not None:
                    mutated_accepted += 1
                    note_corrupt(decoded)
        # the valid frame goes out too, so the stream (and the receiver's counters) goes on
        decoded = take(good)
        valid_sent += 1
        if decoded is not None and decoded.name == "ArmEncoder":
            last_q = float(decoded["angle_rad"])
        k += 1
    wall = time.perf_counter() - start
    accepted_total = random_accepted + mutated_accepted
    return {
        "frames": injected, "seed": seed, "valid_frames": valid_sent, "crashes": len(crashes),
        "crash_examples": crashes[:5],
        "random_frames_on_receive_ids_of_the_right_length": random_on_rx,
        "random_accepted": random_accepted,
        "random_accepted_rate": random_accepted / random_on_rx if random_on_rx else math.nan,
        "theoretical_residual": THEORETICAL_RESIDUAL,
        "mutated_frames": mutated, "mutated_accepted": mutated_accepted,
        "accepted_corrupt_total": accepted_total, "accepted_corrupt_by_message": accepted_corrupt,
        "corrupt_angle_frames": corrupt_angles, "caught_by_plausibility": caught,
        "rejected_by_reason": {str(r): n for r, n in receiver.counts.by_reason().items() if n},
        "wall_s": wall, "frames_per_s": (injected + valid_sent) / wall if wall > 0 else math.nan,
    }


def _caught(monitor: PlausibilityMonitor, last_q: float | None, q: float, dq: float, t_s: float) -> int:
    """1 if the plausibility monitor refuses angle ``q`` and rate ``dq`` right after ``last_q``, else 0."""
    monitor.reset()
    if last_q is not None:
        monitor.check(t_s, _angle(last_q))
    try:
        monitor.check(t_s + monitor.limits.period_s, _angle(q, dq))
    except ImplausibleSample:
        return 1
    return 0


def _angle(q: float, dq: float = math.nan) -> Measurement:
    nan = math.nan
    return Measurement(q_rad=q, dq_rad_s=dq, ddq_rad_s2=nan, p1_pa=nan, p2_pa=nan, ps_pa=nan)


def format_figures(f: dict) -> str:
    lines = [
        f"hil fuzz: {f['frames']} random and mutated frames among {f['valid_frames']} valid ones (seed {f['seed']}), "
        f"{f['frames_per_s']:.0f} frames/s",
        f"  crashes: {f['crashes']}" + (f"  e.g. {f['crash_examples'][0]}" if f["crash_examples"] else ""),
        f"  random frames on a receive ID with its length: {f['random_frames_on_receive_ids_of_the_right_length']}, "
        f"accepted {f['random_accepted']} ({f['random_accepted_rate']:.2e}; E2E profile 2 residual: 1/256 = "
        f"3.9e-03 from the CRC-8 alone for a message whose counter the receiver has not seen yet, "
        f"{f['theoretical_residual']:.2e} = 1/256 x 1/16 with its counter)",
        f"  mutated valid frames: {f['mutated_frames']}, accepted {f['mutated_accepted']}",
        f"  accepted corrupt frames by message: {f['accepted_corrupt_by_message'] or 'none'}",
        f"  of which angle frames: {f['corrupt_angle_frames']}, caught by plausibility {f['caught_by_plausibility']}",
        f"  rejected: {f['rejected_by_reason']}",
    ]
    return "\n".join(lines)
