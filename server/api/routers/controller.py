"""``/api/controller``: the law in force (any kind), its presets and the kinds' fields.

``GET/PUT/PATCH /api/controller`` read and change the controller at the next tick boundary: a
whole body of any kind or ``{"preset": NAME}`` (PUT), or some fields (PATCH; with ``type`` of
another family, that kind's defaults plus the given fields). Switching kind goes through
:func:`pam_control.controllers.switch_controller` (bumpless: the new law starts from the command
applied, on the same design model). On a plant that is not simulated, a configuration in the
paper's mode needs ``?confirm=paper`` (409 otherwise). ``GET /api/controller/presets`` and
``GET /api/controller/kinds`` describe what can be set; every request and reply model is
generated from the registry's field records (:mod:`server.api.schemas`). The user presets file is
read and written off the event loop, bounded (:mod:`server.user_presets`): a file that is not a
presets file is a 503 naming it, or the list's ``problem``.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Depends, HTTPException, Query, Request, Response
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError

from pam_control.controllers import (
    KINDS,
    PRESETS,
    ConfigBase,
    GainError,
    config_from_dict,
    describe_kinds,
)
from pam_control.runs import data as rundata
from server.api.deps import PortDep, SettingsDep
from server.api.errors import FieldError
from server.api.schemas import (
    CONTROLLER_PATCH,
    ControllerOutBody,
    ControllerPutBody,
    PresetIn,
    PresetSaveIn,
    patch_body_schema,
)
from server.port.commands import Applied, ControllerReply, PatchController, SetController
from server.user_presets import (
    NAME_MAX_CHARS,
    NAME_PATTERN,
    PresetsFileError,
    UserPreset,
    UserPresets,
    builtin_clash,
    check_name,
    presets_path,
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


def get_user_presets(request: Request) -> UserPresets:
    """The app's user presets: the file beside its run database (made on first use)."""
    store: UserPresets | None = getattr(request.app.state, "user_presets", None)
    if store is None:
        runs = getattr(request.app.state, "runs", None)
        settings = request.app.state.settings
        db = runs.db_path if runs is not None else rundata.resolve_db_path(settings.db)
        store = UserPresets(presets_path(db))
        request.app.state.user_presets = store
    return store


UserPresetsDep = Annotated[UserPresets, Depends(get_user_presets)]


def _file_error(exc: PresetsFileError) -> HTTPException:
    return HTTPException(503, str(exc))


def _pick(name: str, mine: list[UserPreset]) -> ConfigBase:
    found = next((p for p in mine if p.name == name), None)
    if found is None:
        names = [*PRESETS, *(p.name for p in mine)]
        raise GainError("preset", name, "one of " + ", ".join(map(repr, names)))
    if found.config is None:
        raise GainError("preset", name, f"a preset whose body validates ({found.problem})")
    return found.config


def resolve_preset(name: str, users: UserPresets) -> ConfigBase:
    """The configuration of preset ``name``: a built-in one, else a user one.

    Reads the file on the calling thread: a route awaits :func:`resolve_preset_async`.

    Raises
    ------
    GainError
        Naming ``preset``: no such preset (listing them), or a user preset whose body no longer
        validates (a 422).
    HTTPException
        503: the presets file cannot be read (naming it and why).
    """
    if name in PRESETS:
        return PRESETS[name].config
    try:
        mine = users.read_all()
    except PresetsFileError as exc:
        raise _file_error(exc) from None
    return _pick(name, mine)


async def resolve_preset_async(name: str, users: UserPresets) -> ConfigBase:
    """:func:`resolve_preset` with the file read off the event loop (the same errors)."""
    if name in PRESETS:
        return PRESETS[name].config
    try:
        mine = await users.read_all_async()
    except PresetsFileError as exc:
        raise _file_error(exc) from None
    return _pick(name, mine)


def _out(config: ConfigBase, preset: str | None, k: int | None) -> dict[str, Any]:
    return {**config.to_dict(), "k": k, "preset": preset}


def _applied(applied: Applied[ControllerReply]) -> dict[str, Any]:
    """The reply of a change: the settings in force right after it, from the loop's answer."""
    return _out(applied.value["controller"], applied.value["preset"], applied.k)


@router.get("/controller", response_model=ControllerOutBody)
async def get_controller(service: PortDep) -> dict[str, Any]:
    """The configuration in force (``type`` and its fields), ``k: null`` and ``preset``."""
    st = service.status()
    return _out(st.controller, st.preset, None)


