"""A run's time series: one row per control period, columns by name, numpy at the end (or,
for a long run, streamed to a sink in chunks).

Besides what the controller measured and did, a row holds what it stepped with (its law's
input: the estimated dq and ddq on a rig, the measured ones otherwise) and the truth where
the link knows it (offline): the true angle and its tracking error, rate, acceleration and
spool position. A run's tracking error (:meth:`Recording.tracking_error_rad`) is on the true
angle where every row has it, on the measured angle otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from controller.arc import ArcSignals
from controller.pid import PidSignals
from controller.types import Measurement, ValveCommand
from hil.loops.link import SensorSample
from hil.loops.metrics import CommandAccumulator, TrackingAccumulator

#: Columns every run records (SI units; e_rad = q - q_d as the paper's e1).
BASE_COLUMNS = ("t_s", "q_rad", "q_d_rad", "e_rad", "dq_rad_s", "ddq_rad_s2", "p1_pa", "p2_pa",
                "u_v", "u_unsat_v", "saturated", "z_true_rad")
#: Columns of the adaptive robust controllers' internal signals (NaN for PID).
ARC_COLUMNS = ("e1", "e2", "e3", "alpha2", "alpha2_dot", "theta_hat1", "theta_hat2", "theta_hat3",
               "theta_hat4", "theta_hat5", "theta_hat6", "z_hat1", "z_hat2", "u_a", "u_s", "region",
               "d1n_hat", "d2n_hat", "x_vd_m", "x_c_m", "x_v_hat_m")
#: The law's input and the truth (issue 10: rig sensors and estimation), NaN where unknown.
RIG_COLUMNS = ("dq_law_rad_s", "ddq_law_rad_s2", "q_true_rad", "e_true_rad", "dq_true_rad_s",
               "ddq_true_rad_s2", "spool_position_m")
COLUMNS = BASE_COLUMNS + ARC_COLUMNS + RIG_COLUMNS
_NAN_ARC = (math.nan,) * len(ARC_COLUMNS)
_NAN_TRUTH = (math.nan,) * 4       # q_true, e_true, dq_true, ddq_true
_T, _E, _E_TRUE = COLUMNS.index("t_s"), COLUMNS.index("e_rad"), COLUMNS.index("e_true_rad")
_U, _SPOOL = COLUMNS.index("u_v"), COLUMNS.index("spool_position_m")


def law_input(controller: Any) -> Measurement | None:
    """The Measurement ``controller``'s law stepped with last, if it is not the one it was
    given (an estimator in front of it, :class:`controller.estimation.EstimatingController`)."""
    return getattr(controller, "estimated_measurement", None)


class Recorder:
    """Collects one row per loop period; :meth:`finish` returns a :class:`Recording`.

    With a ``sink`` (a long run: the controller node) the rows go out in chunks of
    ``chunk_rows`` as numpy arrays of shape (columns, rows) (:class:`~hil.node.rundir.RecordingWriter` streams them
    to ``recording.arrows``) and are not kept: memory stays flat however long the run. The
    run's tracking metrics are then accumulated chunk by chunk (:attr:`tracking`; with
    ``period_s`` the command's too, :attr:`command`), and
    :meth:`finish` returns only the rows not yet sent (none, after it flushed them).
    """

    def __init__(self, sink: Callable[[np.ndarray], None] | None = None, chunk_rows: int = 100,
                 period_s: float | None = None) -> None:
        if chunk_rows < 1:
            raise ValueError("chunk_rows must be >= 1")
        self._rows: list[tuple[float, ...]] = []
        self.sink = sink
        self.chunk_rows = int(chunk_rows)
        self.rows = 0
        """Rows recorded so far (sent and buffered)."""
        self.last_t_s = math.nan
        self.tracking = TrackingAccumulator() if sink is not None else None
        #: With a sink and the control period: the command metrics, chunk by chunk.
        self.command = (CommandAccumulator(period_s) if sink is not None and period_s is not None
                        else None)
        # with a sink, rows go straight into a column-major buffer (1.4 us a row, no spike of
        # converting a list of tuples when a chunk is due)
        self._buf = np.empty((len(COLUMNS), self.chunk_rows)) if sink is not None else None
        self._n = 0

    def record(self, sample: SensorSample, command: ValveCommand, signals: Any,
               law_input: Measurement | None = None) -> None:
        """One period: the sample, the command, the law's signals and, with an estimator in
        front of the law, the Measurement the law got (``law_input``)."""
        m = sample.measurement
        truth = sample.truth
        z_true = truth.z_rad if truth is not None else math.nan
        if isinstance(signals, ArcSignals):
            q_d, u_unsat = signals.q_d, signals.u_unsat
            arc = (signals.e1, signals.e2, signals.e3, signals.alpha2, signals.alpha2_dot,
                   *signals.theta_hat, signals.z_hat1, signals.z_hat2, signals.u_a, signals.u_s,
                   float(signals.region), signals.d1n_hat, signals.d2n_hat, signals.x_vd,
                   signals.x_c, signals.x_v_hat)
        elif isinstance(signals, PidSignals):
            q_d, u_unsat, arc = signals.q_d, signals.u_unsat, _NAN_ARC
        else:
            q_d, u_unsat, arc = math.nan, command.u_v, _NAN_ARC
        used = m if law_input is None else law_input
        if truth is not None:
            rig = (used.dq_rad_s, used.ddq_rad_s2, truth.q_rad, truth.q_rad - q_d, truth.dq_rad_s,
                   truth.ddq_rad_s2, sample.spool_position_m)
        else:
            rig = (used.dq_rad_s, used.ddq_rad_s2, *_NAN_TRUTH, sample.spool_position_m)
        row = (sample.t_s, m.q_rad, q_d, m.q_rad - q_d, m.dq_rad_s, m.ddq_rad_s2,
               m.p1_pa, m.p2_pa, command.u_v, u_unsat, float(command.saturated), z_true) + arc + rig
        self.rows += 1
        self.last_t_s = sample.t_s
        if self._buf is None:
            self._rows.append(row)
            return
        self._buf[:, self._n] = row
        self._n += 1
        if self._n >= self.chunk_rows:
            self.flush()

    def flush(self) -> int:
        """Send the buffered rows to the sink (if any) as a (columns, rows) array; returns how many went."""
        n = self._n
        if self._buf is None or n == 0:
            return 0
        columns = self._buf[:, :n]
        self._n = 0
        t = columns[_T]
        e_true = columns[_E_TRUE]
        self.tracking.add(t, e_true if np.isfinite(e_true).all() else columns[_E])
        if self.command is not None:
            self.command.add(columns[_U], columns[_SPOOL])
        self.sink(columns)
        return n

    def finish(self) -> "Recording":
        """The rows as a Recording (with a sink: flushed first, so empty)."""
        self.flush()
        data = np.asarray(self._rows, dtype=float).reshape(-1, len(COLUMNS))
        return Recording(data)


class TrackingRecorder:
    """The rows a run's metrics need and nothing more: time, the tracking error on the true and
    on the measured angle, saturation, the command and the spool position (a campaign's runs,
    which keep no recording; a fifth of :class:`Recorder`'s cost a period). Same ``record``
    as :class:`Recorder`; :meth:`finish` returns itself, with the columns ``t_s``, ``e_rad``,
    ``e_true_rad``, ``saturated``, ``u_v`` and ``spool_position_m`` of a :class:`Recording`."""

    COLUMNS = ("t_s", "e_rad", "e_true_rad", "saturated", "u_v", "spool_position_m")

    def __init__(self) -> None:
        self.t_s: list[float] = []
        self.e_rad: list[float] = []
        self.e_true_rad: list[float] = []
        self.saturated: list[bool] = []
        self.u_v: list[float] = []
        self.spool_position_m: list[float] = []

    def record(self, sample: SensorSample, command: ValveCommand, signals: Any,
               law_input: Measurement | None = None) -> None:
        q_d = signals.q_d if isinstance(signals, ArcSignals | PidSignals) else math.nan
        truth = sample.truth
        self.t_s.append(sample.t_s)
        self.e_rad.append(sample.measurement.q_rad - q_d)
        self.e_true_rad.append(truth.q_rad - q_d if truth is not None else math.nan)
        self.saturated.append(command.saturated)
        self.u_v.append(command.u_v)
        self.spool_position_m.append(sample.spool_position_m)

    def __len__(self) -> int:
        return len(self.t_s)

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self.COLUMNS:
            raise KeyError(f"{name!r}: a TrackingRecorder keeps only {list(self.COLUMNS)}")
        return np.array(getattr(self, name), dtype=float)

    def finish(self) -> "TrackingRecorder":
        return self

    def tracking_error_rad(self) -> np.ndarray:
        """As :meth:`Recording.tracking_error_rad`: on the true angle where every row knows it."""
        e_true = self["e_true_rad"]
        return e_true if len(e_true) and np.isfinite(e_true).all() else self["e_rad"]


class Recording:
    """Columns of a run; ``rec["e_rad"]`` is a numpy view."""

    def __init__(self, data: np.ndarray):
        self.data = data
        self._index = {name: i for i, name in enumerate(COLUMNS)}

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[:, self._index[name]]

    def __len__(self) -> int:
        return self.data.shape[0]

    def tracking_error_rad(self) -> np.ndarray:
        """e = q - q_d on the true angle where every row knows it (offline), else on the
        measured one (over a bus). With ideal sensors the two are the same numbers."""
        e_true = self["e_true_rad"]
        return e_true if len(e_true) and np.isfinite(e_true).all() else self["e_rad"]

    def decimated(self, every: int) -> "Recording":
        """Every ``every``-th row (for figures and transfer between processes)."""
        return Recording(self.data[::every].copy())
