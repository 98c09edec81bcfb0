"""The recording streamed to disk (hil/node/rundir.py RecordingWriter, read_recording) by a
Recorder with a sink (hil/loops/recording.py): flat memory, the same metrics, and a file
readable after a SIGKILL up to its last chunk."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from controller.errors import ConfigError
from controller.pid import PidSignals
from controller.types import Measurement, ValveCommand
from hil.loops.link import SensorSample
from hil.loops.metrics import tracking_metrics
from hil.loops.recording import COLUMNS, Recorder
from hil.node.rundir import RecordingWriter, read_recording
from tests.hubutil import python_env


def _sample(k: int) -> SensorSample:
    t = k * 1e-3
    return SensorSample(t_s=t, measurement=Measurement(q_rad=0.01 * math.sin(t * 7), dq_rad_s=0.0,
                                                       ddq_rad_s2=0.0, p1_pa=1e6, p2_pa=2e6, ps_pa=2e7))


def _record(rec: Recorder, n: int) -> None:
    for k in range(n):
        t = k * 1e-3
        signals = PidSignals(t=t, q_d=0.01 * math.sin(t * 7) + 1e-4 * math.cos(t * 50), e=0.0, p_term=0.0,
                             i_term=0.0, d_term=0.0, ff_term=0.0, u_unsat=0.0, u=0.0, saturated=False)
        rec.record(_sample(k), ValveCommand(u_v=0.1 * k % 3, saturated=False), signals)


def test_a_sink_keeps_memory_flat_and_gives_the_whole_runs_metrics(tmp_path):
    writer = RecordingWriter(tmp_path / "recording.arrows")
    rec = Recorder(sink=writer, chunk_rows=100)
    _record(rec, 25_050)
    assert rec._n == 50 and writer.rows == 25_000 and rec._buf.shape[1] == 100   # only the open chunk is kept
    rec.finish()
    writer.close()
    assert rec.rows == writer.rows == 25_050 and writer.chunks == 251
    back = read_recording(tmp_path)
    assert len(back) == 25_050 and back.data.shape[1] == len(COLUMNS)
    expected = tracking_metrics(back["t_s"], back.tracking_error_rad())
    got = rec.tracking.metrics()
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, rel=1e-12), key
    assert np.array_equal(back["u_v"], np.array([0.1 * k % 3 for k in range(25_050)]))


def test_a_file_cut_in_a_chunk_reads_up_to_the_last_complete_one(tmp_path):
    path = tmp_path / "recording.arrows"
    writer = RecordingWriter(path)
    rec = Recorder(sink=writer, chunk_rows=100)
    _record(rec, 500)
    writer.close()
    size = path.stat().st_size
    with open(path, "r+b") as fh:
        fh.truncate(size - 1500)                   # into the fifth chunk's data
    assert len(read_recording(path)) == 400


def test_a_run_killed_by_sigkill_leaves_a_readable_recording(tmp_path):
    path = tmp_path / "recording.arrows"
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {os.getcwd()!r})
        from tests.hil.node.test_recording_file import _record
        from hil.loops.recording import Recorder
        from hil.node.rundir import RecordingWriter
        rec = Recorder(sink=RecordingWriter({str(path)!r}), chunk_rows=100)
        _record(rec, 350)                   # 3 chunks out, 50 rows buffered
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script], env=python_env(), capture_output=True)
    assert proc.returncode == -signal.SIGKILL
    back = read_recording(path)
    assert len(back) == 300 and back["t_s"][-1] == pytest.approx(0.299)


def test_reading_something_that_is_not_a_recording_is_a_clear_error(tmp_path):
    (tmp_path / "recording.arrows").write_bytes(b"not an arrow stream")
    with pytest.raises(ConfigError, match="is not a recording"):
        read_recording(tmp_path / "recording.arrows")
    with pytest.raises(ConfigError, match="no recording at"):
        read_recording(tmp_path / "missing.arrows")
