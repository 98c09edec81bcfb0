"""Reading ``.rrd`` files back: entities as arrays, compaction, repair of a file cut by a kill.

Also what ``hil review`` needs: finding a run's ``.rrd`` (:func:`find_rrd`) and listing
its entities without a display (:func:`describe_rrd`).
"""

from __future__ import annotations

import math
import os
import shutil
import struct
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.errors import TelemetryError
from hil.telemetry import blueprint as layout


if TYPE_CHECKING:          # rerun is imported by the functions that need it: a run without
    import rerun.blueprint as rrb  # telemetry never loads it


def _reader(path: Path):
    import rerun.chunk as rc
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")    # "no footer": expected of a live or killed file
        try:
            return rc.RrdReader(str(path))
        except (RuntimeError, OSError, ValueError) as exc:
            raise TelemetryError(f"cannot read {path}: {exc}") from exc


def optimize_rrd(path: Path, blueprint: rrb.Blueprint | None = None) -> None:
    """Rewrite ``path`` compacted (``OptimizationProfile.LIVE``) with a footer, in place.

    The recording keeps its application and recording id; ``blueprint`` is sent with it
    (the file's own blueprint store is not carried over).
    """
    import rerun as rr
    import rerun.chunk as rc
    path = Path(path)
    reader = _reader(path)
    recordings = reader.recordings()
    if not recordings:
        return
    entry = recordings[0]
    store = reader.stream(store=entry).collect(optimize=rc.OptimizationProfile.LIVE)
    tmp = path.with_name(path.name + ".tmp")
    out = rr.RecordingStream(entry.application_id, recording_id=entry.recording_id,
                             send_properties=False)
    try:
        out.set_sinks(rr.FileSink(str(tmp), write_footer=True))
        if blueprint is not None:
            out.send_blueprint(blueprint)
        out.send_chunks(store)
        out.flush(timeout_sec=60.0)
    finally:
        out.disconnect()
    os.replace(tmp, path)


def recover_rrd(path: Path, out: Path) -> int:
    """Copy to ``out`` the complete frames of ``path`` (a file cut by a kill); return its bytes.

    An .rrd is a 12-byte stream header ("RRF2", version, options) and frames of a
    16-byte header (kind, payload length; little-endian u64) and the payload; a kill can
    leave the last frame short, and the reader then refuses the whole file.
    """
    data = Path(path).read_bytes()
    off = 0
    end = 0
    while off + 12 <= len(data):
        if data[off:off + 4] == b"RRF2":
            off += 12
            end = off
            continue
        if off + 16 > len(data):
            break
        _kind, length = struct.unpack_from("<QQ", data, off)
        if off + 16 + length > len(data):
            break
        off += 16 + length
        end = off
    Path(out).write_bytes(data[:end])
    return end


@dataclass
class EntityData:
    """One entity's temporal scalars (or text) read back from an .rrd."""

    time_s: np.ndarray
    tick: np.ndarray | None
    values: np.ndarray            # (n,) or (n, k) floats; for text, an object array
    components: set[str] = field(default_factory=set)


def read_rrd(path: Path, *, recover: bool = True) -> dict[str, EntityData]:
    """Every temporal entity of the first recording in ``path``: time (s), tick and values.

    Scalars come back as floats ((n,) or (n, k)), TextLog as strings, anything else
    (transforms, line strips) with its time and component names only. A file cut short
    by a kill is read up to its last complete frame when ``recover`` is set.

    Raises:
        TelemetryError: the file cannot be read.
    """
    path = Path(path)
    try:
        chunks = list(_reader(path).stream())
    except (TelemetryError, RuntimeError) as exc:
        if not recover:
            raise TelemetryError(f"cannot read {path}: {exc}") from exc
        with tempfile.TemporaryDirectory() as tmp:
            fixed = Path(tmp) / path.name
            recover_rrd(path, fixed)
            try:
                chunks = list(_reader(fixed).stream())
            except RuntimeError as exc:
                raise TelemetryError(f"cannot read {path}: {exc}") from exc
    parts: dict[str, list] = {}
    for chunk in chunks:
        if chunk.is_static or chunk.num_rows == 0 or layout.TIME not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        t = batch.column(layout.TIME).cast("int64").to_numpy() * 1e-9
        tick = batch.column(layout.TICK).to_numpy() if layout.TICK in names else None
        comps = {n for n in names if ":" in n}
        if "Scalars:scalars" in names:
            values = _list_values(batch.column("Scalars:scalars"))
        elif "TextLog:text" in names:
            values = np.array([v[0] if v else "" for v in batch.column("TextLog:text").to_pylist()],
                              dtype=object)
        else:
            values = np.full(len(t), np.nan)
        parts.setdefault(chunk.entity_path, []).append((t, tick, values, comps))
    out: dict[str, EntityData] = {}
    for entity, pieces in parts.items():
        t = np.concatenate([p[0] for p in pieces])
        order = np.argsort(t, kind="stable")
        ticks = [p[1] for p in pieces]
        tick = np.concatenate(ticks)[order] if all(x is not None for x in ticks) else None
        values = np.concatenate([p[2] for p in pieces])[order]
        out[entity] = EntityData(t[order], tick, values, set().union(*(p[3] for p in pieces)))
    return out


