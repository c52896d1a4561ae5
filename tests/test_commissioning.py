"""Commissioning: the stage estimators on synthetic data with a known answer, the stage drivers
with their window guard, and the sequence on the simulated plants (no wall clock: time is k Ts).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.signal import lfilter

from pam_control.commissioning.estimators import (
    dead_time_figures,
    identify_delayed,
    link_figures,
    pulse_figures,
    pulse_segments,
    sensor_figures,
)
from pam_control.identify import design_excitation
from pam_control.model import zoh

TS = 0.005
K_TRUE, WN_TRUE, ZETA_TRUE = 22.0, 7.5, 0.55  # an unseen rig's joint


def _plant_response(u: np.ndarray, nk: int, sign: float = 1.0, K: float = K_TRUE) -> np.ndarray:
    """theta[k] (deg) read before u[k] applied: y_{k+1} = -a y + b u_{k-nk}; rest at 0."""
    m = zoh(K, WN_TRUE, ZETA_TRUE, TS)
    ud = np.concatenate((np.zeros(nk), u[: u.size - nk]))
    y_next = lfilter([m.b[0], m.b[1]], [1.0, m.a[0], m.a[1]], sign * ud)
    return np.concatenate(([0.0], y_next[:-1]))


def _pulses(height: float = 0.2, n_each: int = 250, rest: int = 200) -> np.ndarray:
    seg = [0.0] * rest
    for h in (height, -height, height, -height):
        seg += [h] * n_each + [0.0] * n_each
    return np.array(seg)


# -- link -------------------------------------------------------------------------------------


def test_link_figures_against_a_synthetic_link_with_loss_and_jitter() -> None:
    rng = np.random.default_rng(0)
    n = 4000
    seq = np.arange(n)
    keep = rng.random(n) >= 0.05
    jitter = rng.normal(0.0, 0.2e-3, n)
    t = seq * TS + jitter
    rtt = 1.0e-3 + rng.exponential(0.2e-3, n)
    f = link_figures(t[keep], seq[keep], TS, rtt[keep])
    lost = int(n - keep.sum())
    span = int(seq[keep][-1] - seq[keep][0] + 1)
    assert f["expected"] == span
    assert f["lost"] == span - int(keep.sum())
    assert lost >= f["lost"]
    assert_allclose(f["loss_fraction"], 1.0 - keep.sum() / span)
    assert_allclose(f["rate_hz"], (keep.sum() - 1) / (t[keep][-1] - t[keep][0]))
    assert 180.0 < f["rate_hz"] < 200.0
    # inter-arrival: one or more ticks apart plus the difference of two jitters
    dt = np.diff(t[keep])
    assert_allclose(f["jitter_ms"], np.std(dt) * 1e3)
    assert_allclose(f["rtt_p50_ms"], np.percentile(rtt[keep], 50) * 1e3)
    assert f["duplicates"] == 0 and f["out_of_order"] == 0


def test_link_figures_count_duplicates_and_reordering() -> None:
    seq = np.array([0, 1, 3, 2, 3, 4])
    t = np.arange(6) * TS
    f = link_figures(t, seq, TS)
    assert (f["duplicates"], f["out_of_order"], f["lost"], f["expected"]) == (1, 1, 0, 5)
    assert f["rtt_p50_ms"] is None


def test_a_perfect_link() -> None:
    f = link_figures(np.arange(200) * TS, np.arange(200), TS)
    assert f["loss_fraction"] == 0.0 and f["jitter_ms"] < 1e-9
    assert_allclose(f["rate_hz"], 200.0)


# -- sensor at rest ----------------------------------------------------------------------------


def test_sensor_figures_recover_noise_quantum_and_drift() -> None:
    rng = np.random.default_rng(1)
    n = 800
    q = 345.0 / 4096
    sigma, drift = 0.08, 0.02
    t = np.arange(n) * TS
    theta = np.round((3.0 + drift * t + rng.normal(0.0, sigma, n)) / q) * q
    u = np.zeros(n)
    u[600:] = 0.05 * np.sign(np.sin(2 * np.pi * 2.0 * t[600:]) + 1e-9)  # a small dither
    theta[600:] += 22.0 * u[600:]  # the joint follows it
    f = sensor_figures(theta, u, TS)
    expected = math.sqrt(sigma**2 + q**2 / 12.0)  # a quantiser adds q^2 / 12
    assert_allclose(f["noise_sigma_deg"], expected, rtol=0.1)
    assert_allclose(f["quant_step_deg"], q, rtol=1e-6)
    assert abs(f["drift_deg_per_s"] - drift) < 0.03
    assert f["rest_ticks"] == 600
    assert not f["stuck"]


def test_a_stuck_sensor_does_not_change_while_the_command_moves() -> None:
    n = 600
    u = np.zeros(n)
    u[300:] = 0.05
    f = sensor_figures(np.full(n, -7.03), u, TS)
    assert f["stuck"] and f["distinct_readings"] == 1 and f["quant_step_deg"] == 0.0
    assert f["noise_sigma_deg"] < 1e-12


# -- polarity, zero, gain, dead time ----------------------------------------------------------


def test_pulse_segments() -> None:
    assert pulse_segments([0, 0, 1, 1, 0, -1, 0], 0.0) == [(2, 4), (5, 6)]


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_pulse_figures_sign_and_static_gain(sign: float) -> None:
    u = _pulses()
    rng = np.random.default_rng(2)
    theta = _plant_response(u, 0, sign) + rng.normal(0.0, 0.05, u.size)
    f = pulse_figures(theta, u, TS, 0.0)
    assert f["sign"] == int(sign) and f["consistent"] and f["pulses"] == 4
    assert_allclose(f["static_gain_deg_per_v"], K_TRUE, rtol=0.03)


def test_pulse_figures_around_a_nonzero_bias() -> None:
    bias = 0.12
    u = _pulses() + bias
    theta = 5.0 + _plant_response(u - bias, 0)
    f = pulse_figures(theta, u, TS, bias)
    assert f["sign"] == 1 and f["bias_v"] == bias
    assert_allclose(f["static_gain_deg_per_v"], K_TRUE, rtol=0.02)
    assert abs(f["rest_drift_deg_per_s"]) < 1e-9


@pytest.mark.parametrize("nk", [0, 4, 7])
def test_dead_time_is_found_to_the_tick(nk: int) -> None:
    u = _pulses()
    rng = np.random.default_rng(nk)
    theta = _plant_response(u, nk) + rng.normal(0.0, 0.05, u.size)
    f = dead_time_figures(theta, u, TS, max_ticks=20)
    assert f["dead_ticks"] == nk
    assert_allclose(f["dead_time_ms"], nk * 5.0)
    assert_allclose([f["K_onset_deg_per_v"], f["wn_onset_rad_s"], f["zeta_onset"]],
                    [K_TRUE, WN_TRUE, ZETA_TRUE], rtol=0.1)  # fmt: skip
    assert f["edges"] == 8


def test_identification_with_the_dead_time_as_the_input_delay() -> None:
    u = design_excitation("prbs", 6000, 0.3, seed=1)
    rng = np.random.default_rng(3)
    theta = _plant_response(u, 7) + rng.normal(0.0, 0.05, u.size)
    folded = identify_delayed(theta, u, TS, 0)  # the delay folded into the numerator
    assert folded.b[0] < 0.0 < folded.b[1]
    fit = identify_delayed(theta, u, TS, 7)
    m = zoh(K_TRUE, WN_TRUE, ZETA_TRUE, TS)
    assert fit.b[0] > 0.0 and fit.b[1] > 0.0
    assert_allclose(fit.b, m.b, rtol=0.1)
    assert fit.K is not None and fit.wn is not None and fit.zeta is not None
    assert_allclose([fit.K, fit.wn, fit.zeta], [K_TRUE, WN_TRUE, ZETA_TRUE], rtol=0.03)
    assert fit.extra["nk"] == 7 and fit.extra["dead_time_ms"] == 35.0


def test_estimators_reject_bad_input() -> None:
    with pytest.raises(ValueError, match="same length"):
        link_figures([0.0, 1.0], [0], TS)
    with pytest.raises(ValueError, match="at least 2 packets"):
        link_figures([0.0], [0], TS)
    with pytest.raises(ValueError, match="10 ticks at rest"):
        sensor_figures(np.zeros(5), np.zeros(5), TS)
    with pytest.raises(ValueError, match="no pulse"):
        pulse_figures(np.zeros(50), np.zeros(50), TS, 0.0)
    with pytest.raises(ValueError, match="nk must be"):
        identify_delayed(np.zeros(50), np.zeros(50), TS, -1)
    with pytest.raises(ValueError, match="no step"):
        dead_time_figures(np.zeros(500), np.zeros(500), TS)
