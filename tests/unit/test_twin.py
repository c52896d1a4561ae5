"""Open-loop checks of the physics twin against independent computations from its equations.

The force balance, the valve's first-order response and the hysteresis width are recomputed here
from the documented primary parameters (braid angle, datasheet force, contraction, lengths), not
from the twin's derived constants.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from pam_control.model import PAPER_MODEL
from pam_control.plants.base import Plant
from pam_control.plants.registry import make_plant
from pam_control.plants.twin import (
    DEFAULT_PARAMS,
    ITV2030_PARAMS,
    TwinParams,
    TwinPlant,
    joint_stiffness_nm_per_rad,
    static_gain_radius_m,
    valve_flow_rate_mpa_s,
    valve_step,
)
from pam_control.valves import P0_MPA

P = DEFAULT_PARAMS
G = 9.80665


# -- an independent Tondu-Lopez muscle and torque balance --------------------------------------
def _muscle() -> tuple[float, float, float, float, float]:
    """(A0 [N/MPa], a, b, k, eps0) from the primary parameters."""
    al = math.radians(P.alpha0_deg)
    a = 3.0 / math.tan(al) ** 2
    b = 1.0 / math.sin(al) ** 2
    # force vanishes at the maximum contraction: a (1 - k eps_max)^2 = b
    k = (1.0 - math.sqrt(b / a)) / P.max_contraction
    A0 = P.f_max_n / P.f_max_p_mpa / (a - b)  # F(P, 0) = A0 P (a - b)
    # rest contraction where dF/dP = A0 (a (1 - k eps)^2 - b) = 500 N/MPa, by bisection
    lo, hi = 0.0, P.max_contraction
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if A0 * (a * (1 - k * mid) ** 2 - b) > P.df_dp_rest_n_per_mpa:
            lo = mid
        else:
            hi = mid
    return A0, a, b, k, 0.5 * (lo + hi)


def _torque(p1: float, p2: float, theta_deg: float) -> float:
    A0, a, b, k, eps0 = _muscle()
    x = P.pulley_radius_m * math.radians(theta_deg) / P.length_m

    def f(p: float, e: float) -> float:
        return max(0.0, A0 * p * (a * (1 - k * e) ** 2 - b))

    return P.pulley_radius_m * (f(p1, eps0 + x) - f(p2, eps0 - x))


def _balance_deg(p1: float, p2: float, load_kg: float = 0.0) -> float:
    """The angle where muscle torque equals the load's ``m g R`` (bisection on [-60, 60])."""
    lo, hi = -60.0, 60.0
    tl = load_kg * G * P.pulley_radius_m
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _torque(p1, p2, mid) - tl > 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _run(plant: TwinPlant, u: float | np.ndarray, n: int | None = None) -> dict[str, np.ndarray]:
    us = np.full(n, float(u)) if n is not None else np.asarray(u, dtype=float)
    out: dict[str, list[float]] = {"theta": [], "y": [], "p1": [], "p2": [], "p": []}
    for uk in us.tolist():
        out["y"].append(plant.read())
        out["theta"].append(plant.theta_true)
        out["p1"].append(plant.p1_mpa)
        out["p2"].append(plant.p2_mpa)
        out["p"].append(plant.p_true)
        plant.write(uk)
    return {k: np.asarray(v) for k, v in out.items()}


def _play_shift() -> float:
    """sum_j w_j r_j (MPa): how far the plays' weighted output trails a monotone input."""
    return sum(w * r for w, r in zip(P.hyst_weights, P.hyst_thresholds_mpa, strict=True))


def _quiet(**kw: object) -> TwinPlant:
    return TwinPlant(seed=0, noise_std_deg=0.0, quantise=False, **kw)  # type: ignore[arg-type]


# -- the interface ---------------------------------------------------------------------------
def test_plant_protocol_and_factory() -> None:
    plant = make_plant("twin", load_kg=5.0, seed=3)
    assert isinstance(plant, TwinPlant)
    assert isinstance(plant, Plant)
    assert (plant.name, plant.simulated, plant.Ts) == ("twin", True, 0.005)
    assert plant.load_kg == 5.0
    assert plant.p1_mpa == plant.p2_mpa == P0_MPA
    assert plant.theta_true == 0.0
    with pytest.raises(ValueError, match="mass_kg"):
        plant.set_load(25.0)


