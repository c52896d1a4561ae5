"""The web side under abuse: body caps, timeouts, the connection cap, cross-site reads, framing,
capped 422s and tokens kept out of the logs.

Two kinds of test:

* the rules themselves, in process (the app through Starlette's TestClient, or the middleware
  alone on a scripted ASGI exchange): deterministic;
* the transport, against a real ``pam-control serve`` (uvicorn on 127.0.0.1, conftest's
  ``LiveServer``) through raw sockets: a head trickled a byte at a time, a body announced and
  never sent, a chunked body past the cap, more connections than the cap. Timeouts there are
  set to 1 s and each check waits for a *condition* (a reply, a close) under a generous
  deadline; nothing asserts how long anything took.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import select
import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
from conftest import ROOT, AppClient, LiveServer
from websockets.sync.client import connect

from server.api.errors import MAX_REPORTED_ERRORS
from server.api.security import SecurityMiddleware, TokenRedactor, redact, redacting_log_config
from server.settings import Settings

FRAME = {"content-security-policy": "frame-ancestors 'none'", "x-frame-options": "DENY"}
CAP = 65536


def framed(headers: Any) -> bool:
    return all(headers.get(k) == v for k, v in FRAME.items())


# -- in process: framing -------------------------------------------------------------------------
def test_every_response_forbids_framing(app_client_factory: Callable[..., AppClient]) -> None:
    c = app_client_factory().client
    replies = [
        c.get("/"),
        c.get("/healthz"),
        c.get("/api/status"),
        c.get("/openapi.json"),
        c.get("/no/such/page"),
        c.get("/api/samples?last=0"),  # 422
        c.post("/api/start", headers={"Origin": "http://evil.example"}),  # 403
        c.post("/api/load", content=b"x" * (CAP + 1)),  # 413
        c.get("/api/status", headers={"Host": "evil.example"}),  # 403 (rebinding)
    ]
    assert [r.status_code for r in replies] == [200, 200, 200, 200, 404, 422, 403, 413, 403]
    for r in replies:
        assert framed(r.headers), (r.request.url, r.headers)
        assert r.headers.get_list("x-frame-options") == ["DENY"]  # once, not twice
    tok = app_client_factory(token="sekrit-token-1").client
    r = tok.get("/api/status")
    assert r.status_code == 401 and framed(r.headers)


def test_an_unhandled_error_is_a_framed_500() -> None:
    async def broken(scope: dict[str, Any], receive: Any, send: Any) -> None:
        raise RuntimeError("boom")

    mw = SecurityMiddleware(broken, Settings(allowed_hosts=["testserver"]))
    sent: list[dict[str, Any]] = []

    async def run() -> None:
        async def receive() -> dict[str, Any]:
            return {"type": "http.request", "body": b"", "more_body": False}

        async def send(m: dict[str, Any]) -> None:
            sent.append(m)

        await mw(_scope("GET", "/api/status"), receive, send)

    with pytest.raises(RuntimeError, match="boom"):  # still raised, so it is logged
        asyncio.run(run())
    assert sent[0]["status"] == 500
    assert dict(sent[0]["headers"])[b"x-frame-options"] == b"DENY"


# -- in process: cross-site reads ----------------------------------------------------------------
OWN = "http://testserver"


@pytest.mark.parametrize(
    ("headers", "status"),
    [
        ({}, 200),  # a script: neither header
        ({"Sec-Fetch-Site": "same-origin"}, 200),  # the dashboard's own fetch
        ({"Sec-Fetch-Site": "none"}, 200),  # typed into the address bar, a bookmark
        ({"Sec-Fetch-Site": "same-origin", "Origin": OWN}, 200),
        ({"Origin": OWN}, 200),
        ({"Sec-Fetch-Site": "cross-site"}, 403),  # <script src>, <img>: no Origin on those
        ({"Sec-Fetch-Site": "cross-site", "Origin": "http://evil.example"}, 403),
        ({"Sec-Fetch-Site": "same-site"}, 403),  # another port or subdomain of this site
        ({"Sec-Fetch-Site": "same-site", "Origin": "http://testserver:9999"}, 403),
        ({"Origin": "http://evil.example"}, 403),
        ({"Origin": "null"}, 403),  # a sandboxed frame or a file:// page
        ({"Sec-Fetch-Site": "cross-site", "Origin": "http://lab.example:8080"}, 200),  # allowed
    ],
)
@pytest.mark.parametrize("path", ["/api/status", "/api/samples?last=3", "/metrics"])
@pytest.mark.parametrize("method", ["GET", "HEAD"])
def test_data_reads_from_other_sites_are_refused(
    app_client_factory: Callable[..., AppClient],
    headers: dict[str, str],
    status: int,
    path: str,
    method: str,
) -> None:
    c = app_client_factory(allowed_origins=["http://lab.example:8080"]).client
    r = c.request(method, path, headers=headers)
    if method == "HEAD" and status == 200:
        assert r.status_code != 403  # let through (FastAPI routes GET only: 404/405 then)
    else:
        assert r.status_code == status, r.text
    assert "access-control-allow-origin" not in r.headers
    if status == 403 and method == "GET":
        assert "not allowed" in r.json()["message"]


def test_pages_and_health_stay_open_to_other_sites(
    app_client_factory: Callable[..., AppClient],
) -> None:
    c = app_client_factory().client
    xs = {"Sec-Fetch-Site": "cross-site"}
    assert c.get("/", headers=xs).status_code == 200  # a link to the dashboard from elsewhere
    assert c.get("/healthz", headers=xs).status_code == 200
    assert c.get("/openapi.json", headers=xs).status_code == 200


# -- in process: 422 replies are capped ------------------------------------------------------------
def test_a_422_lists_at_most_20_errors_and_counts_the_rest(app_client: AppClient) -> None:
    assert MAX_REPORTED_ERRORS == 20
    body = {f"unknown_{i:02d}": i for i in range(35)}
    r = app_client.client.post("/api/identify", json=body)
    assert r.status_code == 422
    d = r.json()
    assert len(d["detail"]) == 20 and d["omitted"] == 15
    assert [e["field"] for e in d["detail"]] == [f"unknown_{i:02d}" for i in range(20)]
    assert d["message"].endswith("; and 15 more errors not listed")
    assert d["message"].count("unknown field") == 20
    few = app_client.client.post("/api/identify", json={"bogus": 1}).json()
    assert len(few["detail"]) == 1 and "omitted" not in few


# -- in process: body caps and the body timeout ---------------------------------------------------
def test_a_body_over_the_cap_is_413_naming_the_limit(app_client: AppClient) -> None:
    c = app_client.client
    r = c.post("/api/load", content=b" " * CAP + b'{"mass_kg": 1}')
    assert r.status_code == 413
    assert r.json()["limit_bytes"] == CAP
    assert "65536 bytes" in r.json()["message"] and "/api/load" in r.json()["message"]
    assert r.headers["connection"] == "close"
    # Just under the cap is read and parsed (whitespace is valid JSON padding).
    pad = b" " * (CAP - 20)
    r = c.post("/api/load", content=pad + b'{"mass_kg": 1.0}', headers=_json())
    assert r.status_code == 200, r.text


def _json() -> dict[str, str]:
    return {"Content-Type": "application/json"}


def _scope(method: str, path: str, headers: list[tuple[bytes, bytes]] | None = None) -> Any:
    return {
        "type": "http",
        "method": method,
        "path": path,
        "query_string": b"",
        "headers": [(b"host", b"testserver"), *(headers or [])],
    }


class Exchange:
    """The middleware on a scripted exchange: body messages in, what it sends and passes on out."""

    def __init__(self, settings: Settings, body_limits: dict[str, int] | None = None) -> None:
        self.app_bodies: list[bytes] = []
        self.sent: list[dict[str, Any]] = []
        self.received = 0

        async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
            m = await receive()
            self.app_bodies.append(m["body"])
            await send({"type": "http.response.start", "status": 204, "headers": []})
            await send({"type": "http.response.body", "body": b""})

        self.mw = SecurityMiddleware(app, settings, body_limits)

    @staticmethod
    def settings(**kw: Any) -> Settings:
        return Settings(allowed_hosts=["testserver"], **kw)

    def run(self, headers: list[tuple[bytes, bytes]], chunks: list[bytes] | None) -> int:
        """``chunks`` None: the body never comes. Returns the status sent."""

        async def go() -> None:
            async def receive() -> dict[str, Any]:
                if chunks is None:
                    await asyncio.Event().wait()  # never
                i = self.received
                self.received += 1
                assert chunks is not None
                return {"type": "http.request", "body": chunks[i], "more_body": i + 1 < len(chunks)}

            async def send(m: dict[str, Any]) -> None:
                self.sent.append(m)

            await self.mw(_scope("POST", "/up", headers), receive, send)

        asyncio.run(go())
        status: int = self.sent[0]["status"]
        return status


def test_a_declared_length_over_the_cap_is_refused_before_reading() -> None:
    ex = Exchange(Exchange.settings())
    status = ex.run([(b"content-length", str(CAP + 1).encode())], [b"never read"])
    assert status == 413 and ex.received == 0 and ex.app_bodies == []


def test_a_chunked_body_is_refused_as_soon_as_it_passes_the_cap() -> None:
    ex = Exchange(Exchange.settings())
    chunks = [b"x" * 8192] * 20  # 160 KB on its way
    status = ex.run([(b"transfer-encoding", b"chunked")], chunks)
    assert status == 413
    assert ex.received == 9  # 8 chunks = 64 KB are within; the 9th passes it: no more is read
    assert ex.app_bodies == []
    body = json.loads(ex.sent[1]["body"])
    assert body["limit_bytes"] == CAP


def test_a_chunked_body_within_the_cap_reaches_the_app_whole() -> None:
    ex = Exchange(Exchange.settings())
    chunks = [b"a" * 1000, b"b" * 1000, b""]
    assert ex.run([(b"transfer-encoding", b"chunked")], chunks) == 204
    assert ex.app_bodies == [b"a" * 1000 + b"b" * 1000]


def test_a_path_may_have_a_larger_cap() -> None:
    ex = Exchange(Exchange.settings(), body_limits={"/up": 4 * CAP})
    assert ex.run([(b"content-length", str(3 * CAP).encode())], [b"z" * (3 * CAP)]) == 204
    assert len(ex.app_bodies[0]) == 3 * CAP
    ex = Exchange(Exchange.settings(), body_limits={"/up": 4 * CAP})
    assert ex.run([(b"content-length", str(4 * CAP + 1).encode())], [b""]) == 413
    assert json.loads(ex.sent[1]["body"])["limit_bytes"] == 4 * CAP


def test_a_body_that_never_comes_is_408() -> None:
    ex = Exchange(Exchange.settings(http_body_timeout_s=0.05))
    assert ex.run([(b"content-length", b"20")], None) == 408
    assert (b"connection", b"close") in ex.sent[0]["headers"]
    assert json.loads(ex.sent[1]["body"])["limit_s"] == 0.05
    assert ex.app_bodies == []


# -- log redaction (the filter itself) ------------------------------------------------------------
@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ('GET /ws?token=abc123XYZ HTTP/1.1" 101', 'GET /ws?token=*** HTTP/1.1" 101'),
        ("/api/status?last=3&token=s3cr3t-t0k&x=1", "/api/status?last=3&token=***&x=1"),
        ("Authorization: Bearer s3cr3t-t0k", "Authorization: Bearer ***"),
        ("{'authorization': 'Bearer s3cr3t-t0k'}", "{'authorization': 'Bearer ***'}"),
        ("sent bearer s3cr3t-t0k upstream", "sent bearer *** upstream"),
        ("nothing to hide here", "nothing to hide here"),
    ],
)
def test_redact(line: str, expected: str) -> None:
    assert redact(line) == expected


def test_the_filter_keeps_uvicorns_access_arguments_five() -> None:
    rec = logging.LogRecord(
        "uvicorn.access",
        logging.INFO,
        __file__,
        1,
        '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5", "GET", "/ws?token=abcdefgh", "1.1", 101),
        None,
    )
    assert TokenRedactor().filter(rec) is True
    assert rec.args == ("127.0.0.1:5", "GET", "/ws?token=***", "1.1", 101)
    cfg = redacting_log_config()
    assert all("redact_tokens" in h["filters"] for h in cfg["handlers"].values())


# -- the real transport --------------------------------------------------------------------------
LIMITS_ENV = {
    "PAM_HTTP_HEADER_TIMEOUT_S": "1",
    "PAM_HTTP_BODY_TIMEOUT_S": "1",
    "PAM_HTTP_KEEP_ALIVE_S": "60",
}


@pytest.fixture(scope="module")
def limited(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    env = {**LIMITS_ENV, "PAM_DB": str(tmp_path_factory.mktemp("limits") / "runs.db")}
    srv = LiveServer(args=["--plant", "arx", "--no-record"], env=env).start()
    yield srv
    srv.stop()
    if srv.log_path is not None:
        srv.log_path.unlink(missing_ok=True)


def raw(srv: LiveServer) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", srv.port), timeout=20)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def read_reply(s: socket.socket, deadline_s: float = 20.0) -> bytes:
    """Everything the server sends until it closes the connection (or the deadline)."""
    out = b""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        try:
            chunk = s.recv(65536)
        except (ConnectionResetError, TimeoutError):
            break
        if not chunk:
            break
        out += chunk
    return out


def status_of(reply: bytes) -> int:
    return int(reply.split(b" ", 2)[1]) if reply.startswith(b"HTTP/1.1 ") else 0


def json_of(reply: bytes) -> Any:
    return json.loads(reply.split(b"\r\n\r\n", 1)[1])


def head(method: str, path: str, *extra: str) -> bytes:
    lines = [f"{method} {path} HTTP/1.1", "Host: 127.0.0.1", *extra, "", ""]
    return "\r\n".join(lines).encode()


def test_live_declared_length_over_the_cap_is_413_at_once(limited: LiveServer) -> None:
    with raw(limited) as s:
        s.sendall(
            head("POST", "/api/load", "Content-Type: application/json", "Content-Length: 9999999")
        )
        reply = read_reply(s)  # no body sent: the reply cannot have waited for one
    assert status_of(reply) == 413
    assert b"connection: close" in reply.lower()
    assert b"x-frame-options: DENY" in reply
    assert json_of(reply)["limit_bytes"] == CAP


def test_live_expect_100_continue_gets_the_413_instead(limited: LiveServer) -> None:
    with raw(limited) as s:
        s.sendall(head("POST", "/api/load", "Content-Length: 1000000", "Expect: 100-continue"))
        reply = read_reply(s)
    assert status_of(reply) == 413 and b"100 Continue" not in reply


def test_live_chunked_body_past_the_cap_is_413_before_it_ends(limited: LiveServer) -> None:
    with raw(limited) as s:
        s.sendall(head("POST", "/api/load", "Transfer-Encoding: chunked"))
        chunk = b"2000\r\n" + b" " * 0x2000 + b"\r\n"  # 8 KB chunks, never a last chunk
        for _ in range(9):  # 72 KB > 64 KB
            s.sendall(chunk)
        reply = read_reply(s)
    assert status_of(reply) == 413
    assert json_of(reply)["limit_bytes"] == CAP


def test_live_body_announced_and_never_sent_is_408_then_closed(limited: LiveServer) -> None:
    with raw(limited) as s:
        s.sendall(head("POST", "/api/load", "Content-Type: application/json", "Content-Length: 20"))
        s.sendall(b'{"mass')  # 6 of 20 bytes, then nothing
        reply = read_reply(s)
    assert status_of(reply) == 408
    assert json_of(reply)["limit_s"] == 1.0
    assert limited.proc is not None and limited.proc.poll() is None


def test_live_a_head_trickled_a_byte_at_a_time_is_cut_off(limited: LiveServer) -> None:
    """Slowloris: the head never completes; the server closes within its head timeout."""
    data = head("GET", "/healthz", "User-Agent: slow", "X-Pad: " + "a" * 40)
    sent = 0
    reply = b""
    with raw(limited) as s:
        for b in data:  # a byte every 0.25 s: the whole head would take 20 s
            try:
                s.sendall(bytes([b]))
            except (BrokenPipeError, ConnectionResetError):
                break
            sent += 1
            if select.select([s], [], [], 0.25)[0]:
                reply = read_reply(s)
                break
    assert sent < len(data), "the server waited for the whole trickled head"
    assert reply == b"" or status_of(reply) == 408, reply


def test_live_a_connection_that_sends_nothing_is_closed(limited: LiveServer) -> None:
    with raw(limited) as s:
        assert read_reply(s) == b""  # closed by the server (the deadline is 20 s; the limit 1 s)


def test_live_keep_alive_and_normal_requests_still_work(limited: LiveServer) -> None:
    with httpx.Client(base_url=limited.base_url, timeout=10) as c:
        for _ in range(3):  # one connection, three requests
            r = c.get("/api/status")
            assert r.status_code == 200 and framed(r.headers)
        r = c.post("/api/load", json={"mass_kg": 0.0})
        assert r.status_code == 200, r.text


def test_live_connection_cap_answers_a_fast_503(
    live_server_factory: Callable[..., LiveServer],
) -> None:
    """With the cap reached, /healthz on a fresh connection gets 503 (Retry-After), not a hang."""
    srv = live_server_factory(
        "--plant", "arx", "--no-record", env={**LIMITS_ENV, "PAM_HTTP_MAX_CONNECTIONS": "4"}
    )
    held: list[httpx.Client] = []
    try:
        for _ in range(4):  # four kept-alive connections, each known to the server
            c = httpx.Client(base_url=srv.base_url, timeout=10)
            assert c.get("/healthz").status_code == 200
            held.append(c)
        with raw(srv) as s:
            s.sendall(head("GET", "/healthz"))
            reply = read_reply(s)
        assert status_of(reply) == 503
        assert b"retry-after: 1" in reply.lower() and b"x-frame-options: DENY" in reply
        assert json_of(reply)["limit_connections"] == 4
        assert held[0].get("/api/status").status_code == 200  # the ones inside go on
    finally:
        for c in held:
            c.close()
    # Once they are gone, a fresh connection is served again.
    deadline = time.monotonic() + 20
    while httpx.get(srv.base_url + "/healthz", timeout=10).status_code != 200:
        assert time.monotonic() < deadline, "the cap did not free up"
        time.sleep(0.05)


def test_live_dashboard_fetches_and_cross_site_reads(limited: LiveServer) -> None:
    base = limited.base_url
    own = f"http://127.0.0.1:{limited.port}"
    ok = httpx.get(base + "/api/status", headers={"Sec-Fetch-Site": "same-origin", "Origin": own})
    assert ok.status_code == 200
    assert httpx.get(base + "/metrics", headers={"Sec-Fetch-Site": "cross-site"}).status_code == 403
    r = httpx.get(base + "/api/status", headers={"Origin": "http://evil.example"})
    assert r.status_code == 403 and framed(r.headers)


def test_live_tokens_never_reach_the_log(live_server_factory: Callable[..., LiveServer]) -> None:
    token = "s3cr3t-t0k3n-xyz"
    srv = live_server_factory("--plant", "arx", "--no-record", "--token", token, "--access-log")
    base = srv.base_url
    assert httpx.get(f"{base}/api/status?token={token}").status_code == 200
    assert httpx.get(f"{base}/api/status?token=wrong-guess-123").status_code == 401
    auth = {"Authorization": f"Bearer {token}"}
    assert httpx.get(f"{base}/metrics", headers=auth).status_code == 200
    with connect(f"{srv.ws_url}?token={token}", open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "hello"
    # The access lines are written as the requests finish; wait for the last one to show up.
    deadline = time.monotonic() + 20
    while "GET /metrics" not in srv.log() or "WebSocket /ws" not in srv.log():
        assert time.monotonic() < deadline, srv.log()
        time.sleep(0.05)
    log = srv.log()
    lines = [ln for ln in log.splitlines() if "token=" in ln]
    with contextlib.suppress(ValueError):
        lines.remove(next(ln for ln in lines if "open http" in ln))  # the operator's own hint
    assert lines, log
    assert all("token=***" in ln for ln in lines), lines
    assert "wrong-guess-123" not in log
    assert "GET /api/status?token=*** HTTP/1.1" in log
    assert '"WebSocket /ws?token=***"' in log
    # The start-up hint printed for the operator is the only place the token appears.
    assert [ln for ln in log.splitlines() if token in ln] == [
        ln for ln in log.splitlines() if ln.startswith("pam-control: open http")
    ]


# -- the API docs, from this server only -----------------------------------------------------------
def test_docs_pages_load_only_local_assets(app_client_factory: Callable[..., AppClient]) -> None:
    c = app_client_factory().client
    for path, assets in (
        ("/docs", ["/vendor/swagger-ui-bundle.js", "/vendor/swagger-ui.css"]),
        ("/redoc", ["/vendor/redoc.standalone.js"]),
    ):
        r = c.get(path)
        assert r.status_code == 200, r.text
        assert "http://" not in r.text and "https://" not in r.text and "//cdn" not in r.text
        for a in [*assets, "/vendor/favicon-32x32.png", "/openapi.json"]:
            assert f'"{a}' in r.text or f"'{a}'" in r.text, (path, a)
            if a.startswith("/vendor/"):
                assert c.get(a).status_code == 200, a
        csp = r.headers["content-security-policy"]
        assert "default-src 'self'" in csp and csp.endswith("frame-ancestors 'none'")
        assert r.headers["x-frame-options"] == "DENY"
    assert '"validatorUrl": null' in c.get("/docs").text  # no badge fetched from outside
    assert c.get("/docs/oauth2-redirect").status_code == 200
    assert "/docs" not in c.get("/openapi.json").json()["paths"]


def test_docs_without_built_assets_say_so(
    app_client_factory: Callable[..., AppClient], tmp_path: Any
) -> None:
    web = tmp_path / "web"
    web.mkdir()
    (web / "index.html").write_text("<!doctype html><title>dash</title>")
    c = app_client_factory(web_dir=web).client
    for path in ("/docs", "/redoc"):
        r = c.get(path)
        assert r.status_code == 200 and "not built" in r.text and "uv sync" in r.text


def test_docs_render_in_a_browser_without_any_outside_request(limited: LiveServer) -> None:
    """Chromium loads /docs and /redoc: both UIs render, and nothing is fetched from elsewhere.

    ReDoc 2's sidebar credit is an <img> of an outside URL; the docs pages' CSP blocks it in the
    browser (it never goes on the network), which is the one outside request allowed, as failed.
    """
    from conftest import CHROMIUM, CHROMIUM_ARGS

    if not CHROMIUM.exists():
        if os.environ.get("CI"):
            pytest.fail(f"CI is set but Debian's Chromium is missing at {CHROMIUM}")
        pytest.skip(f"needs Debian's Chromium at {CHROMIUM}")
    sync_api = pytest.importorskip("playwright.sync_api")
    base = limited.base_url
    launch = {"executable_path": str(CHROMIUM), "headless": True, "args": CHROMIUM_ARGS}
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(**launch)
        try:
            for path, rendered in (
                ("/docs", "document.querySelectorAll('.opblock').length > 5"),
                ("/redoc", "document.querySelectorAll('[data-section-id]').length > 5"),
            ):
                ctx = browser.new_context()
                page = ctx.new_page()
                done: list[str] = []
                blocked: list[str] = []
                errors: list[str] = []
                page.on("requestfinished", lambda req, d=done: d.append(req.url))
                page.on(
                    "requestfailed",
                    lambda req, b=blocked: b.append(f"{req.url} {req.failure}"),
                )
                page.on(
                    "console", lambda m, e=errors: e.append(m.text) if m.type == "error" else None
                )
                page.on("pageerror", lambda exc, e=errors: e.append(str(exc)))
                page.goto(base + path)
                page.wait_for_function(f"() => {rendered}", timeout=30_000)
                page.wait_for_load_state("networkidle")
                local = (base + "/", "data:", "blob:")
                assert [u for u in done if not u.startswith(local)] == [], path
                assert any(u.endswith("/openapi.json") for u in done), done
                assert all("BLOCKED_BY_CSP" in b or "csp" in b.lower() for b in blocked), blocked
                others = [e for e in errors if "Content Security Policy" not in e]
                assert others == [], (path, others)
                ctx.close()
        finally:
            browser.close()


def test_the_dockerfile_vendors_the_same_files_as_the_build_hook() -> None:
    """The image's node stage must leave web/vendor/ as hatch_build.py would (or it rebuilds)."""
    import ast

    hook: dict[str, Any] = {}  # the hook's constants, read without importing hatchling
    for node in ast.parse((ROOT / "hatch_build.py").read_text()).body:
        name = getattr(getattr(node, "target", None), "id", None)
        if isinstance(node, ast.AnnAssign) and name in ("VENDOR_FILES", "NPM_CI") and node.value:
            hook[str(name)] = ast.literal_eval(node.value)
    docker = (ROOT / "Dockerfile").read_text()
    assert "npm ci --omit=peer --ignore-scripts" in docker
    assert " ".join(hook["NPM_CI"][:3]) == "ci --omit=peer --ignore-scripts"
    assert len(hook["VENDOR_FILES"]) >= 12
    for src, dest in hook["VENDOR_FILES"]:
        assert src in docker, src
        if dest != src.rsplit("/", 1)[-1]:
            assert f"vendor/{dest}" in docker, dest