def _list_values(column: Any) -> np.ndarray:
    lengths = column.value_lengths().to_numpy(zero_copy_only=False)
    flat = column.flatten().to_numpy(zero_copy_only=False).astype(float)
    k = int(lengths.max()) if len(lengths) else 1
    if k == 1 and np.all(lengths == 1):
        return flat
    if np.all(lengths == k):
        return flat.reshape(-1, k)
    out = np.full((len(lengths), k), np.nan)
    pos = 0
    for i, n in enumerate(lengths):
        out[i, :n] = flat[pos:pos + n]
        pos += n
    return out


def rrd_stores(path: Path) -> tuple[int, int]:
    """(recordings, blueprints) in ``path``.

    Raises:
        TelemetryError: the file cannot be read whole (e.g. cut by a kill).
    """
    reader = _reader(Path(path))
    try:
        return len(reader.recordings()), len(reader.blueprints())
    except (RuntimeError, OSError, ValueError) as exc:
        raise TelemetryError(f"cannot read {path}: {exc}") from exc



def find_rrd(run: Path) -> Path:
    """The .rrd of ``run`` (the file itself, or the one .rrd in the directory).

    Raises:
        TelemetryError: no such file, no .rrd, or several.
    """
    run = Path(run)
    if run.is_file():
        if run.suffix != ".rrd":
            raise TelemetryError(f"{run} is not an .rrd file")
        return run
    if not run.is_dir():
        raise TelemetryError(f"{run}: no such run directory or .rrd file")
    found = sorted(run.glob("*.rrd"))
    if not found:
        raise TelemetryError(f"{run} holds no .rrd (was the run made with --no-rrd?)")
    if len(found) > 1:
        names = ", ".join(p.name for p in found)
        raise TelemetryError(f"{run} holds several .rrd files ({names}); name one")
    return found[0]


def describe_rrd(path: Path) -> str:
    """The entities of ``path`` with their rows and time range, one a line (a file cut by a
    kill counts its whole frames)."""
    path = Path(path)
    data = read_rrd(path)
    fixed = readable_copy(path)
    try:
        recordings, blueprints = rrd_stores(fixed or path)
    finally:
        if fixed is not None:
            shutil.rmtree(fixed.parent, ignore_errors=True)
    head = (f"{path}: {recordings} recording(s), {blueprints} blueprint(s), {len(data)} entities, "
            f"{path.stat().st_size / 1e6:.2f} MB")
    lines = [head]
    t0 = min((d.time_s[0] for d in data.values() if len(d.time_s)), default=math.nan)
    t1 = max((d.time_s[-1] for d in data.values() if len(d.time_s)), default=math.nan)
    lines.append(f"time {t0:.3f} .. {t1:.3f} s")
    width = max((len(e) for e in data), default=10)
    for entity in sorted(data):
        d = data[entity]
        cols = 1 if d.values.ndim == 1 else d.values.shape[1]
        lines.append(f"  {entity:<{width}}  {len(d.time_s):7d} rows  x{cols}  "
                     f"{d.time_s[0]:9.3f} .. {d.time_s[-1]:9.3f} s")
    return "\n".join(lines)


def readable_copy(path: Path) -> Path | None:
    """None if ``path`` reads whole; else a repaired copy of its complete frames (a file cut
    by a kill), in a new temporary directory that the caller owns."""
    try:
        rrd_stores(path)
        return None
    except TelemetryError:
        fixed = Path(tempfile.mkdtemp(prefix="hil-review-")) / Path(path).name
        recover_rrd(path, fixed)
        return fixed