def test_bad_configuration_is_rejected() -> None:
    with pytest.raises(ValueError, match="n_sub"):
        TwinPlant(n_sub=2)
    with pytest.raises(ValueError, match="hyst_weights"):
        TwinParams(hyst_weights=(0.5, 0.4, 0.3))
    with pytest.raises(ValueError, match="fill_rate_mpa_s"):
        TwinParams(fill_rate_mpa_s=0.0)
    with pytest.raises(ValueError, match="supply_mpa"):
        TwinParams(supply_mpa=0.4)  # below the valve's 0.5 MPa output
    with pytest.raises(ValueError, match="flow_critical_ratio"):
        TwinParams(flow_critical_ratio=1.0)
    with pytest.raises(ValueError, match="noise_std_deg"):
        TwinPlant(noise_std_deg=-1.0)
    plant = TwinPlant()
    with pytest.raises(ValueError, match="finite"):
        plant.write(math.nan)
    assert plant.p1_mpa == P0_MPA


def test_reset_and_seed_reproduce_the_run() -> None:
    u = 0.3 * np.sign(np.sin(np.arange(600) * 0.05))
    a = _run(TwinPlant(seed=7), u)
    plant = TwinPlant(seed=7)
    _run(plant, u[::-1])
    plant.reset()
    b = _run(plant, u)
    np.testing.assert_array_equal(a["y"], b["y"])
    c = _run(TwinPlant(seed=8), u)
    assert not np.array_equal(a["y"], c["y"])


def test_potentiometer_noise_and_12_bit_quantisation() -> None:
    plant = TwinPlant(seed=1)
    r = _run(plant, 0.0, 4000)
    q = P.pot_range_deg / 4096
    codes = r["y"] / q
    np.testing.assert_allclose(codes, np.round(codes), atol=1e-9)
    # at rest theta is 0: the reading's spread is the noise plus quantisation (q^2 / 12)
    expected = math.sqrt(0.05**2 + q * q / 12)
    assert r["y"].std() == pytest.approx(expected, rel=0.1)
    assert np.all(r["theta"] == 0.0)


# -- valves ----------------------------------------------------------------------------------
P_ATM = 0.101325  # MPa


def _psi(r: float, b: float) -> float:
    """ISO 6358 flow function: 1 when choked (r <= b), the subsonic ellipse above, 0 at r = 1."""
    if r <= b:
        return 1.0
    if r >= 1.0:
        return 0.0
    return math.sqrt(1.0 - ((r - b) / (1.0 - b)) ** 2)


def _open_rate(p: float, filling: bool, params: TwinParams = P) -> float:
    """|dP/dt| (MPa/s) of a fully open regulator: sonic flow, rate ~ upstream absolute pressure."""
    ps = params.supply_mpa + P_ATM
    pa = p + P_ATM
    b = params.flow_critical_ratio
    scale = params.fill_rate_mpa_s
    if filling:
        return scale * _psi(pa / ps, b)
    return scale * params.exhaust_conductance_ratio * (pa / ps) * _psi(P_ATM / pa, b)


def _rk4(f: Callable[[float], float], p: float, t_end: float, dt: float) -> tuple[float, float]:
    """RK4 of dp/dt = f(p) from 0 to t_end; returns p(t_end) and the mean of p (trapezoid)."""
    n = round(t_end / dt)
    area = 0.0
    for _ in range(n):
        k1 = f(p)
        k2 = f(p + 0.5 * dt * k1)
        k3 = f(p + 0.5 * dt * k2)
        k4 = f(p + dt * k3)
        p_new = p + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        area += 0.5 * dt * (p + p_new)
        p = p_new
    return p, area / (n * dt)


def _regulator(
    target: float, rate: float | None = None, params: TwinParams = P
) -> Callable[[float], float]:
    """dP/dt of the regulator: opening ~ error, full beyond the proportional band."""

    def f(p: float) -> float:
        e = target - p
        r = rate if rate is not None else _open_rate(p, e > 0.0, params)
        return math.copysign(r * min(abs(e) / params.prop_band_mpa, 1.0), e) if e else 0.0

    return f


