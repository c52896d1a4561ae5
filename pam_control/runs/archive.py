"""The lab-wide run archive: ended runs as Parquet files many rigs write to one place.

The place is a folder or an object store through fsspec (``s3://bucket/prefix`` with s3fs,
``memory://``, ``file://``; :func:`open_archive`). Each run is written as two Parquet files and a
metadata file, partitioned by rig and day::

    DEST/samples/rig=NAME/date=YYYY-MM-DD/NAME-ID-STARTED.parquet   a row per tick
    DEST/runs/rig=NAME/date=YYYY-MM-DD/NAME-ID-STARTED.parquet      a row: the run
    DEST/meta/rig=NAME/date=YYYY-MM-DD/NAME-ID-STARTED.json         its settings, summary, events

No two rigs ever write the same file (the rig's name is in every path), so they need no
coordination; a run archived again replaces its own files (same name), so it is never counted
twice. Every file appears whole or not at all (:func:`_publish`: in a folder written beside its
final name as ``.NAME.tmp-PID`` and renamed into place; on an object store uploaded whole, which
a PUT is), the samples first, then the metadata, the run's row last: the row is the run's marker.
:func:`query` reads only the runs whose row is there, and only their samples, so a samples file
whose row never came (a writer stopped between the two) is never read as a run. (The metadata
are apart from the Parquet folders, which pandas and pyarrow read as one dataset each.)

:func:`query` answers SQL over the archive with DuckDB (embedded) on two views, ``runs`` and
``samples`` (hive partitions ``rig`` and ``date`` as columns). pandas and Dask read the same
folders (``pandas.read_parquet(DEST / "runs")``, ``dask.dataframe.read_parquet(DEST /
"samples")``, with ``storage_options`` for a URL). Needs pyarrow (writing), duckdb (queries),
fsspec and, for S3, s3fs: ``pip install pam-control[archive]``.
"""

from __future__ import annotations

import json
import os
import re
import socket
import tempfile
from pathlib import Path
from typing import Any

from ..loop import TRACE_COLUMNS
from .data import connect_ro, get_run, read_columns, run_command_metrics, run_events

__all__ = [
    "RUN_COLUMNS",
    "ArchiveError",
    "archive_runs",
    "archived_stems",
    "check_rig",
    "default_rig_name",
    "is_url",
    "open_archive",
    "parquet_files",
    "parse_option",
    "query",
    "run_file_stem",
    "run_row_path",
]

#: The columns of the ``runs`` table (besides the partitions ``rig`` and ``date``).
RUN_COLUMNS: tuple[str, ...] = (
    "run_uid",
    "run_id",
    "kind",
    "started_at",
    "stopped_at",
    "duration_s",
    "ticks",
    "ended",
    "incomplete",
    "plant",
    "controller_type",
    "preset",
    "rmse_deg",
    "max_abs_e_deg",
    "saturated_fraction",
    "samples_dropped",
    "label",
)

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def default_rig_name() -> str:
    """The host's name, made safe for a path (``serve --rig-name`` overrides it)."""
    name = re.sub(r"[^A-Za-z0-9._-]", "-", socket.gethostname()).strip("-.") or "rig"
    return name[:64]


def check_rig(rig: str) -> str:
    """``rig`` if it is a usable rig name (it is part of every path); else ValueError."""
    if not _NAME.fullmatch(rig):
        raise ValueError(
            f"rig name {rig!r} must be 1-64 letters, digits, '.', '_' or '-' (not first)"
        )
    return rig


def run_file_stem(rig: str, run: dict[str, Any]) -> str:
    """``NAME-ID-STARTED``: one run of one rig's database (the start tells a reset file apart)."""
    started = re.sub(r"[^0-9]", "", str(run.get("started_at") or ""))[:17] or "0"
    return f"{rig}-{int(run['id'])}-{started}"


class ArchiveError(ValueError):
    """An archive location that cannot be used: a bad URL, a missing fsspec backend, a bucket or
    endpoint that does not answer. The message names the location (never a credential)."""


