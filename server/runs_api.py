"""REST for recorded runs, the controller's design model, and identification from the live loop.

``/api/runs`` lists, shows, exports and deletes recorded runs (the reads go straight to the
database through :mod:`pam_control.rundata`, read-only, so they never wait on the writer).
``/api/model`` shows and switches the ARX model the law is designed on; a switch is validated
(b1 away from zero, stable poles, ARX(2, 2), the loop's Ts), goes through the loop's command
queue like any other change (applied at a tick boundary, an ``model`` event to every client and
into the run), and the reply says at which k. ``/api/identify`` runs an identification
experiment on the live plant: open loop, the excitation of :mod:`pam_control.identify`, recorded
as a run of kind ``identify``; the fit and its +/- are returned and stored with the run.

Why open loop (docs/runs.md has the long form): the antagonistic PAM pair is open-loop stable
and self-centring at P0, the excitation is small (+/-0.3 V, about +/-8 deg), the trip guard stays
armed, and open-loop data give the least-squares fit its textbook consistency. In closed loop
with this law the command is saturated and bang-bang most of the time (K_sw / b1 = 40 V), so the
input is a function of the noise through the feedback -- the bias the ARX fit cannot remove --
and a dither would have to dominate the switching term to carry information.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import sqlite3
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from fastapi import Path as PathParam
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field

from pam_control import rundata
from pam_control.loop import TRACE_COLUMNS, Sample
from pam_control.model import PAPER_MODEL, PAPER_MODEL_STD, ArxModel, continuous

from .errors import FieldError
from .jsonenc import clean
from .loop_wire import LoopCall
from .storage import Retention, RunStore, ServiceRecorder

__all__ = [
    "B1_MIN",
    "MULTISINE_MAX_S",
    "IdentifyRequest",
    "ModelIn",
    "RunsContext",
    "lifespan",
    "make_runs_context",
    "model_view",
    "router",
    "validate_model",
]

log = logging.getLogger("pam_control.server.runs")

#: Most events and segments ``GET /api/runs/{id}`` returns (the first ones).
MAX_EVENTS = 10_000
MAX_SEGMENTS = 1000

#: Longest multisine experiment (s); see post_identify.
MULTISINE_MAX_S = 60.0

#: Smallest |b1| (deg/V) the law accepts: the law divides by b1, so u ~ K_sw / b1. The paper's
#: b1 is 0.0126; 1e-3 is 8 % of it, where K_sw = 0.5 already asks for 500 V.
B1_MIN = 1.0e-3


@dataclass
class _IdentifyJob:
    state: Literal["idle", "running", "done", "failed"] = "idle"
    request: dict[str, Any] = field(default_factory=dict)
    k_start: int | None = None
    n: int | None = None
    run_id: int | None = None
    result: dict[str, Any] | None = None
    error: str | None = None
    started_at: float | None = None
    task: asyncio.Task[dict[str, Any]] | None = None

    def view(self) -> dict[str, Any]:
        return clean(
            {
                "state": self.state,
                "request": self.request,
                "k_start": self.k_start,
                "n": self.n,
                "run_id": self.run_id,
                "error": self.error,
                "result": self.result,
            }
        )


@dataclass
class RunsContext:
    """What the runs, model and identify routes need; ``app.state.runs``.

    Attributes
    ----------
    db_path : Path
        The run database.
    store : RunStore or None
        The writer (None when recording is off: the routes then only read).
    recorder : ServiceRecorder or None
        The loop service's listener feeding ``store``.
    service : object or None
        The :class:`server.loop_service.LoopService` (for ``/api/model`` and identification).
    """

    db_path: Path
    store: RunStore | None = None
    recorder: ServiceRecorder | None = None
    service: Any = None
    #: Known uncertainty of models by coefficients: (a, b) -> {"a_std", "b_std", "run_id", ...}.
    model_info: dict[tuple[tuple[float, ...], tuple[float, ...]], dict[str, Any]] = field(
        default_factory=dict
    )
    identify: _IdentifyJob = field(default_factory=_IdentifyJob)

    def __post_init__(self) -> None:
        self.model_info[(PAPER_MODEL.a, PAPER_MODEL.b)] = {
            "a_std": list(PAPER_MODEL_STD.a),
            "b_std": list(PAPER_MODEL_STD.b),
            "std_source": "Table I of the paper (one standard error)",
        }


def make_runs_context(
    db_path: str | Path | None, service: Any = None, record: bool = True, **store_kw: Any
) -> RunsContext:
    """Create the context; with ``record``, open the store and register its listener.

    Call :meth:`RunStore.close` on ``ctx.store`` at shutdown (after the loop has stopped, so the
    shutdown event has been recorded).
    """
    path = rundata.resolve_db_path(None if db_path is None else str(db_path))
    ctx = RunsContext(path, service=service)
    if record:
        Ts = float(getattr(service, "Ts", 0.005)) if service is not None else 0.005
        alarm = store_kw.pop("on_alarm", None)
        store = RunStore(path, Ts=Ts, on_alarm=alarm, **store_kw).open()
        ctx.store = store
        ctx.recorder = ServiceRecorder(store, Ts)
        if service is not None:
            service.add_listener(ctx.recorder)
    return ctx


def _ctx(request: Request) -> RunsContext:
    ctx = getattr(request.app.state, "runs", None)
    if ctx is None:
        raise HTTPException(503, "run storage is not configured on this server")
    return ctx


Ctx = Annotated[RunsContext, Depends(_ctx)]
RunId = Annotated[int, PathParam(ge=1, le=2**62, description="run id, >= 1")]

router = APIRouter()


# -- runs -------------------------------------------------------------------------------------
def _open(ctx: RunsContext) -> sqlite3.Connection:
    try:
        return rundata.connect_ro(ctx.db_path)
    except FileNotFoundError:
        raise HTTPException(404, f"no run database at {ctx.db_path}") from None


def _run_view(ctx: RunsContext, r: dict[str, Any], full: bool = False) -> dict[str, Any]:
    recording = r["ended"] is None and ctx.store is not None and r["id"] == ctx.store.current_run_id
    settings = r.get("settings") or {}
    out = {
        "id": r["id"],
        "kind": r["kind"],
        "started_at": r["started_at"],
        "stopped_at": r["stopped_at"],
        "ended": r["ended"] if r["ended"] is not None else ("recording" if recording else None),
        "recording": recording,
        "incomplete": r["incomplete"],
        "incomplete_reason": r["incomplete_reason"],
        "samples_dropped": r["samples_dropped"],
        "ticks": r["ticks"],
        "duration_s": r["duration_s"],
        "k_first": r["k_first"],
        "k_last": r["k_last"],
        "Ts": r["Ts"],
        "plant": r["plant"],
        "controller": settings.get("controller"),
        "reference": settings.get("reference"),
        "model": settings.get("model"),
        "load_kg": settings.get("load_kg"),
        "rmse_deg": r["rmse_deg"],
        "max_abs_e_deg": r["max_abs_e_deg"],
    }
    if full:
        out["settings"] = settings
        out["summary"] = r.get("summary") or {}
    return out


@router.get("/api/runs", tags=["runs"])
def list_runs(
    ctx: Ctx,
    limit: Annotated[int, Query(ge=1, le=1000, description="runs per page [1, 1000]")] = 50,
    offset: Annotated[int, Query(ge=0, le=2**62, description="runs to skip, >= 0")] = 0,
) -> dict[str, Any]:
    """Recorded runs, newest first, with whole-run RMSE and max |e| (deg)."""
    try:
        con = _open(ctx)
    except HTTPException:
        return {"total": 0, "limit": limit, "offset": offset, "runs": [], "db": str(ctx.db_path)}
    try:
        total = rundata.count_runs(con)
        runs = rundata.list_runs(con, limit, offset)
    finally:
        con.close()
    return clean(
        {
            "total": total,
            "limit": limit,
            "offset": offset,
            "db": str(ctx.db_path),
            "recorder": None if ctx.store is None else ctx.store.status(),
            "runs": [_run_view(ctx, r) for r in runs],
        }
    )


@router.get("/api/runs/{run_id}", tags=["runs"])
def get_run(ctx: Ctx, run_id: RunId) -> dict[str, Any]:
    """One run: metadata, settings, events, whole-run command metrics (``saturated_fraction``,
    ``chattering_v``, ``du_sign_flips_per_s``) and metrics per segment between events."""
    con = _open(ctx)
    try:
        r = rundata.get_run(con, run_id)
        if r is None:
            raise HTTPException(404, f"run {run_id} not found")
        n_events = int(
            con.execute("SELECT count(*) FROM events WHERE run_id=?", (run_id,)).fetchone()[0]
        )
        events = rundata.run_events(con, run_id, MAX_EVENTS)
        commands = rundata.read_command_columns(
            con, run_id, events if n_events <= MAX_EVENTS else None
        )
        segments = rundata.run_segments(con, run_id, events, MAX_SEGMENTS, commands)
    finally:
        con.close()
    out = _run_view(ctx, r, full=True)
    # What the valves saw over the whole run (mean |du| per tick, reversals per second).
    out.update(commands.metrics())
    out["events"] = events
    out["events_total"] = n_events
    out["segments"] = segments
    # Bounded replies: a run with thousands of changes lists the first ones and says so.
    out["truncated"] = n_events > len(events) or len(segments) >= MAX_SEGMENTS
    return clean(out)


@router.get("/api/runs/{run_id}/samples.csv", tags=["runs"], response_class=StreamingResponse)
def get_run_csv(ctx: Ctx, run_id: RunId) -> StreamingResponse:
    """The run's samples as a trace CSV (``k,t,ref,theta,...,p_true``), streamed in chunks."""
    try:
        chunks: Iterator[str] = rundata.iter_csv_chunks(ctx.db_path, run_id)
    except FileNotFoundError:
        raise HTTPException(404, f"no run database at {ctx.db_path}") from None
    except rundata.RunNotFoundError:
        raise HTTPException(404, f"run {run_id} not found") from None
    return StreamingResponse(
        chunks,
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="run-{run_id}.csv"'},
    )


