"""The law's spool model: its exact discretisation, the observer's poles, the delay line, the
command filter's limits and the spool's inverse (controller/valve.py)."""

import math

import numpy as np
import pytest

from controller.errors import ConfigError
from controller.valve import (
    CommandFilter,
    SpoolObserver,
    discrete_second_order,
    spool_command,
)

K_I, T = 1.0e-4, 1.0e-3


def _rk4_second_order(omega, zeta, x, v, r, h, n):
    def f(x, v):
        return v, omega * omega * (r - x) - 2.0 * zeta * omega * v
    for _ in range(n):
        k1 = f(x, v)
        k2 = f(x + 0.5 * h * k1[0], v + 0.5 * h * k1[1])
        k3 = f(x + 0.5 * h * k2[0], v + 0.5 * h * k2[1])
        k4 = f(x + h * k3[0], v + h * k3[1])
        x += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return x, v


@pytest.mark.parametrize("f_hz, zeta", [(25.0, 0.5), (50.0, 0.7), (100.0, 1.0)])
def test_the_discretisation_is_the_ode_over_a_period(f_hz, zeta):
    omega = 2 * math.pi * f_hz
    (p11, p12, p21, p22), (g1, g2) = discrete_second_order(omega, zeta, T)
    x, v, r = 0.3e-3, -0.02, 0.8e-3
    exact = _rk4_second_order(omega, zeta, x, v, r, T / 2000, 2000)
    assert p11 * x + p12 * v + g1 * r == pytest.approx(exact[0], rel=1e-9, abs=1e-15)
    assert p21 * x + p22 * v + g2 * r == pytest.approx(exact[1], rel=1e-9, abs=1e-12)


def test_a_bad_model_is_a_config_error():
    with pytest.raises(ConfigError, match="positive and finite"):
        discrete_second_order(-1.0, 0.7, T)


def test_the_predicted_spool_is_the_delay_line_played_out():
    """A command acts d periods after it is sent: predicted() at step k is where the spool will
    be at t(k + d) under the commands in flight, which is where advance() then gets to."""
    d = 2
    obs = SpoolObserver(K_I, 50.0, 0.7, d, T)
    commands = [0.0, 2.0, -1.0, 3.0, 3.0, 0.5, -2.0, 0.0]
    predictions = []
    for k, u in enumerate(commands):
        if k:
            obs.advance()
        predictions.append(obs.predicted()[-1])
        obs.push(u)
    # an independent run of the same spool with the command delayed by d periods
    phi, gamma = discrete_second_order(obs.omega_rad_s, 0.7, T)
    x = v = 0.0
    applied = [0.0] * d + commands
    states = [(x, v)]
    for u in applied[:len(commands) + d]:
        x, v = phi[0] * x + phi[1] * v + gamma[0] * K_I * u, phi[2] * x + phi[3] * v + gamma[1] * K_I * u
        states.append((x, v))
    for k, p in enumerate(predictions):
        assert p == pytest.approx(states[k + d], abs=1e-15)


def test_a_measured_spool_corrects_the_model_to_no_error():
    obs = SpoolObserver(K_I, 50.0, 0.7, 1, T, correction_hz=100.0)
    for _ in range(50):                        # the valve sits at 0.2 mm (a null shift), the model at 0
        obs.advance()
        obs.correct(0.2e-3)
        obs.push(0.0)
    assert obs.x_m == pytest.approx(0.2e-3, rel=1e-6) and obs.measured
    assert obs.predicted()[-1][0] == pytest.approx(0.2e-3, rel=1e-6)   # the offset carried ahead
    obs.correct(math.nan)
    assert not obs.measured


def test_the_command_filter_keeps_to_the_stroke_and_the_rate():
    stroke, rate = 1.0e-3, 0.154
    cf = CommandFilter(150.0, 1.0, T, stroke, rate)
    out = [cf.update(5e-3) for _ in range(200)]          # far beyond the stroke
    assert max(abs(o.v) for o in out) <= rate + 1e-15
    assert out[-1].x == pytest.approx(stroke, rel=1e-6)
    assert all(abs(o.x) <= stroke + 1e-12 for o in out)


def _lag_s(x, ref):
    """The time shift (s) of ``x`` behind ``ref`` that fits best (to a tenth of a period)."""
    t = np.arange(len(ref)) * T
    shifts = np.arange(0.0, 10.0 * T, 0.1 * T)
    errors = [np.mean((x[200:] - np.interp(t[200:] - s, t, ref)) ** 2) for s in shifts]
    return shifts[int(np.argmin(errors))]


def test_the_spool_follows_the_filtered_command_through_its_inverse():
    """With the model exact, the inverse (with its half-period lead for the hold) makes the
    spool follow the filter's x_c with no lag to speak of; the bare command x_c / k_i lags
    by about 2 zeta / omega_n = 4.5 ms."""
    cf = CommandFilter(150.0, 1.0, T, 1e-3)
    inverse, plain = SpoolObserver(K_I, 50.0, 0.7, 0, T), SpoolObserver(K_I, 50.0, 0.7, 0, T)
    t = np.arange(600) * T
    x_c, x_inv, x_plain = [], [], []
    for k, x_vd in enumerate(0.5e-3 * np.sin(2 * math.pi * 3.0 * t)):
        if k:
            inverse.advance()
            plain.advance()
        x_inv.append(inverse.x_m)
        x_plain.append(plain.x_m)
        cmd = cf.update(x_vd)
        x_c.append(cmd.x)
        inverse.push(spool_command(cmd, inverse, *inverse.predicted()[-1], lead_s=0.5 * T))
        plain.push(cmd.x / K_I)
    assert _lag_s(np.array(x_inv), np.array(x_c)) <= 1.2 * T
    assert _lag_s(np.array(x_plain), np.array(x_c)) >= 3.5e-3
