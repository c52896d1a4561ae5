"""Attacks on the stop path, each against a real server (issue 19), and what must survive them.

A real ``pam-control serve`` (the loop in its own process, real sockets on 127.0.0.1) takes one
unauthenticated packet with a malformed ``Origin`` (it used to end the e-stop listener's thread
for good), a slowloris attack on the e-stop port (it used to keep every e-stop out), duplicated
``Host`` / ``Origin`` headers (judged on the last value) and a cross-site WebSocket handshake
without ``Origin`` (let in); after each, a legitimate quick e-stop must get through. The
one-datagram UDP e-stop is answered (also while the TCP side is under attack) and needs the
token when there is one; anything else gets no answer. The listener whose thread ends anyway
is made in process (a selector that fails, injected): its port must close and it must say so
(``alive``, an alarm in ``/api/status``).

Bounded: every socket has a timeout, every attack runs in a ``with`` block that stops its
thread, and nothing is asserted on the wall clock; the attacks' figures are printed (``-s``).
"""

from __future__ import annotations

import contextlib
import errno
import json
import selectors
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import httpx
import pytest
from conftest import AppClient, LiveServer, wait_until

from server.api import estop_port
from server.api.estop_port import EstopListener
from server.settings import Settings


@dataclass
class EstopReply:
    """One e-stop attempt: the status (None: no reply) and how long it took (s)."""

    status: int | None
    elapsed_s: float
    error: str | None = None


def raw_request(port: int, data: bytes, timeout_s: float = 5.0) -> bytes:
    """Send ``data`` on a new connection to 127.0.0.1:``port``; everything read until close."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        s.sendall(data)
        out = bytearray()
        with contextlib.suppress(TimeoutError, ConnectionResetError):
            while chunk := s.recv(4096):
                out += chunk
        return bytes(out)


def estop_raw(port: int, timeout_s: float = 3.0, extra: bytes = b"") -> EstopReply:
    """A legitimate quick e-stop: connect, the whole request in one send, read the reply.

    Parameters
    ----------
    port : int
        The e-stop port on 127.0.0.1.
    timeout_s : float
        Bound on connecting and on the reply (s); past it the attempt counts as failed.
    extra : bytes
        Extra header lines (each ending in CRLF), e.g. an ``Authorization`` header.
    """
    req = b"POST /api/estop HTTP/1.1\r\nHost: 127.0.0.1\r\n" + extra + b"Content-Length: 0\r\n\r\n"
    t0 = time.perf_counter()
    try:
        reply = raw_request(port, req, timeout_s)
    except OSError as exc:
        return EstopReply(None, time.perf_counter() - t0, repr(exc))
    elapsed = time.perf_counter() - t0
    parts = reply.split(b" ", 2)
    if len(parts) < 2 or not parts[1].isdigit():
        return EstopReply(None, elapsed, f"no reply: {reply[:60]!r}")
    return EstopReply(int(parts[1]), elapsed)


@dataclass
class Slowloris:
    """``n`` connections trickling a never-ending head, one byte each per ``interval_s``.

    Every connection the server closes is reopened at once, so ``n`` stay open (or try to).
    A daemon thread; :meth:`stop` ends it and closes every socket. ``opened`` counts the
    connections made, ``closed_by_server`` those the server closed.
    """

    port: int
    n: int = 40
    interval_s: float = 0.05
    opened: int = 0
    closed_by_server: int = 0
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    _HEAD = b"POST /api/estop HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Pad: "

    def __enter__(self) -> Slowloris:
        self._thread = threading.Thread(target=self._run, name="slowloris", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        """End the attack: the thread stops and every socket is closed."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _open(self, sel: selectors.BaseSelector, socks: dict[socket.socket, int]) -> None:
        try:
            s = socket.create_connection(("127.0.0.1", self.port), timeout=1.0)
        except OSError:
            return
        s.setblocking(False)
        self.opened += 1
        socks[s] = 0
        sel.register(s, selectors.EVENT_READ)

    def _close(
        self, sel: selectors.BaseSelector, socks: dict[socket.socket, int], s: socket.socket
    ) -> None:
        socks.pop(s, None)
        with contextlib.suppress(KeyError, ValueError):
            sel.unregister(s)
        s.close()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        socks: dict[socket.socket, int] = {}
        next_byte = time.monotonic()
        try:
            while not self._stop.is_set():
                while len(socks) < self.n and not self._stop.is_set():
                    before = len(socks)
                    self._open(sel, socks)
                    if len(socks) == before:
                        break  # refused: try again at the next round
                timeout = max(0.0, next_byte - time.monotonic())
                for key, _ in sel.select(timeout=timeout):
                    s = key.fileobj
                    assert isinstance(s, socket.socket)
                    try:
                        data = s.recv(4096)
                    except BlockingIOError:
                        continue
                    except OSError:
                        data = b""
                    if not data or data.startswith(b"HTTP/"):
                        self.closed_by_server += 1
                        self._close(sel, socks, s)
                if time.monotonic() >= next_byte:
                    next_byte += self.interval_s
                    for s in list(socks):
                        i = socks[s]
                        byte = self._HEAD[i : i + 1] or b"a"
                        try:
                            s.send(byte)
                        except BlockingIOError:
                            continue
                        except OSError:
                            self.closed_by_server += 1
                            self._close(sel, socks, s)
                            continue
                        socks[s] = i + 1
        finally:
            for s in list(socks):
                self._close(sel, socks, s)
            sel.close()


