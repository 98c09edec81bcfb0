"""``hil doctor`` on a made-up host: each check reads the kernel's files it names."""

from __future__ import annotations

from pathlib import Path

from hil import cli
from hil.node.doctor import MISSING, OK, WARN, check_host, format_checks, rt_throttling_us


def _host(tmp_path: Path, *, rt: bool, isolated: bool, throttling: str, governor: str | None,
          can_irq: bool) -> tuple[Path, Path]:
    proc, sys_root = tmp_path / "proc", tmp_path / "sys"
    (proc / "self").mkdir(parents=True)
    (proc / "sys" / "kernel").mkdir(parents=True)
    (proc / "cmdline").write_text("BOOT_IMAGE=/vmlinuz root=/dev/sda1" + (" isolcpus=3 nohz_full=3" if isolated else ""))
    (proc / "self" / "status").write_text("Name:\tpython\nCapEff:\t0000000000000000\n")
    (proc / "self" / "limits").write_text("Max locked memory         65536                65536                bytes\n"
                                          "Max realtime priority     0                    0\n")
    (proc / "sys" / "kernel" / "sched_rt_runtime_us").write_text(throttling + "\n")
    (proc / "interrupts").write_text("           CPU0       CPU1\n  0:         10          0   IO-APIC    2-edge      timer\n"
                                     + (" 42:       1000          0   PCI-MSI 524288-edge      can0\n" if can_irq else ""))
    if can_irq:
        (proc / "irq" / "42").mkdir(parents=True)
        (proc / "irq" / "42" / "smp_affinity_list").write_text("0\n")
    (sys_root / "kernel").mkdir(parents=True)
    (sys_root / "kernel" / "realtime").write_text("1\n" if rt else "0\n")
    if governor:
        gov = sys_root / "devices" / "system" / "cpu" / "cpu0" / "cpufreq"
        gov.mkdir(parents=True)
        (gov / "scaling_governor").write_text(governor + "\n")
    net = sys_root / "class" / "net" / "can0"
    net.mkdir(parents=True)
    (net / "type").write_text("280\n")
    return proc, sys_root


def test_a_rig_pc_passes_and_a_desktop_is_told_what_is_missing(tmp_path, monkeypatch):
    monkeypatch.setattr("os.geteuid", lambda: 1000)
    proc, sys_root = _host(tmp_path / "rig", rt=True, isolated=True, throttling="-1", governor="performance",
                           can_irq=True)
    (proc / "self" / "limits").write_text("Max locked memory         unlimited            unlimited            bytes\n"
                                          "Max realtime priority     99                   99\n")
    rig = {c.name: c for c in check_host(proc=proc, sys_root=sys_root, cores=8, kernel_version="#1 SMP PREEMPT_RT",
                                         can_socket=True)}
    assert all(c.status == OK for c in rig.values()), [c for c in rig.values() if c.status != OK]
    assert "IRQ 42 on CPUs 0" in rig["CAN interrupts"].detail and "can0" in rig["SocketCAN"].detail
    assert rt_throttling_us(proc) == -1

    proc, sys_root = _host(tmp_path / "desk", rt=False, isolated=False, throttling="950000", governor="powersave",
                           can_irq=False)
    desk = {c.name: c for c in check_host(proc=proc, sys_root=sys_root, cores=2, kernel_version="#1 SMP PREEMPT_DYNAMIC",
                                          can_socket=False)}
    assert {n for n, c in desk.items() if c.status == MISSING} == {"PREEMPT_RT kernel", "SCHED_FIFO allowed", "SocketCAN"}
    assert {n for n, c in desk.items() if c.status == WARN} >= {"cores", "isolated cores", "RT throttling off",
                                                                "CPU governor", "memory locking"}
    assert "sched_rt_runtime_us=-1" in desk["RT throttling off"].fix
    text = format_checks(list(desk.values()))
    assert "missing for a rig: PREEMPT_RT kernel, SCHED_FIFO allowed, SocketCAN" in text
    assert rt_throttling_us(proc) == 950000


def test_hil_doctor_prints_every_check_and_exits_1_on_this_host(capsys):
    status = cli.main(["doctor"])
    out = capsys.readouterr().out
    for name in ("cores", "PREEMPT_RT kernel", "SCHED_FIFO allowed", "RT throttling off", "SocketCAN"):
        assert name in out
    assert status == (1 if "missing for a rig" in out else 0)
