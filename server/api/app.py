"""The FastAPI application factory: ``create_app(settings)``.

The lifespan owns every background task: it makes the plant (unless one is given), the
controller and the :class:`~server.loop.core.LoopService`, the :class:`~server.loop.hub.Hub`, enters
the run storage's lifespan (:mod:`server.runs.context`: the run store and its recorder), starts
the hub's pump and the loop's timing, and after ``yield`` stops them in the reverse order so the
last events (a run ended by ``shutdown``) still reach the listeners. Nothing runs at import time.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import inspect
import logging
import os
import sys
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from pam_control import __version__
from pam_control.plants.base import Plant
from server.api.access import Actor, ControlLock
from server.api.errors import field_bounds, install_error_handlers
from server.api.estop_port import EstopListener
from server.api.routers import ROUTERS, RUNS_ROUTERS
from server.api.routers.commission import CommissionRequest
from server.api.routers.docs import router as docs_router
from server.api.routers.loop import install as install_loop_api
from server.api.schemas import LoadIn, PresetIn, ReferenceIn, SafetyIn
from server.api.security import SecurityMiddleware
from server.api.tls import fingerprint_sha256
from server.loop.build import (
    PaperStartError,
    build_service,
    check_initial_controller,
    initial_controller,
)
from server.loop.hub import Hub
from server.loop.remote import loop_process_enabled, start_loop_process
from server.port.commands import Emit, Start
from server.port.port import LoopPort
from server.rig.plants import make_live_plant
from server.runs.context import lifespan as runs_lifespan
from server.settings import Settings

__all__ = [
    "PaperStartError",
    "build_service",
    "check_initial_controller",
    "create_app",
    "initial_controller",
]

log = logging.getLogger("pam_control.server")


async def _call_optional(fn: Callable[[], Awaitable[None] | None] | None) -> None:
    """Call a plant's ``start`` or ``close`` (None: no plant here), awaiting a coroutine's."""
    if fn is None:
        return
    result = fn()
    if inspect.isawaitable(result):
        await result


def _estop_listener(
    settings: Settings, service: LoopPort, in_process: bool
) -> EstopListener | None:
    """The dedicated e-stop port (server/api/estop_port.py), started; None where there is none.

    Only with the loop in its own process and real timing: the listener reaches the loop
    through the shared e-stop counter. A port that cannot be had is logged; the dashboard then
    uses ``POST /api/estop`` on the main port.
    """
    if in_process or not settings.estop_listener or settings.timing != "thread":
        return None
    try:
        listener = EstopListener(settings, service.estop_direct, main_port=settings.port or None)
    except OSError as exc:
        log.error("e-stop port not opened (%s): the e-stop goes through the main port", exc)
        return None
    listener.start()
    log.info("e-stop port %d (POST /api/estop, outside the event loop)", listener.port)
    return listener


def _foxglove_bridge(settings: Settings, service: LoopPort) -> Any:
    """The Foxglove live stream (server/api/foxglove.py) as a hub listener; None when off."""
    if settings.foxglove_port is None:
        return None
    from server.api.foxglove import FoxgloveBridge

    try:
        bridge = FoxgloveBridge(settings.host, settings.foxglove_port, float(service.Ts))
    except (OSError, RuntimeError) as exc:  # asked for, so said loudly; the loop runs on
        log.error("foxglove stream not started: %s", exc)
        return None
    service.add_listener(bridge)
    log.info("foxglove stream on ws://%s:%d", settings.host, bridge.port)
    return bridge


def _record_control_changes(lock: ControlLock, port: LoopPort) -> Callable[[], None]:
    """Put every take, take-over, release and lapse of the control lock in the loop's record
    (a ``control`` event, stamped ``by`` the session that caused it); the unhook."""
    pending: set[asyncio.Task[Any]] = set()

    def on_change(kind: str, actor: Actor, previous: dict[str, Any] | None) -> None:
        prev = None if previous is None else {k: previous[k] for k in ("role", "session", "name")}
        cmd = Emit("control", {"action": kind, "holder": actor.to_dict(), "previous": prev})
        task = asyncio.get_running_loop().create_task(port.send(cmd))
        pending.add(task)
        task.add_done_callback(_forget)

    def _forget(task: asyncio.Task[Any]) -> None:
        pending.discard(task)
        if not task.cancelled() and task.exception() is not None:  # the record's, not the lock's
            log.warning("control event not recorded: %s", task.exception())

    lock.listeners.append(on_change)
    return lambda: lock.listeners.remove(on_change)


def create_app(settings: Settings | None = None, *, plant: Plant | None = None) -> FastAPI:
    """Make the app.

    Parameters
    ----------
    settings : Settings, optional
        Defaults to ``Settings()`` (the ``PAM_`` environment).
    plant : Plant, optional
        Use this plant instead of ``make_live_plant(settings)`` (the CLI makes it first so a bad
        ``--plant`` fails before the server starts; tests inject one).

    Returns
    -------
    FastAPI
        With ``app.state.settings``; ``app.state.service`` and ``app.state.hub`` exist while the
        lifespan runs.
    """
    settings = settings if settings is not None else Settings()
    in_process = not loop_process_enabled(settings, plant)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service: LoopPort
        the_plant: Plant | None
        if in_process:
            the_plant = plant if plant is not None else make_live_plant(settings)
            service = build_service(settings, the_plant)
        else:  # the loop process builds its own plant and service (server/loop/remote.py)
            the_plant = None
            service = await start_loop_process(settings)
        hub = Hub(service, settings.ws_frame_hz, settings.ws_queue_s, settings.history_s)
        app.state.service = service
        app.state.hub = hub
        app.state.estop_listener = listener = _estop_listener(settings, service, in_process)
        app.state.foxglove = foxglove = _foxglove_bridge(settings, service)
        old_switch = sys.getswitchinterval()
        await _call_optional(the_plant.start if the_plant is not None else None)
        try:
            async with runs_lifespan(app):
                hub.status()  # warm the status path (numpy percentiles) before the first tick
                if settings.gc_freeze:
                    # Everything alive now (modules, app, plant) leaves the collector's view, so
                    # the rare full collections no longer walk it: no multi-ms pauses later.
                    # Before the first tick: the collection itself takes tens of ms.
                    gc.collect()
                    gc.freeze()
                if settings.nice is not None:
                    try:
                        os.setpriority(os.PRIO_PROCESS, 0, settings.nice)
                    except OSError as exc:
                        log.warning("nice %d not applied: %s", settings.nice, exc)
                pump = asyncio.create_task(hub.run(), name="pam-hub")
                if settings.switch_interval_ms is not None and settings.timing == "thread":
                    # A woken timing thread waits at most this long for the GIL (default 5 ms).
                    sys.setswitchinterval(settings.switch_interval_ms / 1e3)
                service.start_ticking()
                if settings.autostart:
                    await service.send(Start())
                unhook = _record_control_changes(app.state.control_lock, service)
                try:
                    yield
                finally:
                    unhook()
                    commission = getattr(app.state, "commission", None)  # a running job ends
                    if commission is not None:
                        await commission.close()
                    await service.shutdown()
                    pump.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await pump
                    hub.pump()  # the final events (run ended by shutdown) to the listeners
                    for q in list(hub.clients):
                        hub.disconnect(q)
        finally:
            tune_jobs = getattr(app.state, "tune", None)  # a running tune's process, stopped
            if tune_jobs is not None:
                await asyncio.to_thread(tune_jobs.close)
            if listener is not None:
                listener.close()
            if foxglove is not None:
                service.remove_listener(foxglove)
                foxglove.close()
            sys.setswitchinterval(old_switch)
            if not in_process:
                await service.shutdown()  # idempotent; stops the loop process on a failed start
            await _call_optional(the_plant.close if the_plant is not None else None)

    app = FastAPI(
        title="pam-control",
        version=__version__,
        description="Live control of a pneumatic-muscle joint: a 200 Hz loop running any "
        "controller kind of the registry (asmc, smc, asmc_hw, pid2dof), REST for the controller "
        "and its presets, reference, load and safe states, and a WebSocket stream (/ws). See "
        "docs/server.md.",
        lifespan=lifespan,
        docs_url=None,  # /docs and /redoc: server/api/routers/docs.py, from web/vendor/, no CDN
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.control_lock = lock = ControlLock(settings.lock_enabled, settings.control_lock_idle_s)
    app.state.tls_fingerprint = fingerprint_sha256(settings.tls_cert) if settings.tls_cert else None
    install_error_handlers(
        app, field_bounds([ReferenceIn, LoadIn, SafetyIn, PresetIn, CommissionRequest])
    )
    for r in ROUTERS:
        app.include_router(r)
    app.include_router(docs_router)
    install_loop_api(app)
    for r in RUNS_ROUTERS:
        app.include_router(r)
    if settings.web_dir.is_dir():
        # Last, so every route above wins; serves the dashboard's other files (JS, CSS, vendor).
        app.mount("/", StaticFiles(directory=settings.web_dir), name="web")
    app.add_middleware(SecurityMiddleware, settings=settings, lock=lock)
    return app