# -- a real server, the loop in its own process -------------------------------------------------


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """One real server for the module: ``--plant arx``, the loop in its own process."""
    db = tmp_path_factory.mktemp("attacks") / "runs.db"
    env = {"PAM_LOOP_PROCESS": "1", "PAM_DB": str(db)}
    srv = LiveServer(args=["--plant", "arx"], env=env).start()
    yield srv
    srv.stop()
    if srv.log_path is not None:
        srv.log_path.unlink(missing_ok=True)


def _estop_port(srv: LiveServer) -> int:
    info = httpx.get(srv.base_url + "/api/loop", timeout=10).json()["estop_port"]
    assert info is not None and info.get("alive", True), info
    return int(info["port"])


def _status(reply: bytes) -> int | None:
    parts = reply.split(b" ", 2)
    return int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else None


@pytest.mark.parametrize(
    "origin",
    [
        "http://x:1x",
        "http://127.0.0.1:99999",
        "http://[::1",
        "http://a:1:2",
        "http://127.0.0.1:8000\x0bx",
    ],
)
def test_a_malformed_origin_is_a_400_and_the_next_estop_gets_through(
    server: LiveServer, origin: str
) -> None:
    port = _estop_port(server)
    bad = (
        b"POST /api/estop HTTP/1.1\r\nHost: 127.0.0.1\r\nOrigin: "
        + origin.encode("latin-1")
        + b"\r\nContent-Length: 0\r\n\r\n"
    )
    reply = raw_request(port, bad)
    assert _status(reply) == 400, reply[:200]
    ok = estop_raw(port)
    assert ok.status == 200, ok
    info = httpx.get(server.base_url + "/api/loop", timeout=10).json()["estop_port"]
    assert info["alive"] is True and info["failure"] is None


def test_a_malformed_request_target_is_a_400_and_the_port_serves_on(server: LiveServer) -> None:
    port = _estop_port(server)
    for target in (b"//[x/api/estop", b"http://[::1/api/estop"):
        req = b"POST " + target + b" HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
        assert _status(raw_request(port, req)) == 400
    assert estop_raw(port).status == 200


@pytest.mark.parametrize("n", [40, 300])
def test_slowloris_cannot_keep_a_quick_estop_out(server: LiveServer, n: int) -> None:
    """40 trickling connections (the issue's attack) and 300 (more than the port holds)."""
    port = _estop_port(server)
    with Slowloris(port, n=n) as attack:
        assert wait_until(lambda: attack.opened >= n, timeout_s=30.0)
        replies = [estop_raw(port, timeout_s=3.0) for _ in range(12)]
        opened, closed = attack.opened, attack.closed_by_server
    ms = sorted(round(r.elapsed_s * 1e3, 1) for r in replies)
    print(f"slowloris n={n}: opened {opened}, closed by the server {closed}; e-stops (ms) {ms}")
    assert [r.status for r in replies] == [200] * 12, replies


