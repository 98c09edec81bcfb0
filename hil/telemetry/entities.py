"""The entity writer: one run's tables of rows sent to a Rerun recording stream.

:class:`EntityWriter` sends the rows of the table layout (:mod:`.table`) under the entity
paths of :mod:`.blueprint` with ``rr.send_columns``, on the ``time`` (plant time) and
``tick`` timelines; finds saturation episodes; draws the 3D arm at no more than
``arm_rate_hz``; frames each theta_hat with its box and true value once a plant second;
turns piped CAN counters into series (and a bus-load estimate). The worker process and
the study writer use it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import rerun as rr

from hil.telemetry import blueprint as layout
from hil.telemetry.geometry import ArmGeometry
from hil.telemetry.table import (
    COL_DDQ_LAW,
    COL_DDQ_TRUE,
    COL_DQ_LAW,
    COL_DQ_TRUE,
    COL_E1,
    COL_E2,
    COL_E3,
    COL_P1,
    COL_P2,
    COL_Q,
    COL_Q_D,
    COL_SAT,
    COL_T,
    COL_THETA_HAT,
    COL_TICK,
    COL_U,
    COL_U_A,
    COL_U_S,
    COL_U_UNSAT,
    COL_X_V,
    COL_Z_HAT1,
    COL_Z_HAT2,
    COL_Z_TRUE,
)

#: Worst-case bits of an 8-byte classic CAN frame with an 11-bit id (see
#: :func:`hil.can.frame_timing.classic_frame_bits`; telemetry knows no bus, so it is a number here).
_CAN_FRAME_BITS = 135
_COLORS = {"q": (31, 119, 180), "q_d": (200, 200, 200), "e": (214, 39, 40), "p1": (31, 119, 180),
           "p2": (255, 127, 14), "p_l": (44, 160, 44), "u": (214, 39, 40), "u_a": (31, 119, 180),
           "u_s": (44, 160, 44), "u_unsat": (188, 189, 34), "hat": (214, 39, 40),
           "bound": (127, 127, 127), "true": (44, 160, 44), "z1": (31, 119, 180),
           "z2": (255, 127, 14)}
#: Colours of the controllers in overlays (those of the PNG figures).
CONTROLLER_COLORS = {"ARCBF": (214, 39, 40), "ARCF": (31, 119, 180), "ARCB": (44, 160, 44),
                     "PID": (127, 127, 127)}
#: A saturation episode ends after this long without saturation (s).
SATURATION_GAP_S = 0.02

def seconds_to_ns(t_s: np.ndarray) -> np.ndarray:
    """Seconds to a timedelta64[ns] array, rounded (not truncated) to the nanosecond."""
    return np.rint(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def flatten(prefix: str, mapping: Mapping[str, Any], out: dict[str, float]) -> None:
    for key, value in mapping.items():
        name = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, Mapping):
            flatten(name, value, out)
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[name] = float(value)


def keyed(samples: list[tuple]) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
    """(t, tick, mapping) samples as times (ns), ticks, the keys and a value matrix (NaN: absent)."""
    t_ns = seconds_to_ns([x[0] for x in samples])
    ticks = np.array([x[1] for x in samples], dtype=np.int64)
    first = samples[0][2].keys()
    if all(m.keys() == first for _t, _k, m in samples):      # the usual case: the same keys
        try:
            values = np.array([list(m.values()) for _t, _k, m in samples], dtype=float)
            return t_ns, ticks, list(first), values.reshape(len(samples), len(first))
        except (TypeError, ValueError, OverflowError):
            pass
    keys: dict[str, int] = {}
    for _t, _k, mapping in samples:
        for key in mapping:
            keys.setdefault(key, len(keys))
    values = np.full((len(samples), len(keys)), np.nan)
    for i, (_t, _k, mapping) in enumerate(samples):
        for key, value in mapping.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                try:
                    values[i, keys[key]] = value
                except OverflowError:                 # an int beyond a double: not a count
                    pass
    return t_ns, ticks, list(keys), values


def keyed_groups(samples: list[tuple]) -> list[tuple]:
    """(t, tick, mapping) samples as :func:`_keyed` groups, one per run of the same keys."""
    groups: list[tuple] = []
    run: list[tuple] = []
    for sample in samples:
        if run and sample[2].keys() != run[-1][2].keys():
            groups.append(keyed(run))
            run = []
        run.append(sample)
    if run:
        groups.append(keyed(run))
    return groups


class EntityWriter:
    """Sends one run's tables under ``prefix`` (see :mod:`hil.telemetry.blueprint`); keeps its state."""

    def __init__(self, rec: rr.RecordingStream, prefix: str = "", *, geometry: ArmGeometry | None,
                 area_ratio: float, theta_bounds: tuple | None, arm_rate_hz: float = 50.0,
                 can_bitrate_bps: float | None = None, label: str | None = None,
                 color: tuple[int, int, int] | None = None,
                 spool_gain_m_per_v: float = math.nan) -> None:
        self.rec, self.prefix = rec, prefix
        self.spool_gain_m_per_v = spool_gain_m_per_v   # k_i: the command as a spool position
        self.label, self.color = label, color      # for overlays: "ARCBF e" in ARCBF's colour
        self.geometry, self.area_ratio, self.theta_bounds = geometry, area_ratio, theta_bounds
        self.arm_rate_hz, self.can_bitrate_bps = arm_rate_hz, can_bitrate_bps
        self.truth_theta: tuple[float, ...] | None = None
        self.events: list[tuple[float, str, str]] = []
        self.saturation_onsets = 0
        self.last_t, self.last_tick = math.nan, -1
        self._terms: tuple[str, ...] | None = None
        self._sat_on, self._sat_last_t = False, -math.inf
        self._arm_bin = self._bound_bin = -1
        self._can_prev: tuple[float, float] | None = None
        self._has_theta = False
        self._u_prev: tuple[int, float] | None = None      # (tick, u) of the last row sent

    # ------------------------------------------------------------------ sending

    def send(self, path: str, index: list, columns: Any) -> None:
        self.rec.send_columns(self.prefix + path, indexes=index, columns=columns)

    def scalars(self, path: str, t_ns: np.ndarray, ticks: np.ndarray, values: np.ndarray,
                index: list | None = None) -> None:
        """Send the finite rows of ``values`` ((n,) or (n, k); a row is kept if any is finite)."""
        finite = np.isfinite(values) if values.ndim == 1 else np.isfinite(values).any(axis=1)
        if finite.all():
            idx = index or [rr.TimeColumn(layout.TIME, duration=t_ns),
                            rr.TimeColumn(layout.TICK, sequence=ticks)]
            self.send(path, idx, rr.Scalars.columns(scalars=values))
        elif finite.any():
            idx = [rr.TimeColumn(layout.TIME, duration=t_ns[finite]),
                   rr.TimeColumn(layout.TICK, sequence=ticks[finite])]
            self.send(path, idx, rr.Scalars.columns(scalars=values[finite]))

    def log_static(self, description: str | None = None) -> None:
        """Series names and colours, the box of theta, the arm's fixed geometry."""
        p = self.prefix

        def log(path: str, archetype: Any) -> None:
            self.rec.log(p + path, archetype, static=True)

        if description:
            log(layout.INFO, rr.TextDocument(description, media_type="text/markdown"))
        series = {layout.Q: ("q", "q"), layout.Q_D: ("q_d", "q_d"), layout.E: ("e", "e"),
                  layout.PRESSURE: ("P1 P2", "p1 p2"), layout.P_L: ("P_L", "p_l"),
                  layout.CONTROL: ("u", "u"), layout.Z_HAT: ("z_hat1 z_hat2", "z1 z2"),
                  layout.Z_TRUE: ("z", "true"), layout.EST_DQ: ("dq_hat dq", "hat true"),
                  layout.EST_DDQ: ("ddq_hat ddq", "hat true"),
                  layout.VALVE_SPOOL: ("k_i_u x_v", "u q")}
        for path, (names, colors) in series.items():
            self.style(path, names.split(), colors.split(), fixed=path == layout.Q_D)
        for i, path in enumerate(layout.THETA, start=1):
            self.style(f"{path}/hat", [f"theta_hat{i}"], ["hat"])
            self.style(f"{path}/true", [f"theta{i} true"], ["true"], fixed=True)
            for end in ("min", "max"):
                self.style(f"{path}/{end}", [f"theta{i} {end}"], ["bound"], widths=1.0, fixed=True)
        if self.theta_bounds is not None:
            for path, a, b in zip(layout.THETA, *self.theta_bounds):
                log(path, rr.AnyValues(theta_min=float(a), theta_max=float(b)))
        g = self.geometry
        if g is None:
            return
        arm, o2, o3 = layout.ARM, g.o2, g.o3_local
        log(arm, rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        log(f"{arm}/ground", rr.Points3D([(0.0, 0.0, 0.0), o2], labels=["O", "O2"], radii=0.06,
                                         colors=(80, 80, 80)))
        floor = o2[2] - 0.3
        log(f"{arm}/ground/frame", rr.LineStrips3D(
            [[(0.0, 0.0, 0.0), o2], [(0.0, 0.0, 0.0), (0.0, 0.0, floor)],
             [(-0.5, 0.0, floor), (o2[0] + 0.5, 0.0, floor)]], radii=0.04, colors=(110, 110, 110)))
        reach = 1.15 * max(g.l3_m, g.l4_m)
        log(f"{arm}/boom/geometry", rr.LineStrips3D(
            [[(0.0, 0.0, 0.0), (reach, 0.0, 0.0)], [(0.0, 0.0, 0.0), o3]],
            radii=[0.09, 0.03], colors=(230, 160, 30)))
        log(f"{arm}/boom/ears", rr.Points3D([(g.l3_m, 0.0, 0.0), o3], labels=["O1", "O3"],
                                            radii=0.07, colors=(60, 60, 60)))
        log(f"{arm}/boom/load", rr.Boxes3D(centers=[o3], half_sizes=[(0.35, 0.35, 0.35)],
                                           colors=(200, 60, 60), labels=["load"],
                                           fill_mode=rr.components.FillMode.Solid))
        # Style only: a static ``strips`` would hide the temporal ones.
        log(f"{arm}/cylinder", rr.LineStrips3D.from_fields(
            radii=[0.12, 0.06], colors=[(70, 110, 200), (190, 190, 200)]))

    def style(self, path: str, names: list[str], colors: list[str], *, widths: float | None = None,
              fixed: bool = False) -> None:
        """Static SeriesLines of ``path``: names prefixed with the label, and (unless ``fixed``,
        as bounds and truth are) drawn in the run's colour when it has one."""
        if self.label:
            names = [f"{self.label} {n}" for n in names]
        rgb = [self.color] * len(colors) if self.color and not fixed else [_COLORS[c] for c in colors]
        self.rec.log(self.prefix + path, rr.SeriesLines(names=names, colors=rgb, widths=widths),
                     static=True)

    def send_tracking(self, table: np.ndarray, index: list | None = None) -> None:
        """q, q_d and e = q - q_d of the rows (degrees)."""
        t_ns, ticks = seconds_to_ns(table[:, COL_T]), table[:, COL_TICK].astype(np.int64)
        index = index or [rr.TimeColumn(layout.TIME, duration=t_ns),
                          rr.TimeColumn(layout.TICK, sequence=ticks)]
        deg = 180.0 / math.pi
        q, q_d = table[:, COL_Q], table[:, COL_Q_D]
        self.scalars(layout.Q, t_ns, ticks, q * deg, index)
        self.scalars(layout.Q_D, t_ns, ticks, q_d * deg, index)
        self.scalars(layout.E, t_ns, ticks, (q - q_d) * deg, index)

    def send_table(self, table: np.ndarray, *, tracking: bool = True,
                   saturation: bool = True) -> None:
        """One batch of rows (layout ``_R_*``); their timing and the CAN samples are sent by
        :meth:`send_timing` and :meth:`send_can`.

        ``tracking=False`` leaves out q, q_d, e (sent by :meth:`send_tracking` at another
        rate); ``saturation=False`` the saturation events (found by :meth:`saturation`).
        """
        if len(table) == 0:
            return
        t, ticks = table[:, COL_T], table[:, COL_TICK].astype(np.int64)
        t_ns = seconds_to_ns(t)
        index = [rr.TimeColumn(layout.TIME, duration=t_ns), rr.TimeColumn(layout.TICK, sequence=ticks)]
        q = table[:, COL_Q]
        if tracking:
            self.send_tracking(table, index)
        p1, p2 = table[:, COL_P1], table[:, COL_P2]
        self.scalars(layout.PRESSURE, t_ns, ticks, table[:, [COL_P1, COL_P2]] * 1e-5, index)
        self.scalars(layout.P_L, t_ns, ticks, (p1 - self.area_ratio * p2) * 1e-5, index)
        self.scalars(layout.CONTROL, t_ns, ticks, table[:, COL_U], index)
        self._send_terms(table, t_ns, ticks, index)
        self.scalars(layout.EST_DQ, t_ns, ticks, table[:, [COL_DQ_LAW, COL_DQ_TRUE]], index)
        self.scalars(layout.EST_DDQ, t_ns, ticks, table[:, [COL_DDQ_LAW, COL_DDQ_TRUE]], index)
        spool_mm = np.column_stack([table[:, COL_U] * (self.spool_gain_m_per_v * 1e3),
                                    table[:, COL_X_V] * 1e3])
        self.scalars(layout.VALVE_SPOOL, t_ns, ticks, spool_mm, index)
        self.scalars(layout.VALVE_DU, t_ns, ticks, self._du_mv(ticks, table[:, COL_U]), index)
        self._has_theta = self._has_theta or bool(np.isfinite(table[:, COL_THETA_HAT]).any())
        for i, path in enumerate(layout.THETA):
            self.scalars(f"{path}/hat", t_ns, ticks, table[:, COL_THETA_HAT + i], index)
        self.scalars(layout.Z_HAT, t_ns, ticks, table[:, [COL_Z_HAT1, COL_Z_HAT2]], index)
        self.scalars(layout.Z_TRUE, t_ns, ticks, table[:, COL_Z_TRUE], index)
        for path, col in zip(layout.BACKSTEPPING, (COL_E1, COL_E2, COL_E3)):
            self.scalars(path, t_ns, ticks, table[:, col], index)
        if saturation:
            self.saturation(table)
        self._send_arm(t, ticks, t_ns, q)
        bins = np.floor(t + 1e-9)                  # the box and the true theta once a second
        new = np.flatnonzero(bins > self._bound_bin)
        if new.size:
            keep = new[np.unique(bins[new], return_index=True)[1]]
            self._bound_bin = int(bins[-1])
            self.send_bounds(t[keep], ticks[keep])
        self.last_t, self.last_tick = float(t[-1]), int(ticks[-1])

    def _du_mv(self, ticks: np.ndarray, u: np.ndarray) -> np.ndarray:
        """u(k) - u(k-1) in mV per period (over decimated rows: the change per period between
        them); NaN for the first row of a run."""
        prev_tick, prev_u = self._u_prev if self._u_prev is not None else (-1, math.nan)
        dk = np.diff(ticks, prepend=prev_tick).astype(float)
        du = np.diff(u, prepend=prev_u) / np.where(dk > 0, dk, np.nan)
        self._u_prev = (int(ticks[-1]), float(u[-1]))
        return du * 1e3

    def send_timing(self, timing: list[tuple] | None) -> None:
        """Groups (t_ns, ticks, keys, values) of loop timing: ``*_s`` keys shown in us."""
        for t_k, k_k, keys, values in timing or ():
            if len(t_k) == 0:
                continue
            idx = [rr.TimeColumn(layout.TIME, duration=t_k), rr.TimeColumn(layout.TICK, sequence=k_k)]
            for j, key in enumerate(keys):
                name, scale = (key[:-2], 1e6) if key.endswith("_s") else (key, 1.0)
                self.scalars(f"{layout.TIMING}/{name}", t_k, k_k, values[:, j] * scale, idx)

    def _send_terms(self, table: np.ndarray, t_ns, ticks, index) -> None:
        if self._terms is None:
            arc = bool(np.isfinite(table[:, COL_U_A]).any())
            self._terms = ("u_a", "u_s", "u_unsat") if arc else ("u_unsat",)
            self.style(layout.CONTROL_TERMS, list(self._terms), list(self._terms))
        cols = [COL_U_A, COL_U_S, COL_U_UNSAT] if len(self._terms) == 3 else [COL_U_UNSAT]
        self.scalars(layout.CONTROL_TERMS, t_ns, ticks, table[:, cols], index)

    def send_bounds(self, t: np.ndarray, ticks: np.ndarray) -> None:
        """theta_min, theta_max and the true theta at times ``t`` (lines in the plots).

        Nothing before a theta_hat was seen: a PID run has no estimates to frame.
        """
        if not self._has_theta:
            return
        t_ns, n = seconds_to_ns(t), len(t)
        ticks = np.asarray(ticks, dtype=np.int64)
        idx = [rr.TimeColumn(layout.TIME, duration=t_ns), rr.TimeColumn(layout.TICK, sequence=ticks)]
        if self.theta_bounds is not None:
            for path, a, b in zip(layout.THETA, *self.theta_bounds):
                self.scalars(f"{path}/min", t_ns, ticks, np.full(n, float(a)), idx)
                self.scalars(f"{path}/max", t_ns, ticks, np.full(n, float(b)), idx)
        if self.truth_theta is not None:
            for path, value in zip(layout.THETA, self.truth_theta):
                self.scalars(f"{path}/true", t_ns, ticks, np.full(n, float(value)), idx)

    def send_can(self, can: list[tuple]) -> None:
        flat = []
        for t, k, mapping in can:
            values: dict[str, float] = {}
            flatten("", mapping, values)
            flat.append((t, k, values))
        t_ns, ticks, keys, values = keyed(flat)
        t = t_ns.astype(np.int64) * 1e-9
        bitrate = self.can_bitrate_bps
        if bitrate and "bus_load" not in keys and "frames_received" in keys:
            total = values[:, keys.index("frames_received")]
            if "frames_sent" in keys:
                total = total + np.nan_to_num(values[:, keys.index("frames_sent")])
            prev_t = np.concatenate([[self._can_prev[0] if self._can_prev else np.nan], t[:-1]])
            prev_n = np.concatenate([[self._can_prev[1] if self._can_prev else np.nan], total[:-1]])
            with np.errstate(invalid="ignore", divide="ignore"):
                load = (total - prev_n) / (t - prev_t) * _CAN_FRAME_BITS / bitrate
            self._can_prev = (float(t[-1]), float(total[-1]))
            keys = [*keys, "bus_load"]
            values = np.column_stack([values, np.where(t > prev_t, load, np.nan)])
        idx = [rr.TimeColumn(layout.TIME, duration=t_ns), rr.TimeColumn(layout.TICK, sequence=ticks)]
        for j, key in enumerate(keys):
            v = values[:, j]
            if key == "bus_load":                    # a fraction, plotted in percent
                v = np.round(v * 100.0, 6)
            self.scalars(f"{layout.CAN}/{key}", t_ns, ticks, v, idx)

    def send_supervision(self, samples: list[tuple]) -> None:
        """(t, tick, mapping) samples of the supervisor's values, each key under ``/supervision``."""
        t_ns, ticks, keys, values = keyed(list(samples))
        idx = [rr.TimeColumn(layout.TIME, duration=t_ns), rr.TimeColumn(layout.TICK, sequence=ticks)]
        for j, key in enumerate(keys):
            self.scalars(f"{layout.SUPERVISION}/{key}", t_ns, ticks, values[:, j], idx)

    def saturation(self, table: np.ndarray) -> None:
        """Events at each saturation onset and end (episodes apart by SATURATION_GAP_S)."""
        sat = table[:, COL_SAT] > 0.5
        t, u_un = table[:, COL_T], table[:, COL_U_UNSAT]
        on, last = self._sat_on, self._sat_last_t
        for i in np.flatnonzero(sat):
            ti = float(t[i])
            if not on or ti - last > SATURATION_GAP_S:
                if on:
                    self.events.append((last, "saturation over", "INFO"))
                self.saturation_onsets += 1
                text = (f"saturation: u_unsat = {u_un[i]:+.2f} V outside the valve range "
                        f"(onset {self.saturation_onsets})")
                self.events.append((ti, text, "WARN"))
                on = True
            last = ti
        if on and float(t[-1]) - last > SATURATION_GAP_S:
            self.events.append((last, "saturation over", "INFO"))
            on = False
        self._sat_on, self._sat_last_t = on, last

    def finish(self) -> None:
        """End of the run: close an open saturation episode and draw the box to the end."""
        if self._sat_on:
            self.events.append((self._sat_last_t, "saturation over (end of run)", "INFO"))
            self._sat_on = False
        if self.last_tick >= 0:
            self.send_bounds(np.array([self.last_t]), np.array([self.last_tick]))

    def send_events(self, events: list[tuple[float, str, str]]) -> None:
        if not events:
            return
        events = sorted(events, key=lambda e: e[0])
        self.send(layout.EVENTS, [rr.TimeColumn(layout.TIME, duration=seconds_to_ns([e[0] for e in events]))],
                  rr.TextLog.columns(text=[e[1] for e in events], level=[e[2] for e in events]))

    def _send_arm(self, t: np.ndarray, ticks: np.ndarray, t_ns: np.ndarray, q: np.ndarray) -> None:
        g = self.geometry
        if g is None:
            return
        bins = np.floor(t * self.arm_rate_hz + 1e-6)   # at most one pose per 1/arm_rate_hz
        new = np.flatnonzero((bins > self._arm_bin) & np.isfinite(q))
        if new.size == 0:
            return
        keep = new[np.unique(bins[new], return_index=True)[1]]
        self._arm_bin = int(bins[keep[-1]])
        idx = [rr.TimeColumn(layout.TIME, duration=t_ns[keep]),
               rr.TimeColumn(layout.TICK, sequence=ticks[keep])]
        qk = q[keep]
        self.send(f"{layout.ARM}/boom", idx, rr.Transform3D.columns(quaternion=g.boom_quaternions(qk)))
        strips = g.cylinder_strips(qk).reshape(-1, 2, 3)
        self.send(f"{layout.ARM}/cylinder", idx,
                  rr.LineStrips3D.columns(strips=list(strips)).partition(np.full(len(keep), 2)))
