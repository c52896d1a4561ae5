"""``GET /api/status``: run state, plant, settings, loop timing, alarms, clients, link."""

from __future__ import annotations

from fastapi import APIRouter

from ..deps import HubDep
from ..jsonenc import JsonResponse

router = APIRouter(prefix="/api", tags=["status"])


@router.get("/status")
async def get_status(hub: HubDep) -> JsonResponse:
    """Everything the dashboard's header shows (see docs/server.md for the fields)."""
    return JsonResponse(hub.status())
