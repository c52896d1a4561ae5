"""Who may talk to the rig, and how much they may ask: an ASGI middleware and an HTTP protocol.

:class:`SecurityMiddleware` (in front of the app, HTTP and WebSocket):

- **Token** (``settings.token``): ``/api/*``, ``/metrics`` and ``/ws`` need
  ``Authorization: Bearer <token>`` or ``?token=<token>`` (browsers cannot set headers on a
  WebSocket); otherwise 401. ``/``, the dashboard files, ``/healthz`` and the API docs stay open:
  they reveal nothing and drive nothing.
- **Host** (only without a token): the ``Host`` header must name a loopback address, the bind
  address, or an allowed host. This defeats DNS rebinding, where a foreign page resolves its own
  name to 127.0.0.1 and becomes "same-origin" with the server.
- **Origin**: a browser sends ``Origin`` with every WebSocket handshake and every cross-site
  write. On ``/ws`` and on any method other than GET/HEAD/OPTIONS, an ``Origin`` must be the
  server's own (``http(s)://`` + an accepted ``Host``) or listed in ``allowed_origins``;
  otherwise 403. A request without ``Origin`` (a script) is let in, behind the token. No CORS
  headers are sent, so other sites cannot read the API either.
- **Cross-site reads**: a GET or HEAD of ``/api/*`` or ``/metrics``, and a ``/ws`` handshake,
  whose ``Origin`` is not the server's own, or that a browser marks ``Sec-Fetch-Site:
  cross-site`` / ``same-site`` (another origin) without an accepted ``Origin``, gets 403, so no
  other page can pull data in with ``<script src>`` or ``<img>`` either. Scripts send neither
  header and stay allowed; the dashboard's own fetches are ``same-origin``.
- **Duplicated headers**: a second ``Host``, ``Origin`` or ``Sec-Fetch-Site`` is a 400 (h11
  refuses a second ``Host`` itself); a request is never judged on one of two values.
- **Framing**: every HTTP response carries ``Content-Security-Policy: frame-ancestors 'none'``
  and ``X-Frame-Options: DENY`` (no clickjacking of the e-stop), unhandled errors' 500 included.
  A route that sets its own CSP keeps it, with ``frame-ancestors 'none'`` added if missing.
- **Request bodies**: at most ``http_max_body_bytes`` (64 KB; a route that needs more gets a
  larger cap in ``body_limits``). A ``Content-Length`` above it is refused with 413 before a
  byte of the body is read; a chunked body is counted as it streams and refused with 413 as
  soon as it passes the cap. A body not complete within ``http_body_timeout_s`` gets 408. Both
  close the connection. The body is read here, before the app sees it.

:func:`guarded_http_protocol` makes the uvicorn HTTP/1.1 protocol (h11) that ``pam-control
serve`` runs, adding what uvicorn lacks: a **request-head timeout** (uvicorn arms its keep-alive
timer only after a first response, so a client trickling its headers a byte at a time, or
sending nothing, holds a connection forever) and a **connection cap** answered with a fast 503
(``Retry-After: 1``) carrying the headers above.

:class:`TokenRedactor` is a logging filter that rewrites ``token=VALUE`` and ``Authorization`` /
``Bearer`` credentials in log records to ``***`` (uvicorn's access log prints every query
string); ``serve`` installs it on every handler through uvicorn's log config
(:func:`redacting_log_config`).
"""

from __future__ import annotations

import asyncio
import copy
import hmac
import logging
import re
from collections.abc import Callable, Mapping
from typing import Any
from urllib.parse import parse_qs, urlsplit

from server.api.access import (
    ControlLock,
    LockHeldError,
    Role,
    actor_from_headers,
    is_change,
    viewer_may,
)
from server.jsonenc import dumps
from server.port.commands import ACTOR
from server.settings import Settings, is_loopback_host

__all__ = [
    "BODY_LIMITS",
    "FRAME_HEADERS",
    "SecurityMiddleware",
    "TokenRedactor",
    "guarded_http_protocol",
    "redact",
    "redacting_log_config",
]

_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
_LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
#: Headers a request may carry once: a second value is a 400, never "the last one wins".
_SINGLE_HEADERS = frozenset({"host", "origin", "sec-fetch-site"})

#: Sent on every HTTP response: the pages must not be framed by another site (clickjacking).
FRAME_HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (b"content-security-policy", b"frame-ancestors 'none'"),
    (b"x-frame-options", b"DENY"),
)
_FRAME_NAMES = frozenset(name for name, _ in FRAME_HEADERS)

