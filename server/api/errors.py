"""Error replies: a 422 that names the field and its bounds and never echoes the input blindly.

FastAPI's default 422 body echoes the offending input; an ``inf`` or ``NaN`` in a request then
fails to serialise and the client gets a 500. This handler writes its own body: ``message`` (one
line: field, what is wrong, the allowed range) and ``detail`` (a list of ``loc``, ``field``,
``msg``, ``type``, and ``input`` only when it is a finite JSON scalar). At most the first
:data:`MAX_REPORTED_ERRORS` (20) errors are listed; ``omitted`` counts the rest (a body of a
thousand bad fields gets a short reply, not a long one).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

from pam_control.controllers import KINDS, GainError
from pam_control.references import ReferenceError
from server.jsonenc import JsonResponse
from server.loop.core import CommandError

__all__ = [
    "MAX_REPORTED_ERRORS",
    "FieldError",
    "controller_bounds",
    "field_bounds",
    "install_error_handlers",
]

#: Validation errors listed in a 422 reply; the rest are only counted (``omitted``).
MAX_REPORTED_ERRORS = 20

#: The tags of the controller PUT body's union (a kind, or ``preset``): pydantic puts the tag in
#: an error's ``loc`` (``["body", "asmc", "alpha"]``); the reply drops it and names the kind.
_TAGS = frozenset((*KINDS, "preset"))
_TYPE_BOUND = "one of " + ", ".join(map(repr, KINDS))


class FieldError(ValueError):
    """A bad value found by a router (beyond what the request model checks): a 422."""

    def __init__(self, field: str, message: str, where: str = "body") -> None:
        self.field = field
        self.where = where
        super().__init__(message)


def field_bounds(models: list[type[BaseModel]]) -> dict[str, str]:
    """``field -> "allowed: ..."`` text from the models' JSON schema (first model wins)."""
    out: dict[str, str] = {}
    for m in models:
        props = m.model_json_schema().get("properties", {})
        for name, prop in props.items():
            if name in out:
                continue
            text = _bound_text(prop)
            if text:
                out[name] = text
    return out


def controller_bounds() -> dict[str, dict[str, str]]:
    """``kind -> field -> bound`` text from the registry's field records (``in (0, 90] deg``)."""
    return {k: {p.name: p.bound() for p in s.params} for k, s in KINDS.items()}


def _bound_text(prop: dict[str, Any]) -> str:
    variants = prop.get("anyOf", [prop])
    parts: list[str] = []
    nullable = False
    for v in variants:
        if v.get("type") == "null":
            nullable = True
            continue
        if "enum" in v:
            parts.append("one of " + ", ".join(repr(e) for e in v["enum"]))
        elif "const" in v:
            parts.append(repr(v["const"]))
        elif v.get("type") in ("number", "integer"):
            lo = ""
            if "exclusiveMinimum" in v:
                lo = f"> {v['exclusiveMinimum']:g}"
            elif "minimum" in v:
                lo = f">= {v['minimum']:g}"
            hi = ""
            if "exclusiveMaximum" in v:
                hi = f"< {v['exclusiveMaximum']:g}"
            elif "maximum" in v:
                hi = f"<= {v['maximum']:g}"
            kind = "an integer" if v["type"] == "integer" else "a finite number"
            rng = " and ".join(p for p in (lo, hi) if p)
            parts.append(f"{kind} {rng}".strip())
    if not parts:
        return ""
    text = " or ".join(parts)
    if nullable:
        text += " (or null)"
    return text


def _safe_input(v: Any) -> Any:
    if isinstance(v, bool) or v is None:
        return v
    if isinstance(v, int):
        return v if abs(v) < 2**53 else None
    if isinstance(v, float):
        return v  # NaN/inf: null in the reply (server.jsonenc)
    if isinstance(v, str):
        # A lone surrogate ("\ud800" in JSON) cannot be encoded in the reply: escaped.
        v = v.encode("utf-8", "backslashreplace").decode("utf-8")
        return v if len(v) <= 80 else v[:77] + "..."
    return None


def _error_response(status: int, message: str, detail: list[dict[str, Any]]) -> JsonResponse:
    return JsonResponse({"message": message, "detail": detail}, status_code=status)


