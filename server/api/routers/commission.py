"""``/api/commission``: the commissioning sequence as a job of the running server.

``POST /api/commission`` starts the sequence ``pam-control commission`` runs (link, sensor,
polarity, dead time, identification, design, verification) on the live loop: each stage's
driver runs in the loop in place of the controller, through the same tick, recorded as a run
(:mod:`server.jobs.commission`). 202 with the job; ``GET /api/commission/current`` and ``GET
/api/commission/{id}`` give its progress (the stages finished, each with its figures, message,
run and a decimated trace) and, once ended, the result (the CLI's ``--json``). ``POST
/api/commission/{id}/cancel`` stops it at the next tick boundary (the loop holds the window's
bias); ``POST /api/commission/{id}/apply`` puts the result's rig profile in force (the
identified model as the law's design model, the designed controller). One job at a time, from
rest: 409 while a job (commission, identify, tune) or a run is in progress.
"""

from __future__ import annotations

import asyncio
from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi import Path as PathParam
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from pam_control.commissioning.sequence import CommissionSettings
from pam_control.controllers import config_from_dict
from pam_control.model import ArxModel
from pam_control.references import Reference
from server.api.errors import FieldError
from server.api.routers.controller import get_user_presets
from server.api.schemas import ReferenceIn
from server.jobs.commission import CommissionJob, CommissionJobs, cancel_commission, run_commission
from server.jsonenc import clean
from server.port.commands import SetController, SetModel
from server.runs.context import RunsDep, require_service
from server.user_presets import UserPresets, builtin_clash, check_name

__all__ = ["CommissionRequest", "get_commission_jobs", "router"]

router = APIRouter(prefix="/api", tags=["commission"])


class CommissionRequest(BaseModel):
    """A commissioning job, as ``pam-control commission`` takes it."""

    model_config = ConfigDict(extra="forbid")

    window_deg: float = Field(
        10.0,
        ge=0.5,
        le=45.0,
        allow_inf_nan=False,
        description="theta within +/- this of its rest until the loop is verified, deg",
    )
    du_limit_v: float = Field(
        0.3,
        ge=0.01,
        le=2.0,
        allow_inf_nan=False,
        description="|u - bias| within this until the loop is verified, V",
    )
    reference: ReferenceIn | None = Field(
        None, description="the verification's operator reference (PUT /api/reference's body)"
    )
    profile: str = Field("rig", max_length=80, description="the rig profile's name")
    save: bool = Field(True, description="save the rig profile and its user preset when ready")
    ident_s: float = Field(
        30.0, ge=5.0, le=120.0, allow_inf_nan=False, description="identification's length, s"
    )
    small_s: float = Field(
        8.0,
        ge=2.0,
        le=60.0,
        allow_inf_nan=False,
        description="the small-amplitude verification's length, s",
    )
    verify_s: float = Field(
        20.0,
        ge=5.0,
        le=120.0,
        allow_inf_nan=False,
        description="the operator reference's verification length (and the preset's), s",
    )


def get_commission_jobs(request: Request) -> CommissionJobs:
    """The app's commissioning jobs (``app.state.commission``, made on first use)."""
    jobs: CommissionJobs | None = getattr(request.app.state, "commission", None)
    if jobs is None:
        jobs = request.app.state.commission = CommissionJobs()
    return jobs


CommissionDep = Annotated[CommissionJobs, Depends(get_commission_jobs)]
JobId = Annotated[str, PathParam(max_length=20, description="the job's id")]


def _job(jobs: CommissionJobs, job_id: str) -> CommissionJob:
    job = jobs.get(job_id)
    if job is None:
        raise HTTPException(404, f"no commissioning job {job_id!r}")
    return job


def _busy(request: Request, jobs: CommissionJobs, ctx: Any) -> str | None:
    """Why a job cannot start now, or None."""
    running = jobs.running()
    if running is not None:
        return f"commissioning job {running.id} is running (stage {running.stage})"
    if ctx.identify.state == "running":
        return "an identification run is running"
    tune = getattr(request.app.state, "tune", None)
    cur = tune.current if tune is not None else None
    if cur is not None and cur.state == "running":
        return f"tune job {cur.id} is running"
    return None


def _bias_now(status: Any) -> float:
    """The command the loop holds at rest (V): a hold's, else 0 (vent, or a ramp to 0)."""
    active = status.safety.get("active") or {}
    if active.get("mode") == "hold":
        return float(active.get("u_start", 0.0))
    return 0.0


