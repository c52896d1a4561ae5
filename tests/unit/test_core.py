"""Core numerics: model, valves, controller settings, references, simulator, batch, metrics."""

from __future__ import annotations

import dataclasses
import io
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pam_control.controllers import (
    TABLE2_GAINS,
    ControllerConfig,
    GainError,
    SlidingModeController,
)
from pam_control.metrics import (
    chattering_index,
    control_effort,
    error_split,
    iae,
    max_abs,
    rmse,
    saturated_fraction,
    steady_state_start_s,
    window_mask,
)
from pam_control.model import PAPER_MODEL, ArxModel, continuous, zoh
from pam_control.plants.arx import ArxPlant, draw_mismatch
from pam_control.references import Reference, ReferenceError
from pam_control.simulate import Simulator, Trace, simulate, simulate_batch
from pam_control.valves import U_MAX_V, pressures_mpa, valve_voltages

# -- model ------------------------------------------------------------------------------------


def test_table_one_is_the_continuous_plant() -> None:
    K, wn, zeta = continuous(PAPER_MODEL)
    assert K == pytest.approx(27.8, rel=2e-3)
    assert wn == pytest.approx(6.06, rel=2e-3)
    assert zeta == pytest.approx(0.714, rel=2e-3)
    assert PAPER_MODEL.is_stable()


def test_printed_a2_sign_is_unstable() -> None:
    printed = ArxModel(a=(-1.9567, -0.9576), b=(0.0126, 0.0124))
    assert not printed.is_stable()
    assert max(abs(p) for p in printed.poles()) == pytest.approx(2.36, abs=0.01)


@pytest.mark.parametrize(
    ("K", "wn", "zeta"), [(27.8, 6.06, 0.714), (10.0, 20.0, 0.2), (3.0, 2.0, 1.5), (1.0, 50.0, 1.0)]
)
def test_zoh_round_trip(K: float, wn: float, zeta: float) -> None:
    m = zoh(K, wn, zeta, 0.005)
    K2, wn2, zeta2 = continuous(m)
    assert_allclose([K2, wn2, zeta2], [K, wn, zeta], rtol=1e-5)


def test_zoh_step_response_matches_continuous_solution() -> None:
    """The discrete step response equals y(t) = K[1 - e^{-s t}(cos wd t + s/wd sin wd t)]."""
    K, wn, zeta, Ts = 27.8, 6.06, 0.714, 0.005
    m = zoh(K, wn, zeta, Ts)
    sig, wd = zeta * wn, wn * math.sqrt(1 - zeta**2)
    y = [0.0, 0.0]
    for k in range(1, 400):
        y_next = m.predict((y[-1], y[-2]), (1.0, 1.0 if k > 1 else 0.0))
        y.append(y_next)
        t = k * Ts
        exact = K * (1 - math.exp(-sig * t) * (math.cos(wd * t) + sig / wd * math.sin(wd * t)))
        assert y_next == pytest.approx(exact, rel=1e-9, abs=1e-9)


def test_continuous_rejects_negative_real_pole() -> None:
    with pytest.raises(ValueError, match="no continuous-time equivalent"):
        continuous(ArxModel(a=(0.5, 0.0), b=(1.0, 0.0)))


def test_mismatch_draws_are_stable_and_within_bounds() -> None:
    for seed in range(20):
        m = draw_mismatch(seed)
        assert m.is_stable()
        assert abs(m.a[0] - PAPER_MODEL.a[0]) <= 0.0092 + 1e-12
        assert abs(m.b[1] - PAPER_MODEL.b[1]) <= 0.0049 + 1e-12
    assert draw_mismatch(3) == draw_mismatch(3)


# -- valves -----------------------------------------------------------------------------------


def test_valves_eq_2() -> None:
    assert U_MAX_V == 2.0
    assert valve_voltages(0.0) == (2.0, 2.0)
    assert valve_voltages(1.5) == (3.5, 0.5)
    assert valve_voltages(-2.0) == (0.0, 4.0)
    assert pressures_mpa(0.0) == pytest.approx((0.2, 0.2))
    assert pressures_mpa(1.0) == pytest.approx((0.3, 0.1))
    assert pressures_mpa(-2.0) == pytest.approx((0.005, 0.4))  # valve floor 0.005 MPa