#: Request-body caps (bytes) for paths that need more than ``http_max_body_bytes``. No route
#: does today (the largest body, ``PUT /api/model``, is well under 1 KB); an upload route would
#: add its path here.
BODY_LIMITS: dict[str, int] = {}


def _hostname(host_header: str) -> str:
    """The host part of a Host header (``[::1]:8000`` -> ``::1``), lower case."""
    h = host_header.strip().lower()
    if h.startswith("["):
        end = h.find("]")
        return h[1:end] if end > 0 else h
    if h.count(":") == 1:
        return h.split(":", 1)[0]
    return h


def _norm_origin(origin: str) -> str:
    return origin.strip().rstrip("/").lower()


def _with_frame_headers(headers: Any) -> list[tuple[bytes, bytes]]:
    """``headers`` with :data:`FRAME_HEADERS`: a route's own CSP is kept, with frame-ancestors."""
    out: list[tuple[bytes, bytes]] = []
    csp_seen = False
    for name, value in headers:
        low = name.lower()
        if low == b"content-security-policy" and not csp_seen:
            csp_seen = True
            if b"frame-ancestors" not in value.lower():
                value = value.rstrip(b"; ") + b"; frame-ancestors 'none'"
            out.append((name, value))
        elif low not in _FRAME_NAMES:
            out.append((name, value))
    out.extend(h for h in FRAME_HEADERS if not (csp_seen and h[0] == b"content-security-policy"))
    return out


def _json_reply(
    status: int, message: str, extra_headers: list[tuple[bytes, bytes]] | None = None, **fields: Any
) -> tuple[list[tuple[bytes, bytes]], bytes]:
    body = dumps({"message": message, "detail": message, **fields})
    headers = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        *FRAME_HEADERS,
        *(extra_headers or []),
    ]
    return headers, body


