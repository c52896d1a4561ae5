"""The run database's schema (pam_control/runs/schema.py): generated SQL, versions, migrations.

A database is built exactly as the run store wrote it before the schema moved next to its reader
(the DDL and the INSERT frozen below as literal text), then opened with today's code: every run,
sample and event reads back identically and the file is at the current version. A file from a
newer version is refused, by name, and left untouched.
"""

from __future__ import annotations

import hashlib
import math
import re
import sqlite3
from pathlib import Path
from typing import Any

import pytest
from fastapi import HTTPException

from pam_control.cli import main
from pam_control.loop import TRACE_COLUMNS
from pam_control.runs import schema as runschema
from pam_control.runs.chunks import VALUE_COLUMNS
from pam_control.runs.data import (
    connect_ro,
    get_run,
    iter_sample_chunks,
    list_runs,
    read_samples,
    run_events,
)
from pam_control.runs.schema import (
    CHUNK_SELECT_SQL,
    INSERT_CHUNK_SQL,
    SCHEMA_VERSION,
    Migration,
    SchemaError,
    SchemaVersionError,
    check_readable,
    check_writable,
    ensure_schema,
    read_schema_version,
    samples_table_sql,
)
from server.api.routers.runs import _open
from server.runs.context import RunsContext
from server.runs.storage import RunStore

# The run store's DDL and sample INSERT as written until the schema moved to pam_control
# (server/runs/storage.py, schema version 1), frozen here on purpose: never generate these.
V1_DDL = """
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS runs (
    id                INTEGER PRIMARY KEY AUTOINCREMENT,
    kind              TEXT NOT NULL DEFAULT 'control',   -- 'control' | 'identify'
    started_at        TEXT NOT NULL,                     -- ISO 8601, UTC
    started_unix      REAL NOT NULL,                     -- s since the epoch (retention by age)
    stopped_at        TEXT,
    updated_at        TEXT,                              -- last commit of this run's data
    ended             TEXT,                              -- NULL while recording; see ENDINGS
    incomplete        INTEGER NOT NULL DEFAULT 0,
    incomplete_reason TEXT,
    plant             TEXT,
    controller_type   TEXT,
    mode              TEXT,
    gains             TEXT,                              -- JSON {k_sw, alpha, phi, ...}
    reference         TEXT,                              -- JSON, the contract's form
    Ts                REAL NOT NULL DEFAULT 0.005,
    k_first           INTEGER,
    k_last            INTEGER,
    ticks             INTEGER NOT NULL DEFAULT 0,
    samples_dropped   INTEGER NOT NULL DEFAULT 0,
    sum_n             INTEGER NOT NULL DEFAULT 0,        -- finite e samples
    sum_e2            REAL NOT NULL DEFAULT 0.0,         -- sum of e^2 (deg^2)
    max_abs_e_deg     REAL,
    settings          TEXT,                              -- JSON: everything in force at start
    summary           TEXT                               -- JSON: results (e.g. an ARX fit)
);
CREATE TABLE IF NOT EXISTS events (
    seq     INTEGER PRIMARY KEY,
    run_id  INTEGER NOT NULL REFERENCES runs(id) ON DELETE CASCADE,
    k       INTEGER,
    kind    TEXT NOT NULL,
    payload TEXT
);
CREATE INDEX IF NOT EXISTS events_by_run ON events(run_id, seq);
CREATE TABLE IF NOT EXISTS samples (
    run_id  INTEGER NOT NULL,
    k       INTEGER NOT NULL,
    -- Untyped on purpose: with REAL affinity SQLite stores integral floats as integers and
    -- -0.0 comes back as 0.0; untyped columns keep every IEEE double bit for bit.
    -- (NaN is stored as NULL, as SQLite always does, and read back as NaN.)
    t, ref, theta, e, s, p_hat, u_raw, u, u1, u2, load_kg, p_true,
    PRIMARY KEY (run_id, k)
) WITHOUT ROWID;
"""
V1_INSERT_SAMPLE = (
    "INSERT OR REPLACE INTO samples (run_id,k,t,ref,theta,e,s,p_hat,u_raw,u,u1,u2,load_kg,p_true)"
    " VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?)"
)