@router.get("/api/runs/{run_id}/samples", tags=["runs"])
def get_run_samples(
    ctx: Ctx,
    run_id: RunId,
    offset: Annotated[int, Query(ge=0, le=2**62, description="first tick, from the run start")] = 0,
    limit: Annotated[int, Query(ge=1, le=100_000, description="rows [1, 100000]")] = 10_000,
    step: Annotated[int, Query(ge=1, le=100_000, description="keep every step-th tick")] = 1,
    columns: Annotated[
        str, Query(max_length=200, description="comma-separated trace columns")
    ] = "t,ref,theta,e,u",
) -> dict[str, Any]:
    """Part of a run's samples, column-wise like the stream (for overlaying a past run)."""
    cols = tuple(c.strip() for c in columns.split(",") if c.strip())
    bad = [c for c in cols if c not in TRACE_COLUMNS]
    if bad or not cols:
        raise FieldError(
            "columns",
            f"{bad[0] if bad else '(none)'!r} is not a trace column "
            f"(one or more of {', '.join(TRACE_COLUMNS)})",
            "query",
        )
    con = _open(ctx)
    try:
        try:
            data = rundata.read_samples(con, run_id, offset, limit, step, cols)
        except rundata.RunNotFoundError:
            raise HTTPException(404, f"run {run_id} not found") from None
    finally:
        con.close()
    return {"run_id": run_id, "offset": offset, "step": step, **data}


