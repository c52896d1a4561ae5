"""The lab-wide run archive: ended runs as Parquet files many rigs write to one folder.

Each run is written as two Parquet files and a metadata file, partitioned by rig and day::

    DEST/samples/rig=NAME/date=YYYY-MM-DD/NAME-ID-STARTED.parquet   a row per tick
    DEST/runs/rig=NAME/date=YYYY-MM-DD/NAME-ID-STARTED.parquet      a row: the run
    DEST/meta/rig=NAME/date=YYYY-MM-DD/NAME-ID-STARTED.json         its settings, summary, events

No two rigs ever write the same file (the rig's name is in every path), so they need no
coordination; a run archived again replaces its own files (same name), so it is never counted
twice. Every file is written beside its final name as ``.NAME.tmp-PID`` and renamed into place
(atomic on one file system), the samples first, then the metadata, the run's row last: a reader
never sees a half-written file, and a run whose row is there has all its samples. (The metadata
are apart from the Parquet folders, which pandas and pyarrow read as one dataset each.)

:func:`query` answers SQL over the archive with DuckDB (embedded) on two views, ``runs`` and
``samples`` (hive partitions ``rig`` and ``date`` as columns). pandas and Dask read the same
folders (``pandas.read_parquet(DEST / "runs")``, ``dask.dataframe.read_parquet(DEST /
"samples")``). Needs pyarrow (writing) and duckdb (queries): ``pip install pam-control[archive]``.
"""

from __future__ import annotations

import json
import os
import re
import socket
from pathlib import Path
from typing import Any

from .loop import TRACE_COLUMNS
from .rundata import connect_ro, get_run, read_columns, run_command_metrics, run_events

__all__ = [
    "RUN_COLUMNS",
    "archive_runs",
    "check_rig",
    "default_rig_name",
    "query",
    "run_file_stem",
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


def _atomic_write(path: Path, write: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        with open(tmp, "rb") as fh:  # on disk before the name says it is there
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def archive_runs(
    db_path: str | os.PathLike[str] | None,
    dest: str | os.PathLike[str],
    rig: str | None = None,
    run_ids: list[int] | None = None,
) -> list[dict[str, Any]]:
    """Write every ended run of the database (or ``run_ids``) into the archive at ``dest``.

    Parameters
    ----------
    db_path : str or Path or None
        The run database (None: ``$PAM_DB`` or the default).
    dest : str or Path
        The archive's folder (created).
    rig : str, optional
        The rig's name (default :func:`default_rig_name`).
    run_ids : list of int, optional
        Only these runs (a run still being recorded is skipped).

    Returns
    -------
    list of dict
        ``{"run_id", "run_uid", "ticks", "path"}`` per run written.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    rig = check_rig(rig or default_rig_name())
    root = Path(dest)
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
            date = str(run.get("started_at") or "")[:10] or "unknown"
            part = Path(f"rig={rig}") / f"date={date}"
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
            sample_path = root / "samples" / part / f"{stem}.parquet"
            run_path = root / "runs" / part / f"{stem}.parquet"
            _atomic_write(sample_path, lambda p, t=samples: pq.write_table(t, p))
            _atomic_write(
                root / "meta" / part / f"{stem}.json",
                lambda p, m=meta: p.write_text(json.dumps(m, default=str, allow_nan=False)),
            )
            _atomic_write(run_path, lambda p, t=runs: pq.write_table(t, p))  # last: the marker
            out.append({"run_id": int(rid), "run_uid": uid, "ticks": n, "path": str(run_path)})
    finally:
        con.close()
    return out


def query(dest: str | os.PathLike[str], sql: str) -> tuple[list[str], list[tuple[Any, ...]]]:
    """Run ``sql`` with DuckDB over the archive's ``runs`` and ``samples`` views.

    Returns
    -------
    (list of str, list of tuple)
        The column names and the rows.

    Raises
    ------
    FileNotFoundError
        No archive (no run file) at ``dest``.
    """
    import duckdb

    root = Path(dest)
    runs_glob = root / "runs" / "**" / "*.parquet"
    if not any((root / "runs").glob("**/*.parquet")):
        raise FileNotFoundError(f"no archived run in {root}")
    con = duckdb.connect(":memory:")
    try:
        for name, glob in (("runs", runs_glob), ("samples", root / "samples" / "**" / "*.parquet")):
            path = str(glob).replace("'", "''")
            con.execute(
                f"CREATE VIEW {name} AS SELECT * FROM read_parquet('{path}',"
                " hive_partitioning = true, union_by_name = true)"
            )
        cur = con.execute(sql)
        cols = [d[0] for d in cur.description or []]
        return cols, [tuple(r) for r in cur.fetchall()]
    finally:
        con.close()
