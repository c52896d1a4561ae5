"""pam_control.freqresp against closed-form second-order answers.

The plant ``K wn^2 / (s^2 + 2 zeta wn s + wn^2)`` is simulated exactly with
:func:`scipy.signal.lsim` (the continuous system driven by the samples joined linearly, so the
sampled output is the continuous one's) under our own chirp reference and a multisine; the
estimate is compared with ``|G(jw)| = K wn^2 / |wn^2 - w^2 + 2 j zeta wn w|`` and its phase, and
the resonance with ``wn sqrt(1 - 2 zeta^2)`` and ``K / (2 zeta sqrt(1 - zeta^2))``.

Tolerances, from what the ETFE can do (module docstring of pam_control.freqresp): on a 40 s
sweep the end-of-record transient leaves a ripple of at most 0.45 dB and 3 deg at zeta 0.2
(less at larger damping); a multisine in steady state has no transient, and only the linear
joining of the samples (a sinc^2 of f Ts, 0.01 dB at 4 Hz) remains.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from pam_control import freqresp
from pam_control.identify import design_excitation
from pam_control.model import ArxModel, zoh
from pam_control.references import Reference

TS = 0.005
#: Over a 40 s sweep, 0.1 to 3 Hz, its last 8 s faded out (see the module docstring).
TOL_DB = 0.08
TOL_DEG = 0.5
K = 2.0
WN = 2.0 * math.pi * 1.0  # rad/s: resonance near 1 Hz, inside the sweep


def closed_form(f_hz: np.ndarray, K: float, wn: float, zeta: float) -> np.ndarray:
    w = 2.0 * math.pi * np.asarray(f_hz)
    return K * wn * wn / (wn * wn - w * w + 2j * zeta * wn * w)


def simulate(x: np.ndarray, K: float, wn: float, zeta: float) -> np.ndarray:
    t = np.arange(x.size) * TS
    sys = signal.lti([K * wn * wn], [1.0, 2.0 * zeta * wn, wn * wn])
    _, y, _ = signal.lsim(sys, x, t)
    return np.asarray(y)


def chirp_record(duration_s: float = 40.0) -> tuple[Reference, np.ndarray]:
    ref = Reference("chirp", 1.0, 0.1, freq_end_hz=3.0, chirp_duration_s=duration_s)
    t = np.arange(round(duration_s / TS)) * TS
    return ref, ref.values(t)


def chirp_estimate(ref: Reference, x: np.ndarray, y: np.ndarray) -> freqresp.FrequencyResponse:
    """As a run's estimate: the last fifth faded out, the band swept before it."""
    taper = freqresp.TAPER_FRACTION * x.size * TS
    return freqresp.estimate(x, y, TS, freqresp.chirp_band(ref, x.size * TS - taper), taper)


@pytest.mark.parametrize("zeta", [0.2, 0.5, 0.9])
def test_chirp_estimate_matches_closed_form(zeta: float) -> None:
    tol_db, tol_deg = TOL_DB, TOL_DEG
    ref, x = chirp_record()
    y = simulate(x, K, WN, zeta)
    assert freqresp.chirp_band(ref, x.size * TS) == pytest.approx((0.1, 3.0))
    fr = chirp_estimate(ref, x, y)
    # every DFT bin of the band swept in the first 32 s (0.1 to 2.42 Hz), and only those
    df = 1.0 / (x.size * TS)
    hi = 0.1 + 2.9 * 32.0 / 40.0
    assert fr.freq_hz[0] >= 0.1 - 1e-12 and fr.freq_hz[-1] <= hi + 1e-12
    assert len(fr.freq_hz) == math.floor(hi / df + 1e-9) - math.ceil(0.1 / df - 1e-9) + 1
    G = closed_form(fr.freq_hz, K, WN, zeta)
    err_db = fr.magnitude_db - 20.0 * np.log10(np.abs(G))
    err_deg = fr.phase_deg - np.degrees(np.unwrap(np.angle(G)))
    assert np.max(np.abs(err_db)) < tol_db
    assert np.max(np.abs(err_deg)) < tol_deg
    # phase unwrapped: goes continuously from ~0 towards -180 deg through -90 at wn
    assert fr.phase_deg[0] > -15.0 and fr.phase_deg[-1] < -110.0
    assert np.all(np.abs(np.diff(fr.phase_deg)) < 20.0)
    # a linear system without noise: coherent over the band
    assert fr.coherence is not None and np.min(fr.coherence) > 0.9


