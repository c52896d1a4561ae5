"""The lab archive on an object store: S3 through fsspec/s3fs, on moto's S3 server on loopback.

moto's server (``ThreadedMotoServer`` on 127.0.0.1) is a real S3 endpoint here: the archive is
written with PUTs and read with LISTs and ranged GETs over HTTP, as from a lab's MinIO or AWS.
Three rigs' databases are archived into ``s3://BUCKET/lab`` at once; ``runs query`` (DuckDB,
reading through the fsspec file system) counts the runs and each rig's mean RMSE as the databases
do, and pandas and Dask read the same numbers. A run archived twice counts once; a samples
object whose run row never came (the writer stopped between the two PUTs) is no run; a real
``serve --archive s3://...`` archives a run as it ends, and keeps running and recording while
the store does not answer, archiving every run once it does.
"""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import ROOT, SERVE_MAIN, LiveServer, free_port, wait_until
from test_archive import RIGS, _expected, _record

from pam_control.cli import main
from pam_control.runs.archive import archive_runs, open_archive, query
from pam_control.runs.data import connect_ro, read_columns

pytest.importorskip("duckdb")
pytest.importorskip("pyarrow")
pytest.importorskip("s3fs")
moto_server = pytest.importorskip("moto.server")

#: moto takes any credentials; one attempt per request, so an unreachable endpoint fails fast.
CREDS = {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test"}
NO_RETRY = {"retries": {"max_attempts": 1}}


class Moto:
    """moto's S3 server on 127.0.0.1 (``port``: 0 picks a free one)."""

    def __init__(self, port: int = 0) -> None:
        logging.getLogger("werkzeug").setLevel(logging.ERROR)  # a line per request otherwise
        self.server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port)
        self.server.start()
        host, self.port = self.server.get_host_and_port()
        assert host == "127.0.0.1"
        self.url = f"http://127.0.0.1:{self.port}"

    def options(self) -> dict[str, Any]:
        """s3fs's options for this endpoint (what ``--archive-option`` gives)."""
        return {
            "endpoint_url": self.url,
            "key": CREDS["AWS_ACCESS_KEY_ID"],
            "secret": CREDS["AWS_SECRET_ACCESS_KEY"],
            "client_kwargs": {"region_name": "eu-west-1"},
            "config_kwargs": NO_RETRY,
        }

    def flags(self) -> list[str]:
        """The same options as ``--archive-option KEY=VALUE`` flags (JSON values)."""
        import json

        out = []
        for k, v in self.options().items():
            out += ["--archive-option", f"{k}={v if isinstance(v, str) else json.dumps(v)}"]
        return out

    def env(self) -> dict[str, str]:
        """The environment a server is given: what botocore reads (AWS_ENDPOINT_URL...)."""
        return {**CREDS, "AWS_ENDPOINT_URL": self.url, "AWS_DEFAULT_REGION": "eu-west-1"}

    def bucket(self, name: str) -> str:
        """Create bucket ``name``; returns ``s3://name/lab``."""
        fs, _ = open_archive(f"s3://{name}/lab", self.options())
        fs.mkdir(name)
        return f"s3://{name}/lab"

    def fs(self) -> Any:
        """An s3fs file system on this endpoint (its listings fresh)."""
        fs, _ = open_archive("s3://x/y", self.options())
        fs.invalidate_cache()
        return fs

    def stop(self) -> None:
        self.server.stop()


@pytest.fixture(scope="module")
def moto() -> Iterator[Moto]:
    srv = Moto()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def lab(moto: Moto, tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict[str, Path]]:
    """Three rigs' databases archived into one bucket at once (then rig-b's again)."""
    root = tmp_path_factory.mktemp("s3lab")
    dbs = {rig: root / f"{rig}.db" for rig in RIGS}
    for rig, seed in RIGS.items():
        _record(dbs[rig], seed)
    dest = moto.bucket("lab-a")
    errors: list[BaseException] = []

    def work(rig: str) -> None:
        try:
            archive_runs(dbs[rig], dest, rig, options=moto.options())
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(rig,)) for rig in RIGS]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors
    return dest, dbs


