"""``/api/controller``: the law in force (any kind), its presets and the kinds' fields.

``GET/PUT/PATCH /api/controller`` read and change the controller at the next tick boundary: a
whole body of any kind or ``{"preset": NAME}`` (PUT), or some fields (PATCH; with ``type`` of
another family, that kind's defaults plus the given fields). Switching kind goes through
:func:`pam_control.controllers.switch_controller` (bumpless: the new law starts from the command
applied, on the same design model). On a plant that is not simulated, a configuration in the
paper's mode needs ``?confirm=paper`` (409 otherwise). ``GET /api/controller/presets`` and
``GET /api/controller/kinds`` describe what can be set; every request and reply model is
generated from the registry's field records (:mod:`server.schemas`).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Query
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError

from pam_control.controllers import (
    KINDS,
    PRESETS,
    config_from_dict,
    describe_kinds,
    preset,
)

from ..deps import ServiceDep, SettingsDep
from ..schemas import (
    CONTROLLER_PATCH,
    ControllerOutBody,
    ControllerPutBody,
    PresetIn,
    patch_body_schema,
)

__all__ = ["router"]

router = APIRouter(prefix="/api", tags=["controller"])

_PAPER_409: dict[int | str, dict[str, Any]] = {
    409: {
        "description": "paper mode on a plant that is not simulated, without ?confirm=paper; "
        "or a law that cannot run on the design model in force"
    }
}

Confirm = Annotated[
    Literal["paper"] | None,
    Query(
        description="'paper': confirm a configuration in the paper's mode on a real rig (it "
        "winds up under saturation)"
    ),
]


def _out(service: Any, k: int | None) -> dict[str, Any]:
    return {**service.controller.config.to_dict(), "k": k, "preset": service.preset}


@router.get("/controller", response_model=ControllerOutBody)
async def get_controller(service: ServiceDep) -> dict[str, Any]:
    """The configuration in force (``type`` and its fields), ``k: null`` and ``preset``."""
    return _out(service, None)


@router.put("/controller", response_model=ControllerOutBody, responses=_PAPER_409)
async def put_controller(
    body: ControllerPutBody, service: ServiceDep, confirm: Confirm = None
) -> dict[str, Any]:
    """Replace the whole configuration, of any kind, or apply ``{"preset": NAME}``.

    The reply's ``k`` is the first tick with it; a change of kind is bumpless (the new law
    starts from the command applied).
    """
    m: BaseModel = body
    name: str | None = None
    if isinstance(m, PresetIn):
        name = str(m.preset)
        cfg = preset(name).config
    else:
        cfg = config_from_dict(m.model_dump(), whole=True)  # GainError -> 422
    applied = await service.set_controller(cfg, preset=name, confirm_paper=confirm == "paper")
    return _out(service, applied.k)


@router.patch(
    "/controller",
    response_model=ControllerOutBody,
    responses=_PAPER_409,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": patch_body_schema()}},
        }
    },
)
async def patch_controller(
    service: ServiceDep,
    body: Annotated[dict[str, Any], Body()],
    confirm: Confirm = None,
) -> dict[str, Any]:
    """Change some fields of the kind in force; ``null`` clears a nullable field.

    With ``type`` of another family, the fields are that kind's: its defaults plus the ones
    given. A field the kind does not have is a 422 naming it and listing the kind's fields.
    """
    cur = service.controller.config
    kind = body.get("type", cur.kind)
    if not isinstance(kind, str) or kind not in KINDS:
        raise RequestValidationError(
            [
                {
                    "type": "controller_type",
                    "loc": ("body", "type"),
                    "msg": "type must be one of " + ", ".join(map(repr, KINDS)),
                    "input": kind,
                }
            ]
        )
    try:
        changes = CONTROLLER_PATCH[kind].model_validate(body).changes()
    except ValidationError as exc:
        errors = []
        for err in exc.errors():
            e = dict(err)
            e["loc"] = ("body", kind, *err.get("loc", ()))
            errors.append(e)
        raise RequestValidationError(errors) from None
    applied = await service.patch_controller(changes, confirm_paper=confirm == "paper")
    return _out(service, applied.k)


@router.get("/controller/presets")
async def get_presets(settings: SettingsDep) -> dict[str, Any]:
    """The built-in presets: ``{"default", "presets": [{"name", "description", "body"}]}``.

    ``default`` is the server's start-up preset (``--preset``, ``hardware`` unless changed).
    Every ``body`` is accepted unchanged by ``PUT /api/controller``.
    """
    return {
        "default": settings.preset,
        "presets": [
            {"name": p.name, "description": p.description, "body": p.body()}
            for p in PRESETS.values()
        ],
    }


@router.get("/controller/kinds")
async def get_kinds() -> dict[str, Any]:
    """Every kind for a generated form: ``type``, ``title``, ``fields`` (with bounds, units,
    defaults), ``defaults``, ``signals``, ``batched``."""
    return {"kinds": describe_kinds()}
