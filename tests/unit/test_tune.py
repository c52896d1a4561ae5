"""The auto-tuner (``pam_control.tune``, ``pam-control tune``).

What is checked, on small budgets (a few candidates, one or two Table III rows, short runs):

- the tune gives the same result in process and on a Dask ``LocalCluster`` of 2 workers
  (loopback), for the same seed;
- the JSON's ``controller`` is accepted unchanged by ``PUT /api/controller`` (in process);
- the result's cost is <= the start's, and the start's cost is the preset's;
- the cost of one candidate, recomputed independently through
  :func:`pam_control.experiments.run_table3`, equals the tuner's;
- the variants are reproducible for a seed and inside the documented spread; the search ranges lie
  inside each field's bounds; bad command-line input exits 2 naming the option.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pam_control.cli import main
from pam_control.controllers import KINDS, PRESETS, config_from_dict
from pam_control.experiments import PAPER_TABLE3, TABLE3_CELLS, run_table3
from pam_control.tune import (
    TUNE_PLANTS,
    TUNE_SPACE,
    CostWeights,
    DaskExecutor,
    aggregate,
    cell_score,
    draw_variants,
    parse_cells,
    tune,
)

if TYPE_CHECKING:
    from conftest import AppClient

SMALL: dict[str, Any] = {
    "plant": "twin-itv",
    "seed": 3,
    "budget": 5,
    "cells": (("pure_sine", 0.8),),
    "n_variants": 1,
    "duration_s": 4.0,
}


@pytest.fixture(scope="module")
def small_result() -> Any:
    return tune(**SMALL)


def _comparable(d: dict[str, Any]) -> dict[str, Any]:
    out = dict(d)
    out.pop("executor")
    return out


@pytest.mark.slow
def test_same_result_in_process_and_on_a_dask_local_cluster(small_result: Any) -> None:
    with DaskExecutor("local", workers=2) as ex:
        assert ex.address.startswith("tcp://127.0.0.1:")
        on_dask = tune(**SMALL, executor=ex)
    assert _comparable(on_dask.to_dict()) == _comparable(small_result.to_dict())
    assert on_dask.settings["executor"].startswith("tcp://127.0.0.1:")


@pytest.mark.slow
def test_progress_observes_without_changing_the_result(small_result: Any) -> None:
    recs: list[dict[str, Any]] = []
    watched = tune(**SMALL, progress=recs.append)
    assert watched.to_dict() == small_result.to_dict()
    # one call per evaluation, in order, carrying the evaluation's own record
    assert [{k: r[k] for k in ("n", "params", "cost")} for r in recs] == watched.evaluations
    assert all(r["budget"] == SMALL["budget"] for r in recs)
    # best so far: the running minimum of the costs, recomputed here
    assert [r["best_cost"] for r in recs] == list(np.minimum.accumulate([r["cost"] for r in recs]))
    its = [r["iteration"] for r in recs]
    assert its == sorted(its) and its[0] == 0


@pytest.mark.slow
def test_cost_not_above_the_start_and_the_start_is_the_preset(small_result: Any) -> None:
    r = small_result
    assert r.cost <= r.start_cost
    assert r.start == PRESETS["hardware"].config
    assert r.evaluations[0]["params"] == {"lam": 12.0, "k_s": 12.0, "dist_rate": 1.0,
                                          "model_rate": 50.0}  # fmt: skip
    assert r.evaluations[0]["cost"] == r.start_cost
    assert 1 <= len(r.evaluations) <= SMALL["budget"]
    assert r.cost == min(e["cost"] for e in r.evaluations)


@pytest.mark.slow
def test_cost_recomputed_independently_for_one_candidate(small_result: Any) -> None:
    """The tuned controller's cost again, each variant through run_table3 and the stated formula."""
    r = small_result
    cfg = r.controller
    w = CostWeights()
    scores = []
    for v in r.variants:
        recs = run_table3(
            plant_factory=lambda _load, v=v: v.make_plant(SMALL["plant"]),
            controller=cfg,
            cells=SMALL["cells"],
            duration_s=SMALL["duration_s"],
        )
        cells = [x for x in recs if x["load_kg"] == 0.0]  # the factory sets the variant's load
        per_cell = []
        for x in cells:
            paper = PAPER_TABLE3[(x["signal"], x["freq_hz"], 0.0 if v.load_kg < 2.5 else 5.0,
                                  "asmc")]  # fmt: skip
            assert not x["diverged"]
            per_cell.append(
                x["rmse_deg"] / paper + w.sat * x["saturated_fraction"] + w.du * x["chattering_v"]
            )
        scores.append(float(np.mean(per_cell)))
    assert_allclose(scores, r.variant_scores, rtol=1e-12)
    assert_allclose(max(scores), r.cost, rtol=1e-12)


def test_the_json_controller_is_accepted_by_put_api_controller(
    app_client: AppClient, tmp_path: Path
) -> None:
    out = tmp_path / "tune.json"
    argv = ["tune", "--plant", "twin", "--seed", "2", "--budget", "3", "--cells", "pure:0.8",
            "--variants", "0", "--duration", "3", "--no-table3", "--json", str(out)]  # fmt: skip
    assert main(argv) == 0
    doc = json.loads(out.read_text())
    for key in ("controller", "cost", "start_cost", "variants", "seed", "figures", "evaluations"):
        assert key in doc
    assert doc["cost"] <= doc["start_cost"]
    body = doc["controller"]
    assert body["type"] == "asmc_hw"
    got = app_client.client.put("/api/controller", json=body)
    assert got.status_code == 200, got.text
    reply = got.json()
    for name, value in body.items():
        assert reply[name] == value, name
    assert config_from_dict(body, whole=True).to_dict() == body


