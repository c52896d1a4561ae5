"""Commissioning: the stage estimators on synthetic data with a known answer, the stage drivers
with their window guard, and the sequence on the simulated plants (no wall clock: time is k Ts).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.signal import lfilter, lsim

from pam_control.commissioning.estimators import (
    dead_time_figures,
    delay_lag_figures,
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


def _lagged_plant_response(
    u: np.ndarray, delay_s: float, tau_s: float, sub: int = 20
) -> np.ndarray:
    """theta[k] (deg) read before u[k]: the joint behind a first-order lag tau_s and a delay
    delay_s, simulated on a grid ``sub`` times finer than the tick (the command held over each
    tick and delayed on that grid; the continuous system by :func:`scipy.signal.lsim`)."""
    h = TS / sub
    nd = round(delay_s / h)
    uf = np.concatenate((np.zeros(nd), np.repeat(u, sub)))[: u.size * sub]
    den = np.polymul([1.0, 2.0 * ZETA_TRUE * WN_TRUE, WN_TRUE**2], [tau_s, 1.0])
    _, y, _ = lsim(([K_TRUE * WN_TRUE**2], den), uf, np.arange(uf.size) * h, interp=False)
    return np.asarray(y[::sub], dtype=float)


@pytest.mark.parametrize(("nk", "tau_s"), [(4, 0.04), (0, 0.025), (7, 0.0)])
def test_the_delay_and_the_lag_are_told_apart(nk: int, tau_s: float) -> None:
    u = design_excitation("prbs", 4000, 0.3, seed=2)
    rng = np.random.default_rng(10 + nk)
    theta = _lagged_plant_response(u, nk * TS, tau_s) + rng.normal(0.0, 0.08, u.size)
    # a slow drift on top (a muscle's creep): projected out, it must not move the figures
    theta += 0.1 * np.arange(u.size) * TS
    f = delay_lag_figures(theta, u, TS, max_ticks=nk + 6)
    assert abs(f["delay_ticks"] - nk) <= 1 and f["delay_ms"] == f["delay_ticks"] * 5.0
    # a tick of delay and a 5 ms lag differ at the noise's level (the 7-tick case reads 6 ticks
    # and 5.1 ms): their sum, the response's mean delay, is what is pinned to half a tick
    assert abs(f["delay_ms"] + f["lag_ms"] - (nk * 5.0 + tau_s * 1e3)) <= 2.5
    if tau_s >= 0.02:
        assert_allclose(f["lag_ms"], tau_s * 1e3, rtol=0.05)
    assert_allclose(f["K_deg_per_v"], K_TRUE, rtol=0.03)
    assert_allclose([f["wn_rad_s"], f["zeta"]], [WN_TRUE, ZETA_TRUE], rtol=0.05)
    assert f["fit_rms_deg"] < 0.1
    assert len(f["residual_deg"]) == nk + 7


def test_the_lagged_reference_response_is_the_zoh_model_without_a_lag() -> None:
    """The tests' independent simulation against the ARX difference equation (tau = 0)."""
    u = design_excitation("prbs", 1000, 0.3, seed=2)
    assert_allclose(_lagged_plant_response(u, 4 * TS, 0.0), _plant_response(u, 4), atol=1e-9)


