"""Where the host's CPU went between two samples: this program's process tree, the others, steal."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import pytest

from hil.benchmarks.host_cpu import (ROLE_NAMES, CpuSample, cpu_shares, process_tree_roles,
                                     process_tree_ticks, sample_cpu)

linux = pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="Linux /proc only")


def test_the_shares_split_the_machines_time():
    a = CpuSample(total_ticks=1000, busy_ticks=300, steal_ticks=10, ours_ticks=100,
                  ours_by_role=(("controller", 70), ("hub", 30)))
    b = CpuSample(total_ticks=1200, busy_ticks=400, steal_ticks=30, ours_ticks=160,
                  ours_by_role=(("controller", 110), ("hub", 50)))
    shares = cpu_shares(a, b)
    assert {k: shares[k] for k in ("ours", "others", "steal", "controller", "hub")} == pytest.approx(
        {"ours": 0.3, "others": 0.2, "steal": 0.1, "controller": 0.2, "hub": 0.1})
    assert set(ROLE_NAMES) <= set(shares) and math.isnan(shares["emulator"])   # no such process


def test_ours_is_never_more_than_the_busy_time_leaves():
    # a process tree that ran more than the machine counted busy (ticks are sampled apart)
    a = CpuSample(total_ticks=1000, busy_ticks=300, steal_ticks=0, ours_ticks=100)
    b = CpuSample(total_ticks=1100, busy_ticks=320, steal_ticks=0, ours_ticks=130)
    assert cpu_shares(a, b)["others"] == 0.0


@pytest.mark.parametrize("before, after", [(None, None), (CpuSample(5, 1, 0, 1), None),
                                           (CpuSample(5, 1, 0, 1), CpuSample(5, 1, 0, 1))])
def test_no_sample_or_no_time_is_nan(before, after):
    assert all(math.isnan(v) for v in cpu_shares(before, after).values())


@linux
def test_a_busy_child_counts_as_ours():
    before = sample_cpu()
    # it burns 0.6 s of CPU (however busy the host), says so, then waits; its command line
    # names the hub's module: it counts as the hub
    child = subprocess.Popen([sys.executable, "-c", "import time\nwhile time.process_time() < 0.6: pass\n"
                              "print('burnt', flush=True)\ntime.sleep(60)  # hil.can.hub_server"],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "burnt"
        tree = process_tree_ticks(os.getpid())
        roles = dict(process_tree_roles(os.getpid()))
        after = sample_cpu()
    finally:
        child.kill()
        child.wait()
    tick = os.sysconf("SC_CLK_TCK")
    assert after.ours_ticks - before.ours_ticks >= 0.5 * tick      # the child's 0.6 s of CPU
    assert tree >= after.ours_ticks - tick // 10 and after.total_ticks > before.total_ticks
    assert roles["hub"] >= 0.5 * tick and list(roles) == list(ROLE_NAMES)
    shares = cpu_shares(before, after)
    assert 0.0 < shares["ours"] <= 1.0 and 0.0 <= shares["steal"] <= 1.0
    assert shares["hub"] > 0.0 and shares["ours"] == pytest.approx(
        sum(shares[r] for r in ROLE_NAMES))


@linux
def test_the_tree_by_children_files_is_the_tree_by_parents():
    """The walk through the ``children`` files finds what a scan of all of /proc finds."""
    from hil.benchmarks import host_cpu

    children = [subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"]) for _ in range(2)]
    try:
        walked = host_cpu._descendants_by_children(os.getpid())
        assert walked is not None, "this kernel has no children files"
        assert {c.pid for c in children} <= walked
        assert walked == host_cpu._descendants_by_scan(os.getpid())
    finally:
        for c in children:
            c.kill()
            c.wait()
