"""The compiled loop's cache is dropped when the kernels it compiles in change, wherever numba
keeps it: beside the file, or under ``NUMBA_CACHE_DIR`` (a container's or a read-only
install's), where a stale compiled loop would otherwise run yesterday's kernels."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.loops import compiled

pytestmark = pytest.mark.skipif(not compiled.COMPILED, reason="numba is off")


def test_a_stale_cache_is_dropped_and_a_fresh_one_kept(tmp_path):
    stale = tmp_path / "compiled.rig_loop-915.py311.nbi"
    stale.write_bytes(b"old")
    (tmp_path / "compiled.rig_loop-915.py311.1.nbc").write_bytes(b"old")
    (tmp_path / "kernels.other-1.py311.nbi").write_bytes(b"another module's")
    (tmp_path / "compiled.kernels-digest").write_text("the kernels of another day")
    compiled._drop_stale_cache(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["compiled.kernels-digest", "kernels.other-1.py311.nbi"]
    stale.write_bytes(b"compiled against today's kernels")
    compiled._drop_stale_cache(tmp_path)                   # the digest matches: kept
    assert stale.exists()


def test_the_cache_dropped_is_numbas_own_for_this_module(tmp_path):
    assert compiled._numba_cache_dir(compiled.rig_loop) == Path(compiled.rig_loop._cache._cache_path)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    code = "import hil.loops.compiled as c; print(c._numba_cache_dir(c.rig_loop))"
    where = Path(subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True,
                                text=True).stdout.strip())
    assert tmp_path in where.parents
    assert (where / "compiled.kernels-digest").exists()    # the import checked that directory
