"""What the run, model and identify routes share (``app.state.runs``), and the lifespan making it.

:class:`RunsContext` holds the run database's path, its writer and the loop service's listener
feeding it (when recording is on), the loop's port (:class:`~server.port.port.LoopPort`, the
loop in this process or in its own), the known uncertainty of design
models, and the state of the identification run. :func:`lifespan` is entered by the
app's lifespan once the loop service exists (:mod:`server.api.app`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import Depends, FastAPI, HTTPException, Request

from pam_control.model import PAPER_MODEL, PAPER_MODEL_STD
from pam_control.runs import data as rundata
from server.jsonenc import clean
from server.port.commands import RaiseAlarm
from server.port.port import Listener, LoopPort
from server.port.recorder import RunIds, RunWriter
from server.runs.storage import Retention, RunStore, ServiceRecorder
from server.settings import Settings

__all__ = [
    "IdentifyJob",
    "RunsContext",
    "RunsDep",
    "RunsService",
    "lifespan",
    "make_runs_context",
    "require_service",
]

log = logging.getLogger("pam_control.server.runs")


#: What the runs, model and identify routes use of the loop: its port.
RunsService = LoopPort


@dataclass
class IdentifyJob:
    """The current or last identification run (``GET /api/identify``)."""

    state: Literal["idle", "running", "done", "failed"] = "idle"
    request: dict[str, Any] = field(default_factory=dict)
    k_start: int | None = None
    n: int | None = None
    run_id: int | None = None
    result: dict[str, Any] | None = None
    error: str | None = None
    started_at: float | None = None
    task: asyncio.Task[dict[str, Any]] | None = None

    def view(self) -> dict[str, Any]:
        """The reply body: state, request, k_start, n, run_id, error, result.

        Once done, the result's ``fit``, ``models``, ``recommended`` and ``applied`` are also at
        the top level, as docs/runs.md gives the reply (``result`` keeps them for older clients).
        """
        body: dict[str, Any] = {
            "state": self.state,
            "request": self.request,
            "k_start": self.k_start,
            "n": self.n,
            "run_id": self.run_id,
            "error": self.error,
            "result": self.result,
        }
        if isinstance(self.result, dict):
            for key in ("fit", "models", "recommended", "applied"):
                if key in self.result:
                    body[key] = self.result[key]
        out: dict[str, Any] = clean(body)
        return out


@dataclass
class RunsContext:
    """What the runs, model and identify routes need; ``app.state.runs``.

    Attributes
    ----------
    db_path : Path
        The run database.
    store : RunWriter or None
        The writer (:mod:`server.port.recorder`): a :class:`RunStore` in this process, or the
        loop process's, reached by commands. None when recording is off: the routes then only
        read.
    recorder : RunIds or None
        The run ids of the loop service's listener feeding ``store``.
    service : RunsService or None
        The loop service (for ``/api/model`` and identification).
    model_info : dict
        Known uncertainty of models by coefficients: ``(a, b) -> {"a_std", "b_std", ...}``.
    identify : IdentifyJob
        The current or last identification run.
    listener : Listener or None
        What :func:`make_runs_context` registered on the loop service (removed at shutdown).
    """

    db_path: Path
    store: RunWriter | None = None
    recorder: RunIds | None = None
    service: RunsService | None = None
    model_info: dict[tuple[tuple[float, ...], tuple[float, ...]], dict[str, Any]] = field(
        default_factory=dict
    )
    identify: IdentifyJob = field(default_factory=IdentifyJob)
    listener: Listener | None = None

    def __post_init__(self) -> None:
        self.model_info[(PAPER_MODEL.a, PAPER_MODEL.b)] = {
            "a_std": list(PAPER_MODEL_STD.a),
            "b_std": list(PAPER_MODEL_STD.b),
            "std_source": "Table I of the paper (one standard error)",
        }


def make_runs_context(
    db_path: str | Path | None,
    service: RunsService | None = None,
    record: bool = True,
    **store_kw: Any,
) -> RunsContext:
    """Create the context; with ``record``, open the store and register its listener.

    Call :meth:`RunStore.close` on ``ctx.store`` at shutdown (after the loop has stopped, so the
    shutdown event has been recorded).
    """
    path = rundata.resolve_db_path(None if db_path is None else str(db_path))
    ctx = RunsContext(path, service=service)
    if record:
        Ts = float(service.Ts) if service is not None else 0.005
        alarm = store_kw.pop("on_alarm", None)
        stats = getattr(service, "stats", None)
        if stats is not None and "skipped_fn" not in store_kw:
            # the loop's skipped deadlines (an int read): the recorder flags them in the run
            store_kw["skipped_fn"] = lambda: int(stats.ticks_skipped)
        store = RunStore(path, Ts=Ts, on_alarm=alarm, **store_kw).open()
        recorder = ServiceRecorder(store, Ts)
        ctx.store, ctx.recorder = store, recorder
        if service is not None:
            service.add_listener(recorder)
            ctx.listener = recorder
    return ctx


def _runs(request: Request) -> RunsContext:
    ctx: RunsContext | None = getattr(request.app.state, "runs", None)
    if ctx is None:
        raise HTTPException(503, "run storage is not configured on this server")
    return ctx


#: The app's :class:`RunsContext` (503 when run storage is not configured).
RunsDep = Annotated[RunsContext, Depends(_runs)]


async def wait_db_run_id(recorder: Any, svc_run: int, timeout_s: float = 5.0) -> int | None:
    """The database id of the service's run ``svc_run`` once the recorder has opened it.

    The recorder sees a run's start event when the hub next pumps (within a frame), so this
    polls its ``db_ids`` every 10 ms for up to ``timeout_s``; None if the run was not opened in
    that time or the database refused it (the recorder's alarm says why; at once, then).
    """
    for _ in range(max(1, round(timeout_s / 0.01))):
        fut = recorder.db_ids.get(svc_run)
        if fut is not None and fut.done():
            break
        await asyncio.sleep(0.01)
    fut = recorder.db_ids.get(svc_run)
    if fut is None or not fut.done() or fut.exception() is not None:
        return None
    value = fut.result()
    return None if value is None else int(value)


def require_service(ctx: RunsContext) -> RunsService:
    """``ctx.service``, or 503 when this server has no control loop."""
    if ctx.service is None:
        raise HTTPException(503, "no control loop on this server")
    return ctx.service


@contextlib.asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Entered by the app's lifespan once the loop service exists, before the first tick.

    Opens the run store when recording is on (``settings.record``, default True), registers the
    recorder as the service's listener, and puts the :class:`RunsContext` in ``app.state.runs``.
    On exit (after the last tick and the final delivery of events, so a run ended by shutdown is
    stored as such) it closes the store.
    """
    # The archiver stops after the store closes: its last look takes the run shutdown ended.
    async with _archiving(app), _recording(app):
        yield


@contextlib.asynccontextmanager
async def _archiving(app: FastAPI) -> AsyncIterator[None]:
    """``serve --archive DIR|URL``: the archiver thread (server/runs/archiver.py) while it runs."""
    settings: Settings = app.state.settings
    if settings.archive is None:
        yield
        return
    from pam_control.runs.archive import default_rig_name
    from server.runs.archiver import Archiver

    db = rundata.resolve_db_path(None if settings.db is None else str(settings.db))
    arch = Archiver(
        db,
        settings.archive,
        settings.rig_name or default_rig_name(),
        options=settings.archive_options,
    ).start()
    app.state.archiver = arch
    try:
        yield
    finally:
        await asyncio.to_thread(arch.stop)


@contextlib.asynccontextmanager
async def _recording(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    service: RunsService = app.state.service
    remote_runs = getattr(service, "runs_context", None)
    if callable(remote_runs):  # the loop process records the runs (server/loop/remote.py)
        app.state.runs = remote_runs()
        yield
        return
    loop = asyncio.get_running_loop()

    def on_alarm(message: str) -> None:
        # From the writer thread: the alarm is raised on the loop at a tick boundary, like any
        # other change, so it reaches /api/status, every client and the run's events.
        def _submit() -> None:
            if getattr(service, "_accepting", True):
                task = loop.create_task(service.send(RaiseAlarm("recording", message)))
                task.add_done_callback(lambda t: t.cancelled() or t.exception())

        with contextlib.suppress(RuntimeError):  # the event loop has closed
            loop.call_soon_threadsafe(_submit)

    def on_loss(message: str) -> None:
        # The count grew (writer thread): the active recording alarm follows it.
        def _submit() -> None:
            if getattr(service, "_accepting", True):
                cmd = RaiseAlarm("recording", message, update=True)
                task = loop.create_task(service.send(cmd))
                task.add_done_callback(lambda t: t.cancelled() or t.exception())

        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(_submit)

    max_mb = settings.retention_max_mb
    days = settings.retention_days
    retention = Retention(
        max_bytes=None if max_mb is None else int(max_mb * 1024 * 1024),
        max_age_s=None if days is None else float(days) * 86400.0,
    )
    ctx = await asyncio.to_thread(
        make_runs_context,
        settings.db,
        service,
        settings.record,
        retention=retention,
        on_alarm=on_alarm,
        on_loss=on_loss,
    )
    app.state.runs = ctx
    if ctx.store is not None:
        log.info("recording runs to %s", ctx.db_path)
    try:
        yield
    finally:
        if ctx.listener is not None:
            service.remove_listener(ctx.listener)
        if ctx.store is not None:
            await asyncio.to_thread(ctx.store.close)
