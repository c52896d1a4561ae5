"""``/api/runs``: list, show, export (CSV, Parquet, MATLAB .mat, MCAP) and delete recorded runs.

The reads go straight to the database through :mod:`pam_control.runs.data`, read-only, so they
never wait on the writer; a delete goes through the writer (:class:`~server.runs.storage.RunStore`)
when this server records, and is refused for the run being recorded (409).
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import io
import os
import sqlite3
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Response
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, StreamingResponse
from starlette.background import BackgroundTask

from pam_control.loop import TRACE_COLUMNS
from pam_control.runs import data as rundata
from pam_control.runs import export
from pam_control.runs.schema import SchemaError, check_readable
from server.api.errors import FieldError
from server.api.schemas import RunMetaIn
from server.jsonenc import clean, dumps_text
from server.runs.context import RunsContext, RunsDep
from server.runs.storage import RunStore, write_meta

__all__ = ["MAX_EVENTS", "MAX_SEGMENTS", "router", "run_read_errors"]

router = APIRouter(prefix="/api", tags=["runs"])

#: Most events and segments ``GET /api/runs/{id}`` returns (the first ones).
MAX_EVENTS = 10_000
MAX_SEGMENTS = 1000

RunId = Annotated[int, PathParam(ge=1, le=2**62, description="run id, >= 1")]


@contextlib.contextmanager
def run_read_errors(db_path: object, run_id: int) -> Iterator[None]:
    """Reading run ``run_id``: a missing database or run is a 404, a newer schema a 503."""
    try:
        yield
    except FileNotFoundError:
        raise HTTPException(404, f"no run database at {db_path}") from None
    except rundata.RunNotFoundError:
        raise HTTPException(404, f"run {run_id} not found") from None
    except SchemaError as exc:
        raise HTTPException(503, str(exc)) from None


def _open(ctx: RunsContext) -> sqlite3.Connection:
    try:
        return rundata.connect_ro(ctx.db_path)
    except FileNotFoundError:
        raise HTTPException(404, f"no run database at {ctx.db_path}") from None
    except SchemaError as exc:  # e.g. written by a newer pam-control: say so, touch nothing
        raise HTTPException(503, str(exc)) from None


def _run_view(ctx: RunsContext, r: dict[str, Any], full: bool = False) -> dict[str, Any]:
    recording = r["ended"] is None and ctx.store is not None and r["id"] == ctx.store.current_run_id
    settings = r.get("settings") or {}
    out = {
        "id": r["id"],
        "kind": r["kind"],
        "started_at": r["started_at"],
        "stopped_at": r["stopped_at"],
        "ended": r["ended"] if r["ended"] is not None else ("recording" if recording else None),
        "recording": recording,
        "incomplete": r["incomplete"],
        "incomplete_reason": r["incomplete_reason"],
        "samples_dropped": r["samples_dropped"],
        "ticks_skipped": r.get("ticks_skipped"),
        "ticks": r["ticks"],
        "duration_s": r["duration_s"],
        "k_first": r["k_first"],
        "k_last": r["k_last"],
        "Ts": r["Ts"],
        "plant": r["plant"],
        "label": r.get("label"),
        "notes": r.get("notes"),
        "controller_type": r.get("controller_type"),
        "mode": r.get("mode"),
        "preset": r.get("preset"),
        "key_gains": r.get("key_gains") or {},
        "controller": settings.get("controller"),
        "reference": settings.get("reference"),
        "model": settings.get("model"),
        "load_kg": settings.get("load_kg"),
        "rmse_deg": r["rmse_deg"],
        "max_abs_e_deg": r["max_abs_e_deg"],
    }
    if full:
        out["settings"] = settings
        out["summary"] = r.get("summary") or {}
    return out


@router.get("/runs")
def list_runs(
    ctx: RunsDep,
    limit: Annotated[int, Query(ge=1, le=1000, description="runs per page [1, 1000]")] = 50,
    offset: Annotated[int, Query(ge=0, le=2**62, description="runs to skip, >= 0")] = 0,
) -> dict[str, Any]:
    """Recorded runs, newest first, with whole-run RMSE and max |e| (deg)."""
    try:
        con = _open(ctx)
    except HTTPException as exc:
        if exc.status_code != 404:
            raise
        return {"total": 0, "limit": limit, "offset": offset, "runs": [], "db": str(ctx.db_path)}
    try:
        total = rundata.count_runs(con)
        runs = rundata.list_runs(con, limit, offset)
    finally:
        con.close()
    return clean(
        {
            "total": total,
            "limit": limit,
            "offset": offset,
            "db": str(ctx.db_path),
            "recorder": None if ctx.store is None else ctx.store.status(),
            "runs": [_run_view(ctx, r) for r in runs],
        }
    )


@router.get("/runs/{run_id}")
def get_run(ctx: RunsDep, run_id: RunId) -> dict[str, Any]:
    """One run: metadata, settings, events, whole-run command metrics (``saturated_fraction``,
    ``chattering_v``, ``du_sign_flips_per_s``) and metrics per segment between events."""
    con = _open(ctx)
    try:
        r = rundata.get_run(con, run_id)
        if r is None:
            raise HTTPException(404, f"run {run_id} not found")
        n_events = int(
            con.execute("SELECT count(*) FROM events WHERE run_id=?", (run_id,)).fetchone()[0]
        )
        events = rundata.run_events(con, run_id, MAX_EVENTS)
        commands = rundata.read_command_columns(
            con, run_id, events if n_events <= MAX_EVENTS else None
        )
        segments = rundata.run_segments(con, run_id, events, MAX_SEGMENTS, commands)
        summary = r.get("summary") or {}
        steps = summary.get("step_metrics")
        if not isinstance(steps, list):
            steps = rundata.run_step_metrics(
                con, run_id, events if n_events <= MAX_EVENTS else None
            )
    finally:
        con.close()
    out = _run_view(ctx, r, full=True)
    if "step_metrics" not in summary and r["ended"] is not None and ctx.store is not None:
        # computed once from the ended run's samples, then stored with it (the writer's queue)
        ctx.store.set_summary(run_id, {"step_metrics": steps})
    out["step_metrics"] = steps
    # What the valves saw over the whole run (mean |du| per tick, reversals per second).
    out.update(commands.metrics())
    out["events"] = events
    out["events_total"] = n_events
    out["segments"] = segments
    # Bounded replies: a run with thousands of changes lists the first ones and says so.
    out["truncated"] = n_events > len(events) or len(segments) >= MAX_SEGMENTS
    return clean(out)


@router.get("/runs/{run_id}/samples.csv", response_class=StreamingResponse)
def get_run_csv(ctx: RunsDep, run_id: RunId) -> StreamingResponse:
    """The run's samples as a trace CSV (``k,t,ref,theta,...,p_true``), streamed in chunks."""
    with run_read_errors(ctx.db_path, run_id):
        chunks: Iterator[str] = rundata.iter_csv_chunks(ctx.db_path, run_id)
    return StreamingResponse(
        chunks,
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="run-{run_id}.csv"'},
    )