class SecurityMiddleware:
    """Token, Host, Origin and cross-site checks, framing headers and body limits.

    Parameters
    ----------
    app : ASGI app
        The wrapped application.
    settings : Settings
        ``token``, ``host``, ``allowed_hosts``, ``allowed_origins``, ``http_max_body_bytes``,
        ``http_body_timeout_s``.
    body_limits : mapping of str to int, optional
        Path -> body cap (bytes) for the paths that need more than the default; defaults to
        :data:`BODY_LIMITS`.
    """

    def __init__(
        self,
        app: Any,
        settings: Settings,
        body_limits: Mapping[str, int] | None = None,
        lock: ControlLock | None = None,
    ) -> None:
        self.app = app
        self.token = settings.token.encode() if settings.token else None
        self.viewer_token = settings.viewer_token.encode() if settings.viewer_token else None
        self.viewer_estop = bool(settings.viewer_estop)
        self.lock = lock if lock is not None else ControlLock(False, 1.0)
        self.allowed_origins = {_norm_origin(o) for o in settings.allowed_origins}
        hosts = set(_LOOPBACK_NAMES)
        bind = settings.host.strip("[]").lower()
        if bind not in ("0.0.0.0", "::", ""):
            hosts.add(bind)
        hosts.update(h.lower() for h in settings.allowed_hosts)
        for o in self.allowed_origins:
            name = urlsplit(o).hostname
            if name:
                hosts.add(name)
        self.allowed_hosts = hosts
        self.max_body_bytes = int(settings.http_max_body_bytes)
        self.body_timeout_s = float(settings.http_body_timeout_s)
        self.body_limits = dict(BODY_LIMITS if body_limits is None else body_limits)

    # -- checks --------------------------------------------------------------------------------
    def host_ok(self, host_header: str | None) -> bool:
        """Host header accepted? (Any host once a token guards the server.)"""
        if self.token is not None or host_header is None:
            return True
        name = _hostname(host_header)
        return name in self.allowed_hosts or is_loopback_host(name)

    def origin_ok(self, origin: str, host_header: str | None) -> bool:
        """Origin accepted: the server's own (scheme + accepted Host) or an allowed one."""
        o = _norm_origin(origin)
        if o in self.allowed_origins:
            return True
        if host_header is None or not self.host_ok(host_header):
            return False
        h = host_header.strip().lower()
        return o in (f"http://{h}", f"https://{h}")

    def token_ok(self, headers: dict[str, str], query: bytes) -> bool:
        """Bearer header or ``token`` query parameter equal to a token (constant time)."""
        return self.role_of(headers, query) is not None

    def role_of(self, headers: dict[str, str], query: bytes) -> Role | None:
        """The role the request's token gives (``operator`` without a server token), or None.

        Both tokens are compared every time (constant time, whichever matches), so the reply
        time does not tell a viewer's token from a wrong one.
        """
        if self.token is None:
            return "operator"
        creds: list[bytes] = []
        auth = headers.get("authorization", "")
        scheme, _, cred = auth.partition(" ")
        if scheme.lower() == "bearer":
            creds.append(cred.strip().encode())
        if query:
            creds += [v.encode() for v in parse_qs(query.decode("latin-1")).get("token", [])]
        operator = viewer = False
        for c in creds:
            operator |= hmac.compare_digest(c, self.token)
            viewer |= hmac.compare_digest(c, self.viewer_token or b"\x00")
        if operator:
            return "operator"
        if viewer and self.viewer_token is not None:
            return "viewer"
        return None

    def cross_site_read(self, headers: dict[str, str]) -> str | None:
        """Why a data GET/HEAD is refused as cross-site, or None if it is not.

        An ``Origin`` that is accepted lets it in; any other ``Origin`` refuses it; without one,
        ``Sec-Fetch-Site: cross-site`` or ``same-site`` (another origin of the same site)
        refuses it. Neither header (a script, curl): let in.
        """
        origin = headers.get("origin")
        host = headers.get("host")
        if origin is not None:
            return None if self.origin_ok(origin, host) else f"origin {origin!r} not allowed"
        site = headers.get("sec-fetch-site", "").strip().lower()
        if site in ("cross-site", "same-site"):
            return f"a {site} read of this path is not allowed"
        return None

    def body_limit(self, path: str) -> int:
        """The request-body cap (bytes) for ``path``."""
        return self.body_limits.get(path, self.max_body_bytes)

    # -- ASGI ----------------------------------------------------------------------------------
    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers: dict[str, str] = {}
        duplicated: str | None = None
        for k, v in scope["headers"]:
            name = k.decode("latin-1").lower()
            if name in headers and name in _SINGLE_HEADERS:
                duplicated = name
            headers[name] = v.decode("latin-1")
        if duplicated is not None:  # judged on neither value: "the last one wins" let evil in
            await self._deny(scope, send, 400, f"duplicated {duplicated} header", True)
            return
        host = headers.get("host")
        path: str = scope.get("path", "")
        method: str = scope.get("method", "GET")
        has_body = kind == "http" and (
            "transfer-encoding" in headers or headers.get("content-length", "0").strip() != "0"
        )
        if not self.host_ok(host):
            await self._deny(scope, send, 403, f"host {host!r} not allowed", has_body)
            return
        protected = kind == "websocket" or path.startswith("/api") or path == "/metrics"
        role = self.role_of(headers, scope.get("query_string", b""))
        if protected and role is None:
            await self._deny(scope, send, 401, "missing or wrong bearer token", has_body)
            return
        actor = actor_from_headers(role or "viewer", headers, scope.get("client"))
        if isinstance(actor, str):
            await self._deny(scope, send, 400, actor, has_body)
            return
        scope.setdefault("state", {})["actor"] = actor
        ACTOR.set(actor.to_dict())  # this request's task: the commands it sends say who
        origin = headers.get("origin")
        needs_origin = kind == "websocket" or method not in _SAFE_METHODS
        if origin is not None and needs_origin and not self.origin_ok(origin, host):
            await self._deny(scope, send, 403, f"origin {origin!r} not allowed", has_body)
            return
        if kind == "websocket" or (protected and method in ("GET", "HEAD")):
            why = self.cross_site_read(headers)  # a WebSocket is a read: the same rule
            if why is not None:
                await self._deny(scope, send, 403, why, has_body)
                return
        if kind == "websocket":
            await self.app(scope, receive, send)
            return
        if protected and actor.role == "viewer" and not viewer_may(method, path, self.viewer_estop):
            what = "E-STOP is switched off for viewers" if path == "/api/estop" else "read only"
            await self._deny(
                scope,
                send,
                403,
                f"role viewer: {method} {path} is a change ({what}); it needs the operator's token",
                has_body,
                role="viewer",
            )
            return
        if protected and actor.role == "operator" and is_change(method, path):
            try:
                self.lock.check_change(actor)
            except LockHeldError as exc:
                await self._deny(scope, send, 409, str(exc), has_body, holder=exc.holder)
                return
        if has_body:
            replay = await self._read_body(scope, headers, receive, send)
            if replay is None:
                return  # answered (413 / 408) or the client has gone
            receive = replay
        await self._run_app(scope, receive, send)

    async def _run_app(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        started = False

        async def send_framed(message: dict[str, Any]) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                message = {**message, "headers": _with_frame_headers(message.get("headers", []))}
            await send(message)

        try:
            await self.app(scope, receive, send_framed)
        except Exception:
            if not started:  # answer the 500 here, with the framing headers; then let it be logged
                hdrs, body = _json_reply(500, "internal server error")
                await send({"type": "http.response.start", "status": 500, "headers": hdrs})
                await send({"type": "http.response.body", "body": body})
            raise

    async def _read_body(
        self, scope: dict[str, Any], headers: dict[str, str], receive: Any, send: Any
    ) -> Callable[[], Any] | None:
        """Read the whole body within its cap and deadline; a ``receive`` that replays it.

        Returns None when the request has been answered here (413, 408) or the client left.
        """
        path: str = scope.get("path", "")
        cap = self.body_limit(path)
        declared = headers.get("content-length")
        if declared is not None and "transfer-encoding" not in headers:
            try:
                n = int(declared)
            except ValueError:
                n = -1
            if n > cap:
                await self._too_large(send, path, cap)
                return None
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.body_timeout_s
        chunks: list[bytes] = []
        total = 0
        while True:
            remaining = deadline - loop.time()
            try:
                if remaining <= 0.0:
                    raise TimeoutError
                message = await asyncio.wait_for(receive(), remaining)
            except TimeoutError:
                msg = f"request body not received within {self.body_timeout_s:g} s"
                hdrs, body = _json_reply(
                    408, msg, [(b"connection", b"close")], limit_s=self.body_timeout_s
                )
                await send({"type": "http.response.start", "status": 408, "headers": hdrs})
                await send({"type": "http.response.body", "body": body})
                return None
            if message["type"] != "http.request":
                return None  # http.disconnect: nobody to answer
            chunk = message.get("body", b"")
            total += len(chunk)
            if total > cap:
                await self._too_large(send, path, cap)
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        pending: dict[str, Any] | None = {
            "type": "http.request",
            "body": b"".join(chunks),
            "more_body": False,
        }

        async def replay() -> Any:
            nonlocal pending
            if pending is not None:
                message, pending = pending, None
                return message
            return await receive()

        return replay

    async def _too_large(self, send: Any, path: str, cap: int) -> None:
        msg = f"request body larger than {cap} bytes (the limit for {path})"
        hdrs, body = _json_reply(413, msg, [(b"connection", b"close")], limit_bytes=cap)
        await send({"type": "http.response.start", "status": 413, "headers": hdrs})
        await send({"type": "http.response.body", "body": body})

    async def _deny(
        self,
        scope: dict[str, Any],
        send: Any,
        status: int,
        message: str,
        close: bool = False,
        **fields: Any,
    ) -> None:
        extra: list[tuple[bytes, bytes]] = []
        if status == 401:
            extra.append((b"www-authenticate", b'Bearer realm="pam-control"'))
        if close:  # a body is on its way that nobody will read: do not wait for it
            extra.append((b"connection", b"close"))
        headers, body = _json_reply(status, message, extra, **fields)
        if scope["type"] == "http":
            await send({"type": "http.response.start", "status": status, "headers": headers})
            await send({"type": "http.response.body", "body": body})
            return
        if "websocket.http.response" in scope.get("extensions", {}):
            await send(
                {"type": "websocket.http.response.start", "status": status, "headers": headers}
            )
            await send({"type": "websocket.http.response.body", "body": body})
        else:  # no denial-response extension: a close before accept (the server answers 403)
            await send({"type": "websocket.close", "code": 1008})


# -- the HTTP protocol -------------------------------------------------------------------------
class _ConnectionCap:
    """ASGI wrapper of one connection's requests: a 503 while too many connections are open."""

    def __init__(self, app: Any, connections: set[Any], max_connections: int) -> None:
        self.app = app
        self.connections = connections
        self.max_connections = max_connections

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] == "http" and len(self.connections) > self.max_connections:
            msg = f"too many connections (the limit is {self.max_connections}); try again"
            extra = [(b"retry-after", b"1"), (b"connection", b"close")]
            hdrs, body = _json_reply(503, msg, extra, limit_connections=self.max_connections)
            await send({"type": "http.response.start", "status": 503, "headers": hdrs})
            await send({"type": "http.response.body", "body": body})
            return
        await self.app(scope, receive, send)