@pytest.mark.parametrize(
    ("p0", "target", "rate", "h"),
    [
        (0.2, 0.229, 150.0, 1e-3),  # an identification step: ramp, then settles in the step
        (0.2, 0.005, 64.0, 1e-3),  # a large exhaust: still ramping at the end
        (0.2, 0.2031, 150.0, 1e-3),  # within the proportional band: first order only
        (0.3, 0.1, 80.0, 2e-3),
    ],
)
def test_valve_step_is_the_exact_solution(p0: float, target: float, rate: float, h: float) -> None:
    end, mean = valve_step(p0, target, h, rate, P.prop_band_mpa)
    end_x, mean_x = _rk4(_regulator(target, rate), p0, h, 1e-7)
    assert end == pytest.approx(end_x, abs=1e-9)
    assert mean == pytest.approx(mean_x, abs=1e-9)


def test_valve_flow_rate_is_sonic_flow() -> None:
    for p in (0.0, 0.005, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5):
        for filling in (True, False):
            assert valve_flow_rate_mpa_s(P, p, filling) == pytest.approx(
                _open_rate(p, filling), rel=1e-12
            )
    # choked filling from the supply around P0: the full rate; it falls as P nears the supply
    assert valve_flow_rate_mpa_s(P, P0_MPA, True) == P.fill_rate_mpa_s
    assert valve_flow_rate_mpa_s(P, 0.5, True) < 0.8 * P.fill_rate_mpa_s
    # exhausting scales with the muscle's absolute pressure: slower than filling at P0, and it
    # chokes off near the atmosphere
    ex = valve_flow_rate_mpa_s(P, P0_MPA, False)
    assert ex == pytest.approx(P.fill_rate_mpa_s * (P0_MPA + P_ATM) / (P.supply_mpa + P_ATM))
    assert ex < 0.5 * P.fill_rate_mpa_s
    assert valve_flow_rate_mpa_s(P, 0.0, False) == 0.0


def _held(u: float) -> tuple[float, float]:
    """The set points the regulators act on after a step u from rest: the dead band short."""
    out = []
    for s in (P0_MPA + u / 10.0, P0_MPA - u / 10.0):
        s = min(max(s, 0.005), 0.5)
        out.append(s - P.dead_band_mpa if s > P0_MPA else s + P.dead_band_mpa)
    return out[0], out[1]


@pytest.mark.parametrize("u", [0.3, -0.3, 1.5, 2.0, -2.0])
def test_pressure_step_response_follows_the_flow_equation(u: float) -> None:
    n = 12
    held = _held(u)
    for n_sub, tol in ((5, 1.5e-3), (40, 5e-5)):  # second order in the sub-step
        plant = TwinPlant(seed=0, noise_std_deg=0.0, quantise=False, n_sub=n_sub)
        r = _run(plant, u, n)
        for p, target in zip((r["p1"], r["p2"]), held, strict=True):
            expect = [P0_MPA]
            for _ in range(n - 1):
                expect.append(_rk4(_regulator(target), expect[-1], plant.Ts, 2e-6)[0])
            np.testing.assert_allclose(p, expect, atol=tol)
            assert np.all(np.diff(p) * np.sign(target - P0_MPA) >= 0.0)  # monotone, no overshoot
            assert p[-1] == pytest.approx(target, abs=1e-6)


def test_identification_sized_steps_settle_within_the_first_tick() -> None:
    # What Table I's b1 ~ b2 asks of the valves (docs/twin.md section 3): a +/-0.3 V step is
    # complete well inside one tick, filling and exhausting, so the joint sees no lag to speak of.
    for u in (0.3, -0.3):
        r = _run(_quiet(), u, 2)
        for p, target in zip((r["p1"], r["p2"]), _held(u), strict=True):
            assert p[1] == pytest.approx(target, abs=1e-12)
    # the ramp itself: 0.029 MPa at the open rate, a fraction of a millisecond
    assert 0.029 / valve_flow_rate_mpa_s(P, P0_MPA, False) < 0.5e-3


def test_exhausting_to_the_atmosphere_is_slower_than_filling() -> None:
    # a full-range swing: the filling muscle is at its set point within a tick, the exhausting
    # one (subsonic flow near the atmosphere) is not
    r = _run(_quiet(), 2.0, 4)
    fill_target, ex_target = _held(2.0)
    assert r["p1"][1] == pytest.approx(fill_target, abs=1e-9)
    assert r["p2"][1] - ex_target > 2e-3
    assert r["p2"][2] == pytest.approx(ex_target, abs=1e-6)