# -- large replies off the event loop ------------------------------------------------------------
def test_samples_json_is_the_same_values_as_before(app_client: AppClient) -> None:
    """orjson's bytes parse to exactly what the former ``json.dumps`` reply held (NaN -> null)."""
    from server.loop.hub import samples_columns

    app_client.step(30)  # stopped: s and p_hat are NaN on hold ticks
    app_client.client.post("/api/start")
    app_client.step(30)
    r = app_client.client.get("/api/samples", params={"last": 50})
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert int(r.headers["content-length"]) == len(r.content)
    hub = app_client.hub
    samples = hub.last_samples(50)
    old: dict[str, Any] = {"n": len(samples), **samples_columns(samples)}
    old["events"] = hub.events_since(samples[0].k)
    expected = json.loads(json.dumps(old, allow_nan=False, separators=(",", ":")))
    got = json.loads(r.content)
    assert got == expected
    assert None in got["s"] and got["events"]  # the NaNs came out as null; the start event
    assert all(isinstance(x, float) for x in got["theta"])


def test_samples_are_encoded_in_a_worker_thread(
    app_client: AppClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    import threading

    import server.api.routers.samples as mod

    threads: list[int] = []
    real = mod.encode_samples

    def spy(*args: Any) -> bytes:
        threads.append(threading.get_ident())
        return real(*args)

    monkeypatch.setattr(mod, "encode_samples", spy)
    app_client.step(5)
    assert app_client.client.get("/api/samples?last=5").status_code == 200

    async def loop_thread() -> int:
        return threading.get_ident()

    portal = app_client.client.portal
    assert portal is not None
    assert threads and threads[0] != portal.call(loop_thread)


def test_a_full_history_streams_in_pieces(app_client: AppClient) -> None:
    from server.api.routers.samples import CHUNK_BYTES

    app_client.step(12_000)  # 60 s of history
    r = app_client.client.get("/api/samples", params={"last": 120_000})
    assert r.status_code == 200
    assert len(r.content) > 4 * CHUNK_BYTES
    assert int(r.headers["content-length"]) == len(r.content)
    d = json.loads(r.content)
    assert d["n"] == 12_000 and len(d["k"]) == 12_000 and d["k"][-1] == 11_999