def _exit(argv: list[str]) -> int:
    """``pam-control ARGV``'s exit status (argparse's own refusals exit through SystemExit)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def _cli_query(
    capsys: pytest.CaptureFixture[str], dest: str, flags: list[str], sql: str
) -> list[list[str]]:
    assert main(["runs", "query", "--archive", dest, *flags, sql]) == 0, capsys.readouterr().err
    return [line.split("\t") for line in capsys.readouterr().out.splitlines()[1:]]


def test_duckdb_pandas_and_dask_read_the_databases_figures(
    lab: tuple[str, dict[str, Path]], moto: Moto, capsys: pytest.CaptureFixture[str]
) -> None:
    dest, dbs = lab
    want = _expected(dbs)
    # the paths: rig=/date= partitions, a samples, a row and a metadata object per run
    keys = moto.fs().find("lab-a/lab")
    for table, ext in (("samples", "parquet"), ("runs", "parquet"), ("meta", "json")):
        mine = [k for k in keys if k.startswith(f"lab-a/lab/{table}/")]
        assert len(mine) == 6
        assert all(k.split("/")[3].startswith("rig=") and k.endswith(ext) for k in mine)
        assert all(k.split("/")[4].startswith("date=") for k in mine)
    rows = _cli_query(
        capsys,
        dest,
        moto.flags(),
        "SELECT rig, count(*), avg(rmse_deg), sum(ticks) FROM runs GROUP BY rig ORDER BY rig",
    )
    assert [r[0] for r in rows] == sorted(RIGS)
    for rig, n, mean, ticks in rows:
        assert int(n) == want[rig][0] == 2
        assert math.isclose(float(mean), want[rig][1], rel_tol=1e-12)
        assert int(ticks) == 1200
    _, got = query(dest, "SELECT rig, count(*) FROM samples GROUP BY rig", moto.options())
    assert dict(got) == dict.fromkeys(RIGS, 1200)
    # a run's samples on the store are its samples in the database, bit for bit
    _, got = query(
        dest,
        "SELECT k, theta FROM samples WHERE rig = 'rig-c' AND run_id = 2 ORDER BY k",
        moto.options(),
    )
    con = connect_ro(dbs["rig-c"])
    k, v = read_columns(con, 2, ("theta",))
    con.close()
    assert [r[0] for r in got] == k.tolist()
    assert np.array_equal(np.array([r[1] for r in got]).view(np.uint64), v["theta"].view(np.uint64))

    pd = pytest.importorskip("pandas")
    dd = pytest.importorskip("dask.dataframe")
    runs = pd.read_parquet(f"{dest}/runs", storage_options=moto.options())
    by = runs.groupby("rig", observed=True)["rmse_deg"].agg(["count", "mean"])
    for rig in RIGS:
        assert by.loc[rig, "count"] == want[rig][0]
        assert math.isclose(by.loc[rig, "mean"], want[rig][1], rel_tol=1e-12)
    samples = dd.read_parquet(f"{dest}/samples", storage_options=moto.options())
    counts = samples.groupby("rig", observed=True)["k"].count().compute()
    assert {str(r): int(n) for r, n in counts.items()} == dict.fromkeys(RIGS, 1200)


def test_a_run_archived_twice_counts_once(
    lab: tuple[str, dict[str, Path]], moto: Moto, capsys: pytest.CaptureFixture[str]
) -> None:
    dest, dbs = lab
    before = sorted(moto.fs().find("lab-a/lab"))
    assert main(["runs", "archive", "--db", str(dbs["rig-b"]), "--to", dest,
                 "--rig-name", "rig-b", *moto.flags()]) == 0  # fmt: skip
    assert "2 runs archived to s3://lab-a/lab" in capsys.readouterr().out
    assert sorted(moto.fs().find("lab-a/lab")) == before  # replaced, nothing added
    _, rows = query(dest, "SELECT rig, count(*) FROM runs GROUP BY rig", moto.options())
    assert dict(rows) == dict.fromkeys(RIGS, 2)
    _, ((n,),) = query(dest, "SELECT count(*) FROM samples", moto.options())
    assert n == 3 * 2 * 600


def test_samples_without_their_run_row_are_no_run(
    moto: Moto, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = tmp_path / "runs.db"
    _record(db, 4, runs=2, ticks=300)
    dest = moto.bucket("lab-c")
    opts = moto.options()
    archive_runs(db, dest, "rig-y", [1], opts)
    # the writer stops between its PUTs: run 2's samples and metadata are there, its row is not
    fs, _ = open_archive(dest, opts)
    put = fs.put_file

    def stop_at_the_row(lpath: str, rpath: str, **kw: Any) -> Any:
        if "/runs/" in rpath:
            raise ConnectionError("the writer stopped here")
        return put(lpath, rpath, **kw)

    monkeypatch.setattr(fs, "put_file", stop_at_the_row)
    with pytest.raises(ConnectionError):
        archive_runs(db, dest, "rig-y", [2], opts)
    monkeypatch.undo()
    keys = moto.fs().find("lab-c/lab")
    assert sum("/samples/" in k for k in keys) == 2 and sum("/runs/" in k for k in keys) == 1
    _, rows = query(dest, "SELECT run_id, ticks FROM runs", opts)
    assert rows == [(1, 300)]
    _, rows = query(dest, "SELECT run_id, count(*) FROM samples GROUP BY run_id", opts)
    assert rows == [(1, 300)]  # run 2's samples are not read as a run's
    # archived again (the server's archiver does so at its next look): the run is whole, once
    archive_runs(db, dest, "rig-y", [2], opts)
    _, rows = query(dest, "SELECT run_id, count(*) FROM samples GROUP BY run_id ORDER BY 1", opts)
    assert rows == [(1, 300), (2, 300)]


def _run_once(c: Any) -> dict[str, Any]:
    """Start a run, let it record over 100 ticks, stop it; its row from ``/api/runs``."""
    k0 = c.post("/api/start").json()["k"]
    assert wait_until(lambda: c.get("/api/status").json()["k"] > k0 + 100)
    c.post("/api/stop")
    assert wait_until(lambda: c.get("/api/runs").json()["runs"][0]["ended"] is not None)
    run: dict[str, Any] = c.get("/api/runs").json()["runs"][0]
    return run


def test_serve_archives_a_run_on_s3_when_it_ends(
    moto: Moto, live_server_factory: Callable[..., LiveServer]
) -> None:
    dest = moto.bucket("lab-d")
    srv = live_server_factory(
        "--plant", "twin", "--archive", dest, "--rig-name", "rig-s3", env=moto.env()
    )
    opts = moto.options()
    with srv.client() as c:
        run = _run_once(c)

    def archived() -> bool:
        return bool(moto.fs().find("lab-d/lab/runs"))

    assert wait_until(archived, timeout_s=60), srv.log()
    _, rows = query(dest, "SELECT rig, run_id, ticks, rmse_deg FROM runs", opts)
    assert len(rows) == 1
    rig, run_id, ticks, rmse = rows[0]
    assert (rig, run_id, ticks) == ("rig-s3", run["id"], run["ticks"])
    assert math.isclose(rmse, run["rmse_deg"], rel_tol=1e-12)
    _, ((n,),) = query(dest, "SELECT count(*) FROM samples", opts)
    assert n == run["ticks"]


def test_bad_urls_and_unreachable_stores_name_the_flag(
    moto: Moto, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db = tmp_path / "runs.db"
    _record(db, 5, runs=1, ticks=50)
    closed = free_port()  # nothing listens there
    cases = [
        (["--to", "nope://lab"], "argument --to: nope://lab: Protocol not known: nope"),
        (["--to", "s3://"], "argument --to: s3://: no bucket or folder in the URL"),
        (["--to", "s3://lab-e/x", "--archive-option", "no-equals"], "argument --archive-option:"),
        (
            ["--to", "s3://lab-e/x", "--archive-option", f"endpoint_url=http://127.0.0.1:{closed}",
             "--archive-option", f"config_kwargs={NO_RETRY}".replace("'", '"'),
             "--archive-option", "key=test", "--archive-option", "secret=test"],
            "argument --to: cannot use the archive s3://lab-e/x: EndpointConnectionError: ",
        ),
        (["--to", "s3://no-such-bucket/x", *moto.flags()], "argument --to: cannot use the archive"),
    ]  # fmt: skip
    for flags, message in cases:
        assert _exit(["runs", "archive", "--db", str(db), *flags]) == 2, flags
        err = capsys.readouterr().err
        assert message in err, err
        assert "Traceback" not in err and len(err.strip().splitlines()) <= 3
    assert _exit(["runs", "query", "--archive", "nope://lab", "SELECT 1"]) == 2
    assert "argument --archive: nope://lab: Protocol not known" in capsys.readouterr().err
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PAM_ARCHIVE_OPTIONS", "[1, 2]")
        assert _exit(["runs", "query", "--archive", "s3://lab-e/x", "SELECT 1"]) == 2
    assert "PAM_ARCHIVE_OPTIONS: must be a JSON object" in capsys.readouterr().err
    flags = ["--archive-option", f"endpoint_url=http://127.0.0.1:{closed}"]
    flags += ["--archive-option", 'config_kwargs={"retries": {"max_attempts": 1}}']
    flags += ["--archive-option", "key=test", "--archive-option", "secret=test"]
    assert _exit(["runs", "query", "--archive", "s3://lab-e/x", *flags, "SELECT 1"]) == 2
    assert "argument --archive: cannot use the archive s3://lab-e/x: Endpoint" in (
        capsys.readouterr().err
    )
    # serve refuses a bad URL in one line, before it starts anything
    for flags, extra, message in (
        (["--archive", "nope://lab"], {}, "--archive: nope://lab: Protocol not known"),
        (["--archive", "s3://lab-e/x", "--archive-option", "x"], {}, "argument --archive-option:"),
        (
            ["--archive", "s3://lab-e/x"],
            {"PAM_ARCHIVE_OPTIONS": "{not json"},
            "PAM_ARCHIVE_OPTIONS: cannot be parsed",
        ),
    ):
        out = subprocess.run(
            [sys.executable, "-c", SERVE_MAIN, "serve", "--port", str(free_port()), *flags],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
            env={
                **moto.env(),
                **extra,
                "PATH": "/usr/bin:/bin",
                "PAM_DB": str(tmp_path / "s.db"),
            },
        )
        assert out.returncode == 2, out
        assert message in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_a_server_whose_store_does_not_answer_keeps_recording_and_archives_later(
    live_server_factory: Callable[..., LiveServer],
) -> None:
    port = free_port()  # the store comes up here later
    env = {
        **CREDS,
        "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}",
        "AWS_DEFAULT_REGION": "eu-west-1",
        "AWS_MAX_ATTEMPTS": "1",  # botocore's own setting: fail fast while nobody answers
    }
    srv = live_server_factory(
        "--plant", "twin", "--archive", "s3://lab-f/lab", "--rig-name", "rig-f", env=env
    )
    assert "WARNING: --archive s3://lab-f/lab: cannot reach it now" in srv.log()
    with srv.client() as c:
        runs = [_run_once(c), _run_once(c)]  # the loop runs and records meanwhile
        assert wait_until(lambda: "archive s3://lab-f/lab: EndpointConnectionError" in srv.log())
        k1 = c.get("/api/status").json()["k"]  # the loop goes on ticking
        assert wait_until(lambda: c.get("/api/status").json()["k"] > k1 + 50)
        arch = c.get("/api/status").json()["archive"]
        assert arch["dest"] == "s3://lab-f/lab" and arch["archived"] == 0
        assert arch["failing"] >= 1 and "EndpointConnectionError" in arch["last_error"]
        listed = {r["id"]: r for r in c.get("/api/runs").json()["runs"]}
    for run in runs:
        assert listed[run["id"]]["ticks"] == run["ticks"] > 100
        assert not listed[run["id"]]["incomplete"]
    store = Moto(port)
    try:
        store.bucket("lab-f")

        def archived() -> bool:
            return len(store.fs().find("lab-f/lab/runs")) == 2

        assert wait_until(archived, timeout_s=120), srv.log()
        _, rows = query(
            "s3://lab-f/lab", "SELECT run_id, ticks FROM runs ORDER BY run_id", store.options()
        )
        assert rows == [(r["id"], r["ticks"]) for r in runs]
        _, rows = query(
            "s3://lab-f/lab",
            "SELECT run_id, count(*) FROM samples GROUP BY run_id ORDER BY run_id",
            store.options(),
        )
        assert rows == [(r["id"], r["ticks"]) for r in runs]  # every tick recorded, archived
        assert wait_until(lambda: "archive s3://lab-f/lab: writable again" in srv.log())
        with srv.client() as c:
            arch = c.get("/api/status").json()["archive"]
        assert (arch["archived"], arch["failing"], arch["last_error"]) == (2, 0, None)
        assert arch["errors"] >= 1 and arch["next_look_s"] == 2.0
    finally:
        srv.stop()
        store.stop()


def test_memory_and_file_urls_take_the_same_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # fsspec's other file systems: memory:// (an object store in this process) and file://
    db = tmp_path / "runs.db"
    _record(db, 6, runs=2, ticks=100)
    folder = tmp_path / "by-url"
    for dest in ("memory://pam-test/lab", f"file://{folder}"):
        done = archive_runs(db, dest, "rig-m")
        assert [r["ticks"] for r in done] == [100, 100]
        archive_runs(db, dest, "rig-m")  # again: the same objects
        _, rows = query(dest, "SELECT rig, count(*), sum(ticks) FROM runs GROUP BY rig")
        assert rows == [("rig-m", 2, 200)]
        _, rows = query(dest, "SELECT count(*) FROM samples")
        assert rows == [(200,)]
    # file:// is the folder itself: the folder's readers see the same files
    _, rows = query(folder, "SELECT count(*) FROM runs")
    assert rows == [(2,)]
    assert not list(folder.rglob(".*tmp-*"))  # no temporary file left


def test_archive_options_parse_as_json_or_text() -> None:
    from pam_control.runs.archive import ArchiveError, is_url, parse_option

    assert parse_option("anon=true") == ("anon", True)
    assert parse_option('client_kwargs={"region_name": "eu-west-1"}') == (
        "client_kwargs",
        {"region_name": "eu-west-1"},
    )
    assert parse_option("endpoint_url=http://127.0.0.1:9000") == (
        "endpoint_url",
        "http://127.0.0.1:9000",
    )
    assert parse_option("secret=a=b") == ("secret", "a=b")  # the first '=' splits
    for bad in ("novalue", "=x", "a b=1"):
        with pytest.raises(ValueError, match="is not KEY=VALUE"):
            parse_option(bad)
    assert is_url("s3://b/p") and is_url("file:///x") and not is_url("/lab/runs")
    assert not is_url(Path("s3:/b"))  # a Path is a folder
    with pytest.raises(ArchiveError, match="no bucket"):
        open_archive("s3://")


def test_serve_warns_of_a_missing_bucket_and_starts(
    moto: Moto, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.cli.serve import _check_archive
    from server.settings import Settings

    opts = moto.options()
    _check_archive(Settings(archive="s3://no-such-bucket/lab", archive_options=opts))
    out = capsys.readouterr().out
    assert "WARNING: --archive s3://no-such-bucket/lab: cannot reach it now (bucket" in out
    assert "no-such-bucket does not exist" in out
    moto.bucket("lab-g")
    _check_archive(Settings(archive="s3://lab-g/lab", archive_options=opts))
    assert capsys.readouterr().out == ""  # a store that answers: nothing to say


def test_the_archiver_does_not_redo_the_archive_after_a_restart(moto: Moto, tmp_path: Path) -> None:
    from server.runs.archiver import Archiver

    db = tmp_path / "runs.db"
    _record(db, 7, runs=3, ticks=50)
    dest = moto.bucket("lab-h")
    opts = moto.options()
    arch = Archiver(db, dest, "rig-h", options=opts)
    assert arch.archive_new() == 3
    assert arch.archive_new() == 0  # nothing new
    before = {k: v["LastModified"] for k, v in moto.fs().find("lab-h", detail=True).items()}
    again = Archiver(db, dest, "rig-h", options=opts)  # a restart: found in the listing
    assert again.archive_new() == 0 and again.archived == {1, 2, 3}
    after = {k: v["LastModified"] for k, v in moto.fs().find("lab-h", detail=True).items()}
    assert after == before and len(after) == 9  # no object written again
    assert again.state()["archived"] == 3 and again.state()["failing"] == 0
