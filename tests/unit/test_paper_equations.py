"""The controller and the ARX plant checked against the paper's equations, written out here.

Nothing in this file calls the law: the expected values are computed from eq. (3), (4), (5),
(11), (12) in the causal form of docs/design.md section 3, with plain Python arithmetic.
"""

from __future__ import annotations

import math

import pytest

from pam_control.controllers import TABLE2_GAINS, ControllerConfig, SlidingModeController
from pam_control.model import PAPER_MODEL, zoh
from pam_control.plants.arx import ArxPlant
from pam_control.references import Reference
from pam_control.simulate import simulate

A1, A2 = -1.9567, 0.9576
B1, B2 = 0.0126, 0.0124


def _sign(x: float) -> float:
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


@pytest.mark.parametrize("kind", ["asmc", "smc"])
@pytest.mark.parametrize(
    ("k_sw", "amplitude", "freq"),
    [(0.5, 20.0, 0.5), (0.75, 20.0, 0.1), (0.002, 2.0, 0.2)],  # last: rarely saturated
)
def test_paper_mode_trace_follows_eq_4_5_11_12_and_plant_eq_3(
    kind: str, k_sw: float, amplitude: float, freq: float
) -> None:
    alpha, phi = 0.1, 0.04
    cfg = ControllerConfig(kind=kind, k_sw=k_sw, alpha=alpha, phi=phi, mode="paper")
    ref = Reference("pure_sine", amplitude, freq)
    # A load step at 1 s makes p_k non-zero, so eq. (3)'s disturbance term is exercised.
    plant = ArxPlant()
    tr = simulate(plant, SlidingModeController(cfg), ref, 3.0, load_events=[(1.0, 5.0)])
    n = len(tr)
    assert n == 600
    assert any(abs(p) > 1e-4 for p in tr.p_true)

    Ts = 0.005
    e_prev = 0.0
    p_prev = 0.0
    u_prev = 0.0
    y_prev = tr.theta[0]  # y_{-1} = y_0
    saturated = 0
    for k in range(n):
        y = tr.theta[k]
        r = ref.value(k * Ts)
        r_next = ref.value((k + 1) * Ts)
        assert tr.ref[k] == pytest.approx(r, abs=1e-12)
        e = r - y  # (4)
        s = e + alpha * e_prev  # (5)
        p_hat = p_prev - phi * s if kind == "asmc" else 0.0  # (12)
        u_raw = (
            r_next + A1 * y + A2 * y_prev - B2 * u_prev - p_hat + alpha * e - s + k_sw * _sign(s)
        ) / B1  # (11)
        u = max(-2.0, min(2.0, u_raw))
        saturated += abs(u_raw) > 2.0
        assert tr.e[k] == pytest.approx(e, rel=1e-9, abs=1e-9)
        assert tr.s[k] == pytest.approx(s, rel=1e-9, abs=1e-9)
        assert tr.p_hat[k] == pytest.approx(p_hat, rel=1e-9, abs=1e-12)
        assert tr.u_raw[k] == pytest.approx(u_raw, rel=1e-9, abs=1e-7)
        assert tr.u[k] == pytest.approx(u, rel=1e-9, abs=1e-9)
        # valves, eq. (2): u1 = u0 + u, u2 = u0 - u with u0 = k0 P0 = 2 V
        assert tr.u1[k] == pytest.approx(2.0 + tr.u[k], abs=1e-12)
        assert tr.u2[k] == pytest.approx(2.0 - tr.u[k], abs=1e-12)
        if k + 1 < n:  # plant row, eq. (3)
            y_next = -A1 * y - A2 * y_prev + B1 * u + B2 * u_prev + tr.p_true[k + 1]
            assert tr.theta[k + 1] == pytest.approx(y_next, rel=1e-12, abs=1e-12)
        e_prev, p_prev, u_prev, y_prev = e, p_hat, u, y
    if k_sw < 0.01:
        assert saturated < n  # the small-gain case exercises the unsaturated branch too


