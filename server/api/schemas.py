"""Request and response models of the REST API, carrying the physical bounds.

Every request model forbids unknown fields, rejects NaN and infinities, and is strict about types
(a number must be a JSON number, not a string or a boolean). Bounds that depend on the server's
configuration (a reference's peak against ``theta_limit_deg``) are checked by the router and
reported in the same 422 form.

The controller models are not written here field by field: they are generated from each kind's
:class:`~pam_control.controllers.Param` records in :data:`pam_control.controllers.KINDS`
(:func:`controller_put_model`, :func:`controller_patch_model`, :func:`controller_out_model`), so
the registry stays the one source of a field's type, default, bounds, unit and meaning, and the
OpenAPI document lists every kind.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Annotated, Any, Literal, Union

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    create_model,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticUndefined

from pam_control.controllers import KINDS, PRESETS, KindSpec, Param
from pam_control.loop import SAFE_MODES, TRACE_COLUMNS
from pam_control.plants.base import LOAD_MAX_KG
from pam_control.references import FREQ_MAX_HZ, FREQ_MIN_HZ, TABLE_MAX_POINTS
from pam_control.references import KINDS as REF_KINDS
from pam_control.runs.schema import LABEL_MAX_CHARS, NOTES_MAX_CHARS
from server.port.commands import ANNOTATION_MAX_CHARS
from server.user_presets import DESCRIPTION_MAX_CHARS, NAME_MAX_CHARS, NAME_PATTERN

__all__ = [
    "CONTROLLER_OUT",
    "CONTROLLER_PATCH",
    "CONTROLLER_PUT",
    "PUT_TAGS",
    "RAMP_S_MAX",
    "SAMPLES_LAST_MAX",
    "AnnotationIn",
    "CommandOut",
    "ControllerOutBody",
    "ControllerPatchBase",
    "ControllerPutBody",
    "LoadIn",
    "LoadOut",
    "PresetIn",
    "PresetSaveIn",
    "ReferenceIn",
    "ReferenceOut",
    "ResetOut",
    "RunMetaIn",
    "SafetyIn",
    "SafetyOut",
    "StartIn",
    "StartOut",
    "controller_out_model",
    "controller_patch_model",
    "controller_put_model",
    "patch_body_schema",
]

ANGLE_MAX_DEG = 180.0
TIME_MAX_S = 86400.0
SAMPLES_LAST_MAX = 120_000
#: Longest safe-state ramp to P0 and start ramp (s).
RAMP_S_MAX = 60.0

RefKind = Literal[
    "pure_sine", "mixed_sine", "step", "square", "triangle", "chirp", "constant", "table"
]
assert set(RefKind.__args__) == set(REF_KINDS)  # type: ignore[attr-defined]
SafeModeName = Literal["hold", "ramp", "vent"]
assert set(SafeModeName.__args__) == set(SAFE_MODES)  # type: ignore[attr-defined]

_IN = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

#: One line of text: no control characters. Text: lines and tabs allowed, no other control chars.
_ONE_LINE = r"^[^\x00-\x1f\x7f]*$"
_TEXT = r"^[^\x00-\x08\x0b-\x1f\x7f]*$"


# -- controller models, generated from the registry ---------------------------------------------
def _camel(kind: str) -> str:
    return "".join(part[:1].upper() + part[1:] for part in kind.split("_"))


def _value_type(p: Param) -> Any:
    """The Python type of a field (``Literal`` of the choices, ``int`` or ``float``)."""
    if p.type == "choice":
        return Literal[p.choices]
    return int if p.type == "int" else float


def _bounds(p: Param) -> dict[str, Any]:
    """``gt``/``ge``/``lt``/``le`` of ``Field`` from the record's bounds."""
    kw: dict[str, Any] = {}
    conv: Callable[[float], float] = int if p.type == "int" else float
    if p.lo is not None:
        kw["gt" if p.lo_open else "ge"] = conv(p.lo)
    if p.hi is not None:
        kw["lt" if p.hi_open else "le"] = conv(p.hi)
    return kw


