"""The design stage's robust tuner: variants around an identified model, and what it returns.

- :class:`ModelVariant` is the model it says: a step of the ARX plant it builds settles at
  ``K`` times the step and first moves ``nk + 1`` ticks after it (checked against the
  discretised transfer function's own step response, computed here from the equations).
- :func:`draw_model_variants`: the nominal model at 0 and 5 kg first, every drawn factor within
  its stated range, the same draw for the same seed; bad arguments name themselves.
- :func:`robust_design`: never worse than the design on its own variants (its cost recomputed
  here cell by cell with :func:`~pam_control.tune.evaluate_cell`), and the designed settings
  themselves when the tuner found nothing better.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pam_control.commissioning.robust import RobustSettings, robust_design
from pam_control.controllers.hardware import HardwareConfig
from pam_control.tune import (
    ModelVariant,
    aggregate,
    cell_score,
    draw_model_variants,
    evaluate_cell,
)

TS = 0.005


def _step_response(K: float, wn: float, zeta: float, n: int) -> np.ndarray:
    """y_k of K wn^2/(s^2 + 2 zeta wn s + wn^2) after a unit step, sampled exactly (zeta < 1)."""
    wd = wn * math.sqrt(1.0 - zeta * zeta)
    t = np.arange(n) * TS
    phi = math.acos(zeta)
    return K * (1.0 - np.exp(-zeta * wn * t) * np.sin(wd * t + phi) / math.sqrt(1.0 - zeta**2))


@pytest.mark.parametrize("nk", [0, 3, 7])
def test_a_model_variant_is_the_model_with_its_delay(nk: int) -> None:
    v = ModelVariant("x", 0.0, 22.0, 7.5, 0.55, nk, 0.0, TS, 1)
    p = v.make_plant()
    y0 = p.read()
    du = 0.1
    y = []
    for _ in range(1600):
        p.write(du)
        y.append(p.read() - y0)
    y_arr = np.array(y)
    # the first reading after the write is of tick 1: nothing moves before nk + 1 writes
    assert np.all(np.abs(y_arr[:nk]) < 1e-12)
    assert abs(y_arr[nk]) > 0.0
    want = du * _step_response(22.0, 7.5, 0.55, 1601)[1:]
    got = y_arr[nk:]
    assert np.max(np.abs(got - want[: got.size])) < 1e-6 * 22.0
    assert abs(y_arr[-1] / du - 22.0) < 0.01


def test_the_draw_keeps_to_its_ranges_and_its_seed() -> None:
    vs = draw_model_variants(22.0, 7.5, 0.55, 7, 0.08, TS, n=40, seed=3)
    assert len(vs) == 42
    assert (vs[0].load_kg, vs[1].load_kg) == (0.0, 5.0)
    for v in vs[:2]:
        assert (v.K, v.wn, v.zeta, v.nk, v.noise_std_deg) == (22.0, 7.5, 0.55, 7, 0.08)
    for v in vs[2:]:
        assert 0.0 <= v.load_kg <= 10.0
        assert 0.85 * 22.0 - 1e-9 <= v.K <= 1.15 * 22.0 + 1e-9
        assert 0.85 * 7.5 - 1e-9 <= v.wn <= 1.15 * 7.5 + 1e-9
        assert 0.8 * 0.55 - 1e-9 <= v.zeta <= 1.2 * 0.55 + 1e-9
        assert 6 <= v.nk <= 9
        assert 0.5 * 0.08 - 1e-4 <= v.noise_std_deg <= 2.0 * 0.08 + 1e-4
    assert {v.nk for v in vs[2:]} == {6, 7, 8, 9}  # every delay in the range is drawn
    assert vs == draw_model_variants(22.0, 7.5, 0.55, 7, 0.08, TS, n=40, seed=3)
    assert vs != draw_model_variants(22.0, 7.5, 0.55, 7, 0.08, TS, n=40, seed=4)
    assert min(v.nk for v in draw_model_variants(22.0, 7.5, 0.55, 0, 0.08, n=40)) == 0


@pytest.mark.parametrize(
    ("kw", "name"),
    [
        ({"K": -1.0}, "K"),
        ({"wn": 0.0}, "wn"),
        ({"zeta": math.nan}, "zeta"),
        ({"nk": -1}, "nk"),
        ({"noise_std_deg": -0.1}, "noise_std_deg"),
        ({"n": -2}, "n"),
    ],
)
def test_bad_arguments_name_themselves(kw: dict[str, float], name: str) -> None:
    args = {"K": 22.0, "wn": 7.5, "zeta": 0.55, "nk": 7, "noise_std_deg": 0.08, **kw}
    with pytest.raises(ValueError, match=f"^{name} must"):
        draw_model_variants(**args)  # type: ignore[arg-type]


def test_robust_design_is_never_worse_than_the_design_on_its_variants() -> None:
    start = HardwareConfig(delay_ticks=7, noise_deg=0.08)
    rs = RobustSettings(budget=8, n_variants=2, duration_s=6.0)
    best, fig = robust_design(start, 22.0, 7.5, 0.55, 7, 0.08, TS, rs)
    assert fig["n_evaluations"] <= 8 and fig["budget"] == 8
    assert fig["cost"] <= fig["start_cost"]
    assert len(fig["variants"]) == 4
    # the cost recomputed here, task by task, for the settings it returned
    from pam_control.model import zoh

    m = zoh(22.0, 7.5, 0.55, TS)
    md = {"a": list(m.a), "b": list(m.b), "Ts": m.Ts}
    variants = draw_model_variants(22.0, 7.5, 0.55, 7, 0.08, TS, 2, rs.seed)
    per_variant = []
    for v in variants:
        cells = [evaluate_cell(best.to_dict(), "model", v, c, rs.duration_s, md) for c in rs.cells]
        per_variant.append(float(np.mean([cell_score(f) for f in cells])))
    assert aggregate(per_variant) == pytest.approx(fig["cost"], rel=1e-12)
    if fig["chosen"] == "designed":
        assert best == start and fig["changed"] == {}
    else:
        assert fig["cost"] < fig["start_cost"] and fig["changed"]
        assert all(best.to_dict()[k] == new for k, (_, new) in fig["changed"].items())


def test_a_budget_of_one_keeps_the_design() -> None:
    start = HardwareConfig(delay_ticks=2, noise_deg=0.05)
    best, fig = robust_design(
        start,
        27.8,
        6.06,
        0.714,
        2,
        0.05,
        TS,
        RobustSettings(budget=1, n_variants=0, duration_s=4.0),
    )
    assert best == start and fig["chosen"] == "designed" and fig["n_evaluations"] == 1
    assert fig["cost"] == fig["start_cost"]


@pytest.mark.parametrize(
    ("kw", "name"),
    [
        ({"budget": 0}, "budget"),
        ({"n_variants": -1}, "n_variants"),
        ({"duration_s": 1.0}, "duration_s"),
    ],
)
def test_robust_settings_name_the_bad_field(kw: dict[str, float], name: str) -> None:
    with pytest.raises(ValueError, match=f"^{name} must"):
        RobustSettings(**kw)  # type: ignore[arg-type]