@pytest.mark.parametrize("u", [2.0, 3.0, -4.0])
def test_pressures_stay_within_the_valve_range(u: float) -> None:
    plant = _quiet()
    r = _run(plant, u, 400)
    for p in (r["p1"], r["p2"]):
        assert p.min() >= 0.005 - 1e-12
        assert p.max() <= 0.5 + 1e-12
    # the command saturates at 0 / 5 V: the valve settles within its dead band of the range end
    lo, hi = sorted((r["p1"][-1], r["p2"][-1]))
    assert lo == pytest.approx(max(0.005, 0.2 - abs(u) / 10) + P.dead_band_mpa, abs=1e-6)
    assert hi == pytest.approx(min(0.5, 0.2 + abs(u) / 10) - P.dead_band_mpa, abs=1e-6)
    assert abs(r["theta"][-1]) <= P.theta_stop_deg


def test_hold_returns_both_muscles_to_p0_within_the_dead_band() -> None:
    plant = _quiet()
    _run(plant, 1.2, 200)
    for _ in range(200):
        plant.read()
        plant.hold()
    assert plant.p1_mpa == pytest.approx(P0_MPA + P.dead_band_mpa, abs=1e-9)
    assert plant.p2_mpa == pytest.approx(P0_MPA - P.dead_band_mpa, abs=1e-9)


# -- statics ---------------------------------------------------------------------------------
@pytest.mark.parametrize("u", [0.4, 0.8, -1.2])
def test_static_pressure_difference_gives_the_force_balance_angle(u: float) -> None:
    plant = _quiet()
    r = _run(plant, u, 3000)  # 15 s
    dp = u / 10.0
    shift = P.dead_band_mpa + _play_shift()
    # after a monotone step every play (and the dead band) lags its input by its threshold
    s = math.copysign(1.0, dp)
    p1e = P0_MPA + dp - s * shift
    p2e = P0_MPA - dp + s * shift
    expect = _balance_deg(p1e, p2e)
    assert r["theta"][-1] == pytest.approx(expect, abs=0.01)
    assert np.ptp(r["theta"][-200:]) < 1e-3  # settled


def test_static_gain_at_p0_matches_the_closed_form() -> None:
    # small symmetric pressure differences around P0, no hysteresis or dead band
    dp = 1e-4
    slope = (_balance_deg(P0_MPA + dp, P0_MPA - dp) - _balance_deg(P0_MPA - dp, P0_MPA + dp)) / (
        2 * dp * 10.0
    )
    R_for_slope = static_gain_radius_m(P, slope)
    assert R_for_slope == pytest.approx(P.pulley_radius_m, rel=1e-4)
    # stiffness: a small torque offset moves theta by tau / k_theta
    k_th = joint_stiffness_nm_per_rad(P)
    tau = 0.01
    dth = math.radians(_balance_deg(P0_MPA, P0_MPA, tau / (G * P.pulley_radius_m)))
    assert -tau / dth == pytest.approx(k_th, rel=1e-3)


def test_load_step_shifts_the_equilibrium_by_the_torque_balance() -> None:
    plant = _quiet()
    r0 = _run(plant, 0.0, 200)
    assert r0["theta"][-1] == 0.0  # at rest, both at P0
    plant.set_load(5.0)
    r = _run(plant, 0.0, 3000)
    expect = _balance_deg(P0_MPA, P0_MPA, 5.0)
    assert r["theta"][-1] == pytest.approx(expect, abs=0.01)
    # the same as the linearised offset the ARX plant uses, to the muscle's nonlinearity
    lin = -5.0 * G * P.pulley_radius_m / joint_stiffness_nm_per_rad(P)
    assert expect == pytest.approx(math.degrees(lin), rel=0.1)
    assert plant.load_kg == 5.0


