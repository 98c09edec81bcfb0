"""Every HIL run streams to Rerun: the controller node's .rrd agrees with its metrics."""

import math

import numpy as np
import pytest

from hil.node.demo import run_demo
from hil.node.options import NodeOptions
from hil.telemetry import RRD_NAME, read_rrd


@pytest.fixture(autouse=True)
def _no_rerun_analytics(monkeypatch):
    monkeypatch.setenv("RERUN_ANALYTICS", "false")


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.slow
def test_controller_node_writes_telemetry_that_matches_its_metrics(tmp_path, mode):
    options = NodeOptions(mode=mode, duration_s=1.0, out=tmp_path, rt_priority=None,
                          sensor_timeout_s=0.2, startup_timeout_s=5.0)
    result = run_demo(options, emit=lambda _text: None)
    rrd = result.rundir.path / RRD_NAME
    assert rrd.exists() and result.metrics["telemetry"]["rrd"] == RRD_NAME
    data = read_rrd(rrd)
    for entity in ("/tracking/e", "/tracking/q", "/control/u", "/backstepping/e3",
                   "/adaptation/theta5/hat", "/friction/z_hat", "/events"):
        assert entity in data, entity
    e_deg = data["/tracking/e"].values.reshape(-1)
    assert len(e_deg) == result.metrics["samples_recorded"]
    assert math.sqrt(float(np.mean(e_deg ** 2))) == pytest.approx(result.metrics["rms_deg"], rel=1e-6)
    if mode == "realtime":
        assert any(name.startswith("/timing") for name in data), sorted(data)


def test_no_rrd_option_writes_none(tmp_path):
    options = NodeOptions(mode="lockstep", duration_s=0.2, out=tmp_path, no_rrd=True,
                          startup_timeout_s=5.0)
    result = run_demo(options, emit=lambda _text: None)
    assert not (result.rundir.path / RRD_NAME).exists()
    assert result.metrics["telemetry"]["rrd"] is None
