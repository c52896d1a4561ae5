"""Identification: excitation design, both least-squares criteria and their stated uncertainty,
the twin's Table I (b split included) and its model in the law, the trace path and the command."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pam_control import cli
from pam_control.controllers import TABLE2_GAINS, SlidingModeController
from pam_control.identify import (
    design_excitation,
    fit_arx,
    identify_plant,
    identify_trace,
    run_excitation,
    simulate_arx,
)
from pam_control.model import PAPER_MODEL, PAPER_MODEL_STD, continuous, zoh
from pam_control.plants.arx import ArxPlant
from pam_control.plants.registry import make_plant
from pam_control.plants.twin import DEFAULT_PARAMS, TwinPlant
from pam_control.references import Reference
from pam_control.simulate import Trace, simulate

A_TRUE = np.array(PAPER_MODEL.a)
B_TRUE = np.array(PAPER_MODEL.b)
K_TRUE, WN_TRUE, ZETA_TRUE = continuous(PAPER_MODEL)


def _arx_data(n: int, seed: int, eq_noise: float = 0.0, meas_noise: float = 0.0):
    """Data from Table I: white equation noise (ARX) and/or white measurement noise (OE)."""
    rng = np.random.default_rng(1000 + seed)
    u = design_excitation("prbs", n, 0.3, seed=seed)
    e = eq_noise * rng.standard_normal(n)
    y = np.zeros(n)
    (a1, a2), (b1, b2) = A_TRUE, B_TRUE
    for k in range(2, n):  # written out here, independent of simulate_arx
        y[k] = -a1 * y[k - 1] - a2 * y[k - 2] + b1 * u[k - 1] + b2 * u[k - 2] + e[k]
    return y + meas_noise * rng.standard_normal(n), u


# -- excitation ------------------------------------------------------------------------------
def test_prbs_is_a_held_maximum_length_sequence() -> None:
    u = design_excitation("prbs", 1270, 0.3, seed=4, clock_s=0.05)  # 10 ticks per bit
    assert set(np.unique(u)) == {-0.3, 0.3}
    bits = u[::10]
    np.testing.assert_array_equal(np.repeat(bits, 10)[: u.size], u)
    # 127 bits: one full period of the 7-bit m-sequence, 64 ones and 63 zeros
    assert bits.size == 127
    assert int(np.sum(bits > 0)) == 64
    # and its circular autocorrelation is two-valued (the m-sequence property)
    s = np.sign(bits)
    ac = np.array([np.dot(s, np.roll(s, k)) for k in range(1, 127)])
    np.testing.assert_array_equal(ac, -1.0)


def test_prbs_depends_on_the_seed() -> None:
    a = design_excitation("prbs", 2000, 0.3, seed=1)
    b = design_excitation("prbs", 2000, 0.3, seed=2)
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(a, design_excitation("prbs", 2000, 0.3, seed=1))


def test_multisine_peak_and_band() -> None:
    n = 4000
    u = design_excitation("multisine", n, 0.4, seed=3, band_hz=(0.5, 3.0))
    assert np.max(np.abs(u)) == pytest.approx(0.4)
    spec = np.abs(np.fft.rfft(u))
    f = np.fft.rfftfreq(n, 0.005)
    inside = (f >= 0.5 - 1e-9) & (f <= 3.0 + 1e-9)
    assert spec[~inside].max() < 1e-9 * spec[inside].max()
    assert np.all(spec[inside] > 0.5 * spec[inside].max())  # equal-amplitude lines


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"kind": "chirp"}, "excitation"),
        ({"amplitude_v": 2.5}, "amplitude_v"),
        ({"amplitude_v": 0.0}, "amplitude_v"),
        ({"n": 4}, "n must"),
        ({"clock_s": 0.001}, "clock_s"),
    ],
)
def test_excitation_rejects_bad_arguments(kwargs: dict, match: str) -> None:
    args = {"kind": "prbs", "n": 1000, "amplitude_v": 0.3, "seed": 0} | kwargs
    with pytest.raises(ValueError, match=match):
        design_excitation(**args)


# -- the fit on a known model ----------------------------------------------------------------
def test_noise_free_data_are_recovered_exactly() -> None:
    y, u = _arx_data(3000, 0)
    for method in ("ls", "oe"):
        fit = fit_arx(y, u, method=method)
        np.testing.assert_allclose(fit.a, A_TRUE, atol=1e-8)
        np.testing.assert_allclose(fit.b, B_TRUE, atol=1e-8)
        assert fit.fit_percent == pytest.approx(100.0, abs=1e-4)
        assert fit.K == pytest.approx(K_TRUE, rel=1e-6)


@pytest.mark.parametrize(
    ("method", "noise"),
    [("ls", {"eq_noise": 0.01}), ("oe", {"meas_noise": 0.05})],
)
def test_estimates_fall_within_their_stated_uncertainty(method: str, noise: dict) -> None:
    # Each criterion on the noise it is right for; over seeds, every coefficient lies within
    # 3 sigma and the normalised errors have about unit spread (the +/- are neither too
    # optimistic nor padded).
    z = []
    for seed in range(6):
        y, u = _arx_data(5000, seed, **noise)
        fit = fit_arx(y, u, method=method)
        est = np.array(fit.a + fit.b)
        std = np.array(fit.a_std + fit.b_std)
        zi = (est - np.concatenate((A_TRUE, B_TRUE))) / std
        assert np.all(np.abs(zi) < 3.0), (seed, zi)
        assert fit.K is not None and fit.K_std is not None
        assert abs(fit.K - K_TRUE) < 4.0 * fit.K_std
        z.append(zi)
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.4 < rms < 1.6


def test_equation_error_is_biased_by_measurement_noise() -> None:
    # why output error is the default: with a potentiometer's white noise the LS regressors are
    # noisy and the slow joint's curvature is far below the noise at Ts = 5 ms
    y, u = _arx_data(8000, 1, meas_noise=0.05)
    ls = fit_arx(y, u, method="ls")
    oe = fit_arx(y, u, method="oe")
    assert oe.K == pytest.approx(K_TRUE, rel=0.02)
    assert oe.wn == pytest.approx(WN_TRUE, rel=0.02)
    assert abs(ls.a[1] - A_TRUE[1]) > 10 * ls.a_std[1]
    assert oe.fit_percent > ls.fit_percent


def test_other_orders_and_simulation() -> None:
    y, u = _arx_data(3000, 2)
    fit = fit_arx(y, u, na=3, nb=3, method="ls")
    assert len(fit.a) == 3 and len(fit.b) == 3
    assert fit.wn is None  # no second-order equivalent reported for na != 2
    np.testing.assert_allclose(
        simulate_arx(A_TRUE, B_TRUE, u, y[:2]), y, atol=1e-9
    )  # simulate_arx is the same recursion


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"na": 0}, "na must"),
        ({"nb": 9}, "nb must"),
        ({"method": "iv"}, "method"),
        ({"holdout_fraction": 0.95}, "holdout_fraction"),
    ],
)
def test_fit_rejects_bad_arguments(kwargs: dict, match: str) -> None:
    y, u = _arx_data(500, 0)
    with pytest.raises(ValueError, match=match):
        fit_arx(y, u, **kwargs)


def test_fit_rejects_bad_data() -> None:
    y, u = _arx_data(500, 0)
    with pytest.raises(ValueError, match="equal length"):
        fit_arx(y[:-1], u)
    y2 = y.copy()
    y2[10] = math.nan
    with pytest.raises(ValueError, match="finite"):
        fit_arx(y2, u)
    with pytest.raises(ValueError, match="constant"):
        fit_arx(y, np.zeros_like(u))
    with pytest.raises(ValueError, match="too few"):
        fit_arx(y[:30], u[:30])


# -- the twin --------------------------------------------------------------------------------
B_TABLE1_STD = np.array(PAPER_MODEL_STD.b)


@pytest.mark.slow
@pytest.mark.parametrize(("excitation", "seed"), [("prbs", 3), ("multisine", 5)])
def test_twin_identifies_as_table_i(excitation: str, seed: int) -> None:
    # seeds other than the calibration's (0, 1)
    fit, trace = identify_plant(TwinPlant(seed=seed), excitation, seed=seed)
    assert fit.a[1] > 0.0
    assert fit.K == pytest.approx(27.8, rel=0.10)
    assert fit.wn == pytest.approx(6.06, rel=0.10)
    assert fit.zeta == pytest.approx(0.714, rel=0.10)
    assert fit.fit_percent > 80.0
    assert len(trace) == 12000
    assert np.max(np.abs(trace["u"])) <= 0.3 + 1e-12


@pytest.mark.slow
@pytest.mark.parametrize(("excitation", "seed"), [("prbs", 3), ("multisine", 5)])
def test_twin_with_datasheet_valves_identifies_as_table_i_but_b1_is_negative(
    excitation: str, seed: int
) -> None:
    # twin-itv: 20 ms dead time and a 25-58 ms pressure lag, re-calibrated on identification.
    # (K, wn, zeta) still within 10 % of Table I's, a2 > 0; the fit is poorer (an ARX(2, 2) has no
    # space for the delay) and the delay shows as b1 < 0 < b2, unlike Table I.
    fit, _ = identify_plant(make_plant("twin-itv", seed=seed), excitation, seed=seed)
    assert fit.a[1] > 0.0
    assert fit.K == pytest.approx(27.8, rel=0.10)
    assert fit.wn == pytest.approx(6.06, rel=0.10)
    assert fit.zeta == pytest.approx(0.714, rel=0.10)
    assert fit.fit_percent > 80.0
    assert fit.b[0] < 0.0 < fit.b[1]


@pytest.mark.parametrize("seed", [3, 4])
def test_twin_b_split_is_table_i_s(seed: int) -> None:
    # Table I: b1 = 0.0126 ~ b2 = 0.0124 > 0, the zero-order hold of a delay-free joint. The twin
    # has no dead time and fast (flow-limited) valves, so a PRBS identification finds both b
    # positive and each within two of Table I's standard errors of Table I's value -- unlike a
    # twin with tens of ms of valve lag, whose fit has b1 < 0 < b2.
    fit, _ = identify_plant(TwinPlant(seed=seed), "prbs", seed=seed)
    b = np.array(fit.b)
    assert np.all(b > 0.0)
    assert np.all(np.abs(b - B_TRUE) < 2.0 * B_TABLE1_STD), b
    assert 0.8 < b[1] / b[0] < 1.5
    # the zero-order hold of the fit's own (K, wn, zeta) has b in the same place (delay-free)
    z = zoh(fit.K, fit.wn, fit.zeta)
    np.testing.assert_allclose(b, z.b, rtol=0.25)


@pytest.mark.slow
def test_twin_b_split_needs_a_broadband_excitation() -> None:
    # A multisine up to 4 Hz leaves u_{k-1} and u_{k-2} nearly collinear, and the twin's
    # rate-independent hysteresis (plays and the regulator's dead band) lags a smooth input by a
    # phase that the fit can only place in the b split: b1 < 0 although the valves are fast.
    # Without the hysteresis the same multisine gives b1 > 0 again.
    fit, _ = identify_plant(TwinPlant(seed=2), "multisine", duration_s=30.0, seed=2)
    assert fit.b[0] < 0.0 < fit.b[1]
    plain = replace(DEFAULT_PARAMS, hyst_weights=(0.0, 0.0, 0.0), dead_band_mpa=0.0)
    fit2, _ = identify_plant(TwinPlant(params=plain, seed=2), "multisine", duration_s=30.0, seed=2)
    assert fit2.b[0] > 0.0 and fit2.b[1] > 0.0


@pytest.mark.parametrize("boundary_layer", [None, 0.5])  # sign(s); the server's default layer
def test_twin_model_loads_into_the_law_and_closes_the_loop(boundary_layer: float | None) -> None:
    # identify on the twin, load the fit into the safe-mode ASMC, track on the twin with 5 kg
    fit, _ = identify_plant(TwinPlant(seed=4), "prbs", seed=4)
    model = fit.model
    assert model.b[0] > 0.0  # the law divides by b1
    cfg = replace(TABLE2_GAINS["asmc"], mode="safe", boundary_layer=boundary_layer)
    ctrl = SlidingModeController(cfg)
    ctrl.set_model(model)
    assert ctrl.model == model
    ref = Reference("pure_sine", 20.0, 0.5)
    tr = simulate(TwinPlant(seed=4, load_kg=5.0), ctrl, ref, 10.0)
    steady = tr.t >= 2.0
    e = tr.e[steady]
    assert np.all(np.isfinite(tr.u)) and np.all(np.abs(tr.u) <= 2.0)
    assert np.all(np.abs(tr.p_hat) <= ctrl.p_max + 1e-12)
    rmse = float(np.sqrt(np.mean(e * e)))
    assert rmse < 3.0 and float(np.max(np.abs(e))) < 8.0  # bounded: the chattering band
    # about as good as with Table I itself as the design model
    ctrl_t1 = SlidingModeController(cfg)
    e1 = simulate(TwinPlant(seed=4, load_kg=5.0), ctrl_t1, ref, 10.0).e[steady]
    assert rmse < 1.5 * float(np.sqrt(np.mean(e1 * e1)))


# -- traces and the command ------------------------------------------------------------------
def test_trace_csv_round_trip_gives_the_same_fit(tmp_path: Path) -> None:
    plant = ArxPlant(noise_std_deg=0.05, seed=2)
    trace = run_excitation(plant, design_excitation("prbs", 4000, 0.3, seed=2))
    assert np.all(np.isnan(trace["ref"]))
    np.testing.assert_allclose(trace["u1"] + trace["u2"], 4.0)
    path = tmp_path / "id.csv"
    trace.to_csv(path)
    a = identify_trace(trace)
    b = identify_trace(Trace.from_csv(path))
    np.testing.assert_allclose(a.a + a.b, b.a + b.b, rtol=1e-9)
    assert b.K == pytest.approx(K_TRUE, rel=0.03)


def test_cli_identify_writes_the_contract_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "fit.json"
    rc = cli.main(["identify", "--plant", "arx", "--duration", "20", "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "a1 = " in text and "±" in text and "fit = " in text and "K = " in text
    d = json.loads(out.read_text())
    for key in ("a", "b", "a_std", "b_std", "K", "wn", "zeta", "fit_percent", "Ts", "n_samples"):
        assert key in d
    assert d["n_samples"] == 4000 and d["Ts"] == 0.005
    assert d["K"] == pytest.approx(K_TRUE, rel=0.03)


def test_cli_identify_from_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "t.csv"
    run_excitation(ArxPlant(), design_excitation("multisine", 3000, 0.2, seed=1)).to_csv(path)
    assert cli.main(["identify", "--from", str(path), "--method", "ls"]) == 0
    assert "equation-error" in capsys.readouterr().out


def test_cli_identify_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:  # argparse: exit status 2, one line naming it
        cli.main(["identify", "--plant", "twin", "--amplitude-v", "3"])
    assert exc.value.code == 2
    assert "--amplitude-v: 3 is not a number in (0.0, 2.0]" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y\n1,2\n")
    assert cli.main(["identify", "--from", str(bad)]) == 1
    assert "not a trace CSV" in capsys.readouterr().err


def test_cli_identify_run_without_a_database(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "none.sqlite"
    assert cli.main(["identify", "--run", "1", "--db", str(missing)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("pam-control identify: error: no run database at")
    assert not missing.exists()  # a read never creates the database