def test_load_disturbance_is_input_side_through_b() -> None:
    """A constant load gives p = (b1 + b2) d_L, d_L = -m g k0 / (2 dF/dP)."""
    from pam_control.plants.arx import LOAD_V_PER_KG

    assert LOAD_V_PER_KG == pytest.approx(9.80665 * 10.0 / (2 * 500.0))
    plant = ArxPlant(load_kg=5.0)
    for _ in range(3):
        plant.read()
        plant.write(0.0)
    assert plant.p_true == pytest.approx((B1 + B2) * -5.0 * LOAD_V_PER_KG)
    # open loop, the angle settles at K d_L (K = DC gain)
    for _ in range(20_000):
        plant.read()
        plant.write(0.0)
    expected = PAPER_MODEL.dc_gain() * -5.0 * LOAD_V_PER_KG
    assert plant.read() == pytest.approx(expected, rel=1e-3)
    assert expected < -10.0  # clearly visible: more than 10 degrees open loop


def test_hand_computed_first_ticks() -> None:
    """Two ticks worked by hand on a tiny, unsaturated example (constant reference 0.01 deg)."""
    cfg = ControllerConfig(kind="asmc", k_sw=0.001, alpha=0.5, phi=0.1, mode="paper")
    c = SlidingModeController(cfg)
    # tick 0: y0 = 0, r0 = r1 = 0.01
    # e0 = 0.01, s0 = 0.01 + 0.5*0 = 0.01, p0 = 0 - 0.1*0.01 = -0.001
    # u_raw0 = (0.01 + 0 + 0 - 0 + 0.001 + 0.5*0.01 - 0.01 + 0.001*1) / 0.0126
    #        = 0.007 / 0.0126 = 0.5555...
    u0 = c.step(0.01, 0.01, 0.0)
    assert c.e == pytest.approx(0.01)
    assert c.s == pytest.approx(0.01)
    assert c.p_hat == pytest.approx(-0.001)
    assert u0 == pytest.approx(0.007 / 0.0126)
    # tick 1: y1 = b1 u0 = 0.007 (the plant from rest), y_{0} = 0
    y1 = B1 * u0
    assert y1 == pytest.approx(0.007)
    # e1 = 0.003, s1 = 0.003 + 0.5*0.01 = 0.008, p1 = -0.001 - 0.0008 = -0.0018
    # u_raw1 = (0.01 + A1*0.007 + 0 - B2*u0 + 0.0018 + 0.5*0.003 - 0.008 + 0.001) / B1
    u1 = c.step(0.01, 0.01, y1)
    assert c.e == pytest.approx(0.003)
    assert c.s == pytest.approx(0.008)
    assert c.p_hat == pytest.approx(-0.0018)
    expected = (0.01 + A1 * 0.007 - B2 * u0 + 0.0018 + 0.0015 - 0.008 + 0.001) / B1
    assert u1 == pytest.approx(expected)


def test_first_tick_with_table2_gains_saturates() -> None:
    """K_sw / b1 = 40 V: the switching term alone exceeds u_max (docs/design.md section 4)."""
    c = SlidingModeController(TABLE2_GAINS["asmc"])
    u = c.step(1.0, 1.0, 0.0)
    # (1 + 0.04 + 0.1 - 1 + 0.5) / 0.0126 = 0.64 / 0.0126
    assert c.u_raw == pytest.approx(0.64 / 0.0126)
    assert u == 2.0


def test_zoh_of_continuous_parameters_is_table_one() -> None:
    m = zoh(27.8, 6.06, 0.714, 0.005)
    assert m.a[0] == pytest.approx(A1, abs=1e-4)
    assert m.a[1] == pytest.approx(A2, abs=1e-4)
    assert m.b[0] == pytest.approx(B1, abs=1e-4)
    assert m.b[1] == pytest.approx(B2, abs=1e-4)
    # independent check of the poles: z = exp(Ts (-zeta wn +/- j wn sqrt(1 - zeta^2)))
    sigma = 0.714 * 6.06
    wd = 6.06 * math.sqrt(1 - 0.714**2)
    assert m.a[1] == pytest.approx(math.exp(-2 * sigma * 0.005), rel=1e-12)
    assert m.a[0] == pytest.approx(-2 * math.exp(-sigma * 0.005) * math.cos(wd * 0.005), rel=1e-12)
