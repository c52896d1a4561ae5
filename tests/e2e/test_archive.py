"""The lab archive (pam_control/runs/archive.py): three rigs' runs in one folder, read four ways.

Three run databases (three rigs, twins with different seeds) are archived into one folder at the
same time, by three threads, and three servers (``serve --archive``) archive their runs into one
folder as they end; ``runs query`` (DuckDB) counts the runs and computes each rig's
mean RMSE, and pandas and Dask give the same numbers from the same folder. A run archived again
is not counted twice; a file being written (its temporary name) is never read as a run.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import LiveServer, wait_until

from pam_control.cli import main
from pam_control.controllers.registry import make_controller, preset
from pam_control.loop import TRACE_COLUMNS, guarded_tick
from pam_control.plants.registry import make_plant
from pam_control.references import Reference
from pam_control.runs.archive import archive_runs, query
from pam_control.runs.data import connect_ro, list_runs, read_columns
from server.runs.storage import RunStore

pytest.importorskip("duckdb")
pytest.importorskip("pyarrow")

Ts = 0.005
RIGS = {"rig-a": 1, "rig-b": 2, "rig-c": 3}


def _record(db: Path, seed: int, runs: int = 2, ticks: int = 600) -> None:
    plant = make_plant("twin", seed=seed)
    ctrl = make_controller(preset("hardware").config)
    meta = {"plant": "twin", "controller": preset("hardware").config.to_dict(), "Ts": Ts}
    with RunStore(db) as store:
        k = 0
        for r in range(runs):
            store.begin_run({**meta, "preset": "hardware"}).result(5)
            ref = Reference("pure_sine", 10.0 + 5 * r, 0.5)
            k0 = k
            rows = []
            for _ in range(ticks):
                rows.append(guarded_tick(k, plant, ctrl, ref, k_ref=k0)[0])
                k += 1
            for i in range(0, len(rows), 5):
                store.on_samples(rows[i : i + 5])
            store.end_run("stopped")
        assert store.flush()


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Path]]:
    root = tmp_path_factory.mktemp("lab")
    dbs = {rig: root / f"{rig}.db" for rig in RIGS}
    for rig, seed in RIGS.items():
        _record(dbs[rig], seed)
    dest = root / "archive"
    # a file being written when the readers look: never read as a run
    part = dest / "runs" / "rig=rig-x" / "date=2026-12-22"
    part.mkdir(parents=True)
    (part / ".rig-x-9-1.parquet.tmp-123").write_bytes(b"PAR1 half a file")
    errors: list[BaseException] = []

    def work(rig: str) -> None:
        try:
            archive_runs(dbs[rig], dest, rig)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(rig,)) for rig in RIGS]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors
    archive_runs(dbs["rig-b"], dest, "rig-b")  # again: replaces its own files
    return dest, dbs


def _expected(dbs: dict[str, Path]) -> dict[str, tuple[int, float]]:
    out = {}
    for rig, db in dbs.items():
        con = connect_ro(db)
        runs = list_runs(con)
        con.close()
        out[rig] = (len(runs), float(np.mean([r["rmse_deg"] for r in runs])))
    return out


def test_duckdb_counts_the_runs_and_each_rigs_mean_rmse(lab: tuple[Path, dict[str, Path]]) -> None:
    dest, dbs = lab
    cols, rows = query(
        dest, "SELECT rig, count(*), avg(rmse_deg) FROM runs GROUP BY rig ORDER BY rig"
    )
    assert cols[0] == "rig"
    want = _expected(dbs)
    assert [r[0] for r in rows] == sorted(RIGS)
    for rig, n, mean in rows:
        assert n == want[rig][0] == 2  # rig-b archived twice: still 2
        assert math.isclose(mean, want[rig][1], rel_tol=1e-12)
    _, (total,) = query(dest, "SELECT count(*) FROM samples")
    assert total[0] == 3 * 2 * 600
    # a run's samples in the archive are its samples in the database, bit for bit
    _, got = query(
        dest,
        "SELECT k, theta, u FROM samples WHERE rig = 'rig-c' AND run_id = 2 ORDER BY k",
    )
    con = connect_ro(dbs["rig-c"])
    k, v = read_columns(con, 2, ("theta", "u"))
    con.close()
    assert [r[0] for r in got] == k.tolist()
    assert np.array_equal(np.array([r[1] for r in got]).view(np.uint64), v["theta"].view(np.uint64))
    joined = query(
        dest,
        "SELECT r.rig, count(*) FROM samples s JOIN runs r USING (run_uid) GROUP BY r.rig",
    )[1]
    assert sorted(joined) == [(rig, 1200) for rig in sorted(RIGS)]


def test_pandas_and_dask_read_the_same_numbers(lab: tuple[Path, dict[str, Path]]) -> None:
    pd = pytest.importorskip("pandas")
    dd = pytest.importorskip("dask.dataframe")
    dest, dbs = lab
    want = _expected(dbs)
    runs = pd.read_parquet(dest / "runs")
    by = runs.groupby("rig", observed=True)["rmse_deg"].agg(["count", "mean"])
    for rig in RIGS:
        assert by.loc[rig, "count"] == want[rig][0]
        assert math.isclose(by.loc[rig, "mean"], want[rig][1], rel_tol=1e-12)
    samples = dd.read_parquet(str(dest / "samples"))
    counts = samples.groupby("rig", observed=True)["k"].count().compute()
    assert {str(r): int(n) for r, n in counts.items()} == dict.fromkeys(RIGS, 1200)
    assert set(samples.columns) >= {"run_uid", "run_id", *TRACE_COLUMNS}
    druns = dd.read_parquet(str(dest / "runs")).compute()
    assert len(druns) == len(runs) == 6


def test_the_command_line_archives_and_queries(
    lab: tuple[Path, dict[str, Path]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, dbs = lab
    dest = tmp_path / "arch"
    assert main(["runs", "archive", "--db", str(dbs["rig-a"]), "--to", str(dest),
                 "--rig-name", "bench-1"]) == 0  # fmt: skip
    assert "2 runs archived" in capsys.readouterr().out
    assert (
        main(
            ["runs", "query", "--archive", str(dest), "SELECT rig, count(*) FROM runs GROUP BY rig"]
        )
        == 0
    )
    out = capsys.readouterr().out.splitlines()
    assert out[1] == "bench-1\t2"
    assert main(["runs", "query", "--archive", str(dest), "SELECT nope FROM runs"]) == 2
    assert "argument SQL:" in capsys.readouterr().err
    assert main(["runs", "archive", "--db", str(dbs["rig-a"]), "--to", str(dest),
                 "--rig-name", "../x"]) == 2  # fmt: skip
    assert "rig name '../x'" in capsys.readouterr().err


def test_three_servers_archive_their_runs_into_one_folder(
    live_server_factory: Callable[..., LiveServer], tmp_path: Path
) -> None:
    # Three rigs (twins with different seeds) with `serve --archive` on one folder, at once.
    pd = pytest.importorskip("pandas")
    dd = pytest.importorskip("dask.dataframe")
    dest = tmp_path / "lab-archive"
    servers = {}
    for rig, seed in RIGS.items():
        args = ["--plant", "twin", "--archive", str(dest), "--rig-name", rig]
        servers[rig] = live_server_factory(*args, env={"PAM_SEED": str(seed)})
    clients = {rig: srv.client() for rig, srv in servers.items()}
    try:
        for c in clients.values():
            k0 = c.post("/api/start").json()["k"]
            assert wait_until(lambda c=c, k0=k0: c.get("/api/status").json()["k"] > k0 + 100)
        for c in clients.values():
            c.post("/api/stop")
        want = {}
        for rig, c in clients.items():
            assert wait_until(lambda c=c: c.get("/api/runs").json()["runs"][0]["ended"] is not None)
            run = c.get("/api/runs").json()["runs"][0]
            want[rig] = (run["ticks"], run["rmse_deg"])

        def archived() -> bool:
            return len(list((dest / "runs").glob("rig=*/date=*/*.parquet"))) == 3

        assert wait_until(archived, timeout_s=60)
    finally:
        for c in clients.values():
            c.close()
    _, rows = query(dest, "SELECT rig, count(*), avg(rmse_deg), sum(ticks) FROM runs GROUP BY rig")
    got = {r[0]: r[1:] for r in rows}
    assert set(got) == set(RIGS)
    for rig, (ticks, rmse) in want.items():
        assert got[rig][0] == 1 and got[rig][2] == ticks
        assert math.isclose(got[rig][1], rmse, rel_tol=1e-12)
    _, rows = query(dest, "SELECT rig, count(*) FROM samples GROUP BY rig")
    assert dict(rows) == {rig: want[rig][0] for rig in RIGS}
    runs = pd.read_parquet(dest / "runs")
    means = runs.groupby("rig", observed=True)["rmse_deg"].mean()
    assert {str(k): v for k, v in means.items()} == pytest.approx(
        {rig: w[1] for rig, w in want.items()}, rel=1e-12
    )
    counts = dd.read_parquet(str(dest / "samples")).groupby("rig", observed=True)["k"].count()
    assert {str(k): int(v) for k, v in counts.compute().items()} == {
        rig: w[0] for rig, w in want.items()
    }
