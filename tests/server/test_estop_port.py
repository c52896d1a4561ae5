"""The e-stop port (server/api/estop_port.py) and the web process's heartbeat, on real sockets.

The listener is tested first against a stand-in for the loop (a function that records the
call), so every rule of the port is checked without a loop process: the reply, the token, the
Host and Origin checks with the CORS header a page needs, the preflight, bad requests, the body
and connection limits and the read timeout. Then against a real server with the loop in its
own process: an e-stop through the port is applied within two ticks of reaching the loop, and a
web process that stops answering (SIGSTOP) leaves the loop in the safe state with the run ended.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import sqlite3
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
from conftest import LiveServer, wait_until

from server.api import estop_port
from server.api.estop_port import EstopListener
from server.loop.wire import LoopUnavailableError
from server.settings import Settings

MAIN_PORT = 8000  # the port the page would be served from (nothing listens there)
ESTOP_REQUEST = b"POST /api/estop HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 0\r\n\r\n"


def raw_request(port: int, data: bytes, timeout_s: float = 5.0) -> bytes:
    """Send ``data`` on a new connection to 127.0.0.1:``port``; all that is read until close."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        s.sendall(data)
        out = bytearray()
        with contextlib.suppress(ConnectionResetError):
            while chunk := s.recv(4096):
                out += chunk
        return bytes(out)


class FakeLoop:
    """Stands in for ``RemoteLoopService.estop_direct``: records calls, answers or raises."""

    def __init__(self, error: Exception | None = None) -> None:
        self.calls: list[float] = []
        self.error = error

    def __call__(self, timeout_s: float) -> dict[str, Any]:
        self.calls.append(timeout_s)
        if self.error is not None:
            raise self.error
        return {"k": 41 + len(self.calls), "state": "safe", "changed": True, "run_id": None}


@pytest.fixture
def listener_factory() -> Iterator[Callable[..., tuple[EstopListener, FakeLoop]]]:
    made: list[EstopListener] = []

    def make(error: Exception | None = None, **settings: Any) -> tuple[EstopListener, FakeLoop]:
        fake = FakeLoop(error)
        st = Settings(port=MAIN_PORT, estop_port=0, **settings)
        lst = EstopListener(st, fake, main_port=MAIN_PORT)
        lst.start()
        made.append(lst)
        return lst, fake

    yield make
    for lst in made:
        lst.close()


def _url(lst: EstopListener, path: str = "/api/estop") -> str:
    return f"http://127.0.0.1:{lst.port}{path}"


def test_a_post_applies_the_estop_and_answers_like_the_main_port(
    listener_factory: Callable[..., tuple[EstopListener, FakeLoop]],
) -> None:
    lst, fake = listener_factory()
    r = httpx.post(_url(lst))
    assert r.status_code == 200
    assert r.json() == {
        "k": 42,
        "state": "safe",
        "changed": True,
        "run_id": None,
        "path": "estop-port",
    }
    assert fake.calls == [estop_port.APPLY_TIMEOUT_S]
    assert r.headers["connection"] == "close" and r.headers["x-frame-options"] == "DENY"
    assert "access-control-allow-origin" not in r.headers  # no Origin, no CORS header
    assert lst.info()["requests"] == lst.info()["applied"] == 1
    assert httpx.get(_url(lst, "/healthz")).json() == {"ok": True}


def test_the_dashboards_origin_is_accepted_with_cors_and_others_are_refused(
    listener_factory: Callable[..., tuple[EstopListener, FakeLoop]],
) -> None:
    lst, fake = listener_factory(allowed_origins=["https://lab.example.org"])
    for origin in (f"http://127.0.0.1:{MAIN_PORT}", f"http://localhost:{MAIN_PORT}"):
        r = httpx.post(_url(lst), headers={"Origin": origin})
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == origin
    r = httpx.post(_url(lst), headers={"Origin": "https://lab.example.org"})
    assert r.status_code == 200
    n = len(fake.calls)
    for origin in (
        "http://evil.example",  # another site
        f"http://127.0.0.1:{MAIN_PORT + 5}",  # another page on this machine
        f"http://evil.example:{MAIN_PORT}",  # the right port of a foreign host
        "null",
    ):
        r = httpx.post(_url(lst), headers={"Origin": origin})
        assert r.status_code == 403 and origin in r.json()["message"], origin
        assert "access-control-allow-origin" not in r.headers
    assert len(fake.calls) == n  # nothing refused reached the loop
    pre = httpx.options(_url(lst), headers={"Origin": f"http://127.0.0.1:{MAIN_PORT}"})
    assert pre.status_code == 204 and "POST" in pre.headers["access-control-allow-methods"]
    assert len(fake.calls) == n  # a preflight is not an e-stop


