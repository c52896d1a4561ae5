"""``/api/tune``: the auto-tuner (:func:`pam_control.tune.tune`) as a job, with its progress.

``POST /api/tune`` takes what ``pam-control tune`` takes (a kind or a built-in preset to start
from, the plant and its variants, the seed, the budget, the cost's weights), starts the tuner in
a process of its own (:mod:`server.jobs.tune`) and answers 202 with the job. ``GET
/api/tune/current`` and ``GET /api/tune/{id}`` give its state and progress (evaluations out of
the budget, best cost so far, the optimiser's iteration) and, once done, the result: the CLI's
``--json``, whose ``controller`` ``PUT /api/controller`` accepts unchanged. ``DELETE
/api/tune/{id}`` (or ``POST /api/tune/{id}/cancel``) stops it. ``GET /api/tune/options``
lists the kinds with their tuned fields and ranges, the presets and the bounds. One tune at a
time: 409 while one runs. The tune runs offline, on the twins' variants; it never touches the
live loop (the dashboard's Apply is a separate ``PUT /api/controller``).
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Depends, HTTPException, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pam_control.controllers import PRESETS, ConfigBase
from pam_control.runs import data as rundata
from pam_control.tune import DEFAULT_BUDGET, DEFAULT_VARIANTS, TUNE_PLANTS, TUNE_SPACE, parse_cells
from server.api.errors import FieldError, field_bounds
from server.api.routers.controller import UserPresetsDep
from server.jobs.tune import TuneBusyError, TuneJob, TuneJobs
from server.user_presets import PresetsFileError, UserPresets

__all__ = ["MAX_BUDGET", "MAX_VARIANTS", "TuneRequest", "get_tune_jobs", "router"]

router = APIRouter(prefix="/api", tags=["tune"])

#: Candidates at most per tune over REST (the CLI allows 100000; 2000 is hours already).
MAX_BUDGET = 2000

#: Drawn variants at most over REST.
MAX_VARIANTS = 100

#: The built-in presets a tune can start from: those of a kind with a tuning space.
TUNABLE_PRESETS = tuple(n for n, p in PRESETS.items() if p.config.kind in TUNE_SPACE)


class TuneRequest(BaseModel):
    """A tune, as ``pam-control tune`` takes it (docs/tuning.md)."""

    model_config = ConfigDict(extra="forbid")

    kind: str | None = Field(
        None,
        description=f"controller kind, one of {', '.join(TUNE_SPACE)} (default the preset's)",
    )
    preset: str | None = Field(
        None,
        max_length=80,
        description="preset to start from: a built-in one ("
        f"{', '.join(TUNABLE_PRESETS)}) or a user preset of a tunable kind (default hardware; "
        "with kind alone, the kind's defaults)",
    )
    plant: Literal["twin", "twin-itv"] = Field("twin-itv", description="the twin of the variants")
    seed: int = Field(1, ge=0, le=2**32 - 1, description="seeds the variants and DE")
    budget: int = Field(
        DEFAULT_BUDGET, ge=1, le=MAX_BUDGET, description="candidates scored at most"
    )
    variants: int = Field(
        DEFAULT_VARIANTS,
        ge=0,
        le=MAX_VARIANTS,
        description="drawn variants beside the nominal 0 and 5 kg",
    )
    quantile: float = Field(
        1.0, gt=0.0, le=1.0, allow_inf_nan=False, description="of the variants' scores (1: worst)"
    )
    method: Literal["nelder-mead", "de"] = Field("nelder-mead", description="the optimiser")
    cells: str | None = Field(
        None, max_length=200, description="Table III rows, e.g. 'pure:0.8,mixed:0.4' (all six)"
    )
    fields: list[str] | None = Field(
        None, max_length=16, description="the kind's tuned fields (all by default)"
    )
    w_sat: float | None = Field(
        None, ge=0.0, le=1000.0, allow_inf_nan=False, description="per saturated fraction (5)"
    )
    w_du: float | None = Field(
        None, ge=0.0, le=1000.0, allow_inf_nan=False, description="per V/tick of mean |du| (2)"
    )
    duration_s: float | None = Field(
        None,
        gt=0.0,
        le=3600.0,
        allow_inf_nan=False,
        description="s per cell (Table III's: 3 periods, at least 20 s)",
    )
    table3: bool = Field(False, description="add Table III's 12 cells of start and result")
    model: Literal["paper", "current"] = Field(
        "paper",
        description="the design model the candidates are built on: Table I, or the one the "
        "law uses now (GET /api/model: e.g. identified and switched to)",
    )
    model_run: int | None = Field(
        None,
        ge=1,
        le=2**62,
        description="instead: the ARX fit of this recorded identification run (/api/runs)",
    )


def get_tune_jobs(request: Request) -> TuneJobs:
    """The app's tune jobs (``app.state.tune``, made on first use)."""
    jobs: TuneJobs | None = getattr(request.app.state, "tune", None)
    if jobs is None:
        jobs = request.app.state.tune = TuneJobs()
    return jobs


