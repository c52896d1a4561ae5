"""``GET /api/loop``, ``POST /api/loop/restart``: where the loop runs; a restart after it died.

With the loop in its own process (:mod:`server.loop.remote`) the restart is the operator's decision:
a loop process that died did so for a reason (killed, out of memory, a bug), a real rig has
meanwhile gone to its own safe state (its command timeout), and a new loop process starts in the
safe state with an alarm, so only an explicit start drives the valves again. While the loop is
down, ``/api/status`` and every command answer 503 with the reason (:func:`install`).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, FastAPI, Request

from server.jsonenc import JsonResponse
from server.loop.wire import LoopUnavailableError
from server.port.port import LoopPort

__all__ = ["install", "router"]

router = APIRouter(prefix="/api", tags=["loop"])


def _port(request: Request) -> LoopPort:
    port: LoopPort = request.app.state.service
    return port


@router.get("/loop")
async def get_loop(request: Request) -> dict[str, Any]:
    """Where the loop runs (``process`` or ``thread``), whether it is alive, and why not."""
    info: dict[str, Any] = _port(request).info()
    listener = getattr(request.app.state, "estop_listener", None)
    info["estop_port"] = None if listener is None else listener.info()
    info["foxglove"] = _foxglove(request)
    return info


def _foxglove(request: Request) -> dict[str, Any] | None:
    bridge = getattr(request.app.state, "foxglove", None)
    return None if bridge is None else dict(bridge.status())


@router.post(
    "/loop/restart",
    responses={
        409: {"description": "the loop process is running, or the loop runs in this process"},
        503: {"description": "the server is shutting down, or the new process did not start"},
    },
)
async def restart_loop(request: Request) -> dict[str, Any]:
    """Start a new loop process after one died; it continues k in the safe state, with an alarm."""
    try:
        info: dict[str, Any] = await _port(request).restart()
    except RuntimeError as exc:  # LoopStartError
        raise LoopUnavailableError(str(exc)) from exc
    return info


def install(app: FastAPI) -> None:
    """Add the routes and the 503 reply for :class:`~server.loop.wire.LoopUnavailableError`."""

    @app.exception_handler(LoopUnavailableError)
    async def _down(_request: Request, exc: LoopUnavailableError) -> JsonResponse:
        body = {"message": str(exc), "detail": exc.reason, **exc.body}
        return JsonResponse(body, status_code=503, headers={"Retry-After": "1"})

    app.include_router(router)
