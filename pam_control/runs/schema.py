"""The run database's schema: its tables, its version, and the migrations between versions.

The live server writes the run database (``server/runs/storage.py``) and
:mod:`pam_control.runs.data` reads it; both take the SQL from here. A run's samples are
``sample_chunks`` rows since version 3: each holds the trace columns of up to
:data:`~pam_control.runs.chunks.CHUNK_TICKS` consecutive ticks, packed by
:mod:`pam_control.runs.chunks` (bit-exact, about a fifth of version 2's bytes). ``samples`` is a
view of ``(run_id, k)``, one row per stored tick, for SQL tools that count or list a run's ticks;
the values are read through :mod:`pam_control.runs.data`.

Every database records the version of its schema in ``meta.schema_version``. Opening one for
writing (:func:`ensure_schema`) reads it first:

- no tables yet: the schema of :data:`SCHEMA_VERSION` is created, in one transaction, with
  ``auto_vacuum=INCREMENTAL``;
- :data:`SCHEMA_VERSION`: the database opens as it is;
- older: the file is copied to a backup next to it, then :data:`MIGRATIONS` take it, step by step
  (version N to N + 1), to :data:`SCHEMA_VERSION` in one transaction, the version row updated in
  the same transaction; a failed step rolls every step back and leaves the file as it was;
- newer: :class:`SchemaVersionError` names the file, its version and the one supported; the file
  is neither changed nor deleted.

A read-only connection (:func:`check_readable`) refuses a version other than
:data:`SCHEMA_VERSION` with the same error (it cannot migrate). Version 1 is the schema the run
store wrote first; version 2 adds a run's ``label`` and ``notes``; version 3 packs the samples
(one row per tick in a ``samples`` table until then) into ``sample_chunks``.

Examples
--------
>>> import sqlite3
>>> con = sqlite3.connect(":memory:", isolation_level=None)
>>> ensure_schema(con, ":memory:").version
3
>>> read_schema_version(con) == SCHEMA_VERSION
True
"""

from __future__ import annotations

import os
import sqlite3
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..loop import TRACE_COLUMNS
from .chunks import CHUNK_TICKS, pack

__all__ = [
    "CHUNK_SELECT_SQL",
    "INSERT_CHUNK_SQL",
    "LABEL_MAX_CHARS",
    "MIGRATIONS",
    "NOTES_MAX_CHARS",
    "SAMPLE_VALUE_COLUMNS",
    "SCHEMA_SQL",
    "SCHEMA_STATEMENTS",
    "SCHEMA_VERSION",
    "Migration",
    "SchemaError",
    "SchemaOpen",
    "SchemaVersionError",
    "check_readable",
    "check_writable",
    "ensure_schema",
    "read_schema_version",
    "samples_table_sql",
]

#: The trace columns stored as values of a ``samples`` row; ``k`` is part of the key.
SAMPLE_VALUE_COLUMNS: tuple[str, ...] = tuple(c for c in TRACE_COLUMNS if c != "k")


def samples_table_sql(columns: Sequence[str] = SAMPLE_VALUE_COLUMNS) -> str:
    """Version 2's ``CREATE TABLE samples``: ``run_id``, ``k``, an untyped column per trace column.

    Version 3 packs these rows into ``sample_chunks`` (:func:`_v2_to_v3`); this is the table it
    reads them from.

    Parameters
    ----------
    columns : sequence of str
        The value columns, in order (default: the trace columns after ``k``).

    Returns
    -------
    str
        One SQL statement, without the trailing semicolon.
    """
    # Untyped on purpose: with REAL affinity SQLite stores integral floats as integers and -0.0
    # comes back as 0.0; untyped columns keep every IEEE double bit for bit. (NaN is stored as
    # NULL, as SQLite always does, and read back as NaN.)
    return (
        "CREATE TABLE IF NOT EXISTS samples (\n"
        "    run_id  INTEGER NOT NULL,\n"
        "    k       INTEGER NOT NULL,\n"
        f"    {', '.join(columns)},\n"
        "    PRIMARY KEY (run_id, k)\n"
        ") WITHOUT ROWID"
    )


