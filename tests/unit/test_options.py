"""One meaning per word: a plant name is one plant everywhere, and no option is silently ignored.

Issue 14: ``--plant arx`` had 0.05 deg sensor noise in ``table3`` and none in ``simulate``,
``sweep`` and ``serve``; ``simulate --boundary-layer 0.5`` in the paper's mode did nothing. Here:
the plant registry's noise default reaches every command and is recorded in its output; every
option combination that would be ignored is refused with exit status 2 and one line naming the
option; ``sweep`` ranks by a cost and records what it ran.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pam_control.cli import main
from pam_control.controllers import PRESETS, TABLE2_GAINS, make_controller
from pam_control.experiments import (
    SWEEP_COSTS,
    run_table3,
    sweep,
    sweep_cost,
    sweep_edges,
)
from pam_control.plants.registry import PLANT_NOISE_DEG, PLANTS, default_noise_deg, make_plant
from pam_control.references import Reference
from pam_control.simulate import simulate, simulate_batch


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``pam-control ARGV`` in process: (status, stdout, stderr); argparse's exits included."""
    try:
        status = main(argv)
    except SystemExit as exc:
        status = int(exc.code or 0)
    out = capsys.readouterr()
    return status, out.out, out.err


# -- 1. one plant per name ---------------------------------------------------------------------


@pytest.mark.parametrize("name", PLANTS)
def test_every_plant_name_has_one_noise_default_and_make_plant_uses_it(name: str) -> None:
    assert set(PLANT_NOISE_DEG) == set(PLANTS)
    assert default_noise_deg(name) == 0.05
    p = make_plant(name, seed=3)
    assert p.noise_std_deg == PLANT_NOISE_DEG[name]  # type: ignore[attr-defined]
    q = make_plant(name, seed=3, noise_std_deg=0.0)
    assert q.noise_std_deg == 0.0  # type: ignore[attr-defined]


def test_the_arx_plant_reads_with_its_default_noise_and_without_it_when_asked() -> None:
    p = make_plant("arx", seed=1)
    r = np.array([p.read() for _ in range(4000)])  # at rest: the reading is the noise
    assert_allclose(np.std(r), 0.05, rtol=0.05)
    q = make_plant("arx", seed=1, noise_std_deg=0.0)
    assert all(q.read() == 0.0 for _ in range(100))