def test_a_pure_delay_model_takes_up_the_lag_as_delay() -> None:
    """Why the fit with the lag apart: a pure delay alone reads the lag as more delay."""
    u = _pulses()
    rng = np.random.default_rng(5)
    theta = _lagged_plant_response(u, 0.02, 0.04) + rng.normal(0.0, 0.02, u.size)
    pure = dead_time_figures(theta, u, TS, max_ticks=20)
    assert pure["dead_ticks"] >= 8  # 20 ms of delay + 40 ms of lag read as >= 40 ms
    up = design_excitation("prbs", 4000, 0.3, seed=2)
    th2 = _lagged_plant_response(up, 0.02, 0.04) + rng.normal(0.0, 0.02, up.size)
    f = delay_lag_figures(th2, up, TS, max_ticks=pure["dead_ticks"] + 1)
    assert f["delay_ticks"] == 4
    assert f["lag_ms"] == pytest.approx(40.0, rel=0.1)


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
    with pytest.raises(ValueError, match="max_ticks must be"):
        delay_lag_figures(np.zeros(500), np.zeros(500), TS, max_ticks=-1)
    with pytest.raises(ValueError, match="too short"):
        delay_lag_figures(np.zeros(50), np.zeros(50), TS, max_ticks=10)
    with pytest.raises(ValueError, match="max_lag_s must be"):
        delay_lag_figures(np.zeros(500), np.zeros(500), TS, max_ticks=1, max_lag_s=0.0)


# -- the stage drivers and the window guard --------------------------------------------------

from pam_control.commissioning.drivers import (  # noqa: E402
    ClosedLoopDriver,
    SequenceDriver,
    Window,
)
from pam_control.commissioning.sequence import (  # noqa: E402
    STAGES,
    CommissionSettings,
    commissioning_steps,
    run_commissioning,
)
from pam_control.controllers import (  # noqa: E402
    HardwareConfig,
    config_from_dict,
    make_controller,
    preset,
)
from pam_control.loop import guarded_tick  # noqa: E402
from pam_control.plants.registry import make_plant  # noqa: E402
from pam_control.plants.rigfaults import InvertTheta, StuckSensor  # noqa: E402
from pam_control.plants.wrappers import InputGain  # noqa: E402
from pam_control.references import Reference  # noqa: E402


class _Const:
    def __init__(self, r: float) -> None:
        self.r = r

    def value(self, t: float) -> float:
        return self.r


def _drive(plant: object, driver: object, ref: object, limit: int = 20000) -> list[float]:
    """Run a driver through the guarded tick to its end; the true angles (deg)."""
    out = []
    k = 0
    while not driver.finished and k < limit:  # type: ignore[attr-defined]
        guarded_tick(k, plant, driver, ref)  # type: ignore[arg-type]
        out.append(plant.theta_true)  # type: ignore[attr-defined]
        k += 1
    return out


def test_the_window_stops_a_closed_loop_driven_the_wrong_way_before_it_leaves() -> None:
    plant = InvertTheta(make_plant("twin", seed=0))
    rest = plant.read()
    plant.reset()
    win = Window(rest, 10.0, 0.0, 2.0)  # the command limit wide open: only the window acts
    ctrl = make_controller(preset("hardware").config)
    from pam_control.references import RampIn

    d = ClosedLoopDriver("verification_small", ctrl, 2000, TS, win)
    theta = _drive(plant, d, RampIn(Reference("pure_sine", 5.0, 0.25), rest, 1.0))
    assert d.stopped is not None and "stopped before the window" in d.stopped
    assert d.finished and len(theta) < 2000
    assert max(abs(t - rest) for t in theta) < 10.0  # never left, settling included


def test_the_window_stops_an_open_loop_pulse_on_a_rig_stronger_than_expected() -> None:
    plant = InputGain(make_plant("twin", seed=0), 3.0)  # 83 deg/V: 0.3 V would be 25 deg
    rest = 0.0
    d = SequenceDriver("dead_time", [0.0] * 40 + [0.3] * 400 + [0.0] * 100, TS, Window(rest))
    theta = _drive(plant, d, _Const(rest))
    assert d.stopped is not None
    assert max(abs(t - rest) for t in theta) < 10.0


def test_a_command_beyond_the_limit_is_never_applied() -> None:
    plant = make_plant("twin", seed=0)
    d = SequenceDriver("x", [0.5] * 10 + [0.0] * 10, TS, Window(0.0, 10.0, 0.1, 0.3))
    _drive(plant, d, _Const(0.0))
    assert d.clipped == 10
    assert max(d.u_log) == pytest.approx(0.4) and min(d.u_log) == pytest.approx(0.1)