def _describe(p: Param) -> str:
    unit = f" ({p.unit})" if p.unit else ""
    return f"{p.doc}{unit}; {p.bound()}"


def _drop_default(schema: dict[str, Any]) -> None:
    # A PATCH field is optional but not nullable: "omitted" is not a value worth documenting.
    schema.pop("default", None)


#: The default of a field that may be omitted but not null (typed Any for the type checker).
_OMITTED: Any = None


def _not_null(v: object) -> object:
    if v is None:
        raise ValueError("must not be null (omit the field to keep it)")
    return v


def controller_put_model(s: KindSpec) -> type[BaseModel]:
    """The whole configuration of kind ``s`` (PUT): required fields without a default."""
    fields: dict[str, Any] = {
        "type": (Literal[s.kind], Field(description=f"controller kind: {s.title}")),
    }
    for p in s.params:
        t = _value_type(p)
        default = PydanticUndefined if p.required else p.default
        fields[p.name] = (
            t | None if p.nullable else t,
            Field(default, description=_describe(p), **_bounds(p)),
        )
    model: type[BaseModel] = create_model(
        f"Controller{_camel(s.kind)}",
        __config__=_IN,
        __doc__=f"A whole configuration of {s.title} (PUT /api/controller).",
        **fields,
    )
    return model


class ControllerPatchBase(BaseModel):
    """Some fields of one controller kind (PATCH /api/controller); at least one."""

    model_config = _IN

    @model_validator(mode="after")
    def _not_empty(self) -> ControllerPatchBase:
        if not self.model_fields_set:
            raise ValueError("give at least one of " + ", ".join(type(self).model_fields))
        return self

    def changes(self) -> dict[str, Any]:
        """Only the fields the request gave."""
        return {f: getattr(self, f) for f in self.model_fields_set}


def controller_patch_model(s: KindSpec) -> type[ControllerPatchBase]:
    """Some fields of kind ``s`` (PATCH); ``null`` only for the nullable ones."""
    fields: dict[str, Any] = {
        "type": (
            Annotated[Literal[s.kind], BeforeValidator(_not_null)],
            Field(None, description=f"controller kind: {s.title}", json_schema_extra=_drop_default),
        ),
    }
    for p in s.params:
        t = _value_type(p)
        typ = t | None if p.nullable else Annotated[t, BeforeValidator(_not_null)]
        fields[p.name] = (
            typ,
            Field(None, description=_describe(p), json_schema_extra=_drop_default, **_bounds(p)),
        )
    model: type[ControllerPatchBase] = create_model(
        f"ControllerPatch{_camel(s.kind)}",
        __base__=ControllerPatchBase,
        __doc__=f"Some fields of {s.title} (PATCH /api/controller).",
        **fields,
    )
    return model


def controller_out_model(s: KindSpec) -> type[BaseModel]:
    """The configuration of kind ``s`` in force, with ``k`` and ``preset``."""
    fields: dict[str, Any] = {"type": (Literal[s.kind], ...)}
    for p in s.params:
        t = _value_type(p)
        fields[p.name] = (t | None if p.nullable else t, Field(description=_describe(p)))
    fields["k"] = (
        int | None,
        Field(None, description="the first tick with this configuration (on a change)"),
    )
    fields["preset"] = (
        str | None,
        Field(None, description="the preset the configuration was last set from, or null"),
    )
    model: type[BaseModel] = create_model(
        f"Controller{_camel(s.kind)}Out",
        __doc__=f"{s.title}: the configuration in force.",
        **fields,
    )
    return model