def test_variants_are_seeded_and_within_the_stated_spread() -> None:
    a = draw_variants("twin-itv", 50, seed=7)
    assert a == draw_variants("twin-itv", 50, seed=7)
    assert a != draw_variants("twin-itv", 50, seed=8)
    base = TUNE_PLANTS["twin-itv"]
    assert (a[0].load_kg, a[1].load_kg) == (0.0, 5.0)
    assert all(v.input_gain == 1.0 and v.damping_scale == 1.0 for v in a[:2])
    for v in a[2:]:
        assert 0.0 <= v.load_kg <= 10.0
        assert 0.85 <= v.input_gain <= 1.15
        assert 0.01 <= v.noise_std_deg <= 0.1
        assert base.dead_time_s - 0.005 - 1e-12 <= v.dead_time_s <= base.dead_time_s + 0.010
        assert 0.7 <= v.damping_scale <= 1.5
    twin = draw_variants("twin", 50, seed=7)
    assert min(v.dead_time_s for v in twin) == 0.0  # never below 0
    with pytest.raises(ValueError, match="plant must be one of twin, twin-itv"):
        draw_variants("arx", 1)


@pytest.mark.parametrize("kind", list(TUNE_SPACE))
def test_search_ranges_lie_within_the_fields_bounds(kind: str) -> None:
    params = {p.name: p for p in KINDS[kind].params}
    default = KINDS[kind].default_config()
    for f in TUNE_SPACE[kind]:
        assert params[f.name].check(f.lo) == f.lo
        assert params[f.name].check(f.hi) == f.hi
        assert f.lo <= getattr(default, f.name) <= f.hi
        for z in (0.0, 0.37, 1.0):
            assert f.lo <= f.decode(z) <= f.hi
        assert f.decode(f.encode(getattr(default, f.name))) == getattr(default, f.name)


def test_cell_score_and_aggregate_by_hand() -> None:
    fig = {"ratio": 0.2, "saturated_fraction": 0.1, "chattering_v": 0.05, "diverged": False}
    assert cell_score(fig) == pytest.approx(0.2 + 0.5 + 0.1)
    assert cell_score({**fig, "diverged": True}) == 100.0
    assert cell_score(fig, CostWeights(sat=0.0, du=0.0)) == pytest.approx(0.2)
    scores = [0.1, 0.5, 0.3, 0.2]
    assert aggregate(scores) == 0.5
    assert aggregate(scores, 0.5) == 0.3  # 'higher' of positions 1 and 2 of the sorted scores
    assert aggregate(scores, 0.1) == 0.2


def test_parse_cells() -> None:
    assert parse_cells("pure:0.8,mixed_sine:0.4") == (("pure_sine", 0.8), ("mixed_sine", 0.4))
    assert parse_cells(",".join(f"{s}:{f}" for s, f in TABLE3_CELLS)) == TABLE3_CELLS
    with pytest.raises(ValueError, match="not a Table III row"):
        parse_cells("pure:0.3")


@pytest.mark.slow
def test_differential_evolution_is_reproducible() -> None:
    kw = {**SMALL, "method": "de", "budget": 6, "fields": ("lam", "k_s")}
    a, b = tune(**kw), tune(**kw)
    assert a.to_dict() == b.to_dict()
    assert a.cost <= a.start_cost
    assert len(a.evaluations) <= 6
    assert math.isfinite(a.cost)


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--budget", "0"], "argument --budget: 0 is not an integer in [1, 100000]"),
        (["--quantile", "0"], "argument --quantile: 0 is not a number in (0.0, 1.0]"),
        (["--cells", "pure:0.3"], "argument --cells: 'pure:0.3' is not a Table III row"),
        (["--dask", "udp://x"], "argument --dask: 'udp://x' is not 'local' or tcp://HOST:PORT"),
        (["--workers", "0"], "argument --workers: 0 is not an integer in [1, 256]"),
        (["--fields", "kp"], "argument --fields: among lam, k_s, dist_rate, model_rate"),
        (["--preset", "baseline", "--kind", "asmc_hw"], "argument --kind: preset 'baseline'"),
        (["--plant", "arx"], "argument --plant: invalid choice"),
        (["--model-json", "/nonexistent.json"], "argument --model-json: not a readable JSON"),
    ],
)
def test_bad_cli_input_exits_2_naming_the_option(
    argv: list[str], match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        status = main(["tune", *argv])
        raise SystemExit(status)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert match in err


def test_the_cli_tunes_on_an_identified_model_from_identify_json(tmp_path: Any) -> None:
    """``--model-json`` (identify --json's output): the candidates are built on that model."""
    from pam_control.model import ArxModel

    fit = {"a": [-1.9567, 0.9576], "b": [0.0140, 0.0137], "Ts": 0.005, "K": 30.0}
    (tmp_path / "fit.json").write_text(json.dumps(fit))
    out = tmp_path / "tuned.json"
    argv = ["tune", "--plant", "twin", "--budget", "2", "--variants", "0", "--cells", "pure:0.8"]
    argv += ["--duration", "2", "--no-table3", "--model-json", str(tmp_path / "fit.json")]
    assert main([*argv, "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["model"] == {"a": fit["a"], "b": fit["b"], "Ts": 0.005}
    mine = tune(
        plant="twin",
        budget=2,
        n_variants=0,
        cells=parse_cells("pure:0.8"),
        duration_s=2.0,
        model=ArxModel(a=tuple(fit["a"]), b=tuple(fit["b"])),
    )
    assert got["start_cost"] == mine.start_cost and got["cost"] == mine.cost
