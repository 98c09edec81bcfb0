"""Time for the real-time loop: absolute deadlines, timer slack, SCHED_FIFO, a core, the GC kept out.

:class:`LoopClock` sleeps until ``spin_s`` before a deadline, then spins to it (Linux
wakes a sleeping thread ~50-100 us late; the spin absorbs that), with the thread's timer
slack set low. :func:`realtime_priority` runs a block in ``SCHED_FIFO`` where the process
may (CAP_SYS_NICE), :func:`pinned_to_core` on one core (``--cpu``: an isolated one on a rig
PC; what else the run starts, the telemetry worker first, is kept off it with
:func:`keep_off_core`), :func:`gc_paused` with the garbage collector collected, frozen and off.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import sys
import threading
import time
from collections.abc import Iterator
from typing import Protocol

from controller.errors import ConfigError

DEFAULT_SPIN_S = 200e-6
"""Spin (busy-wait) this last part of each period instead of sleeping: Linux wakes a
sleeping thread ~50-100 us late; the spin absorbs that."""


class Clock(Protocol):
    """Loop time: ``now()`` in seconds (monotonic), ``sleep_until(t)``, and ``wall()``
    (the time.time() domain of CAN timestamps)."""

    def now(self) -> float: ...

    def sleep_until(self, deadline: float) -> None: ...

    def wall(self) -> float: ...


class LoopClock:
    """``time.perf_counter`` deadlines: sleep until ``spin_s`` before, then spin.

    Args:
        spin_s: busy-wait this long before each deadline.
        timer_slack_s: on Linux, set the calling thread's timer slack (``prctl
            PR_SET_TIMERSLACK``; default 50 us) so ``time.sleep`` wakes closer to its time
            (measured here: median oversleep 85 us -> 25 us). None leaves it.
    """

    def __init__(self, spin_s: float = DEFAULT_SPIN_S, timer_slack_s: float | None = 1e-6) -> None:
        self.spin_s = spin_s
        self.now = time.perf_counter
        self.wall = time.time
        self.timer_slack_set = timer_slack_s is not None and set_timer_slack(timer_slack_s)

    def sleep_until(self, deadline: float) -> None:
        now = time.perf_counter
        remaining = deadline - now()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while now() < deadline:
            pass


PR_SET_TIMERSLACK = 29


def set_timer_slack(slack_s: float) -> bool:
    """Set the calling thread's timer slack (Linux ``prctl``); return whether it worked."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_TIMERSLACK, max(1, int(slack_s * 1e9)), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


@contextlib.contextmanager
def realtime_priority(priority: int | None) -> Iterator[int | None]:
    """Run the block with the calling thread in ``SCHED_FIFO`` at ``priority`` (1..99).

    As ros2_control's controller manager does for its update thread. Needs
    CAP_SYS_NICE (root); without it the block runs at normal priority. Yields the
    priority in effect (None: normal scheduling); the old policy is restored after.
    """
    if not priority or not hasattr(os, "sched_setscheduler"):
        yield None
        return
    old_policy = os.sched_getscheduler(0)
    old_param = os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (PermissionError, OSError):
        yield None
        return
    try:
        yield int(priority)
    finally:
        try:
            os.sched_setscheduler(0, old_policy, old_param)
        except OSError:
            pass


class CoreError(ConfigError):
    """A core the process may not run on was asked for (``--cpu``)."""


def usable_cores() -> frozenset[int]:
    """The cores this process may run on (its affinity; empty where the platform cannot say)."""
    try:
        return frozenset(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return frozenset()


def other_cores(cpu: int | None) -> frozenset[int] | None:
    """The usable cores but ``cpu``: where a helper process of a run pinned to ``cpu`` goes
    (None: no core asked, or ``cpu`` is the only one, so there is nowhere else)."""
    if cpu is None:
        return None
    rest = usable_cores() - {cpu}
    return rest or None


def keep_off_core(pid: int, cpu: int | None) -> list[int] | None:
    """Set process ``pid``'s affinity (its main thread, and the threads it starts later) to
    the usable cores but ``cpu``; the cores it was given (None: no core asked, nowhere else
    to go, or a process that is gone)."""
    cores = other_cores(cpu)
    if not cores:
        return None
    try:
        os.sched_setaffinity(pid, cores)
    except (AttributeError, OSError):
        return None
    return sorted(cores)


@contextlib.contextmanager
def pinned_to_core(cpu: int | None) -> Iterator[int | None]:
    """Run the block with the calling thread on core ``cpu`` alone (its affinity, as
    ``taskset -c`` or a ros2_control update thread's ``cpu_affinity`` sets it); the old
    affinity is restored after. Yields the core in effect (None: none asked, or the
    platform has no affinity). A core the process may not use is :class:`CoreError`: a
    bad ``--cpu`` is a configuration error, found before the run
    (:func:`check_core`), not a run on some other core.
    """
    if cpu is None or not hasattr(os, "sched_setaffinity"):
        yield None
        return
    check_core(cpu)
    old = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu})                  # pid 0: the calling thread
    try:
        yield cpu
    finally:
        try:
            os.sched_setaffinity(0, old)
        except OSError:
            pass


def check_core(cpu: int) -> None:
    """Raises :class:`CoreError` unless ``cpu`` is one of this process's usable cores."""
    cores = usable_cores()
    if cores and cpu not in cores:
        raise CoreError(f"--cpu {cpu}: not one of the cores this process may use "
                        f"({', '.join(str(c) for c in sorted(cores))})")


#: Depth of nested :func:`gc_paused` blocks (the outermost one unfreezes the heap).
_gc_pause_depth = 0
_gc_pause_lock = threading.Lock()


@contextlib.contextmanager
def gc_paused(enabled: bool = True) -> Iterator[None]:
    """Collect, freeze and disable the garbage collector for the block; restore after.

    A full collection walks the whole heap: most of a second for a large one, longer than a
    CANopen node's heartbeat consumer time. The controller node therefore pauses the collector
    before its bring-up (:func:`hil.node.run.run_controller_node`), and the loop's own block,
    nested in that one, collects only what was allocated since the heap was frozen. The
    outermost block unfreezes the heap.
    """
    global _gc_pause_depth
    if not enabled:
        yield
        return
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    with _gc_pause_lock:
        _gc_pause_depth += 1
    try:
        yield
    finally:
        with _gc_pause_lock:
            _gc_pause_depth -= 1
            outermost = _gc_pause_depth == 0
        if outermost:
            gc.unfreeze()
        if was_enabled:
            gc.enable()
