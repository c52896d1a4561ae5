"""Step metrics of a run's reference steps and load steps, computed once and stored with the run.

The figures are checked against closed-form second-order answers and against
:func:`pam_control.stepmetrics.step_metrics` / :func:`load_recovery` called directly on the
samples read back from the run (an independent path from the route's).
"""

from __future__ import annotations

import io
import json
import math
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from test_runs_api import Live, _make, _ok

from pam_control.simulate import Trace
from pam_control.stepmetrics import (
    LOAD_BAND_FACTOR,
    LOAD_BAND_MIN_DEG,
    find_ref_steps,
    load_recovery,
    run_steps,
    step_metrics,
)

TS = 0.005


def _brute_steps(r: np.ndarray, hold: int, before: int = 2) -> list[int]:
    out = []
    for j in range(1, len(r)):
        if r[j] == r[j - 1]:
            continue
        if j + hold > len(r) or j - before < 0:
            continue
        if np.all(r[j : j + hold] == r[j]) and np.all(r[j - before : j] == r[j - 1]):
            out.append(j)
    return out


def test_reference_steps_are_the_jumps_to_a_held_value() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        levels = rng.integers(-3, 4, size=12).astype(float)
        lengths = rng.integers(1, 60, size=12)
        r = np.repeat(levels, lengths)
        assert find_ref_steps(r, 40) == _brute_steps(r, 40)
    t = np.arange(2000) * TS
    assert find_ref_steps(10.0 * np.sin(2 * np.pi * 0.5 * t), 40) == []  # a sine has none


def _second_order_step(t: np.ndarray, zeta: float, wn: float) -> np.ndarray:
    wd = wn * math.sqrt(1.0 - zeta**2)
    return 1.0 - np.exp(-zeta * wn * t) * (
        np.cos(wd * t) + zeta / math.sqrt(1.0 - zeta**2) * np.sin(wd * t)
    )


def test_run_steps_of_a_square_wave_answer_the_closed_form_second_order() -> None:
    zeta, wn, amp = 0.3, 12.0, 8.0
    n_half = 600  # 3 s per level
    t = np.arange(4 * n_half) * TS
    levels = np.array([0.0, amp, 0.0, amp])
    ref = np.repeat(levels, n_half)
    theta = np.zeros_like(t)
    for i in range(1, 4):
        j = i * n_half
        d = levels[i] - levels[i - 1]
        theta[j:] += d * _second_order_step(t[j:] - t[j], zeta, wn)
    steps = run_steps(t, ref, theta, ref - theta, np.arange(t.size), [], TS)
    assert [s["k"] for s in steps] == [n_half, 2 * n_half, 3 * n_half]
    overshoot = 100.0 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    t_peak = math.pi / (wn * math.sqrt(1 - zeta**2))
    for s in steps:
        assert s["kind"] == "reference"
        assert s["overshoot_pct"] == pytest.approx(overshoot, abs=0.05)
        assert s["peak_time_s"] == pytest.approx(t_peak, abs=TS)
        # the 2 % envelope bound exp(-zeta wn t)/sqrt(1-zeta^2) = 0.02 bounds the settling time
        t_env = -math.log(0.02 * math.sqrt(1 - zeta**2)) / (zeta * wn)
        assert 0.5 * t_env < s["settling_time_s"] <= t_env + TS
        assert abs(s["steady_state_error"]) < 1e-3
    assert steps[1]["r_initial"] == amp and steps[1]["r_final"] == 0.0


def test_a_load_step_is_judged_against_the_tracking_before_it() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(2000) * TS
    e = 0.02 * rng.standard_normal(t.size)
    j = 1000
    tau = 0.15
    e[j:] = 1.5 * np.exp(-(t[j:] - t[j]) / tau)  # the load's kick, decaying (noise before it)
    ref = np.zeros_like(t)
    (s,) = run_steps(t, ref, ref - e, e, np.arange(t.size) + 40, [(1040, 0.0, 5.0)], TS)
    pre = e[j - 200 : j]
    band = max(LOAD_BAND_MIN_DEG, LOAD_BAND_FACTOR * float(np.sqrt(np.mean(pre**2))))
    assert s["kind"] == "load" and s["k"] == 1040 and s["mass_kg"] == 5.0
    assert s["band_deg"] == pytest.approx(band)
    lr = load_recovery(t[j:], e[j:], t[j], band)
    assert s["recovery_time_s"] == lr.recovery_time_s and s["peak_dev_deg"] == lr.peak_dev_deg
    # the decay's crossing of the band, to within a sample's linear interpolation
    assert s["recovery_time_s"] == pytest.approx(tau * math.log(1.5 / band), abs=TS)


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    yield from _make(tmp_path, controller="asmc", plant_noise_deg=0.0)


def test_a_run_stores_its_step_metrics_and_they_match_the_samples(live: Live) -> None:
    c = live.client
    ref = {"kind": "step", "amplitude_deg": 10.0, "offset_deg": 0.0, "step_time_s": 1.0}
    _ok(c.put("/api/reference", json=ref))
    k0 = _ok(c.post("/api/start"))["k"]
    live.step(800)
    kl = _ok(c.post("/api/load", json={"mass_kg": 5.0}))["k"]
    live.step(800)
    _ok(c.post("/api/stop"))
    live.step(5)
    run_id = _ok(c.get("/api/runs"))["runs"][0]["id"]
    d = _ok(c.get(f"/api/runs/{run_id}"))
    steps = d["step_metrics"]
    assert [s["kind"] for s in steps] == ["reference", "load"]
    assert steps[1]["k"] == kl and steps[1]["previous_kg"] == 0.0
    # independent: the CSV's samples through step_metrics / load_recovery directly
    tr = Trace.from_csv(io.StringIO(c.get(f"/api/runs/{run_id}/samples.csv").text))
    t = (tr.k - k0) * TS
    j = int(np.nonzero(np.diff(tr.ref) != 0.0)[0][-1]) + 1
    assert steps[0]["k"] == int(tr.k[j]) and steps[0]["t_s"] == pytest.approx(t[j])
    jl = int(np.searchsorted(tr.k, kl))
    m = step_metrics(t[j:jl], tr.theta[j:jl], tr.ref[j], tr.ref[j - 1], t[j])
    assert steps[0]["rise_time_s"] == m.rise_time_s
    assert steps[0]["overshoot_pct"] == m.overshoot_pct
    assert steps[0]["steady_state_error"] == m.steady_state_error
    lr = load_recovery(t[jl:], tr.e[jl:], t[jl], steps[1]["band_deg"])
    assert steps[1]["peak_dev_deg"] == lr.peak_dev_deg
    assert (steps[1]["recovery_time_s"] is None) == math.isinf(lr.recovery_time_s)
    # stored with the run: the database's summary holds the same list
    live.sync()
    with sqlite3.connect(live.db) as con:
        (summary,) = con.execute("SELECT summary FROM runs WHERE id=?", (run_id,)).fetchone()
    assert json.loads(summary)["step_metrics"] == steps
    assert _ok(c.get(f"/api/runs/{run_id}"))["step_metrics"] == steps