class PresetIn(BaseModel):
    """A preset by name, built-in or user-defined (PUT /api/controller)."""

    model_config = _IN

    preset: str = Field(
        min_length=1,
        max_length=NAME_MAX_CHARS,
        description="a built-in preset ("
        + ", ".join(PRESETS)
        + ") or a user preset's name (GET /api/controller/presets)",
    )


class PresetSaveIn(BaseModel):
    """Save a user preset (POST /api/controller/presets): a body, or the settings in force."""

    model_config = _IN

    name: str = Field(
        min_length=1,
        max_length=NAME_MAX_CHARS,
        pattern=NAME_PATTERN,
        description=f"1-{NAME_MAX_CHARS} characters: a letter or digit, then letters, digits, "
        "'_', '-', '.'; not a built-in preset's name",
    )
    description: str = Field(
        "", max_length=DESCRIPTION_MAX_CHARS, pattern=_ONE_LINE, description="what it is for"
    )
    controller: dict[str, Any] | None = Field(
        None, description="a whole controller body of any kind (as PUT /api/controller takes)"
    )
    from_current: bool = Field(False, description="save the controller settings in force")
    overwrite: bool = Field(False, description="replace a user preset of this name")

    @model_validator(mode="after")
    def _one_source(self) -> PresetSaveIn:
        if (self.controller is None) == (not self.from_current):
            raise ValueError("give exactly one of 'controller' (a body) and 'from_current': true")
        return self


class RunMetaIn(BaseModel):
    """A run's label and notes (PATCH /api/runs/{id}); null or "" clears one."""

    model_config = _IN

    label: str | None = Field(
        None,
        max_length=LABEL_MAX_CHARS,
        pattern=_ONE_LINE,
        description=f"a short name, one line, at most {LABEL_MAX_CHARS} characters",
    )
    notes: str | None = Field(
        None,
        max_length=NOTES_MAX_CHARS,
        pattern=_TEXT,
        description=f"free text (lines and tabs allowed), at most {NOTES_MAX_CHARS} characters",
    )

    @model_validator(mode="after")
    def _something(self) -> RunMetaIn:
        if not self.model_fields_set:
            raise ValueError("give 'label' and/or 'notes'")
        return self

    def changes(self) -> dict[str, str | None]:
        """The fields given, "" (or only blanks) as None."""
        out: dict[str, str | None] = {}
        for name in sorted(self.model_fields_set):
            v = getattr(self, name)
            out[name] = v if isinstance(v, str) and v.strip() else None
        return out


class AnnotationIn(BaseModel):
    """A note for the record (POST /api/annotations): at tick ``k`` (default: now, in the run
    in progress; or a tick of a recorded run), or ``run_id`` with ``t`` (run time) or ``k``."""

    model_config = _IN

    text: str = Field(
        min_length=1,
        max_length=ANNOTATION_MAX_CHARS,
        pattern=_TEXT,
        description=f"the note, 1 to {ANNOTATION_MAX_CHARS} characters (lines and tabs allowed)",
    )
    k: int | None = Field(
        None, ge=0, le=2**62, description="the tick noted (default: now, in the run in progress)"
    )
    run_id: int | None = Field(
        None, ge=1, le=2**62, description="a recorded run (with t or k); default: the live run"
    )
    t: float | None = Field(
        None, ge=0.0, le=10 * TIME_MAX_S, description="run time (s) in run_id, from its start"
    )


class StartIn(BaseModel):
    """Optional body of POST /api/start."""

    model_config = _IN

    label: str | None = Field(
        None,
        max_length=LABEL_MAX_CHARS,
        pattern=_ONE_LINE,
        description=f"the run's label (one line, at most {LABEL_MAX_CHARS} characters)",
    )


#: Per kind: the PUT, PATCH and reply models.
CONTROLLER_PUT: dict[str, type[BaseModel]] = {k: controller_put_model(s) for k, s in KINDS.items()}
CONTROLLER_PATCH: dict[str, type[ControllerPatchBase]] = {
    k: controller_patch_model(s) for k, s in KINDS.items()
}
CONTROLLER_OUT: dict[str, type[BaseModel]] = {k: controller_out_model(s) for k, s in KINDS.items()}
#: The tags of the PUT body: every kind, and ``preset``.
PUT_TAGS: tuple[str, ...] = (*KINDS, "preset")