# -- controller settings ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"k_sw": 0.0}, r"k_sw must be in \(0, 90\] deg \(got 0.0\)"),
        ({"k_sw": -1.0}, r"k_sw must be in \(0, 90\] deg"),
        ({"k_sw": 91.0}, r"k_sw must be in \(0, 90\] deg"),
        ({"alpha": 1.0}, r"alpha must be in \(0, 1\)"),
        ({"alpha": 0.0}, r"alpha must be in \(0, 1\)"),
        ({"phi": 0.0}, r"phi must be in \(0, 10\]"),
        ({"phi": math.nan}, r"phi must be finite"),
        ({"k_sw": math.inf}, r"k_sw must be finite"),
        ({"alpha": "0.1"}, r"alpha must be a number"),
        ({"kind": "pid"}, r"type must be one of 'asmc', 'smc'"),
        ({"mode": "fast"}, r"mode must be one of 'paper', 'safe'"),
        ({"boundary_layer": -0.1}, r"boundary_layer must be in \(0, 90\] deg or null"),
        ({"u_max": 3.0}, r"u_max must be in \(0, 2\] V"),
    ],
)
def test_gain_validation_names_field_and_bound(changes: dict[str, object], match: str) -> None:
    with pytest.raises(GainError, match=match) as info:
        ControllerConfig(**changes)  # type: ignore[arg-type]
    field = next(iter(changes))
    assert info.value.field == ("type" if field == "kind" else field)


def test_configure_rejects_and_keeps_config() -> None:
    c = SlidingModeController()
    before = c.config
    with pytest.raises(GainError, match="alpha"):
        c.configure(alpha=2.0)
    assert c.config == before
    with pytest.raises(GainError, match="a field of type 'asmc'"):
        c.configure(gain=1.0)


def test_gain_change_is_bumpless_and_takes_effect_next_tick() -> None:
    """Changing gains keeps e, p_hat, u history; identical gains leave the trace unchanged."""
    ref = Reference("pure_sine", 20.0, 0.5)
    cfg = dataclasses.replace(TABLE2_GAINS["asmc"], mode="safe", boundary_layer=1.0)
    full = simulate(ArxPlant(), SlidingModeController(cfg), ref, 4.0)

    c = SlidingModeController(cfg)
    sim = Simulator(ArxPlant(), c, ref)
    a = sim.run(400)
    state = c.get_state()
    c.configure(k_sw=cfg.k_sw)  # same value: a no-op on the output
    assert c.get_state() == state
    b = sim.run(400)
    assert_allclose(Trace.concat([a, b]).u, full.u, rtol=0, atol=0)

    c2 = SlidingModeController(cfg)
    sim2 = Simulator(ArxPlant(), c2, ref)
    sim2.run(400)
    p_before = c2.p_hat
    e_prev, _, u_prev, y_prev, _ = c2.get_state()
    c2.configure(k_sw=0.3, phi=0.02)
    assert c2.p_hat == p_before  # estimate kept
    nxt = sim2.run(1)
    # the new gains act on this very next tick: recompute it by hand from the kept state
    y, r, r1 = nxt.theta[0], nxt.ref[0], ref.value(401 * 0.005)
    e = r - y
    s = e + 0.1 * e_prev
    p = p_before - 0.02 * s
    sw = max(-1.0, min(1.0, s / 1.0))  # boundary layer 1.0 in safe mode
    p = max(-c2.p_max, min(c2.p_max, p))
    base = r1 - 1.9567 * y + 0.9576 * y_prev - 0.0124 * u_prev + 0.1 * e - s + 0.3 * sw
    u_raw = (base - p) / 0.0126
    if abs(u_raw) > 2.0 and (u_raw > 0) == ((p_before - p) / 0.0126 > 0):
        p = p_before
        u_raw = (base - p) / 0.0126
    assert nxt.s[0] == pytest.approx(s, abs=1e-12)
    assert nxt.p_hat[0] == pytest.approx(p, abs=1e-12)
    assert nxt.u_raw[0] == pytest.approx(u_raw, rel=1e-9)


