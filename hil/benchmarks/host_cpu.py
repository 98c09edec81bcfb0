"""Where a host's CPU time went between two samples: this program, other processes, the hypervisor.

A soak's bad minute is either this program's (the loop, the emulator, the hub, the telemetry
worker) or the host's: another job, or a virtual machine's host taking the CPUs away (*steal*,
the time a VM's virtual CPUs were ready to run and did not, Linux's ``/proc/stat``). A
:class:`CpuSample` holds the machine's counters (``/proc/stat``'s first line) and the CPU time
of a process and all its descendants (``/proc/<pid>/stat``, utime + stime, the threads
included); :func:`cpu_shares` says what share of the machine's CPU time between two samples
each took. Linux only; elsewhere :func:`sample_cpu` gives None.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

PROC = Path("/proc")


#: What each of the tree's processes is, by a part of its command line (the root is the
#: ``controller``, the loop's process; a descendant that matches none is ``other``).
ROLES = (("hub", "hil.can.hub_server"), ("emulator", "plant_emulator"),
         ("emulator", "plant-emulator"), ("telemetry", "hil.telemetry.worker"))
ROLE_NAMES = ("controller", "emulator", "hub", "telemetry", "other")


@dataclass(frozen=True)
class CpuSample:
    """The host's CPU counters at one instant, in clock ticks (``SC_CLK_TCK``)."""

    total_ticks: int          #: every CPU's time, idle and steal included
    busy_ticks: int           #: user, nice, system, irq and softirq: time something ran
    steal_ticks: int          #: a VM's CPUs ready to run while the hypervisor ran others
    ours_ticks: int           #: the root process and its descendants, user + system
    #: ``ours_ticks`` by process role (:data:`ROLE_NAMES`), as (role, ticks) pairs
    ours_by_role: tuple[tuple[str, int], ...] = ()


def _stat_fields(pid: int) -> list[str] | None:
    try:
        text = (PROC / str(pid) / "stat").read_text()
    except OSError:
        return None
    return text[text.rindex(")") + 2:].split()         # after "pid (comm) "; comm may hold spaces


def _role(pid: int) -> str:
    try:
        cmdline = (PROC / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return "other"
    return next((role for role, mark in ROLES if mark in cmdline), "other")


def process_tree_ticks(root_pid: int) -> int:
    """utime + stime (ticks) of ``root_pid`` and every live descendant."""
    return sum(ticks for _role_name, ticks in process_tree_roles(root_pid))


def _children(pid: int) -> list[int] | None:
    """``pid``'s child processes, from each of its threads' ``children`` file (Linux 3.5+);
    None where the kernel has none."""
    found: list[int] = []
    try:
        tasks = list((PROC / str(pid) / "task").iterdir())
    except OSError:
        return []                                        # gone
    for task in tasks:
        try:
            found.extend(int(child) for child in (task / "children").read_text().split())
        except FileNotFoundError:
            if task.exists():
                return None                              # no children files in this kernel
        except OSError:
            pass                                         # the thread ended while we looked
    return found


def _descendants_by_children(root_pid: int) -> set[int] | None:
    """``root_pid`` and its descendants through the ``children`` files (:func:`_children`);
    None where the kernel has none."""
    ours: set[int] = set()
    todo = [root_pid]
    while todo:
        pid = todo.pop()
        if pid in ours:
            continue
        ours.add(pid)
        children = _children(pid)
        if children is None:
            return None
        todo.extend(children)
    return ours


def _descendants_by_scan(root_pid: int) -> set[int]:
    """``root_pid`` and its descendants from every process's parent (all of ``/proc``)."""
    parent: dict[int, int] = {}
    for entry in PROC.iterdir():
        if entry.name.isdigit():
            fields = _stat_fields(int(entry.name))
            if fields is not None and len(fields) > 1:
                parent[int(entry.name)] = int(fields[1])
    ours = {root_pid}
    grew = True
    while grew:
        grew = False
        for pid, ppid in parent.items():
            if ppid in ours and pid not in ours:
                ours.add(pid)
                grew = True
    return ours


def process_tree_roles(root_pid: int) -> tuple[tuple[str, int], ...]:
    """utime + stime (ticks) of ``root_pid`` (``controller``) and its live descendants, summed
    by role (:data:`ROLES`), in :data:`ROLE_NAMES` order.

    The tree is walked through each process's ``children`` files, a few dozen reads: the soak
    samples from a thread of the loop's process, and each read lets go of the GIL, which the
    loop's thread then holds for up to the 5 ms switch interval (a scan of all of ``/proc``, 300
    reads, took about a second so, and the machine's counters read before it no longer matched
    the processes'). Where the kernel has no ``children`` files, all of ``/proc`` is scanned."""
    ours = _descendants_by_children(root_pid)
    if ours is None:
        ours = _descendants_by_scan(root_pid)
    by_role = dict.fromkeys(ROLE_NAMES, 0)
    for pid in ours:
        fields = _stat_fields(pid)
        if fields is None or len(fields) < 13:
            continue                                     # gone while we looked
        role = "controller" if pid == root_pid else _role(pid)
        by_role[role] += int(fields[11]) + int(fields[12])   # utime, stime
    return tuple(by_role.items())


def sample_cpu(root_pid: int | None = None) -> CpuSample | None:
    """The host's counters now, with ``root_pid``'s tree (this process by default); None
    where ``/proc/stat`` cannot be read."""
    # the tree first (the longer part), then the machine's counters, in every sample alike
    roles = process_tree_roles(os.getpid() if root_pid is None else root_pid)
    try:
        first = (PROC / "stat").read_text().split("\n", 1)[0].split()
    except OSError:
        return None
    if not first or first[0] != "cpu" or len(first) < 9:
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = (int(v) for v in first[1:9])
    return CpuSample(total_ticks=user + nice + system + idle + iowait + irq + softirq + steal,
                     busy_ticks=user + nice + system + irq + softirq, steal_ticks=steal,
                     ours_ticks=sum(ticks for _name, ticks in roles), ours_by_role=roles)


def cpu_shares(before: CpuSample | None, after: CpuSample | None) -> dict[str, float]:
    """Shares of the machine's CPU time between the samples (0-1, of all CPUs together):
    ``ours`` (the process tree) and each of its roles (``controller``, ``emulator``, ``hub``,
    ``telemetry``, ``other``: :data:`ROLE_NAMES`), ``others`` (every other process and the
    kernel's own work), ``steal`` (the hypervisor's); NaN where a sample is missing or no time
    passed. The same work taking a larger share in one minute than in another, in every one
    of our processes at once, is the host's CPUs running slower (a busy neighbour of a VM's
    host, a lower clock), which steal does not count. The counters are clock ticks (10 ms
    where ``SC_CLK_TCK`` is 100), the machine's and the processes' read a little apart: over a
    second a share is good to a few percent (it may pass 1), over a minute to a fraction of one."""
    nan = float("nan")
    if before is None or after is None or after.total_ticks <= before.total_ticks:
        return {"ours": nan, "others": nan, "steal": nan, **dict.fromkeys(ROLE_NAMES, nan)}
    total = after.total_ticks - before.total_ticks
    ours = max(0, after.ours_ticks - before.ours_ticks)
    busy = after.busy_ticks - before.busy_ticks
    earlier = dict(before.ours_by_role)
    roles = {role: max(0, ticks - earlier.get(role, 0)) / total for role, ticks in after.ours_by_role}
    return {"ours": ours / total, "others": max(0, busy - ours) / total,
            "steal": (after.steal_ticks - before.steal_ticks) / total,
            **{role: roles.get(role, nan) for role in ROLE_NAMES}}
