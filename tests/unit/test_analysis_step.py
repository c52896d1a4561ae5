"""Step metrics (pam_control.stepmetrics) against closed-form second-order answers.

The underdamped unit step response ``y = 1 - exp(-z wn t) (cos wd t + z / sqrt(1 - z^2) sin wd t)``
has its peak at ``pi / wd`` with overshoot ``exp(-pi z / sqrt(1 - z^2))``; its 10-90 % rise time
and 2 % settling time are found here independently, by brentq on the closed form.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.optimize import brentq

from pam_control.stepmetrics import load_recovery, step_metrics

DT = 1e-4  # s: the "finely sampled" response


def _y(t: np.ndarray | float, z: float, wn: float) -> np.ndarray | float:
    q = math.sqrt(1.0 - z * z)
    return 1.0 - np.exp(-z * wn * t) * (np.cos(wn * q * t) + z / q * np.sin(wn * q * t))


def _closed_form(z: float, wn: float, t_end: float) -> dict[str, float]:
    wd = wn * math.sqrt(1.0 - z * z)
    tp = math.pi / wd
    f = lambda t, lv: float(_y(t, z, wn)) - lv  # noqa: E731
    # y rises monotonically up to its first peak: one root of each level in (0, tp).
    t10 = brentq(f, 0.0, tp, args=(0.1,), xtol=1e-13)
    t90 = brentq(f, 0.0, tp, args=(0.9,), xtol=1e-13)
    # The last time |y - 1| = 2 %: bracket on a coarse grid of its own, then brentq.
    g = lambda t: abs(float(_y(t, z, wn)) - 1.0) - 0.02  # noqa: E731
    grid = np.arange(0.0, t_end, 1e-3)
    vals = np.array([g(x) for x in grid])
    j = int(np.nonzero(np.sign(vals[:-1]) != np.sign(vals[1:]))[0][-1])
    ts = brentq(g, grid[j], grid[j + 1], xtol=1e-13)
    return {
        "rise": t90 - t10,
        "overshoot_pct": 100.0 * math.exp(-math.pi * z / math.sqrt(1.0 - z * z)),
        "peak_time": tp,
        "settle": ts,
    }


@pytest.mark.parametrize(
    ("z", "wn"), [(0.1, 4.0), (0.3, 2.0 * math.pi), (0.5, 10.0), (0.7, 3.0), (0.9, 5.0)]
)
def test_second_order_step_matches_closed_form(z: float, wn: float) -> None:
    t_end = 12.0 / (z * wn)
    t = np.arange(0.0, t_end, DT)
    m = step_metrics(t, _y(t, z, wn), r_final=1.0)
    want = _closed_form(z, wn, t_end)
    assert abs(m.rise_time_s - want["rise"]) < DT
    assert abs(m.settling_time_s - want["settle"]) < DT
    assert abs(m.peak_time_s - want["peak_time"]) < DT
    assert_allclose(m.overshoot_pct, want["overshoot_pct"], atol=1e-5)
    assert_allclose(m.peak, 1.0 + want["overshoot_pct"] / 100.0, atol=1e-7)
    assert abs(m.steady_state_error) < 1e-4


def test_step_is_shifted_scaled_and_signed() -> None:
    # The same response as a step 30 -> 10 deg at t = 2 s (negative step, offset, delay).
    z, wn = 0.4, 6.0
    t0 = np.arange(0.0, 8.0, DT)
    unit = step_metrics(t0, _y(t0, z, wn), r_final=1.0)
    t = np.concatenate([np.arange(0.0, 2.0, DT), 2.0 + t0])
    y = np.concatenate([np.full(round(2.0 / DT), 30.0), 30.0 - 20.0 * _y(t0, z, wn)])
    m = step_metrics(t, y, r_final=10.0, r_initial=30.0, t_step=2.0)
    assert_allclose(m.rise_time_s, unit.rise_time_s, atol=1e-9)
    assert_allclose(m.settling_time_s, unit.settling_time_s, atol=1e-9)
    assert_allclose(m.overshoot_pct, unit.overshoot_pct, atol=1e-9)
    assert_allclose(m.peak, 30.0 - 20.0 * unit.peak, atol=1e-9)


def test_first_order_lag() -> None:
    t = np.arange(0.0, 10.0, DT)
    m = step_metrics(t, 1.0 - np.exp(-t / 0.5), r_final=1.0)
    assert abs(m.rise_time_s - 0.5 * math.log(9.0)) < DT
    assert abs(m.settling_time_s - 0.5 * math.log(50.0)) < DT
    assert m.overshoot_pct == 0.0


def test_never_settling_and_never_rising() -> None:
    t = np.linspace(0.0, 1.0, 11)
    m = step_metrics(t, 0.5 * t, r_final=1.0)
    assert math.isnan(m.rise_time_s)
    assert m.settling_time_s == math.inf
    assert_allclose(m.steady_state_error, 1.0 - 0.5 * 0.95, atol=1e-12)  # last 2 of 11 samples
    assert step_metrics(t, np.ones_like(t), r_final=1.0).settling_time_s == 0.0


def test_load_recovery_of_an_exponential() -> None:
    # e jumps to 3 deg at the load step (t = 1 s) and decays with tau = 0.2 s: back in a
    # 0.1 deg band after tau ln(30).
    t = np.arange(0.0, 4.0, DT)
    e = np.where(t >= 1.0, 3.0 * np.exp(-(t - 1.0) / 0.2), 0.0)
    r = load_recovery(t, -e, t_step=1.0, band_deg=0.1)
    assert abs(r.recovery_time_s - 0.2 * math.log(30.0)) < DT
    assert_allclose(r.peak_dev_deg, 3.0)
    assert load_recovery(t, 0.01 * np.ones_like(t), 1.0, 0.1).recovery_time_s == 0.0
    assert load_recovery(t, np.ones_like(t), 1.0, 0.1).recovery_time_s == math.inf


def test_bad_input_is_rejected() -> None:
    t = np.linspace(0.0, 1.0, 5)
    with pytest.raises(ValueError, match="r_final must differ"):
        step_metrics(t, t, r_final=2.0, r_initial=2.0)
    with pytest.raises(ValueError, match="one length"):
        step_metrics(t, t[:3], r_final=1.0)
    with pytest.raises(ValueError, match="increase strictly"):
        step_metrics(t[::-1], t, r_final=1.0)
    with pytest.raises(ValueError, match="fewer than 2 samples"):
        step_metrics(t, t, r_final=1.0, t_step=5.0)
    with pytest.raises(ValueError, match="band_deg must be > 0"):
        load_recovery(t, t, 0.0, 0.0)


def test_inputs_are_not_mutated() -> None:
    t = np.arange(0.0, 2.0, 0.01)
    y = np.asarray(_y(t, 0.5, 8.0))
    y0 = y.copy()
    step_metrics(t, y, r_final=1.0)
    np.testing.assert_array_equal(y, y0)