NAN = math.nan
INF = math.inf


def _rows(n: int = 40) -> list[tuple[Any, ...]]:
    """Samples in trace order with the awkward values: NaN (NULL), -0.0, integral floats, inf."""
    out = []
    for k in range(100, 100 + n):
        t = k * 0.005
        out.append(
            (
                k,
                t,
                20.0 * math.sin(t),
                -0.0 if k == 101 else 3.0,  # integral float, -0.0
                0.1 / (k - 99),
                NAN if k % 7 == 0 else 1.5e-300,
                NAN if k % 7 == 0 else -2.25,
                INF if k == 120 else 4.75,
                2.0,
                2.5 + k * 1e-3,
                2.5 - k * 1e-3,
                5.0,
                NAN,  # p_true on a real rig
            )
        )
    return out


def make_v1_db(path: Path) -> None:
    """A run database written exactly as schema version 1's run store wrote it."""
    con = sqlite3.connect(str(path), isolation_level=None)
    con.execute("PRAGMA auto_vacuum=INCREMENTAL")
    con.execute("PRAGMA journal_mode=WAL")
    con.executescript(V1_DDL)
    con.execute("INSERT OR IGNORE INTO meta (key, value) VALUES ('schema_version', ?)", ("1",))
    con.execute("BEGIN")
    for rid, (ended, kind) in enumerate([("stopped", "control"), ("estop", "identify")], 1):
        con.execute(
            "INSERT INTO runs (kind, started_at, started_unix, updated_at, plant,"
            " controller_type, mode, gains, reference, Ts, settings)"
            " VALUES (?,?,?,?,?,?,?,?,?,?,?)",
            (
                kind,
                f"2026-05-0{rid}T07:35:25.123Z",
                1.7e9 + rid,
                f"2026-05-0{rid}T07:36:25.123Z",
                "twin",
                "asmc",
                "safe",
                '{"k_sw":0.3,"alpha":1.0}',
                '{"kind":"pure_sine","amplitude_deg":20.0}',
                0.005,
                '{"plant":"twin","controller":{"type":"asmc","u_max":4.0},"Ts":0.005}',
            ),
        )
        rows = _rows(40 if rid == 1 else 9)
        con.executemany(V1_INSERT_SAMPLE, [(rid, r[0], *map(float, r[1:])) for r in rows])
        for k, ev_kind, payload in [
            (100, "run", '{"action":"start","starts_run":true}'),
            (110, "controller", '{"controller":{"type":"asmc","u_max":3.5}}'),
            (None, "alarm", '{"source":"recording","message":"x"}'),
            (139, "run", '{"action":"stop","ends_run":true}'),
        ]:
            con.execute(
                "INSERT INTO events (run_id, k, kind, payload) VALUES (?,?,?,?)",
                (rid, k, ev_kind, payload),
            )
        con.execute(
            "UPDATE runs SET ended=?, stopped_at=?, ticks=?, k_first=?, k_last=?, sum_n=?,"
            " sum_e2=?, max_abs_e_deg=?, summary=? WHERE id=?",
            (
                ended,
                "2026-05-09T07:36:25.123Z",
                len(rows),
                rows[0][0],
                rows[-1][0],
                len(rows),
                1.25,
                0.1,
                '{"fit":{"a":[-1.9,0.9]}}' if kind == "identify" else None,
                rid,
            ),
        )
    con.execute("COMMIT")
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.close()


def _key(v: Any) -> Any:
    """A value compared bit for bit (-0.0 is not 0.0; the type counts: 3.0 is not 3)."""
    return (type(v).__name__, v.hex() if isinstance(v, float) else v)