def parse_option(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` of ``--archive-option``: the value as JSON when it reads as JSON, else text.

    ``anon=true`` gives ``True``, ``client_kwargs={"region_name": "eu-west-1"}`` a dict,
    ``endpoint_url=http://127.0.0.1:9000`` the text. Raises ValueError without ``=`` or a key.
    """
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
        raise ValueError(f"{text!r} is not KEY=VALUE (KEY: letters, digits, '_')")
    try:
        return key, json.loads(value)
    except ValueError:
        return key, value


def is_url(dest: str | os.PathLike[str]) -> bool:
    """True when ``dest`` is a URL (``s3://...``, ``memory://...``, ``file://...``)."""
    return isinstance(dest, str) and re.match(r"[A-Za-z][A-Za-z0-9+.-]*://", dest) is not None


def open_archive(
    dest: str | os.PathLike[str], options: dict[str, Any] | None = None
) -> tuple[Any, str]:
    """The fsspec file system and root path of an archive folder or URL.

    Parameters
    ----------
    dest : str or Path
        A folder, or a URL fsspec knows (``s3://bucket/prefix`` through s3fs, ``memory://x``,
        ``file:///lab/runs``).
    options : dict, optional
        The file system's options (s3fs: ``endpoint_url``, ``key``, ``secret``, ``anon``,
        ``client_kwargs``, ...); none for a folder.

    Returns
    -------
    (fsspec.AbstractFileSystem, str)
        The file system and the archive's root in it (no protocol, no trailing ``/``).

    Raises
    ------
    ArchiveError
        An unknown protocol, a backend that is not installed, or a URL without a bucket.
    """
    import fsspec
    from fsspec.implementations.local import LocalFileSystem

    if not is_url(dest):
        return LocalFileSystem(), os.path.abspath(os.fspath(dest))
    url = str(dest)
    try:
        fs, root = fsspec.core.url_to_fs(url, **(options or {}))
    except ImportError as exc:
        raise ArchiveError(f"{url}: {exc} (pip install 'pam-control[archive]')") from None
    except (ValueError, TypeError) as exc:
        raise ArchiveError(f"{url}: {exc}") from None
    root = str(root).rstrip("/")
    if not root.strip("/"):
        raise ArchiveError(f"{url}: no bucket or folder in the URL (s3://BUCKET/PREFIX)")
    return fs, root


def _is_local(fs: Any) -> bool:
    from fsspec.implementations.local import LocalFileSystem

    return isinstance(fs, LocalFileSystem)


def _publish(fs: Any, path: str, write: Any) -> None:
    """Write a whole file at ``path`` so that no reader ever sees a part of it.

    In a folder: written beside its name (``.NAME.tmp-PID``, which no reader reads), flushed to
    disk and renamed into place. On an object store: written to a local temporary file, then
    uploaded (one PUT, or a multipart upload that the store makes visible only when it completes:
    either way the object appears whole or not at all).
    """
    name = path.rsplit("/", 1)[-1]
    if _is_local(fs):
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{name}.tmp-{os.getpid()}")
        try:
            write(tmp)
            with open(tmp, "rb") as fh:  # on disk before the name says it is there
                os.fsync(fh.fileno())
            os.replace(tmp, target)
        finally:
            tmp.unlink(missing_ok=True)
        return
    with tempfile.TemporaryDirectory(prefix="pam-archive-") as d:
        tmp = Path(d) / name
        write(tmp)
        fs.put_file(str(tmp), path)


def _part(rig: str, run: dict[str, Any]) -> str:
    date = str(run.get("started_at") or "")[:10] or "unknown"
    return f"rig={rig}/date={date}"


def run_row_path(root: str, rig: str, run: dict[str, Any]) -> str:
    """Where the run's row goes: ``ROOT/runs/rig=NAME/date=YYYY-MM-DD/STEM.parquet``.

    Written last: a run is in the archive once this object exists (its marker).
    """
    return f"{root}/runs/{_part(rig, run)}/{run_file_stem(rig, run)}.parquet"


def parquet_files(fs: Any, base: str) -> list[str]:
    """The Parquet files under ``base`` (none when it is not there), never a temporary one.

    The listing is fresh (the file system's cached listing of ``base`` dropped first: other
    rigs write too).
    """
    fs.invalidate_cache(base)
    try:
        found = fs.find(base)
    except FileNotFoundError:
        return []
    return sorted(
        p
        for p in found
        if p.endswith(".parquet") and not p.rsplit("/", 1)[-1].startswith((".", "_"))
    )


def archived_stems(fs: Any, root: str, rig: str | None = None) -> dict[str, str]:
    """The runs in the archive (every rig's, or ``rig``'s): ``{path under runs/: row path}``.

    Lists the object store afresh (its cached listing dropped first: other rigs write too).
    """
    return archived_stems_of(fs, root, "runs", rig)


def archived_stems_of(fs: Any, root: str, table: str, rig: str | None = None) -> dict[str, str]:
    """The Parquet files of ``table`` (``runs`` or ``samples``): ``{path under it: path}``."""
    base = f"{root}/{table}" + (f"/rig={rig}" if rig else "")
    return {p[len(root) + len(table) + 2 :]: p for p in parquet_files(fs, base)}


def archive_runs(
    db_path: str | os.PathLike[str] | None,
    dest: str | os.PathLike[str],
    rig: str | None = None,
    run_ids: list[int] | None = None,
    options: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Write every ended run of the database (or ``run_ids``) into the archive at ``dest``.

    Parameters
    ----------
    db_path : str or Path or None
        The run database (None: ``$PAM_DB`` or the default).
    dest : str or Path
        The archive's folder (created) or URL (``s3://bucket/prefix``: the bucket must exist).
    rig : str, optional
        The rig's name (default :func:`default_rig_name`).
    run_ids : list of int, optional
        Only these runs (a run still being recorded is skipped).
    options : dict, optional
        The URL's file system options (:func:`open_archive`).

    Returns
    -------
    list of dict
        ``{"run_id", "run_uid", "ticks", "path"}`` per run written (``path``: the row's).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    rig = check_rig(rig or default_rig_name())
    fs, root = open_archive(dest, options)
    con = connect_ro(db_path)
    out: list[dict[str, Any]] = []
    try:
        ids = run_ids
        if ids is None:
            ids = [r[0] for r in con.execute("SELECT id FROM runs WHERE ended IS NOT NULL")]
        for rid in ids:
            run = get_run(con, int(rid))
            if run is None or run.get("ended") is None:
                continue
            stem = run_file_stem(rig, run)
            uid = f"{rig}/{stem}"
            part = _part(rig, run)
            k, cols = read_columns(con, int(rid))
            n = len(k)
            samples = pa.table(
                {
                    "run_uid": pa.array([uid] * n, pa.string()),
                    "run_id": pa.array([int(rid)] * n, pa.int64()),
                    "k": pa.array(k, pa.int64()),
                    **{c: pa.array(cols[c], pa.float64()) for c in TRACE_COLUMNS[1:]},
                }
            )
            cmd = run_command_metrics(con, int(rid))
            row = {
                "run_uid": uid,
                "run_id": int(rid),
                "kind": run.get("kind"),
                "started_at": run.get("started_at"),
                "stopped_at": run.get("stopped_at"),
                "duration_s": float(run.get("duration_s") or 0.0),
                "ticks": int(run.get("ticks") or 0),
                "ended": run.get("ended"),
                "incomplete": bool(run.get("incomplete")),
                "plant": run.get("plant"),
                "controller_type": run.get("controller_type"),
                "preset": run.get("preset"),
                "rmse_deg": run.get("rmse_deg"),
                "max_abs_e_deg": run.get("max_abs_e_deg"),
                "saturated_fraction": cmd.get("saturated_fraction"),
                "samples_dropped": int(run.get("samples_dropped") or 0),
                "label": run.get("label"),
            }
            schema = pa.schema(
                [
                    ("run_uid", pa.string()),
                    ("run_id", pa.int64()),
                    ("kind", pa.string()),
                    ("started_at", pa.string()),
                    ("stopped_at", pa.string()),
                    ("duration_s", pa.float64()),
                    ("ticks", pa.int64()),
                    ("ended", pa.string()),
                    ("incomplete", pa.bool_()),
                    ("plant", pa.string()),
                    ("controller_type", pa.string()),
                    ("preset", pa.string()),
                    ("rmse_deg", pa.float64()),
                    ("max_abs_e_deg", pa.float64()),
                    ("saturated_fraction", pa.float64()),
                    ("samples_dropped", pa.int64()),
                    ("label", pa.string()),
                ]
            )
            runs = pa.Table.from_pylist([row], schema=schema)
            meta = {
                **row,
                "rig": rig,
                "settings": run.get("settings"),
                "summary": run.get("summary"),
                "events": run_events(con, int(rid)),
            }
            run_path = run_row_path(root, rig, run)
            _publish(
                fs,
                f"{root}/samples/{part}/{stem}.parquet",
                lambda p, t=samples: pq.write_table(t, p),
            )
            _publish(
                fs,
                f"{root}/meta/{part}/{stem}.json",
                lambda p, m=meta: p.write_text(json.dumps(m, default=str, allow_nan=False)),
            )
            _publish(fs, run_path, lambda p, t=runs: pq.write_table(t, p))  # last: the marker
            out.append({"run_id": int(rid), "run_uid": uid, "ticks": n, "path": run_path})
    finally:
        con.close()
    return out


def query(
    dest: str | os.PathLike[str], sql: str, options: dict[str, Any] | None = None
) -> tuple[list[str], list[tuple[Any, ...]]]:
    """Run ``sql`` with DuckDB over the archive's ``runs`` and ``samples`` views.

    Only runs whose row is in the archive are read, and only their samples: a samples file whose
    row is not there yet (being written, or its writer stopped between the two) is no run. A
    folder is read by DuckDB itself; a URL through its fsspec file system, registered with DuckDB.

    Parameters
    ----------
    dest : str or Path
        The archive's folder or URL.
    sql : str
        The query.
    options : dict, optional
        The URL's file system options (:func:`open_archive`).

    Returns
    -------
    (list of str, list of tuple)
        The column names and the rows.

    Raises
    ------
    FileNotFoundError
        No archived run at ``dest``.
    ArchiveError
        A bad URL.
    """
    import duckdb

    fs, root = open_archive(dest, options)
    rows = archived_stems(fs, root)
    if not rows:
        raise FileNotFoundError(f"no archived run in {dest}")
    samples = [
        p
        for rel, p in archived_stems_of(fs, root, "samples").items()
        if rel in rows  # the run's row is there: all its samples are
    ]
    local = _is_local(fs)
    con = duckdb.connect(":memory:")
    try:
        if not local:
            con.register_filesystem(fs)
        for name, files in (("runs", sorted(rows.values())), ("samples", samples)):
            if not files:  # every run without samples: an empty view of the row's key
                con.execute(f"CREATE VIEW {name} AS SELECT NULL::VARCHAR AS run_uid WHERE false")
                continue
            paths = files if local else [fs.unstrip_protocol(p) for p in files]
            # every file of a table has the same columns (RUN_COLUMNS, the trace's): no
            # union_by_name, which reads every file's footer before the query (4x on S3)
            rel = con.read_parquet(paths, hive_partitioning=True)
            rel.create_view(name)
        cur = con.execute(sql)
        cols = [d[0] for d in cur.description or []]
        return cols, [tuple(r) for r in cur.fetchall()]
    finally:
        con.close()
