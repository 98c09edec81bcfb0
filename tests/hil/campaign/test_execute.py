"""hil.campaign.execute's warm-up: every kernel it compiles, compiled once."""

from __future__ import annotations

import subprocess
import sys

import pytest

from controller.jit import COMPILED

_SIGNATURES = """
import importlib
from numba.core.registry import CPUDispatcher
from hil.campaign.execute import warm_up
warm_up()
for name in ("controller.kernels", "plant_emulator.kernels", "hil.loops.compiled",
             "hil.loops.metrics"):
    module = importlib.import_module(name)
    for attr, value in vars(module).items():
        if isinstance(value, CPUDispatcher) and len(value.signatures) > 1:
            print(f"{name}.{attr}", value.signatures)
"""


@pytest.mark.slow
@pytest.mark.skipif(not COMPILED, reason="numba is off (NUMBA_DISABLE_JIT)")
def test_the_warm_up_compiles_each_kernel_for_one_signature():
    """A second signature is a second compile of the whole function on a fresh clone (a
    constant passed from a kernel is a literal type: issue 22 found arc_law compiled three
    times, region_model three). In a fresh process, so no other test's calls count."""
    out = subprocess.run([sys.executable, "-c", _SIGNATURES], capture_output=True, text=True,
                         check=True, timeout=600)
    assert out.stdout == ""
