"""``/docs`` (Swagger UI) and ``/redoc`` (ReDoc), served from this server, never from a CDN.

FastAPI's own docs pages load Swagger UI and ReDoc from a CDN, plus a favicon and Google Fonts.
Here the same pages load the pinned npm packages that the build hook (``hatch_build.py``) copies
into ``web/vendor/`` with uPlot: ``/vendor/swagger-ui-bundle.js``, ``/vendor/swagger-ui.css``,
``/vendor/redoc.standalone.js``, ``/vendor/favicon-32x32.png``. Swagger UI's online validator
badge (a request to an outside host) is off, and each page carries a Content-Security-Policy that
lets it load from this server only, so a stray outside URL would be blocked, not fetched. When
the assets were never built the pages say so instead of rendering blank.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import HTMLResponse

__all__ = ["DOCS_CSP", "REDOC_URL", "SWAGGER_URL", "router"]

#: Where the pages are.
SWAGGER_URL = "/docs"
REDOC_URL = "/redoc"
_OAUTH2_REDIRECT_URL = SWAGGER_URL + "/oauth2-redirect"

#: The docs pages may load from this server only (inline scripts and styles: both UIs need them;
#: blob: workers: ReDoc's search). frame-ancestors as on every response.
DOCS_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; font-src 'self' data:; worker-src 'self' blob:; connect-src 'self'; "
    "frame-ancestors 'none'"
)

router = APIRouter(include_in_schema=False)


def _missing(request: Request, *names: str) -> HTMLResponse | None:
    web_dir: Path = request.app.state.settings.web_dir
    absent = [n for n in names if not (web_dir / "vendor" / n).is_file()]
    if not absent:
        return None
    text = (
        "<!doctype html><title>API docs not built</title><p>The API docs' assets "
        f"({', '.join(absent)}) are not in {web_dir / 'vendor'}: build the project "
        "(<code>uv sync</code>, which needs Node.js and npm) to fetch them. The API description "
        'itself is at <a href="openapi.json">openapi.json</a>.'
    )
    return HTMLResponse(text)  # 200: the page is there, it says what is missing


def _csp(resp: HTMLResponse) -> HTMLResponse:
    resp.headers["content-security-policy"] = DOCS_CSP
    return resp


@router.get(SWAGGER_URL)
async def swagger_ui(request: Request) -> HTMLResponse:
    """Swagger UI on ``/openapi.json``, from ``/vendor/``."""
    missing = _missing(request, "swagger-ui-bundle.js", "swagger-ui.css")
    if missing is not None:
        return missing
    root = request.scope.get("root_path", "").rstrip("/")
    app = request.app
    return _csp(
        get_swagger_ui_html(
            openapi_url=root + str(app.openapi_url),
            title=f"{app.title} - Swagger UI",
            swagger_js_url=root + "/vendor/swagger-ui-bundle.js",
            swagger_css_url=root + "/vendor/swagger-ui.css",
            swagger_favicon_url=root + "/vendor/favicon-32x32.png",
            oauth2_redirect_url=root + _OAUTH2_REDIRECT_URL,
            swagger_ui_parameters={"validatorUrl": None},  # no badge fetched from outside
        )
    )


@router.get(_OAUTH2_REDIRECT_URL)
async def swagger_ui_redirect() -> HTMLResponse:
    """Swagger UI's OAuth2 redirect page (inline script only)."""
    return _csp(get_swagger_ui_oauth2_redirect_html())


@router.get(REDOC_URL)
async def redoc(request: Request) -> HTMLResponse:
    """ReDoc on ``/openapi.json``, from ``/vendor/``, without Google Fonts."""
    missing = _missing(request, "redoc.standalone.js")
    if missing is not None:
        return missing
    root = request.scope.get("root_path", "").rstrip("/")
    app = request.app
    return _csp(
        get_redoc_html(
            openapi_url=root + str(app.openapi_url),
            title=f"{app.title} - ReDoc",
            redoc_js_url=root + "/vendor/redoc.standalone.js",
            redoc_favicon_url=root + "/vendor/favicon-32x32.png",
            with_google_fonts=False,
        )
    )
