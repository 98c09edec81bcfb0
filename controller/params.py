"""Parameters of the design model, the truth plant and the controllers, as frozen dataclasses.

SI units inside; the unit is in each field name. Every dataclass here is loaded from
TOML through :func:`from_mapping`, which rejects missing keys, unknown keys and
values outside the range declared in the field's metadata, naming the key path.

The canonical "paper" scenario ships as ``controller/scenarios/paper.toml``; it
states the values the paper gives (Section 4) and the ones this project assumes
where the paper is silent (see ``shared/paper/READING-NOTES.md``).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from controller.errors import ConfigError

#: Number of adapted parameters theta = [sigma0, sigma1, sigma1+sigma2, kt*beta, beta, Ct*beta].
N_THETA = 6


def _f(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
       default: Any = dataclasses.MISSING, length: int | None = None,
       choices: tuple[str, ...] | None = None, doc: str = "") -> Any:
    """A dataclass field whose metadata declares its range for :func:`from_mapping`."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices, "length": length, "doc": doc}
    if default is dataclasses.MISSING:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------- arm, cylinder, supply


@dataclass(frozen=True)
class ArmParams:
    """Lifting arm geometry and mass (Fig. 1, eqs. 1-5)."""

    inertia_kg_m2: float = _f(0.0, lo_open=True, doc="J, arm moment of inertia about O")
    mass_kg: float = _f(0.0, lo_open=True, doc="m, arm and load mass")
    gravity_m_s2: float = _f(0.0, doc="g")
    l1_m: float = _f(0.0, lo_open=True, doc="L1 = OO2, pivot to lower cylinder ear")
    l2_m: float = _f(0.0, lo_open=True, doc="L2 = O1O2, cylinder length at x_p = 0")
    l3_m: float = _f(0.0, lo_open=True, doc="L3 = OO1, pivot to upper cylinder ear")
    l4_m: float = _f(0.0, lo_open=True, doc="L4 = OO3, pivot to centre of gravity")
    q0_rad: float = _f(0.0, math.pi, lo_open=True, doc="q0 = angle O1-O-O2 at q = 0 (assumed 30 deg)")
    beta0_rad: float = _f(-math.pi, math.pi, doc="beta0 = angle O1-O-O3 (assumed 0)")
    q_min_rad: float = _f(doc="lower end of the workspace")
    q_max_rad: float = _f(doc="upper end of the workspace")


@dataclass(frozen=True)
class CylinderParams:
    """Double-acting cylinder (eq. 9)."""

    area1_m2: float = _f(0.0, lo_open=True, doc="A1, forward (cap) chamber ram area")
    area2_m2: float = _f(0.0, lo_open=True, doc="A2, return (rod) chamber ram area")
    v01_m3: float = _f(0.0, lo_open=True, doc="V01, forward chamber volume at x_p = 0")
    v02_m3: float = _f(0.0, lo_open=True, doc="V02, return chamber volume at x_p = 0")


@dataclass(frozen=True)
class SupplyParams:
    """Supply and return pressures."""

    supply_pressure_pa: float = _f(0.0, lo_open=True, doc="Ps")
    return_pressure_pa: float = _f(0.0, doc="Pr")


# --------------------------------------------------------------------------- valve


VALVE_MODES = ("backlash", "deadzone")


@dataclass(frozen=True)
class ValveParams:
    """Proportional valve: spool gain, flow gain, backlash/deadzone and input range (eqs. 10-19).

    ``eps_m`` is the paper's epsilon (>= 0) in metres of spool travel; ``mode`` says
    whether it is an underlap ("backlash": eps as printed) or an overlap ("deadzone":
    eps replaced by -eps, Section 2.4). In volts the band is ``eps_m / spool_gain_m_per_v``
    (reading note 5).
    """

    spool_gain_m_per_v: float = _f(0.0, lo_open=True, doc="k_i, x_v = k_i u")
    flow_gain_m2_per_s_sqrt_pa: float = _f(0.0, lo_open=True, doc="k_q of eq. (11)")
    eps_m: float = _f(0.0, doc="backlash (underlap) or deadzone (overlap) width epsilon")
    mode: str = _f(choices=VALVE_MODES, doc="'backlash' or 'deadzone'")
    u_max_v: float = _f(0.0, lo_open=True, doc="command range is [-u_max_v, +u_max_v]")

    @property
    def signed_eps_m(self) -> float:
        """Epsilon as it enters eqs. (14)-(19): +eps for backlash, -eps for deadzone."""
        return self.eps_m if self.mode == "backlash" else -self.eps_m

    @property
    def total_flow_gain(self) -> float:
        """k_t = k_q k_i, flow gain with respect to the input voltage (eq. 19)."""
        return self.flow_gain_m2_per_s_sqrt_pa * self.spool_gain_m_per_v


# --------------------------------------------------------------------------- friction


@dataclass(frozen=True)
class FrictionShape:
    """Shape of the smooth LuGre friction model, N(x2) of eq. (8); known to the controller.

    Reading note 3: fs - fc = 2e-3, fc = 3e-3, c1 = 15, c2 = 1.5, c3 = 900.
    """

    fs_rad: float = _f(0.0, lo_open=True, doc="f_s, normalised stiction level")
    fc_rad: float = _f(0.0, lo_open=True, doc="f_c, normalised Coulomb level")
    c1_s_per_rad: float = _f(0.0, lo_open=True, doc="c1 shape coefficient")
    c2_s_per_rad: float = _f(0.0, lo_open=True, doc="c2 shape coefficient (< c1)")
    c3_s_per_rad: float = _f(0.0, lo_open=True, doc="c3 shape coefficient")