def test_load_adds_inertia() -> None:
    # a heavy load changes the joint's step response through m R^2 (not only the offset)
    base = replace(P, coulomb_nm=0.0, viscous_nms=0.05)
    light = TwinPlant(params=base, noise_std_deg=0.0, quantise=False)
    heavy = TwinPlant(params=base, noise_std_deg=0.0, quantise=False, load_kg=20.0)
    for plant in (light, heavy):
        plant._tau_load = 0.0  # isolate the inertia: same torques, more mass
    a = _run(light, 0.5, 200)["theta"]
    b = _run(heavy, 0.5, 200)["theta"]
    j0 = P.inertia_kgm2
    ratio = (j0 + 20.0 * P.pulley_radius_m**2) / j0
    # early in the step theta grows ~ t^2 / J: the ratio of the responses is the inertia ratio
    k = 12
    assert a[k] / b[k] == pytest.approx(ratio, rel=0.05)


# -- hysteresis ------------------------------------------------------------------------------
def _loop_width(f_hz: float, params: TwinParams = P, amp_v: float = 1.0) -> float:
    """theta on the falling minus the rising branch where u crosses 0, in the second period."""
    plant = TwinPlant(params=params, noise_std_deg=0.0, quantise=False)
    Ts = plant.Ts
    n = round(2.0 / f_hz / Ts)
    t = np.arange(n) * Ts
    u = amp_v * np.sin(2 * math.pi * f_hz * t)
    th = _run(plant, u)["theta"]
    start = n // 2 - 2
    rise = next(k for k in range(start, n - 1) if u[k] <= 0.0 < u[k + 1])
    fall = next(k for k in range(start, n - 1) if u[k] > 0.0 >= u[k + 1])

    def at_zero(k: int) -> float:  # interpolate theta to the crossing of u
        w = u[k] / (u[k] - u[k + 1])
        return float(th[k] + w * (th[k + 1] - th[k]))

    return at_zero(fall) - at_zero(rise)


def _coulomb_width_deg(params: TwinParams = P) -> float:
    # while the joint moves, Coulomb friction holds it tau_c / k_theta behind on either branch
    return 2.0 * math.degrees(params.coulomb_nm / joint_stiffness_nm_per_rad(params))


@pytest.mark.slow
def test_hysteresis_loop_width_in_a_slow_sine_sweep_is_as_documented() -> None:
    # Documented (twin.md): in a sweep wider than the largest threshold, every play and the
    # regulator's dead band lag each muscle's pressure by their threshold, so at mid-range the
    # branches sit 2 (db + sum w_j r_j) MPa of dP apart; the moving joint adds the Coulomb width.
    shift = P.dead_band_mpa + _play_shift()
    pressure_part = _balance_deg(P0_MPA + shift, P0_MPA - shift) - _balance_deg(
        P0_MPA - shift, P0_MPA + shift
    )
    documented = pressure_part + _coulomb_width_deg()
    # the figures in twin.md, by hand: 2 K_bare k0 (db + sum w_j r_j) = 2 x 29.28 deg/V x
    # 10 V/MPa x 0.00226 MPa = 1.32 deg; Coulomb 2 tau_c / k_theta = 2 x 0.02 / 5.602 rad = 0.41 deg
    assert pressure_part == pytest.approx(1.32, abs=0.01)
    assert _coulomb_width_deg() == pytest.approx(0.41, abs=0.01)
    assert documented == pytest.approx(1.73, abs=0.02)
    # A sine adds a rate-dependent width (the dynamics' phase lag, ~ linear in f at low f):
    # the rate-independent part is the extrapolation to f -> 0 from two slow sweeps.
    w1 = _loop_width(0.01)
    w2 = _loop_width(0.02)
    static = 2.0 * w1 - w2
    assert static == pytest.approx(documented, rel=0.05)
    assert w2 > w1 > static  # the dynamic part grows with frequency


@pytest.mark.slow
def test_without_hysteresis_only_the_coulomb_width_is_left() -> None:
    plain = replace(P, hyst_weights=(0.0, 0.0, 0.0), dead_band_mpa=0.0)
    static = 2.0 * _loop_width(0.01, plain) - _loop_width(0.02, plain)
    assert static == pytest.approx(_coulomb_width_deg(plain), rel=0.1)
    bare = replace(plain, coulomb_nm=0.0)
    assert abs(2.0 * _loop_width(0.01, bare) - _loop_width(0.02, bare)) < 0.03