def test_the_token_and_host_rules_are_the_main_ports(
    listener_factory: Callable[..., tuple[EstopListener, FakeLoop]],
) -> None:
    lst, fake = listener_factory(token="s3cret-token")
    assert httpx.post(_url(lst)).status_code == 401
    assert httpx.post(_url(lst), params={"token": "wrong"}).status_code == 401
    assert not fake.calls
    assert httpx.post(_url(lst), params={"token": "s3cret-token"}).status_code == 200
    r = httpx.post(_url(lst), headers={"Authorization": "Bearer s3cret-token"})
    assert r.status_code == 200 and len(fake.calls) == 2
    open_lst, open_fake = listener_factory()  # no token: the Host must be a loopback name
    r = httpx.post(_url(open_lst), headers={"Host": "rebound.example:9"})
    assert r.status_code == 403 and "host" in r.json()["message"] and not open_fake.calls


def test_bad_requests_get_a_clear_status_and_never_reach_the_loop(
    listener_factory: Callable[..., tuple[EstopListener, FakeLoop]],
) -> None:
    lst, fake = listener_factory()
    assert httpx.get(_url(lst)).status_code == 405
    assert httpx.post(_url(lst, "/api/start")).status_code == 404
    with socket.create_connection(("127.0.0.1", lst.port), timeout=5) as s:
        # a body announced far over the cap: refused from the head, the body never read
        s.sendall(b"POST /api/estop HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 999999\r\n\r\n")
        assert s.recv(4096).startswith(b"HTTP/1.1 413 ")
    with socket.create_connection(("127.0.0.1", lst.port), timeout=5) as s:
        s.sendall(b"BREW /pot\r\n\r\n")
        assert s.recv(4096).startswith(b"HTTP/1.1 400 ")
    assert not fake.calls


def test_a_dead_or_stuck_loop_is_a_503_with_the_reason(
    listener_factory: Callable[..., tuple[EstopListener, FakeLoop]],
) -> None:
    lst, _ = listener_factory(error=LoopUnavailableError("loop process killed by SIGKILL", {}))
    r = httpx.post(_url(lst))
    assert r.status_code == 503 and "SIGKILL" in r.json()["message"]
    lst2, _ = listener_factory(error=TimeoutError("the loop did not apply the e-stop in 0.5 s"))
    r = httpx.post(_url(lst2))
    assert r.status_code == 503 and "did not apply" in r.json()["message"]