# Version 3's sample tables: the chunks and the view's offsets.
_CHUNK_STATEMENTS: tuple[str, ...] = (
    # v3: n ticks with consecutive k from k0; data is chunks.py's (a packed chunk or a raw
    # piece). A rowid table: its rows are a few KB, too large to be the key of a WITHOUT ROWID one.
    """CREATE TABLE IF NOT EXISTS sample_chunks (
    id      INTEGER PRIMARY KEY,
    run_id  INTEGER NOT NULL,
    k0      INTEGER NOT NULL,
    n       INTEGER NOT NULL,
    data    BLOB NOT NULL
)""",
    "CREATE UNIQUE INDEX IF NOT EXISTS sample_chunks_by_run ON sample_chunks(run_id, k0)",
    # 0 .. CHUNK_TICKS - 1: the view's tick offsets inside a chunk
    "CREATE TABLE IF NOT EXISTS sample_offsets (i INTEGER PRIMARY KEY)",
    "WITH RECURSIVE x(i) AS (SELECT 0 UNION ALL SELECT i + 1 FROM x WHERE i + 1 < "
    f"{CHUNK_TICKS}) INSERT OR IGNORE INTO sample_offsets (i) SELECT i FROM x",
)
# one row per stored tick, (run_id, k): what SQL tools count and list (values: data.py)
_SAMPLES_VIEW = (
    "CREATE VIEW IF NOT EXISTS samples AS SELECT c.run_id AS run_id, c.k0 + o.i AS k"
    " FROM sample_chunks AS c JOIN sample_offsets AS o ON o.i < c.n"
)

#: The schema of :data:`SCHEMA_VERSION`, one statement each (``IF NOT EXISTS``: idempotent).
SCHEMA_STATEMENTS: tuple[str, ...] = (
    """CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
)""",
    """CREATE TABLE IF NOT EXISTS runs (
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
    summary           TEXT,                              -- JSON: results (e.g. an ARX fit)
    label             TEXT,                              -- v2: a short name (LABEL_MAX_CHARS)
    notes             TEXT                               -- v2: free text (NOTES_MAX_CHARS)
)""",
    """CREATE TABLE IF NOT EXISTS events (
    seq     INTEGER PRIMARY KEY,
    run_id  INTEGER NOT NULL REFERENCES runs(id) ON DELETE CASCADE,
    k       INTEGER,
    kind    TEXT NOT NULL,
    payload TEXT
)""",
    "CREATE INDEX IF NOT EXISTS events_by_run ON events(run_id, seq)",
    *_CHUNK_STATEMENTS,
    _SAMPLES_VIEW,
)

#: :data:`SCHEMA_STATEMENTS` as one script.
SCHEMA_SQL: str = ";\n".join(SCHEMA_STATEMENTS) + ";\n"

#: The writer's chunk: ``(run_id, k0, n, data)``; a chunk replaces the one at the same k0.
INSERT_CHUNK_SQL: str = (
    "INSERT OR REPLACE INTO sample_chunks (run_id, k0, n, data) VALUES (?,?,?,?)"
)

#: The reader's chunks of one run (``run_id`` bound), by k: ``k0, n, data``.
CHUNK_SELECT_SQL: str = "SELECT k0, n, data FROM sample_chunks WHERE run_id=? ORDER BY k0"

# Version 2's rows of one run, in trace order, by k (what version 3 packs).
_V2_SELECT_SQL = f"SELECT {','.join(TRACE_COLUMNS)} FROM samples WHERE run_id=? ORDER BY k"


@dataclass(frozen=True)
class Migration:
    """One step of the schema, from ``from_version`` to ``from_version + 1``.

    Parameters
    ----------
    from_version : int
        The version it applies to (>= 1).
    description : str
        What changes, for the log and the error messages.
    apply : callable
        ``apply(con)`` runs the step's SQL on an open transaction; it must not commit.
    """

    from_version: int
    description: str
    apply: Callable[[sqlite3.Connection], None]


def _v1_to_v2(con: sqlite3.Connection) -> None:
    """Version 2: a run's ``label`` and ``notes`` (NULL for the runs recorded before)."""
    cols = {r[1] for r in con.execute("PRAGMA table_info(runs)")}
    for name in ("label", "notes"):
        if name not in cols:
            con.execute(f"ALTER TABLE runs ADD COLUMN {name} TEXT")


def _v2_to_v3(con: sqlite3.Connection) -> None:
    """Version 3: every run's ``samples`` rows packed into ``sample_chunks``, bit for bit.

    Streamed run by run, :data:`~pam_control.runs.chunks.CHUNK_TICKS` rows at a time (an hour
    of a run is never in memory at once); a chunk ends where k jumps. NULL (version 2's NaN) is
    packed as NaN. The ``samples`` table then becomes the view of ``(run_id, k)``.
    """
    if con.execute("SELECT type FROM sqlite_master WHERE name='samples'").fetchone() != ("table",):
        return
    for stmt in _CHUNK_STATEMENTS:
        con.execute(stmt)
    Ts_of = dict(con.execute("SELECT id, Ts FROM runs").fetchall())
    for (rid,) in con.execute("SELECT DISTINCT run_id FROM samples ORDER BY run_id").fetchall():
        Ts = float(Ts_of.get(rid) or 0.005)
        cur = con.execute(_V2_SELECT_SQL, (rid,))
        chunk: list[tuple[Any, ...]] = []
        while rows := cur.fetchmany(CHUNK_TICKS):
            for r in rows:
                if chunk and (r[0] != chunk[-1][0] + 1 or len(chunk) == CHUNK_TICKS):
                    _insert_packed(con, rid, chunk, Ts)
                    chunk = []
                chunk.append(tuple(r))
        if chunk:
            _insert_packed(con, rid, chunk, Ts)
    con.execute("DROP TABLE samples")
    con.execute(_SAMPLES_VIEW)