def test_switch_to_smc_drops_estimate() -> None:
    c = SlidingModeController(TABLE2_GAINS["asmc"])
    for k in range(50):
        c.step(1.0, 1.0, 0.1 * k)
    assert c.p_hat != 0.0
    c.configure(type="smc")
    assert c.p_hat == 0.0
    c.step(1.0, 1.0, 5.0)
    assert c.p_hat == 0.0


def test_set_model_validation() -> None:
    c = SlidingModeController()
    with pytest.raises(ValueError, match="b1 must be away from zero"):
        c.set_model(ArxModel(a=(-1.9, 0.95), b=(0.0, 0.01)))
    with pytest.raises(ValueError, match="ARX"):
        c.set_model(ArxModel(a=(-1.9,), b=(0.01, 0.01)))


# -- safe mode --------------------------------------------------------------------------------


def test_safe_mode_projection_and_conditional_integration() -> None:
    """In safe mode p_hat stays within [-p_max, p_max] and never grows while saturated."""
    cfg = ControllerConfig(kind="asmc", k_sw=0.5, alpha=0.1, phi=0.04, mode="safe")
    c = SlidingModeController(cfg)
    pm = c.p_max
    assert pm == pytest.approx(2 * (0.0126 + 0.0124) * 2.0)
    for k in range(200):  # a joint stuck far away: saturated all along
        p_prev = c.p_hat
        c.step(30.0, 30.0, -30.0 + 0.0 * k)
        assert abs(c.p_hat) <= pm + 1e-15
        if abs(c.u_raw) > 2.0 and c.p_hat != p_prev:
            # any change must pull the command back toward the limits, never further out
            assert (c.u_raw > 0) != ((p_prev - c.p_hat) / 0.0126 > 0)
    paper = SlidingModeController(dataclasses.replace(cfg, mode="paper"))
    for _ in range(200):
        paper.step(30.0, 30.0, -30.0)
    assert abs(paper.p_hat) > 100 * pm  # the unmodified law winds up


def test_boundary_layer_only_in_safe_mode() -> None:
    cfg = ControllerConfig(kind="smc", k_sw=0.01, alpha=0.1, boundary_layer=1.0, mode="safe")
    safe = SlidingModeController(cfg)
    paper = SlidingModeController(dataclasses.replace(cfg, mode="paper"))
    safe.step(0.5, 0.5, 0.0)
    paper.step(0.5, 0.5, 0.0)
    # s = 0.5: sat(0.5 / 1) = 0.5 vs sign = 1; the difference is K_sw * 0.5 / b1
    assert paper.u_raw - safe.u_raw == pytest.approx(0.01 * 0.5 / 0.0126)


# -- references -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "t", "expected"),
    [
        ("pure_sine", 0.0, 0.0),
        ("pure_sine", 2.5, 20.0),  # f = 0.1: quarter period
        ("mixed_sine", 2.5, 20.0 + 12.8 * math.sin(math.pi * 0.1 * 2.5)),
        ("mixed_sine", 5.0, 12.8),  # sin(pi) = 0, sin(pi/2) = 1
        ("step", 0.99, 0.0),
        ("step", 1.0, 20.0),
        ("square", 1.0, 20.0),
        ("square", 6.0, -20.0),
        ("triangle", 2.5, 20.0),
        ("triangle", 1.25, 10.0),
        ("constant", 123.0, 20.0),
        ("chirp", 0.0, 0.0),
    ],
)
def test_references_at_known_times(kind: str, t: float, expected: float) -> None:
    ref = Reference(kind, 20.0, 0.1)
    assert ref.value(t) == pytest.approx(expected, abs=1e-9)
    assert ref.values(np.array([t]))[0] == pytest.approx(expected, abs=1e-9)