@dataclass(frozen=True)
class TruthParams:
    """Values of the unknown parameters in the truth plant (theta of Section 3.1)."""

    sigma0_nm_per_rad: float = _f(0.0, doc="sigma0, bristle stiffness")
    sigma1_nm_s_per_rad: float = _f(0.0, doc="sigma1, bristle damping")
    sigma2_nm_s_per_rad: float = _f(0.0, doc="sigma2, viscous friction")
    bulk_modulus_pa: float = _f(0.0, lo_open=True, doc="beta, effective bulk modulus")
    leakage_m3_per_s_pa: float = _f(0.0, doc="C_t, internal leakage coefficient")

    def theta(self, valve: ValveParams) -> tuple[float, ...]:
        """theta = [sigma0, sigma1, sigma1 + sigma2, k_t beta, beta, C_t beta] (Section 3.1)."""
        beta = self.bulk_modulus_pa
        return (
            self.sigma0_nm_per_rad,
            self.sigma1_nm_s_per_rad,
            self.sigma1_nm_s_per_rad + self.sigma2_nm_s_per_rad,
            valve.total_flow_gain * beta,
            beta,
            self.leakage_m3_per_s_pa * beta,
        )


@dataclass(frozen=True)
class DisturbanceParams:
    """Disturbance torque d1(t) = amplitude sin(omega t) (Section 4)."""

    amplitude_nm: float = _f(doc="amplitude of d1")
    angular_frequency_rad_s: float = _f(0.0, doc="omega of d1")


@dataclass(frozen=True)
class InitialState:
    """Initial plant state; P1(0) follows from static balance at q(0)."""

    q_rad: float = _f(doc="q(0)")
    p2_pa: float = _f(0.0, doc="P2(0), return chamber")
    z_rad: float = _f(doc="z(0), LuGre bristle state")


# --------------------------------------------------------------------------- sensors and spool (issue 10: the truth side)
#
# What a rig measures and how its valve spool moves. Every key defaults to off or ideal, so a
# scenario without them (the paper's) runs exactly as before. The models are in
# plant_emulator.sensors and plant_emulator.plant.

#: Measurement channels a sensor set can have (the fields of controller.types.Measurement).
SENSOR_CHANNELS = ("q", "dq", "ddq", "p1", "p2", "ps")
#: Channels a rig may lack: an absent channel is NaN in the Measurement (an estimator fills it).
OPTIONAL_CHANNELS = ("dq", "ddq", "ps")

#: 10-90 % rise time of a first-order lag in time constants: t_r = ln(9) tau = 2.197 tau.
RISE_TIME_PER_TAU = math.log(9.0)


@dataclass(frozen=True)
class EncoderParams:
    """Absolute joint encoder (CiA 406 class): resolution, sample instants and latency.

    The encoder latches q at its sample instants k * ``sample_period_s`` (every control
    instant if 0) and the value reaches the controller ``latency_s`` later: at control
    instant t the controller gets q(s), s = the latest sample instant <= t - latency_s.
    """

    resolution_bits: int = _f(0, 32, default=0, doc=(
        "single-turn resolution [bits]; quantisation step 2 pi / 2**bits rad (0 = ideal). "
        "Exclusive with [sensors] angle_step_rad"))
    sample_period_s: float = _f(0.0, 0.1, default=0.0, doc=(
        "encoder's own sample period [s], instants k * sample_period_s from t = 0 "
        "(0 = sampled at t - latency_s for every control instant t)"))
    latency_s: float = _f(0.0, 0.1, default=0.0, doc=(
        "age of the value at the controller [s]: sample instant to control instant (0 = ideal)"))

    @property
    def step_rad(self) -> float:
        """Quantisation step 2 pi / 2**bits [rad] (0.0 = none)."""
        return 2.0 * math.pi / 2 ** self.resolution_bits if self.resolution_bits else 0.0


@dataclass(frozen=True)
class GyroParams:
    """Rate gyro on the arm (the ``dq`` channel): a per-run bias and a latency.

    Its white noise and quantisation are the ``[sensors]`` keys ``rate_noise_rad_s`` (standard
    deviation per sample) and ``rate_step_rad_s``.
    """

    bias_sigma_rad_s: float = _f(0.0, 1.0, default=0.0, doc=(
        "standard deviation of the constant bias drawn once per run from the seed [rad/s] "
        "(0 = no bias)"))
    latency_s: float = _f(0.0, 0.1, default=0.0, doc=(
        "age of the value at the controller [s]: the rate at t - latency_s (0 = ideal)"))


@dataclass(frozen=True)
class PressureTransducerParams:
    """The P1, P2 and Ps transducers (one part type, e.g. HYDAC HDA 4700 class).

    Each transducer draws its own offset and gain error once per run from the seed, uniform in
    +-accuracy_fs/2 * full_scale_pa and +-accuracy_fs/2, so its static error
    |offset + gain_error * p| stays within accuracy_fs * full_scale_pa over 0..full scale.
    Its sensing element is a first-order lag of time constant tau = rise_time_s / ln(9)
    (10-90 % rise time t_r = 2.197 tau). White noise and quantisation are the ``[sensors]``
    keys ``pressure_noise_pa`` and ``pressure_step_pa``.
    """

    full_scale_pa: float = _f(0.0, default=0.0, doc=(
        "full scale [Pa], the scale of accuracy_fs; >= the supply pressure (0 = not given)"))
    accuracy_fs: float = _f(0.0, 0.1, default=0.0, doc=(
        "accuracy class as a fraction of full scale (0.0025 = 0.25 % FS; 0 = ideal)"))
    rise_time_s: float = _f(0.0, 1.0, default=0.0, doc=(
        "10-90 % rise time of the sensing element's first-order lag [s] (0 = no lag)"))

    @property
    def time_constant_s(self) -> float:
        """tau = t_r / ln(9) of the first-order lag [s] (0.0 = no lag)."""
        return self.rise_time_s / RISE_TIME_PER_TAU