# -- p_true and integration ------------------------------------------------------------------
def test_p_true_is_y_minus_the_table_i_one_step_prediction() -> None:
    plant = _quiet()
    u = 0.3 * np.sign(np.sin(np.arange(400) * 0.07))
    r = _run(plant, u)
    a1, a2 = PAPER_MODEL.a
    b1, b2 = PAPER_MODEL.b
    y = r["theta"]
    k = np.arange(2, 400)
    pred = -a1 * y[k - 1] - a2 * y[k - 2] + b1 * u[k - 1] + b2 * u[k - 2]
    np.testing.assert_allclose(r["p"][k], y[k] - pred, atol=1e-9)
    assert r["p"][0] == 0.0


def test_integration_has_converged_at_1_khz() -> None:
    u = 0.5 * np.sign(np.sin(np.arange(1000) * 0.03))
    coarse = _run(TwinPlant(noise_std_deg=0.0, quantise=False, n_sub=5), u)["theta"]
    fine = _run(TwinPlant(noise_std_deg=0.0, quantise=False, n_sub=40), u)["theta"]
    assert np.max(np.abs(coarse - fine)) < 0.002  # deg, of a +/- 14 deg response (Heun, O(h^2))
    assert np.ptp(fine) > 10.0


def test_end_stops_hold_the_joint() -> None:
    plant = _quiet(load_kg=20.0)
    r = _run(plant, -2.0, 1000)
    assert r["theta"].min() >= -P.theta_stop_deg - 1e-9
    assert r["theta"][-1] == pytest.approx(-P.theta_stop_deg)


def test_datasheet_valves_dead_time_then_first_order_and_slower_exhaust() -> None:
    # twin-itv (ITV2030_PARAMS): a +2 V step from rest. Each pressure stays at P0 for the 20 ms
    # dead time, then follows the regulator equation (recomputed here by RK4 with the preset's
    # own rate and band, from the end of the dead time); the filling one reaches 90 % of its
    # step within the datasheet's 0.1 s response time, the exhausting one is slower.
    ip = ITV2030_PARAMS
    plant = make_plant("twin-itv", seed=0, noise_std_deg=0.0, quantise=False, n_sub=40)
    assert plant.name == "twin-itv"
    n, Ts = 60, plant.Ts
    r = _run(plant, 2.0, n)  # type: ignore[arg-type]
    n_dead = round(ip.dead_time_s / Ts)
    t90 = []
    for p, target in zip(
        (r["p1"], r["p2"]), (0.4 - ip.dead_band_mpa, 0.005 + ip.dead_band_mpa), strict=True
    ):
        assert np.all(p[: n_dead + 1] == P0_MPA)
        f = _regulator(target, params=ip)
        expect = [P0_MPA]
        for _ in range(n - n_dead - 1):
            expect.append(_rk4(f, expect[-1], Ts, 1e-5)[0])
        np.testing.assert_allclose(p[n_dead:], expect, atol=5e-5)
        frac = (p - P0_MPA) / (target - P0_MPA)
        t90.append(Ts * int(np.argmax(frac >= 0.9)))
    assert t90[0] <= 0.1  # filling: the datasheet's response time
    assert t90[1] > 2 * t90[0]  # exhausting to near the atmosphere is much slower
    # within the band the response is first order, time constant band / rate: 25 ms filling,
    # about 58 ms exhausting at P0
    assert ip.prop_band_mpa / _open_rate(P0_MPA, True, ip) == pytest.approx(0.025)
    assert ip.prop_band_mpa / _open_rate(P0_MPA, False, ip) == pytest.approx(0.058, abs=0.001)


def test_dead_time_delays_the_response_by_whole_ticks() -> None:
    # off by default (Table I admits none); when set to one tick, the twin answers a
    # command exactly one tick later, pressures and angle
    late = TwinPlant(params=replace(P, dead_time_s=0.005), noise_std_deg=0.0, quantise=False)
    u = 0.8 * np.sign(np.sin(np.arange(300) * 0.05))
    a = _run(_quiet(), u)
    b = _run(late, u)
    for key in ("p1", "p2", "theta"):
        np.testing.assert_allclose(b[key][1:], a[key][:-1], rtol=0, atol=1e-12)
    assert b["p1"][1] == P0_MPA