def test_reference_offset_and_hyphen_names_and_chirp_frequency() -> None:
    r = Reference("pure-sine", 10.0, 0.5, offset_deg=5.0)
    assert r.kind == "pure_sine"
    assert r.value(0.5) == pytest.approx(15.0)
    ch = Reference("chirp", 1.0, 0.1, freq_end_hz=1.1, chirp_duration_s=10.0)
    # instantaneous frequency = d(phase)/dt / 2 pi = f0 + (f1 - f0) t / T
    h = 1e-6
    inst = (ch._chirp_phase(5.0 + h) - ch._chirp_phase(5.0 - h)) / (2 * h) / (2 * math.pi)
    assert inst == pytest.approx(0.6, rel=1e-6)
    after = (ch._chirp_phase(15.0 + h) - ch._chirp_phase(15.0 - h)) / (2 * h) / (2 * math.pi)
    assert after == pytest.approx(1.1, rel=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"kind": "sawtooth"}, "kind must be one of"),
        ({"freq_hz": 6.0}, r"freq_hz must be in \[0.01, 5.0\] Hz"),
        ({"freq_hz": 0.0}, r"freq_hz must be in"),
        ({"amplitude_deg": -1.0}, "amplitude_deg must be >= 0"),
        ({"offset_deg": math.inf}, "offset_deg must be a finite number"),
    ],
)
def test_reference_validation(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ReferenceError, match=match):
        Reference(**kwargs)  # type: ignore[arg-type]


# -- simulator --------------------------------------------------------------------------------


def test_chunks_equal_one_go() -> None:
    ref = Reference("mixed_sine", 20.0, 0.25)
    cfg = TABLE2_GAINS["asmc"]
    one = Simulator(
        ArxPlant(noise_std_deg=0.05, seed=4), SlidingModeController(cfg), ref, [(2.0, 5.0)]
    )
    whole = one.run(2000)
    parts = Simulator(
        ArxPlant(noise_std_deg=0.05, seed=4), SlidingModeController(cfg), ref, [(2.0, 5.0)]
    )
    chunks = [parts.run(n) for n in (1, 399, 7, 593, 1000)]
    joined = Trace.concat(chunks)
    for name in whole.columns:
        assert_allclose(joined[name], whole[name], rtol=0, atol=0, err_msg=name)


def test_trace_csv_round_trip_and_header() -> None:
    tr = simulate(ArxPlant(), SlidingModeController(), Reference(), 0.1)
    text = tr.to_csv_string()
    assert text.splitlines()[0] == "k,t,ref,theta,e,s,p_hat,u_raw,u,u1,u2,load_kg,p_true"
    assert len(text.splitlines()) == 1 + 20
    back = Trace.from_csv(io.StringIO(text))
    for name in tr.columns:
        assert_allclose(back[name], tr[name], rtol=0, atol=0)
    assert back.Ts == pytest.approx(0.005)
    with pytest.raises(ValueError, match="not a trace CSV"):
        Trace.from_csv(io.StringIO("a,b\n1,2\n"))


def test_noise_blocks_equal_one_draw() -> None:
    """The plant draws noise in blocks; the batch draws per run: both give the same stream."""
    p = ArxPlant(noise_std_deg=1.0, seed=11)
    got = []
    for _ in range(5000):
        got.append(p.read())
        p.write(0.0)
    rng = np.random.default_rng(11)
    ref = np.concatenate([rng.standard_normal(4096), rng.standard_normal(4096)])[:5000]
    assert_allclose(got, ref)


def test_batch_equals_single_run_by_run() -> None:
    ref = Reference("pure_sine", 20.0, 0.5)
    configs = [
        TABLE2_GAINS["asmc"],
        TABLE2_GAINS["smc"],
        dataclasses.replace(TABLE2_GAINS["asmc"], mode="safe"),
        ControllerConfig(
            kind="asmc", k_sw=0.05, alpha=0.3, phi=0.01, mode="safe", boundary_layer=0.8
        ),
        ControllerConfig(kind="smc", k_sw=0.01, alpha=0.7, mode="safe", boundary_layer=2.0),
        ControllerConfig(kind="asmc", k_sw=0.2, alpha=0.5, phi=0.2, mode="safe", p_max=0.01),
    ]
    models = [
        PAPER_MODEL,
        draw_mismatch(1),
        PAPER_MODEL,
        draw_mismatch(2),
        PAPER_MODEL,
        PAPER_MODEL,
    ]
    seeds = [1, 2, 3, 4, 5, 6]
    res = simulate_batch(
        configs,
        ref,
        3.0,
        plant_models=models,
        load_kg=5.0,
        load_at_s=1.0,
        noise_std_deg=0.05,
        seeds=seeds,
        window_start_s=1.5,
        record=True,
    )
    for i, cfg in enumerate(configs):
        plant = ArxPlant(models[i], noise_std_deg=0.05, seed=seeds[i])
        tr = simulate(plant, SlidingModeController(cfg), ref, 3.0, load_events=[(1.0, 5.0)])
        for name in ("theta", "e", "s", "p_hat", "u_raw", "u"):
            assert_allclose(res.record[name][i], tr[name], rtol=1e-9, atol=1e-9, err_msg=name)
        m = tr.metrics(1.5)
        assert res.rmse_deg[i] == pytest.approx(m["rmse_deg"], rel=1e-9)
        assert res.max_abs_e_deg[i] == pytest.approx(m["max_abs_e_deg"], rel=1e-9)