@router.put("/controller", response_model=ControllerOutBody, responses=_PAPER_409)
async def put_controller(
    body: ControllerPutBody, service: PortDep, users: UserPresetsDep, confirm: Confirm = None
) -> dict[str, Any]:
    """Replace the whole configuration, of any kind, or apply ``{"preset": NAME}`` (a built-in
    or a user preset, alike).

    The reply's ``k`` is the first tick with it; a change of kind is bumpless (the new law
    starts from the command applied).
    """
    m: BaseModel = body
    name: str | None = None
    if isinstance(m, PresetIn):
        name = str(m.preset)
        cfg = await resolve_preset_async(name, users)
    else:
        cfg = config_from_dict(m.model_dump(), whole=True)  # GainError -> 422
    cmd = SetController(cfg, preset=name, confirm_paper=confirm == "paper")
    return _applied(await service.send(cmd))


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
    service: PortDep,
    body: Annotated[dict[str, Any], Body()],
    confirm: Confirm = None,
) -> dict[str, Any]:
    """Change some fields of the kind in force; ``null`` clears a nullable field.

    With ``type`` of another family, the fields are that kind's: its defaults plus the ones
    given. A field the kind does not have is a 422 naming it and listing the kind's fields.
    """
    kind = body.get("type", service.status().controller.kind)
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
    cmd = PatchController(changes, confirm_paper=confirm == "paper")
    return _applied(await service.send(cmd))


@router.get("/controller/presets")
async def get_presets(settings: SettingsDep, users: UserPresetsDep) -> dict[str, Any]:
    """The built-in and the user presets: ``{"default", "presets": [{"name", "description",
    "body", "builtin"}], "file"}``; a user preset also has ``saved_at`` (and ``problem`` when
    its body no longer validates: it cannot be applied).

    ``default`` is the server's start-up preset (``--preset``, ``hardware`` unless changed).
    Every ``body`` is accepted unchanged by ``PUT /api/controller``, and every ``name`` by
    ``PUT /api/controller {"preset": name}``.
    """
    try:
        mine = [p.view() for p in await users.read_all_async()]
        problem = None
    except PresetsFileError as exc:  # the built-in ones are still there
        mine, problem = [], str(exc)
    out: dict[str, Any] = {
        "default": settings.preset,
        "presets": [
            {"name": p.name, "description": p.description, "body": p.body(), "builtin": True}
            for p in PRESETS.values()
        ]
        + mine,
        "file": str(users.path),
    }
    if problem is not None:
        out["problem"] = problem
    return out


@router.post(
    "/controller/presets",
    status_code=201,
    responses={
        409: {"description": "the name is a built-in preset's, or a user preset's already"},
        503: {"description": "the presets file cannot be read (it is left untouched)"},
    },
)
async def save_preset(
    body: PresetSaveIn, service: PortDep, users: UserPresetsDep
) -> dict[str, Any]:
    """Save a user preset: ``{"name", "controller": body}`` (a whole body of any kind,
    validated as ``PUT /api/controller`` does) or ``{"name", "from_current": true}`` (the
    settings in force); ``description`` optional; ``overwrite: true`` replaces one of the same
    name. The reply is the preset as listed."""
    if body.from_current:
        cfg = service.status().controller
    else:
        assert body.controller is not None
        try:
            cfg = config_from_dict(body.controller, whole=True)
        except GainError as exc:  # name the field inside the body
            raise GainError(f"controller.{exc.field}", exc.value, exc.bound) from None
    try:
        saved = await users.save_async(body.name, cfg, body.description, overwrite=body.overwrite)
    except FileExistsError as exc:
        raise HTTPException(409, str(exc)) from None
    except PresetsFileError as exc:
        raise _file_error(exc) from None
    except OSError as exc:
        raise HTTPException(503, f"presets file {users.path} cannot be written: {exc}") from None
    return saved.view()


PresetName = Annotated[
    str,
    PathParam(
        min_length=1,
        max_length=NAME_MAX_CHARS,
        description="a user preset's name (built-in ones cannot be deleted)",
    ),
]


@router.delete(
    "/controller/presets/{name}",
    status_code=204,
    responses={
        404: {"description": "no user preset of this name"},
        409: {"description": "a built-in preset"},
    },
)
async def delete_preset(name: PresetName, users: UserPresetsDep) -> Response:
    """Delete a user preset (204). A controller set from it keeps running; only the name
    goes."""
    clash = builtin_clash(name)
    if clash is not None:
        raise HTTPException(409, f"preset {clash!r} is built in and cannot be deleted")
    if not re.match(NAME_PATTERN, name):
        try:
            check_name(name)
        except GainError as exc:  # 422 naming it and the rule
            raise FieldError("name", f"must be {exc.bound}", "path") from None
    try:
        found = await users.delete_async(name)
    except PresetsFileError as exc:
        raise _file_error(exc) from None
    if not found:
        raise HTTPException(404, f"no user preset {name!r}")
    return Response(status_code=204)


@router.get("/controller/kinds")
async def get_kinds() -> dict[str, Any]:
    """Every kind for a generated form: ``type``, ``title``, ``fields`` (with bounds, units,
    defaults), ``defaults``, ``signals``, ``batched``."""
    return {"kinds": describe_kinds()}
