"""``/api/identify``: an identification run on the live plant, and its result.

Open loop, the excitation of :mod:`pam_control.identify`, recorded as a run of kind
``identify``; the fit and its +/- are returned and stored with the run, with the models it
offers the law (:func:`pam_control.identify.law_candidates`); :mod:`server.jobs.base` runs it.

Why open loop (docs/runs.md has the long form): the antagonistic PAM pair is open-loop stable
and self-centring at P0, the excitation is small (+/-0.3 V, about +/-8 deg), the trip guard stays
armed, and open-loop data give the least-squares fit its textbook consistency. In closed loop
with this law the command is saturated and bang-bang most of the time (K_sw / b1 = 40 V), so the
input is a function of the noise through the feedback -- the bias the ARX fit cannot remove --
and a dither would have to dominate the switching term to carry information.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any, Literal

from fastapi import APIRouter, HTTPException
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from pam_control import identify as ident
from server.api.errors import FieldError
from server.jobs.base import SampleCollector, finish_identify
from server.port.commands import SetOpenLoop
from server.runs.context import IdentifyJob, RunsDep, require_service

__all__ = ["MULTISINE_MAX_S", "IdentifyRequest", "router"]

router = APIRouter(prefix="/api", tags=["model"])

#: Longest multisine identification run (s); see post_identify.
MULTISINE_MAX_S = 60.0


class IdentifyRequest(BaseModel):
    """An identification run on the live plant (open loop, around P0)."""

    model_config = ConfigDict(extra="forbid")

    excitation: Literal["prbs", "multisine"] = Field("prbs", description="input signal")
    duration_s: float = Field(60.0, ge=2.0, le=600.0, allow_inf_nan=False, description="s")
    amplitude_v: float = Field(
        0.3, gt=0.0, le=1.0, allow_inf_nan=False, description="peak command (V), (0, 1]"
    )
    seed: int = Field(0, ge=0, le=2**32 - 1, description="excitation seed")
    na: int = Field(2, ge=1, le=8)
    nb: int = Field(2, ge=1, le=8)
    method: Literal["oe", "ls"] = Field(
        "oe", description="output error (default) or equation error"
    )
    apply: bool = Field(False, description="switch the law to the fit if it passes validation")
    wait: bool = Field(True, description="reply when done (else 202 at once; poll GET)")


@router.get("/identify")
def get_identify(ctx: RunsDep) -> dict[str, Any]:
    """The current or last identification run."""
    return ctx.identify.view()


@router.post("/identify")
async def post_identify(ctx: RunsDep, body: IdentifyRequest) -> JSONResponse:
    """Start an identification run: excite, record as a run, fit, return the model +/-."""
    svc = require_service(ctx)
    job = ctx.identify
    if job.state == "running":
        raise HTTPException(409, "an identification run is already running")
    if svc.status().state == "running":
        raise HTTPException(409, "a run is in progress: stop it before identifying")
    if body.excitation == "multisine" and body.duration_s > MULTISINE_MAX_S:
        # Its design builds an (n x harmonics) array, harmonics growing with n: quadratic.
        raise FieldError(
            "duration_s",
            f"a multisine is limited to {MULTISINE_MAX_S:g} s (its design cost grows with the "
            "square of its length); use prbs for a longer run",
        )
    n = round(body.duration_s / svc.Ts)
    try:
        # numpy work off the event loop (a multisine's design takes a fraction of a second)
        u = await asyncio.to_thread(
            ident.design_excitation, body.excitation, n, body.amplitude_v, body.seed, svc.Ts
        )
    except ValueError as exc:
        raise FieldError("excitation", str(exc)) from None
    collector = SampleCollector()
    svc.add_listener(collector)
    try:
        applied = await svc.send(SetOpenLoop(tuple(u.tolist()), label="identify"))
    except Exception as exc:
        svc.remove_listener(collector)
        status = getattr(exc, "status_code", 409 if not isinstance(exc, ValueError) else 422)
        raise HTTPException(status, str(exc)) from None
    handle = applied.value
    assert handle is not None  # a sequence was given: its handle
    # the loop's counter of the run this identification opened
    svc_run: int | None = svc.status().run_id
    ctx.identify = job = IdentifyJob(
        state="running",
        request=body.model_dump(),
        k_start=handle.k_start,
        n=handle.n,
        started_at=time.time(),
    )
    job.task = asyncio.create_task(finish_identify(ctx, job, handle, svc_run, collector))
    if not body.wait:
        return JSONResponse(job.view(), status_code=202)
    await asyncio.wait({job.task})
    status = 200 if job.state == "done" else 409
    return JSONResponse(job.view(), status_code=status)