def test_window_settings_are_validated_by_name() -> None:
    with pytest.raises(ValueError, match="half_width_deg"):
        Window(0.0, 0.0)
    with pytest.raises(ValueError, match="du_limit_v"):
        Window(0.0, 10.0, 0.0, 3.0)


# -- the sequence offline ---------------------------------------------------------------------

FAST = CommissionSettings(ident_s=20.0, verify_s=10.0, small_s=6.0, tune_budget=0)


def test_the_twin_commissions_through_every_stage() -> None:
    r = run_commissioning(make_plant("twin", seed=0, load_kg=1.0), FAST)
    assert r["ok"], [s["message"] for s in r["stages"]]
    assert [s["name"] for s in r["stages"]] == list(STAGES)
    assert all(set(s) == {"name", "ok", "figures", "message", "run_id"} for s in r["stages"])
    assert r["sign"] == "normal" and r["dead_time_ms"] == 0.0
    m = r["model"]
    assert m["b"][0] > 0.0 and m["b"][1] > 0.0 and m["nk"] == 0
    assert_allclose([m["K"], m["wn"], m["zeta"]], [27.8, 6.06, 0.714], rtol=0.12)
    config_from_dict(r["controller"], whole=True)  # a body PUT /api/controller accepts
    v = r["verification"]
    assert v["saturated_fraction"] <= 0.01 and v["mean_abs_du_v"] <= 0.05
    assert r["profile_data"]["controller"] == r["controller"]
    assert set(r["traces"]) >= {"link", "sensor", "polarity", "dead_time", "identification"}


def test_the_design_stage_tunes_on_variants_of_the_identified_model() -> None:
    from dataclasses import replace

    from pam_control.commissioning.robust import RobustSettings, robust_design

    calls: list[tuple[Any, ...]] = []

    def tuner(*args: Any) -> Any:  # what the live job passes: here, the same function, counted
        calls.append(args)
        return robust_design(*args)

    cfg = replace(FAST, tune_budget=6)
    steps = commissioning_steps(0.005, cfg, tuner=tuner)
    plant = make_plant("twin", seed=0, load_kg=1.0)
    r = run_commissioning(plant, cfg)  # the default tuner, in this process
    assert r["ok"], [s["message"] for s in r["stages"]]
    design = next(s for s in r["stages"] if s["name"] == "design")
    t = design["figures"]["tuner"]
    assert t["budget"] == 6 and 1 <= t["n_evaluations"] <= 6 and t["cost"] <= t["start_cost"]
    # the tuner's figures are robust_design's on the identified model, recomputed here
    m = r["model"]
    hw = HardwareConfig(delay_ticks=m["nk"], noise_deg=max(0.01, _noise(r)))
    best, again = robust_design(
        hw,
        m["K"],
        m["wn"],
        m["zeta"],
        m["nk"],
        max(0.01, _noise(r)),
        0.005,
        RobustSettings(budget=6, seed=cfg.seed),
    )
    assert again == {key: t[key] for key in again}
    # what was verified is what the tuner chose, if on the model with the measured noise it is
    # no worse than the design in any figure (else the design)
    if t["chosen"] == "tuned":
        chk = t["check"]
        no_worse = all(
            chk["tuned"][where][fig] <= chk["designed"][where][fig]
            for where in ("operator", "small")
            for fig in ("rmse_deg", "saturated_fraction", "mean_abs_du_v")
        )
        assert t["kept"] is (no_worse and chk["tuned"]["small"]["mean_abs_du_v"] <= 0.05)
    if t["chosen"] == "tuned" and t["kept"]:
        assert r["controller"] == best.to_dict()
        assert design["figures"]["tuned"] == r["verification"]["predicted"]
        assert "tuned on" in design["message"]
    else:
        assert r["controller"] == hw.to_dict()
        assert "tuned" not in design["figures"]
    # a tuner passed in is the one called, with the same arguments
    from pam_control.commissioning.sequence import _run_stage

    k = 0
    try:
        spec = next(steps)
        plant2 = make_plant("twin", seed=0, load_kg=1.0)
        while True:
            rec, k = _run_stage(plant2, spec, k, None)
            spec = steps.send(rec)
    except StopIteration as stop:
        r2 = stop.value
    assert len(calls) == 1 and calls[0][0] == hw
    assert r2["controller"] == r["controller"]