def _skey(v: Any) -> Any:
    """:func:`_key` of a sample value: NULL is NaN (versions 1 and 2 stored NaN as NULL)."""
    return _key(math.nan if v is None else v)


def _sample_rows(con: sqlite3.Connection) -> list[tuple[Any, ...]]:
    """Every sample, ``(run_id, k, t, ...)`` by run and k: version 3's chunks, or the table."""
    kind = con.execute("SELECT type FROM sqlite_master WHERE name='samples'").fetchone()
    if kind == ("table",):
        return con.execute("SELECT * FROM samples ORDER BY run_id, k").fetchall()
    out: list[tuple[Any, ...]] = []
    for (rid,) in con.execute("SELECT DISTINCT run_id FROM sample_chunks ORDER BY run_id"):
        for k0, v in iter_sample_chunks(con, rid):
            out += [(rid, k, *row) for k, row in enumerate(v.tolist(), k0)]
    return out


def _dump(path: Path) -> dict[str, list[tuple[Any, ...]]]:
    """Every row of the run tables, every value as :func:`_key`."""
    con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    try:
        out = {
            table: [
                tuple(map(_key, r))
                for r in con.execute(f"SELECT * FROM {table} ORDER BY {order}").fetchall()
            ]
            for table, order in (("runs", "id"), ("events", "seq"))
        }
        out["samples"] = [tuple(map(_skey, r)) for r in _sample_rows(con)]
        return out
    finally:
        con.close()


def _table_shapes(con: sqlite3.Connection) -> dict[str, Any]:
    """Columns (name, type, not null, default, pk) of every table, and the indexes."""
    names = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
    shapes: dict[str, Any] = {
        n: con.execute(f"PRAGMA table_info({n})").fetchall() for n in sorted(names)
    }
    shapes["indexes"] = sorted(
        con.execute("SELECT name, tbl_name FROM sqlite_master WHERE type='index'").fetchall()
    )
    shapes["fks"] = con.execute("PRAGMA foreign_key_list(events)").fetchall()
    shapes["without_rowid"] = con.execute(
        "SELECT sql LIKE '%WITHOUT ROWID' FROM sqlite_master WHERE name='samples'"
    ).fetchone()
    return shapes


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _set_version(path: Path, version: int) -> None:
    con = sqlite3.connect(str(path), isolation_level=None)
    con.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(version),))
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.close()


# ------------------------------------------------------------------ the generated SQL
def test_the_samples_table_and_its_sql_have_exactly_the_trace_columns(tmp_path: Path) -> None:
    con = sqlite3.connect(":memory:", isolation_level=None)
    ensure_schema(con, ":memory:")
    # version 3: the view of (run_id, k), the chunks of the value columns
    assert [r[1] for r in con.execute("PRAGMA table_info(samples)")] == ["run_id", "k"]
    assert ("k", *VALUE_COLUMNS) == TRACE_COLUMNS
    assert "sample_chunks (run_id, k0, n, data)" in INSERT_CHUNK_SQL
    assert CHUNK_SELECT_SQL.startswith("SELECT k0, n, data FROM sample_chunks WHERE run_id=?")
    # version 2's table, which version 3 packs, had one column per trace column
    con.execute(samples_table_sql().replace("samples", "samples_v2"))
    cols = [r[1] for r in con.execute("PRAGMA table_info(samples_v2)")]
    assert cols == ["run_id", *TRACE_COLUMNS]
    # Today's list is the one version 1 froze: changing it needs a migration.
    frozen = re.search(r"\n    (t, .*),\n    PRIMARY KEY", V1_DDL)
    assert frozen is not None and ("k", *frozen[1].split(", ")) == TRACE_COLUMNS