def test_a_full_table_makes_room_for_a_new_connection_and_idle_ones_time_out(
    listener_factory: Callable[..., tuple[EstopListener, FakeLoop]],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(estop_port, "MAX_CONNECTIONS", 3)
    lst, fake = listener_factory()
    idle = [socket.create_connection(("127.0.0.1", lst.port), timeout=5) for _ in range(3)]
    try:
        idle[0].sendall(b"POST /api/estop HTTP/1.1\r\n")  # a head that never ends
        # a full table: the new connection is served, the oldest incomplete one is closed
        reply = raw_request(lst.port, ESTOP_REQUEST)
        assert reply.startswith(b"HTTP/1.1 200 "), reply[:80]
        with contextlib.suppress(ConnectionResetError):
            assert idle[0].recv(100) == b""  # closed unanswered (a reset, or an EOF)
        # each silent connection gets 408 once its time is up, and then a POST goes through
        for s in idle[1:]:
            assert s.recv(4096).startswith(b"HTTP/1.1 408 ")
        assert httpx.post(_url(lst)).status_code == 200 and len(fake.calls) == 2
        assert lst.info()["refused"] == 1
    finally:
        for s in idle:
            s.close()


def test_a_port_that_is_taken_falls_back_to_a_free_one() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        taken = busy.getsockname()[1]
        lst = EstopListener(Settings(port=taken - 1), FakeLoop(), main_port=taken - 1)
        try:
            assert lst.port not in (taken, 0)
        finally:
            lst.close()
        with pytest.raises(OSError):  # a port asked for by name must be had, or it is an error
            EstopListener(Settings(port=9, estop_port=taken), FakeLoop())


# -- against a real server, the loop in its own process ---------------------------------------


@pytest.fixture
def proc_server(live_server_factory: Callable[..., LiveServer]) -> LiveServer:
    return live_server_factory("--plant", "arx", env={"PAM_LOOP_PROCESS": "1"})


def test_an_estop_through_the_port_is_applied_within_two_ticks_of_reaching_the_loop(
    proc_server: LiveServer,
) -> None:
    srv = proc_server
    with srv.client() as c:
        info = c.get("/api/loop").json()
        port = info["estop_port"]["port"]
        assert info["mode"] == "process" and port not in (0, srv.port)
        k0 = c.post("/api/start").json()["k"]
        assert wait_until(lambda: c.get("/api/status").json()["k"] > k0 + 40)
        r = httpx.post(
            f"http://127.0.0.1:{port}/api/estop",
            headers={"Origin": srv.base_url},
            timeout=5,
        )
        assert r.status_code == 200, r.text
        assert r.headers["access-control-allow-origin"] == srv.base_url
        # the reply came from the shared counter; the status snapshot follows within 0.2 s (a
        # status older than the e-stop already reads safe: its alarm comes with the next one)
        assert wait_until(
            lambda: (b := c.get("/api/status").json())["state"] == "safe" and bool(b["alarms"])
        )
        st = c.get("/api/status").json()
        es = st["loop"]["process"]["estop"]
        assert st["alarms"][0]["source"] == "estop"
        assert r.json()["k"] == es["applied_k"] and es["direct"] == 1 and es["requests"] == 0
        assert 0 <= es["applied_k"] - es["request_k"] <= 2, es
        # the main port's e-stop still works, and both count on the same counter
        assert c.post("/api/estop").json()["state"] == "safe"
        es = c.get("/api/status").json()["loop"]["process"]["estop"]
        assert es["requested"] == es["applied"] == 2
        metrics = c.get("/metrics").text
        assert "pam_estop_port_requests_total 1" in metrics and "pam_loop_up 1" in metrics
        assert c.get("/api/loop").json()["estop_port"]["applied"] == 1


def _run_ended(db: Any) -> str | None:
    """How the last run in ``db`` ended (None while recording or before the file exists)."""
    try:
        with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
            row = con.execute("SELECT ended FROM runs ORDER BY id DESC LIMIT 1").fetchone()
    except sqlite3.Error:
        return None
    return None if row is None else row[0]


def test_a_stopped_web_process_leaves_the_loop_safe_and_the_run_recorded(
    live_server_factory: Callable[..., LiveServer], tmp_path: Any
) -> None:
    db = tmp_path / "hang.db"
    srv = live_server_factory("--plant", "arx", env={"PAM_LOOP_PROCESS": "1", "PAM_DB": str(db)})
    assert srv.proc is not None
    with srv.client() as c:
        k0 = c.post("/api/start").json()["k"]
        assert wait_until(lambda: c.get("/api/status").json()["k"] > k0 + 40)
        os.kill(srv.proc.pid, signal.SIGSTOP)
        try:
            # the loop's own heartbeat check (1 s by default) fires while this process is
            # stopped: the loop process's recorder writes the run's end into the database,
            # which this test reads without the web process (a bound on waiting, not a timing)
            assert wait_until(lambda: _run_ended(db) == "trip", timeout_s=60.0)
        finally:
            os.kill(srv.proc.pid, signal.SIGCONT)
        # the web side's status snapshot catches up with the loop once it runs again
        assert wait_until(lambda: c.get("/api/status").json()["state"] == "safe")
        st = c.get("/api/status").json()
        assert st["state"] == "safe" and st["run_id"] is None
        alarm = st["alarms"][-1]
        assert alarm["source"] == "supervisor" and "unresponsive" in alarm["reason"]
        assert st["safe_state"] is True and st["loop"]["alive"] is True
        assert wait_until(lambda: c.get("/api/runs").json()["runs"][0]["ended"] is not None)
        run = c.get("/api/runs").json()["runs"][0]
    assert run["ended"] == "trip"
    with sqlite3.connect(db) as con:
        q = "SELECT k FROM samples WHERE run_id = ? ORDER BY k"
        ks = [k for (k,) in con.execute(q, (run["id"],))]
        q = "SELECT payload FROM events WHERE run_id = ? AND kind = 'run' ORDER BY seq"
        ends = [json.loads(p) for (p,) in con.execute(q, (run["id"],))]
    assert ends[-1]["action"] == "trip" and "unresponsive" in ends[-1]["reason"]
    assert ks and ks == list(range(ks[0], ks[0] + len(ks)))  # every tick up to the end
    assert ks[-1] + 1 == alarm["k"]  # recorded up to the tick before the safe state
