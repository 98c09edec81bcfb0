"""The loop's core (``--cpu``): the loop thread pinned, the run's other processes kept off it."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from controller.errors import ConfigError
from hil.loops import clock
from hil.loops.clock import CoreError, check_core, keep_off_core, other_cores, pinned_to_core

needs_two_cores = pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                                     reason="needs CPU affinity and two usable cores")


@needs_two_cores
def test_the_block_runs_on_its_core_alone_and_the_thread_gets_its_cores_back():
    before = os.sched_getaffinity(0)
    cpu = max(before)
    with pinned_to_core(cpu) as pinned:
        assert pinned == cpu and os.sched_getaffinity(0) == {cpu}
    assert os.sched_getaffinity(0) == before


@needs_two_cores
def test_the_pin_is_the_calling_thread_s_only():
    before = os.sched_getaffinity(0)
    seen = {}
    pinned, release = threading.Event(), threading.Event()

    def loop():
        with pinned_to_core(max(before)):
            pinned.set()
            release.wait(5.0)

    thread = threading.Thread(target=loop)
    thread.start()
    try:
        assert pinned.wait(5.0)
        seen["main"] = os.sched_getaffinity(0)
    finally:
        release.set()
        thread.join()
    assert seen["main"] == before


def test_no_core_asked_changes_nothing():
    before = os.sched_getaffinity(0)
    with pinned_to_core(None) as pinned:
        assert pinned is None and os.sched_getaffinity(0) == before
    assert other_cores(None) is None and keep_off_core(os.getpid(), None) is None


def test_a_core_the_process_may_not_use_is_a_configuration_error_before_anything_moves():
    before = os.sched_getaffinity(0)
    missing = max(before) + 1
    with pytest.raises(CoreError, match=rf"--cpu {missing}: not one of the cores this process may use"):
        with pinned_to_core(missing):
            pytest.fail("the block must not run")
    assert issubclass(CoreError, ConfigError)
    assert os.sched_getaffinity(0) == before
    with pytest.raises(CoreError):
        check_core(-1)


def test_a_single_core_leaves_nowhere_else_to_go(monkeypatch):
    monkeypatch.setattr(clock, "usable_cores", lambda: frozenset({0}))
    assert other_cores(0) is None
    assert keep_off_core(os.getpid(), 0) is None


@needs_two_cores
def test_another_process_is_kept_off_the_loop_s_core():
    cores = os.sched_getaffinity(0)
    cpu = max(cores)
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    try:
        given = keep_off_core(child.pid, cpu)
        assert given == sorted(cores - {cpu})
        assert os.sched_getaffinity(child.pid) == cores - {cpu}
    finally:
        child.stdin.close()
        child.wait(10)
    assert keep_off_core(child.pid, cpu) is None             # gone: nothing to set, no error
