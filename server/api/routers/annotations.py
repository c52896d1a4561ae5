"""``POST /api/annotations``: a note in the record, at the current tick or a chosen time.

A note is an ``annotation`` event of the run it is about, with ``text`` and ``by`` (who wrote
it), so it shows wherever events show: the live charts' markers, ``/api/runs/{id}``'s events,
the run view, and the exports that carry events (Parquet, MATLAB, MCAP; the trace CSV has no
events: ``/api/runs/{id}/events.csv`` lists them).

- The run in progress: through the loop, as a command (:class:`~server.port.commands.Annotate`)
  at the next tick boundary; ``k`` defaults to that boundary's tick and must lie in the run.
- A recorded run: ``run_id`` with ``t`` (run time, s) or ``k``, or ``k`` alone (the newest
  recorded run holding that tick): appended to its events in the run database by the writer.

A note changes the record, so it is the operator's (a viewer's POST is a 403) and the control
lock's like any change (docs/server.md, "Annotations").
"""

from __future__ import annotations

import asyncio
import sqlite3
from typing import Any

from fastapi import APIRouter, HTTPException, Request

from server.api.errors import FieldError
from server.api.schemas import AnnotationIn
from server.jsonenc import clean
from server.port.commands import Annotate, check_annotation_text
from server.runs.context import RunsContext, RunsDep
from server.runs.storage import add_annotation

router = APIRouter(prefix="/api", tags=["runs"])

_FIELDS = ("run_id", "t", "k", "text")


def _split(exc: ValueError) -> tuple[str, str]:
    """``(field, message)`` of a ValueError whose message starts with ``field:``."""
    head, sep, rest = str(exc).partition(":")
    if sep and head.strip() in _FIELDS:
        return head.strip(), rest.strip()
    return "k", str(exc)


def _field_error(exc: ValueError) -> FieldError:
    """A ValueError whose message starts with ``field:`` as a 422 naming that field."""
    return FieldError(*_split(exc))


def _by(request: Request) -> dict[str, str] | None:
    actor = request.scope.get("state", {}).get("actor")
    return actor.to_dict() if actor is not None else None


async def _to_recorded(ctx: RunsContext, body: AnnotationIn, by: dict[str, str] | None) -> Any:
    """The note in a recorded run: the writer's, or one short transaction when not recording."""
    where: dict[str, Any] = {"run_id": body.run_id, "t": body.t, "k": body.k, "by": by}
    if ctx.store is not None:
        fut = ctx.store.add_annotation(body.text, **where)
        try:
            return await asyncio.wait_for(asyncio.wrap_future(fut), 60)
        except TimeoutError:
            raise HTTPException(503, "the run writer is busy; try again") from None
    if not ctx.db_path.is_file():
        raise FieldError("run_id", f"no recorded run: no run database at {ctx.db_path}")

    def _write() -> dict[str, Any]:
        con = sqlite3.connect(str(ctx.db_path), isolation_level=None)
        try:
            con.execute("PRAGMA busy_timeout=5000")
            con.execute("BEGIN IMMEDIATE")
            try:
                out = add_annotation(con, body.text, **where)
                con.execute("COMMIT")
            except BaseException:
                con.execute("ROLLBACK")
                raise
            return out
        finally:
            con.close()

    return await asyncio.to_thread(_write)


@router.post(
    "/annotations",
    responses={422: {"description": "empty or long text; a time outside every run"}},
)
async def annotate(request: Request, ctx: RunsDep, body: AnnotationIn) -> dict[str, Any]:
    """Add a note (``text``, 1 to 500 characters) to a run's record.

    Without ``run_id``: the run in progress, at tick ``k`` (default: the next tick boundary);
    a ``k`` outside it goes to the newest recorded run holding that tick. With ``run_id``: that
    recorded run, at ``t`` (run time, s) or ``k``. The reply is the stored event (``kind``
    ``annotation``, ``k``, ``t``, ``text``, ``by``) with ``run_id`` (the database's, or null for
    the live run before its row is known) and ``live`` (true: the loop took it).
    """
    try:
        check_annotation_text(body.text)
    except ValueError as exc:
        raise _field_error(exc) from None
    if body.t is not None and body.run_id is None:
        raise FieldError("t", "a run time needs run_id (the live run takes k)")
    if body.t is not None and body.k is not None:
        raise FieldError("t", "give t or k, not both")
    by = _by(request)
    if body.run_id is None:
        port = ctx.service
        if port is None:
            raise HTTPException(503, "the control loop is not available")
        try:
            applied = await port.send(Annotate(body.text, body.k))
        except ValueError as exc:
            if body.k is None:  # no run in progress and no tick to find a recorded run by
                raise _field_error(exc) from None
            live_error = exc
        else:
            ev = dict(applied.value)
            store = ctx.store
            return clean({**ev, "run_id": store.current_run_id if store else None, "live": True})
        try:
            out = await _to_recorded(ctx, body, by)
        except ValueError as exc:
            field, msg = _split(exc)
            raise FieldError(field, f"{_split(live_error)[1]}; {msg}") from None
        return clean({**out, "live": False})
    try:
        out = await _to_recorded(ctx, body, by)
    except ValueError as exc:
        raise _field_error(exc) from None
    return clean({**out, "live": False})