TuneDep = Annotated[TuneJobs, Depends(get_tune_jobs)]
JobId = Annotated[int, PathParam(ge=1, le=2**62, description="the job's id")]


def _user_starts(users: UserPresets) -> dict[str, ConfigBase]:
    """The user presets a tune can start from (valid, of a tunable kind, not a built-in name)."""
    try:
        saved = users.read_all()
    except PresetsFileError:
        return {}
    return {
        u.name: u.config
        for u in saved
        if u.config is not None and u.config.kind in TUNE_SPACE and u.name not in PRESETS
    }


def _check(body: TuneRequest, users: UserPresets) -> dict[str, Any]:
    """The body's cross-field rules (as the CLI's); its dict, or a 422 naming the field.

    A user preset (the server's presets file) is resolved here: its settings go to the tuner as
    ``start`` (:func:`pam_control.tune.tune`'s), its name as ``preset``.
    """
    kind = body.kind
    request = body.model_dump()
    if kind is not None and kind not in TUNE_SPACE:
        raise FieldError("kind", f"must be one of {', '.join(TUNE_SPACE)} (got {kind!r})")
    if body.preset is not None:
        if body.preset in TUNABLE_PRESETS:
            pk = PRESETS[body.preset].config.kind
        else:
            try:
                user = users.get(body.preset) if body.preset not in PRESETS else None
            except PresetsFileError as exc:
                raise FieldError("preset", f"the user presets cannot be read: {exc}") from None
            if user is not None and user.config is None:
                raise FieldError(
                    "preset", f"user preset {body.preset!r} no longer validates: {user.problem}"
                )
            starts = _user_starts(users)
            if body.preset not in starts:
                names = [*TUNABLE_PRESETS, *starts]
                raise FieldError(
                    "preset",
                    f"must be one of {', '.join(names)} (built-in, then the user presets of a "
                    f"kind in {', '.join(TUNE_SPACE)}; got {body.preset!r})",
                )
            request["start"] = starts[body.preset].to_dict()
            pk = starts[body.preset].kind
        if kind is not None and kind != pk:
            raise FieldError(
                "kind", f"preset {body.preset!r} is a {pk!r} controller (got {kind!r})"
            )
        kind = pk
    if body.cells is not None:
        try:
            parse_cells(body.cells)
        except ValueError as exc:
            raise FieldError("cells", str(exc)) from None
    if body.fields is not None:
        names = [f.name for f in TUNE_SPACE[kind or "asmc_hw"]]
        bad = [f for f in body.fields if f not in names]
        if bad or not body.fields:
            raise FieldError("fields", f"must be among {', '.join(names)} (got {body.fields})")
    assert body.plant in TUNE_PLANTS
    return request


def _design_model(http: Request, body: TuneRequest) -> dict[str, Any] | None:
    """The design model's JSON (``a``, ``b``, ``Ts``) for the tuner; None: Table I."""
    if body.model_run is not None:
        if body.model != "paper":
            raise FieldError("model_run", "give either model or model_run, not both")
        ctx = getattr(http.app.state, "runs", None)
        db = ctx.db_path if ctx is not None else rundata.resolve_db_path(None)
        try:
            con = rundata.connect_ro(db)
        except (FileNotFoundError, ValueError) as exc:
            raise FieldError("model_run", f"no run database ({exc})") from None
        try:
            run = rundata.get_run(con, body.model_run)
        finally:
            con.close()
        fit = None if run is None else (run.get("summary") or {}).get("identify")
        if not isinstance(fit, dict) or "a" not in fit or "b" not in fit:
            raise FieldError(
                "model_run",
                f"must be a recorded identification run with a fit (got {body.model_run})",
            )
        return {"a": list(fit["a"]), "b": list(fit["b"]), "Ts": fit.get("Ts", 0.005)}
    if body.model == "current":
        m = http.app.state.service.status().model
        return {"a": list(m.a), "b": list(m.b), "Ts": m.Ts}
    return None


def _job(jobs: TuneJobs, job_id: int) -> TuneJob:
    job = jobs.get(job_id)
    if job is None:
        raise HTTPException(404, f"no tune job {job_id} (kept: the last few)")
    return job


