"""``GET /``: the dashboard's ``index.html`` from ``settings.web_dir``, or a page saying it is not
built. The other dashboard files are served by a static mount added in :mod:`server.api.app`."""

from __future__ import annotations

import html

from fastapi import APIRouter
from fastapi.responses import FileResponse, HTMLResponse, Response

from server.api.deps import SettingsDep

router = APIRouter(tags=["dashboard"])

_NOT_BUILT = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>pam-control</title></head>
<body><h1>pam-control</h1>
<p>The dashboard is not built: no <code>index.html</code> in <code>{dir}</code>.</p>
<p>The server is running: see <a href="/docs">the API docs</a>, <code>/api/status</code> and the
WebSocket <code>/ws</code>.</p></body></html>
"""


@router.get("/", include_in_schema=False)
async def index(settings: SettingsDep) -> Response:
    """The dashboard page."""
    page = settings.web_dir / "index.html"
    if page.is_file():
        return FileResponse(page, media_type="text/html")
    return HTMLResponse(_NOT_BUILT.format(dir=html.escape(str(settings.web_dir))))
