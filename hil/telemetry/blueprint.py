"""The telemetry's entity layout and the Rerun blueprints the viewer opens on.

Entity layout of one run (plots in degrees, bar, volts and microseconds; see
:mod:`hil.telemetry`), every series on the ``time`` timeline (plant time) and the
loop's ``tick``:

=========================  =====================================================
``/tracking/q``, ``q_d``    arm angle and reference (deg)
``/tracking/e``             tracking error e = q - q_d (deg), the metrics' e
``/hydraulics/pressure``    P1, P2 (bar)
``/hydraulics/p_l``         the load pressure P_L = P1 - (A2/A1) P2 (bar)
``/control/u``              the valve command u (V)
``/control/terms``          u_a, u_s (the ARC law's terms, eqs. 39-40) and u_unsat (V)
``/adaptation/thetaI/hat``  theta_hat_I (I = 1..6, SI), with ``min``, ``max``
                            (the box of eq. 21) and ``true`` (where the emulator
                            reports it) once a second
``/friction/z_hat``         z_hat1, z_hat2 (rad), the dual observer of eq. (45)
``/friction/z_true``        the emulator's bristle state z (rad)
``/backstepping/e1..e3``    the backstepping errors (rad, rad/s, Pa)
``/estimation/dq``, ``ddq``  dq and ddq the law stepped with (estimated on a rig) and the
                            truth where the emulator knows it (rad/s, rad/s^2)
``/valve/spool``            the commanded spool position k_i u and the spool's position x_v
                            where the valve reports it (mm)
``/valve/du``               the command's change per control period, u(k) - u(k-1) (mV):
                            its chatter, what the run's ``du_mean_abs_mv`` averages
``/timing/NAME``            per-period loop timing (us) and counters
``/can/NAME``               CAN counters (frames received and sent, rejected by
                            reason, ...) and the bus load (%)
``/supervision/residual``   the residual monitor's force and flow balances as ratios to
                            their bounds, each the peak of the last 10 ms; ``alarm_at``
                            is the threshold, 1 (:mod:`hil.loops.residuals`)
``/events``                 text log: state changes, faults, saturation
``/arm``                    the arm in 3D: ``ground`` (static), ``boom`` (static
                            geometry under a rotating transform), ``cylinder``
=========================  =====================================================

The study recording ``paper.rrd`` puts each run under ``/CASE/EPS/CONTROLLER`` (e.g.
``/case1/eps1e-05/ARCBF/tracking/e``); :func:`study_blueprint` overlays the controllers of
each case in one tab.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:           # rerun is imported where a blueprint is built: a run without
    import rerun.blueprint as rrb   # telemetry never loads it (0.8 s of a process's start)

#: Rerun application id of every recording this project writes.
APPLICATION_ID = "arcbf-hil"
#: The plant-time timeline (a duration, seconds) and the loop's own sequence.
TIME, TICK = "time", "tick"

Q, Q_D, E = "/tracking/q", "/tracking/q_d", "/tracking/e"
PRESSURE, P_L = "/hydraulics/pressure", "/hydraulics/p_l"
CONTROL, CONTROL_TERMS = "/control/u", "/control/terms"
Z_HAT, Z_TRUE = "/friction/z_hat", "/friction/z_true"
BACKSTEPPING = ("/backstepping/e1", "/backstepping/e2", "/backstepping/e3")
THETA = tuple(f"/adaptation/theta{i}" for i in range(1, 7))
TIMING, CAN, EVENTS, ARM = "/timing", "/can", "/events", "/arm"
#: The rig's view: the law's dq, ddq (estimated on a rig) beside the truth, and the spool.
EST_DQ, EST_DDQ, VALVE_SPOOL = "/estimation/dq", "/estimation/ddq", "/valve/spool"
VALVE_DU = "/valve/du"
SUPERVISION = "/supervision"
INFO = "/run/info"

#: theta of Section 3.1 and its unit, for the view titles.
THETA_NAMES = ("sigma0", "sigma1", "sigma1 + sigma2", "kt beta", "beta (Pa)", "Ct beta")


def _theta_views(prefix: str = "") -> list[rrb.TimeSeriesView]:
    import rerun.blueprint as rrb
    return [rrb.TimeSeriesView(origin=f"{prefix}{path}", name=f"theta{i} = {THETA_NAMES[i - 1]}")
            for i, path in enumerate(THETA, start=1)]


def run_blueprint() -> rrb.Blueprint:
    import rerun.blueprint as rrb
    """The default layout of one run: tracking and error on top, arm and events on the right."""
    series = rrb.Vertical(
        rrb.Horizontal(
            rrb.TimeSeriesView(name="Tracking q, q_d (deg)", contents=[Q, Q_D]),
            rrb.TimeSeriesView(name="Tracking error e (deg)", contents=[E]),
        ),
        rrb.Horizontal(
            rrb.TimeSeriesView(name="Pressures P1, P2, P_L (bar)", origin="/hydraulics"),
            rrb.TimeSeriesView(name="Control u, u_a, u_s (V)", origin="/control"),
        ),
        rrb.Tabs(
            rrb.Grid(
                rrb.TimeSeriesView(name="Rate dq_hat, dq (rad/s)", origin=EST_DQ),
                rrb.TimeSeriesView(name="Acceleration ddq_hat, ddq (rad/s^2)", origin=EST_DDQ),
                rrb.TimeSeriesView(name="Valve spool: command k_i u, position x_v (mm)",
                                   origin=VALVE_SPOOL),
                rrb.TimeSeriesView(name="Command change u(k) - u(k-1) (mV)", origin=VALVE_DU),
                grid_columns=2, name="Estimation, valve"),
            rrb.TimeSeriesView(name="Residuals / their bounds (alarm above 1)",
                               origin=f"{SUPERVISION}/residual"),
            rrb.Grid(*_theta_views(), grid_columns=3, name="Adaptation theta_hat"),
            rrb.TimeSeriesView(name="Friction z_hat, z (rad)", origin="/friction"),
            rrb.Grid(*(rrb.TimeSeriesView(origin=p, name=n) for p, n in
                       zip(BACKSTEPPING, ("e1 (rad)", "e2 (rad/s)", "e3 (Pa)"))),
                     grid_columns=3, name="Backstepping e1..e3"),
            rrb.Grid(
                rrb.TimeSeriesView(name="Loop timing (us)",
                                   contents=[f"+ {TIMING}/**", f"- {TIMING}/overruns"]),
                rrb.TimeSeriesView(name="Overruns", contents=[f"{TIMING}/overruns"]),
                grid_columns=2, column_shares=[3.0, 1.0], name="Loop timing"),
            rrb.Grid(
                rrb.TimeSeriesView(name="CAN frames", contents=[f"{CAN}/frames_received",
                                                                f"{CAN}/frames_sent"]),
                rrb.TimeSeriesView(name="Rejected by reason",
                                   contents=[f"{CAN}/rejected_by_reason/**"]),
                rrb.TimeSeriesView(name="Bus load (%)", contents=[f"{CAN}/bus_load"]),
                # CANopen runs only: the valve's CiA 408 status word (0xF ACTIVE) and each
                # node's NMT state (5 OPERATIONAL), as the controller last received them
                rrb.TimeSeriesView(name="CANopen: valve status word, NMT states",
                                   contents=[f"{CAN}/valve/status_word", f"{CAN}/nmt_states/**"]),
                grid_columns=4, name="CAN"),
            name="Estimates, timing, CAN",
        ),
        row_shares=[1.0, 1.0, 1.2],
    )
    side = rrb.Vertical(
        rrb.Spatial3DView(name="Arm", origin=ARM),
        rrb.TextLogView(name="Events", origin=EVENTS),
        rrb.TextDocumentView(name="Run", origin=INFO),
        row_shares=[2.0, 1.5, 0.6],
    )
    return rrb.Blueprint(rrb.Horizontal(series, side, column_shares=[3.0, 2.0]),
                         rrb.TimePanel(timeline=TIME, state="collapsed"), collapse_panels=True)


def eps_label(eps_m: float) -> str:
    """Entity-path part for a valve width: 1e-05 -> ``eps1e-05``."""
    return f"eps{eps_m:g}"


def study_blueprint(groups: Sequence[tuple[str, str]], controllers: Sequence[str]) -> rrb.Blueprint:
    import rerun.blueprint as rrb
    """One tab per (case, eps label) overlaying ``controllers``: error, angle, control, P_L, z_hat."""
    tabs = []
    for case, eps in groups:
        base = [f"/{case}/{eps}/{c}" for c in controllers]
        tabs.append(rrb.Grid(
            rrb.TimeSeriesView(name="Tracking error e (deg)", contents=[f"{b}{E}" for b in base]),
            rrb.TimeSeriesView(name="Angle q and q_d (deg)",
                               contents=[f"{base[0]}{Q_D}"] + [f"{b}{Q}" for b in base]),
            rrb.TimeSeriesView(name="Control u (V)", contents=[f"{b}{CONTROL}" for b in base]),
            rrb.TimeSeriesView(name="Load pressure P_L (bar)", contents=[f"{b}{P_L}" for b in base]),
            rrb.TimeSeriesView(name="Friction z_hat1 (rad)", contents=[f"{b}{Z_HAT}" for b in base]),
            rrb.TimeSeriesView(name="theta5 = beta (Pa)", contents=[f"{b}{THETA[4]}/**" for b in base]),
            grid_columns=2, name=f"{case} {eps}"))
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline=TIME, state="collapsed"),
                         collapse_panels=True)
