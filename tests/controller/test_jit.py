"""controller.jit: the compiled kernels' switch, the GIL-holding step kernels and the direct call."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller import jit, kernels
from controller.params import load_scenario, paper_scenario_path
from controller.registry import CONTROLLERS
from controller.trajectory import PaperTrajectory
from controller.types import Measurement

pytestmark = pytest.mark.skipif(not jit.COMPILED, reason="numba off: nothing is compiled")

STEP_KERNELS = ("pid_step_packed", "arc_step_packed", "valve_aware_step_packed",
                "estimator_update_packed")


def _scaled_sum(x, k, A):
    A[0] += x * k
    return A[0], x > 0.0


def test_direct_is_the_kernels_one_compiled_version():
    kernel = jit.compiled_step(_scaled_sum)
    A = np.zeros(1)
    assert jit.direct(kernel) is kernel                     # nothing compiled yet: the dispatcher
    kernel(1.5, 2.0, A)
    call = jit.direct(kernel)
    assert call is not kernel
    assert call(0.25, 4.0, A) == (4.0, True) and A[0] == 4.0
    # the one signature's conversions: an int, a numpy float and a truth value as its floats
    assert call(2, np.float64(0.5), A) == (5.0, True)
    assert len(kernel.signatures) == 1                       # the call compiled nothing


def test_direct_leaves_a_kernel_of_several_versions_to_numba():
    kernel = jit.compiled(_scaled_sum)
    kernel(1.0, 1.0, np.zeros(1))
    kernel(1.0, 1.0, np.zeros(1, dtype=np.float32))          # a second signature
    assert jit.direct(kernel) is kernel


def test_direct_of_a_plain_function_is_the_function():
    assert jit.direct(_scaled_sum) is _scaled_sum


@pytest.mark.parametrize("name", STEP_KERNELS)
def test_the_step_kernels_hold_the_gil(name):
    assert not getattr(kernels, name).targetoptions.get("nogil", False)


def test_the_laws_call_their_kernels_directly_and_step_as_through_numba():
    """Each law and estimator holds its packed kernel's compiled version; a law stepped through
    numba's dispatcher instead gives the same commands and signals, bit for bit."""
    rig = load_scenario(paper_scenario_path().with_name("rig.toml"))
    tr = PaperTrajectory(rig.cases[0].trajectory)
    for name in ("PID", "ARCBF"):
        direct_law, numba_law = CONTROLLERS[name](rig, tr), CONTROLLERS[name](rig, tr)
        attr = "_va_packed_step" if hasattr(direct_law, "_va_packed_step") else "_packed_step"
        assert type(getattr(direct_law, attr)).__name__ == "builtin_function_or_method"
        kernel = {"_va_packed_step": kernels.valve_aware_step_packed}.get(
            attr, kernels.pid_step_packed if name == "PID" else kernels.arc_step_packed)
        setattr(numba_law, attr, kernel)
        q = 0.5 * (rig.arm.q_min_rad + rig.arm.q_max_rad)
        for k in range(40):
            m = Measurement(q + 1e-4 * math.sin(k), 0.01 * math.cos(k), 0.0, 9e6, 3e6, 21e6)
            assert direct_law.step(k * 1e-3, m) == numba_law.step(k * 1e-3, m)
            assert direct_law.signals == numba_law.signals