def _noise(r: dict[str, Any]) -> float:
    return float(
        next(s for s in r["stages"] if s["name"] == "sensor")["figures"]["noise_sigma_deg"]
    )


def test_a_tune_budget_out_of_bounds_names_itself() -> None:
    for bad in (-1, 401, 2.5):
        with pytest.raises(ValueError, match=r"^tune_budget must be an integer in \[0, 400\]"):
            CommissionSettings(tune_budget=bad)  # type: ignore[arg-type]


def test_dead_time_is_measured_and_designed_for() -> None:
    from dataclasses import replace

    from pam_control.plants.twin import DEFAULT_PARAMS, TwinPlant

    plant = TwinPlant(seed=0, load_kg=1.0, params=replace(DEFAULT_PARAMS, dead_time_s=0.035))
    r = run_commissioning(plant, FAST, compare_preset=False)
    assert abs(r["dead_time_ms"] - 35.0) <= 5.0
    assert r["model"]["b"][0] > 0.0  # the delay is nk, not folded into b1
    assert r["controller"]["delay_ticks"] == r["model"]["nk"]


def test_twin_itv_reads_its_transport_delay_and_its_pressure_lag_apart() -> None:
    """twin-itv: 20 ms transport delay, regulators lagging 25 ms (filling) and 58 ms
    (exhausting) at P0 (``prop_band / rate``); the pair's force lags their mean, 41.6 ms."""
    from pam_control.plants.twin import ITV2030_PARAMS, valve_flow_rate_mpa_s
    from pam_control.valves import P0_MPA

    p = ITV2030_PARAMS
    lag_truth = 0.5 * sum(
        p.prop_band_mpa / valve_flow_rate_mpa_s(p, P0_MPA, filling) for filling in (True, False)
    )
    r = run_commissioning(make_plant("twin-itv", seed=0, load_kg=1.0), FAST, compare_preset=False)
    assert r["ok"], [s["message"] for s in r["stages"]]
    m = r["model"]
    assert abs(r["dead_time_ms"] - 20.0) <= 5.0 and m["transport_delay_ms"] == r["dead_time_ms"]
    assert m["lag_ms"] == pytest.approx(lag_truth * 1e3, rel=0.1)
    # the design model keeps the pure delay that holds both, and designs for it
    assert m["nk"] * 5.0 >= r["dead_time_ms"] + 0.5 * m["lag_ms"]
    assert r["controller"]["delay_ticks"] == m["nk"]