@router.delete("/api/runs/{run_id}", tags=["runs"], status_code=204)
def delete_run(ctx: Ctx, run_id: RunId) -> Response:
    """Delete a run with its samples and events (not the one being recorded: 409)."""
    if ctx.store is not None:
        try:
            found = ctx.store.delete_run(run_id).result(60)
        except ValueError as exc:
            raise HTTPException(409, str(exc)) from None
        except TimeoutError:
            raise HTTPException(503, "the run writer is busy; try again") from None
    else:
        if not ctx.db_path.is_file():
            raise HTTPException(404, f"run {run_id} not found")
        con = sqlite3.connect(str(ctx.db_path), isolation_level=None)
        try:
            con.execute("PRAGMA busy_timeout=5000")
            found = RunStore._delete_runs(con, [run_id]) > 0
        finally:
            con.close()
    if not found:
        raise HTTPException(404, f"run {run_id} not found")
    return Response(status_code=204)


# -- the model ----------------------------------------------------------------------------------
Coef2 = Annotated[
    list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=2, max_length=2)
]
Std2 = Annotated[
    list[Annotated[float, Field(ge=0.0, allow_inf_nan=False)]], Field(min_length=2, max_length=2)
]


class ModelIn(BaseModel):
    """A design model for the law, ARX(2, 2).

    ``y_{k+1} = -a1 y_k - a2 y_{k-1} + b1 u_k + b2 u_{k-1}`` (deg, V).
    """

    model_config = ConfigDict(extra="forbid")

    a: Coef2 = Field(description="[a1, a2]; the poles of z^2 + a1 z + a2 must lie inside |z| < 1")
    b: Coef2 = Field(description=f"[b1, b2] in deg/V; |b1| >= {B1_MIN}")
    Ts: float | None = Field(None, gt=0.0, allow_inf_nan=False, description="must be the loop's")
    source: str = Field("custom", min_length=1, max_length=64, description="where it came from")
    a_std: Std2 | None = Field(
        None, description="one standard error of a1, a2 (shown with the model)"
    )
    b_std: Std2 | None = Field(None, description="one standard error of b1, b2")
    run_id: int | None = Field(None, ge=1, le=2**62, description="the identification run")


