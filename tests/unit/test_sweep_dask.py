"""``sweep`` on Dask (``pam-control sweep --dask local|tcp://...``): the same records as in process.

A 2-worker ``LocalCluster`` on loopback (one for the module) runs tiny grids: the paper's ASMC
on the ARX plant with noise and a load step (the vectorised path, cut into chunks), and the
hardware ASMC on the twin (one run per task). The records equal the in-process sweep's exactly,
for every chunk size; one grid point is recomputed independently through
:func:`pam_control.simulate.simulate`; the command gives the same output and JSON (but its
``executor``) with ``--dask tcp://`` (the module's scheduler) and ``--dask local``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pam_control.cli import main
from pam_control.controllers import make_controller, patch_config, preset
from pam_control.executors import DaskExecutor
from pam_control.experiments import sweep
from pam_control.metrics import steady_state_start_s
from pam_control.plants.registry import make_plant
from pam_control.references import Reference
from pam_control.simulate import simulate

distributed = pytest.importorskip("dask.distributed", reason="dask/distributed (cluster extra)")

REF = Reference("pure_sine", 20.0, 0.5)
ARX: dict[str, Any] = {
    "duration_s": 4.0,
    "grid": {"k_sw": [0.1, 0.4, 0.7, 1.0], "alpha": [0.2, 0.8]},
    "noise_std_deg": 0.05,
    "load_kg": 2.0,
    "load_at_s": 1.0,
    "seed": 3,
}
TWIN: dict[str, Any] = {
    "duration_s": 3.0,
    "plant": "twin",
    "grid": {"lam": [8.0, 16.0], "k_s": [6.0, 12.0]},
    "base": preset("hardware").config,
    "seed": 1,
}


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        yield str(cluster.scheduler_address)


@pytest.mark.slow
@pytest.mark.parametrize(("kind", "kw"), [("asmc", ARX), ("asmc_hw", TWIN)])
def test_the_same_records_on_dask_for_every_chunk_size(
    scheduler: str, kind: str, kw: dict[str, Any]
) -> None:
    here = sweep(kind, REF, **kw)
    n = math.prod(len(v) for v in kw["grid"].values())
    assert len(here) == n
    with DaskExecutor(scheduler) as ex:
        assert ex.n_workers == 2
        for size in (1, 3, n):
            assert sweep(kind, REF, **kw, executor=ex, chunk_size=size) == here, size


def test_one_grid_point_recomputed_independently() -> None:
    recs = sweep("asmc_hw", REF, **TWIN)
    r = next(r for r in recs if r["lam"] == 16.0 and r["k_s"] == 6.0)
    cfg = patch_config(TWIN["base"], {"lam": 16.0, "k_s": 6.0})
    from pam_control.plants.registry import default_noise_deg

    plant = make_plant("twin", seed=1, noise_std_deg=default_noise_deg("twin"))
    tr = simulate(plant, make_controller(cfg), REF, 3.0)
    win = np.asarray(tr.t) >= steady_state_start_s(3.0, REF.period_s)
    e = np.asarray(tr.e)[win]
    assert r["rmse_deg"] == pytest.approx(float(np.sqrt(np.mean(e**2))), rel=1e-12)
    assert r["max_abs_e_deg"] == pytest.approx(float(np.max(np.abs(e))), rel=1e-12)


ARGV = ["sweep", "--controller", "asmc", "--k-sw", "0.1:1:3", "--alpha", "0.2:0.8:2"]
ARGV += ["--duration", "3", "--plant-noise-deg", "0.05", "--seed", "2"]


def _run(argv: list[str], tmp: Path, name: str, capsys: Any) -> tuple[str, dict[str, Any]]:
    out = tmp / f"{name}.json"
    assert main([*argv, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    return text, json.loads(out.read_text())


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:Port 8787 is already in use")
def test_the_command_gives_the_same_output_on_dask(
    scheduler: str, tmp_path: Path, capsys: Any
) -> None:
    text, rec = _run(ARGV, tmp_path, "here", capsys)
    assert rec.pop("executor") == "in-process" and len(rec["runs"]) == 6
    for how, argv in [
        ("tcp", [*ARGV, "--dask", scheduler]),
        ("local", [*ARGV, "--dask", "local", "--workers", "2"]),
    ]:
        t, r = _run(argv, tmp_path, how, capsys)
        assert r.pop("executor").startswith("tcp://127.0.0.1:")
        assert (t, r) == (text, rec), how


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--dask", "nowhere"], "argument --dask: 'nowhere' is not 'local' or tcp://HOST:PORT"),
        (["--dask", "local", "--workers", "0"], "argument --workers: 0 is not an integer"),
    ],
)
def test_bad_dask_options_exit_2_naming_them(extra: list[str], needle: str, capsys: Any) -> None:
    with pytest.raises(SystemExit) as exc:
        main([*ARGV, *extra])
    assert exc.value.code == 2
    assert needle in capsys.readouterr().err