@dataclass(frozen=True)
class SensorParams:
    """Sensor models: which channels exist, their noise, quantisation and devices.

    The flat keys are white noise standard deviations per sample and quantisation steps
    (0 = ideal); the sub-tables describe the devices. The default is the paper's ideal set.
    """

    angle_noise_rad: float = _f(0.0, default=0.0, doc="q white noise, standard deviation [rad]")
    angle_step_rad: float = _f(0.0, default=0.0, doc="q quantisation step [rad] (0 = ideal)")
    rate_noise_rad_s: float = _f(0.0, default=0.0, doc="dq white noise, standard deviation [rad/s]")
    rate_step_rad_s: float = _f(0.0, default=0.0, doc="dq quantisation step [rad/s]")
    accel_noise_rad_s2: float = _f(0.0, default=0.0, doc="ddq white noise, standard deviation [rad/s^2]")
    accel_step_rad_s2: float = _f(0.0, default=0.0, doc="ddq quantisation step [rad/s^2]")
    pressure_noise_pa: float = _f(0.0, default=0.0, doc="P1, P2, Ps white noise, standard deviation [Pa]")
    pressure_step_pa: float = _f(0.0, default=0.0, doc="P1, P2, Ps quantisation step [Pa]")
    seed: int = _f(0, default=0, doc="seed of every random draw of the sensor models")
    channels: tuple[str, ...] = _f(choices=SENSOR_CHANNELS, default=SENSOR_CHANNELS, doc=(
        "channels the rig has, of 'q', 'dq', 'ddq', 'p1', 'p2', 'ps'; 'q', 'p1' and 'p2' are "
        "required; an absent one is NaN in the Measurement"))
    encoder: EncoderParams = field(default_factory=EncoderParams)
    gyro: GyroParams = field(default_factory=GyroParams)
    pressure: PressureTransducerParams = field(default_factory=PressureTransducerParams)

    @property
    def history_s(self) -> float:
        """How far back [s] the sensor model reads the plant's sub-step history (0 = only now)."""
        enc = self.encoder
        return max(enc.latency_s + enc.sample_period_s, self.gyro.latency_s)

    @property
    def needs_history(self) -> bool:
        """Whether the sensor model reads the plant's sub-step history (a latency or a lag)."""
        return self.history_s > 0.0 or self.pressure.rise_time_s > 0.0


@dataclass(frozen=True)
class SpoolParams:
    """Valve spool dynamics of the truth plant: x_v follows its command k_i u late and lagged.

    With ``enabled`` the spool position x_v is a second-order lag of the commanded position
    x_c = k_i u (eq. 19's x_v = k_i u only in steady state):
    x_v'' = omega_n^2 (x_c - x_v) - 2 zeta omega_n x_v', |x_v'| <= max_rate_m_s.
    The command reaches the valve ``transport_delay_periods`` control periods late, with or
    without the dynamics. The defaults (disabled, no delay) are the paper's ideal valve.
    """

    enabled: bool = _f(default=False, doc="second-order spool dynamics on (false: x_v = k_i u)")
    natural_frequency_hz: float = _f(0.0, 1.0e4, lo_open=True, default=50.0, doc=(
        "f_n = omega_n / (2 pi) of the spool's second-order lag [Hz]"))
    damping_ratio: float = _f(0.0, 10.0, lo_open=True, default=0.7, doc="zeta of the second-order lag")
    max_rate_m_s: float = _f(0.0, default=0.0, doc=(
        "stroke-rate limit |dx_v/dt| [m/s] (0 = unlimited)"))
    transport_delay_periods: int = _f(0, 1000, default=0, doc=(
        "whole control periods between a command and the valve acting on it (0 = none)"))

    @property
    def active(self) -> bool:
        """Whether the plant leaves the ideal valve (dynamics on or a delay)."""
        return self.enabled or self.transport_delay_periods > 0


#: Largest omega_n h (h = the plant's RK4 sub-step) accepted for the spool (RK4 accuracy).
MAX_SPOOL_OMEGA_H = 0.5


def _validate_sensors_and_spool(obj: Any, where: str) -> None:
    """Field relations of the sensor and spool tables (called from :func:`_validate_relations`)."""
    if isinstance(obj, SensorParams):
        if len(set(obj.channels)) != len(obj.channels):
            raise ConfigError(f"{where}.channels: repeated channel in {list(obj.channels)}")
        missing = [c for c in SENSOR_CHANNELS if c not in OPTIONAL_CHANNELS and c not in obj.channels]
        if missing:
            raise ConfigError(f"{where}.channels: {missing} required (only {list(OPTIONAL_CHANNELS)} "
                              f"may be absent), got {list(obj.channels)}")
        if obj.encoder.resolution_bits and obj.angle_step_rad:
            raise ConfigError(f"{where}.encoder.resolution_bits: set together with angle_step_rad; "
                              f"give the angle's quantisation once")
        if "dq" not in obj.channels and (obj.gyro != GyroParams() or obj.rate_noise_rad_s
                                         or obj.rate_step_rad_s):
            raise ConfigError(f"{where}.gyro: rate sensor keys set but 'dq' is not in channels")
        if "ddq" not in obj.channels and (obj.accel_noise_rad_s2 or obj.accel_step_rad_s2):
            raise ConfigError(f"{where}.accel_noise_rad_s2: accelerometer keys set but 'ddq' is not "
                              f"in channels")
    if isinstance(obj, PressureTransducerParams) and obj.accuracy_fs and not obj.full_scale_pa:
        raise ConfigError(f"{where}.full_scale_pa: must be > 0 when accuracy_fs is set")


