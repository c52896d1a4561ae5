"""The law's two forms agree: ``SlidingModeController.step`` (floats) and ``law_batch`` (arrays).

The ARX plant is written once (``arx_step``, floats and arrays alike); the law is written twice
for speed (the reason: pam_control/controllers/smc.py's docstring). These tests are what keeps the
two forms one law: random gains of every kind and mode, random states and inputs (saturated or
not, on both sides of the boundary layer, with and without the projection active), and random
closed-loop runs, each compared to 1e-12.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from pam_control.controllers import ControllerConfig, SlidingModeController
from pam_control.controllers.smc import BatchGains, law_batch
from pam_control.model import PAPER_MODEL, ArxModel
from pam_control.plants.arx import ArxPlant, arx_step, draw_mismatch
from pam_control.references import Reference
from pam_control.simulate import simulate, simulate_batch

TOL = 1e-12
SIGNALS = ("e", "s", "p_hat", "u_raw", "u")


def random_config(rng: np.random.Generator) -> ControllerConfig:
    """Any kind, any mode, boundary layer and projection bound sometimes set, any u_max."""
    return ControllerConfig(
        kind=str(rng.choice(["asmc", "smc"])),  # type: ignore[arg-type]
        mode=str(rng.choice(["paper", "safe"])),  # type: ignore[arg-type]
        k_sw=float(rng.uniform(1e-3, 5.0)),
        alpha=float(rng.uniform(1e-3, 0.999)),
        phi=float(rng.uniform(1e-4, 2.0)),
        boundary_layer=float(rng.uniform(1e-3, 3.0)) if rng.random() < 0.5 else None,
        p_max=float(rng.uniform(1e-3, 3.0)) if rng.random() < 0.5 else None,
        u_max=float(rng.uniform(0.05, 2.0)),
    )


@pytest.mark.parametrize("seed", range(4))
def test_one_tick_from_random_states(seed: int) -> None:
    """5,000 random (gains, state, input) cases per seed: one tick of each form, compared."""
    rng = np.random.default_rng(seed)
    n = 5000
    model = PAPER_MODEL if seed % 2 == 0 else draw_mismatch(seed)
    configs = [random_config(rng) for _ in range(n)]
    # States spread so that about half the commands saturate and the estimate meets its bound.
    y_k, y_prev = rng.normal(0.0, 30.0, n), rng.normal(0.0, 30.0, n)
    r_k = y_k + rng.normal(0.0, 2.0, n) * rng.choice([0.01, 1.0, 10.0], n)
    e_prev = rng.normal(0.0, 3.0, n)
    p_prev = rng.normal(0.0, 2.0, n)
    u_prev = rng.uniform(-2.0, 2.0, n)
    g = BatchGains.from_configs(configs, model)
    # u_raw is affine in r_next (slope 1 / b1): place r_next so that u_raw lands anywhere in
    # +/- 2 u_max, about half of the commands saturated.
    u_raw0 = law_batch(g, r_k, 0.0, y_k, y_prev, e_prev, p_prev, u_prev)[3]
    r_next = g.b1 * (rng.uniform(-2.0, 2.0, n) * g.u_max - u_raw0)
    got = law_batch(g, r_k, r_next, y_k, y_prev, e_prev, p_prev, u_prev)
    want = np.empty((5, n))
    for i, cfg in enumerate(configs):
        c = SlidingModeController(cfg, model)
        c.e, c.p_hat, c.u = float(e_prev[i]), float(p_prev[i]), float(u_prev[i])
        c._y_prev, c._initialised = float(y_prev[i]), True
        c.step(float(r_k[i]), float(r_next[i]), float(y_k[i]))
        want[:, i] = [c.signals()[name] for name in SIGNALS]
    for j, name in enumerate(SIGNALS):
        assert_allclose(got[j], want[j], rtol=TOL, atol=TOL, err_msg=name)
    # Every branch of the law is exercised: saturated or not, projection and anti-windup active.
    saturated = np.abs(want[3]) > g.u_max
    assert 0.2 < saturated.mean() < 0.8
    held = g.safe_ad & saturated & (want[2] == np.clip(p_prev, -g.p_max, g.p_max))
    assert held.sum() > 50
    projected = g.safe_ad & (np.abs(want[2]) == g.p_max)
    assert projected.sum() > 50
    assert (g.has_bl & (np.abs(want[1]) < g.bl_div)).sum() > 50


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), noise=st.sampled_from([0.0, 0.05, 0.5]))
def test_closed_loop_batch_equals_per_tick_runs(seed: int, noise: float) -> None:
    """Random gains, true plants, reference, load step, noise: batch run = per-tick run."""
    rng = np.random.default_rng(seed)
    n = 6
    configs = [random_config(rng) for _ in range(n)]
    models = [
        draw_mismatch(int(rng.integers(1000)), float(rng.uniform(0.0, 1.0))) for _ in range(n)
    ]
    ref = Reference(
        str(rng.choice(["pure_sine", "square", "mixed_sine", "step"])),
        float(rng.uniform(1.0, 40.0)),
        float(rng.uniform(0.05, 2.0)),
    )
    load_kg, load_at = float(rng.uniform(0.0, 15.0)), float(rng.uniform(0.0, 1.0))
    seeds = [int(s) for s in rng.integers(0, 1000, n)]
    res = simulate_batch(
        configs,
        ref,
        1.5,
        plant_models=models,
        load_kg=load_kg,
        load_at_s=load_at,
        noise_std_deg=noise,
        seeds=seeds,
        record=True,
    )
    for i, cfg in enumerate(configs):
        plant = ArxPlant(models[i], noise_std_deg=noise, seed=seeds[i])
        tr = simulate(plant, SlidingModeController(cfg), ref, 1.5, [(load_at, load_kg)])
        for name in ("theta", *SIGNALS):
            assert_allclose(res.record[name][i], tr[name], rtol=TOL, atol=TOL, err_msg=name)


def test_arx_step_is_the_plant_on_floats_and_on_arrays() -> None:
    """The one plant definition gives the same numbers run by run in either form."""
    rng = np.random.default_rng(3)
    models: list[ArxModel] = [draw_mismatch(s) for s in range(50)]
    a1, a2, b1, b2 = (
        np.array([m.a[0] for m in models]),
        np.array([m.a[1] for m in models]),
        np.array([m.b[0] for m in models]),
        np.array([m.b[1] for m in models]),
    )
    y, y_prev, u, u_prev = (rng.normal(0.0, 20.0, 50) for _ in range(4))
    y_next, p = arx_step(y, y_prev, u, u_prev, -0.5, -0.2, a1, a2, b1, b2)
    for i in range(50):
        yi, pi = arx_step(
            float(y[i]), float(y_prev[i]), float(u[i]), float(u_prev[i]), -0.5, -0.2,
            float(a1[i]), float(a2[i]), float(b1[i]), float(b2[i]),
        )  # fmt: skip
        assert type(yi) is float
        assert (yi, pi) == (y_next[i], p[i])


def test_batch_gains_reject_a_bad_design_model() -> None:
    with pytest.raises(ValueError, match="b1 must be away from zero"):
        BatchGains.from_configs([ControllerConfig()], ArxModel(a=(-1.9, 0.9), b=(0.0, 0.01)))
