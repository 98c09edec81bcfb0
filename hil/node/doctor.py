"""``hil doctor``: what a rig PC needs for a shift of real time, checked on this host.

Each check reads the kernel's own files (``/proc``, ``/sys``) or asks the kernel, and says
OK, WARN (works, with less margin) or MISSING (a rig should not run without it), with
what to do. What a rig PC needs, and why:

* **cores**: the loop, the CAN adapter's interrupts and the telemetry worker each want a
  core of their own; 4 or more (2 is what this project's CI hosts have, and where a
  30-minute soak misses 1-5 % of the deadlines).
* **a PREEMPT_RT kernel** (``/sys/kernel/realtime`` = 1, or PREEMPT_RT in the version): a
  stock kernel's worst-case wake-up latency is milliseconds, an RT kernel's tens of us.
* **isolcpus / nohz_full** on the kernel command line: a core the scheduler leaves to the
  loop (``--cpu N`` puts the loop thread there and keeps the telemetry worker off it).
* **SCHED_FIFO allowed** (root, CAP_SYS_NICE or an RLIMIT_RTPRIO): the loop asks for
  priority 50 (``--rt-priority``); without it it runs at normal priority.
* **memory locking** (root, CAP_IPC_LOCK or an unlimited RLIMIT_MEMLOCK): a page fault in
  the loop is a stall.
* **RT throttling off** (``/proc/sys/kernel/sched_rt_runtime_us`` = -1): with the default
  0.95 s per second a busy FIFO thread is stopped for 50 ms each second.
* **the CPU governor** ``performance`` where cpufreq exists: a core that clocks down
  between periods wakes late.
* **SocketCAN** (``socket(AF_CAN)``) and a CAN interface (``/sys/class/net/*/type`` 280).
* **the CAN adapter's interrupts** (``/proc/interrupts`` lines naming can) pinned away
  from the loop's isolated cores.
"""

from __future__ import annotations

import os
import platform
import socket
from dataclasses import dataclass
from pathlib import Path

OK, WARN, MISSING = "OK", "WARN", "MISSING"
#: The fewest cores a rig PC should have (loop, CAN interrupts, telemetry, the rest).
RIG_CORES = 4
CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23
ARPHRD_CAN = 280


@dataclass(frozen=True)
class Check:
    """One line of the report."""

    name: str
    status: str
    detail: str
    fix: str = ""


def _read(path: Path) -> str | None:
    try:
        return path.read_text()
    except OSError:
        return None


def _capabilities(proc: Path) -> int:
    for line in (_read(proc / "self" / "status") or "").splitlines():
        if line.startswith("CapEff:"):
            return int(line.split()[1], 16)
    return 0


def _limit(proc: Path, name: str) -> str | None:
    """The soft limit of ``/proc/self/limits``' row ``name`` ("unlimited" or a number)."""
    for line in (_read(proc / "self" / "limits") or "").splitlines():
        if line.startswith(name):
            parts = line[len(name):].split()
            return parts[0] if parts else None
    return None


def rt_throttling_us(proc: Path = Path("/proc")) -> int | None:
    """``kernel.sched_rt_runtime_us`` (-1: RT throttling off), None where unknown."""
    try:
        return int((_read(proc / "sys" / "kernel" / "sched_rt_runtime_us") or "").strip())
    except ValueError:
        return None