def _validate_truth_side(scenario: "Scenario", source: str) -> None:
    """Relations of the sensor and spool tables with the rest of the scenario."""
    fs = scenario.sensors.pressure.full_scale_pa
    if fs and fs < scenario.supply.supply_pressure_pa:
        raise ConfigError(f"{source}: [sensors.pressure] full_scale_pa = {fs:g} is below the supply "
                          f"pressure {scenario.supply.supply_pressure_pa:g}")
    spool = scenario.spool
    if spool.enabled:
        h = scenario.timing.control_period_s / scenario.timing.plant_substeps
        omega_h = 2.0 * math.pi * spool.natural_frequency_hz * h
        if omega_h > MAX_SPOOL_OMEGA_H:
            raise ConfigError(f"{source}: [spool] natural_frequency_hz = {spool.natural_frequency_hz:g}: "
                              f"omega_n h = {omega_h:.3g} > {MAX_SPOOL_OMEGA_H} at the plant sub-step "
                              f"h = {h:g} s; raise [timing] plant_substeps")


# --------------------------------------------------------------------------- timing


@dataclass(frozen=True)
class TimingParams:
    """Control period and plant integration."""

    control_period_s: float = _f(0.0, 0.1, lo_open=True, doc="controller sample time (paper: 0.5 ms)")
    plant_substeps: int = _f(4, 1000, doc="RK4 sub-steps per control period (>= 4)")


# --------------------------------------------------------------------------- controllers


@dataclass(frozen=True)
class RobustTerms:
    """Nonlinear robust feedback terms alpha_2s2 (eq. 36) and u_s2 (eq. 42).

    Off in the paper scenario: Remark 3 uses large linear gains instead (reading note 8).
    """

    enabled: bool = _f(default=False)
    eps2: float = _f(0.0, lo_open=True, default=1.0, doc="epsilon_2 of eq. (36)")
    eps3: float = _f(0.0, lo_open=True, default=1.0, doc="epsilon_3 of eq. (42)")
    delta1: float = _f(0.0, default=0.0, doc="delta_1, bound of |D1| (Pa)")
    delta2: float = _f(0.0, default=0.0, doc="delta_2, bound of |D2| (Pa/s)")


@dataclass(frozen=True)
class DisturbanceAdaptation:
    """Beyond the paper: the lumped disturbances of eq. (20) adapted as two more parameters.

    Yao's ARC (Yao, Bu, Reedy, Chiu, IEEE/ASME TMech 5(1), 2000) adapts the nominal value of
    the lumped modelling error of each channel with the other parameters; the paper leaves it
    to the robust feedback. Here D1n (in Pa of load pressure: the mechanical channel, eq. 34:
    the disturbance d1, friction and inertia errors) and D2n (in Pa/s: the pressure channel,
    eq. 40: flow-gain, bulk-modulus and leakage errors) are adapted with the projection of
    eq. (24) into [-max, max] by the rules theta7_hat' = gamma_d1n e2 and theta8_hat' = gamma_d2n e3
    (the regressors of the two channels, phi2 and phi3, each extended by 1). A slowly varying
    disturbance is then followed like an integral action follows it, so the gains k1..k3 need
    not be high: what lets them stay below a real valve's bandwidth. 0 (the default) turns a
    channel off: the paper's law, unchanged.
    """

    gamma_d1n_pa_per_rad: float = _f(0.0, default=0.0, doc=(
        "rate of D1n_hat per e2 [Pa/s per rad/s = Pa/rad] (0: off, the paper)"))
    d1n_max_pa: float = _f(0.0, default=5.0e6, doc="|D1n_hat| <= d1n_max_pa (projection, eq. 24)")
    gamma_d2n_per_s2: float = _f(0.0, default=0.0, doc=(
        "rate of D2n_hat per e3 [Pa/s^2 per Pa = 1/s^2] (0: off, the paper)"))
    d2n_max_pa_per_s: float = _f(0.0, default=5.0e7, doc="|D2n_hat| <= d2n_max_pa_per_s")

    @property
    def active(self) -> bool:
        """Whether either channel adapts."""
        return self.gamma_d1n_pa_per_rad > 0.0 or self.gamma_d2n_per_s2 > 0.0


#: The law's valve model ([arc.valve] model): the paper's static valve, or a spool that lags.
VALVE_MODELS = ("static", "second_order")


