"""Helpers of the telemetry tests: an .rrd's chunks read straight (without hil.telemetry.rrd),
and who listens where on loopback."""

from __future__ import annotations

import socket
import time
import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun.chunk as rc

REPO = Path(__file__).resolve().parents[3]


def rrd_reader(path: Path) -> rc.RrdReader:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return rc.RrdReader(str(path))


def rrd_column(path: Path, entity: str, component: str = "Scalars:scalars") -> tuple[np.ndarray, list]:
    """Time (s) and the raw component lists of ``entity``, straight from the chunks."""
    times, values = [], []
    for chunk in rrd_reader(path).stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch: pa.RecordBatch = chunk.to_record_batch()
        times.append(batch.column("time").cast(pa.int64()).to_numpy() * 1e-9)
        values.extend(batch.column(component).to_pylist())
    t = np.concatenate(times)
    order = np.argsort(t, kind="stable")
    return t[order], [values[i] for i in order]


def static_entities(path: Path) -> set[str]:
    return {c.entity_path for c in rrd_reader(path).stream() if c.is_static}


def wait_port(port: int, timeout_s: float = 20.0) -> None:
    """Poll until 127.0.0.1:``port`` accepts a connection (AssertionError after ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"nothing listens on 127.0.0.1:{port}")


def listen_address(port: int) -> str:
    """Local address of the LISTEN socket on ``port`` (from /proc/net/tcp)."""
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if int(p, 16) == port and state == "0A":
            return socket.inet_ntoa(bytes.fromhex(addr)[::-1])
    raise AssertionError(f"no listener on {port}")


def cut_mid_frame(data: bytes, fraction: float = 0.7) -> bytes:
    """``data`` (an .rrd) cut in the middle of the frame that holds ``fraction`` of its length,
    as a kill leaves a file: never on a frame boundary, and never in the footer alone (a
    footer-less file reads fine). Frames: a 12-byte stream header ("RRF2"), then 16-byte frame
    headers (kind, payload length; little-endian u64) each followed by its payload."""
    import struct

    target = int(len(data) * fraction)
    off = 0
    while off + 12 <= len(data):
        if data[off:off + 4] == b"RRF2":
            off += 12
            continue
        _kind, length = struct.unpack_from("<QQ", data, off)
        end = off + 16 + length
        if end > target and length > 2:
            return data[:off + 16 + length // 2]
        off = end
    raise AssertionError("no frame to cut")


def offline_run_dir(run_dir: Path, scenario, controller: str, duration_s: float = 2.0, *,
                    every: int = 1, name: str | None = None) -> Path:
    """An offline run of ``controller`` on Case 1 as a run directory: ``telemetry.rrd`` (its
    series every ``every``-th period: another sample rate) and ``metrics.json`` beside it."""
    import json
    import os

    from hil.loops.offline import run_offline
    from hil.telemetry import RRD_NAME, TelemetryConfig, open_telemetry

    os.environ.setdefault("CI", "1")                      # Rerun's analytics off
    run_dir.mkdir(parents=True, exist_ok=True)
    tel = open_telemetry(TelemetryConfig(rrd_path=run_dir / RRD_NAME, every=every),
                         name=name or f"{controller}-case1", scenario=scenario)
    with tel:
        result = run_offline(scenario, scenario.case("case1"), controller, duration_s, telemetry=tel)
    metrics = {k: v for k, v in result.metrics.items() if isinstance(v, (int, float, str))}
    (run_dir / "metrics.json").write_text(json.dumps({"controller": controller, **metrics}))
    return run_dir


def static_component(path: Path, entity: str, component: str) -> list:
    """The static value of ``component`` of ``entity`` (e.g. ``SeriesLines:names``)."""
    for chunk in rrd_reader(path).stream():
        if chunk.entity_path == entity and chunk.is_static:
            batch = chunk.to_record_batch()
            if component in batch.schema.names:
                return batch.column(component).to_pylist()[-1]
    raise AssertionError(f"no static {component} of {entity} in {path}")