@pytest.mark.parametrize(
    "lines",
    [
        [b"Origin: http://evil.example", b"Origin: {own}"],
        [b"Origin: {own}", b"Origin: http://evil.example"],
        [b"Host: rebound.example", b"Host: 127.0.0.1"],
    ],
    ids=["origin-evil-first", "origin-evil-last", "host-evil-first"],
)
def test_a_duplicated_host_or_origin_is_refused_on_the_estop_port(
    server: LiveServer, lines: list[bytes]
) -> None:
    port = _estop_port(server)
    own = server.base_url.encode()
    head = b"".join(line.replace(b"{own}", own) + b"\r\n" for line in lines)
    if not any(line.startswith(b"Host:") for line in lines):
        head = b"Host: 127.0.0.1\r\n" + head
    before = httpx.get(server.base_url + "/api/loop", timeout=10).json()["estop_port"]
    reply = raw_request(port, b"POST /api/estop HTTP/1.1\r\n" + head + b"\r\n")
    assert _status(reply) == 400 and b"duplicated" in reply, reply[:200]
    after = httpx.get(server.base_url + "/api/loop", timeout=10).json()["estop_port"]
    assert after["requests"] == before["requests"]  # refused before it reached the loop
    assert estop_raw(port).status == 200


def test_a_duplicated_origin_is_refused_on_the_main_port(server: LiveServer) -> None:
    own = server.base_url
    for pair in (
        (("Origin", "http://evil.example"), ("Origin", own)),
        (("Origin", own), ("Origin", "http://evil.example")),
    ):
        r = httpx.get(own + "/api/status", headers=list(pair), timeout=10)
        assert r.status_code == 400 and "duplicated" in r.json()["message"], r.text
    assert httpx.get(own + "/api/status", headers={"Origin": own}, timeout=10).status_code == 200


def _ws_handshake(srv: LiveServer, extra: bytes) -> bytes:
    req = (
        b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nUpgrade: websocket\r\n"
        b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
        b"Sec-WebSocket-Version: 13\r\n" % srv.port
    )
    with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as s:
        s.sendall(req + extra + b"\r\n")
        return s.recv(4096)


@pytest.mark.parametrize("site", [b"cross-site", b"same-site"])
def test_a_cross_site_websocket_without_origin_is_refused(server: LiveServer, site: bytes) -> None:
    reply = _ws_handshake(server, b"Sec-Fetch-Site: " + site + b"\r\n")
    assert _status(reply) == 403, reply[:200]
    # the same handshake from a script (no such header) or the dashboard itself is let in
    assert _status(_ws_handshake(server, b"")) == 101
    own = b"Origin: %s\r\nSec-Fetch-Site: same-origin\r\n" % server.base_url.encode()
    assert _status(_ws_handshake(server, own)) == 101


def estop_udp(port: int, datagram: bytes = b"ESTOP", tries: int = 5) -> dict[str, Any] | None:
    """Send a UDP e-stop to 127.0.0.1:``port`` until a reply comes (``tries`` x 1 s at most)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(1.0)
        for _ in range(tries):
            s.sendto(datagram, ("127.0.0.1", port))
            try:
                data, _ = s.recvfrom(4096)
            except TimeoutError:
                continue
            reply: dict[str, Any] = json.loads(data)
            return reply
    return None


def _udp_info(srv: LiveServer) -> dict[str, Any]:
    loop = httpx.get(srv.base_url + "/api/loop", headers=srv.headers(), timeout=10).json()
    info: dict[str, Any] = loop["estop_port"]["udp"]
    return info


def test_a_one_datagram_udp_estop_is_applied_and_anything_else_is_dropped(
    server: LiveServer,
) -> None:
    port = _estop_port(server)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for junk in (b"GET / HTTP/1.1\r\n\r\n", b"estop", b"\x00" * 600):
            s.sendto(junk, ("127.0.0.1", port))
    reply = estop_udp(port)
    assert reply is not None and reply["status"] == 200, reply
    assert reply["state"] == "safe" and reply["path"] == "estop-udp"
    info = _udp_info(server)
    assert info["alive"] is True and info["applied"] >= 1 and info["dropped"] >= 3
    with Slowloris(port, n=300) as attack:  # the TCP side under attack: the datagram is not
        assert wait_until(lambda: attack.opened >= 300, timeout_s=30.0)
        replies = [estop_udp(port) for _ in range(5)]
    assert [r and r["status"] for r in replies] == [200] * 5


def test_the_udp_estop_needs_the_token_when_there_is_one(
    live_server_factory: Callable[..., LiveServer],
) -> None:
    srv = live_server_factory(
        "--plant", "arx", "--token", "udp-s3cret", env={"PAM_LOOP_PROCESS": "1"}
    )
    port = int(_udp_info(srv)["port"])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for wrong in (b"ESTOP", b"ESTOP udp-wrong", b"ESTOP udp-s3cret-and-more"):
            s.sendto(wrong, ("127.0.0.1", port))
    reply = estop_udp(port, b"ESTOP udp-s3cret")  # the first reply is this one's: no other has one
    assert reply is not None and reply["status"] == 200 and reply["path"] == "estop-udp"
    info = _udp_info(srv)
    assert info["dropped"] == 3 and info["requests"] >= 1 and info["applied"] >= 1


# -- a listener whose select loop fails (injected in process) ---------------------------------


class FakeLoop:
    """Stands in for ``RemoteLoopService.estop_direct``: counts the calls."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, timeout_s: float) -> dict[str, Any]:
        self.calls += 1
        return {"k": self.calls, "state": "safe", "changed": True, "run_id": None}