@router.post("/commission", status_code=202)
async def post_commission(
    request: Request, ctx: RunsDep, jobs: CommissionDep, body: CommissionRequest
) -> JSONResponse:
    """Start commissioning on the live loop (202 and the job); 409 while a job or a run runs."""
    svc = require_service(ctx)
    try:
        check_name(body.profile)
    except ValueError as exc:
        raise FieldError("profile", str(exc)) from None
    if builtin_clash(body.profile):
        raise FieldError(
            "profile", f"{body.profile!r} is the name of a built-in preset; choose another"
        )
    reference = Reference()
    if body.reference is not None:
        reference = Reference(**body.reference.model_dump())  # ReferenceError -> 422
    status = svc.status()
    if reference.peak_deg > status.theta_limit_deg:
        raise FieldError(
            "reference",
            f"the reference peak {reference.peak_deg:g} deg must be <= theta_limit_deg = "
            f"{status.theta_limit_deg:g} deg",
        )
    why = _busy(request, jobs, ctx)
    if why is not None:
        raise HTTPException(409, f"{why}: one job at a time")
    if status.state == "running":
        raise HTTPException(
            409,
            f"a run is in progress (run {status.run_id}): commissioning starts from rest; stop it "
            "first",
        )
    if status.plant_fault is not None:
        raise HTTPException(409, f"the plant has a fault: {status.plant_fault}")
    settings = CommissionSettings(
        half_width_deg=body.window_deg,
        du_limit_v=body.du_limit_v,
        reference=reference,
        profile=body.profile,
        ident_s=body.ident_s,
        small_s=body.small_s,
        verify_s=body.verify_s,
    )
    invert = bool(getattr(request.app.state.settings, "invert_theta", False))
    save = _saver(ctx, get_user_presets(request)) if body.save else None
    req = body.model_dump()
    req["reference"] = reference.to_dict()
    job = jobs.new(req)
    job.task = asyncio.create_task(
        run_commission(ctx, svc, job, settings, _bias_now(status), save, invert)
    )
    return JSONResponse(job.view(), status_code=202)


def _saver(ctx: Any, users: UserPresets) -> Any:
    """``save(result) -> file``: the rig profile beside the run database, and its controller as
    a user preset of the same name (as ``pam-control commission`` saves them)."""
    from server.rig.profiles import profiles_path, save_profile

    def save(result: dict[str, Any]) -> str:
        data = dict(clean(result["profile_data"]))
        data["created_at"] = datetime.now(UTC).isoformat(timespec="seconds")
        path = profiles_path(ctx.db_path)
        prof = save_profile(path, data)
        users.save(
            prof.name,
            prof.config(),
            f"commissioned {data['created_at']}: dead time {prof.dead_time_ms:g} ms",
            overwrite=True,
        )
        return str(path)

    return save


@router.get("/commission/current")
def get_commission_current(jobs: CommissionDep) -> dict[str, Any]:
    """The newest job's view (404 before any)."""
    job = jobs.current()
    if job is None:
        raise HTTPException(404, "no commissioning job yet")
    return job.view()


@router.get("/commission/{job_id}")
def get_commission(jobs: CommissionDep, job_id: JobId) -> dict[str, Any]:
    """Job ``job_id``'s view (404: unknown)."""
    return _job(jobs, job_id).view()


@router.post("/commission/{job_id}/cancel")
async def cancel(ctx: RunsDep, jobs: CommissionDep, job_id: JobId) -> dict[str, Any]:
    """Stop the job: the stage in progress ends at the next tick boundary, the loop holds the
    window's bias; the job ends ``cancelled`` (the view once it has)."""
    job = _job(jobs, job_id)
    if job.state != "running":
        raise HTTPException(409, f"commissioning job {job_id} is {job.state}: nothing to cancel")
    await cancel_commission(require_service(ctx), job)
    if job.task is not None:
        await asyncio.wait({job.task}, timeout=10.0)
    return job.view()


@router.post("/commission/{job_id}/apply")
async def apply(ctx: RunsDep, jobs: CommissionDep, job_id: JobId) -> dict[str, Any]:
    """Put the result's rig profile in force: the identified model as the law's design model,
    then the designed controller (409 unless the job ended done and ready, or during a run)."""
    svc = require_service(ctx)
    job = _job(jobs, job_id)
    result = job.result
    if job.state != "done" or not result or not result.get("ok"):
        raise HTTPException(
            409, f"commissioning job {job_id} is {job.state}, not done and ready: nothing to apply"
        )
    status = svc.status()
    if status.state == "running":
        raise HTTPException(409, f"a run is in progress (run {status.run_id}): stop it first")
    prof = result["profile_data"]
    m = prof["model"]
    model = ArxModel(a=tuple(m["a"]), b=tuple(m["b"]), Ts=svc.Ts)
    config = config_from_dict(prof["controller"], whole=True)
    preset = prof["name"] if result.get("saved") else None
    await svc.send(SetModel(model, "commissioning"))
    reply = await svc.send(SetController(config, preset=preset))
    return {
        "profile": prof["name"],
        "applied": {
            # the sign setting the job ran under (the server's): the profile's
            "invert_theta": bool(prof.get("invert_theta", False)),
            "model": m,
            "controller": reply.value["controller"].to_dict(),
            "preset": preset,
            "window": prof.get("window"),
            "k": reply.k,
        },
    }
