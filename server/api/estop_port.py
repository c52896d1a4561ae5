"""The e-stop port: a listener of its own, outside the web process's event loop.

``POST /api/estop`` on the server's port waits for uvicorn's event loop to reach the request;
with hundreds of WebSocket clients to feed on two CPUs that took 50-160 ms (docs/server.md).
This listener is a thread of the web process with its own socket (``estop_port``: the server's
port + 1 by default) and nothing else to do: it accepts a connection, reads one small request,
increments the shared-memory e-stop counter the loop process reads at every tick boundary
(:meth:`server.loop.remote.RemoteLoopService.estop_direct`) and answers once the loop has applied
it.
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

The same rules as the main port (:class:`server.api.security.SecurityMiddleware`): the token
(``Authorization: Bearer`` or ``?token=``), the Host check when there is no token, and the
Origin check. A browser's page is served by the main port, so its ``Origin`` names that port:
an origin is accepted when its host is one the main port accepts and its port is the main
port's (any port when the main port was chosen by the system), or when it is in
``allowed_origins``; the reply then carries ``Access-Control-Allow-Origin`` for it, so the
dashboard can read it. Bounded: at most :data:`MAX_CONNECTIONS` open connections,
:data:`READ_TIMEOUT_S` to send a request, heads up to :data:`MAX_HEAD` bytes.

Nothing a client sends can take the port away (issue 19):

- **Contained to its connection**: a malformed request line, header, ``Origin`` (``http://x:1x``
  made ``urlsplit().port`` raise and ended the thread), a duplicated ``Host``, ``Origin``,
  ``Content-Length`` or ``Authorization`` is a 400 on that connection; any other exception
  while reading or answering one request is logged (rate-limited) and answered 400 / 503 there.
- **Slow or idle connections cannot keep a quick e-stop out**: a full table does not refuse
  the new connection but closes the oldest incomplete one, those that have sent part of a head
  first (a client that sends its request in one piece, as ``fetch`` and curl do, is never among
  them). A new connection is read at once, readable connections are served before new ones are
  accepted, and at most :data:`ACCEPT_BURST` are accepted per round, so a connection has rounds
  to deliver its request before newer ones can push it out.
- **The thread survives its own failures**: an exception in a round of the select loop is
  logged (at most every :data:`LOG_EVERY_S`), the connections are dropped and the loop starts
  again on a new selector. Only :data:`MAX_FAILURES` failed rounds in a row (or a
  ``BaseException``) end it, and then the listening socket is closed at once, so a client's
  connect is refused instead of hanging, and :attr:`EstopListener.alive` turns False
  (``GET /api/loop``'s ``estop_port.alive``, an alarm in ``/api/status``).

**The UDP e-stop** (a second stop path with no connection at all): the same port number over
UDP, a thread of its own. One datagram ``ESTOP`` (``ESTOP <token>`` when the server has a
token) is one e-stop; the answer is one datagram, the JSON of the TCP reply with ``"status":
200`` and ``"path": "estop-udp"`` (or ``"status": 503`` and the reason). Anything else gets no
answer at all (counted as ``dropped``): no reply to a forged source, no probe of the token.
Nothing is held per sender, so no number of idle or slow clients can keep one out, and it
needs no new file descriptor, so it works while the process has run out of them. The
datagram may be lost (a flooded buffer): a client sends again until it has a reply; an
e-stop applied twice is still one safe state.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import re
import selectors
import socket
import ssl
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import orjson

from server.api.security import FRAME_HEADERS, SecurityMiddleware
from server.api.tls import server_context
from server.loop.wire import LoopUnavailableError
from server.settings import Settings

__all__ = [
    "ACCEPT_BURST",
    "APPLY_TIMEOUT_S",
    "LOG_EVERY_S",
    "MAX_BODY",
    "MAX_CONNECTIONS",
    "MAX_FAILURES",
    "MAX_HEAD",
    "READ_TIMEOUT_S",
    "UDP_MAX",
    "EstopListener",
]

log = logging.getLogger("pam_control.server.estop")

#: Open connections at most; on a full table the oldest incomplete one is closed for a new one.
MAX_CONNECTIONS = 256
#: Connections accepted per round of the select loop at most (the rest wait in the backlog).
ACCEPT_BURST = 32
#: The listening socket's backlog (connections the kernel completes before we accept them).
BACKLOG = 512
#: A request (head and body) must arrive within this (s) of the connection's accept.
READ_TIMEOUT_S = 2.0
#: Request head (request line and headers) at most (bytes).
MAX_HEAD = 8192
#: Request body at most (bytes); an e-stop needs none.
MAX_BODY = 1024
#: How long a request waits for the loop to apply the e-stop (s).
APPLY_TIMEOUT_S = 0.5
#: A UDP e-stop datagram at most (bytes): ``ESTOP`` or ``ESTOP <token>``.
UDP_MAX = 512
#: Failed rounds of the select loop in a row after which the thread gives up and closes the port.
MAX_FAILURES = 20
#: The same kind of failure is logged at most once per this (s); the others are counted.
LOG_EVERY_S = 10.0

#: Headers a request may carry once: a second value is a 400, never "the last one wins".
_SINGLE_HEADERS = frozenset({"host", "origin", "content-length", "authorization"})

_CONTROL = re.compile(r"[\x00-\x08\x0a-\x1f\x7f]")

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


class _BadRequestError(Exception):
    """A request this port cannot read: answered 400 with the message."""


@dataclass(eq=False)
class _Conn:
    sock: socket.socket
    fd: int
    since: float
    buf: bytearray = field(default_factory=bytearray)
    #: A TLS connection whose handshake has not finished yet.
    handshake: bool = False


@dataclass
class _UdpCounters:
    requests: int = 0
    applied: int = 0
    dropped: int = 0
    ended: bool = False


@dataclass(frozen=True)
class _Request:
    method: str
    path: str
    query: bytes
    headers: dict[str, str]


@dataclass
class _Table:
    """The open connections: all in accept order, and those with part of a head sent."""

    sel: selectors.BaseSelector
    conns: dict[int, _Conn] = field(default_factory=dict)
    partial: dict[int, _Conn] = field(default_factory=dict)


class EstopListener:
    """The e-stop port's thread (see the module docstring).

    Parameters
    ----------
    settings : Settings
        ``host``, ``port`` (the main port), ``estop_port``, ``token``, ``allowed_hosts``,
        ``allowed_origins``.
    estop : callable
        ``estop(timeout_s) -> dict``: request the e-stop and wait until the loop applied it
        (:meth:`server.loop.remote.RemoteLoopService.estop_direct`).
    main_port : int or None
        The port the dashboard is served on (for the Origin check); None: any.
    udp : bool
        Also listen for one-datagram e-stops on the same port number over UDP (see the module
        docstring); a UDP port that cannot be had is logged and skipped.
    """

    def __init__(
        self,
        settings: Settings,
        estop: Callable[[float], dict[str, Any]],
        main_port: int | None = None,
        udp: bool = True,
    ) -> None:
        self._estop = estop
        self._checks = SecurityMiddleware(None, settings)
        self.main_port = main_port if main_port else None
        self.requests = 0
        self.applied = 0
        self.refused = 0
        #: Exceptions contained (in one connection or one round of the loop).
        self.errors = 0
        #: Why the thread ended (None while it runs, or before it started).
        self.failure: str | None = None
        self._ended = False
        self._last_log: dict[str, float] = {}
        self._unlogged: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock = self._bind(settings)
        self.port: int = int(self._sock.getsockname()[1])
        #: HTTPS on the port when the main port has it (the same certificate and key).
        self._tls = server_context(settings)
        self.udp = _UdpCounters()
        self._udp_thread: threading.Thread | None = None
        self._udp: socket.socket | None = None
        if udp and self._tls is not None and settings.token:
            # A datagram would carry the token in clear where the lab asked for TLS.
            log.info("no UDP e-stop with TLS and a token (it would send the token in clear)")
            udp = False
        if udp:
            try:
                self._udp = self._bind_udp(settings.host, self.port)
            except OSError as exc:
                log.warning("no UDP e-stop on port %d (%s): TCP only", self.port, exc)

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
            sock.listen(BACKLOG)
            sock.setblocking(False)
            return sock
        raise OSError("no port for the e-stop listener")  # pragma: no cover - unreachable

    @staticmethod
    def _bind_udp(host: str, port: int) -> socket.socket:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.bind((host, port))
        except OSError:
            sock.close()
            raise
        sock.settimeout(0.2)  # the thread looks at its stop flag this often
        return sock

    # -- the thread --------------------------------------------------------------------------
    def start(self) -> None:
        """Start the listener's threads (daemons: they never keep the process alive)."""
        self._thread = threading.Thread(target=self._run, name="pam-estop", daemon=True)
        self._thread.start()
        if self._udp is not None:
            self._udp_thread = threading.Thread(
                target=self._udp_run, name="pam-estop-udp", daemon=True
            )
            self._udp_thread.start()

    def close(self) -> None:
        """Stop the threads and close the sockets."""
        self._stop.set()
        for t in (self._thread, self._udp_thread):
            if t is not None:
                t.join(timeout=2.0)
        for sock in (self._sock, self._udp):
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.close()

    @property
    def alive(self) -> bool:
        """True while the thread serves the port (False before :meth:`start` and once it ended)."""
        t = self._thread
        return t is not None and t.is_alive() and not self._ended

    def info(self) -> dict[str, Any]:
        """``estop_port`` of ``GET /api/loop``: where it listens, whether it does, what it did."""
        return {
            "port": self.port,
            "path": "/api/estop",
            "tls": self._tls is not None,
            "alive": self.alive,
            "failure": self.failure,
            "requests": self.requests,
            "applied": self.applied,
            "refused": self.refused,
            "errors": self.errors,
            "udp": None if self._udp is None else self._udp_info(),
        }

    def _udp_info(self) -> dict[str, Any]:
        t = self._udp_thread
        return {
            "port": self.port,
            "alive": t is not None and t.is_alive() and not self.udp.ended,
            "requests": self.udp.requests,
            "applied": self.udp.applied,
            "dropped": self.udp.dropped,
        }

    def _run(self) -> None:
        try:
            self._serve()
        except BaseException as exc:  # the last resort: said loudly, and the port closed below
            self.failure = f"{type(exc).__name__}: {exc}"
            log.critical("the e-stop listener stopped: %s", self.failure, exc_info=True)
        finally:
            self._ended = True
            # Closed at once: a connect is refused (the dashboard falls back to the main port)
            # instead of waiting in a backlog nobody accepts from.
            with contextlib.suppress(OSError):
                self._sock.close()
            if self.failure is None and not self._stop.is_set():  # pragma: no cover - defensive
                self.failure = "the listener's thread ended"

    def _serve(self) -> None:
        """Rounds of the select loop until :meth:`close`; a failed round starts afresh."""
        failures = 0
        table = self._new_table()
        try:
            while not self._stop.is_set():
                try:
                    self._round(table)
                    failures = 0
                except Exception as exc:
                    failures += 1
                    self.errors += 1
                    self._log_failure("round", "a round of the e-stop listener failed")
                    if failures >= MAX_FAILURES:
                        raise RuntimeError(
                            f"{failures} rounds of the select loop failed in a row; "
                            f"the last: {type(exc).__name__}: {exc}"
                        ) from exc
                    # Whatever state broke the round goes with it: a new selector, no conns.
                    self._close_table(table)
                    table = self._new_table()
                    self._stop.wait(min(0.5, 0.01 * 2**failures))
        finally:
            self._close_table(table)

    def _new_table(self) -> _Table:
        sel = selectors.DefaultSelector()
        sel.register(self._sock, selectors.EVENT_READ, None)
        return _Table(sel)

    def _close_table(self, table: _Table) -> None:
        for c in list(table.conns.values()):
            self._drop(table, c)
        with contextlib.suppress(Exception):
            table.sel.close()

    def _round(self, table: _Table) -> None:
        """One select: serve the readable connections, then accept, then expire."""
        events = table.sel.select(timeout=0.2)
        listening = False
        for key, _ in events:
            if key.data is None:
                listening = True
            else:
                c = table.conns.get(key.data.fd)
                if c is not None and c is key.data:  # not dropped earlier in this round
                    self._readable(table, c)
        if listening:
            self._accept(table)
        now = time.monotonic()
        while table.conns:
            oldest = next(iter(table.conns.values()))
            if now - oldest.since <= READ_TIMEOUT_S:
                break
            self._send(oldest.sock, 408, {"message": "request not complete in time"})
            self._drop(table, oldest)

    def _log_failure(self, kind: str, message: str) -> None:
        """``log.exception(message)`` at most every :data:`LOG_EVERY_S` for ``kind``."""
        now = time.monotonic()
        if now - self._last_log.get(kind, -LOG_EVERY_S) < LOG_EVERY_S:
            self._unlogged[kind] = self._unlogged.get(kind, 0) + 1
            return
        self._last_log[kind] = now
        n = self._unlogged.pop(kind, 0)
        log.exception("%s (%d more not logged since the last report)", message, n)

    def _accept(self, table: _Table) -> None:
        for _ in range(ACCEPT_BURST):
            try:
                sock, _addr = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # EMFILE and friends: try again soon (not at once: no busy loop)
                self.errors += 1
                self._stop.wait(0.01)
                return
            if len(table.conns) >= MAX_CONNECTIONS:
                self._evict(table)
            try:
                sock.setblocking(False)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                if self._tls is not None:
                    sock = self._tls.wrap_socket(
                        sock, server_side=True, do_handshake_on_connect=False
                    )
                c = _Conn(sock, sock.fileno(), time.monotonic(), handshake=self._tls is not None)
                table.sel.register(sock, selectors.EVENT_READ, c)
            except (OSError, ValueError):  # reset before we got to it
                with contextlib.suppress(OSError):
                    sock.close()
                continue
            table.conns[c.fd] = c
            if c.handshake:
                table.partial[c.fd] = c  # evicted first while it has not said a word
            self._readable(table, c)  # a request sent with the connect is served at once

    def _evict(self, table: _Table) -> None:
        """Close the connection that least looks like a quick e-stop to make room."""
        pool = table.partial or table.conns
        victim = next(iter(pool.values()))
        self.refused += 1
        with contextlib.suppress(OSError):  # a reset: no TIME_WAIT left behind for an attacker
            victim.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        self._drop(table, victim)

    @staticmethod
    def _drop(table: _Table, c: _Conn) -> None:
        table.conns.pop(c.fd, None)
        table.partial.pop(c.fd, None)
        with contextlib.suppress(KeyError, ValueError, OSError):
            table.sel.unregister(c.sock)
        with contextlib.suppress(OSError):
            c.sock.close()

    def _readable(self, table: _Table, c: _Conn) -> None:
        if c.handshake:
            assert isinstance(c.sock, ssl.SSLSocket)
            try:
                c.sock.do_handshake()
            except (ssl.SSLWantReadError, ssl.SSLWantWriteError):
                return  # more of the handshake to come (bounded by READ_TIMEOUT_S)
            except (ssl.SSLError, OSError):
                self._drop(table, c)  # not TLS, a wrong version, a reset: that connection only
                return
            c.handshake = False
        try:
            data = c.sock.recv(4096)
        except (BlockingIOError, InterruptedError, ssl.SSLWantReadError, ssl.SSLWantWriteError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(table, c)
            return
        c.buf += data
        headers: list[tuple[str, str]] = []
        try:
            done = self._complete(c)
            if done is None:
                if c.fd not in table.partial:
                    table.partial[c.fd] = c
                return
            if isinstance(done, _Request):
                status, body, headers = self._handle(done)
            else:
                status, body = done
        except _BadRequestError as exc:
            status, body = 400, {"message": str(exc)}
        except Exception:  # a bug in reading one request: that request's problem only
            self.errors += 1
            self._log_failure("request", "an e-stop port request failed")
            status, body = 400, {"message": "malformed request"}
        self._send(c.sock, status, body, headers)
        self._drop(table, c)

    @staticmethod
    def _complete(c: _Conn) -> tuple[int, dict[str, Any]] | _Request | None:
        """The request once it is all here; an error reply; None: wait for more.

        Raises
        ------
        _BadRequestError
            For a request line or header this port does not accept.
        """
        end = c.buf.find(b"\r\n\r\n")
        if end < 0:
            if len(c.buf) > MAX_HEAD:
                return 413, {"message": f"request head over {MAX_HEAD} bytes"}
            return None
        head = bytes(c.buf[:end]).decode("latin-1")
        lines = head.split("\r\n")
        parts = lines[0].split(" ")
        if len(parts) != 3 or not parts[2].startswith("HTTP/1.") or not parts[0].isalpha():
            raise _BadRequestError("not an HTTP/1.x request line")
        headers: dict[str, str] = {}
        for line in lines[1:]:
            name, sep, value = line.partition(":")
            if not sep or not name or name != name.strip() or " " in name or "\t" in name:
                raise _BadRequestError("malformed header line")
            if _CONTROL.search(value):  # never echoed back into a reply's headers
                raise _BadRequestError(f"control character in the {name} header")
            key = name.lower()
            if key in headers and key in _SINGLE_HEADERS:
                raise _BadRequestError(f"duplicated {name} header")
            headers[key] = value.strip()
        if "transfer-encoding" in headers:
            raise _BadRequestError("chunked bodies are not accepted here")
        try:
            length = int(headers.get("content-length", "0"))
        except ValueError:
            raise _BadRequestError("Content-Length must be an integer") from None
        if not 0 <= length <= MAX_BODY:
            return 413, {"message": f"body over {MAX_BODY} bytes (an e-stop needs none)"}
        if len(c.buf) < end + 4 + length:
            return None
        try:
            target = urlsplit(parts[1])
        except ValueError:
            raise _BadRequestError("malformed request target") from None
        return _Request(parts[0].upper(), target.path, target.query.encode("latin-1"), headers)

    # -- the UDP e-stop ------------------------------------------------------------------------
    def _udp_run(self) -> None:
        sock = self._udp
        assert sock is not None
        failures = 0
        try:
            while not self._stop.is_set():
                try:
                    data, addr = sock.recvfrom(UDP_MAX)
                except TimeoutError:
                    continue
                except OSError:
                    if self._stop.is_set():
                        break
                    failures += 1
                    self.errors += 1
                    self._log_failure("udp", "the UDP e-stop socket failed")
                    if failures >= MAX_FAILURES:
                        raise
                    self._stop.wait(min(0.5, 0.01 * 2**failures))
                    continue
                failures = 0
                try:
                    reply = self._udp_handle(data)
                    if reply is not None:
                        sock.sendto(reply, addr)
                except Exception:  # one datagram's problem only
                    self.errors += 1
                    self._log_failure("udp", "a UDP e-stop datagram failed")
        except BaseException:
            log.critical("the UDP e-stop stopped", exc_info=True)
        finally:
            self.udp.ended = True
            with contextlib.suppress(OSError):
                sock.close()

    def _udp_handle(self, data: bytes) -> bytes | None:
        """The reply to one datagram; None (no reply at all) unless it is a valid e-stop.

        Silence for everything else: a datagram can be sent with a forged source address, and
        a reply to it would make this port a reflector.
        """
        word, _, cred = data.strip().partition(b" ")
        chk = self._checks
        role = chk.role_of({"authorization": "Bearer " + cred.decode("latin-1")}, b"")
        if word != b"ESTOP" or role is None or (role == "viewer" and not chk.viewer_estop):
            self.udp.dropped += 1
            return None
        self.udp.requests += 1
        try:
            reply = self._estop(APPLY_TIMEOUT_S)
        except LoopUnavailableError as exc:
            return orjson.dumps({"status": 503, "message": str(exc)})
        except Exception as exc:  # TimeoutError and any other: not applied, said so
            return orjson.dumps({"status": 503, "message": f"{type(exc).__name__}: {exc}"})
        self.udp.applied += 1
        return orjson.dumps({"status": 200, **reply, "path": "estop-udp"})

    # -- the request -------------------------------------------------------------------------
    def _origin_ok(self, origin: str) -> bool:
        """Origin accepted (see the module docstring).

        Raises
        ------
        _BadRequestError
            For an ``Origin`` that is not a URL (a bad port such as ``http://x:1x``, a bracket).
        """
        chk = self._checks
        o = origin.strip().rstrip("/").lower()
        if o in chk.allowed_origins:
            return True
        try:
            u = urlsplit(o)
            hostname, port = u.hostname, u.port
        except ValueError:
            raise _BadRequestError(f"malformed Origin header {origin[:100]!r}") from None
        if u.scheme not in ("http", "https") or not hostname:
            return False
        if self.main_port is not None and port != self.main_port:
            return False
        return chk.host_ok(u.netloc)

    def _handle(self, req: _Request) -> tuple[int, dict[str, Any], list[tuple[str, str]]]:
        chk = self._checks
        h = req.headers
        origin = h.get("origin")
        cors: list[tuple[str, str]] = []
        if origin is not None:
            if not self._origin_ok(origin):
                return 403, {"message": f"origin {origin[:100]!r} not allowed"}, []
            cors = [("Access-Control-Allow-Origin", origin.strip()), ("Vary", "Origin")]
        if not chk.host_ok(h.get("host")):
            return 403, {"message": f"host {h.get('host', '')[:100]!r} not allowed"}, []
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
        role = chk.role_of(h, req.query)
        if role is None:
            return 401, {"message": "missing or wrong bearer token"}, cors
        if role == "viewer" and not chk.viewer_estop:
            return 403, {"message": "role viewer: E-STOP is switched off for viewers"}, cors
        self.requests += 1
        try:
            reply = self._estop(APPLY_TIMEOUT_S)
        except LoopUnavailableError as exc:
            return 503, {"message": str(exc), "detail": exc.reason}, cors
        except TimeoutError as exc:
            return 503, {"message": str(exc), "detail": str(exc)}, cors
        except Exception as exc:  # not applied, said so; the listener serves on
            self.errors += 1
            self._log_failure("estop", "the e-stop port's request to the loop failed")
            msg = f"the e-stop was not applied: {type(exc).__name__}: {exc}"
            return 503, {"message": msg, "detail": msg}, cors
        self.applied += 1
        return 200, {**reply, "path": "estop-port"}, cors

    @staticmethod
    def _send(
        sock: socket.socket,
        status: int,
        body: dict[str, Any],
        headers: list[tuple[str, str]] | None = None,
    ) -> None:
        """The reply, then the connection is closed by the caller.

        Non-blocking first: a reply (under 1 KB) fits a new socket's send buffer, so a client
        that does not read cannot hold the thread; only a remainder waits, at most 0.2 s.
        """
        payload = b"" if status == 204 else orjson.dumps(body)
        lines = [f"HTTP/1.1 {status} {_REASONS.get(status, 'Error')}"]
        if status != 204:
            lines.append("Content-Type: application/json")
        lines.append(f"Content-Length: {len(payload)}")
        lines.append("Connection: close")
        lines.append("Cache-Control: no-store")
        lines += [f"{k.decode()}: {v.decode()}" for k, v in FRAME_HEADERS]
        lines += [f"{k}: {v}" for k, v in headers or []]
        data = ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1", "replace") + payload
        with contextlib.suppress(OSError):
            sent = sock.send(data)
            if sent < len(data):
                sock.settimeout(0.2)
                sock.sendall(data[sent:])
