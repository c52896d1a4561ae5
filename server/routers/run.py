"""Run control: ``POST /api/start``, ``/api/stop``, ``/api/reset``, ``/api/estop``."""

from __future__ import annotations

from fastapi import APIRouter

from ..deps import ServiceDep
from ..loop_service import Applied, LoopService
from ..schemas import CommandOut

router = APIRouter(prefix="/api", tags=["run"])


def _reply(service: LoopService, applied: Applied) -> CommandOut:
    changed = bool(applied.value.get("changed", True)) if isinstance(applied.value, dict) else True
    return CommandOut(k=applied.k, state=service.state, changed=changed, run_id=service.run_id)


@router.post("/start", responses={409: {"description": "the plant has a fault"}})
async def start(service: ServiceDep) -> CommandOut:
    """Start a run, bumpless: the law from the command applied, the reference from its t = 0
    ramped in from the measured angle (``start_ramp_s``); clears alarms."""
    return _reply(service, await service.start())


@router.post("/stop")
async def stop(service: ServiceDep) -> CommandOut:
    """Stop the run: hold (the valves keep the last command, so a load stays where it is)."""
    return _reply(service, await service.stop())


@router.post("/reset")
async def reset(service: ServiceDep) -> CommandOut:
    """Stop, return plant and controller to rest, clear alarms (stays stopped)."""
    return _reply(service, await service.reset())


@router.post("/estop")
async def estop(service: ServiceDep) -> CommandOut:
    """E-stop: the e-stop's safe state (``GET /api/safety``: hold by default) at the next tick
    boundary, alarm; only start resumes. An e-stop in a safe state keeps its command."""
    return _reply(service, await service.estop())