def validate_model(
    a: list[float], b: list[float], b_std: list[float] | None = None
) -> tuple[list[str], list[str]]:
    """Check a design model for the law; returns ``(problems, warnings)``.

    The law (eq. 11) inverts the model one step ahead: it solves the model's prediction of
    ``y_{k+1}`` for ``u_k``, dividing by b1, with ``-b2 u_{k-1}`` carried over. So:

    Problems (the model is refused, each ``"field: why"``): ``|b1| < B1_MIN`` (the law divides by
    b1); b1 within two standard errors of zero (when ``b_std`` is known); a pole on or outside
    the unit circle; ``|b2 / b1| >= 1`` -- the model's zero ``-b2/b1`` is then on or outside the
    unit circle (non-minimum phase), the law's command recursion
    ``u_k = (... - b2 u_{k-1}) / b1`` is unstable and the command diverges into saturation
    (docs/design.md section 4). An ARX(2, 2) fit of a plant with dead time (the twin, a real rig)
    typically lands there: b1 < 0 < b2 with b2 > |b1|.

    Warnings (accepted, said): ``0.95 <= |b2/b1| < 1``: the command rings with alternating sign
    (Table I's 0.984 does).
    """
    problems: list[str] = []
    warnings: list[str] = []
    b1, b2 = b[0], b[1]
    if abs(b1) < B1_MIN:
        problems.append(f"b: b1 must be away from zero, |b1| >= {B1_MIN} deg/V (got {b1:.6g})")
    elif b_std is not None and abs(b1) <= 2.0 * b_std[0]:
        problems.append(f"b: b1 = {b1:.6g} is within two standard errors ({b_std[0]:.3g}) of zero")
    a1, a2 = a
    # Jury's test for z^2 + a1 z + a2: no square roots, so no overflow for absurd coefficients.
    if not (abs(a2) < 1.0 and abs(a1) < 1.0 + a2):
        problems.append(
            f"a: the poles must lie inside the unit circle (largest |z| = {_pole_radius(a):.6g})"
        )
    if abs(b1) >= B1_MIN:
        ratio = abs(b2 / b1)
        if ratio >= 1.0:
            problems.append(
                f"b: |b2/b1| must be < 1 (got {ratio:.4g}): the model's zero at {-b2 / b1:.4g} "
                "is outside the unit circle (non-minimum phase, e.g. dead time), so the law's "
                "command recursion u_k = (... - b2 u_(k-1)) / b1 diverges"
            )
        elif ratio >= 0.95:
            warnings.append(
                f"|b2/b1| = {ratio:.4g}: the law's command rings with alternating sign "
                f"(its recursion has a pole at {-b2 / b1:.4g})"
            )
    return problems, warnings


