"""``POST /api/runs/{id}/replay``: a recorded run replayed on a simulated plant, sim beside rig.

The replay is :func:`pam_control.replay.replay_run` -- the same function ``pam-control simulate
--from-run`` runs: the recorded settings make the law, the recorded ``ref`` column is followed,
every load, controller and model event is applied at its own tick, through the live loop's
tick. It runs in a worker thread (``asyncio.to_thread``; about 16 us a tick on the twin, so a
60 s run takes a fraction of a second), so the event loop keeps serving the stream and the
API meanwhile; one replay at a time per server (a second one meanwhile answers 409).

The reply carries the replay's columns at every ``step``-th row (``step`` = ceil(ticks /
``max_points``), the dashboard's own decimation), the recorded θ, e and u at the same rows, and
the comparison of the whole run at full resolution (``metrics``).
"""

from __future__ import annotations

import asyncio
import math
import threading
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, HTTPException
from fastapi import Path as PathParam
from pydantic import BaseModel, ConfigDict, Field

from pam_control.plants.registry import PLANTS
from pam_control.replay import ReplayError, ReplayResult, replay_run
from pam_control.runs import data as rundata
from pam_control.runs.schema import SchemaError
from server.api.errors import FieldError
from server.jsonenc import clean
from server.runs.context import RunsDep

__all__ = [
    "MAX_POINTS",
    "MAX_REPLAY_TICKS",
    "RECORDED_COLUMNS",
    "REPLAY_COLUMNS",
    "ReplayIn",
    "decimation_step",
    "replay_view",
    "router",
]

router = APIRouter(prefix="/api", tags=["runs"])

#: The replay's columns in the reply (sim), and the recording's beside them (rig).
REPLAY_COLUMNS: tuple[str, ...] = ("k", "t", "ref", "theta", "e", "u", "load_kg")
RECORDED_COLUMNS: tuple[str, ...] = ("theta", "e", "u")
#: Most points per column in a reply.
MAX_POINTS = 200_000
#: Longest run replayed: one hour at 200 Hz (about 12 s of work on the twin).
MAX_REPLAY_TICKS = 720_000

RunId = Annotated[int, PathParam(ge=1, le=2**62, description="run id, >= 1")]

_busy = threading.Lock()


class ReplayIn(BaseModel):
    """What to replay the run on."""

    model_config = ConfigDict(extra="forbid")

    plant: str = Field(
        "twin", min_length=1, max_length=20, description="one of " + ", ".join(PLANTS)
    )
    seed: int | None = Field(0, ge=0, le=2**32 - 1, description="the plant's noise seed")
    noise_std_deg: float | None = Field(
        None,
        ge=0.0,
        le=10.0,
        allow_inf_nan=False,
        description="potentiometer noise, deg (1 sigma) [0, 10]; null: the plant's own",
    )
    settle_s: float = Field(
        2.0,
        ge=0.0,
        le=60.0,
        allow_inf_nan=False,
        description="before the run's first tick, s [0, 60]: driven to where the run started",
    )
    start: Literal["recorded", "rest"] = Field(
        "recorded",
        description="the plant at the first tick: at the run's first angle, or at rest (u = 0)",
    )
    max_points: int = Field(
        4000, ge=10, le=MAX_POINTS, description=f"points per column at most [10, {MAX_POINTS}]"
    )


def decimation_step(ticks: int, max_points: int) -> int:
    """Keep every ``step``-th row: 1, or ceil(ticks / max_points) (web/js/runs/format.js's)."""
    return math.ceil(ticks / max_points) if ticks > max_points else 1


def _col(a: np.ndarray) -> list[float | None]:
    return [v if math.isfinite(v) else None for v in a.tolist()]


