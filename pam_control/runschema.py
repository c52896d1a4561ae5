"""The run database's schema: its tables, its version, and the migrations between versions.

The live server writes the run database (``server/runs/storage.py``) and :mod:`pam_control.rundata`
reads it; both take the SQL from here. The ``samples`` table has one column per trace column
(:data:`pam_control.loop.TRACE_COLUMNS`), so its ``CREATE TABLE``, the writer's ``INSERT`` and the
reader's ``SELECT`` are generated from that one list.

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
store wrote first; version 2 adds a run's ``label`` and ``notes``.

Examples
--------
>>> import sqlite3
>>> con = sqlite3.connect(":memory:", isolation_level=None)
>>> ensure_schema(con, ":memory:").version
2
>>> read_schema_version(con) == SCHEMA_VERSION
True
"""

from __future__ import annotations

import os
import sqlite3
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from .loop import TRACE_COLUMNS

__all__ = [
    "INSERT_SAMPLE_SQL",
    "LABEL_MAX_CHARS",
    "MIGRATIONS",
    "NOTES_MAX_CHARS",
    "SAMPLE_SELECT_SQL",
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
    """``CREATE TABLE samples``: ``run_id``, ``k`` and one untyped column per trace column.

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
    samples_table_sql(),
)

#: :data:`SCHEMA_STATEMENTS` as one script.
SCHEMA_SQL: str = ";\n".join(SCHEMA_STATEMENTS) + ";\n"

#: The writer's row: ``(run_id, k, t, ref, ...)`` in trace order.
INSERT_SAMPLE_SQL: str = (
    f"INSERT OR REPLACE INTO samples (run_id,{','.join(TRACE_COLUMNS)})"
    f" VALUES (?{',?' * len(TRACE_COLUMNS)})"
)

#: The reader's rows of one run (``run_id`` bound), in trace order, by k.
SAMPLE_SELECT_SQL: str = f"SELECT {','.join(TRACE_COLUMNS)} FROM samples WHERE run_id=? ORDER BY k"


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


#: The migrations, in order: ``MIGRATIONS[i]`` takes version ``i + 1`` to ``i + 2``.
MIGRATIONS: tuple[Migration, ...] = (
    Migration(1, "runs.label and runs.notes, set at start or edited later", _v1_to_v2),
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
    return SchemaOpen(found, target, copy)
