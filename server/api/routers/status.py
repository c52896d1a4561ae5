"""``GET /api/status``: run state, plant, settings, loop timing, alarms, clients, link."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from pam_control.plants.registry import PLANT_NOISE_DEG
from server.api.deps import HubDep
from server.jsonenc import JsonResponse

router = APIRouter(prefix="/api", tags=["status"])


@router.get("/status")
async def get_status(hub: HubDep, request: Request) -> JsonResponse:
    """Everything the dashboard's header shows (see docs/server.md for the fields)."""
    body: dict[str, Any] = dict(hub.status())
    body["plant_noise_deg"] = _plant_noise_deg(body.get("plant"), request)
    archiver = getattr(request.app.state, "archiver", None)
    if archiver is not None:  # serve --archive: how the lab archive is doing
        body["archive"] = archiver.state()
    listener = getattr(request.app.state, "estop_listener", None)
    if listener is not None and not listener.alive:
        body["alarms"] = [*(body.get("alarms") or []), _estop_port_alarm(listener, body)]
    return JsonResponse(body)


def _estop_port_alarm(listener: Any, body: dict[str, Any]) -> dict[str, Any]:
    """The alarm for an e-stop port whose thread ended (its socket is closed: connects fail)."""
    why = listener.failure or "its thread ended"
    return {
        "id": 0,
        "source": "estop-port",
        "reason": f"the e-stop port {listener.port} is down ({why}); "
        "E-STOP goes through the main port only",
        "k": body.get("k"),
        "t": body.get("t"),
    }


def _plant_noise_deg(plant: object, request: Request) -> float | None:
    """The simulated plant's potentiometer noise (deg, 1 sigma); None for a real rig.

    The plant object's own figure where this process holds it; else (the loop in its own
    process) what the settings built it with.
    """
    service = getattr(request.app.state, "service", None)
    own = getattr(getattr(service, "plant", None), "noise_std_deg", None)
    if isinstance(own, int | float):
        return float(own)
    if not isinstance(plant, str) or plant not in PLANT_NOISE_DEG:
        return None
    settings = getattr(request.app.state, "settings", None)
    given = getattr(settings, "plant_noise_deg", None)
    return PLANT_NOISE_DEG[plant] if given is None else float(given)