def test_the_design_stage_keeps_a_smoother_design_when_the_designed_command_is_busier(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """On the identified model with noise, the designed command busier than the preset's: the
    first smoother design (the observer for more noise) no worse in every figure is kept."""
    import pam_control.commissioning.sequence as seq

    calls: list[float] = []

    def fake(conf: Any, *args: Any) -> dict[str, float]:
        nd = float(conf.noise_deg)
        calls.append(nd)
        if conf == seq.preset("hardware").config:
            return {"rmse_deg": 0.2, "saturated_fraction": 0.0, "mean_abs_du_v": 0.010}
        # the designed one (the first call) and x1.5 are busier than the preset, x2 is not
        du = 0.012 if len(calls) <= 3 else 0.009
        return {"rmse_deg": 0.1, "saturated_fraction": 0.0, "mean_abs_du_v": du}

    monkeypatch.setattr(seq, "_noisy_figures", fake)
    r = run_commissioning(make_plant("twin", seed=0, load_kg=1.0), FAST, compare_preset=False)
    assert r["ok"], [s["message"] for s in r["stages"]]
    design = next(s for s in r["stages"] if s["name"] == "design")
    noise = calls[0]
    assert calls[2:] == pytest.approx([1.5 * noise, 2.0 * noise])
    assert design["figures"]["health"]["chosen"] == "smoothed (noise x2)"
    assert "smoothed (noise x2) kept" in design["message"]
    assert r["controller"]["noise_deg"] == pytest.approx(2.0 * noise)
    assert r["verification"]["controller_used"] == "smoothed (noise x2)"

    calls.clear()
    monkeypatch.setattr(
        seq,
        "_noisy_figures",
        lambda conf, *a: (
            {"rmse_deg": 0.2, "saturated_fraction": 0.0, "mean_abs_du_v": 0.010}
            if conf == seq.preset("hardware").config
            else {"rmse_deg": 0.1, "saturated_fraction": 0.02, "mean_abs_du_v": 0.009}
        ),
    )
    r = run_commissioning(make_plant("twin", seed=0, load_kg=1.0), FAST, compare_preset=False)
    assert r["controller"] == seq.preset("hardware").config.to_dict()
    assert r["verification"]["controller_used"] == "preset"


def test_a_busier_designed_command_on_the_rig_is_verified_again_smoother() -> None:
    """twin 35 ms, valves 35 % weaker: measured on the plant the designed command is busier than
    the preset's (0.0151 against 0.0148 V per tick); a smoother design is verified and kept."""
    from dataclasses import replace

    from pam_control.plants.twin import DEFAULT_PARAMS, TwinPlant

    plant = InputGain(
        TwinPlant(seed=0, load_kg=1.0, params=replace(DEFAULT_PARAMS, dead_time_s=0.035)), 0.65
    )
    r = run_commissioning(plant, CommissionSettings(tune_budget=0))
    assert r["ok"], [s["message"] for s in r["stages"]]
    v = r["verification"]
    tried = v["smoothed"]
    assert tried and "verification_smoothed_1" in r["traces"]
    assert v["controller_used"] == f"smoothed (noise x{tried[-1]['noise_factor']:g})"
    assert v["health_no_worse_than_preset"]
    for key in ("rmse_deg", "saturated_fraction", "mean_abs_du_v"):
        assert v[key] == tried[-1][key] <= v["preset"][key]
    assert r["profile_data"]["controller"] == r["controller"]
    design_noise = next(s for s in r["stages"] if s["name"] == "design")["figures"]["controller"]
    assert r["controller"]["noise_deg"] == pytest.approx(
        design_noise["noise_deg"] * tried[-1]["noise_factor"]
    )


def test_an_inverted_sign_stops_at_polarity_with_the_fix_inside_the_window() -> None:
    plant = InvertTheta(make_plant("twin", seed=0, load_kg=1.0))
    r = run_commissioning(plant, FAST)
    assert not r["ok"] and r["failed_stage"] == "polarity" and r["sign"] == "inverted"
    msg = r["stages"][-1]["message"]
    assert "--invert-theta" in msg and "PAM_INVERT_THETA" in msg and "swap the valves" in msg
    center = r["window"]["center_deg"]
    for tr in r["traces"].values():
        assert np.max(np.abs(tr.theta - center)) < 10.0
    assert "verification" not in r["traces"]  # the loop was never closed


def test_a_stuck_sensor_stops_at_the_sensor_stage() -> None:
    r = run_commissioning(StuckSensor(make_plant("twin", seed=0)), FAST)
    assert not r["ok"] and r["failed_stage"] == "sensor"
    assert r["stages"][-1]["figures"]["stuck"] is True
    assert "stuck sensor" in r["stages"][-1]["message"]


@pytest.mark.parametrize("at_tick", [100, 900, 1500, 2500])
def test_an_abort_on_any_tick_stops_the_stage_in_the_safe_state_with_its_record(
    at_tick: int,
) -> None:
    asked: list[int] = []

    def abort(k: int) -> bool:
        asked.append(k)
        return k >= at_tick

    r = run_commissioning(make_plant("twin", seed=0), FAST, abort=abort)
    assert not r["ok"]
    last = r["stages"][-1]
    assert not last["ok"] and f"aborted at tick {at_tick}" in last["message"]
    assert asked == list(range(at_tick + 1))  # asked before every tick, and it stopped there
    tr = r["traces"][last["name"]]
    assert len(tr) > 0
    assert np.isnan(tr.s[-1])  # the recorded run ends in hold ticks (the safe state)
    assert tr.u[-1] == 0.0  # holding the command that held the joint still (the bias)
    assert r["stages"][-1]["name"] == r["failed_stage"]


# -- the command (server/cli/commission.py; the entry point is the lead's line) ----------------


def _commission_cli(argv: list[str]) -> int:
    import argparse

    from pam_control.cli.common import Parser
    from server.cli.commission import register_commission

    parser = Parser(prog="pam-control")
    sub = parser.add_subparsers(dest="command", parser_class=Parser)
    register_commission(sub)
    args: argparse.Namespace = parser.parse_args(argv)
    status: int = args.func(args)
    return status


def test_the_command_exits_0_when_ready_with_the_json(tmp_path: object, capsys: object) -> None:
    import json
    from pathlib import Path

    out = Path(str(tmp_path)) / "c.json"
    assert _commission_cli(["commission", "--plant", "twin", "--yes", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["ok"] is True and r["sign"] == "normal" and r["profile"] == "rig"
    assert {"a", "b", "K", "wn", "zeta"} <= set(r["model"])
    assert {"rmse_deg", "saturated_fraction", "mean_abs_du_v"} <= set(r["verification"])
    assert [s["name"] for s in r["stages"]] == list(STAGES)


def test_the_command_names_the_failing_stage(capsys: pytest.CaptureFixture[str]) -> None:
    # the twin read through the sign setting is a rig wired the wrong way
    assert _commission_cli(["commission", "--plant", "twin", "--invert-theta", "--yes"]) == 1
    err = capsys.readouterr().err
    assert "stopped at stage polarity" in err and "--invert-theta" in err


def test_the_command_asks_before_a_stage_that_moves_the_joint(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr("builtins.input", lambda prompt: "n")
    assert _commission_cli(["commission", "--plant", "twin"]) == 1
    assert "stopped at stage sensor: declined by the operator" in capsys.readouterr().err


@pytest.mark.slow
def test_a_prbs_the_window_stops_is_run_again_at_half_the_amplitude() -> None:
    """twin-itv with 35 ms more dead time: the pulses' gain lets the first PRBS drift to the
    window's edge; the guard stops it, the joint settles, and the second at half the amplitude
    identifies the rig, which then commissions through, never outside the window."""
    from dataclasses import replace

    from pam_control.plants.twin import ITV2030_PARAMS, TwinPlant

    plant = TwinPlant(
        seed=0, load_kg=1.0, params=replace(ITV2030_PARAMS, dead_time_s=0.055), name="twin-itv"
    )
    plant.start()
    plant.arm(True)
    res = run_commissioning(plant, CommissionSettings(seed=0), confirm=None)
    assert res["ok"] is True, res.get("message", res)
    ident = next(s for s in res["stages"] if s["name"] == "identification")
    first = ident["figures"]["first_try"]
    assert first["stopped"].startswith("stopped before the window")
    assert ident["figures"]["amplitude_v"] == pytest.approx(0.5 * first["amplitude_v"])
    traces = res["traces"]
    assert "identification" in traces and "identification_smaller" in traces
    w = res["window"]
    lo, hi = w["center_deg"] - w["half_width_deg"], w["center_deg"] + w["half_width_deg"]
    for name in ("identification", "identification_smaller"):
        theta = np.asarray(traces[name]["theta"], dtype=float)
        assert lo <= theta.min() and theta.max() <= hi, name
    # the identified delay and lag beside the truth (55 ms of transport delay)
    assert abs(res["dead_time_ms"] - 55.0) <= 5.0