def _failing_selector(fail: list[int]) -> type[selectors.BaseSelector]:
    """A selector class whose ``select`` raises while ``fail[0] != 0`` (counting down)."""

    class Failing(selectors.DefaultSelector):
        def select(self, timeout: float | None = None) -> Any:
            if fail[0] != 0:
                fail[0] -= 1
                raise OSError(errno.EBADF, "injected select failure")
            return super().select(timeout)

    return Failing


@pytest.fixture
def make_listener() -> Iterator[Callable[[], tuple[EstopListener, FakeLoop]]]:
    made: list[EstopListener] = []

    def make() -> tuple[EstopListener, FakeLoop]:
        fake = FakeLoop()
        lst = EstopListener(Settings(port=8000, estop_port=0), fake, main_port=8000)
        lst.start()
        made.append(lst)
        return lst, fake

    yield make
    for lst in made:
        lst.close()


def test_a_failed_round_of_the_select_loop_is_survived(
    make_listener: Callable[[], tuple[EstopListener, FakeLoop]], monkeypatch: pytest.MonkeyPatch
) -> None:
    fail = [2]
    monkeypatch.setattr(estop_port.selectors, "DefaultSelector", _failing_selector(fail))
    lst, fake = make_listener()
    assert wait_until(lambda: fail[0] == 0)
    assert estop_raw(lst.port).status == 200 and fake.calls == 1
    info = lst.info()
    assert info["alive"] is True and info["errors"] == 2 and info["failure"] is None


def test_a_listener_whose_thread_ends_closes_its_port_and_says_so(
    make_listener: Callable[[], tuple[EstopListener, FakeLoop]],
    monkeypatch: pytest.MonkeyPatch,
    app_client_factory: Callable[..., AppClient],
) -> None:
    monkeypatch.setattr(estop_port, "MAX_FAILURES", 3, raising=False)
    monkeypatch.setattr(estop_port.selectors, "DefaultSelector", _failing_selector([-1]))
    lst, fake = make_listener()
    assert wait_until(lambda: not lst.info().get("alive", True), timeout_s=30.0)
    info = lst.info()
    assert info["alive"] is False and "injected select failure" in info["failure"]
    with pytest.raises(ConnectionRefusedError):  # refused at once, not a connect that hangs
        socket.create_connection(("127.0.0.1", lst.port), timeout=5).close()
    assert fake.calls == 0
    monkeypatch.undo()  # the selector class is the whole process's: the app needs a real one
    # /api/status says so: an alarm naming the port (the listener put where serve puts it)
    ac = app_client_factory()
    ac.app.state.estop_listener = lst
    alarms = ac.client.get("/api/status").json()["alarms"]
    assert [a["source"] for a in alarms] == ["estop-port"]
    assert str(lst.port) in alarms[0]["reason"] and "main port" in alarms[0]["reason"]