#: ``field -> "allowed: ..."`` of the body, for the 422's message (the app-wide table names
#: ``seed`` and ``duration_s`` with other routes' bounds).
_BOUNDS = field_bounds([TuneRequest])


def _validate(raw: dict[str, Any]) -> TuneRequest:
    """The body as a :class:`TuneRequest`; a 422 whose messages carry this body's bounds."""
    try:
        return TuneRequest.model_validate(raw)
    except ValidationError as exc:
        errors = []
        for err in exc.errors():
            e: dict[str, Any] = dict(err)
            loc = tuple(err.get("loc", ()))
            name = next((p for p in reversed(loc) if isinstance(p, str)), "")
            bound = _BOUNDS.get(name)
            if bound and err.get("type") != "extra_forbidden":
                e["msg"] = f"{err.get('msg', 'invalid')} (allowed: {bound})"
            e["loc"] = ("body", *loc)
            errors.append(e)
        raise RequestValidationError(errors) from None


@router.post(
    "/tune",
    status_code=202,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": TuneRequest.model_json_schema()}},
        }
    },
)
async def post_tune(
    http: Request,
    jobs: TuneDep,
    users: UserPresetsDep,
    raw: Annotated[dict[str, Any], Body()],
) -> JSONResponse:
    """Start a tune (202 and the job); 409 while another runs. Poll ``GET /api/tune/{id}``.

    The body is a :class:`TuneRequest`; a bad field answers 422 naming it and its bounds.
    ``preset`` may name a user preset (``POST /api/controller/presets``) of a tunable kind.
    """
    body = _validate(raw)
    request = await asyncio.to_thread(_check, body, users)  # reads the presets file
    request["design_model"] = await asyncio.to_thread(_design_model, http, body)
    try:
        job = await asyncio.to_thread(jobs.start, request)
    except TuneBusyError as exc:
        raise HTTPException(409, str(exc)) from None
    return JSONResponse(jobs.view(job), status_code=202)


@router.get("/tune/options")
def get_tune_options(users: UserPresetsDep) -> dict[str, Any]:
    """What a tune can be given: per kind its tuned fields and search ranges
    (:data:`pam_control.tune.TUNE_SPACE`), the presets to start from and their kinds (the
    built-in ones, then the user presets of a tunable kind, also listed in ``user_presets``),
    the plants, the defaults and the bounds (the dashboard's Tune dialog is built from it)."""
    starts = _user_starts(users)
    return {
        "kinds": {
            k: [{"name": f.name, "lo": f.lo, "hi": f.hi, "log": f.log} for f in space]
            for k, space in TUNE_SPACE.items()
        },
        "presets": {
            **{n: PRESETS[n].config.kind for n in TUNABLE_PRESETS},
            **{n: c.kind for n, c in starts.items()},
        },
        "user_presets": list(starts),
        "plants": list(TUNE_PLANTS),
        "methods": ["nelder-mead", "de"],
        "defaults": {
            "preset": "hardware",
            "plant": "twin-itv",
            "seed": 1,
            "budget": DEFAULT_BUDGET,
            "variants": DEFAULT_VARIANTS,
            "method": "nelder-mead",
        },
        "max_budget": MAX_BUDGET,
        "max_variants": MAX_VARIANTS,
    }


@router.get("/tune/current")
def get_tune_current(jobs: TuneDep) -> dict[str, Any]:
    """The running tune, else the newest; ``{"state": "idle", "id": null}`` before any."""
    job = jobs.current
    if job is None:
        return {"id": None, "state": "idle"}
    return jobs.view(job)


@router.get("/tune/{job_id}")
def get_tune(jobs: TuneDep, job_id: JobId) -> dict[str, Any]:
    """Tune ``job_id``: state, progress, and the result once done (404 when not kept)."""
    return jobs.view(_job(jobs, job_id))


async def _cancel(jobs: TuneJobs, job_id: int) -> dict[str, Any]:
    job = _job(jobs, job_id)
    if not await asyncio.to_thread(jobs.cancel, job):
        raise HTTPException(409, f"tune {job_id} is {job.state}: nothing to cancel")
    return jobs.view(job)


@router.delete("/tune/{job_id}")
async def delete_tune(jobs: TuneDep, job_id: JobId) -> dict[str, Any]:
    """Cancel tune ``job_id`` (its process is stopped); the job, ``cancelled``."""
    return await _cancel(jobs, job_id)


@router.post("/tune/{job_id}/cancel")
async def cancel_tune(jobs: TuneDep, job_id: JobId) -> dict[str, Any]:
    """The same as ``DELETE /api/tune/{id}``."""
    return await _cancel(jobs, job_id)