def _pole_radius(a: list[float]) -> float:
    import numpy as np

    with np.errstate(all="ignore"):
        try:
            r = np.abs(np.roots([1.0, *a]))
        except (ValueError, np.linalg.LinAlgError):
            return math.inf
    return float(np.max(r)) if r.size and np.all(np.isfinite(r)) else math.inf


def model_view(model: ArxModel, source: str, info: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``/api/model`` body: coefficients, their +/- when known, poles, (K, wn, zeta)."""
    import numpy as np

    poles = np.roots([1.0, *model.a])
    try:
        K, wn, zeta = continuous(model)
        cont: dict[str, Any] = {"K": K, "wn": wn, "zeta": zeta}
    except (ValueError, ZeroDivisionError):
        cont = {"K": None, "wn": None, "zeta": None}
    out: dict[str, Any] = {
        **model.to_dict(source),
        "a_std": None,
        "b_std": None,
        **cont,
        "dc_gain": model.dc_gain(),
        "poles": [[float(p.real), float(p.imag)] for p in poles],
        "pole_radius": float(max(abs(p) for p in poles)),
        "stable": bool(model.is_stable()),
    }
    if info:
        out.update(info)
    return clean(out)


def _service(ctx: RunsContext) -> Any:
    if ctx.service is None:
        raise HTTPException(503, "no control loop on this server")
    return ctx.service


@router.get("/api/model", tags=["model"])
def get_model(ctx: Ctx) -> dict[str, Any]:
    """The model the law uses now, with the +/- of its fit when known."""
    svc = _service(ctx)
    m: ArxModel = svc.controller.model
    return model_view(m, svc.model_source, ctx.model_info.get((m.a, m.b)))


@router.put("/api/model", tags=["model"])
async def put_model(ctx: Ctx, body: ModelIn) -> dict[str, Any]:
    """Switch the law's design model at the next tick boundary (an event like any other)."""
    svc = _service(ctx)
    if body.Ts is not None and abs(body.Ts - svc.Ts) > 1e-12:
        raise FieldError("Ts", f"must equal the loop's sample time {svc.Ts} s (got {body.Ts})")
    problems, warnings = validate_model(body.a, body.b, body.b_std)
    if problems:
        raise FieldError(
            problems[0].split(":", 1)[0], "; ".join(p.split(": ", 1)[1] for p in problems)
        )
    model = ArxModel(a=tuple(body.a), b=tuple(body.b), Ts=svc.Ts)
    info: dict[str, Any] = {}
    if body.a_std is not None:
        info["a_std"] = list(body.a_std)
    if body.b_std is not None:
        info["b_std"] = list(body.b_std)
    if body.run_id is not None:
        info["run_id"] = body.run_id
    if info:
        ctx.model_info[(model.a, model.b)] = info
    known = ctx.model_info.get((model.a, model.b))
    try:
        applied = await svc.set_model(model, body.source)
    except ValueError as exc:
        raise FieldError("model", str(exc)) from None
    return {
        "k": applied.k,
        "model": model_view(model, body.source, known),
        "warnings": warnings,
    }


# -- identification -------------------------------------------------------------------------------
class IdentifyRequest(BaseModel):
    """An identification experiment on the live plant (open loop, around P0)."""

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


@router.get("/api/identify", tags=["model"])
def get_identify(ctx: Ctx) -> dict[str, Any]:
    """The current or last identification experiment."""
    return ctx.identify.view()


@router.post("/api/identify", tags=["model"])
async def post_identify(ctx: Ctx, body: IdentifyRequest) -> JSONResponse:
    """Run an identification experiment: excite, record as a run, fit, return the model +/-."""
    from pam_control import identify as ident

    svc = _service(ctx)
    job = ctx.identify
    if job.state == "running":
        raise HTTPException(409, "an identification experiment is already running")
    if svc.state == "running":
        raise HTTPException(409, "a run is in progress: stop it before identifying")
    if body.excitation == "multisine" and body.duration_s > MULTISINE_MAX_S:
        # Its design builds an (n x harmonics) array, harmonics growing with n: quadratic.
        raise FieldError(
            "duration_s",
            f"a multisine is limited to {MULTISINE_MAX_S:g} s (its design cost grows with the "
            "square of its length); use prbs for a longer experiment",
        )
    n = round(body.duration_s / svc.Ts)
    try:
        # numpy work off the event loop (a multisine's design takes a fraction of a second)
        u = await asyncio.to_thread(
            ident.design_excitation, body.excitation, n, body.amplitude_v, body.seed, svc.Ts
        )
    except ValueError as exc:
        raise FieldError("excitation", str(exc)) from None
    collector = _Collector()
    svc.add_listener(collector)
    try:
        applied = await svc.set_open_loop(u.tolist(), label="identify")
    except Exception as exc:
        svc.remove_listener(collector)
        status = getattr(exc, "status_code", 409 if not isinstance(exc, ValueError) else 422)
        raise HTTPException(status, str(exc)) from None
    handle = applied.value
    svc_run: int | None = svc.run_id  # the service's counter of the run this experiment opened
    ctx.identify = job = _IdentifyJob(
        state="running",
        request=body.model_dump(),
        k_start=handle.k_start,
        n=handle.n,
        started_at=time.time(),
    )
    job.task = asyncio.create_task(_finish_identify(ctx, job, handle, svc_run, collector, body))
    if not body.wait:
        return JSONResponse(job.view(), status_code=202)
    await asyncio.wait({job.task})
    status = 200 if job.state == "done" else 409
    return JSONResponse(job.view(), status_code=status)


class _Collector:
    """A temporary listener keeping the samples of an identification experiment."""

    def __init__(self) -> None:
        self.samples: list[Sample] = []
        self.last_k = -1

    def on_samples(self, samples: list[Sample]) -> None:
        self.samples.extend(samples)
        self.last_k = samples[-1].k

    def on_event(self, event: dict[str, Any]) -> None:
        pass


async def _finish_identify(
    ctx: RunsContext,
    job: _IdentifyJob,
    handle: Any,
    svc_run: int | None,
    collector: _Collector,
    body: IdentifyRequest,
) -> dict[str, Any]:
    from pam_control import identify as ident
    from pam_control.simulate import Trace

    svc = ctx.service
    try:
        try:
            k_end = await handle.done
        except Exception as exc:  # OpenLoopAborted: stop, e-stop, trip
            job.state = "failed"
            job.error = f"the experiment was aborted: {exc}"
            return job.view()
        # The hub hands samples to listeners every frame (20-50 Hz): wait for the last one.
        for _ in range(500):
            if collector.last_k >= k_end - 1:
                break
            await asyncio.sleep(0.01)
        rows = [s for s in collector.samples if handle.k_start <= s.k < k_end]
        if len(rows) != handle.n:
            job.state = "failed"
            job.error = f"expected {handle.n} ticks, received {len(rows)}"
            return job.view()
        trace = Trace.from_samples(rows, svc.Ts)
        try:
            fit = await asyncio.to_thread(
                ident.identify_trace, trace, body.na, body.nb, 0.25, body.method
            )
        except ValueError as exc:
            job.state = "failed"
            job.error = f"fit: {exc}"
            return job.view()
        fit.extra.update(
            {"excitation": body.excitation, "amplitude_v": body.amplitude_v, "seed": body.seed}
        )
        run_id = await _db_run_id(ctx, svc_run)
        job.run_id = run_id
        fit_d = clean(fit.to_dict())
        candidates = _law_candidates(fit, body, run_id)
        chosen = next((c for c in candidates if c["valid"]), None)
        result: dict[str, Any] = {
            "run_id": run_id,
            "k_start": handle.k_start,
            "k_end": k_end,
            "fit": fit_d,
            # The raw fit, then the delay-free second-order model with the fit's (K, wn, zeta):
            # each with its validation for the law (see validate_model).
            "models": candidates,
            "recommended": None if chosen is None else chosen["name"],
            "applied": None,
        }
        if run_id is not None and ctx.store is not None:
            summary = {"identify": fit_d, "models": clean(candidates)}
            await asyncio.to_thread(
                lambda: ctx.store.set_summary(run_id, summary).result(30)  # type: ignore[union-attr]
            )
        for c in candidates:
            if c["valid"]:
                m = c["model"]
                ctx.model_info[(tuple(m["a"]), tuple(m["b"]))] = {
                    k: v for k, v in m.items() if k not in ("a", "b", "Ts", "source")
                }
        await svc.apply(
            LoopCall(
                "emit",
                "identify",
                action="done",
                run_id=run_id,
                fit=fit_d,
                recommended=result["recommended"],
            )
        )
        if body.apply and chosen is not None:
            m = chosen["model"]
            model = ArxModel(a=tuple(m["a"]), b=tuple(m["b"]), Ts=svc.Ts)
            applied = await svc.set_model(model, m["source"])
            result["applied"] = {"k": applied.k, "model": chosen["name"]}
        job.result = result
        job.state = "done"
        return job.view()
    except Exception as exc:  # report, never leave the job "running"
        job.state = "failed"
        job.error = f"{type(exc).__name__}: {exc}"
        return job.view()
    finally:
        svc.remove_listener(collector)


def _law_candidates(fit: Any, body: IdentifyRequest, run_id: int | None) -> list[dict[str, Any]]:
    """The models an identification offers the law, each with ``valid``, ``problems``, ``warnings``.

    ``fit``: the ARX(2, 2) least-squares model as fitted. ``second_order``: ``zoh(K, wn, zeta)``,
    the zero-order-hold model of the fit's continuous equivalent -- the same poles, no dead time,
    Table I's very form. A plant with dead time fits ARX(2, 2) with a zero outside the unit circle
    (b1 < 0 < b2), which the law cannot invert; its second-order model keeps what the fit knows
    well (the poles and the static gain) and is what the law can use. Its b_std is propagated
    from the standard errors of K, wn, zeta (their correlations ignored).
    """
    from pam_control.model import zoh

    out: list[dict[str, Any]] = []
    src = _source(run_id)
    if (body.na, body.nb) != (2, 2):
        return [
            {
                "name": "fit",
                "model": {"a": fit.a, "b": fit.b, "Ts": fit.Ts, "source": src},
                "valid": False,
                "problems": [f"model: the law needs ARX(2, 2), this fit is ({body.na}, {body.nb})"],
                "warnings": [],
            }
        ]
    problems, warnings = validate_model(fit.a, fit.b, fit.b_std)
    base = {"K_std": fit.K_std, "wn_std": fit.wn_std, "zeta_std": fit.zeta_std}
    out.append(
        {
            "name": "fit",
            "model": {
                "a": fit.a,
                "b": fit.b,
                "Ts": fit.Ts,
                "source": src,
                "a_std": fit.a_std,
                "b_std": fit.b_std,
                **base,
                "fit_percent": fit.fit_percent,
                "run_id": run_id,
            },
            "valid": not problems,
            "problems": problems,
            "warnings": warnings,
        }
    )
    if fit.K is not None and fit.wn is not None and fit.zeta is not None:
        m2 = zoh(fit.K, fit.wn, fit.zeta, fit.Ts)
        b_std = _zoh_b_std(fit)
        p2, w2 = validate_model(list(m2.a), list(m2.b), b_std)
        out.append(
            {
                "name": "second_order",
                "model": {
                    "a": list(m2.a),
                    "b": list(m2.b),
                    "Ts": m2.Ts,
                    "source": src + ", second order",
                    "a_std": fit.a_std,
                    "b_std": b_std,
                    "K": fit.K,
                    "wn": fit.wn,
                    "zeta": fit.zeta,
                    **base,
                    "run_id": run_id,
                },
                "valid": not p2,
                "problems": p2,
                "warnings": w2,
            }
        )
    cleaned: list[dict[str, Any]] = clean(out)
    return cleaned


def _zoh_b_std(fit: Any) -> list[float] | None:
    from pam_control.model import zoh

    stds = (fit.K_std, fit.wn_std, fit.zeta_std)
    if any(v is None for v in stds):
        return None
    x0 = [fit.K, fit.wn, fit.zeta]
    var = [0.0, 0.0]
    for i, sd in enumerate(stds):
        h = 1e-6 * max(1.0, abs(x0[i]))
        xp, xm = list(x0), list(x0)
        xp[i] += h
        xm[i] -= h
        bp = zoh(xp[0], xp[1], xp[2], fit.Ts).b
        bm = zoh(xm[0], xm[1], xm[2], fit.Ts).b
        for j in range(2):
            var[j] += ((bp[j] - bm[j]) / (2 * h) * sd) ** 2
    return [v**0.5 for v in var]


def _source(run_id: int | None) -> str:
    return "identified" if run_id is None else f"identified (run {run_id})"


async def _db_run_id(ctx: RunsContext, svc_run: int | None) -> int | None:
    """The database id of the experiment's run, once all its data are committed."""
    rec, store = ctx.recorder, ctx.store
    if rec is None or store is None or svc_run is None:
        return None
    # The recorder sees the run's start event when the hub next pumps (within a frame).
    for _ in range(500):
        if svc_run in rec.db_ids:
            break
        await asyncio.sleep(0.01)
    fut = rec.db_ids.get(svc_run)
    if fut is None:
        return None
    rid = await asyncio.wrap_future(fut)
    for _ in range(500):  # ... and its end event after the last sample
        if store.current_run_id != rid:
            break
        await asyncio.sleep(0.01)
    await asyncio.to_thread(store.flush, 10.0)
    return rid


# -- wiring into the app ------------------------------------------------------------------------
@contextlib.asynccontextmanager
async def lifespan(app: Any) -> AsyncIterator[None]:
    """Entered by the app's lifespan once the loop service exists, before the first tick.

    Opens the run store when recording is on (``settings.record``, default True), registers the
    recorder as the service's listener, and puts the :class:`RunsContext` in ``app.state.runs``.
    On exit (after the last tick and the final delivery of events, so a run ended by shutdown is
    stored as such) it closes the store.
    """
    settings = app.state.settings
    service = app.state.service
    remote_runs = getattr(service, "runs_context", None)
    if callable(remote_runs):  # the loop process records the runs (server/remote.py)
        app.state.runs = remote_runs()
        yield
        return
    loop = asyncio.get_running_loop()

    def on_alarm(message: str) -> None:
        # From the writer thread: the alarm is raised on the loop at a tick boundary, like any
        # other change, so it reaches /api/status, every client and the run's events.
        def _raise(svc: Any) -> None:
            raise_alarm = getattr(svc, "raise_alarm", None) or svc._raise_alarm
            raise_alarm("recording", message)

        def _submit() -> None:
            if getattr(service, "_accepting", True):
                task = loop.create_task(service.apply(_raise))
                task.add_done_callback(lambda t: t.cancelled() or t.exception())

        with contextlib.suppress(RuntimeError):  # the event loop has closed
            loop.call_soon_threadsafe(_submit)

    record = bool(getattr(settings, "record", True))
    max_mb = getattr(settings, "retention_max_mb", 2048.0)
    days = getattr(settings, "retention_days", None)
    retention = Retention(
        max_bytes=None if max_mb is None else int(max_mb * 1024 * 1024),
        max_age_s=None if days is None else float(days) * 86400.0,
    )
    ctx = await asyncio.to_thread(
        make_runs_context,
        getattr(settings, "db", None),
        service,
        record,
        retention=retention,
        on_alarm=on_alarm,
    )
    app.state.runs = ctx
    if ctx.store is not None:
        log.info("recording runs to %s", ctx.db_path)
    try:
        yield
    finally:
        if ctx.recorder is not None:
            service.remove_listener(ctx.recorder)
        if ctx.store is not None:
            await asyncio.to_thread(ctx.store.close)