def _insert_packed(
    con: sqlite3.Connection, rid: int, rows: list[tuple[Any, ...]], Ts: float
) -> None:
    con.execute(INSERT_CHUNK_SQL, (rid, int(rows[0][0]), len(rows), pack(rows, Ts)))


#: The migrations, in order: ``MIGRATIONS[i]`` takes version ``i + 1`` to ``i + 2``.
MIGRATIONS: tuple[Migration, ...] = (
    Migration(1, "runs.label and runs.notes, set at start or edited later", _v1_to_v2),
    Migration(2, "samples packed into sample_chunks (bit-exact, zstd)", _v2_to_v3),
)

#: The longest run label (characters; one line) and notes (characters) the database takes.
LABEL_MAX_CHARS = 80
NOTES_MAX_CHARS = 4000

#: The schema version this code writes and reads.
SCHEMA_VERSION: int = 1 + len(MIGRATIONS)


class SchemaError(ValueError):
    """The run database cannot be used (a ``ValueError``, so CLIs report it in one line)."""


class SchemaVersionError(SchemaError):
    """The run database has a schema version this code cannot use as it is.

    Attributes
    ----------
    path : str
        The database file.
    found : int
        Its ``schema_version``.
    supported : int
        The version this code reads and writes.
    """

    def __init__(self, path: str | os.PathLike[str], found: int, supported: int, hint: str):
        self.path = str(path)
        self.found = found
        self.supported = supported
        super().__init__(
            f"run database {self.path} has schema version {found}; this pam-control supports "
            f"version {supported}: {hint}"
        )


@dataclass(frozen=True)
class SchemaOpen:
    """What :func:`ensure_schema` found and did.

    Attributes
    ----------
    found : int or None
        The version read (None: a new database).
    version : int
        The version now.
    backup : Path or None
        The copy made before migrating (None when nothing was migrated).
    """

    found: int | None
    version: int
    backup: Path | None = None


def _has_table(con: sqlite3.Connection, name: str) -> bool:
    row = con.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name=?", (name,))
    return row.fetchone() is not None


def read_schema_version(con: sqlite3.Connection, path: str | os.PathLike[str] = "") -> int | None:
    """The database's ``meta.schema_version``; None for a database without tables.

    A ``meta`` table without the row is version 1: every version writes the row in the
    transaction that creates the tables, and only version 1's first writer did not.

    Raises
    ------
    SchemaError
        Tables but no ``meta`` table (not a run database), or a version that is not an integer.
    """
    if not _has_table(con, "meta"):
        if con.execute("SELECT count(*) FROM sqlite_master").fetchone()[0] == 0:
            return None
        raise SchemaError(f"{path or 'the file'} is not a run database (it has no meta table)")
    row = con.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
    if row is None:
        return 1
    try:
        version = int(row[0])
    except (TypeError, ValueError):
        raise SchemaError(
            f"run database {path or '?'}: schema_version {row[0]!r} is not an integer"
        ) from None
    if version < 1:
        raise SchemaError(f"run database {path or '?'}: schema_version {version} is not >= 1")
    return version


def check_readable(con: sqlite3.Connection, path: str | os.PathLike[str] = "") -> int | None:
    """Check that a (read-only) connection's database has the schema this code reads.

    Returns
    -------
    int or None
        The version (None: no tables yet; the reads themselves then say what is missing).

    Raises
    ------
    SchemaVersionError
        Another version: a newer one is not understood, an older one must be migrated first
        (by the server, which migrates when it opens the database for recording).
    """
    version = read_schema_version(con, path)
    if version is None or version == SCHEMA_VERSION:
        return version
    if version > SCHEMA_VERSION:
        hint = "it was written by a newer pam-control; read it with that version"
    else:
        hint = "start the server on it once (it migrates the file), then read it again"
    raise SchemaVersionError(path, version, SCHEMA_VERSION, hint)


def _newer(path: str | os.PathLike[str], found: int, supported: int) -> SchemaVersionError:
    return SchemaVersionError(
        path,
        found,
        supported,
        "it was written by a newer pam-control; the file is left untouched (use that version, "
        "or point PAM_DB / --db at another file)",
    )


