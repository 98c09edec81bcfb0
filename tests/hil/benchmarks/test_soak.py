"""hil soak: the real-time pair minute by minute, each minute with where the host's CPU went."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from hil.benchmarks.soak import format_soak, soak


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/stat").exists(), reason="Linux /proc only")
def test_a_short_soak_says_where_the_cpu_went_each_minute(tmp_path):
    r = soak(3.0, out=tmp_path, minute_s=1.0, no_rrd=True, emit=lambda text: None)
    assert r["outcome"] == "completed", r["outcome"]
    rows = r["rows"]
    assert len(rows) >= 2
    for row in rows:
        # the loop ran: ours is not zero; ticks are 10 ms, read a little apart: in a 1 s minute
        # a share is good to a few percent (over 60 s to a fraction of one)
        assert 0.0 < row["cpu_ours"] <= 1.2, row
        assert 0.0 <= row["cpu_others"] <= 1.2 and 0.0 <= row["cpu_steal"] <= 1.2
        # the parts are within the whole
        assert sum(row[f"cpu_{p}"] for p in ("controller", "emulator", "hub", "telemetry")) <= row["cpu_ours"] + 1e-9
    # the loop's process, the emulator and the hub each ran (a second's ticks may be none)
    assert all(sum(row[f"cpu_{p}"] for row in rows) > 0 for p in ("controller", "emulator", "hub"))
    text = format_soak(r)
    assert "CPU ours" in text and "steal" in text
    if r["verdict"]["worst_minute"] is not None:
        assert f"the worst minute ({r['verdict']['worst_minute']}): CPU ours" in text
    saved = json.loads((Path(r["run_directory"]) / "soak.json").read_text())
    assert [row["minute"] for row in saved["rows"]] == [row["minute"] for row in rows]
    assert all(math.isfinite(row["cpu_ours"]) for row in saved["rows"])