#: The columns of ``GET /api/runs/{id}/events.csv``.
EVENT_CSV_COLUMNS = ("k", "t", "kind", "by", "text", "fields")


@router.get("/runs/{run_id}/events.csv", response_class=Response)
def get_run_events_csv(ctx: RunsDep, run_id: RunId) -> Response:
    """The run's events (annotations included) as CSV: ``k,t,kind,by,text,fields``.

    One row per event in order; ``t`` run time (s) from the run's first tick, ``by`` the name
    of who made the change, ``text`` a note's text, ``fields`` the rest of the event as JSON.
    The trace CSV (``samples.csv``, ``export?format=csv``) holds samples only.
    """
    con = _open(ctx)
    try:
        with run_read_errors(ctx.db_path, run_id):
            row = con.execute("SELECT k_first, Ts FROM runs WHERE id=?", (run_id,)).fetchone()
            if row is None:
                raise rundata.RunNotFoundError(run_id, "the database")
            events = rundata.run_events(con, run_id)
    finally:
        con.close()
    k0, ts = row[0], float(row[1] or 0.005)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(EVENT_CSV_COLUMNS)
    for ev in events:
        k = ev.get("k")
        t = ev.get("t")
        if not isinstance(t, int | float) and isinstance(k, int) and isinstance(k0, int):
            t = (k - k0) * ts
        by = ev.get("by")
        name = by.get("name", "") if isinstance(by, dict) else ""
        rest = {key: v for key, v in ev.items() if key not in ("k", "t", "kind", "by", "text")}
        text = ev.get("text") if ev.get("kind") == "annotation" else ""
        w.writerow(
            [
                "" if k is None else k,
                "" if t is None else repr(float(t)),
                ev.get("kind"),
                name,
                text or "",
                dumps_text(clean(rest)),
            ]
        )
    return Response(
        buf.getvalue(),
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="run-{run_id}-events.csv"'},
    )