@pytest.mark.parametrize("zeta", [0.15, 0.25, 0.4])
def test_chirp_resonance_peak(zeta: float) -> None:
    ref, x = chirp_record()
    y = simulate(x, K, WN, zeta)
    fr = chirp_estimate(ref, x, y)
    i = int(np.argmax(fr.magnitude_db))
    f_peak = WN * math.sqrt(1.0 - 2.0 * zeta * zeta) / (2.0 * math.pi)
    peak_db = 20.0 * math.log10(K / (2.0 * zeta * math.sqrt(1.0 - zeta * zeta)))
    df = fr.freq_hz[1] - fr.freq_hz[0]
    assert abs(fr.freq_hz[i] - f_peak) <= 2.0 * df
    assert fr.magnitude_db[i] == pytest.approx(peak_db, abs=TOL_DB)


def test_multisine_steady_state_matches_closed_form() -> None:
    zeta = 0.3
    n = round(20.0 / TS)
    period = design_excitation("multisine", n, 0.3, seed=1, Ts=TS, band_hz=(0.1, 4.0))
    y = simulate(np.tile(period, 3), K, WN, zeta)[-n:]  # the third period: steady state
    fr = freqresp.estimate(period, y, TS)  # no band given: the excited bins
    f0 = 1.0 / (n * TS)
    harmonics = np.arange(math.ceil(0.1 / f0), math.floor(4.0 / f0) + 1) * f0
    np.testing.assert_allclose(fr.freq_hz, harmonics, rtol=0, atol=1e-9)
    G = closed_form(fr.freq_hz, K, WN, zeta)
    np.testing.assert_allclose(fr.magnitude_db, 20.0 * np.log10(np.abs(G)), atol=0.015)
    np.testing.assert_allclose(fr.phase_deg, np.degrees(np.unwrap(np.angle(G))), atol=0.05)
    assert fr.coherence is not None and np.min(fr.coherence) > 0.995


@pytest.mark.parametrize("zeta", [0.2, 0.714])
def test_model_response_of_the_arx(zeta: float) -> None:
    m = zoh(K, WN, zeta, TS)
    f = np.linspace(0.05, 3.0, 60)
    fr = freqresp.model_response(m, f)
    # independent evaluation of the same rational function
    _, h = signal.freqz([0.0, *m.b], [1.0, *m.a], worN=f, fs=1.0 / TS)
    np.testing.assert_allclose(fr.response, h, rtol=1e-10)
    # the zero-order hold is the continuous plant and half a sample of delay at these
    # frequencies (w Ts <= 0.1: the rest is O((w Ts)^2))
    G = closed_form(f, K, WN, zeta) * np.exp(-1j * 2.0 * math.pi * f * TS / 2.0)
    np.testing.assert_allclose(fr.magnitude_db, 20.0 * np.log10(np.abs(G)), atol=0.01)
    np.testing.assert_allclose(fr.phase_deg, np.degrees(np.unwrap(np.angle(G))), atol=0.05)
    dc = freqresp.model_response(m, [0.0]).response[0]
    assert dc.real == pytest.approx(m.dc_gain(), rel=1e-12) and dc.real == pytest.approx(K)


def test_arx_run_estimate_equals_model_response() -> None:
    """The estimate from the ARX's own simulation lands on the model's response."""
    m = zoh(K, WN, 0.3, TS)
    ref, x = chirp_record()
    y = signal.lfilter([0.0, *m.b], [1.0, *m.a], x)
    fr = chirp_estimate(ref, x, y)
    mr = freqresp.model_response(m, fr.freq_hz)
    assert np.max(np.abs(fr.magnitude_db - mr.magnitude_db)) < TOL_DB
    assert np.max(np.abs(fr.phase_deg - mr.phase_deg)) < TOL_DEG


