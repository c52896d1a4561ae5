"""The control lock: who drives, taking over, letting go (``/api/control``).

See :mod:`server.api.access`. ``GET`` tells anyone (viewers too) who holds the lock; ``take`` and
``release`` are the operator's. A take-over is recorded: the lock's listeners put a
``control`` event in the loop's record (:func:`server.api.app.create_app` wires them).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from server.api.access import Actor, ControlLock
from server.api.tls import insecure_warning
from server.settings import Settings

router = APIRouter(prefix="/api", tags=["control"])


def _lock(request: Request) -> ControlLock:
    lock: ControlLock = request.app.state.control_lock
    return lock


def _actor(request: Request) -> Actor:
    actor: Actor = request.scope["state"]["actor"]
    return actor


@router.get("/control")
async def control(request: Request) -> dict[str, Any]:
    """The lock and the access settings.

    ``enabled``, ``idle_limit_s``, ``holder`` (or null), ``you`` (role, session, name),
    ``you_hold``; ``viewers`` (a viewer token is set), ``viewer_estop``; ``tls`` with the
    certificate's ``fingerprint_sha256``; ``warning``: the clear-text-token warning, or null.
    """
    settings: Settings = request.app.state.settings
    fp = request.app.state.tls_fingerprint if settings.tls else None
    return {
        **_lock(request).snapshot(_actor(request)),
        "viewers": settings.viewer_token is not None,
        "viewer_estop": settings.viewer_estop,
        "tls": {"enabled": settings.tls, "fingerprint_sha256": fp},
        "warning": insecure_warning(settings),
    }


@router.post("/control/take")
async def take(request: Request) -> dict[str, Any]:
    """Take the lock, over whoever holds it (recorded); the reply names the previous holder."""
    actor = _actor(request)  # a viewer never gets here: the middleware's 403
    lock = _lock(request)
    previous = lock.take(actor)
    return {**lock.snapshot(actor), "previous": previous}


@router.post("/control/release", response_model=None)
async def release(request: Request) -> dict[str, Any] | JSONResponse:
    """Let the lock go (a 409 when this session does not hold it)."""
    actor = _actor(request)
    lock = _lock(request)
    if not lock.release(actor):
        return JSONResponse(
            {"detail": "control lock: this session does not hold it", **lock.snapshot(actor)}, 409
        )
    return lock.snapshot(actor)