@router.get("/runs/{run_id}/export", response_class=FileResponse)
def export_run(
    ctx: RunsDep,
    run_id: RunId,
    format: Annotated[
        str, Query(max_length=20, description="one of " + ", ".join(export.FORMATS))
    ] = "csv",
) -> Response:
    """The run as a file: ``csv`` (streamed), ``parquet``, ``mat`` or ``mcap``, with the units
    and the run's settings as metadata (``pam_control.runs.export``). A sync route: FastAPI runs it
    in its thread pool, so writing the file never blocks the event loop."""
    fmt = format.strip().lower()
    if fmt not in export.FORMATS:
        raise FieldError(
            "format",
            f"format {format!r} is not an export format (one of {', '.join(export.FORMATS)})",
            "query",
        )
    if fmt == "csv":
        return get_run_csv(ctx, run_id)
    fd, name = tempfile.mkstemp(prefix=f"pam-run-{run_id}-", suffix=export.suffix(fmt))
    os.close(fd)
    tmp = Path(name)
    try:
        with run_read_errors(ctx.db_path, run_id):
            export.export_run(ctx.db_path, run_id, fmt, tmp)
    except HTTPException:
        tmp.unlink(missing_ok=True)
        raise
    except export.ExportUnavailableError as exc:
        tmp.unlink(missing_ok=True)
        raise HTTPException(501, str(exc)) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return FileResponse(
        tmp,
        media_type=export.media_type(fmt),
        filename=f"run-{run_id}{export.suffix(fmt)}",
        background=BackgroundTask(tmp.unlink, missing_ok=True),
    )