_TYPE_BOUND = "one of " + ", ".join(map(repr, KINDS))


def _put_tag(v: Any) -> str | None:
    """Which model a PUT body is: its ``type``, or ``preset`` for ``{"preset": ...}``."""
    if isinstance(v, dict):
        t = v.get("type")
        if isinstance(t, str):
            return t
        if "type" not in v and "preset" in v:
            return "preset"
        return None
    if isinstance(v, PresetIn):
        return "preset"
    t = getattr(v, "type", None)
    return t if isinstance(t, str) else None


if TYPE_CHECKING:
    ControllerPutBody = BaseModel
    ControllerOutBody = dict[str, Any]
else:
    ControllerPutBody = Annotated[
        Union[
            (
                *(Annotated[m, Tag(k)] for k, m in CONTROLLER_PUT.items()),
                Annotated[PresetIn, Tag("preset")],
            )
        ],
        Discriminator(
            _put_tag,
            custom_error_type="controller_type",
            custom_error_message=f"type must be {_TYPE_BOUND} (or give only 'preset')",
        ),
    ]
    ControllerOutBody = Annotated[
        Union[tuple(CONTROLLER_OUT.values())],  # noqa: UP007
        Field(discriminator="type"),
    ]


def patch_body_schema() -> dict[str, Any]:
    """The OpenAPI schema of the PATCH body: any one kind's fields (``anyOf`` the kinds)."""
    return {
        "anyOf": [m.model_json_schema() for m in CONTROLLER_PATCH.values()],
        "description": "some fields of the kind in force; with 'type' of another kind, that "
        "kind's defaults and the given fields",
    }


# -- safety ---------------------------------------------------------------------------------------
class SafetyIn(BaseModel):
    """Safe-state settings (PUT /api/safety); give at least one."""

    model_config = _IN

    estop: Annotated[SafeModeName, BeforeValidator(_not_null)] = Field(
        _OMITTED,
        description="safe state after an e-stop: hold, ramp (to P0) or vent",
        json_schema_extra=_drop_default,
    )
    ramp_s: Annotated[float, BeforeValidator(_not_null)] = Field(
        _OMITTED,
        gt=0.0,
        le=RAMP_S_MAX,
        description="duration of a ramp to P0 (s), in (0, 60]",
        json_schema_extra=_drop_default,
    )
    start_ramp_s: Annotated[float, BeforeValidator(_not_null)] = Field(
        _OMITTED,
        ge=0.0,
        le=RAMP_S_MAX,
        description="a start ramps the reference in from the measured angle over this (s), "
        "in [0, 60]; 0: no ramp",
        json_schema_extra=_drop_default,
    )

    @model_validator(mode="after")
    def _not_empty(self) -> SafetyIn:
        if not self.model_fields_set:
            raise ValueError("give at least one of estop, ramp_s, start_ramp_s")
        return self

    def changes(self) -> dict[str, Any]:
        """Only the fields the request gave."""
        return {f: getattr(self, f) for f in self.model_fields_set}


class SafetyOut(BaseModel):
    """Safe-state settings in force and the safe state now (GET/PUT /api/safety)."""

    estop: SafeModeName = Field(description="safe state after an e-stop")
    ramp_s: float = Field(description="duration of a ramp to P0 (s)")
    start_ramp_s: float = Field(description="start ramp of the reference (s); 0: none")
    modes: list[str] = Field(description="the safe-state modes")
    per_cause: dict[str, str] = Field(description="the safe-state mode for every trip cause")
    active: dict[str, Any] | None = Field(
        description="the safe state now (mode, cause, u_start, k_start, ramp_ticks); null while "
        "running"
    )
    k: int | None = Field(None, description="the first tick with the change (on a PUT)")


