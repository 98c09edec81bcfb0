"""Tests of ``tools/vcan_vm.py``: the throwaway QEMU VM with a real ``vcan0``.

The unmarked tests are fast and need no VM: the module load order computed from a
``modules.dep`` and the parsing of the serial console. The ``vcan`` tests boot the
VM (about 5 s each plus the command under TCG); they skip with the reason when the
VM cannot be prepared here, and fail instead when ``CI=true``.
"""

from __future__ import annotations

import json
import os
import pickle
import sys
import textwrap
from pathlib import Path

import pytest

from tools import vcan_vm
from tools.vcan_vm import (
    ConsoleParser,
    VmTimeoutError,
    VmUnavailableError,
    module_load_order,
)

# --------------------------------------------------------------------------- module order

# A cut-down modules.dep in depmod's format. virtio_pci's line lists virtio before
# virtio_ring, as depmod does, yet virtio_ring must load first (virtio needs it here).
FAKE_MODULES_DEP = """\
kernel/drivers/virtio/virtio_ring.ko:
kernel/drivers/virtio/virtio.ko: kernel/drivers/virtio/virtio_ring.ko
kernel/drivers/virtio/virtio_pci_modern_dev.ko:
kernel/drivers/virtio/virtio_pci.ko: kernel/drivers/virtio/virtio_pci_modern_dev.ko kernel/drivers/virtio/virtio.ko kernel/drivers/virtio/virtio_ring.ko
kernel/net/9p/9pnet.ko:
kernel/net/9p/9pnet_virtio.ko: kernel/net/9p/9pnet.ko kernel/drivers/virtio/virtio.ko kernel/drivers/virtio/virtio_ring.ko
kernel/net/can/can.ko:
kernel/net/can/can-raw.ko: kernel/net/can/can.ko
kernel/drivers/net/can/dev/can-dev.ko:
kernel/drivers/net/can/vcan.ko: kernel/drivers/net/can/dev/can-dev.ko
kernel/drivers/unrelated/foo.ko:
"""


def _deps(text: str) -> dict[str, list[str]]:
    return {
        h.strip(): t.split()
        for h, _, t in (ln.partition(":") for ln in text.splitlines())
    }


def test_module_order_loads_every_dependency_first() -> None:
    order = module_load_order(
        FAKE_MODULES_DEP, ["vcan", "can-raw", "9pnet_virtio", "virtio_pci"]
    )
    deps = _deps(FAKE_MODULES_DEP)
    assert len(order) == len(set(order)), "no module is loaded twice"
    for pos, mod in enumerate(order):
        for dep in deps[mod]:
            assert order.index(dep) < pos, f"{dep} must load before {mod}"
    assert order.index("kernel/drivers/virtio/virtio_ring.ko") < order.index(
        "kernel/drivers/virtio/virtio.ko"
    )


def test_module_order_contains_exactly_the_closure() -> None:
    order = module_load_order(FAKE_MODULES_DEP, ["vcan", "can_raw"])
    assert set(order) == {
        "kernel/drivers/net/can/dev/can-dev.ko",
        "kernel/drivers/net/can/vcan.ko",
        "kernel/net/can/can.ko",
        "kernel/net/can/can-raw.ko",
    }


def test_module_order_skips_builtin_and_rejects_unknown() -> None:
    builtin = ["kernel/fs/overlayfs/overlay.ko"]
    assert module_load_order(FAKE_MODULES_DEP, ["overlay"], builtin) == []
    with pytest.raises(VmUnavailableError, match="nosuchmod"):
        module_load_order(FAKE_MODULES_DEP, ["nosuchmod"], builtin)


def test_module_order_rejects_dangling_dependency() -> None:
    with pytest.raises(VmUnavailableError, match="missing.ko"):
        module_load_order("kernel/a.ko: kernel/missing.ko\n", ["a"])


# --------------------------------------------------------------------------- console parsing

NONCE = "0123abcd"
TRANSCRIPT = (
    b"[    0.000000] Linux version 6.1.0\r\nboot noise\r\n"
    b"\r\n@@vcan-vm:begin:" + NONCE.encode() + b"@@\r\n"
    b"line one\r\n@@vcan-vm:end:ffffffff:9@@ is not ours\r\n"
    b"no newline at the end"
    b"@@vcan-vm:end:" + NONCE.encode() + b":42@@\r\n"
    b"[    7.7] reboot: Power down\r\n"
)
EXPECTED_OUTPUT = (
    "line one\n@@vcan-vm:end:ffffffff:9@@ is not ours\nno newline at the end"
)


@pytest.mark.parametrize("size", [1, 2, 3, 7, 16, 64, len(TRANSCRIPT)])
def test_console_parser_splits_output_from_noise_at_any_chunking(size: int) -> None:
    streamed: list[bytes] = []
    parser = ConsoleParser(NONCE, streamed.append)
    for i in range(0, len(TRANSCRIPT), size):
        parser.feed(TRANSCRIPT[i : i + size])
    assert parser.state == "done"
    assert parser.exit_status == 42
    assert parser.output == EXPECTED_OUTPUT
    assert b"".join(streamed).decode() == EXPECTED_OUTPUT, (
        "live stream equals the final output"
    )
    assert "boot noise" in parser.console_log and "Power down" in parser.console_log
    assert "line one" not in parser.console_log