def guarded_http_protocol(header_timeout_s: float, max_connections: int | None) -> type[Any]:
    """uvicorn's h11 HTTP/1.1 protocol with a request-head timeout and a connection cap.

    Parameters
    ----------
    header_timeout_s : float
        A request head (request line and headers) must be complete this long (s) after the
        connection opens, or after the first byte of the next request on a kept-alive
        connection; otherwise the connection is closed (with a 408 if part of a head came).
        Idle kept-alive connections are closed by uvicorn's ``timeout_keep_alive`` as before.
    max_connections : int or None
        While more connections than this are open (HTTP and WebSocket), a request gets a 503
        with ``Retry-After: 1`` and ``Connection: close`` as soon as its head is read. None:
        no cap.

    Returns
    -------
    type
        A subclass of ``uvicorn.protocols.http.h11_impl.H11Protocol`` for uvicorn's ``http=``.
    """
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    timeout = float(header_timeout_s)
    cap = max_connections

    class GuardedH11Protocol(H11Protocol):
        """H11Protocol + a request-head deadline + a connection cap (see the factory)."""

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self._head_timer: asyncio.TimerHandle | None = None
            if cap is not None:
                self.limit_concurrency = None  # the cap below replaces uvicorn's check
                self.app = _ConnectionCap(self.app, self.connections, cap)

        def connection_made(self, transport: Any) -> None:
            super().connection_made(transport)
            self._arm_head_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_head_timer()
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
                if self._head_timer is None and self.timeout_keep_alive_task is None:
                    self._arm_head_timer()  # the first bytes of the next request's head
            else:
                self._cancel_head_timer()  # a head is complete (or the connection switched)

        def on_response_complete(self) -> None:
            self._cancel_head_timer()
            super().on_response_complete()

        def _arm_head_timer(self) -> None:
            self._cancel_head_timer()
            self._head_timer = self.loop.call_later(timeout, self._head_timed_out)

        def _cancel_head_timer(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timed_out(self) -> None:
            self._head_timer = None
            if self.transport.is_closing() or self.conn.their_state is not h11.IDLE:
                return
            partial = bool(self.conn.trailing_data[0])
            if partial:
                msg = f"request head not received within {timeout:g} s"
                hdrs, body = _json_reply(408, msg, [(b"connection", b"close")], limit_s=timeout)
                head = b"HTTP/1.1 408 Request Timeout\r\n" + b"".join(
                    k + b": " + v + b"\r\n" for k, v in hdrs
                )
                self.transport.write(head + b"\r\n" + body)
            self.transport.close()

    return GuardedH11Protocol


# -- log redaction -----------------------------------------------------------------------------
_TOKEN_RE = re.compile(r"(?i)(token=)[^&\s\"'#;,]+")
_AUTH_RE = re.compile(r"(?i)(authorization[\"']?\s*[:=]\s*[\"']?)(bearer\s+|basic\s+)?[^\s\"',;]+")
_BEARER_RE = re.compile(r"(?i)\b(bearer\s+)(?!\*\*\*)[A-Za-z0-9._~+/=-]+")


def redact(text: str) -> str:
    """``text`` with ``token=VALUE``, ``Authorization: ...`` and ``Bearer VALUE`` as ``***``."""
    if not any(k in text.lower() for k in ("token", "authorization", "bearer")):
        return text
    text = _TOKEN_RE.sub(r"\1***", text)
    text = _AUTH_RE.sub(lambda m: m.group(1) + (m.group(2) or "") + "***", text)
    return _BEARER_RE.sub(r"\1***", text)


class TokenRedactor(logging.Filter):
    """A logging filter that redacts credentials (see :func:`redact`) in every record.

    The message and each string argument are rewritten in place (uvicorn's access formatter
    unpacks its five arguments, so they stay five); the record is never dropped.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        """Redact ``record`` in place; always True (the record is kept)."""
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        args = record.args
        if isinstance(args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in args)
        elif isinstance(args, Mapping):
            record.args = {k: redact(v) if isinstance(v, str) else v for k, v in args.items()}
        return True


def redacting_log_config(base: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """uvicorn's log config with :class:`TokenRedactor` on every handler, and our loggers.

    Parameters
    ----------
    base : mapping, optional
        A ``logging.config.dictConfig`` dict; defaults to uvicorn's ``LOGGING_CONFIG``.

    Returns
    -------
    dict
        A copy with a ``redact_tokens`` filter on each handler and the ``pam_control`` logger
        (warnings and up, as before) writing through uvicorn's ``default`` handler.
    """
    if base is None:
        from uvicorn.config import LOGGING_CONFIG

        base = LOGGING_CONFIG
    cfg = copy.deepcopy(dict(base))
    cfg.setdefault("filters", {})["redact_tokens"] = {"()": TokenRedactor}
    for handler in cfg.get("handlers", {}).values():
        names = list(handler.get("filters", []))
        if "redact_tokens" not in names:
            names.append("redact_tokens")
        handler["filters"] = names
    loggers = cfg.setdefault("loggers", {})
    if "default" in cfg.get("handlers", {}):
        loggers.setdefault(
            "pam_control", {"handlers": ["default"], "level": "WARNING", "propagate": False}
        )
    return cfg