@dataclass(frozen=True)
class ValveModelParams:
    """The valve as the law designs for it ([arc.valve]; beyond the paper, which has x_v = k_i u).

    ``model = "second_order"`` selects the valve-aware law (:mod:`controller.valve_aware`):
    the spool x_v'' = omega_n^2 (k_i u(t - tau) - x_v) - 2 zeta omega_n x_v' becomes a step of
    the backstepping, with the delay tau = ``transport_delay_periods`` control periods. These
    are the law's beliefs; the truth's valve is ``[spool]``, so a run can give the truth
    another valve than the law was designed for. "static" (the default) is the paper's law.
    """

    model: str = _f(choices=VALVE_MODELS, default="static", doc=(
        "'static': x_v = k_i u (eq. 19, the paper); 'second_order': the valve-aware law"))
    natural_frequency_hz: float = _f(0.0, 1.0e4, lo_open=True, default=50.0, doc=(
        "f_n of the law's spool model [Hz] (the catalogue's -90 deg frequency)"))
    damping_ratio: float = _f(0.0, 10.0, lo_open=True, default=0.7, doc="zeta of the law's spool model")
    transport_delay_periods: int = _f(0, 100, default=0, doc=(
        "control periods between a command and the valve acting on it, as the law predicts them"))
    max_rate_m_s: float = _f(0.0, default=0.0, doc=(
        "the spool's stroke-rate limit the command filter respects [m/s] (0: none)"))
    filter_frequency_hz: float = _f(0.0, 1.0e4, default=0.0, doc=(
        "natural frequency of the command filter that turns the flow law's x_vd into the spool "
        "command [Hz]; the spool law inverts the spool model up to it (0: the spool's own f_n, "
        "no inversion boost)"))
    filter_damping: float = _f(0.0, 10.0, lo_open=True, default=1.0, doc="damping of the command filter")
    spool_observer_hz: float = _f(0.0, 1.0e4, default=100.0, doc=(
        "bandwidth of the spool observer's correction by a measured spool position [Hz] "
        "(0: the model alone, even where the valve reports x_v)"))
    spool_feedback: float = _f(0.0, 10.0, default=0.0, doc=(
        "proportional correction of the predicted spool error in the spool law (0: inversion only)"))
    prediction_substeps: int = _f(1, 100, default=1, doc="Euler sub-steps per period of the delay predictor")

    @property
    def dynamic(self) -> bool:
        """Whether the law models the spool (the valve-aware law)."""
        return self.model != "static"


@dataclass(frozen=True)
class ArcParams:
    """Gains, bounds and adaptation rates of the adaptive robust controller (Section 4)."""

    k1_per_s: float = _f(0.0, lo_open=True, doc="k1 of eq. (31)")
    k2_pa_s_per_rad: float = _f(0.0, lo_open=True, doc="k2 of eq. (33)")
    k3_per_s: float = _f(0.0, lo_open=True, doc="k3 of eq. (39)")
    theta_hat0: tuple[float, ...] = _f(length=N_THETA, doc="theta_hat(0)")
    theta_min: tuple[float, ...] = _f(length=N_THETA, doc="theta_min of eq. (21)")
    theta_max: tuple[float, ...] = _f(length=N_THETA, doc="theta_max of eq. (21)")
    gamma_rates: tuple[float, ...] = _f(length=N_THETA, doc="diagonal of Gamma, eq. (25)")
    gamma1: float = _f(0.0, doc="gamma_1 learning gain, eq. (45)")
    gamma2: float = _f(0.0, doc="gamma_2 learning gain, eq. (45)")
    z_min_rad: float = _f(doc="z_min of eq. (28)")
    z_max_rad: float = _f(doc="z_max of eq. (28)")
    z_hat0_rad: float = _f(doc="z1_hat(0) = z2_hat(0)")
    nominal_flow_gain_m2_per_s_sqrt_pa: float = _f(
        0.0, lo_open=True, doc="k_q the controller uses in W2, W4 (eq. 15, 18); catalogue value")
    robust: RobustTerms = field(default_factory=RobustTerms)
    disturbance: DisturbanceAdaptation = field(default_factory=DisturbanceAdaptation)
    """Beyond the paper: the lumped disturbances adapted (default: off)."""
    valve: ValveModelParams = field(default_factory=ValveModelParams)
    """Beyond the paper: the valve the law designs for (default: the paper's static valve)."""


@dataclass(frozen=True)
class PidParams:
    """PID baseline as an integrator would deploy it (see README, 'PID baseline')."""

    kp_v_per_rad: float = _f(0.0, doc="proportional gain")
    ki_v_per_rad_s: float = _f(0.0, doc="integral gain")
    kd_v_s_per_rad: float = _f(0.0, doc="derivative gain on the measured rate error")
    kff_v_s_per_rad: float = _f(0.0, doc="velocity feed-forward gain on dq_d")
    integrator_limit_v: float = _f(0.0, doc="clamp of the integral term's contribution")


@dataclass(frozen=True)
class StartParams:
    """How a controller starts when it is activated away from its trajectory (bumpless start).

    At its first step a controller whose arm is not on x_1d(t0) tracks a reference that
    starts at the measured angle and blends into the trajectory
    (:func:`controller.trajectory.start_from`). The paper's runs start on the trajectory,
    so this never acts there.
    """

    blend_s: float = _f(0.0, default=0.5, doc="length of the blend into the trajectory (s); 0: none")


# --------------------------------------------------------------------------- study


@dataclass(frozen=True)
class TrajectoryParams:
    """q_d(t) = A (1 - cos(omega t)) (1 - exp(-lambda t)) (Section 4, Cases 1 and 2)."""

    amplitude_rad: float = _f(doc="A")
    omega_rad_s: float = _f(0.0, lo_open=True, doc="omega")
    ramp_rate_per_s: float = _f(0.0, doc="lambda of the start-up ramp")


