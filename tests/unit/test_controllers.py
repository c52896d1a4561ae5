"""The controller seam and the new laws: registry, fields, presets, hardware ASMC, 2-DOF baseline.

Numerics are checked against independent computations written out here from the equations (the
ZOH model by fine RK4 integration, the Kalman gain by iterating the Riccati recursion in plain
numpy, one tick of each law by hand), not against the code under test.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pam_control.controllers import (
    KINDS,
    PRESETS,
    TABLE2_GAINS,
    ControllerConfig,
    GainError,
    HardwareASMC,
    HardwareConfig,
    PidConfig,
    RefWindow,
    SlidingModeController,
    TwoDofPID,
    config_from_dict,
    describe_kinds,
    make_controller,
    patch_config,
    preset,
    switch_controller,
)
from pam_control.controllers.hardware import design_observer
from pam_control.experiments import make_plant
from pam_control.loop import Guard, SafePolicy, SafeState, guarded_tick, tick
from pam_control.metrics import (
    CommandHealth,
    chattering_index,
    du_sign_flips_per_s,
    saturated_fraction,
)
from pam_control.model import PAPER_MODEL, TABLE1_K_WN_ZETA, ArxModel, continuous
from pam_control.plants.arx import ArxPlant
from pam_control.references import RampIn, Reference
from pam_control.simulate import simulate, simulate_batch

TS = 0.005


# -- fields and registry ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "field", "match"),
    [
        ({"type": "asmc_hw", "lam": 0.0}, "lam", r"lam must be in \(0, 200\] rad/s"),
        ({"type": "asmc_hw", "delay_ticks": 2.5}, "delay_ticks", "an integer"),
        ({"type": "asmc_hw", "delay_ticks": 41}, "delay_ticks", r"in \[0, 40\] ticks"),
        ({"type": "asmc_hw", "slew_v_per_s": -1.0}, "slew_v_per_s", "or null"),
        ({"type": "asmc_hw", "k_sw": 0.5}, "k_sw", "a field of type 'asmc_hw'"),
        ({"type": "pid2dof", "kp": math.nan}, "kp", "finite"),
        ({"type": "pid2dof", "kp": True}, "kp", "a number"),
        ({"type": "pid", "kp": 1.0}, "type", "one of 'asmc', 'smc', 'asmc_hw', 'pid2dof'"),
        ({"kp": 1.0}, "type", "one of"),
    ],
)
def test_bad_settings_name_the_field_and_its_bound(
    body: dict[str, Any], field: str, match: str
) -> None:
    with pytest.raises(GainError, match=match) as info:
        config_from_dict(body)
    assert info.value.field == field


def test_whole_body_needs_the_required_fields_of_the_paper_law() -> None:
    with pytest.raises(GainError, match="alpha must be given") as info:
        config_from_dict({"type": "asmc", "k_sw": 0.5}, whole=True)
    assert info.value.field == "alpha"
    # The new kinds have defaults for every field.
    assert config_from_dict({"type": "asmc_hw"}, whole=True) == HardwareConfig()


def test_presets_round_trip_through_their_bodies() -> None:
    assert {"hardware", "baseline", "paper"} <= set(PRESETS)
    for p in PRESETS.values():
        assert config_from_dict(p.body(), whole=True) == p.config
    assert preset("paper").config == TABLE2_GAINS["asmc"]
    assert preset("paper").config.mode == "paper"
    assert preset("hardware").config.kind == "asmc_hw"
    assert preset("baseline").config.kind == "pid2dof"
    with pytest.raises(GainError, match="preset must be one of"):
        preset("nope")


def test_patch_across_kinds_starts_from_the_new_kinds_defaults() -> None:
    cur = TABLE2_GAINS["asmc"]
    # Within the paper's family the gains are kept.
    assert patch_config(cur, {"type": "smc"}) == ControllerConfig(kind="smc", k_sw=0.5)
    new = patch_config(cur, {"type": "pid2dof", "kp": 0.2})
    assert new == PidConfig(kp=0.2)
    with pytest.raises(GainError, match="a field of type 'pid2dof'"):
        patch_config(new, {"k_sw": 0.1})


def test_describe_kinds_lists_every_field_once_with_its_bound() -> None:
    kinds = {k["type"]: k for k in describe_kinds()}
    assert list(kinds) == list(KINDS)
    for kind, spec in KINDS.items():
        names = [f["name"] for f in kinds[kind]["fields"]]
        assert names == list(spec.config_cls.field_names())
        assert kinds[kind]["defaults"] == spec.default_config().to_dict()
    lam = next(f for f in kinds["asmc_hw"]["fields"] if f["name"] == "lam")
    assert lam["bound"] == "in (0, 200] rad/s" and lam["min_exclusive"] is True


def test_batch_runner_says_which_kinds_it_vectorises() -> None:
    ref = Reference("pure_sine", 20.0, 0.1)
    with pytest.raises(GainError, match="a kind the batch runner vectorises") as info:
        simulate_batch([HardwareConfig()], ref, 1.0)  # type: ignore[list-item]
    assert info.value.field == "type"
    assert [k for k, s in KINDS.items() if s.batched] == ["asmc", "smc"]


# -- the observer ------------------------------------------------------------------------------


def _rk4_zoh(K: float, wn: float, zeta: float, n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """Phi and Gam of theta'' = -wn^2 theta - 2 zeta wn omega + K wn^2 u by RK4 over one tick."""

    def f(x: np.ndarray, u: float) -> np.ndarray:
        return np.array([x[1], -wn * wn * x[0] - 2.0 * zeta * wn * x[1] + K * wn * wn * u])

    def flow(x0: np.ndarray, u: float) -> np.ndarray:
        h = TS / n
        x = x0.astype(float)
        for _ in range(n):
            k1 = f(x, u)
            k2 = f(x + 0.5 * h * k1, u)
            k3 = f(x + 0.5 * h * k2, u)
            k4 = f(x + h * k3, u)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    Phi = np.column_stack([flow(np.array([1.0, 0.0]), 0.0), flow(np.array([0.0, 1.0]), 0.0)])
    Gam = flow(np.array([0.0, 0.0]), 1.0)
    return Phi, Gam


def test_observer_model_is_the_zoh_of_the_design_model() -> None:
    d = design_observer(PAPER_MODEL, 0.05, 1.0, 50.0)
    K, wn, zeta = continuous(PAPER_MODEL)
    assert (d.K, d.wn, d.zeta) == pytest.approx((K, wn, zeta))
    assert (K, wn, zeta) == pytest.approx(TABLE1_K_WN_ZETA, rel=2e-3)
    Phi, Gam = _rk4_zoh(K, wn, zeta)
    assert_allclose(np.array(d.Phi), Phi, rtol=1e-9, atol=1e-12)
    assert_allclose(np.array(d.Gam), Gam, rtol=1e-9, atol=1e-12)
    # Its input-output behaviour is Table I's: the step responses agree tick by tick.
    x = np.zeros(2)
    y_ss = []
    for _ in range(400):
        y_ss.append(x[0])
        x = np.array(d.Phi) @ x + np.array(d.Gam)
    a1, a2 = PAPER_MODEL.a
    b1, b2 = PAPER_MODEL.b
    y = [0.0]
    for k in range(399):  # eq. (3) with u = 1 from tick 0 on
        y_prev = y[k - 1] if k >= 1 else 0.0
        y.append(-a1 * y[k] - a2 * y_prev + b1 + (b2 if k >= 1 else 0.0))
    assert_allclose(y_ss, y, rtol=0, atol=2e-3 * max(y))


def test_kalman_gain_solves_the_riccati_recursion() -> None:
    noise, qd, qw = 0.05, 1.0, 50.0
    d = design_observer(PAPER_MODEL, noise, qd, qw)
    F = np.eye(3)
    F[:2, :2] = d.Phi
    F[:2, 2] = d.Gam
    H = np.array([[1.0, 0.0, 0.0]])
    Q = np.diag([0.0, (qw * TS) ** 2, (qd * TS) ** 2])
    P = np.eye(3)
    for _ in range(200_000):  # the filter's covariance recursion, to its fixed point
        S = float((H @ P @ H.T)[0, 0]) + noise**2
        Kg = P @ H.T / S
        P_new = F @ (P - Kg @ H @ P) @ F.T + Q
        if np.max(np.abs(P_new - P)) < 1e-22:
            break
        P = P_new
    L = (P @ H.T / (float((H @ P @ H.T)[0, 0]) + noise**2))[:, 0]
    assert_allclose(d.L, L, rtol=1e-6)
    # The error dynamics (I - L H) F are stable.
    A = (np.eye(3) - np.outer(d.L, [1.0, 0.0, 0.0])) @ F
    assert max(abs(np.linalg.eigvals(A))) < 1.0


# -- one tick by hand ---------------------------------------------------------------------------


def test_hardware_tick_by_hand() -> None:
    """A tick with known estimates, delay 1 and a ramp reference, written out from the docs."""
    cfg = HardwareConfig(delay_ticks=1, eta=3.0, boundary_layer=2.0, slew_v_per_s=None)
    c = HardwareASMC(cfg)
    d = c.design
    # State after some ticks: estimates and the commands in flight.
    c._started = True
    c.theta_hat, c.omega_hat, c.d_hat = 1.0, 2.0, 0.1
    c._buf = [0.3, 0.4]  # u_{k-2} (acting now), u_{k-1} (in flight)
    c.u = 0.4
    ref = Reference("triangle", 30.0, 0.05)  # a straight line near t = 0.2 s
    win = RefWindow(ref, 40, TS)
    y = 1.05
    u = c.update(y, win)
    # By hand: time update with u_{k-2} = 0.3, measurement update, predict 1 tick with 0.4.
    (p00, p01), (p10, p11) = d.Phi
    g0, g1 = d.Gam
    l0, l1, l2 = d.L
    th, om, dd = 1.0, 2.0, 0.1
    th, om = p00 * th + p01 * om + g0 * (0.3 + dd), p10 * th + p11 * om + g1 * (0.3 + dd)
    inn = y - th
    th, om, dd = th + l0 * inn, om + l1 * inn, dd + l2 * inn
    thp = p00 * th + p01 * om + g0 * (0.4 + dd)
    omp = p10 * th + p11 * om + g1 * (0.4 + dd)

    def r(i: float) -> float:
        return ref.value((40 + i) * TS)

    K, wn, z = d.K, d.wn, d.zeta
    e = r(1) - thp
    de = (r(2) - r(0)) / (2 * TS) - omp
    sigma = de + cfg.lam * e
    sat = max(-1.0, min(1.0, sigma / cfg.boundary_layer))
    rc, rp, rm = r(1.5), r(2.5), r(0.5)
    u_ff = ((rp - 2 * rc + rm) / TS**2 + 2 * z * wn * (rp - rm) / (2 * TS) + wn**2 * rc) / (
        K * wn**2
    )
    u_fb = (-(wn**2) * e + (cfg.lam - 2 * z * wn) * de + cfg.k_s * sigma + cfg.eta * sat) / (
        K * wn**2
    )
    expect = max(-2.0, min(2.0, u_ff + u_fb - dd))
    assert u == pytest.approx(expect, rel=1e-12)
    assert c.s == pytest.approx(sigma, rel=1e-12)
    assert c.p_hat == pytest.approx(sum(PAPER_MODEL.b) * dd, rel=1e-12)
    assert c.e == pytest.approx(ref.value(40 * TS) - y)
    assert c._buf == [0.4, u]


def test_baseline_tick_by_hand() -> None:
    cfg = PidConfig(kp=0.2, ki=1.0, kd=0.01, tau_d=0.02, delay_ticks=2, slew_v_per_s=None)
    c = TwoDofPID(cfg)
    ref = Reference("pure_sine", 10.0, 0.5)
    c._started = True
    c._e_prev = 0.3
    c.u_i, c.u_d, c.u = 0.05, 0.01, 0.2
    y = ref.value(100 * TS) - 0.3
    u = c.update(y, RefWindow(ref, 100, TS))
    K, wn, z = continuous(PAPER_MODEL)

    def r(i: float) -> float:
        return ref.value((100 + i) * TS)

    rc, rp, rm = r(2.5), r(3.5), r(1.5)
    u_ff = ((rp - 2 * rc + rm) / TS**2 + 2 * z * wn * (rp - rm) / (2 * TS) + wn**2 * rc) / (
        K * wn**2
    )
    e = r(0) - y
    a = math.exp(-TS / 0.02)
    u_d = a * 0.01 + (1 - a) * 0.01 * (e - 0.3) / TS
    assert u == pytest.approx(u_ff + 0.2 * e + 0.05 + u_d, rel=1e-12)
    assert c.u_i == pytest.approx(0.05 + 1.0 * TS * e, rel=1e-12)


# -- behaviour in closed loop ------------------------------------------------------------------


def test_hardware_tracks_the_exact_model_without_noise() -> None:
    cfg = HardwareConfig(delay_ticks=0)
    ref = Reference("pure_sine", 20.0, 0.5)
    tr = simulate(ArxPlant(), HardwareASMC(cfg), ref, 10.0)
    m = tr.metrics(2.0)
    assert m["rmse_deg"] < 0.02 and m["saturated_fraction"] == 0.0
    # On the twin (0.05 deg sensor noise): smooth, where the paper's law (the old live default,
    # safe mode with a 0.5 deg boundary layer) hammers the valves.
    tr = simulate(make_plant("twin", seed=2), HardwareASMC(), ref, 10.0)
    m = tr.metrics(2.0)
    assert m["rmse_deg"] < 0.3 and m["chattering_v"] < 0.02 and m["saturated_fraction"] == 0.0
    tr_p = simulate(make_plant("twin", seed=2), make_controller(preset("safe").config), ref, 10.0)
    m_p = tr_p.metrics(2.0)
    assert m_p["chattering_v"] > 20 * m["chattering_v"] and m_p["saturated_fraction"] > 0.5


def test_slew_limit_holds_on_a_step() -> None:
    cfg = HardwareConfig(slew_v_per_s=10.0)
    ref = Reference("step", 30.0, step_time_s=0.5)
    tr = simulate(make_plant("twin", seed=0), HardwareASMC(cfg), ref, 3.0)
    du = np.abs(np.diff(tr.u))
    assert du.max() <= 10.0 * TS + 1e-12
    assert du.max() == pytest.approx(10.0 * TS)  # the step does reach the limit
    assert abs(tr.theta[-1] - 30.0) < 1.0


def test_observer_fed_the_applied_command_does_not_wind_up() -> None:
    """Saturated for seconds (40 deg under 10 kg needs more than 2 V): d_hat stays physical."""
    cfg = HardwareConfig()
    tr = simulate(
        make_plant("twin", load_kg=10.0, seed=0), HardwareASMC(cfg), Reference("constant", 60.0), 4
    )
    assert np.mean(np.abs(tr.u) >= 2.0) > 0.5  # it is saturated most of the time
    d_hat = tr.p_hat / sum(PAPER_MODEL.b)  # V
    assert np.all(np.abs(d_hat) < 3.0)


def test_bumpless_start_from_a_held_command() -> None:
    plant = ArxPlant()
    for _ in range(600):  # settle at the angle u = 0.5 V holds
        plant.write(0.5)
        plant.read()
    y0 = plant.read()
    for cls in (HardwareASMC, TwoDofPID):
        c = cls()
        c.reset(u_prev=0.5)
        u = c.update(y0, RefWindow(Reference("constant", y0), 0, TS))
        assert u == pytest.approx(0.5, abs=1e-3), cls.__name__


def test_switching_law_live_starts_from_the_applied_command() -> None:
    old = SlidingModeController(TABLE2_GAINS["asmc"])
    old.u = 0.8
    new = switch_controller(old, HardwareConfig())
    assert isinstance(new, HardwareASMC) and new.u == 0.8
    same = switch_controller(new, HardwareConfig(lam=10.0))
    assert same is new and new.config.lam == 10.0 and new.u == 0.8


def test_load_step_disturbance_estimate_settles_and_error_returns() -> None:
    """Issue acceptance: a 5 kg step under `hardware` on the twin -- p_hat settles to p_true
    within 0.5 s and |e| is back inside its steady band within 1 s."""
    t_step = 5.0
    tr = simulate(
        make_plant("twin", seed=1),
        make_controller(preset("hardware").config),
        Reference("constant", 15.0),
        8.0,
        load_events=[(t_step, 5.0)],
    )
    t, p_hat, p_true, e = tr.t, tr.p_hat, tr.p_true, np.abs(tr.e)
    before = (t >= t_step - 2.0) & (t < t_step)
    settled = (t >= t_step + 1.5) & (t < t_step + 3.0)
    step = float(np.mean(p_true[settled]) - np.mean(p_true[before]))
    assert step < -0.01  # 5 kg pulls: about (b1 + b2) x -0.49 V = -0.012 deg
    after = (t >= t_step + 0.5) & (t < t_step + 1.0)
    assert abs(np.mean(p_hat[after]) - np.mean(p_true[after])) < 0.1 * abs(step)
    assert abs(np.mean(p_hat[before]) - np.mean(p_true[before])) < 0.1 * abs(step)
    band = 1.25 * np.percentile(e[before], 99)
    assert np.percentile(e[(t >= t_step + 1.0) & (t < t_step + 3.0)], 99) <= band
    assert e[(t >= t_step) & (t < t_step + 0.5)].max() > 3 * band  # the step was felt


@pytest.mark.parametrize("kind", list(KINDS))
def test_every_kind_runs_through_the_tick_function(kind: str) -> None:
    cfg = KINDS[kind].default_config()
    if kind in ("asmc", "smc"):
        cfg = cfg.with_changes(mode="safe", boundary_layer=1.0)
    ref = Reference("pure_sine", 10.0, 0.2)
    plant = ArxPlant(noise_std_deg=0.02, seed=3)
    ctrl = make_controller(cfg)
    samples = [tick(k, plant, ctrl, ref) for k in range(400)]
    tr = simulate(ArxPlant(noise_std_deg=0.02, seed=3), make_controller(cfg), ref, 2.0)
    assert_allclose(np.array([s.u for s in samples]), tr.u, rtol=0, atol=0)
    assert np.all(np.isfinite(tr.theta)) and np.max(np.abs(tr.theta)) < 15.0


# -- safe state -----------------------------------------------------------------------------


def test_safe_state_modes() -> None:
    assert [SafeState("hold", 0.7, 10).command(k) for k in (10, 500)] == [0.7, 0.7]
    assert SafeState("vent", 0.7, 10).command(10) == 0.0
    ramp = [SafeState("ramp", 0.8, 10, ramp_ticks=4).command(k) for k in range(10, 16)]
    assert ramp == pytest.approx([0.6, 0.4, 0.2, 0.0, 0.0, 0.0])
    pol = SafePolicy()
    assert pol.mode_for("estop") == "hold" and SafePolicy(estop="vent").mode_for("estop") == "vent"
    assert [pol.mode_for(c) for c in ("stop", "fault", "measurement")] == ["hold"] * 3
    assert [pol.mode_for(c) for c in ("theta_limit", "diverging", "loop_error")] == ["ramp"] * 3
    with pytest.raises(ValueError, match="estop must be one of"):
        SafePolicy(estop="drop")  # type: ignore[arg-type]


def test_a_runaway_trip_ramps_instead_of_holding() -> None:
    ctrl = HardwareASMC()
    ctrl.u = 1.5
    guard = Guard(theta_limit_deg=-1.0)  # every reading is "beyond the limit"
    sample, trip = guarded_tick(
        0, ArxPlant(), ctrl, Reference("constant", 0.0), guard=guard, policy=SafePolicy(ramp_s=1.0)
    )
    assert trip is not None and trip.cause == "theta_limit" and trip.safe.mode == "ramp"
    assert sample.u == pytest.approx(1.5 * (1 - 1 / 200))


def test_ramp_in_reference_is_smooth_at_both_ends() -> None:
    base = Reference("pure_sine", 20.0, 0.5)
    r = RampIn(base, 7.0, 1.0)
    assert r.value(0.0) == 7.0 and r.value(-1.0) == 7.0
    assert r.value(1.0) == base.value(1.0) and r.value(3.3) == base.value(3.3)
    h = 1e-4
    for t0 in (0.0, 1.0):  # rate and acceleration match the pieces on either side
        rate_l = (r.value(t0) - r.value(t0 - h)) / h
        rate_r = (r.value(t0 + h) - r.value(t0)) / h
        assert rate_l == pytest.approx(rate_r, abs=0.02)
    with pytest.raises(ValueError, match="ramp_s"):
        RampIn(base, 0.0, -1.0)


# -- command health --------------------------------------------------------------------------


def test_command_health_window_equals_the_batch_metrics() -> None:
    rng = np.random.default_rng(5)
    u = np.cumsum(rng.normal(0, 0.05, 300)).clip(-2, 2)
    u_raw = u * 1.2
    h = CommandHealth(TS, window=1000)
    for a, b in zip(u, u_raw, strict=True):
        h.push(float(a), abs(float(b)) > 2.0)
    snap = h.snapshot()
    assert snap["saturated_fraction"] == pytest.approx(saturated_fraction(u_raw, 2.0))
    # mean |du| over the window counts the first tick's du = 0 (no previous command)
    assert snap["mean_abs_du_v"] == pytest.approx(chattering_index(u) * 299 / 300)
    assert snap["du_flips_per_s"] == pytest.approx(du_sign_flips_per_s(u, TS) * 299 / 300)


def test_command_health_levels() -> None:
    h = CommandHealth(TS, window=200)
    for k in range(400):  # a +-2 V relay at the Nyquist rate
        h.push(2.0 if k % 2 else -2.0, True)
    s = h.snapshot()
    assert s["level"] == "red" and s["du_flips_per_s"] == pytest.approx(200.0, rel=0.01)
    assert s["mean_abs_du_v"] == pytest.approx(4.0) and s["window_s"] == pytest.approx(1.0)
    h.reset()
    for k in range(400):  # a slow sine, dithering below the valve's sensitivity
        h.push(0.5 * math.sin(0.5 * k * TS) + (0.004 if k % 2 else -0.004), False)
    assert h.snapshot()["level"] == "ok" and h.snapshot()["du_flips_per_s"] == 0.0


def test_reversals_are_counted_through_the_valve_dead_band() -> None:
    u = [0.0, 0.1, 0.2, 0.1, 0.0, 0.005, 0.0, 0.1]
    # up, down (1), tiny up 5 mV inside the band (no), up again: down -> up (2)
    assert du_sign_flips_per_s(u, TS) * (len(u) - 1) * TS == pytest.approx(2)
    assert du_sign_flips_per_s(u, TS, deadband_v=0.0) * (len(u) - 1) * TS == pytest.approx(4)


@pytest.mark.parametrize("b1", [0.0, 5e-4, -9.99e-4])
def test_one_b1_rule_for_every_law_and_for_a_model_switch(b1: float) -> None:
    # The laws' constructors and set_model, and PUT /api/model's check, refuse the same b1.
    from pam_control.controllers import B1_MIN, check_design_model, design_problems

    model = ArxModel(a=PAPER_MODEL.a, b=(b1, 0.0124))
    with pytest.raises(ValueError, match=rf"\|b1\| >= {B1_MIN} deg/V"):
        check_design_model(model)
    problems, _ = design_problems(list(model.a), list(model.b))
    assert problems[0] == f"b: b1 must be away from zero, |b1| >= {B1_MIN} deg/V (got {b1:.6g})"
    check_design_model(ArxModel(a=PAPER_MODEL.a, b=(B1_MIN, 0.0005)))  # the bound itself passes


@pytest.mark.parametrize("cls", [ControllerConfig, HardwareConfig, PidConfig])
def test_each_settings_default_is_its_params(cls: type) -> None:
    # A default is written once, in its Param record: the dataclass field takes it from there.
    import dataclasses

    fields = [f for f in dataclasses.fields(cls) if f.name != "kind"]
    assert [f.name for f in fields] == [p.name for p in cls.PARAMS]
    for f, p in zip(fields, cls.PARAMS, strict=True):
        assert f.default == p.default, f.name
        assert type(f.default) is type(p.default), f.name
    assert cls().to_dict() == {"type": cls().kind, **{p.name: p.default for p in cls.PARAMS}}
