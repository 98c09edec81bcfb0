"""The one switch between compiled and interpreted kernels (:mod:`.kernels`, and the plant's).

``compiled(fn)`` is numba's ``njit(cache=True, nogil=True)`` (its cache on disk beside the
module that defines ``fn``); with ``NUMBA_DISABLE_JIT=1`` (numba's own switch) it returns
``fn`` as it is and numba is not even imported: the vcan tier does so, in its emulated VM
importing numba alone takes about 40 s. ``COMPILED`` says which.
"""

from __future__ import annotations

import os


def _interpreted(fn):
    return fn


if os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0"):
    compiled, COMPILED = _interpreted, False
else:
    try:
        from numba import njit as _njit

        def compiled(fn):
            """``fn`` compiled by numba (cached on disk beside its module)."""
            return _njit(cache=True, nogil=True)(fn)

        COMPILED = True
    except ImportError:                               # pragma: no cover - numba is a dependency
        compiled, COMPILED = _interpreted, False
