"""Run control: ``POST /api/start``, ``/api/stop``, ``/api/reset``, ``/api/estop``."""

from __future__ import annotations

import asyncio
import logging
from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException, Request

from server.api.deps import PortDep
from server.api.schemas import CommandOut, ResetOut, StartIn, StartOut
from server.port.commands import Applied, EStop, Reset, RunReply, Start, Stop

__all__ = ["RESET_CLEARS", "RESET_KEEPS", "router"]

router = APIRouter(prefix="/api", tags=["run"])
log = logging.getLogger("pam_control.server.run")

# What the loop does for a Reset command (server/loop/core.py), said once for the reply and the
# dashboard; tests/test_presets_api.py checks each line against the server's own replies.
#: What a reset leaves as it was. Each line: a short name, then details in brackets.
RESET_KEEPS: tuple[str, ...] = (
    "controller settings and preset (kind, mode, gains; the preset they came from)",
    "design model (the controller's ARX model)",
    "safety settings (e-stop safe state, ramp_s, start_ramp_s)",
    "reference (restarted at its own t = 0)",
    "load on a real rig (recorded, not applied)",
    "tick counter and recorded runs (k goes on; no run is deleted)",
)
#: What a reset puts back to rest or clears. Each line: a short name, then details in brackets.
RESET_CLEARS: tuple[str, ...] = (
    "run in progress (ended: stopped, reason reset)",
    "controller state (estimates, integrator, observer, last command)",
    "simulated plant's state and load (at rest; the start-up load)",
    "alarms",
    "safe state (vent: u = 0, both muscles at P0; the loop stays stopped)",
)


def _reply(applied: Applied[RunReply]) -> CommandOut:
    """The reply of run control: the state and run right after the command, from its answer."""
    v = applied.value
    return CommandOut(k=applied.k, state=v["state"], changed=v["changed"], run_id=v["run_id"])


def _recording(request: Request) -> tuple[Any, Any]:
    ctx = getattr(request.app.state, "runs", None)
    return (None, None) if ctx is None else (ctx.recorder, ctx.store)


#: How long a start with a label waits for the recorder to have stored it (s). The reply never
#: waits longer on the disk: the label is written in order with the run when the writer gets to
#: it, and ``db_run_id`` is then null (``GET /api/status``'s ``run_id`` and the runs list have it).
LABEL_WAIT_S = 0.25


def _known_db_id(rec: Any, svc_run: int) -> int | None:
    fut = rec.db_ids.get(svc_run)
    if fut is None or not fut.done() or fut.exception() is not None:
        return None
    value = fut.result()
    return None if value is None else int(value)


async def _label_run(request: Request, svc_run: int, label: str | None) -> int | None:
    """Store ``label`` on the service's run ``svc_run`` through the recorder; its db id or None.

    Never waits on the database more than :data:`LABEL_WAIT_S`: a recorder that cannot write
    (a full disk, a locked file) must not hold the start's answer. The run is started and
    controlled either way; a refused run's alarm says why its id is null.
    """
    rec, store = _recording(request)
    if rec is None or store is None:
        return None
    # The recorder sees the run's start event when the hub next pumps (within a frame): pump
    # now (in order with everything emitted so far) rather than wait for the frame.
    hub = getattr(request.app.state, "hub", None)
    if hub is not None:
        hub.pump()
    if label is None:
        return _known_db_id(rec, svc_run)
    try:
        fut = asyncio.wrap_future(rec.set_meta_of_run(svc_run, {"label": label}))
    except Exception as exc:  # the channel is full: the run goes on; only its label is missing
        log.warning("run %s: its label could not be queued (%s)", svc_run, exc)
        return _known_db_id(rec, svc_run)
    fut.add_done_callback(lambda f: f.cancelled() or f.exception())
    try:
        stored = await asyncio.wait_for(asyncio.shield(fut), LABEL_WAIT_S)
    except TimeoutError:  # queued in order: written when the writer gets there
        return _known_db_id(rec, svc_run)
    except Exception as exc:
        log.warning("run %s: its label could not be stored (%s)", svc_run, exc)
        return _known_db_id(rec, svc_run)
    if isinstance(stored, dict) and stored.get("id") is not None:
        return int(stored["id"])
    return _known_db_id(rec, svc_run)


@router.post(
    "/start",
    response_model=StartOut,
    response_model_exclude_unset=True,
    responses={409: {"description": "the plant has a fault"}},
)
async def start(
    request: Request,
    service: PortDep,
    body: Annotated[StartIn | None, Body()] = None,
) -> StartOut:
    """Start a run, bumpless: the law from the command applied, the reference from its t = 0
    ramped in from the measured angle (``start_ramp_s``); clears alarms.

    An optional body ``{"label": "..."}`` names the run in the run database (one line, at most
    80 characters; editable later with ``PATCH /api/runs/{id}``); a start that finds a run in
    progress labels that run.
    """
    label = None
    if body is not None and body.label is not None and body.label.strip():
        label = body.label
        if None in _recording(request):  # refused before anything starts
            raise HTTPException(409, "this server does not record runs: a label cannot be stored")
    r = _reply(await service.send(Start()))
    if label is None:  # the reply as before labels existed
        return StartOut(**r.model_dump())
    db_id = None if r.run_id is None else await _label_run(request, r.run_id, label)
    return StartOut(**r.model_dump(), label=label, db_run_id=db_id)


@router.post("/stop")
async def stop(service: PortDep) -> CommandOut:
    """Stop the run: hold (the valves keep the last command, so a load stays where it is)."""
    return _reply(await service.send(Stop()))


@router.post("/reset", response_model=ResetOut)
async def reset(service: PortDep) -> dict[str, Any]:
    """Stop, return plant and controller state to rest, clear alarms (stays stopped).

    The reply lists what a reset ``keeps`` (the controller settings and preset, the model, the
    safety settings, the reference) and what it ``clears``.
    """
    r = _reply(await service.send(Reset()))
    return {**r.model_dump(), "keeps": list(RESET_KEEPS), "clears": list(RESET_CLEARS)}


@router.post("/estop")
async def estop(service: PortDep) -> CommandOut:
    """E-stop: the e-stop's safe state (``GET /api/safety``: hold by default) at the next tick
    boundary, alarm; only start resumes. An e-stop in a safe state keeps its command."""
    return _reply(await service.send(EStop()))
