"""Host side of the vcan tier: where this machine has no vcan0, run the tier in the VM.

``test_vcan_tier_in_vm`` (not marked ``vcan``: it is part of every plain ``pytest`` run)
collects the tier here (``pytest --collect-only -m vcan tests/vcan``), boots the VM of
``tools/vcan_vm.py`` and runs the same selection there, with the repository read-only:
``-p no:cacheprovider``, ``PYTHONDONTWRITEBYTECODE=1``, and every output (the JUnit XML,
the tier's logs and run directories) under ``$VCAN_VM_RESULTS`` (this test's
``tmp_path``). It passes only if the VM's pytest exits 0 and every collected tier test
passed there (JUnit XML and the summary line agree). The inner output is printed as it
comes (live with ``pytest -s``, else shown with a failure); ``PYTEST_ADDOPTS`` is cleared
for the inner run so that it runs exactly the collected tier.

* vcan0 exists here: skipped, "vcan0 exists: the tier runs natively".
* No vcan0 and no VM: skipped with both reasons; with ``CI=true`` that is a failure,
  as is a VM that does not boot (never a skip).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from tests.hubutil import REPO_ROOT
from tests.vcan.support import child_env, in_ci, vcan0_status
from tools import vcan_vm

VM_TIMEOUT_S = 1800.0
"""Boot plus the tier in the VM; measured about 1-2 min on an idle 2-core host."""

INNER_ARGS = ["-m", "vcan", "tests/vcan", "-p", "no:cacheprovider", "-p", "no:hypothesispytest"]
"""The tier's selection, here and in the VM. Hypothesis's pytest plugin is left out: the tier
does not use it, and importing it took 1.8 s here, over a minute under the VM's emulation."""


def _collect_tier() -> list[str]:
    """Node ids of the tier, collected on this host (collection needs no vcan0)."""
    proc = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", *INNER_ARGS],
                          cwd=REPO_ROOT, env=child_env(), capture_output=True, text=True,
                          timeout=300)
    ids = [line.strip() for line in proc.stdout.splitlines() if "::" in line]
    assert proc.returncode == 0 and ids, f"collecting the tier failed:\n{proc.stdout}\n{proc.stderr}"
    return ids


def _junit_outcomes(path: Path) -> dict[str, str]:
    """``classname::name`` -> passed / failed / error / skipped, from pytest's JUnit XML."""
    outcomes = {}
    for case in ET.parse(path).getroot().iter("testcase"):
        kinds = [child.tag for child in case if child.tag in ("failure", "error", "skipped")]
        outcomes[f"{case.get('classname')}::{case.get('name')}"] = kinds[0] if kinds else "passed"
    return outcomes


def _summary_counts(output: str) -> dict[str, int]:
    """The counts of pytest's last summary line, e.g. ``== 7 passed, 1 deselected in 80s ==``."""
    lines = [ln for ln in output.splitlines() if re.match(r"^=+ .* in [\d.]+s", ln)]
    assert lines, f"no pytest summary line in the VM's output:\n{output}"
    return {kind: int(n) for n, kind in re.findall(r"(\d+) (\w+)", lines[-1])}


@pytest.mark.slow
def test_vcan_tier_in_vm(tmp_path: Path) -> None:
    native, native_reason = vcan0_status()
    if native:
        pytest.skip("vcan0 exists: the tier runs natively")
    ok, vm_reason = vcan_vm.vm_available()
    if not ok:
        message = f"no vcan0 ({native_reason}) and no VM ({vm_reason}): the vcan tier cannot run here"
        if in_ci():
            pytest.fail(f"CI=true: {message}")
        pytest.skip(message)

    expected = _collect_tier()
    results = tmp_path / "vm-results"
    junit = results / "junit.xml"
    command = [sys.executable, "-m", "pytest", *INNER_ARGS, "-v", "-rA", "-s", "--durations=0",
               f"--junitxml={junit}"]
    def stream(chunk: bytes) -> None:   # live with -s, else in the report of a failure
        sys.stdout.write(chunk.decode(errors="replace"))
        sys.stdout.flush()

    # A VM that does not boot raises VmBootError / VmTimeoutError here: a failure, not a skip.
    result = vcan_vm.run_in_vm(
        command, workdir=REPO_ROOT, results_dir=results, timeout_s=VM_TIMEOUT_S,
        # NUMBA_DISABLE_JIT: the plant's kernels as plain Python (the same numbers); under the
        # VM's software emulation importing numba alone takes about 40 s per process
        extra_env={"PYTHONDONTWRITEBYTECODE": "1", "PYTEST_ADDOPTS": "", "NUMBA_DISABLE_JIT": "1",
                   "PYTHONPATH": os.pathsep.join(
                       p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH")) if p)},
        on_output=stream)
    print(f"\nvcan VM: boot {result.boot_s:.1f} s, tier {result.command_s:.1f} s, "
          f"total {result.total_s:.1f} s; results in {results}")
    lockstep = results / "lockstep" / "lockstep_summary.json"
    if lockstep.is_file():
        print(f"lockstep in the VM: {json.loads(lockstep.read_text())}")

    assert result.exit_status == 0, f"the tier failed in the VM (exit {result.exit_status})"
    outcomes = _junit_outcomes(junit)
    ran = {nodeid: outcomes.get(_junit_key(nodeid), "missing") for nodeid in expected}
    assert all(outcome == "passed" for outcome in ran.values()), ran
    counts = _summary_counts(result.output)
    assert counts.get("passed") == len(expected), counts
    assert not any(counts.get(kind) for kind in ("failed", "error", "errors", "skipped")), counts


def _junit_key(nodeid: str) -> str:
    """pytest node id -> the JUnit XML's ``classname::name`` (module path dotted)."""
    path, _, name = nodeid.partition("::")
    return f"{path.removesuffix('.py').replace('/', '.')}::{name}"