class ReferenceIn(BaseModel):
    """A reference trajectory (PUT /api/reference); its peak must stay within theta_limit_deg."""

    model_config = _IN

    kind: RefKind = Field(description="trajectory kind (hyphens accepted: pure-sine)")
    amplitude_deg: float = Field(
        default=20.0, ge=0.0, le=ANGLE_MAX_DEG, description="amplitude A (deg); not a table's"
    )
    freq_hz: float = Field(
        default=0.1, ge=FREQ_MIN_HZ, le=FREQ_MAX_HZ, description="frequency f (Hz)"
    )
    offset_deg: float = Field(
        default=0.0, ge=-ANGLE_MAX_DEG, le=ANGLE_MAX_DEG, description="offset (deg)"
    )
    step_time_s: float = Field(
        default=1.0, ge=0.0, le=TIME_MAX_S, description="step time (s), step"
    )
    freq_end_hz: float = Field(
        default=1.0, ge=FREQ_MIN_HZ, le=FREQ_MAX_HZ, description="final frequency (Hz), chirp"
    )
    chirp_duration_s: float = Field(
        default=20.0, gt=0.0, le=TIME_MAX_S, description="sweep duration (s), chirp"
    )
    table: list[Annotated[list[float], Field(min_length=2, max_length=2)]] | None = Field(
        default=None,
        min_length=1,
        max_length=TABLE_MAX_POINTS,
        description="table: the points [t (s), r (deg)], t increasing, linearly interpolated "
        f"and held at the ends; r = offset_deg + table(t); 1 to {TABLE_MAX_POINTS} points",
    )

    @field_validator("kind", mode="before")
    @classmethod
    def _hyphens(cls, v: object) -> object:
        return v.replace("-", "_") if isinstance(v, str) else v


class ReferenceOut(BaseModel):
    """The reference in force; ``k``: the tick it applied at (on a change)."""

    kind: str
    amplitude_deg: float
    freq_hz: float
    offset_deg: float
    step_time_s: float
    freq_end_hz: float
    chirp_duration_s: float
    table: list[list[float]] | None = Field(default=None, description="table: its points")
    k: int | None = None
    changed: bool | None = Field(
        None,
        description="on a PUT: false when the reference was already in force (nothing changed)",
    )


class LoadIn(BaseModel):
    """A load step (POST /api/load)."""

    model_config = _IN

    mass_kg: float = Field(ge=0.0, le=LOAD_MAX_KG, description="hanging load mass (kg)")


class LoadOut(BaseModel):
    """The load in force; ``k``: the tick it applied at (on a change)."""

    mass_kg: float
    k: int | None = None
    changed: bool | None = Field(
        default=None, description="POST: false when the mass was already in force (no event)"
    )
    simulated: bool = Field(
        default=True, description="false on a real rig: the load is a label, not a mass"
    )
    note: str | None = Field(
        default=None, description="what the load means on this plant, when it is not a mass"
    )


class CommandOut(BaseModel):
    """Reply to start / stop / reset / estop."""

    k: int = Field(description="the tick at whose boundary the command applied")
    state: Literal["stopped", "running", "safe"]
    changed: bool = Field(description="false when the command found the loop already there")
    run_id: int | None = Field(description="run in progress after the command, if any")


class StartOut(CommandOut):
    """Reply to start: the command's, and the label the run got (if one was given)."""

    label: str | None = Field(None, description="the run's label, as stored")
    db_run_id: int | None = Field(None, description="the run's id in the run database")


class ResetOut(CommandOut):
    """Reply to reset: the command's, and what a reset keeps and clears."""

    keeps: list[str] = Field(description="what a reset leaves as it was")
    clears: list[str] = Field(description="what a reset puts back to rest or clears")


