"""``pam-control runs``: list recorded runs and export one (trace CSV, Parquet, .mat, MCAP).

Registered into the ``pam-control`` command through the ``pam_control.commands`` entry-point
group. It only reads the database (:mod:`pam_control.runs.data`), so it is safe to run while the
server records.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from pam_control.cli import ArgError, bounded_int
from pam_control.names import EXPORT_FORMATS as FORMATS

__all__ = ["register_runs"]

_DB_HELP = "run database (default: $PAM_DB, else $XDG_DATA_HOME/pam-control/runs.db)"


def register_runs(sub: Any) -> None:
    """Add the ``runs`` sub-command (``list``, ``export``, ``archive``, ``query``)."""
    p: argparse.ArgumentParser = sub.add_parser(
        "runs", help="recorded runs: list, export, archive, query"
    )
    inner = p.add_subparsers(dest="runs_command", metavar="ACTION", parser_class=type(p))
    inner.required = True

    q = inner.add_parser("list", help="recorded runs, newest first")
    q.add_argument("--db", default=None, help=_DB_HELP)
    q.add_argument("--limit", type=bounded_int(1, 10_000), default=20, help="rows [1, 10000]")
    q.add_argument("--offset", type=bounded_int(0, 2**62), default=0, help="skip this many")
    q.set_defaults(func=_cmd_list)

    q = inner.add_parser("export", help="one run as trace CSV, Parquet, MATLAB .mat or MCAP")
    q.add_argument("run_id", metavar="ID", type=bounded_int(1, 2**62), help="run id (runs list)")
    q.add_argument("-o", "--out", required=True, help="file to write ('-' for stdout, CSV only)")
    q.add_argument(
        "--format",
        choices=FORMATS,
        default=None,
        help="file format (default: from the file's suffix, else csv)",
    )
    q.add_argument("--db", default=None, help=_DB_HELP)
    q.set_defaults(func=_cmd_export)

    q = inner.add_parser("archive", help="ended runs into the lab archive (Parquet by rig/date)")
    q.add_argument(
        "--to", required=True, metavar="DIR|URL", help="the archive's folder or URL (s3://B/P)"
    )
    q.add_argument("--rig-name", default=None, help="this rig's name (default: the host name)")
    q.add_argument("--run", type=bounded_int(1, 2**62), action="append", help="only this run")
    q.add_argument("--db", default=None, help=_DB_HELP)
    add_archive_option(q)
    q.set_defaults(func=_cmd_archive)

    q = inner.add_parser("query", help="SQL (DuckDB) over the archive: tables runs, samples")
    q.add_argument("sql", metavar="SQL")
    q.add_argument(
        "--archive",
        default=os.environ.get("PAM_ARCHIVE"),
        metavar="DIR|URL",
        help="the archive's folder or URL (or PAM_ARCHIVE)",
    )
    add_archive_option(q)
    q.set_defaults(func=_cmd_query)


def archive_option(text: str) -> tuple[str, Any]:
    """An argparse ``type`` for ``--archive-option KEY=VALUE`` (the value JSON, else text)."""
    from pam_control.runs.archive import parse_option

    try:
        return parse_option(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_archive_option(p: argparse.ArgumentParser) -> None:
    """``--archive-option KEY=VALUE`` (repeatable): the archive URL's fsspec options."""
    p.add_argument(
        "--archive-option",
        dest="archive_options",
        type=archive_option,
        action="append",
        metavar="KEY=VALUE",
        help="an option of the archive URL's file system, repeatable (s3fs: endpoint_url, "
        "anon, key, secret, client_kwargs={...}; a JSON value is read as JSON; or "
        "PAM_ARCHIVE_OPTIONS as a JSON object)",
    )


def archive_options(args: argparse.Namespace) -> dict[str, Any]:
    """The options of ``PAM_ARCHIVE_OPTIONS`` (a JSON object), overridden by the flags'."""
    import json

    opts: dict[str, Any] = {}
    env = os.environ.get("PAM_ARCHIVE_OPTIONS", "").strip()
    if env:
        try:
            loaded = json.loads(env)
        except ValueError:
            loaded = None
        if not isinstance(loaded, dict):
            raise ArgError('PAM_ARCHIVE_OPTIONS: must be a JSON object ({"KEY": VALUE, ...})')
        opts.update(loaded)
    opts.update(dict(getattr(args, "archive_options", None) or []))
    return opts


def _archive_failure(flag: str, dest: str, exc: BaseException) -> ArgError:
    """One line naming the flag for an archive that cannot be used (no traceback)."""
    from pam_control.runs.archive import ArchiveError

    if isinstance(exc, ArchiveError):
        return ArgError(f"argument {flag}: {exc}")
    text = (str(exc).strip().splitlines() or [""])[0]
    return ArgError(f"argument {flag}: cannot use the archive {dest}: {type(exc).__name__}: {text}")


def _cmd_archive(args: argparse.Namespace) -> int:
    from pam_control.runs.archive import archive_runs, check_rig, open_archive
    from pam_control.runs.data import connect_ro

    opts = archive_options(args)
    if args.rig_name is not None:
        try:
            check_rig(args.rig_name)
        except ValueError as exc:
            raise ArgError(f"argument --rig-name: {exc}") from None
    try:
        connect_ro(args.db).close()
    except FileNotFoundError as exc:
        raise ArgError(f"argument --db: {exc}") from None
    try:
        open_archive(args.to, opts)
        done = archive_runs(args.db, args.to, args.rig_name, args.run, opts)
    except Exception as exc:  # a bad URL, an unreachable store, a folder that refuses writes
        raise _archive_failure("--to", args.to, exc) from None
    for r in done:
        print(f"archived run {r['run_id']} ({r['ticks']} ticks) as {r['run_uid']}")
    print(f"{len(done)} runs archived to {args.to}")
    return 0