def test_console_parser_reports_setup_failure() -> None:
    parser = ConsoleParser(NONCE)
    parser.feed(b"noise\r\n@@vcan-vm:fail:" + NONCE.encode() + b":insmod vcan.ko@@\r\n")
    assert parser.state == "failed"
    assert parser.fail_reason == "insmod vcan.ko"
    assert parser.exit_status is None


def test_errors_pickle_with_their_console_log() -> None:
    err = VmTimeoutError("timed out")
    err.console_log = "boot noise"
    err.output = "partial"
    back = pickle.loads(pickle.dumps(err))
    assert (str(back), back.console_log, back.output) == (
        "timed out",
        "boot noise",
        "partial",
    )
    assert isinstance(back, vcan_vm.VmError)


# --------------------------------------------------------------------------- in the VM

# Runs inside the VM: two python-can buses on vcan0, one frame across (kernel
# loopback between the two sockets), evidence written to the results folder.
CAN_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    import can

    with can.Bus(interface="socketcan", channel="vcan0") as rx, \\
            can.Bus(interface="socketcan", channel="vcan0") as tx:
        tx.send(can.Message(arbitration_id=0x1A5, data=bytes.fromhex("deadbeef0102"), is_extended_id=False))
        got = rx.recv(timeout=10.0)
    assert got is not None, "no frame on vcan0"
    # The host tree is read-only for the VM: this write must not reach the host.
    with open(os.path.join(os.path.dirname(__file__), "written_in_vm.txt"), "w") as fh:
        fh.write("x")
    evidence = {
        "id": got.arbitration_id,
        "data": got.data.hex(),
        "channel": got.channel,
        "argv": sys.argv[1:],
        "cwd": os.getcwd(),
        "interfaces": sorted(os.listdir("/sys/class/net")),
        "in_vm": os.environ.get("VCAN_VM"),
    }
    with open(os.path.join(os.environ["VCAN_VM_RESULTS"], "evidence.json"), "w") as fh:
        json.dump(evidence, fh)
    print("received", hex(got.arbitration_id), got.data.hex(), flush=True)
    print("to-stderr", file=sys.stderr, flush=True)
    sys.exit(3)                                 # the command's status reaches the host
    """
)


@pytest.fixture(scope="module")
def vm_ready() -> None:
    ok, reason = vcan_vm.vm_available()
    if not ok:
        if os.environ.get("CI") == "true":
            pytest.fail(f"the vcan VM must run in CI but is unavailable: {reason}")
        pytest.skip(f"vcan VM unavailable: {reason}")


@pytest.mark.vcan
@pytest.mark.slow
def test_python_can_frame_crosses_vcan0_in_the_vm_and_the_status_comes_back(
    vm_ready: None, tmp_path: Path
) -> None:
    script = tmp_path / "can_roundtrip.py"
    script.write_text(CAN_SCRIPT)
    results = tmp_path / "results"
    odd_arg = "two words 'quoted' $HOME"
    result = vcan_vm.run_in_vm(
        [sys.executable, str(script), odd_arg],
        workdir=tmp_path,
        results_dir=results,
        timeout_s=300,
    )
    print(
        f"boot {result.boot_s:.1f} s, command {result.command_s:.1f} s, total {result.total_s:.1f} s"
    )
    assert result.exit_status == 3, result.output
    assert result.output.splitlines()[-2:] == ["received 0x1a5 deadbeef0102", "to-stderr"]
    assert "Linux version" not in result.output, "boot noise stays out of the output"
    evidence = json.loads((results / "evidence.json").read_text())
    assert evidence["id"] == 0x1A5 and evidence["data"] == "deadbeef0102"
    assert evidence["channel"] == "vcan0"
    assert evidence["argv"] == [odd_arg], "arguments arrive unchanged (no shell)"
    assert evidence["cwd"] == str(tmp_path)
    assert evidence["interfaces"] == ["lo", "vcan0"], (
        "no network device besides lo and vcan0"
    )
    assert evidence["in_vm"] == "1"
    assert not (tmp_path / "written_in_vm.txt").exists(), (
        "the host tree is read-only for the VM"
    )


@pytest.mark.vcan
def test_timeout_kills_the_vm_and_says_so(vm_ready: None, tmp_path: Path) -> None:
    # Boot under TCG takes several seconds, so a 1 s limit always hits during boot.
    with pytest.raises(VmTimeoutError, match="while booting"):
        vcan_vm.run_in_vm(
            ["true"], workdir=tmp_path, results_dir=tmp_path, timeout_s=1.0
        )


@pytest.mark.vcan
def test_cli_exits_with_the_timeout_status_never_zero(
    vm_ready: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--timeout", "1", "--workdir", str(tmp_path), "--results", str(tmp_path)]
    status = vcan_vm.main([*argv, "--", "true"])
    assert status == vcan_vm.EXIT_TIMEOUT != 0
    captured = capsys.readouterr()
    assert "timed out after 1 s while booting" in captured.err
    assert captured.out == ""
