"""``/api/layouts``: the dashboard's chart layouts saved on the server, to share by name.

- ``GET /api/layouts/signals``: the trace columns a chart may draw, their units, and the bounds
  (charts, signals per chart, windows); the page builds its pickers from this.
- ``GET /api/layouts``: every saved layout; ``GET /api/layouts/{name}``: one (404 if none).
- ``PUT /api/layouts/{name}``: save (create or replace) a layout
  (:class:`~server.api.schemas.LayoutIn`); 201 when new, 200 when replaced.
- ``DELETE /api/layouts/{name}``: 204, or 404.

Saving or deleting is a change: a viewer's is a 403 naming the role, as for every change
(:mod:`server.api.security`). The control lock does not apply (:func:`server.api.access.is_change`):
a layout changes what a page draws, not the rig or its record, so a colleague arranging charts
does not take the rig from the operator who drives it, and the driver keeps the lock.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request, Response
from fastapi import Path as PathParam

from pam_control.runs import data as rundata
from pam_control.runs.export import TRACE_UNITS
from server.api.schemas import (
    LAYOUT_MAX_CHARTS,
    LAYOUT_MAX_SIGNALS,
    LAYOUT_NAME_MAX_CHARS,
    LAYOUT_NAME_PATTERN,
    LAYOUT_SIGNALS,
    LAYOUT_WINDOW_MAX_S,
    LayoutIn,
)
from server.runs.layouts import MAX_LAYOUTS, LayoutsFileError, UserLayouts, layouts_path

router = APIRouter(prefix="/api/layouts", tags=["layouts"])

#: The windows the page offers (s); any 1 .. LAYOUT_WINDOW_MAX_S is accepted from a script.
WINDOW_CHOICES_S = (10, 30, 60, 600)

LayoutName = Annotated[
    str,
    PathParam(
        min_length=1,
        max_length=LAYOUT_NAME_MAX_CHARS,
        pattern=LAYOUT_NAME_PATTERN,
        description=f"1 to {LAYOUT_NAME_MAX_CHARS} letters, digits, blanks and _ . -",
    ),
]


def get_layouts(request: Request) -> UserLayouts:
    """The app's layouts file, beside its run database (made on first use)."""
    store: UserLayouts | None = getattr(request.app.state, "user_layouts", None)
    if store is None:
        runs = getattr(request.app.state, "runs", None)
        settings = request.app.state.settings
        db = runs.db_path if runs is not None else rundata.resolve_db_path(settings.db)
        store = UserLayouts(layouts_path(db))
        request.app.state.user_layouts = store
    return store


LayoutsDep = Annotated[UserLayouts, Depends(get_layouts)]


def _unavailable(exc: OSError) -> HTTPException:
    return HTTPException(503, str(exc))


@router.get("/signals")
def layout_signals() -> dict[str, Any]:
    """What a layout may hold: the signals (trace columns) with units, and the bounds."""
    return {
        "signals": [{"name": c, "unit": TRACE_UNITS.get(c, "")} for c in LAYOUT_SIGNALS],
        "max_charts": LAYOUT_MAX_CHARTS,
        "max_signals": LAYOUT_MAX_SIGNALS,
        "max_layouts": MAX_LAYOUTS,
        "name_max_chars": LAYOUT_NAME_MAX_CHARS,
        "name_pattern": LAYOUT_NAME_PATTERN,
        "window_choices_s": list(WINDOW_CHOICES_S),
        "window_max_s": LAYOUT_WINDOW_MAX_S,
    }


@router.get("")
async def list_layouts(store: LayoutsDep) -> dict[str, Any]:
    """Every layout saved on this server, in the order first saved."""
    try:
        entries = await store.read_all_async()
    except (LayoutsFileError, OSError) as exc:
        raise _unavailable(exc) from None
    return {"layouts": entries}


@router.get("/{name}", responses={404: {"description": "no layout of that name"}})
async def get_layout(store: LayoutsDep, name: LayoutName) -> dict[str, Any]:
    """The layout ``name``."""
    try:
        entries = await store.read_all_async()
    except (LayoutsFileError, OSError) as exc:
        raise _unavailable(exc) from None
    found = next((e for e in entries if e["name"] == name), None)
    if found is None:
        raise HTTPException(404, f"no layout named {name!r}")
    return found


@router.put(
    "/{name}",
    responses={
        201: {"description": "created"},
        409: {"description": "the most layouts are saved already"},
        422: {"description": "a bad field (named, with its bounds)"},
    },
)
async def put_layout(
    store: LayoutsDep, name: LayoutName, body: LayoutIn, response: Response
) -> dict[str, Any]:
    """Save the layout ``name`` (replacing one of that name); 201 when it is new."""
    layout = {"name": name, **body.model_dump(mode="json")}
    try:
        stored, created = await store.save_async(layout)
    except FileExistsError as exc:
        raise HTTPException(409, str(exc)) from None
    except (LayoutsFileError, OSError) as exc:
        raise _unavailable(exc) from None
    response.status_code = 201 if created else 200
    return stored


@router.delete("/{name}", status_code=204, responses={404: {"description": "no such layout"}})
async def delete_layout(store: LayoutsDep, name: LayoutName) -> Response:
    """Delete the layout ``name``."""
    try:
        found = await store.delete_async(name)
    except (LayoutsFileError, OSError) as exc:
        raise _unavailable(exc) from None
    if not found:
        raise HTTPException(404, f"no layout named {name!r}")
    return Response(status_code=204)
