"""Run exports (``pam_control.runs.export``): every format read back by its own reader.

A run is written by the real run store (``server.runs.storage.RunStore``) with NaN in ``s``,
``p_hat`` (hold ticks) and ``p_true``; each export is read back by pandas / pyarrow,
``scipy.io.loadmat`` and the mcap reader, and every trace column must equal the database's
(NaN where the database has NULL), with the units and settings present. Then the same through
``pam-control runs export`` and ``GET /api/runs/{id}/export`` on a real server.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pandas as pd
import pytest
import scipy.io
from mcap.reader import make_reader

from pam_control.cli import main
from pam_control.controllers import TABLE2_GAINS, SlidingModeController
from pam_control.loop import TRACE_COLUMNS, hold_tick, tick
from pam_control.plants.arx import ArxPlant
from pam_control.references import Reference
from pam_control.runs import data as rundata
from pam_control.runs.export import (
    FORMATS,
    MCAP_EVENTS_TOPIC,
    MCAP_SAMPLES_TOPIC,
    TRACE_UNITS,
    export_run,
)
from pam_control.runs.schema import SCHEMA_VERSION
from server.runs.storage import RunStore


@pytest.fixture
def recorded(tmp_path: Path) -> tuple[Path, int]:
    """A run of 300 ticks: 250 under the law, then 50 hold ticks (s, p_hat NaN), a load step."""
    db = tmp_path / "runs.db"
    plant = ArxPlant(seed=1, noise_std_deg=0.05)
    ctrl = SlidingModeController(TABLE2_GAINS["asmc"])
    ref = Reference("pure_sine", 20.0, 0.5)
    samples = [tick(k, plant, ctrl, ref) for k in range(100, 350)]
    samples += [hold_tick(k, plant, ref, 0, 0.3) for k in range(350, 400)]
    samples = [s._replace(p_true=math.nan) if s.k % 7 == 0 else s for s in samples]
    meta = {
        "plant": "arx",
        "controller": ctrl.config.to_dict(),
        "reference": ref.to_dict(),
        "model": {"a": [-1.9567, 0.9576], "b": [0.0126, 0.0124], "source": "paper"},
        "load_kg": 0.0,
    }
    with RunStore(db) as store:
        rid = store.begin_run(meta).result(5)
        store.on_event({"kind": "run", "k": 100, "action": "start"})
        store.on_samples(samples[:150])
        store.on_event({"kind": "load", "k": 250, "mass_kg": 2.0, "previous_kg": 0.0})
        store.on_samples(samples[150:])
        store.end_run("stopped")
    return db, rid


def _db_columns(db: Path, rid: int) -> dict[str, np.ndarray]:
    tr = rundata.load_run_trace(str(db), rid)
    return {c: tr.columns[c] for c in TRACE_COLUMNS}


def _assert_columns_equal(got: dict[str, Any], want: dict[str, np.ndarray]) -> None:
    for c in TRACE_COLUMNS:
        g = np.asarray(got[c], dtype=np.float64).ravel()
        np.testing.assert_array_equal(g, want[c].astype(np.float64), err_msg=c)  # NaN == NaN


def _check_meta(meta: dict[str, Any], rid: int) -> None:
    assert meta["run_id"] == rid
    assert meta["plant"] == "arx"
    assert meta["controller"]["type"] == "asmc"
    assert meta["reference"]["kind"] == "pure_sine"
    assert meta["model"]["a"] == [-1.9567, 0.9576]
    assert meta["schema_version"] == SCHEMA_VERSION
    assert meta["started_at"]
    assert meta["Ts"] == 0.005
    assert meta["units"] == TRACE_UNITS


def test_units_cover_the_trace_columns() -> None:
    assert tuple(TRACE_UNITS) == TRACE_COLUMNS


def test_database_has_nan(recorded: tuple[Path, int]) -> None:
    db, rid = recorded
    cols = _db_columns(db, rid)
    assert np.isnan(cols["s"]).sum() == 50
    assert np.isnan(cols["p_true"]).any()


def read_parquet(path: Path, rid: int, want: dict[str, np.ndarray]) -> None:
    import pyarrow.parquet as pq

    df = pd.read_parquet(path)
    assert list(df.columns) == list(TRACE_COLUMNS)
    assert df["k"].dtype == np.int64
    _assert_columns_equal({c: df[c].to_numpy() for c in df.columns}, want)
    schema = pq.read_schema(path)
    _check_meta(json.loads(schema.metadata[b"pam_control.run"]), rid)
    assert schema.field("u").metadata[b"unit"] == b"V"
    events = json.loads(schema.metadata[b"pam_control.events"])
    assert [(e["kind"], e["k"]) for e in events] == [("run", 100), ("load", 250)]


def read_mat(path: Path, rid: int, want: dict[str, np.ndarray]) -> None:
    m = scipy.io.loadmat(path, squeeze_me=True, chars_as_strings=True)
    _assert_columns_equal({c: m[c] for c in TRACE_COLUMNS}, want)
    assert m["k"].dtype == np.int64
    assert str(m["units"]["theta"].item()) == "deg"
    meta = m["meta"]
    assert int(meta["run_id"].item()) == rid
    assert str(meta["plant"].item()) == "arx"
    assert int(meta["schema_version"].item()) == SCHEMA_VERSION
    assert json.loads(str(meta["controller"].item()))["type"] == "asmc"
    settings = json.loads(str(m["settings_json"]))
    assert settings["reference"]["kind"] == "pure_sine"
    assert [e["kind"] for e in json.loads(str(m["events_json"]))] == ["run", "load"]


def read_mcap(path: Path, rid: int, want: dict[str, np.ndarray]) -> None:
    rows: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    times: list[int] = []
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages():
            body = json.loads(message.data)
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            if channel.topic == MCAP_SAMPLES_TOPIC:
                rows.append(body)
                times.append(message.log_time)
                props = json.loads(schema.data)["properties"]
                assert "(deg)" in props["theta"]["description"]
            else:
                assert channel.topic == MCAP_EVENTS_TOPIC
                events.append(body)
        metas = {m.name: m.metadata for m in reader.iter_metadata()}
    got = {c: [math.nan if r[c] is None else r[c] for r in rows] for c in TRACE_COLUMNS}
    _assert_columns_equal(got, want)
    assert np.all(np.diff(times) == 5_000_000)  # Ts in ns
    assert [(e["kind"], e["k"]) for e in events] == [("run", 100), ("load", 250)]
    run = {k: json.loads(v) for k, v in metas["pam_control.run"].items()}
    _check_meta(run, rid)
    assert metas["pam_control.units"]["u"] == "V"


READERS: dict[str, Callable[[Path, int, dict[str, np.ndarray]], None]] = {
    "parquet": read_parquet,
    "mat": read_mat,
    "mcap": read_mcap,
}


@pytest.mark.parametrize("fmt", ["parquet", "mat", "mcap"])
def test_export_reads_back(recorded: tuple[Path, int], tmp_path: Path, fmt: str) -> None:
    db, rid = recorded
    out = tmp_path / f"run.{fmt}"
    res = export_run(db, rid, fmt, out)
    assert res.ticks == 300
    READERS[fmt](out, rid, _db_columns(db, rid))
    assert list(tmp_path.glob("*.part")) == []


def test_csv_export_is_the_trace_csv(recorded: tuple[Path, int], tmp_path: Path) -> None:
    db, rid = recorded
    out = tmp_path / "run.csv"
    export_run(db, rid, "csv", out)
    assert out.read_text() == "".join(rundata.iter_csv_chunks(db, rid))


def test_unknown_format(recorded: tuple[Path, int], tmp_path: Path) -> None:
    db, rid = recorded
    with pytest.raises(ValueError, match=r"format must be one of csv, parquet, mat, mcap"):
        export_run(db, rid, "xlsx", tmp_path / "x")


@pytest.mark.parametrize("fmt", ["parquet", "mat", "mcap"])
def test_cli_export(
    recorded: tuple[Path, int], tmp_path: Path, fmt: str, capsys: pytest.CaptureFixture[str]
) -> None:
    db, rid = recorded
    out = tmp_path / f"r.{fmt}"
    assert main(["runs", "export", str(rid), "--format", fmt, "-o", str(out), "--db", str(db)]) == 0
    assert capsys.readouterr().out.strip() == f"wrote run {rid}: 300 ticks to {out} ({fmt})"
    READERS[fmt](out, rid, _db_columns(db, rid))


def test_cli_export_format_from_suffix(recorded: tuple[Path, int], tmp_path: Path) -> None:
    db, rid = recorded
    out = tmp_path / "r.parquet"
    assert main(["runs", "export", str(rid), "-o", str(out), "--db", str(db)]) == 0
    read_parquet(out, rid, _db_columns(db, rid))


def test_cli_export_unknown_format(
    recorded: tuple[Path, int], capsys: pytest.CaptureFixture[str]
) -> None:
    db, rid = recorded
    with pytest.raises(SystemExit) as exc:
        main(["runs", "export", str(rid), "--db", str(db), "--format", "xlsx", "-o", "x"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "argument --format: invalid choice: 'xlsx'" in err


def test_cli_export_stdout_is_csv_only(
    recorded: tuple[Path, int], capsys: pytest.CaptureFixture[str]
) -> None:
    db, rid = recorded
    assert main(["runs", "export", str(rid), "--db", str(db), "--format", "mat", "-o", "-"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("pam-control runs: error: argument --out: '-' (stdout) is for csv only, not mat")


def test_rest_export(live_server_factory: Any, recorded: tuple[Path, int]) -> None:
    db, rid = recorded
    srv = live_server_factory("--plant", "arx", "--no-record", env={"PAM_DB": str(db)})
    want = _db_columns(db, rid)
    with httpx.Client(base_url=srv.base_url, timeout=60.0) as c:
        for fmt in FORMATS:
            r = c.get(f"/api/runs/{rid}/export", params={"format": fmt})
            assert r.status_code == 200, r.text
            disp = r.headers["content-disposition"]
            assert f'filename="run-{rid}.{fmt}"' in disp, disp
            path = db.parent / f"dl.{fmt}"
            path.write_bytes(r.content)
            if fmt == "csv":
                assert r.text == "".join(rundata.iter_csv_chunks(db, rid))
                df = pd.read_csv(io.StringIO(r.text))
                _assert_columns_equal({col: df[col].to_numpy() for col in df.columns}, want)
            else:
                READERS[fmt](path, rid, want)
        r = c.get(f"/api/runs/{rid}/export", params={"format": "xlsx"})
        assert r.status_code == 422
        assert "format" in r.json()["message"]
        assert "csv, parquet, mat, mcap" in r.json()["message"]
        assert c.get("/api/runs/999/export", params={"format": "mat"}).status_code == 404
