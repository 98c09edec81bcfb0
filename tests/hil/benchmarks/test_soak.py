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
        assert 0.0 < row["cpu_ours"] <= 1.0, row                 # the loop ran: ours is not zero
        assert 0.0 <= row["cpu_others"] <= 1.0 and 0.0 <= row["cpu_steal"] <= 1.0
        # the loop's process, the emulator and the hub each ran; the parts are within the whole
        assert row["cpu_controller"] > 0 and row["cpu_emulator"] > 0 and row["cpu_hub"] > 0, row
        assert sum(row[f"cpu_{p}"] for p in ("controller", "emulator", "hub", "telemetry")) <= row["cpu_ours"] + 1e-9
    text = format_soak(r)
    assert "CPU ours" in text and "steal" in text
    if r["verdict"]["worst_minute"] is not None:
        assert f"the worst minute ({r['verdict']['worst_minute']}): CPU ours" in text
    saved = json.loads((Path(r["run_directory"]) / "soak.json").read_text())
    assert [row["minute"] for row in saved["rows"]] == [row["minute"] for row in rows]
    assert all(math.isfinite(row["cpu_ours"]) for row in saved["rows"])
