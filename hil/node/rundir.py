"""The run directory of a controller-node run: ``runs/<timestamp>-<controller>-<mode>/``.

Contents:

* ``can.blf``: every CAN frame the controller node sent and received (written by
  :class:`hil.can.canlog.CanLog`); readable with ``can.LogReader`` and
  ``python -m can.player``.
* ``metrics.json``: tracking metrics under the foundation's keys (``max_abs_deg``,
  ``mean_abs_deg``, ``rms_deg``, ``max_last10s_deg``, ``rms_last10s_deg``, ...), timing
  statistics, rejection counts, supervisor events, ``wall_s``. NaN is written as null.
* ``summary.txt``: what the command printed at the end.
* ``recording.arrows``: the per-period recording (the offline loop's columns), an Arrow IPC
  stream written in chunks of 1000 periods while the run goes (:class:`RecordingWriter`), so
  memory stays flat on a long run and a run killed by SIGKILL leaves a file readable up to
  its last chunk (:func:`read_recording`; pandas, polars and DuckDB read it as well). Arrow
  IPC rather than Parquet: a Parquet file is unreadable until its footer is written at the
  end; rather than numpy chunks: one self-describing file with named columns.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from controller.errors import ConfigError
from hil.loops.recording import COLUMNS, Recording

CAN_LOG_NAME = "can.blf"
METRICS_NAME = "metrics.json"
SUMMARY_NAME = "summary.txt"
RECORDING_NAME = "recording.arrows"
LEGACY_RECORDING_NAME = "recording.npz"


class RunDirectory:
    """One run's output directory (created by :meth:`create`)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    @classmethod
    def create(cls, root: str | Path, controller: str, mode: str,
               now: _dt.datetime | None = None) -> RunDirectory:
        """Make ``root/<YYYYmmdd-HHMMSS>-<controller>-<mode>/`` (``-2``, ``-3``... if taken).

        Raises:
            ConfigError: the directory cannot be created.
        """
        stamp = (now or _dt.datetime.now()).strftime("%Y%m%d-%H%M%S")
        base = f"{stamp}-{controller}-{mode}"
        root = Path(root)
        try:
            root.mkdir(parents=True, exist_ok=True)
            for n in range(1, 1000):
                path = root / (base if n == 1 else f"{base}-{n}")
                try:
                    path.mkdir()
                except FileExistsError:
                    continue
                return cls(path)
        except OSError as exc:
            raise ConfigError(f"cannot create the run directory under {root}: {exc}") from exc
        raise ConfigError(f"too many runs named {base} under {root}")

    @property
    def can_log_path(self) -> Path:
        return self.path / CAN_LOG_NAME

    def write_metrics(self, metrics: dict[str, Any]) -> Path:
        path = self.path / METRICS_NAME
        path.write_text(json.dumps(json_safe(metrics), indent=2, sort_keys=False) + "\n")
        return path

    def write_summary(self, text: str) -> Path:
        path = self.path / SUMMARY_NAME
        path.write_text(text if text.endswith("\n") else text + "\n")
        return path

    @property
    def recording_path(self) -> Path:
        return self.path / RECORDING_NAME