def replay_view(res: ReplayResult, run_id: int, body: ReplayIn) -> dict[str, Any]:
    """The reply: the replay's columns and the recording's at every ``step``-th row, metrics."""
    n = len(res.trace)
    step = decimation_step(n, body.max_points)
    c = res.comparison
    metrics = {
        "ticks": c["ticks"],
        "theta_rmse_deg": c["theta_rmse_deg"],
        "theta_max_abs_deg": c["theta_max_abs_deg"],
        "e_rmse_deg": c["e_rmse_deg"],
        "u_rmse_v": c["u_rmse_v"],
        "sim_rmse_deg": c["rmse_deg"],
        "rig_rmse_deg": c["recorded_rmse_deg"],
    }
    return clean(
        {
            "run_id": run_id,
            "plant": body.plant,
            "seed": body.seed,
            "noise_std_deg": body.noise_std_deg,
            "settle_s": body.settle_s,
            "start": body.start,
            "ticks": n,
            "step": step,
            "points": len(range(0, n, step)),
            "columns": {col: _col(res.trace[col][::step]) for col in REPLAY_COLUMNS},
            "recorded": {col: _col(res.recorded[col][::step]) for col in RECORDED_COLUMNS},
            "metrics": metrics,
            "applied": res.applied,
            "skipped": res.skipped,
            "params": res.trace.params,
        }
    )


def _replay(ctx_db: Any, run_id: int, body: ReplayIn) -> dict[str, Any]:
    """The worker thread's part: check the run, replay it, build the reply."""
    if not _busy.acquire(blocking=False):
        raise HTTPException(409, "a replay is running on this server; try again when it is done")
    try:
        try:
            con = rundata.connect_ro(ctx_db)
        except FileNotFoundError:
            raise HTTPException(404, f"no run database at {ctx_db}") from None
        try:
            r = rundata.get_run(con, run_id)
        finally:
            con.close()
        if r is None:
            raise HTTPException(404, f"run {run_id} not found")
        ticks = int(r.get("ticks") or 0)
        if ticks > MAX_REPLAY_TICKS:
            raise FieldError(
                "run_id",
                f"run {run_id} has {ticks} ticks; a replay takes at most {MAX_REPLAY_TICKS}",
                "path",
            )
        res = replay_run(
            ctx_db,
            run_id,
            plant=body.plant,
            seed=body.seed,
            settle_s=body.settle_s,
            noise_std_deg=body.noise_std_deg,
            start=body.start,
        )
        return replay_view(res, run_id, body)
    except rundata.RunNotFoundError:
        raise HTTPException(404, f"run {run_id} not found") from None
    except SchemaError as exc:
        raise HTTPException(503, str(exc)) from None
    except ReplayError as exc:
        raise FieldError("run_id", str(exc), "path") from None
    finally:
        _busy.release()


@router.post(
    "/runs/{run_id}/replay",
    responses={
        404: {"description": "no run database, or no such run"},
        409: {"description": "another replay is running"},
        422: {"description": "a bad body field, or a run that cannot be replayed"},
    },
)
async def post_replay(ctx: RunsDep, run_id: RunId, body: ReplayIn | None = None) -> dict[str, Any]:
    """Replay run ``run_id`` on a simulated plant (default the twin) and compare it with the rig.

    The body (all optional): ``plant`` (one of the simulated plants), ``seed``,
    ``noise_std_deg`` (deg), ``settle_s`` (s at u = 0 before the run's first tick),
    ``max_points`` (per column). The reply: ``columns`` (the replay's k, t, ref, θ, e, u,
    load_kg at every ``step``-th row), ``recorded`` (the run's θ, e, u at the same rows),
    ``metrics`` (over every tick: ``theta_rmse_deg`` and ``theta_max_abs_deg`` of sim - rig,
    ``e_rmse_deg`` and ``u_rmse_v`` of the differences, ``sim_rmse_deg`` and ``rig_rmse_deg``
    the tracking RMSE of each), ``applied`` and ``skipped`` events.
    """
    body = body or ReplayIn.model_validate({})
    if body.plant not in PLANTS:
        raise FieldError(
            "plant", f"{body.plant!r} is not a simulated plant (one of {', '.join(PLANTS)})"
        )
    out: dict[str, Any] = await asyncio.to_thread(_replay, ctx.db_path, run_id, body)
    return out