def test_run_response_of_a_closed_loop() -> None:
    """u = kp (r - theta) on an ARX plant: plant u -> theta and T = kp G / (1 + kp G)."""
    m = zoh(K, WN, 0.3, TS)
    kp = 0.8
    ref, r = chirp_record(30.0)
    theta = np.zeros(r.size)
    u = np.zeros(r.size)
    a1, a2 = m.a
    b1, b2 = m.b
    for k in range(r.size):
        if k >= 1:
            theta[k] = -a1 * theta[k - 1] + b1 * u[k - 1]
            if k >= 2:
                theta[k] += -a2 * theta[k - 2] + b2 * u[k - 2]
        u[k] = kp * (r[k] - theta[k])
    rr = freqresp.run_response({"ref": r, "theta": theta, "u": u}, TS, ref)
    # the last 6 s faded out: the band swept in the first 24 s
    assert rr.band_hz == pytest.approx((0.1, 0.1 + 2.9 * 24.0 / 30.0)) and rr.n == r.size
    assert rr.taper_s == pytest.approx(6.0)
    G = freqresp.model_response(m, rr.plant.freq_hz).response
    # u is a feedback signal: the plant's ETFE is theta's DFT over u's, the model's exactly
    # but for the transients of both
    assert np.max(np.abs(20 * np.log10(np.abs(rr.plant.response / G)))) < 4 * TOL_DB
    T = kp * G / (1.0 + kp * G)
    np.testing.assert_allclose(rr.closed_loop.freq_hz, rr.plant.freq_hz)
    # a 30 s record: twice the 40 s sweep's tolerance
    assert np.max(np.abs(20 * np.log10(np.abs(rr.closed_loop.response / T)))) < 2 * TOL_DB
    assert np.max(np.abs(np.degrees(np.angle(rr.closed_loop.response / T)))) < 2 * TOL_DEG
    # a shorter record sweeps less of the band
    half = freqresp.run_response({"ref": r, "theta": theta, "u": u}, TS, ref, n=r.size // 2)
    assert half.band_hz == pytest.approx((0.1, 0.1 + 2.9 * 12.0 / 30.0))


def test_coherence_falls_where_noise_dominates() -> None:
    ref, x = chirp_record()
    y = simulate(x, K, WN, 0.3)
    noisy = y + np.random.default_rng(3).normal(0.0, 1.0, y.size)
    clean = chirp_estimate(ref, x, y)
    fr = chirp_estimate(ref, x, noisy)
    assert clean.coherence is not None and fr.coherence is not None
    near = np.abs(fr.freq_hz - 1.0) < 0.2  # the resonance: a large output
    top = fr.freq_hz > 2.0  # |G| < 0.35: there the noise is about as large as the output
    assert np.min(clean.coherence) > 0.99
    assert np.mean(fr.coherence[near]) > 0.99 and np.mean(fr.coherence[top]) < 0.95


def test_errors_name_what_is_wrong() -> None:
    _, x = chirp_record(20.0)
    with pytest.raises(freqresp.FrequencyResponseError, match="not a chirp") as exc:
        freqresp.chirp_band(Reference("step"), 10.0)
    assert exc.value.field == "reference"
    with pytest.raises(freqresp.FrequencyResponseError, match="at least 8 are needed"):
        freqresp.estimate(x[:200], x[:200], TS, (0.1, 3.0))  # 1 s: 2 Hz bins
    with pytest.raises(freqresp.FrequencyResponseError, match="non-finite"):
        freqresp.estimate(np.r_[x[:-1], np.nan], x, TS, (0.1, 3.0))
    with pytest.raises(freqresp.FrequencyResponseError, match="one length"):
        freqresp.estimate(x, x[:-1], TS, (0.1, 3.0))
    with pytest.raises(freqresp.FrequencyResponseError, match="lo < hi"):
        freqresp.estimate(x, x, TS, (3.0, 0.1))


def test_descending_chirp_band_and_to_dict() -> None:
    ref = Reference("chirp", 1.0, 3.0, freq_end_hz=0.5, chirp_duration_s=10.0)
    assert freqresp.chirp_band(ref, 5.0) == pytest.approx((1.75, 3.0))
    assert freqresp.chirp_band(ref, 50.0) == pytest.approx((0.5, 3.0))
    fr = freqresp.model_response(ArxModel(a=(-0.5,), b=(0.5,), Ts=TS), [0.0, 1.0])
    d = fr.to_dict()
    assert set(d) == {"freq_hz", "magnitude_db", "phase_deg", "coherence"}
    assert d["coherence"] is None and d["freq_hz"] == [0.0, 1.0]