@dataclass(frozen=True)
class StudyCase:
    """One case: a trajectory (the paper's, or a motion file) and the valve widths it is run at."""

    name: str = _f()
    eps_m: tuple[float, ...] = _f(doc="valve epsilons to run")
    valve_mode: str = _f(choices=VALVE_MODES)
    duration_s: float = _f(0.0, lo_open=True)
    trajectory: TrajectoryParams | None = _f(default=None, doc="the paper's q_d (Section 4)")
    motion: str = _f(default="", doc=(
        "instead of trajectory: a motion file, a .csv table or a .toml sequence "
        "(hil/loops/motion_files.py), relative to the scenario file"))


@dataclass(frozen=True)
class SweepParams:
    """Beyond the paper: tracking error against epsilon for the ARC variants."""

    case: str = _f(doc="name of the study case whose trajectory is used")
    eps_m: tuple[float, ...] = _f()
    valve_modes: tuple[str, ...] = _f()
    duration_s: float = _f(0.0, lo_open=True)


# --------------------------------------------------------------------------- estimation (issue 10)
# Kept apart from the sensor section on purpose: the truth-side sensor models are another
# change. These are the *controller's* design assumptions (what the datasheets say), which
# may differ from the truth the emulator simulates.

#: Estimators of the unmeasured rate and acceleration (controller/estimation.py).
ESTIMATION_METHODS = ("none", "difference", "kalman", "eso", "levant", "savgol")
#: Where the estimator's model acceleration (eq. 5 from the measured pressures) takes theta, z.
ACCELERATION_MODELS = ("none", "nominal", "adaptive")
#: What fills ddq: the estimator's own estimate, or the model acceleration alone (Yao 2000).
DDQ_SOURCES = ("estimator", "model")


@dataclass(frozen=True)
class EstimationParams:
    """What the controller estimates when the rig does not measure dq and ddq (``[estimation]``).

    Absent, or ``method = "none"``: the measured channels are used as they are (the paper
    scenario). Otherwise :func:`controller.registry.make_controller` puts the estimator of
    :mod:`controller.estimation` in front of the law; it fills the channels that arrive as
    NaN. The linear estimators' gains are computed from ``encoder_bits``, ``angle_noise_rad``,
    ``pressure_noise_pa`` and ``jerk_rms_rad_s3`` (Kalman: steady-state Riccati solution).
    """

    method: str = _f(choices=ESTIMATION_METHODS, default="none",
                     doc="estimator of dq, ddq; 'none' leaves the measurement as it is")
    acceleration_model: str = _f(
        choices=ACCELERATION_MODELS, default="none",
        doc="eq. (5) from P1, P2 as the estimator's input: theta_hat0 and a LuGre bristle "
            "observer ('nominal'), or the wrapped ARC's theta_hat, z_hat ('adaptive')")
    ddq_from: str = _f(choices=DDQ_SOURCES, default="estimator",
                       doc="'model': ddq is the model acceleration alone (Yao et al. 2000)")
    encoder_bits: int = _f(0, 40, default=0,
                           doc="absolute encoder resolution, counts = 2**bits per turn (0: not set)")
    angle_noise_rad: float = _f(0.0, default=0.0, doc="white noise on q beyond quantisation (std)")
    pressure_noise_pa: float = _f(0.0, default=0.0, doc="white noise on P1, P2 (std)")
    jerk_rms_rad_s3: float = _f(0.0, lo_open=True, default=1.0,
                                doc="RMS rate of change of what the estimator's model leaves out "
                                    "(the residual acceleration, or ddq itself without a model): "
                                    "the Kalman filter's process noise, the ESO's bandwidth")
    jerk_max_rad_s3: float = _f(0.0, lo_open=True, default=1.0,
                                doc="bound of the same (the Levant differentiator's constant L)")
    savgol_window_s: float = _f(0.0, lo_open=True, default=0.01,
                                doc="causal Savitzky-Golay window length")
    savgol_order: int = _f(2, 5, default=2, doc="causal Savitzky-Golay polynomial order")
    pressure_observer_hz: float = _f(0.0, 1.0e4, default=0.0, doc=(
        "bandwidth of a model-based observer of P1 and P2 (eq. 9 with the spool position and "
        "the law's theta_hat, each chamber with an extended state for what the model leaves out) "
        "whose estimates replace the measured pressures [Hz] (0: the measured pressures)"))
    rate_margin: float = _f(1.0, default=2.0,
                            doc="a jump of q above rate_margin * (the valve's full-flow rate) * dt "
                                "plus jump_margin_counts counts is refused")
    jump_margin_counts: float = _f(0.0, default=4.0, doc="counts allowed on top of the rate bound")


@dataclass(frozen=True)
class Scenario:
    """Everything needed to run the closed loop: plant truth, design model, controllers, study."""

    name: str
    timing: TimingParams
    arm: ArmParams
    cylinder: CylinderParams
    supply: SupplyParams
    valve: ValveParams
    friction: FrictionShape
    truth: TruthParams
    disturbance: DisturbanceParams
    initial: InitialState
    sensors: SensorParams
    arc: ArcParams
    pid: PidParams
    cases: tuple[StudyCase, ...]
    sweep: SweepParams
    start: StartParams = field(default_factory=StartParams)
    spool: SpoolParams = field(default_factory=SpoolParams)
    """The truth valve's spool dynamics (default: the ideal valve of eq. 19)."""
    estimation: EstimationParams = field(default_factory=EstimationParams)
    """The estimator in front of the law (default: none, the paper's measured dq and ddq)."""

    def case(self, name: str) -> StudyCase:
        """The study case called ``name``; raises ConfigError if there is none."""
        for case in self.cases:
            if case.name == name:
                return case
        raise ConfigError(f"scenario {self.name!r} has no case {name!r}; it has "
                          f"{[c.name for c in self.cases]}")

    def with_valve(self, eps_m: float, mode: str) -> "Scenario":
        """A copy whose truth valve has width ``eps_m`` in ``mode``."""
        return dataclasses.replace(self, valve=dataclasses.replace(self.valve, eps_m=eps_m, mode=mode))