# ---------------------------------------------------------------- dashboard layouts
#: The trace columns a layout's chart may draw (every trace column after k and t).
LAYOUT_SIGNALS: tuple[str, ...] = tuple(c for c in TRACE_COLUMNS if c not in ("k", "t"))
LAYOUT_MAX_CHARTS = 12
LAYOUT_MAX_SIGNALS = 8
LAYOUT_NAME_MAX_CHARS = 64
#: A layout's name: 1 to 64 letters, digits, blanks and ``_ . -``, not starting with a blank.
LAYOUT_NAME_PATTERN = r"^[A-Za-z0-9_.-][A-Za-z0-9 _.-]{0,63}$"
#: The longest numeric window (s): a day; ``"run"`` is the whole run.
LAYOUT_WINDOW_MAX_S = 86_400.0
#: A fixed y range's bound (any unit: deg, V, kg).
LAYOUT_Y_MAX = 1e6

LayoutSignal = Literal[LAYOUT_SIGNALS]  # type: ignore[valid-type]


class LayoutYRange(BaseModel):
    """A chart's fixed y range (the unit of its signals)."""

    model_config = _IN

    min: float = Field(ge=-LAYOUT_Y_MAX, le=LAYOUT_Y_MAX, description="lower bound")
    max: float = Field(ge=-LAYOUT_Y_MAX, le=LAYOUT_Y_MAX, description="upper bound")

    @model_validator(mode="after")
    def _ordered(self) -> LayoutYRange:
        if not self.max > self.min:
            raise ValueError(f"max ({self.max:g}) must exceed min ({self.min:g})")
        return self


class LayoutChartIn(BaseModel):
    """One chart of a layout: the trace columns it draws and its y range."""

    model_config = _IN

    signals: list[LayoutSignal] = Field(
        min_length=1,
        max_length=LAYOUT_MAX_SIGNALS,
        description=f"1 to {LAYOUT_MAX_SIGNALS} trace columns ({', '.join(LAYOUT_SIGNALS)})",
    )
    y: Any = Field("auto", description='"auto" (autoscale) or {"min", "max"} (fixed)')

    @field_validator("y", mode="before")
    @classmethod
    def _y(cls, v: Any) -> Any:
        # One error at "y" (a union would name its branches instead of the field).
        if v == "auto":
            return "auto"
        if not isinstance(v, dict):
            raise ValueError('"auto" or {"min": number, "max": number} (min < max)')
        try:
            return LayoutYRange.model_validate(v).model_dump()
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(x) for x in first["loc"])
            raise ValueError(
                f"{where + ': ' if where else ''}{first['msg']} "
                f"(min < max, each within ±{LAYOUT_Y_MAX:g})"
            ) from None

    @field_validator("signals")
    @classmethod
    def _distinct(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError("a signal is listed twice")
        return v


class LayoutIn(BaseModel):
    """A dashboard layout (PUT /api/layouts/{name}); the name is the path's."""

    model_config = _IN

    window_s: Any = Field(
        10.0, description=f'seconds shown, 1 to {LAYOUT_WINDOW_MAX_S:g}, or "run" (whole run)'
    )
    charts: list[LayoutChartIn] = Field(
        min_length=1,
        max_length=LAYOUT_MAX_CHARTS,
        description=f"1 to {LAYOUT_MAX_CHARTS} charts, top to bottom",
    )
    readouts: bool = Field(False, description="show the latest value of every series")

    @field_validator("window_s", mode="before")
    @classmethod
    def _window(cls, v: Any) -> Any:
        # One error at "window_s" (a union would name its branches instead of the field).
        if v == "run":
            return "run"
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        if not ok or not 1.0 <= v <= LAYOUT_WINDOW_MAX_S:
            raise ValueError(f'seconds in [1, {LAYOUT_WINDOW_MAX_S:g}] or "run" (the whole run)')
        return float(v)