def test_table3_and_simulate_run_the_same_arx_plant(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The same name, seed, controller and reference give the same run in both commands."""
    js = tmp_path / "t3.json"
    st, _, err = run(
        ["table3", "--plant", "arx", "--mode", "safe", "--duration", "2", "--json", str(js)],
        capsys,
    )
    assert st == 0, err
    recs = json.loads(js.read_text())
    assert {r["plant_noise_deg"] for r in recs} == {0.05}
    cell = next(
        r
        for r in recs
        if (r["signal"], r["freq_hz"], r["load_kg"], r["controller"])
        == ("pure_sine", 0.5, 0.0, "smc")
    )
    out = tmp_path / "s.csv"
    st, text, err = run(
        [
            *("simulate", "--plant", "arx", "--controller", "smc", "--mode", "safe"),
            *("--freq", "0.5", "--duration", "2", "--out", str(out)),
        ],
        capsys,
    )
    assert st == 0, err
    assert "plant arx (noise 0.05 deg)" in text
    # simulate scores from min(period, duration / 2) = 1 s, table3 from its window: both 1 s
    assert f"RMSE {cell['rmse_deg']:.3f} deg" in text


@pytest.mark.slow
def test_plant_noise_option_reaches_every_command_and_its_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    js = tmp_path / "t3.json"
    argv = ["table3", "--plant", "twin", "--duration", "1", "--plant-noise-deg", "0", "--json"]
    assert run([*argv, str(js)], capsys)[0] == 0
    assert {r["plant_noise_deg"] for r in json.loads(js.read_text())} == {0.0}
    js = tmp_path / "sw.json"
    argv = ["sweep", "--k-sw", "0.2:0.6:2", "--duration", "1", "--plant-noise-deg", "0.1"]
    assert run([*argv, "--json", str(js)], capsys)[0] == 0
    assert json.loads(js.read_text())["plant_noise_deg"] == 0.1
    js = tmp_path / "rb.json"
    argv = ["robustness", "--preset", "hardware", "--duration", "0.5", "--plant-noise-deg", "0.02"]
    assert run([*argv, "--json", str(js)], capsys)[0] == 0
    rb = {r["variant"]: r["plant_noise_deg"] for r in json.loads(js.read_text())}
    assert rb["twin as designed"] == 0.02 and rb["noise 0.1 deg"] == 0.1
    js = tmp_path / "id.json"
    argv = ["identify", "--plant", "arx", "--duration", "5", "--json", str(js)]
    assert run(argv, capsys)[0] == 0
    assert json.loads(js.read_text())["plant_noise_deg"] == 0.05


def test_serve_settings_take_the_noise_and_refuse_it_on_a_real_rig() -> None:
    from pydantic import ValidationError

    from server.rig.plants import make_live_plant
    from server.settings import Settings

    assert make_live_plant(Settings(plant="arx")).noise_std_deg == 0.05  # type: ignore[attr-defined]
    p = make_live_plant(Settings(plant="twin", plant_noise_deg=0.0))
    assert p.noise_std_deg == 0.0  # type: ignore[attr-defined]
    with pytest.raises(ValidationError, match="real rig"):
        Settings(plant="udp", rig="127.0.0.1:9870", plant_noise_deg=0.1)


def test_run_table3_refuses_a_noise_with_a_plant_factory() -> None:
    with pytest.raises(ValueError, match="plant_factory"):
        run_table3(plant_factory=lambda kg: make_plant("arx"), noise_std_deg=0.1)


# -- 2. every option acts or is refused ----------------------------------------------------------

#: (argv, the option the one-line refusal names): every combination that used to be ignored.
REFUSED: list[tuple[list[str], str]] = [
    (["simulate", "--boundary-layer", "0.5"], "--boundary-layer"),  # paper mode, the default
    (["simulate", "--p-max", "10"], "--p-max"),
    (["simulate", "--controller", "smc", "--phi", "0.04"], "--phi"),
    (["simulate", "--controller", "smc", "--mode", "safe", "--p-max", "10"], "--p-max"),
    (["simulate", "--preset", "paper", "--boundary-layer", "1"], "--boundary-layer"),
    (["simulate", "--preset", "hardware", "--boundary-layer", "3"], "--boundary-layer"),
    (["simulate", "--preset", "baseline", "--kd", "0", "--tau-d", "0.05"], "--tau-d"),
    (["simulate", "--load-at", "5"], "--load-at"),
    (["robustness", "--boundary-layer", "1"], "--boundary-layer"),
    (["robustness", "--controller", "smc", "--phi", "0.1"], "--phi"),
    (["sweep", "--k-sw", "0.1:1:3", "--boundary-layer", "0.5"], "--boundary-layer"),
    (["sweep", "--k-sw", "0.1:1:3", "--boundary-layer", "0.1:1:3"], "--boundary-layer"),
    (["sweep", "--controller", "smc", "--k-sw", "0.1:1:3", "--phi", "0.01:0.1:3"], "--phi"),
    (["sweep", "--preset", "hardware", "--lam", "8:12:2", "--boundary-layer", "1:3:2"], "--bo"),
    (["sweep", "--k-sw", "0.1:1:3", "--w-sat-deg", "2"], "--w-sat-deg"),
    (["sweep", "--k-sw", "0.1:1:3", "--w-du-deg-per-v", "2"], "--w-du-deg-per-v"),
    (["sweep", "--k-sw", "0.1:1:3", "--load-at", "3"], "--load-at"),
    (["table3", "--boundary-layer", "1"], "--boundary-layer"),
    (["table3", "--preset", "hardware", "--mode", "safe"], "--preset"),
    (["identify", "--from", "x.csv", "--excitation", "multisine"], "--excitation"),
    (["identify", "--from", "x.csv", "--duration", "10"], "--duration"),
    (["identify", "--run", "1", "--amplitude-v", "0.2"], "--amplitude-v"),
    (["identify", "--from", "x.csv", "--seed", "3"], "--seed"),
    (["identify", "--from", "x.csv", "--plant-noise-deg", "0.1"], "--plant-noise-deg"),
    (["identify", "--plant", "arx", "--db", "x.db"], "--db"),
]


@pytest.mark.parametrize(("argv", "option"), REFUSED, ids=[" ".join(a) for a, _ in REFUSED])
def test_an_option_that_would_be_ignored_is_refused_in_one_line(
    argv: list[str], option: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    extra = ["--duration", "1", "--out", str(tmp_path / "t.csv")] if argv[0] == "simulate" else []
    if argv[0] == "sweep":
        extra = ["--duration", "1"]
    status, out, err = run(argv + extra, capsys)
    assert status == 2
    line = err.strip()
    assert "\n" not in line and "Traceback" not in line
    assert f"argument {option}" in line, line
    assert out == ""  # nothing ran


def test_the_same_fields_act_where_their_switch_is_on(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Each refused field is accepted once its mode or switch is on (so the refusal is exact)."""
    csv = ["--duration", "0.5", "--out", str(tmp_path / "t.csv")]
    for argv in (
        ["simulate", "--mode", "safe", "--boundary-layer", "0.5", "--p-max", "10"],
        ["simulate", "--controller", "smc", "--mode", "safe", "--boundary-layer", "1"],
        ["simulate", "--preset", "safe", "--boundary-layer", "1"],
        ["simulate", "--preset", "hardware", "--eta", "5", "--boundary-layer", "3"],
        ["simulate", "--preset", "baseline", "--kd", "0.001", "--tau-d", "0.05"],
        ["simulate", "--mode", "paper", "--boundary-layer", "none"],  # off is not ignored
        ["simulate", "--load-kg", "5", "--load-at", "0.2"],
    ):
        status, _, err = run(argv + csv, capsys)
        assert status == 0, (argv, err)


def test_inactive_fields_follow_the_settings() -> None:
    from pam_control.controllers import patch_config

    asmc = TABLE2_GAINS["asmc"]
    assert set(asmc.inactive_fields()) == {"boundary_layer", "p_max"}
    assert asmc.with_changes(mode="safe").inactive_fields() == {}
    assert set(TABLE2_GAINS["smc"].with_changes(mode="safe").inactive_fields()) == {"phi", "p_max"}
    hw = PRESETS["hardware"].config
    assert set(hw.inactive_fields()) == {"boundary_layer"}
    assert patch_config(hw, {"eta": 1.0}).inactive_fields() == {}
    pid = PRESETS["baseline"].config
    assert pid.inactive_fields() == {}
    assert set(patch_config(pid, {"kd": 0.0}).inactive_fields()) == {"tau_d"}


# -- 3. sweep: cost, edges, the record of what ran -----------------------------------------------


def test_batch_saturation_and_chatter_equal_the_single_runs() -> None:
    """The vectorised runner's new figures against Trace.metrics, run by run, with noise."""
    ref = Reference("pure_sine", 20.0, 0.5)
    cfgs = [
        TABLE2_GAINS["asmc"],
        TABLE2_GAINS["smc"].with_changes(mode="safe", boundary_layer=1.0),
        TABLE2_GAINS["asmc"].with_changes(k_sw=0.1, alpha=0.9),
    ]
    res = simulate_batch(cfgs, ref, 3.0, noise_std_deg=0.05, seeds=[7] * 3, window_start_s=1.0)
    for i, c in enumerate(cfgs):
        tr = simulate(make_plant("arx", seed=7), make_controller(c), ref, 3.0)
        m = tr.metrics(1.0, c.u_max)
        assert_allclose(res.rmse_deg[i], m["rmse_deg"], rtol=1e-12)
        assert_allclose(res.saturated_fraction[i], m["saturated_fraction"], rtol=1e-12)
        assert_allclose(res.chattering_v[i], m["chattering_v"], rtol=1e-9)


def test_sweep_cost_by_hand() -> None:
    assert SWEEP_COSTS == ("rmse", "rmse+effort")
    assert sweep_cost(0.5, 0.2, 0.01) == 0.5
    assert_allclose(sweep_cost(0.5, 0.2, 0.01, "rmse+effort", 2.0, 10.0), 0.5 + 0.4 + 0.1)  # type: ignore[arg-type]
    assert sweep_cost(None, 0.2, 0.01, "rmse+effort") is None
    with pytest.raises(ValueError, match="cost must be one of"):
        sweep_cost(0.5, 0.0, 0.0, "iae")


def test_sweep_ranks_by_the_cost_and_finds_the_edges() -> None:
    ref = Reference("pure_sine", 20.0, 0.5)
    grid = {"k_sw": [0.1, 0.5, 1.0], "alpha": [0.1, 0.9]}
    by_rmse = sweep("asmc", ref, duration_s=2.0, grid=grid)
    by_eff = sweep("asmc", ref, duration_s=2.0, grid=grid, cost="rmse+effort")
    for recs in (by_rmse, by_eff):
        costs = [r["cost"] for r in recs]
        assert costs == sorted(costs)
        assert all(r["saturated_fraction"] is not None for r in recs)
    for r in by_eff:
        expect = r["rmse_deg"] + r["saturated_fraction"] + 10.0 * r["chattering_v"]
        assert_allclose(r["cost"], expect, rtol=1e-12)
    best = by_rmse[0]
    edges = sweep_edges(by_rmse, grid)
    assert edges == [n for n in grid if best[n] in (min(grid[n]), max(grid[n]))]


def test_sweep_json_records_what_it_ran_and_warns_on_the_edge(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    js = tmp_path / "sw.json"
    argv = ["sweep", "--mode", "safe", "--k-sw", "0.1:0.9:3", "--boundary-layer", "0.5:2:2"]
    argv += ["--duration", "2", "--seed", "4", "--cost", "rmse+effort", "--w-du-deg-per-v", "5"]
    status, out, err = run([*argv, "--json", str(js)], capsys)
    assert status == 0, err
    d = json.loads(js.read_text())
    assert d["kind"] == "asmc" and d["mode"] == "safe" and d["plant"] == "arx"
    assert d["plant_noise_deg"] == 0.05 and d["seed"] == 4 and d["duration_s"] == 2.0
    assert d["reference"]["kind"] == "pure_sine" and d["reference"]["freq_hz"] == 0.1
    assert d["cost"] == "rmse+effort" and d["w_sat_deg"] == 1.0 and d["w_du_deg_per_v"] == 5.0
    assert d["grid"] == {"k_sw": [0.1, 0.5, 0.9], "boundary_layer": [0.5, 2.0]}
    assert len(d["runs"]) == 6
    for r in d["runs"]:
        assert {"rmse_deg", "saturated_fraction", "chattering_v", "cost"} <= set(r)
    assert "ranked by rmse+effort" in out
    for name in d["best_on_edge"]:
        assert f"warning: the best {name} =" in err
    assert len(err.strip().splitlines()) == len(d["best_on_edge"])