def install_error_handlers(app: FastAPI, bounds: dict[str, str]) -> None:
    """Register the 422 / 409 / HTTP error handlers on ``app``."""

    per_kind = controller_bounds()

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> JsonResponse:
        detail: list[dict[str, Any]] = []
        lines: list[str] = []
        errors = exc.errors()
        omitted = max(0, len(errors) - MAX_REPORTED_ERRORS)
        for err in errors[:MAX_REPORTED_ERRORS]:
            loc = [p for p in err.get("loc", ()) if isinstance(p, str | int)]
            kind: str | None = None
            if len(loc) >= 2 and loc[0] == "body" and loc[1] in _TAGS:
                kind = str(loc.pop(1))  # the union's tag: which kind the body was read as
            names = [p for p in loc if isinstance(p, str) and p not in ("body", "query", "path")]
            field = str(names[-1]) if names else (str(loc[0]) if loc else "request")
            etype = str(err.get("type", "value_error"))
            msg = str(err.get("msg", "invalid"))
            kind_fields = per_kind.get(kind or "", {})
            if etype == "json_invalid":
                field = "body"
                msg = "malformed JSON: " + str(err.get("ctx", {}).get("error", "cannot parse"))
            elif etype == "controller_type":
                field = "type"
                loc = ["body", "type"]
            elif etype == "extra_forbidden":
                if kind_fields:
                    msg = f"not a field of type {kind!r} (its fields: {', '.join(kind_fields)})"
                else:
                    msg = "unknown field (not allowed)"
            entry: dict[str, Any] = {"loc": loc, "field": field, "msg": msg, "type": etype}
            if kind is not None and kind in KINDS:
                entry["kind"] = kind
            if "input" in err and etype not in ("json_invalid", "missing"):
                safe = _safe_input(err["input"])
                if safe is not None or err["input"] is None:
                    entry["input"] = safe
            if field == "type" and (etype == "controller_type" or kind is not None):
                bound: str | None = _TYPE_BOUND
            elif kind_fields:
                bound = kind_fields.get(field)
            else:
                bound = bounds.get(field)
            if bound and etype != "extra_forbidden":
                entry["allowed"] = bound
            detail.append(entry)
            line = f"{field}: {msg}"
            if bound and etype != "extra_forbidden":
                line += f" (allowed: {bound})"
            lines.append(line)
        message = "; ".join(lines) if lines else "invalid request"
        if omitted:
            message += f"; and {omitted} more error{'s' if omitted > 1 else ''} not listed"
            return JsonResponse(
                {"message": message, "detail": detail, "omitted": omitted}, status_code=422
            )
        return _error_response(422, message, detail)

    @app.exception_handler(FieldError)
    async def _field(_request: Request, exc: FieldError) -> JsonResponse:
        entry = {"loc": [exc.where, exc.field], "field": exc.field, "msg": str(exc)}
        return _error_response(422, f"{exc.field}: {exc}", [{**entry, "type": "value_error"}])

    @app.exception_handler(GainError)
    async def _gain(_request: Request, exc: GainError) -> JsonResponse:
        field = "type" if exc.field == "kind" else exc.field
        msg = f"must be {exc.bound}"
        entry = {
            "loc": ["body", field],
            "field": field,
            "msg": msg,
            "type": "value_error",
            "allowed": exc.bound,
        }
        return _error_response(422, f"{field}: {msg}", [entry])

    @app.exception_handler(ReferenceError)
    async def _ref(_request: Request, exc: ReferenceError) -> JsonResponse:
        msg = f"must be {exc.bound}"
        entry = {"loc": ["body", exc.field], "field": exc.field, "msg": msg, "type": "value_error"}
        return _error_response(422, f"{exc.field}: {msg}", [entry])

    @app.exception_handler(CommandError)
    async def _command(_request: Request, exc: CommandError) -> JsonResponse:
        return JsonResponse({"message": str(exc), "detail": str(exc)}, status_code=exc.status_code)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_request: Request, exc: StarletteHTTPException) -> JsonResponse:
        text = str(exc.detail)
        return JsonResponse(
            {"message": text, "detail": exc.detail},
            status_code=exc.status_code,
            headers=getattr(exc, "headers", None),
        )