def check_writable(path: str | os.PathLike[str]) -> int | None:
    """Before recording into ``path``: its schema version, refusing a newer one.

    Opens the file read-only (nothing is created or written), so a server can refuse it with one
    line before it starts. An older version is fine: :func:`ensure_schema` migrates it.

    Returns
    -------
    int or None
        The version; None when there is no file or no tables yet.

    Raises
    ------
    SchemaVersionError
        A newer version than :data:`SCHEMA_VERSION`.
    SchemaError
        Not a run database (or not an SQLite file).
    """
    p = Path(path).expanduser()
    if not p.is_file():
        return None
    try:
        con = sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro", uri=True)
        try:
            found = read_schema_version(con, p)
        finally:
            con.close()
    except sqlite3.DatabaseError as exc:
        raise SchemaError(f"{p} is not a usable run database ({exc})") from None
    if found is not None and found > SCHEMA_VERSION:
        raise _newer(p, found, SCHEMA_VERSION)
    return found


def _backup_path(path: Path, version: int) -> Path:
    base = path.with_name(f"{path.name}.v{version}.bak")
    candidate, n = base, 1
    while candidate.exists():  # never overwrite an earlier backup
        candidate = base.with_name(f"{base.name}.{n}")
        n += 1
    return candidate


def _backup(con: sqlite3.Connection, path: Path, version: int) -> Path:
    dest = _backup_path(path, version)
    out = sqlite3.connect(str(dest))
    try:
        con.backup(out)
    finally:
        out.close()
    return dest


def ensure_schema(
    con: sqlite3.Connection,
    path: str | os.PathLike[str],
    migrations: Sequence[Migration] = MIGRATIONS,
    backup: bool = True,
) -> SchemaOpen:
    """Create, check or migrate the schema of a database opened for writing.

    Parameters
    ----------
    con : sqlite3.Connection
        Opened with ``isolation_level=None`` (this function runs its own transactions).
    path : str or Path
        The database file (for the messages and the backup).
    migrations : sequence of Migration
        The steps from version 1, in order (default :data:`MIGRATIONS`); the version supported is
        ``1 + len(migrations)``. Another sequence is for tests of the migration machinery: a new
        database is still created with :data:`SCHEMA_STATEMENTS`.
    backup : bool
        Copy the file to ``<name>.v<N>.bak`` (never overwriting one) before migrating it.

    Returns
    -------
    SchemaOpen
        The version found and the one now, and the backup made.

    Raises
    ------
    SchemaVersionError
        A newer version than supported: nothing is written.
    SchemaError
        Not a run database, or a migration failed (rolled back; the message names the step).
    """
    for i, m in enumerate(migrations):
        if m.from_version != i + 1:
            raise ValueError(
                f"migrations[{i}] must start at version {i + 1} (got {m.from_version})"
            )
    target = 1 + len(migrations)
    found = read_schema_version(con, path)
    if found is not None and found > target:
        raise _newer(path, found, target)
    copy = None
    if found is not None and found < target and backup and str(path) != ":memory:":
        copy = _backup(con, Path(path), found)
    if found is None:
        # Chosen before the first table exists (it cannot change later without a VACUUM): lets
        # the writer give the space of deleted runs back to the file system. Set on an existing
        # file it would rewrite the header, so only here.
        con.execute("PRAGMA auto_vacuum=INCREMENTAL")
    con.execute("BEGIN IMMEDIATE")
    step: Migration | None = None
    try:
        if found is None:
            for stmt in SCHEMA_STATEMENTS:
                con.execute(stmt)
        else:
            for step in migrations[found - 1 :]:
                step.apply(con)
            step = None
            # Completes a version-1 file whose first writer stopped between two statements.
            for stmt in SCHEMA_STATEMENTS:
                con.execute(stmt)
        con.execute(
            "INSERT OR REPLACE INTO meta (key, value) VALUES ('schema_version', ?)", (str(target),)
        )
        con.execute("COMMIT")
    except BaseException as exc:
        con.execute("ROLLBACK")
        if step is not None and isinstance(exc, Exception):
            raise SchemaError(
                f"run database {path}: migration from version {step.from_version} "
                f"({step.description}) failed: {exc}; the file is unchanged"
                + (f" (a copy is at {copy})" if copy else "")
            ) from exc
        raise
    if found is not None and found < target:
        # A migration that packed the samples freed most pages: give them back to the file
        # system (a no-op on a file without auto_vacuum).
        con.executescript("PRAGMA incremental_vacuum;")
    return SchemaOpen(found, target, copy)