def _cmd_query(args: argparse.Namespace) -> int:
    from pam_control.runs.archive import open_archive, query

    try:
        import duckdb
    except ImportError:
        raise ArgError("runs query needs duckdb: pip install 'pam-control[archive]'") from None

    if not args.archive:
        raise ArgError("argument --archive: required (or set PAM_ARCHIVE)")
    opts = archive_options(args)
    try:
        open_archive(args.archive, opts)
    except Exception as exc:
        raise _archive_failure("--archive", args.archive, exc) from None
    try:
        cols, rows = query(args.archive, args.sql, opts)
    except FileNotFoundError as exc:
        raise ArgError(f"argument --archive: {exc}") from None
    except duckdb.Error as exc:  # DuckDB's errors (a bad query) in one line
        raise ArgError(f"argument SQL: {str(exc).splitlines()[0]}") from None
    except Exception as exc:  # the store: unreachable, refused, ...
        raise _archive_failure("--archive", args.archive, exc) from None
    print("\t".join(cols))
    for r in rows:
        print("\t".join("" if v is None else str(v) for v in r))
    return 0


def _open(db: str | None) -> Any:
    from pam_control.runs.data import connect_ro

    try:
        return connect_ro(db)
    except FileNotFoundError as exc:
        raise ArgError(f"argument --db: {exc}") from None


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _gain(v: Any) -> str:
    """A gain for the list: ``g`` format for numbers, ``-`` for none (null: off or derived)."""
    if v is None:
        return "-"
    return format(v, "g") if isinstance(v, int | float) and not isinstance(v, bool) else str(v)


def _cmd_list(args: argparse.Namespace) -> int:
    from pam_control.runs.data import count_runs, list_runs, resolve_db_path

    con = _open(args.db)
    try:
        total = count_runs(con)
        runs = list_runs(con, args.limit, args.offset)
    finally:
        con.close()
    print(f"{resolve_db_path(args.db)}: {total} runs")
    header = (
        f"{'id':>5}  {'started_at (UTC)':<24} {'dur_s':>8} {'ticks':>8}  {'ended':<11} "
        f"{'kind':<8} {'plant':<5} {'ctrl':<7} {'mode':<5} {'rmse_deg':>8} {'max|e|':>8}  "
        f"{'preset':<12} {'key gains':<36} label"
    )
    print(header)
    for r in runs:
        ended = r["ended"] or "recording"
        if r["incomplete"]:
            ended += "*"
        gains = " ".join(f"{k}={_gain(v)}" for k, v in (r.get("key_gains") or {}).items())
        print(
            f"{r['id']:>5}  {r['started_at']:<24} {r['duration_s']:>8.2f} {r['ticks']:>8}  "
            f"{ended:<11} {r['kind'] or '-':<8} {r['plant'] or '-':<5} "
            f"{r['controller_type'] or '-':<7} {r['mode'] or '-':<5} "
            f"{_fmt(r['rmse_deg'], '8.3f'):>8} {_fmt(r['max_abs_e_deg'], '8.3f'):>8}  "
            f"{r.get('preset') or '-':<12} {gains or '-':<36} {r.get('label') or ''}".rstrip()
        )
    if any(r["incomplete"] for r in runs):
        print("* incomplete: samples are missing (see GET /api/runs/{id} for the reason)")
    return 0


def _format_of(args: argparse.Namespace) -> str:
    from pam_control.runs.export import suffix

    if args.format is not None:
        return str(args.format)
    ext = Path(args.out).suffix.lower()
    return next((f for f in FORMATS if suffix(f) == ext), "csv")


def _cmd_export(args: argparse.Namespace) -> int:
    from pam_control.runs.data import RunNotFoundError, iter_csv_chunks
    from pam_control.runs.export import ExportUnavailableError, export_run

    fmt = _format_of(args)
    if fmt != "csv":
        if args.out == "-":
            raise ArgError(f"argument --out: '-' (stdout) is for csv only, not {fmt}")
        try:
            res = export_run(args.db, args.run_id, fmt, args.out)
        except FileNotFoundError as exc:
            raise ArgError(f"argument --db: {exc}") from None
        except RunNotFoundError as exc:
            raise ArgError(f"argument ID: {exc}") from None
        except ExportUnavailableError as exc:
            raise ArgError(f"argument --format: {exc}") from None
        print(f"wrote run {args.run_id}: {res.ticks} ticks to {res.path} ({fmt})")
        return 0
    try:
        chunks = iter_csv_chunks(args.db, args.run_id)
    except FileNotFoundError as exc:
        raise ArgError(f"argument --db: {exc}") from None
    except RunNotFoundError as exc:
        raise ArgError(f"argument ID: {exc}") from None
    n = -1  # the header line
    if args.out == "-":
        for chunk in chunks:
            sys.stdout.write(chunk)
            n += chunk.count("\n")
        return 0
    out = Path(args.out)
    # Write beside the target and rename: a failed export never leaves half a CSV behind.
    fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".part", dir=out.parent or ".")
    try:
        with os.fdopen(fd, "w", newline="") as fh:
            for chunk in chunks:
                fh.write(chunk)
                n += chunk.count("\n")
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    print(f"wrote run {args.run_id}: {n} ticks to {out}")
    return 0