class RecordingWriter:
    """The recording as an Arrow IPC stream, one record batch per chunk, each written through
    to the file as it comes (see the module docstring). A Recorder's ``sink``.

    Raises:
        ConfigError: the file cannot be created.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._schema = pa.schema([(name, pa.float64()) for name in COLUMNS])
        try:
            self._file = pa.OSFile(str(self.path), "wb")
        except OSError as exc:
            raise ConfigError(f"cannot write the recording {self.path}: {exc}") from exc
        self._writer = pa.ipc.new_stream(self._file, self._schema)
        self.rows = 0
        self.chunks = 0

    def __call__(self, columns: np.ndarray) -> None:
        """Write one chunk, an array of shape (columns, rows) (a Recorder's)."""
        batch = pa.record_batch([pa.array(columns[i]) for i in range(columns.shape[0])], schema=self._schema)
        self._writer.write_batch(batch)
        self._file.flush()
        self.rows += columns.shape[1]
        self.chunks += 1

    def close(self) -> None:
        """End the stream and close the file; safe to call twice."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()
            self._file.close()


def read_recording(path: str | Path) -> Recording:
    """A run's recording: ``recording.arrows`` (up to its last complete chunk when the run was
    killed) or an older run's ``recording.npz``. A directory means its recording file.

    Raises:
        ConfigError: no such file, or not a recording.
    """
    path = Path(path)
    if path.is_dir():
        path = path / RECORDING_NAME if (path / RECORDING_NAME).exists() else path / LEGACY_RECORDING_NAME
    if not path.exists():
        raise ConfigError(f"no recording at {path}")
    if path.suffix == ".npz":
        with np.load(path) as npz:
            data, columns = npz["data"], [str(c) for c in npz["columns"]]
    else:
        batches = []
        try:
            with pa.OSFile(str(path), "rb") as fh:
                reader = pa.ipc.open_stream(fh)
                columns = reader.schema.names
                while True:
                    try:
                        batches.append(reader.read_next_batch())
                    except StopIteration:
                        break
                    except (pa.ArrowInvalid, OSError):       # a chunk cut by a kill: the rest is lost
                        break
        except (pa.ArrowInvalid, OSError) as exc:
            raise ConfigError(f"{path} is not a recording: {exc}") from exc
        if batches:
            data = np.column_stack([np.concatenate([b.column(i).to_numpy() for b in batches])
                                    for i in range(len(columns))])
        else:
            data = np.empty((0, len(columns)))
    out = np.full((data.shape[0], len(COLUMNS)), np.nan)
    for i, name in enumerate(columns):
        if name in COLUMNS:
            out[:, COLUMNS.index(name)] = data[:, i]
    return Recording(out)


def json_safe(value: Any) -> Any:
    """Replace non-finite floats by None (strict JSON) and stringify unknown objects."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return json_safe(value.item())
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return str(value)


class DiskBudget:
    """A run directory's disk budget, watched while the run goes (a thread, every ``every_s``).

    Over budget, the oldest rotated CAN log parts (``can.000.blf``, ...) are deleted first,
    oldest first (the newest frames stay); if the directory is still over budget (the
    recording and the telemetry alone), ``stop`` is set: the run ends as if stopped, with the
    safe command and complete files, and :attr:`exhausted` says why.
    """

    def __init__(self, rundir: RunDirectory, budget_bytes: float, stop, *, every_s: float = 0.5,
                 emit=lambda line: None) -> None:
        self.rundir, self.budget_bytes, self.stop = rundir, float(budget_bytes), stop
        self.every_s, self.emit = every_s, emit
        self.pruned = 0
        self.pruned_bytes = 0
        self.exhausted = False
        self.peak_bytes = 0
        self._done = None
        self._thread = None

    def used_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.rundir.path.iterdir() if p.is_file())

    def check(self) -> int:
        """Prune or stop if over budget; returns the bytes in use after it."""
        from hil.can.canlog import log_parts

        used = self.used_bytes()
        self.peak_bytes = max(self.peak_bytes, used)
        if used <= self.budget_bytes:
            return used
        for part in log_parts(self.rundir.can_log_path)[:-1]:        # never the file being written
            size = part.stat().st_size
            part.unlink()
            self.pruned += 1
            self.pruned_bytes += size
            used -= size
            if used <= self.budget_bytes:
                break
        if used > self.budget_bytes and not self.exhausted:
            self.exhausted = True
            self.emit(f"hil run: disk budget {self.budget_bytes / 1e6:g} MB exhausted ({used / 1e6:.1f} MB "
                      f"in {self.rundir.path}); stopping the run")
            self.stop.set()
        return used

    def start(self) -> None:
        import threading

        self._done = threading.Event()

        def watch() -> None:
            while not self._done.wait(self.every_s):
                try:
                    self.check()
                except OSError:
                    pass

        self._thread = threading.Thread(target=watch, name="disk-budget", daemon=True)
        self._thread.start()

    def close(self) -> dict[str, Any]:
        """Stop watching; the figures for metrics.json."""
        if self._done is not None:
            self._done.set()
            self._thread.join(5.0)
        used = self.check() if not self.exhausted else self.used_bytes()
        return {"budget_mb": self.budget_bytes / 1e6, "used_mb": used / 1e6, "peak_mb": self.peak_bytes / 1e6,
                "can_log_parts_pruned": self.pruned, "pruned_mb": self.pruned_bytes / 1e6,
                "stopped_by_budget": self.exhausted}
