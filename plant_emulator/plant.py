"""Truth plant: the lifting arm, its cylinder, the proportional valve and LuGre friction.

Eqs. (1)-(19) with the truth parameters, as a function of (t, x, u) and a fixed-step
RK4 integrator under a zero-order-hold command. State x = (q, dq, P1, P2, z).
Pressures are kept physical (Pr <= P <= Ps): every clamp is counted.

Beyond the paper (issue 10, ``[spool]``; all off by default):

* Spool dynamics: with ``spool.enabled`` the spool position x_v is a second-order lag of its
  command x_c = k_i u, x_v'' = omega_n^2 (x_c - x_v) - 2 zeta omega_n x_v', with the stroke
  rate |x_v'| <= ``max_rate_m_s``; (x_v, x_v') join the RK4 state (7 states) and the flow
  model (eqs. 14-19, :meth:`HydraulicArmPlant.flows`) takes that x_v.
* Transport delay: the command reaches the valve ``transport_delay_periods`` control periods
  after it was given (it is queued with its plant time and applied at the first sub-step
  boundary at or after that time, to half a sub-step; exact on the control grid).
* Sub-step history: (t, q, dq, P1, P2, x_v) after every RK4 sub-step, which the sensor
  model reads for latencies and lags (:mod:`plant_emulator.sensors`).

With the ideal valve and no history the integration runs the paper's code path, unchanged;
any extension runs :meth:`HydraulicArmPlant._advance_extended`, whose 5-state arithmetic is
the same, so a history alone (or a delay of zero) changes no digit.

The arithmetic is in :mod:`plant_emulator.kernels` (compiled by numba): this class holds the
parameters, the state, the command queue, the history and the counters.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field

from controller.model import dxp_dq_m_per_rad
from controller.params import Scenario
from plant_emulator import kernels

#: Entries of :attr:`HydraulicArmPlant.history`: time and state after each sub-step.
HISTORY_FIELDS = ("t_s", "q_rad", "dq_rad_s", "p1_pa", "p2_pa", "x_v_m")
#: History kept beyond what the sensor model asks for [s]: covers a real-time emulator
#: measuring less often than every control period.
HISTORY_MARGIN_S = 0.1

STATE_NAMES = ("q_rad", "dq_rad_s", "p1_pa", "p2_pa", "z_rad")


@dataclass
class PlantCounters:
    """Things the integrator had to correct, reported with every run."""

    pressure_clamps: int = 0
    clamped_states: dict[str, int] = field(default_factory=lambda: {"p1_pa": 0, "p2_pa": 0})


class HydraulicArmPlant:
    """The truth plant of one scenario (whose ``valve`` is the truth valve).

    Args:
        scenario: truth parameters, valve, disturbance and initial state.
    """

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        arm, cyl, sup, valve = scenario.arm, scenario.cylinder, scenario.supply, scenario.valve
        tr = scenario.truth
        self._arm, self._fr = arm, scenario.friction
        self._j = arm.inertia_kg_m2
        self._mgl = arm.mass_kg * arm.gravity_m_s2 * arm.l4_m
        self._b0, self._q0 = arm.beta0_rad, arm.q0_rad
        self._l13 = arm.l1_m * arm.l3_m
        self._lsq = arm.l1_m ** 2 + arm.l3_m ** 2
        self._l2 = arm.l2_m
        self._a1, self._a2 = cyl.area1_m2, cyl.area2_m2
        self._v01, self._v02 = cyl.v01_m3, cyl.v02_m3
        self._ps, self._pr = sup.supply_pressure_pa, sup.return_pressure_pa
        self._kq = valve.flow_gain_m2_per_s_sqrt_pa
        self._ki = valve.spool_gain_m_per_v
        self._eps = valve.signed_eps_m
        self._s0, self._s1, self._s2 = tr.sigma0_nm_per_rad, tr.sigma1_nm_s_per_rad, tr.sigma2_nm_s_per_rad
        self._beta, self._ct = tr.bulk_modulus_pa, tr.leakage_m3_per_s_pa
        self._d_amp = scenario.disturbance.amplitude_nm
        self._d_w = scenario.disturbance.angular_frequency_rad_s
        self.true_theta = tr.theta(valve)
        kernels.warm_up()                    # compiled or loaded now, never inside a loop
        #: The kernels' parameter tuple (:func:`plant_emulator.kernels.pack_parameters`).
        self._params = kernels.pack_parameters(scenario, self._ps)
        # Spool dynamics and transport delay ([spool], issue 10).
        spool = scenario.spool
        self._spool_on = spool.enabled
        omega_n = 2.0 * math.pi * spool.natural_frequency_hz
        self._wn2 = omega_n * omega_n                                   # omega_n^2
        self._c_damp = 2.0 * spool.damping_ratio * omega_n              # 2 zeta omega_n
        self._vmax = spool.max_rate_m_s if spool.max_rate_m_s > 0.0 else math.inf
        self._delay_s = spool.transport_delay_periods * scenario.timing.control_period_s
        self._h_nominal = scenario.timing.control_period_s / scenario.timing.plant_substeps
        self._extended = spool.active
        #: (t, q, dq, P1, P2, x_v) after every sub-step, oldest first (:data:`HISTORY_FIELDS`);
        #: None unless the scenario's sensors or :meth:`require_history` ask for it.
        self.history: deque[tuple[float, ...]] | None = None
        self._history_window_s = 0.0
        #: Incremented by every reset: a reader of :attr:`history` knows it restarted.
        self.history_epoch = 0
        self.reset()
        if scenario.sensors.needs_history:
            self.require_history(scenario.sensors.history_s)

    def reset(self) -> None:
        """Back to the initial state: P1(0) from the static balance at q(0)."""
        init = self.scenario.initial
        q = init.q_rad
        lever = dxp_dq_m_per_rad(q, self._arm)
        load = self._mgl * math.cos(q + self._b0) + self._s0 * init.z_rad
        p1 = (load / lever + init.p2_pa * self._a2) / self._a1
        self.t = 0.0
        self.u = 0.0
        self.state = [q, 0.0, p1, init.p2_pa, init.z_rad]
        self.counters = PlantCounters()
        #: The command the valve acts on now [V] (``u`` of ``transport_delay_periods`` ago).
        self.applied_u_v = 0.0
        #: Spool (x_v [m], dx_v/dt [m/s]); x_v = k_i * applied_u_v with the ideal spool.
        self.spool_state = [0.0, 0.0]
        self._pending: deque[tuple[float, float]] = deque()  # (plant time to apply it, u)
        #: Entries appended to :attr:`history` since the reset (the initial state is the first).
        self.history_count = 0
        if self.history is not None:
            self.history_epoch += 1
            self.history = deque(maxlen=self.history.maxlen)
            self._record_history()

    def require_history(self, window_s: float) -> None:
        """Keep at least ``window_s`` (plus :data:`HISTORY_MARGIN_S`) of sub-step history.

        Recording it changes no number of the integration. From now on (the current state is
        the first entry if there was no history yet).
        """
        window_s = max(window_s, self._history_window_s)
        maxlen = math.ceil((window_s + HISTORY_MARGIN_S) / self._h_nominal) + 4
        if self.history is None:
            self.history = deque(maxlen=maxlen)
            self._record_history()
        elif maxlen > (self.history.maxlen or 0):
            self.history = deque(self.history, maxlen=maxlen)
        self._history_window_s = window_s
        self._extended = True

    @property
    def history_window_s(self) -> float:
        """Seconds of history asked for (:meth:`require_history`; 0.0 with no history)."""
        return self._history_window_s

    def _record_history(self) -> None:
        q, dq, p1, p2, _z = self.state
        self.history.append((self.t, q, dq, p1, p2, self.spool_position_m))
        self.history_count += 1

    # ------------------------------------------------------------------ model

    def flows(self, x_v: float, p1: float, p2: float) -> tuple[float, float]:
        """(Q1, Q2) of eqs. (14)-(19) for the truth valve at spool position ``x_v`` (m)."""
        return kernels.valve_flows(x_v, p1, p2, self._params)

    def derivatives(self, t: float, x: list[float] | tuple[float, ...], u: float) -> tuple[float, ...]:
        """dx/dt of the truth plant at (t, x) under input ``u`` (V), ideal spool x_v = k_i u."""
        return self.derivatives_at_spool(t, x, self._ki * u)

    def derivatives_at_spool(self, t: float, x: list[float] | tuple[float, ...],
                             x_v: float) -> tuple[float, ...]:
        """dx/dt of the 5 arm states at (t, x) with the spool at ``x_v`` (m): eqs. (5)-(9), (19)."""
        q, dq, p1, p2, z = x
        return kernels.derivatives(t, q, dq, p1, p2, z, x_v, self._params)

    # ------------------------------------------------------------------ integration

    def _count_clamps(self, n1: int, n2: int) -> None:
        if n1 or n2:
            counters = self.counters
            counters.pressure_clamps += n1 + n2
            counters.clamped_states["p1_pa"] += n1
            counters.clamped_states["p2_pa"] += n2

    def advance(self, u: float, duration_s: float, substeps: int) -> None:
        """Integrate over ``duration_s`` with ``u`` held (zero-order hold), RK4 at ``substeps``.

        The paper's ideal valve (x_v = k_i u at once); a spool, a delay or a history runs
        :meth:`_advance_extended` instead.
        """
        if self._extended:
            self._advance_extended(u, duration_s, substeps)
            return
        self.u = u
        q, dq, p1, p2, z = self.state
        xv = self._ki * u                                                # eq. (19): x_v = k_i u
        t, q, dq, p1, p2, z, n1, n2 = kernels.rk4_substeps(self.t, q, dq, p1, p2, z, xv,
                                                           duration_s / substeps, substeps,
                                                           self._params)
        self.state = [q, dq, p1, p2, z]
        self.t = t
        self._count_clamps(n1, n2)

    def _advance_extended(self, u: float, duration_s: float, substeps: int) -> None:
        """:meth:`advance` with a transport delay, spool dynamics or a history (see the module).

        With the spool on, RK4 integrates the 7 states (q, dq, P1, P2, z, x_v, x_v') together;
        with it off, the 5 arm states exactly as :meth:`advance` does, at x_v = k_i u_applied.
        """
        self.u = u
        h = duration_s / substeps
        half = 0.5 * h
        t = self.t
        pending = self._pending
        if self._delay_s > 0.0:
            if u != (pending[-1][1] if pending else self.applied_u_v):
                pending.append((t + self._delay_s, u))
            ua = self.applied_u_v
        else:
            ua = u
        ki = self._ki
        params = self._params
        spool_on = self._spool_on
        wn2, c_damp, vmax = self._wn2, self._c_damp, self._vmax
        substep = kernels.rk4_substeps
        spool_substep = kernels.rk4_spool_substep
        xv, vv = self.spool_state
        hist = self.history
        q, dq, p1, p2, z = self.state
        n1 = n2 = 0
        for _ in range(substeps):
            while pending and pending[0][0] <= t + half:
                ua = pending.popleft()[1]
            xc = ki * ua
            if spool_on:
                q, dq, p1, p2, z, xv, vv, c1, c2 = spool_substep(t, q, dq, p1, p2, z, xv, vv, xc, h,
                                                                  wn2, c_damp, vmax, params)
                t += h
            else:
                xv = xc
                t, q, dq, p1, p2, z, c1, c2 = substep(t, q, dq, p1, p2, z, xv, h, 1, params)
            n1 += c1
            n2 += c2
            if hist is not None:
                hist.append((t, q, dq, p1, p2, xv))
                self.history_count += 1
        self.state = [q, dq, p1, p2, z]
        self.t = t
        self.applied_u_v = ua
        self.spool_state = [xv, vv]
        self._count_clamps(n1, n2)

    def acceleration(self) -> float:
        """ddq at the current state under the held input (what an accelerometer would read)."""
        if self._extended:
            return self.derivatives_at_spool(self.t, self.state, self.spool_position_m)[1]
        return self.derivatives(self.t, self.state, self.u)[1]

    @property
    def supply_pressure_pa(self) -> float:
        """The supply pressure Ps the valve sees now [Pa] (the scenario's, unless a fault
        injection lowered it: a supply collapse)."""
        return self._ps

    @supply_pressure_pa.setter
    def supply_pressure_pa(self, value: float) -> None:
        if not (math.isfinite(value) and value > self._pr):
            raise ValueError(f"supply pressure {value!r} Pa must be finite and above the return "
                             f"pressure {self._pr:g} Pa")
        self._ps = float(value)
        self._params = kernels.pack_parameters(self.scenario, self._ps)

    @property
    def mass_kg(self) -> float:
        """The arm's mass now [kg] (the scenario's, unless a load change set another)."""
        return self.scenario.arm.mass_kg

    @property
    def leakage_m3_per_s_pa(self) -> float:
        """The cylinder's internal leakage coefficient C_t now [m^3/(s Pa)]."""
        return self.scenario.truth.leakage_m3_per_s_pa

    def change_truth(self, *, mass_kg: float | None = None, leakage_m3_per_s_pa: float | None = None) -> None:
        """A load change or a leak mid-run (fault injection): the truth plant's mass or C_t from
        now on; the state goes on. Nothing to do when neither changes.

        Raises:
            ValueError: a mass not > 0 or a leakage < 0, or either not finite.
        """
        arm, truth = self.scenario.arm, self.scenario.truth
        mass = arm.mass_kg if mass_kg is None else float(mass_kg)
        leak = truth.leakage_m3_per_s_pa if leakage_m3_per_s_pa is None else float(leakage_m3_per_s_pa)
        if mass == arm.mass_kg and leak == truth.leakage_m3_per_s_pa:
            return
        if not (math.isfinite(mass) and mass > 0.0 and math.isfinite(leak) and leak >= 0.0):
            raise ValueError(f"a truth plant needs a mass > 0 and a leakage >= 0, got {mass!r} kg, {leak!r}")
        self.scenario = dataclasses.replace(
            self.scenario, arm=dataclasses.replace(arm, mass_kg=mass),
            truth=dataclasses.replace(truth, leakage_m3_per_s_pa=leak))
        self._mgl = mass * arm.gravity_m_s2 * arm.l4_m
        self._ct = leak
        self.true_theta = self.scenario.truth.theta(self.scenario.valve)
        self._params = kernels.pack_parameters(self.scenario, self._ps)

    @property
    def spool_position_m(self) -> float:
        """Actual spool position x_v [m] (a CiA 408 valve reports it as 0x6301, spool actual value).

        The spool state with ``[spool] enabled``, else k_i times the applied command.
        """
        if self._spool_on:
            return self.spool_state[0]
        return self._ki * (self.applied_u_v if self._extended else self.u)

    @property
    def spool_velocity_m_s(self) -> float:
        """Spool velocity dx_v/dt [m/s] (0.0 with the ideal spool, which jumps)."""
        return self.spool_state[1] if self._spool_on else 0.0

    @property
    def z(self) -> float:
        """True LuGre bristle state z (rad)."""
        return self.state[4]