# --------------------------------------------------------------------------- loading


def _check_number(value: Any, meta: Mapping[str, Any], where: str) -> None:
    if not math.isfinite(value):
        raise ConfigError(f"{where}: must be finite, got {value!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
        op = ">" if meta.get("lo_open") else ">="
        raise ConfigError(f"{where}: must be {op} {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise ConfigError(f"{where}: must be <= {hi}, got {value!r}")


def _convert(tp: Any, value: Any, meta: Mapping[str, Any], where: str) -> Any:
    args = typing.get_args(tp)
    if type(None) in args and len(args) == 2:                  # X | None: a given value is an X
        tp = next(a for a in args if a is not type(None))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return from_mapping(tp, value, where)
    origin = typing.get_origin(tp)
    if origin is tuple:
        (item_tp, _ellipsis) = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected an array, got {value!r}")
        length = meta.get("length")
        if length is not None and len(value) != length:
            raise ConfigError(f"{where}: expected {length} values, got {len(value)}")
        return tuple(_convert(item_tp, v, meta, f"{where}[{i}]") for i, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        _check_number(value, meta, where)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        _check_number(value, meta, where)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"{where}: must be one of {list(choices)}, got {value!r}")
        return value
    raise TypeError(f"unsupported parameter type {tp!r} at {where}")  # pragma: no cover


def from_mapping(cls: type, mapping: Mapping[str, Any], where: str = "") -> Any:
    """Build the frozen dataclass ``cls`` from ``mapping`` (e.g. a parsed TOML table).

    Raises:
        ConfigError: a key is missing or unknown, or a value has the wrong type or
            lies outside the field's declared range; the message names the key path.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise ConfigError(f"{where or cls.__name__}: unknown key(s) {unknown}; "
                          f"expected {sorted(fields)}")
    kwargs = {}
    for name, fld in fields.items():
        key_path = f"{where}.{name}" if where else name
        if name not in mapping:
            if fld.default is not dataclasses.MISSING or fld.default_factory is not dataclasses.MISSING:
                continue
            raise ConfigError(f"{key_path}: missing")
        kwargs[name] = _convert(hints[name], mapping[name], fld.metadata, key_path)
    obj = cls(**kwargs)
    _validate_relations(obj, where or cls.__name__)
    return obj


def _validate_relations(obj: Any, where: str) -> None:
    """Checks that involve more than one field."""
    if isinstance(obj, ArmParams) and not obj.q_min_rad < obj.q_max_rad:
        raise ConfigError(f"{where}: q_min_rad must be < q_max_rad")
    if isinstance(obj, SupplyParams) and not obj.return_pressure_pa < obj.supply_pressure_pa:
        raise ConfigError(f"{where}: return_pressure_pa must be < supply_pressure_pa")
    if isinstance(obj, FrictionShape):
        if not obj.fc_rad < obj.fs_rad:
            raise ConfigError(f"{where}: fc_rad must be < fs_rad")
        if not obj.c2_s_per_rad < obj.c1_s_per_rad:
            raise ConfigError(f"{where}: c2_s_per_rad must be < c1_s_per_rad")
    if isinstance(obj, ArcParams):
        for i, (lo, x0, hi, g) in enumerate(zip(obj.theta_min, obj.theta_hat0, obj.theta_max,
                                                obj.gamma_rates)):
            if not lo <= x0 <= hi:
                raise ConfigError(f"{where}.theta_hat0[{i}]: {x0} lies outside "
                                  f"[theta_min, theta_max] = [{lo}, {hi}]")
            if g < 0:
                raise ConfigError(f"{where}.gamma_rates[{i}]: must be >= 0, got {g}")
        if not obj.theta_min[3] > 0:
            raise ConfigError(f"{where}.theta_min[3]: theta_4min must be > 0 (it divides u_s, eq. 39)")
        if not obj.z_min_rad <= obj.z_hat0_rad <= obj.z_max_rad:
            raise ConfigError(f"{where}.z_hat0_rad: must lie in [z_min_rad, z_max_rad]")
    if isinstance(obj, StudyCase) and (obj.trajectory is None) == (not obj.motion):
        raise ConfigError(f"{where}: give exactly one of trajectory and motion")
    if isinstance(obj, TimingParams) and obj.plant_substeps < 4:
        raise ConfigError(f"{where}.plant_substeps: must be >= 4")
    _validate_sensors_and_spool(obj, where)
    if isinstance(obj, EstimationParams):
        _validate_estimation(obj, where)


def _validate_estimation(est: "EstimationParams", where: str) -> None:
    """The [estimation] keys that only make sense together (issue 10)."""
    if est.method == "none":
        if est.pressure_observer_hz:
            raise ConfigError(f"{where}.pressure_observer_hz: the pressure observer is part of the "
                              f"estimator; give a method other than 'none'")
        return
    if est.encoder_bits == 0:
        raise ConfigError(f"{where}.encoder_bits: required when method is {est.method!r} "
                          f"(the estimator's noise model is tied to the encoder resolution)")
    if est.ddq_from == "model" and est.acceleration_model == "none":
        raise ConfigError(f"{where}.ddq_from: 'model' needs acceleration_model 'nominal' or "
                          f"'adaptive', got 'none'")


def load_scenario_mapping(data: Mapping[str, Any], source: str = "<mapping>",
                          base_dir: Path | None = None) -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML document (see ``scenarios/paper.toml``);
    a case's relative ``motion`` path is taken relative to ``base_dir`` (default: as given)."""
    data = dict(data)
    if base_dir is not None:
        data = with_motion_paths_resolved(data, base_dir)
    required = ["scenario", "timing", "arm", "cylinder", "supply", "valve", "friction", "truth",
                "disturbance", "initial", "arc", "pid", "case", "sweep"]
    optional = ["sensors", "start", "spool", "estimation"]
    unknown = sorted(set(data) - set(required) - set(optional))
    if unknown:
        raise ConfigError(f"{source}: unknown table(s) {unknown}; expected {required + optional}")
    missing = [k for k in required if k not in data]
    if missing:
        raise ConfigError(f"{source}: missing table(s) {missing}")
    scenario_table = data["scenario"]
    if not isinstance(scenario_table, Mapping) or set(scenario_table) != {"name"} \
            or not isinstance(scenario_table["name"], str):
        raise ConfigError(f"{source}: [scenario] must hold exactly one string key 'name'")
    raw_cases = data["case"]
    if not isinstance(raw_cases, list) or not raw_cases:
        raise ConfigError(f"{source}: expected at least one [[case]] table")

    def sub(cls: type, key: str) -> Any:
        return _convert(cls, data.get(key, {}), {}, f"{source}: [{key}]")

    cases = tuple(_convert(StudyCase, c, {}, f"{source}: [[case]] #{i + 1}")
                  for i, c in enumerate(raw_cases))
    names = [c.name for c in cases]
    if len(set(names)) != len(names):
        raise ConfigError(f"{source}: [[case]] names must be unique, got {names}")
    scenario = Scenario(
        name=scenario_table["name"],
        timing=sub(TimingParams, "timing"),
        arm=sub(ArmParams, "arm"),
        cylinder=sub(CylinderParams, "cylinder"),
        supply=sub(SupplyParams, "supply"),
        valve=sub(ValveParams, "valve"),
        friction=sub(FrictionShape, "friction"),
        truth=sub(TruthParams, "truth"),
        disturbance=sub(DisturbanceParams, "disturbance"),
        initial=sub(InitialState, "initial"),
        sensors=sub(SensorParams, "sensors"),
        arc=sub(ArcParams, "arc"),
        pid=sub(PidParams, "pid"),
        cases=cases,
        sweep=sub(SweepParams, "sweep"),
        start=sub(StartParams, "start"),
        spool=sub(SpoolParams, "spool"),
        estimation=sub(EstimationParams, "estimation"),
    )
    _validate_truth_side(scenario, source)
    scenario.case(scenario.sweep.case)  # raises if the sweep names no case
    for mode in scenario.sweep.valve_modes:
        if mode not in VALVE_MODES:
            raise ConfigError(f"{source}: [sweep] valve_modes: {mode!r} is not one of {list(VALVE_MODES)}")
    return scenario


def load_scenario(path: str | Path) -> Scenario:
    """Load a scenario TOML file.

    Raises:
        ConfigError: the file cannot be read, is not valid TOML, or fails validation.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read scenario file {path}: {exc.strerror}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    return load_scenario_mapping(data, str(path), base_dir=path.resolve().parent)


def with_motion_paths_resolved(data: Mapping[str, Any], base_dir: Path) -> dict[str, Any]:
    """``data`` (a parsed scenario) with each case's relative ``motion`` path made absolute
    against ``base_dir`` (the scenario file's directory)."""
    data = dict(data)
    cases = data.get("case")
    if isinstance(cases, list):
        data["case"] = [
            {**c, "motion": str((Path(base_dir) / c["motion"]).resolve())}
            if isinstance(c, Mapping) and isinstance(c.get("motion"), str) and c["motion"]
            and not Path(c["motion"]).is_absolute() else c
            for c in cases]
    return data


def paper_scenario_path() -> Path:
    """Path of the canonical paper scenario shipped with the package."""
    return Path(str(resources.files("controller") / "scenarios" / "paper.toml"))


def load_paper_scenario() -> Scenario:
    """The canonical paper scenario (Section 4 plus this project's documented assumptions)."""
    return load_scenario(paper_scenario_path())


def scenario_toml(mapping: Mapping[str, Any]) -> str:
    """A parsed scenario back as TOML text (tables of numbers, strings, booleans and arrays of
    them, and the [[case]] array): what :func:`load_scenario_mapping` reads."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        return repr(v)

    lines = []
    for table, content in mapping.items():
        if table == "case":
            for case in content:
                lines += ["", "[[case]]"] + [f"{k} = {value(v)}" for k, v in case.items()]
            continue
        lines += ["", f"[{table}]"]
        nested = {k: v for k, v in content.items() if isinstance(v, dict)}
        lines += [f"{k} = {value(v)}" for k, v in content.items() if not isinstance(v, dict)]
        for k, v in nested.items():
            lines += ["", f"[{table}.{k}]"] + [f"{kk} = {value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines).lstrip() + "\n"