def check_host(*, proc: Path = Path("/proc"), sys_root: Path = Path("/sys"),
               cores: int | None = None, kernel_version: str | None = None,
               can_socket: bool | None = None) -> list[Check]:
    """Every check of the module docstring, on this host (the arguments stand in for it in tests)."""
    checks: list[Check] = []
    n = os.cpu_count() if cores is None else cores
    checks.append(Check("cores", OK if (n or 0) >= RIG_CORES else WARN, f"{n} cores",
                        "" if (n or 0) >= RIG_CORES else
                        f"a rig PC wants {RIG_CORES} or more: the loop, the CAN interrupts and telemetry each on its own"))

    version = platform.version() if kernel_version is None else kernel_version
    realtime = (_read(sys_root / "kernel" / "realtime") or "").strip() == "1" or "PREEMPT_RT" in version
    checks.append(Check("PREEMPT_RT kernel", OK if realtime else MISSING,
                        version.strip()[:80] or "unknown",
                        "" if realtime else "install a PREEMPT_RT kernel (Debian: linux-image-rt-amd64)"))

    cmdline = (_read(proc / "cmdline") or "").split()
    isolated = [a for a in cmdline if a.startswith(("isolcpus=", "nohz_full="))]
    checks.append(Check("isolated cores", OK if isolated else WARN,
                        " ".join(isolated) or "none on the kernel command line",
                        "" if isolated else "boot with isolcpus=N nohz_full=N and run the loop there (--cpu N)"))

    caps = _capabilities(proc)
    root = os.geteuid() == 0 if hasattr(os, "geteuid") else False
    rtprio = _limit(proc, "Max realtime priority")
    fifo = root or bool(caps >> CAP_SYS_NICE & 1) or (rtprio not in (None, "0"))
    checks.append(Check("SCHED_FIFO allowed", OK if fifo else MISSING,
                        "root" if root else f"CAP_SYS_NICE {'yes' if caps >> CAP_SYS_NICE & 1 else 'no'}, "
                        f"RLIMIT_RTPRIO {rtprio}",
                        "" if fifo else "run as root, setcap cap_sys_nice, or set rtprio 99 in /etc/security/limits.conf"))

    memlock = _limit(proc, "Max locked memory")
    lock = root or bool(caps >> CAP_IPC_LOCK & 1) or memlock == "unlimited"
    checks.append(Check("memory locking", OK if lock else WARN,
                        "root" if root else f"RLIMIT_MEMLOCK {memlock}",
                        "" if lock else "set memlock unlimited in /etc/security/limits.conf"))

    runtime = (_read(proc / "sys" / "kernel" / "sched_rt_runtime_us") or "").strip()
    unthrottled = runtime == "-1"
    checks.append(Check("RT throttling off", OK if unthrottled else WARN,
                        f"sched_rt_runtime_us = {runtime or 'unknown'}",
                        "" if unthrottled else "sysctl -w kernel.sched_rt_runtime_us=-1"))

    governors = sorted({(_read(p) or "").strip() for p in
                        (sys_root / "devices" / "system" / "cpu").glob("cpu[0-9]*/cpufreq/scaling_governor")})
    if not governors:
        checks.append(Check("CPU governor", OK, "no cpufreq (a VM, or fixed clocks)"))
    else:
        fast = governors == ["performance"]
        checks.append(Check("CPU governor", OK if fast else WARN, ", ".join(governors),
                            "" if fast else "cpupower frequency-set -g performance"))

    if can_socket is None:
        try:
            socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
            can_socket = True
        except (OSError, AttributeError):
            can_socket = False
    interfaces = sorted(p.parent.name for p in (sys_root / "class" / "net").glob("*/type")
                        if (_read(p) or "").strip() == str(ARPHRD_CAN))
    checks.append(Check("SocketCAN", OK if can_socket else MISSING,
                        ("available" if can_socket else "socket(AF_CAN) fails")
                        + (f"; interfaces {', '.join(interfaces)}" if interfaces else "; no CAN interface"),
                        "" if can_socket else "load can, can_raw (modprobe) and the adapter's driver; "
                                              "a desk without one: the remote hub (README)"))

    irqs = []
    for line in (_read(proc / "interrupts") or "").splitlines():
        fields = line.split()
        if len(fields) > 1 and fields[0].rstrip(":").isdigit() and "can" in fields[-1].lower():
            irqs.append(fields[0].rstrip(":"))
    if not irqs:
        checks.append(Check("CAN interrupts", WARN if can_socket else OK,
                            "no interrupt names a CAN adapter" + ("" if can_socket else " (no adapter)"),
                            "pin the adapter's IRQ off the loop's core: echo CPU > /proc/irq/N/smp_affinity_list"
                            if can_socket else ""))
    else:
        where = {irq: (_read(proc / "irq" / irq / "smp_affinity_list") or "?").strip() for irq in irqs}
        checks.append(Check("CAN interrupts", OK, ", ".join(f"IRQ {i} on CPUs {c}" for i, c in where.items()),
                            "keep them off the loop's isolated core"))
    return checks


def format_checks(checks: list[Check]) -> str:
    width = max(len(c.name) for c in checks)
    lines = [f"{c.status:<8} {c.name:<{width}}  {c.detail}" + (f"\n{'':<8} {'':<{width}}  -> {c.fix}" if c.fix else "")
             for c in checks]
    missing = [c.name for c in checks if c.status == MISSING]
    lines.append(f"hil doctor: {'missing for a rig: ' + ', '.join(missing) if missing else 'nothing missing for a rig'}"
                 f" ({sum(c.status == WARN for c in checks)} warnings)")
    return "\n".join(lines)