def test_the_generated_schema_is_version_1s_migrated(tmp_path: Path) -> None:
    # A new database and a version-1 file taken through MIGRATIONS have the same tables.
    old = sqlite3.connect(":memory:", isolation_level=None)
    old.executescript(V1_DDL)
    old.execute("INSERT INTO meta (key, value) VALUES ('schema_version', '1')")
    assert ensure_schema(old, ":memory:").version == SCHEMA_VERSION == 3
    new = sqlite3.connect(":memory:", isolation_level=None)
    ensure_schema(new, ":memory:")
    assert _table_shapes(new) == _table_shapes(old)


def test_a_new_database_is_created_at_the_current_version(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    with RunStore(db):
        pass
    con = connect_ro(db)
    assert read_schema_version(con) == SCHEMA_VERSION
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert con.execute("PRAGMA auto_vacuum").fetchone()[0] == 2  # incremental
    con.close()


# ------------------------------------------------------------------ version 1 -> today
def test_a_version_1_database_reads_back_identically_and_is_current(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    make_v1_db(db)
    before = _dump(db)
    assert len(before["samples"]) == 49 and len(before["events"]) == 8
    with RunStore(db) as store:  # the writer's open: migrates to version 3, then records on
        assert store.interrupted_on_open == []
        assert store.begin_run({"plant": "twin"}).result(5) == 3
        assert store.set_meta(1, {"label": "old run"}).result(5)["label"] == "old run"
        store.end_run()
    after = _dump(db)
    assert after["samples"] == before["samples"]
    assert after["events"] == before["events"]
    # Every version-1 column as it was; the two new ones NULL but for the label just set.
    assert [r[:-2] for r in after["runs"][:2]] == before["runs"]
    assert [tuple(v for _t, v in r[-2:]) for r in after["runs"][:2]] == [
        ("old run", None),
        (None, None),
    ]
    assert [p.name for p in tmp_path.glob("*.bak*")] == ["runs.db.v1.bak"]
    assert _dump(tmp_path / "runs.db.v1.bak") == before
    con = connect_ro(db)
    try:
        assert read_schema_version(con) == SCHEMA_VERSION
        # And through the reader the CLI and /api/runs use.
        runs = {r["id"]: r for r in list_runs(con)}
        assert [runs[1]["ended"], runs[2]["ended"], runs[2]["kind"]] == [
            "stopped",
            "estop",
            "identify",
        ]
        assert get_run(con, 2)["summary"] == {"fit": {"a": [-1.9, 0.9]}}
        assert get_run(con, 1)["settings"]["controller"]["u_max"] == 4.0
        assert (runs[1]["label"], runs[1]["notes"], runs[2]["label"]) == ("old run", None, None)
        evs = run_events(con, 1)
        assert [(e["k"], e["kind"]) for e in evs] == [
            (100, "run"),
            (110, "controller"),
            (None, "alarm"),
            (139, "run"),
        ]
        assert evs[1]["controller"] == {"type": "asmc", "u_max": 3.5}
        data = read_samples(con, 1, limit=1000)
        expected = _rows(40)
        for j, c in enumerate(TRACE_COLUMNS):
            want = [
                None if (isinstance(r[j], float) and not math.isfinite(r[j])) else r[j]
                for r in expected
            ]
            assert list(map(_key, data[c])) == list(map(_key, want)), c
    finally:
        con.close()


def test_the_cli_lists_a_version_1_database_once_the_server_migrated_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db = tmp_path / "runs.db"
    make_v1_db(db)
    digest = _sha(db)
    # A reader cannot migrate: one line saying what to do, the file untouched.
    assert main(["runs", "list", "--db", str(db)]) == 1
    assert f"version 1; this pam-control supports version {SCHEMA_VERSION}: start the server" in (
        capsys.readouterr().err
    )
    assert _sha(db) == digest
    RunStore(db).open().close()  # what `pam-control serve` does when it opens the file
    assert main(["runs", "list", "--db", str(db)]) == 0
    out = capsys.readouterr().out
    assert f"{db}: 2 runs" in out and "estop" in out and "stopped" in out


def test_the_v1_to_v2_migration_keeps_every_run_and_is_idempotent(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    make_v1_db(db)
    before = _dump(db)
    con = sqlite3.connect(str(db), isolation_level=None)
    opened = ensure_schema(con, db)
    assert (opened.found, opened.version) == (1, 3)
    cols = [r[1] for r in con.execute("PRAGMA table_info(runs)")]
    assert cols[-2:] == ["label", "notes"]
    assert con.execute("SELECT id, label, notes FROM runs").fetchall() == [
        (1, None, None),
        (2, None, None),
    ]
    # The step itself tolerates a half-migrated file (a column already there).
    con.execute("BEGIN")
    runschema.MIGRATIONS[0].apply(con)
    con.execute("ROLLBACK")
    assert ensure_schema(con, db) == runschema.SchemaOpen(3, 3, None)
    con.close()
    after = _dump(db)
    assert after["samples"] == before["samples"] and after["events"] == before["events"]
    assert [r[:-2] for r in after["runs"]] == before["runs"]


# ------------------------------------------------------------------ a newer version
def test_a_newer_database_is_refused_by_name_and_left_untouched(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db = tmp_path / "runs.db"
    make_v1_db(db)
    _set_version(db, SCHEMA_VERSION + 1)
    digest = _sha(db)
    message = (
        rf"run database {re.escape(str(db))} has schema version {SCHEMA_VERSION + 1}; "
        rf"this pam-control supports version {SCHEMA_VERSION}: it was written by a newer"
    )
    with pytest.raises(SchemaVersionError, match=message) as info:
        RunStore(db).open()
    assert (info.value.found, info.value.supported) == (SCHEMA_VERSION + 1, SCHEMA_VERSION)
    with pytest.raises(SchemaVersionError, match=message):
        check_writable(db)
    with pytest.raises(SchemaVersionError, match=message):
        connect_ro(db)
    with pytest.raises(HTTPException) as http:  # /api/runs on the web side
        _open(RunsContext(db))
    assert http.value.status_code == 503
    assert f"schema version {SCHEMA_VERSION + 1}" in str(http.value.detail)
    # The command lines: one line each, no traceback.
    assert main(["runs", "list", "--db", str(db)]) == 1
    assert main(["serve", "--db", str(db), "--port", "1"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and "Traceback" not in err
    assert "pam-control serve: error: run database" in err
    assert db.exists() and _sha(db) == digest
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(("-wal", "-shm"))) == [
        "runs.db"
    ]


def test_a_database_that_is_not_a_run_database_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "other.db"
    con = sqlite3.connect(str(db))
    con.execute("CREATE TABLE t (x)")
    con.commit()
    con.close()
    with pytest.raises(SchemaError, match=r"other\.db is not a run database"):
        RunStore(db).open()
    (tmp_path / "junk.db").write_bytes(b"not sqlite at all, not at all" * 10)
    with pytest.raises(SchemaError, match="not a usable run database"):
        check_writable(tmp_path / "junk.db")


# ------------------------------------------------------------------ the migration machinery
def _add_note(con: sqlite3.Connection) -> None:
    con.execute("ALTER TABLE runs ADD COLUMN note TEXT")
    con.execute("UPDATE runs SET note = 'migrated ' || id")


def test_an_older_database_is_migrated_in_place_after_a_backup(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    make_v1_db(db)
    before = _dump(db)
    v2 = (Migration(1, "runs.note", _add_note),)
    con = sqlite3.connect(str(db), isolation_level=None)
    opened = ensure_schema(con, db, migrations=v2)
    assert (opened.found, opened.version) == (1, 2)
    assert opened.backup == tmp_path / "runs.db.v1.bak"
    assert read_schema_version(con) == 2
    assert con.execute("SELECT id, note FROM runs").fetchall() == [
        (1, "migrated 1"),
        (2, "migrated 2"),
    ]
    con.close()
    after = _dump(db)
    assert after["samples"] == before["samples"] and after["events"] == before["events"]
    assert [r[:-1] for r in after["runs"]] == before["runs"]
    assert _dump(opened.backup) == before  # the backup is the file as it was
    bak = sqlite3.connect(str(opened.backup))
    assert read_schema_version(bak) == 1
    bak.close()
    # Opening it again at version 2 migrates nothing; a second migration never overwrites a backup.
    con = sqlite3.connect(str(db), isolation_level=None)
    assert ensure_schema(con, db, migrations=v2) == runschema.SchemaOpen(2, 2, None)
    con.close()
    make_v1_db(tmp_path / "b.db")
    (tmp_path / "b.db.v1.bak").write_text("an earlier backup")
    con = sqlite3.connect(str(tmp_path / "b.db"), isolation_level=None)
    assert ensure_schema(con, tmp_path / "b.db", migrations=v2).backup == tmp_path / "b.db.v1.bak.1"
    con.close()
    assert (tmp_path / "b.db.v1.bak").read_text() == "an earlier backup"


def test_a_failed_migration_rolls_every_step_back(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    make_v1_db(db)
    before = _dump(db)

    def broken(con: sqlite3.Connection) -> None:
        con.execute("DELETE FROM samples")
        raise RuntimeError("disk on fire")

    steps = (Migration(1, "runs.note", _add_note), Migration(2, "the broken one", broken))
    con = sqlite3.connect(str(db), isolation_level=None)
    with pytest.raises(
        SchemaError,
        match=(
            r"migration from version 2 \(the broken one\) failed: disk on fire; the file is "
            r"unchanged \(a copy is at .*runs\.db\.v1\.bak\)"
        ),
    ):
        ensure_schema(con, db, migrations=steps)
    assert read_schema_version(con) == 1
    assert "note" not in [r[1] for r in con.execute("PRAGMA table_info(runs)")]
    con.close()
    assert _dump(db) == before


def test_migrations_must_be_numbered_from_version_1() -> None:
    con = sqlite3.connect(":memory:", isolation_level=None)
    with pytest.raises(ValueError, match=r"migrations\[0\] must start at version 1 \(got 2\)"):
        ensure_schema(con, ":memory:", migrations=(Migration(2, "x", _add_note),))


def test_a_reader_refuses_an_older_version_it_cannot_migrate(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = tmp_path / "runs.db"
    make_v1_db(db)
    monkeypatch.setattr(runschema, "SCHEMA_VERSION", 2)
    con = sqlite3.connect(str(db))
    with pytest.raises(
        SchemaVersionError, match="version 1; this pam-control supports version 2: start the server"
    ):
        check_readable(con, db)
    con.close()


# ------------------------------------------------------------------ the docs follow the one list
DOCS = ["README.md", "docs/runs.md", "docs/server.md", "docs/dashboard.md"]
_NAME = re.compile(r"[a-z_][a-z_0-9]*")


@pytest.mark.parametrize("doc", DOCS)
def test_the_docs_list_the_trace_columns_in_order(doc: str) -> None:
    # Every place a doc writes the columns out (from "t, ref, theta" on) names them all, in
    # order; a list ends at the first name that is not a trace column (e.g. sent_at).
    text = (Path(__file__).resolve().parents[2] / doc).read_text()
    starts = [m.start() for m in re.finditer(r"\bt[\"',\s`]+ref[\"',\s`]+theta\b", text)]
    assert starts, f"{doc} no longer lists the trace columns: drop it from DOCS"
    for at in starts:
        names: list[str] = []
        pos = at
        while (m := _NAME.search(text, pos)) and re.fullmatch(r"[\"',\s`]*", text[pos : m.start()]):
            if m[0] not in TRACE_COLUMNS:
                break
            names.append(m[0])
            pos = m.end()
        if len(names) < 8:  # a choice of columns (a default, an example): in order
            assert names == [c for c in TRACE_COLUMNS if c in names], f"{doc}: {names}"
        else:  # the list: all of it
            assert names == list(TRACE_COLUMNS[1:]), f"{doc}: {names}"
