"""The one switch between compiled and interpreted kernels (:mod:`.kernels`, and the plant's).

``compiled(fn)`` is numba's ``njit(cache=True, nogil=True)`` (its cache on disk beside the
module that defines ``fn``); with ``NUMBA_DISABLE_JIT=1`` (numba's own switch) it returns
``fn`` as it is and numba is not even imported: the vcan tier does so, in its emulated VM
importing numba alone takes about 40 s. ``COMPILED`` says which.

``compiled_step(fn)`` is the same holding the GIL, for the kernels a controller calls from
Python once a period, and ``direct(kernel)`` such a kernel's compiled code without numba's
dispatch.
"""

from __future__ import annotations

import os


def _interpreted(fn):
    return fn


if os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0"):
    compiled = compiled_step = _interpreted
    COMPILED = False
else:
    try:
        from numba import njit as _njit

        def compiled(fn):
            """``fn`` compiled by numba (cached on disk beside its module)."""
            return _njit(cache=True, nogil=True)(fn)

        def compiled_step(fn):
            """``fn`` compiled by numba (cached), holding the GIL while it runs: for a kernel a
            controller calls from Python once a period, a few hundred ns of work. Releasing the
            GIL around it costs about 90 ns a call here, and a real-time loop's process has
            other Python threads (the bus's receiver, telemetry's writer): one that takes the GIL
            while the kernel runs holds it until it blocks or for up to the interpreter's switch
            interval (``sys.getswitchinterval()``, 5 ms), and the loop waits for it to come back."""
            return _njit(cache=True)(fn)

        COMPILED = True
    except ImportError:                               # pragma: no cover - numba is a dependency
        compiled = compiled_step = _interpreted
        COMPILED = False


def direct(kernel):
    """``kernel``'s compiled code called without numba's dispatch, once it is compiled (or
    loaded) for its one signature; ``kernel`` itself while it is not, or interpreted.

    numba's dispatcher types every argument on every call to choose a compiled version (about
    60 ns a float and 150 ns an array here, against 0.1-0.3 us for the whole call of a packed
    step's kernel): the compiled version's entry point (``overloads[sig].entry_point``, the
    function numba's dispatcher itself calls once it has chosen) converts the arguments to its
    one signature instead: a float from any real number, a bool from any truth value, an
    array *without checking its dtype or layout*. Call it only with the caller's own backing
    arrays (float64, one-dimensional, contiguous: :func:`controller.kernels.new_array`).
    """
    overloads = getattr(kernel, "overloads", None)
    if not overloads or len(overloads) != 1:
        return kernel
    (result,) = overloads.values()
    return getattr(result, "entry_point", None) or kernel