def _columns_query(columns: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
    """The ``columns`` query (comma-separated) as a tuple; 422 naming the first that is not in
    ``allowed``, or an empty list."""
    cols = tuple(c.strip() for c in columns.split(",") if c.strip())
    bad = [c for c in cols if c not in allowed]
    if bad or not cols:
        raise FieldError(
            "columns",
            f"{bad[0] if bad else '(none)'!r} is not a trace column "
            f"(one or more of {', '.join(allowed)})",
            "query",
        )
    return cols


@router.get("/runs/{run_id}/samples")
def get_run_samples(
    ctx: RunsDep,
    run_id: RunId,
    offset: Annotated[int, Query(ge=0, le=2**62, description="first tick, from the run start")] = 0,
    limit: Annotated[int, Query(ge=1, le=100_000, description="rows [1, 100000]")] = 10_000,
    step: Annotated[int, Query(ge=1, le=100_000, description="keep every step-th tick")] = 1,
    columns: Annotated[
        str, Query(max_length=200, description="comma-separated trace columns")
    ] = "t,ref,theta,e,u",
) -> dict[str, Any]:
    """Part of a run's samples, column-wise like the stream (for overlaying a past run)."""
    cols = _columns_query(columns, TRACE_COLUMNS)
    con = _open(ctx)
    try:
        try:
            data = rundata.read_samples(con, run_id, offset, limit, step, cols)
        except rundata.RunNotFoundError:
            raise HTTPException(404, f"run {run_id} not found") from None
    finally:
        con.close()
    return {"run_id": run_id, "offset": offset, "step": step, **data}


@router.get("/runs/{run_id}/envelope")
def get_run_envelope(
    ctx: RunsDep,
    run_id: RunId,
    columns: Annotated[
        str, Query(max_length=200, description="comma-separated trace columns after k")
    ] = "ref,theta,e,u",
    buckets: Annotated[
        int,
        Query(
            ge=1,
            le=rundata.ENVELOPE_MAX_BUCKETS,
            description=f"equal buckets of ticks [1, {rundata.ENVELOPE_MAX_BUCKETS}]",
        ),
    ] = 1000,
    k_from: Annotated[
        int | None, Query(ge=0, le=2**62, description="first loop tick (default: the run's)")
    ] = None,
    k_to: Annotated[
        int | None, Query(ge=1, le=2**62, description="one past the last tick (default: run's)")
    ] = None,
) -> dict[str, Any]:
    """A run's samples as the min and max of each of ``buckets`` equal buckets of ticks.

    For drawing a long window (the dashboard's 10 min and whole run) smoothly: an hour is
    720,000 ticks, a chart a thousand pixels; each bucket keeps its extremes, so peaks survive
    (``every n-th tick`` would drop them). Computed with numpy over the stored chunks, read-only.
    """
    cols = _columns_query(columns, TRACE_COLUMNS[1:])  # k is each bucket's, not a column
    if k_from is not None and k_to is not None and k_to <= k_from:
        raise FieldError("k_to", f"must exceed k_from ({k_from}); got {k_to}", "query")
    con = _open(ctx)
    try:
        try:
            data = rundata.read_envelope(con, run_id, cols, buckets, k_from, k_to)
        except rundata.RunNotFoundError:
            raise HTTPException(404, f"run {run_id} not found") from None
    finally:
        con.close()
    return {"run_id": run_id, **data}


@router.delete("/runs/{run_id}", status_code=204)
def delete_run(ctx: RunsDep, run_id: RunId) -> Response:
    """Delete a run with its samples and events (not the one being recorded: 409)."""
    if ctx.store is not None:
        try:
            found = ctx.store.delete_run(run_id).result(60)
        except ValueError as exc:
            raise HTTPException(409, str(exc)) from None
        except TimeoutError:
            raise HTTPException(503, "the run writer is busy; try again") from None
    else:
        if not ctx.db_path.is_file():
            raise HTTPException(404, f"run {run_id} not found")
        con = sqlite3.connect(str(ctx.db_path), isolation_level=None)
        try:
            con.execute("PRAGMA busy_timeout=5000")
            found = RunStore._delete_runs(con, [run_id]) > 0
        finally:
            con.close()
    if not found:
        raise HTTPException(404, f"run {run_id} not found")
    return Response(status_code=204)


@router.patch(
    "/runs/{run_id}",
    responses={404: {"description": "no such run"}, 503: {"description": "the writer is busy"}},
)
async def patch_run(ctx: RunsDep, run_id: RunId, body: RunMetaIn) -> dict[str, Any]:
    """Set a run's ``label`` (one line, at most 80 characters) and/or ``notes`` (at most 4000);
    null or "" clears one. Also the run being recorded. The reply: ``{"id", "label", "notes"}``
    as stored. Nothing else of the run changes."""
    changes = body.changes()
    if ctx.store is not None:
        try:
            out = await asyncio.wait_for(
                asyncio.wrap_future(ctx.store.set_meta(run_id, changes)), 60
            )
        except LookupError:
            raise HTTPException(404, f"run {run_id} not found") from None
        except TimeoutError:
            raise HTTPException(503, "the run writer is busy; try again") from None
        return dict(out)
    # Not recording: nobody else writes the file; one short transaction of our own.
    if not ctx.db_path.is_file():
        raise HTTPException(404, f"run {run_id} not found")

    def _write() -> dict[str, Any]:
        con = sqlite3.connect(str(ctx.db_path), isolation_level=None)
        try:
            con.execute("PRAGMA busy_timeout=5000")
            check_readable(con, ctx.db_path)
            con.execute("BEGIN IMMEDIATE")
            try:
                res = write_meta(con, run_id, changes)
                con.execute("COMMIT")
            except BaseException:
                con.execute("ROLLBACK")
                raise
            return res
        finally:
            con.close()

    try:
        return await asyncio.to_thread(_write)
    except LookupError:
        raise HTTPException(404, f"run {run_id} not found") from None
    except SchemaError as exc:
        raise HTTPException(503, str(exc)) from None
