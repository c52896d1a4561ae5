"""The Table III protocol's error split and the floor-plus-lag reading of the paper's table."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pam_control.experiments import (
    PAPER_TABLE3,
    _split,
    format_error_split,
    paper_lag_fit,
    run_table3,
)
from pam_control.references import Reference


def test_paper_lag_fit_is_the_least_squares_line_in_squares() -> None:
    # independent: the normal equations of y = c2 + t2 x written out by hand
    for kind, load in (("smc", 0.0), ("asmc", 0.0), ("smc", 5.0)):
        xs = [(2 * math.pi * f * 20.0) ** 2 / 2 for f in (0.1, 0.5, 0.8)]
        ys = [PAPER_TABLE3[("pure_sine", f, load, kind)] ** 2 for f in (0.1, 0.5, 0.8)]
        n, sx, sy = 3, sum(xs), sum(ys)
        sxx = sum(x * x for x in xs)
        sxy = sum(x * y for x, y in zip(xs, ys, strict=True))
        t2 = (n * sxy - sx * sy) / (n * sxx - sx * sx)
        c2 = (sy - t2 * sx) / n
        c, T = paper_lag_fit(kind, load)
        assert c == pytest.approx(math.sqrt(c2), rel=1e-9)
        assert T == pytest.approx(math.sqrt(t2), rel=1e-9)
    c, T = paper_lag_fit("smc", 0.0)
    assert (round(c, 2), round(1000 * T)) == (1.79, 66)
    # the fit describes the paper's SMC column to within 0.2 deg
    for f in (0.1, 0.5, 0.8):
        pred = math.sqrt(c * c + (T * 2 * math.pi * f * 20.0) ** 2 / 2)
        assert pred == pytest.approx(PAPER_TABLE3[("pure_sine", f, 0.0, "smc")], abs=0.2)


@pytest.mark.parametrize(("kind", "f"), [("pure_sine", 0.5), ("mixed_sine", 0.25)])
def test_split_of_a_pure_delay_reports_that_delay(kind: str, f: float) -> None:
    # theta = r delayed by 40 ms exactly, plus a small offset: the tracking part is the delay
    ref = Reference(kind, 20.0, f)
    Ts, T = 0.005, 0.040
    t = np.arange(0.0, 3 * ref.period_s, Ts)
    r = np.array([ref.value(x) for x in t])
    theta = np.array([ref.value(x - T) for x in t]) - 0.2
    cols = {"t": t, "ref": r, "e": r - theta}
    sp = _split(cols, ref.period_s, ref, False)
    assert sp["offset_deg"] == pytest.approx(0.2, abs=1e-3)
    assert sp["residual_rms_deg"] == pytest.approx(0.0, abs=1e-3)
    # small-lag reading: |e| ~ T |dr/dt|, exact to the sine's 2 sin(wT/2)/(w) factor (< 1 %)
    assert sp["lag_ms"] == pytest.approx(40.0, rel=0.01)
    assert _split(cols, ref.period_s, ref, True)["lag_ms"] is None


@pytest.mark.slow
def test_table3_records_carry_the_split_and_it_adds_up() -> None:
    recs = run_table3("arx", mode="safe", duration_s=20.0)
    for r in recs:
        parts = r["offset_deg"] ** 2 + r["tracking_rms_deg"] ** 2 + r["residual_rms_deg"] ** 2
        assert parts == pytest.approx(r["rmse_deg"] ** 2, rel=1e-9)
        assert r["lag_ms"] > 0.0
    text = format_error_split(recs)
    assert "SMC 0 kg floor 1.79 deg + lag 66 ms" in text
    assert len(text.splitlines()) == 2 + 6 + 1


@pytest.mark.slow
def test_trend_study_cells_are_the_runs_and_fits_they_claim() -> None:
    from pam_control.controllers import TABLE2_GAINS, SlidingModeController
    from pam_control.experiments import make_plant, trend_study
    from pam_control.identify import identify_plant
    from pam_control.metrics import steady_state_start_s
    from pam_control.plants.twin import DEFAULT_PARAMS, TwinPlant
    from pam_control.simulate import simulate

    variants = [
        ("Table I", "arx", {}, None),
        ("twin, damping x4", "twin", {"viscous_nms": 4 * DEFAULT_PARAMS.viscous_nms}, None),
    ]
    recs = trend_study(variants, duration_s=20.0)
    assert [r["label"] for r in recs] == ["Table I", "twin, damping x4"]
    # one cell recomputed independently: SMC, 0.8 Hz, 5 kg on the damped twin
    p = TwinPlant(
        load_kg=5.0,
        seed=0,
        params=dataclasses.replace(DEFAULT_PARAMS, viscous_nms=4 * DEFAULT_PARAMS.viscous_nms),
    )
    cfg = dataclasses.replace(TABLE2_GAINS["smc"], mode="safe")
    ref = Reference("pure_sine", 20.0, 0.8)
    tr = simulate(p, SlidingModeController(cfg), ref, 20.0)
    rm = tr.metrics(steady_state_start_s(20.0, ref.period_s))["rmse_deg"]
    assert recs[1]["smc_5kg"][2] == pytest.approx(rm, rel=1e-12)
    fit, _ = identify_plant(make_plant("arx", seed=0), "prbs", seed=0)
    assert recs[0]["K"] == pytest.approx(fit.K, rel=1e-12)
    assert recs[0]["table1_within_10pct"] is True
    # the verdicts are what the numbers say
    for r in recs:
        s0, s5 = r["smc_0kg"], r["smc_5kg"]
        assert r["smc_rises_with_frequency"] == (s0[0] < s0[1] < s0[2] and s5[0] < s5[1] < s5[2])
        assert r["smc_rises_with_load"] == all(b > a for a, b in zip(s0, s5, strict=True))
    # four times the damping: identified zeta ~ 4 x the twin's 0.69 (zeta ~ c), so not Table I
    damped = recs[1]
    assert damped["zeta"] == pytest.approx(4 * 0.689, rel=0.05)
    assert damped["table1_within_10pct"] is False
    # and the valves run out of torque at 0.8 Hz, not at 0.1 Hz: the damping torque c w A against
    # what +/-2 V gives, 2 R dF/dP / k0 per volt (torque balance, independent of the twin's code)
    avail = 2.0 * 2 * DEFAULT_PARAMS.pulley_radius_m * DEFAULT_PARAMS.df_dp_rest_n_per_mpa / 10.0
    c = 4 * DEFAULT_PARAMS.viscous_nms
    need = [c * 2 * math.pi * f * math.radians(20.0) for f in (0.1, 0.8)]
    assert need[0] < avail < need[1]
    assert damped["smc_0kg"][2] > 3 * damped["smc_0kg"][0]


def test_trend_study_refuses_twin_changes_on_another_plant() -> None:
    from pam_control.experiments import trend_study

    with pytest.raises(ValueError, match="bad: parameter changes need a twin plant"):
        trend_study([("bad", "arx", {"viscous_nms": 1.0}, None)], duration_s=1.0)