def test_batch_flags_divergence() -> None:
    printed = ArxModel(a=(-1.9567, -0.9576), b=(0.0126, 0.0124))  # the paper's printed a2 sign
    res = simulate_batch(
        [TABLE2_GAINS["smc"], TABLE2_GAINS["smc"]],
        Reference("pure_sine", 20.0, 0.1),
        10.0,
        plant_models=[PAPER_MODEL, printed],
    )
    assert list(res.diverged) == [False, True]
    assert res.rmse_deg[0] < 5.0


# -- metrics ----------------------------------------------------------------------------------


def test_metrics_on_known_arrays() -> None:
    e = np.array([3.0, -4.0, 0.0, 0.0])
    assert rmse(e) == pytest.approx(2.5)
    assert max_abs(e) == 4.0
    assert iae(e, 0.5) == pytest.approx(3.5)
    u = np.array([1.0, -1.0, 1.0, 1.0])
    assert control_effort(u) == pytest.approx(1.0)
    assert chattering_index(u) == pytest.approx(4.0 / 3.0)
    assert saturated_fraction(np.array([0.0, 2.5, -3.0, 1.9]), 2.0) == pytest.approx(0.5)
    assert steady_state_start_s(30.0, 10.0) == 10.0
    assert steady_state_start_s(10.0, 40.0) == 5.0
    assert list(window_mask([0.0, 0.5, 1.0, 1.5], 0.5, 1.5)) == [False, True, True, False]
    with pytest.raises(ValueError, match="empty window"):
        rmse([])


def test_error_split_recovers_offset_sinusoids_and_noise() -> None:
    # e = offset + a lag-like part at f and f/2 + white noise, over whole periods
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 40.0, 0.005)
    f = 0.25
    e = (
        0.3
        + 1.2 * np.sin(2 * np.pi * f * t + 0.7)
        + 0.5 * np.cos(np.pi * f * t - 0.2)
        + 0.4 * rng.standard_normal(t.size)
    )
    sp = error_split(e, t, [f, f / 2])
    assert sp.offset_deg == pytest.approx(0.3, abs=0.01)
    # RMS of the two sinusoids: sqrt(1.2**2/2 + 0.5**2/2)
    assert sp.tracking_rms_deg == pytest.approx(math.sqrt((1.2**2 + 0.5**2) / 2), abs=0.01)
    assert sp.residual_rms_deg == pytest.approx(0.4, abs=0.01)
    total = sp.offset_deg**2 + sp.tracking_rms_deg**2 + sp.residual_rms_deg**2
    assert total == pytest.approx(rmse(e) ** 2, rel=1e-9)
    # a pure sine at another frequency is not tracking part: it stays in the residual
    sp2 = error_split(np.sin(2 * np.pi * 3.0 * t), t, [f])
    assert sp2.tracking_rms_deg < 0.01
    assert sp2.residual_rms_deg == pytest.approx(math.sqrt(0.5), abs=0.01)


@pytest.mark.parametrize(
    ("freqs", "n", "match"),
    [([0.0], 100, "freqs_hz"), ([], 100, "freqs_hz"), ([1.0], 3, "at least 4 samples")],
)
def test_error_split_rejects_bad_input(freqs: list[float], n: int, match: str) -> None:
    t = np.arange(n) * 0.005
    with pytest.raises(ValueError, match=match):
        error_split(np.zeros(n), t, freqs)
    with pytest.raises(ValueError, match="same length"):
        error_split(np.zeros(10), np.zeros(9), [1.0])
