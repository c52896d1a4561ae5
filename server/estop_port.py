"""The e-stop port: a listener of its own, outside the web process's event loop.

``POST /api/estop`` on the server's port waits for uvicorn's event loop to reach the request;
with hundreds of WebSocket clients to feed on two CPUs that took 50-160 ms (docs/server.md).
This listener is a thread of the web process with its own socket (``estop_port``: the server's
port + 1 by default) and nothing else to do: it accepts a connection, reads one small request,
increments the shared-memory e-stop counter the loop process reads at every tick boundary
(:meth:`server.remote.RemoteLoopService.estop_direct`) and answers once the loop has applied it.
No request to the main port, no WebSocket client and no event-loop task is in its way; it only
shares the interpreter lock, which a waiting thread gets back within the switch interval.

It speaks just enough HTTP/1.1 for a browser's ``fetch`` and for curl:

- ``POST /api/estop`` (body ignored, at most :data:`MAX_BODY` bytes) -> 200 with the reply of
  the main port's ``POST /api/estop`` (``k``, ``state``, ``changed``, ``run_id``) and
  ``"path": "estop-port"``; 503 while the loop process is down or did not apply it within
  :data:`APPLY_TIMEOUT_S`;
- ``OPTIONS`` (a CORS preflight) from an accepted origin -> 204;
- ``GET /healthz`` -> 200 ``{"ok": true}``;
- anything else -> 404 / 405 / 400 / 413; the connection is closed after every reply.

The same rules as the main port (:class:`server.security.SecurityMiddleware`): the token
(``Authorization: Bearer`` or ``?token=``), the Host check when there is no token, and the
Origin check. A browser's page is served by the main port, so its ``Origin`` names that port:
an origin is accepted when its host is one the main port accepts and its port is the main
port's (any port when the main port was chosen by the system), or when it is in
``allowed_origins``; the reply then carries ``Access-Control-Allow-Origin`` for it, so the
dashboard can read it. Bounded: at most :data:`MAX_CONNECTIONS` open connections (beyond:
closed at once), :data:`READ_TIMEOUT_S` to send a request, heads up to :data:`MAX_HEAD` bytes.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import orjson

from .loop_wire import LoopUnavailableError
from .security import FRAME_HEADERS, SecurityMiddleware
from .settings import Settings

__all__ = [
    "APPLY_TIMEOUT_S",
    "MAX_BODY",
    "MAX_CONNECTIONS",
    "MAX_HEAD",
    "READ_TIMEOUT_S",
    "EstopListener",
]

log = logging.getLogger("pam_control.server.estop")

#: Open connections at most; a further one is closed at once.
MAX_CONNECTIONS = 32
#: A request (head and body) must arrive within this (s).
READ_TIMEOUT_S = 2.0
#: Request head (request line and headers) at most (bytes).
MAX_HEAD = 8192
#: Request body at most (bytes); an e-stop needs none.
MAX_BODY = 1024
#: How long a request waits for the loop to apply the e-stop (s).
APPLY_TIMEOUT_S = 0.5

_REASONS = {
    200: "OK",
    204: "No Content",
    400: "Bad Request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not Found",
    405: "Method Not Allowed",
    408: "Request Timeout",
    413: "Content Too Large",
    503: "Service Unavailable",
}


@dataclass
class _Conn:
    sock: socket.socket
    since: float
    buf: bytearray = field(default_factory=bytearray)


@dataclass(frozen=True)
class _Request:
    method: str
    path: str
    query: bytes
    headers: dict[str, str]


class EstopListener:
    """The e-stop port's thread (see the module docstring).

    Parameters
    ----------
    settings : Settings
        ``host``, ``port`` (the main port), ``estop_port``, ``token``, ``allowed_hosts``,
        ``allowed_origins``.
    estop : callable
        ``estop(timeout_s) -> dict``: request the e-stop and wait until the loop applied it
        (:meth:`server.remote.RemoteLoopService.estop_direct`).
    main_port : int or None
        The port the dashboard is served on (for the Origin check); None: any.
    """

    def __init__(
        self,
        settings: Settings,
        estop: Callable[[float], dict[str, Any]],
        main_port: int | None = None,
    ) -> None:
        self._estop = estop
        self._checks = SecurityMiddleware(None, settings)
        self.main_port = main_port if main_port else None
        self.requests = 0
        self.applied = 0
        self.refused = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock = self._bind(settings)
        self.port: int = int(self._sock.getsockname()[1])

    @staticmethod
    def _bind(settings: Settings) -> socket.socket:
        host = settings.host
        want = settings.estop_port
        if want is None:
            want = settings.port + 1 if 0 < settings.port < 65535 else 0
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        for port in dict.fromkeys((want, 0)):
            sock = socket.socket(family, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind((host, port))
            except OSError as exc:
                sock.close()
                if port == 0 or exc.errno != errno.EADDRINUSE or settings.estop_port:
                    raise
                log.warning("e-stop port %d is taken; using a free port", port)
                continue
            sock.listen(64)
            sock.setblocking(False)
            return sock
        raise OSError("no port for the e-stop listener")  # pragma: no cover - unreachable

    # -- the thread --------------------------------------------------------------------------
    def start(self) -> None:
        """Start the listener's thread (a daemon: it never keeps the process alive)."""
        self._thread = threading.Thread(target=self._run, name="pam-estop", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with contextlib.suppress(OSError):
            self._sock.close()

    def info(self) -> dict[str, Any]:
        """``estop_port`` of ``GET /api/loop``: where it listens and what it did."""
        return {
            "port": self.port,
            "path": "/api/estop",
            "requests": self.requests,
            "applied": self.applied,
            "refused": self.refused,
        }

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._sock, selectors.EVENT_READ, None)
        conns: dict[int, _Conn] = {}
        try:
            while not self._stop.is_set():
                for key, _ in sel.select(timeout=0.2):
                    if key.data is None:
                        self._accept(sel, conns)
                    else:
                        self._readable(sel, conns, key.data)
                now = time.monotonic()
                for c in [c for c in conns.values() if now - c.since > READ_TIMEOUT_S]:
                    self._reply(c.sock, 408, {"message": "request not complete in time"})
                    self._drop(sel, conns, c)
        except Exception:  # pragma: no cover - a bug here must not pass silently
            log.exception("the e-stop listener failed")
        finally:
            for c in list(conns.values()):
                self._drop(sel, conns, c)
            sel.close()

    def _accept(self, sel: selectors.BaseSelector, conns: dict[int, _Conn]) -> None:
        for _ in range(16):
            try:
                sock, _addr = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # EMFILE and friends: try again at the next wake-up
                return
            if len(conns) >= MAX_CONNECTIONS:
                with contextlib.suppress(OSError):
                    sock.close()
                self.refused += 1
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _Conn(sock, time.monotonic())
            conns[sock.fileno()] = c
            sel.register(sock, selectors.EVENT_READ, c)

    @staticmethod
    def _drop(sel: selectors.BaseSelector, conns: dict[int, _Conn], c: _Conn) -> None:
        conns.pop(c.sock.fileno(), None)
        with contextlib.suppress(KeyError, ValueError, OSError):
            sel.unregister(c.sock)
        with contextlib.suppress(OSError):
            c.sock.close()

    def _readable(self, sel: selectors.BaseSelector, conns: dict[int, _Conn], c: _Conn) -> None:
        try:
            data = c.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(sel, conns, c)
            return
        c.buf += data
        done = self._complete(c)
        if done is None:
            return
        self._drop_after(sel, conns, c, done)

    def _drop_after(
        self,
        sel: selectors.BaseSelector,
        conns: dict[int, _Conn],
        c: _Conn,
        done: tuple[int, dict[str, Any]] | _Request,
    ) -> None:
        if isinstance(done, _Request):
            status, body, headers = self._handle(done)
        else:
            status, body = done
            headers = []
        self._reply(c.sock, status, body, headers)
        self._drop(sel, conns, c)

    @staticmethod
    def _complete(c: _Conn) -> tuple[int, dict[str, Any]] | _Request | None:
        """The request once it is all here; an error reply; None: wait for more."""
        end = c.buf.find(b"\r\n\r\n")
        if end < 0:
            if len(c.buf) > MAX_HEAD:
                return 413, {"message": f"request head over {MAX_HEAD} bytes"}
            return None
        head = bytes(c.buf[:end]).decode("latin-1")
        lines = head.split("\r\n")
        parts = lines[0].split(" ")
        if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
            return 400, {"message": "not an HTTP/1.x request line"}
        headers: dict[str, str] = {}
        for line in lines[1:]:
            name, sep, value = line.partition(":")
            if not sep:
                return 400, {"message": "malformed header line"}
            headers[name.strip().lower()] = value.strip()
        if "transfer-encoding" in headers:
            return 400, {"message": "chunked bodies are not accepted here"}
        try:
            length = int(headers.get("content-length", "0"))
        except ValueError:
            return 400, {"message": "Content-Length must be an integer"}
        if not 0 <= length <= MAX_BODY:
            return 413, {"message": f"body over {MAX_BODY} bytes (an e-stop needs none)"}
        if len(c.buf) < end + 4 + length:
            return None
        target = urlsplit(parts[1])
        return _Request(parts[0].upper(), target.path, target.query.encode("latin-1"), headers)

    # -- the request -------------------------------------------------------------------------
    def _origin_ok(self, origin: str) -> bool:
        chk = self._checks
        o = origin.strip().rstrip("/").lower()
        if o in chk.allowed_origins:
            return True
        u = urlsplit(o)
        if u.scheme not in ("http", "https") or not u.hostname:
            return False
        if self.main_port is not None and u.port != self.main_port:
            return False
        return chk.host_ok(u.netloc)

    def _handle(self, req: _Request) -> tuple[int, dict[str, Any], list[tuple[str, str]]]:
        chk = self._checks
        h = req.headers
        origin = h.get("origin")
        cors: list[tuple[str, str]] = []
        if origin is not None:
            if not self._origin_ok(origin):
                return 403, {"message": f"origin {origin!r} not allowed"}, []
            cors = [("Access-Control-Allow-Origin", origin.strip()), ("Vary", "Origin")]
        if not chk.host_ok(h.get("host")):
            return 403, {"message": f"host {h.get('host')!r} not allowed"}, []
        if req.path == "/healthz" and req.method in ("GET", "HEAD"):
            return 200, {"ok": True}, cors
        if req.path != "/api/estop":
            return 404, {"message": "only POST /api/estop is served on this port"}, cors
        if req.method == "OPTIONS":
            cors += [
                ("Access-Control-Allow-Methods", "POST"),
                ("Access-Control-Allow-Headers", "authorization, content-type"),
                ("Access-Control-Max-Age", "600"),
            ]
            return 204, {}, cors
        if req.method != "POST":
            return 405, {"message": "use POST /api/estop"}, [*cors, ("Allow", "POST, OPTIONS")]
        if not chk.token_ok(h, req.query):
            return 401, {"message": "missing or wrong bearer token"}, cors
        self.requests += 1
        try:
            reply = self._estop(APPLY_TIMEOUT_S)
        except LoopUnavailableError as exc:
            return 503, {"message": str(exc), "detail": exc.reason}, cors
        except TimeoutError as exc:
            return 503, {"message": str(exc), "detail": str(exc)}, cors
        self.applied += 1
        return 200, {**reply, "path": "estop-port"}, cors

    @staticmethod
    def _reply(
        sock: socket.socket,
        status: int,
        body: dict[str, Any],
        headers: list[tuple[str, str]] | None = None,
    ) -> None:
        payload = b"" if status == 204 else orjson.dumps(body)
        lines = [f"HTTP/1.1 {status} {_REASONS.get(status, 'Error')}"]
        if status != 204:
            lines.append("Content-Type: application/json")
        lines.append(f"Content-Length: {len(payload)}")
        lines.append("Connection: close")
        lines.append("Cache-Control: no-store")
        lines += [f"{k.decode()}: {v.decode()}" for k, v in FRAME_HEADERS]
        lines += [f"{k}: {v}" for k, v in headers or []]
        data = ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + payload
        with contextlib.suppress(OSError):
            sock.setblocking(True)
            sock.settimeout(0.5)
            sock.sendall(data)
