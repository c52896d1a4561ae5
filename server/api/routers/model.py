"""``/api/model``: the ARX model the law is designed on, and switching it.

``GET`` shows the model in force with the +/- of its fit when known, its poles and continuous
equivalent. ``PUT`` switches it: the model is checked for the law
(:func:`pam_control.controllers.design_problems`: b1 away from zero, stable poles, a zero inside
the unit circle; ARX(2, 2) and the loop's Ts by the request model), refused with a 422 naming the
field, and goes through the loop's command queue like any other change (applied at a tick
boundary, a ``model`` event to every client and into the run); the reply says at which k.
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field

from pam_control.controllers import B1_MIN, design_problems
from pam_control.model import ArxModel, continuous
from server.api.errors import FieldError
from server.jsonenc import clean
from server.port.commands import SetModel
from server.runs.context import RunsDep, require_service

__all__ = ["ModelIn", "model_view", "router"]

router = APIRouter(prefix="/api", tags=["model"])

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


def model_view(model: ArxModel, source: str, info: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``/api/model`` body: coefficients, their +/- when known, poles, (K, wn, zeta)."""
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


@router.get("/model")
def get_model(ctx: RunsDep) -> dict[str, Any]:
    """The model the law uses now, with the +/- of its fit when known."""
    svc = require_service(ctx)
    st = svc.status()
    m: ArxModel = st.model
    return model_view(m, st.model_source, ctx.model_info.get((m.a, m.b)))


@router.put("/model")
async def put_model(ctx: RunsDep, body: ModelIn) -> dict[str, Any]:
    """Switch the law's design model at the next tick boundary (an event like any other)."""
    svc = require_service(ctx)
    if body.Ts is not None and abs(body.Ts - svc.Ts) > 1e-12:
        raise FieldError("Ts", f"must equal the loop's sample time {svc.Ts} s (got {body.Ts})")
    problems, warnings = design_problems(body.a, body.b, body.b_std)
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
        applied = await svc.send(SetModel(model, body.source))
    except ValueError as exc:
        raise FieldError("model", str(exc)) from None
    return {
        "k": applied.k,
        "model": model_view(model, body.source, known),
        "warnings": warnings,
    }
