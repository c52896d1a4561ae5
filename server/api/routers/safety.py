"""``GET/PUT /api/safety``: the safe state per cause, the e-stop's mode, the ramps.

The policy (:class:`pam_control.loop.SafePolicy`): an e-stop applies the configured mode
(``hold`` by default); a stop, a plant fault and a bad measurement hold; theta beyond its limit,
a diverging command and a loop error ramp to P0 over ``ramp_s``. ``start_ramp_s`` is how long a
start ramps the reference in from the measured angle (0: no ramp). A PUT applies at the next
tick boundary and emits a ``safety`` event.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from server.api.deps import PortDep
from server.api.errors import FieldError
from server.api.schemas import SafetyIn, SafetyOut
from server.port.commands import SetSafety

__all__ = ["router"]

router = APIRouter(prefix="/api", tags=["safety"])


@router.get("/safety")
async def get_safety(service: PortDep) -> SafetyOut:
    """The policy in force and the safe state now (``active``; null while running)."""
    return SafetyOut.model_validate(service.status().safety)


@router.put("/safety")
async def put_safety(body: SafetyIn, service: PortDep) -> SafetyOut:
    """Change any of ``estop``, ``ramp_s`` (s), ``start_ramp_s`` (s); ``k``: the first tick.

    A safe state already in force keeps its command; the new policy applies from the next entry.
    """
    try:
        applied = await service.send(SetSafety(body.changes()))
    except ValueError as exc:  # bounds narrower than the schema's (none today)
        field = str(exc).split(" ", 1)[0]
        raise FieldError(field, str(exc)) from exc
    out: dict[str, Any] = {**applied.value, "k": applied.k}
    return SafetyOut.model_validate(out)
