"""Operators and viewers, the control lock, and TLS (issue 23's sharing of a rig).

The lock and the session rules are tested as plain objects with a fake clock; the roles, the
lock and TLS on a real ``pam-control serve`` on loopback: every route of the app's OpenAPI
table and the WebSocket, with the operator's token, a viewer's and none.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import ssl
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets
from conftest import ROOT, SERVE_MAIN, free_port, wait_until

from server.api.access import (
    Actor,
    ControlLock,
    LockHeldError,
    actor_from_headers,
    is_change,
    viewer_may,
)
from server.api.tls import insecure_warning
from server.settings import Settings

OP = "operator-token-1"
VIEW = "viewer-token-1"


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _actor(session: str, role: str = "operator") -> Actor:
    return Actor(role=role, session=session, name=session.upper())  # type: ignore[arg-type]


# -- the lock as an object ---------------------------------------------------------------------
def test_the_first_change_takes_the_lock_and_another_session_gets_the_holder_named() -> None:
    clock = FakeClock()
    lock = ControlLock(True, 300.0, clock)
    seen: list[tuple[str, str, Any]] = []
    lock.listeners.append(lambda kind, a, prev: seen.append((kind, a.session, prev)))
    lock.check_change(_actor("a"))
    clock.t += 10
    lock.check_change(_actor("a"))  # the holder keeps it
    with pytest.raises(LockHeldError) as info:
        lock.check_change(_actor("b"))
    assert info.value.holder["session"] == "a"
    assert "held by 'A'" in str(info.value) and "POST /api/control/take" in str(info.value)
    assert info.value.holder["idle_s"] == 0.0  # its last change was just now
    assert seen == [("taken", "a", None)]


def test_a_holder_idle_past_the_limit_loses_the_lock_to_the_next_change() -> None:
    clock = FakeClock()
    lock = ControlLock(True, 60.0, clock)
    lock.check_change(_actor("a"))
    clock.t += 59.9
    with pytest.raises(LockHeldError):
        lock.check_change(_actor("b"))
    clock.t += 0.2  # 60.1 s since a's last change
    lock.check_change(_actor("b"))
    holder = lock.holder()
    assert holder is not None and holder["session"] == "b"


def test_take_over_is_reported_with_the_previous_holder_and_release_frees_it() -> None:
    lock = ControlLock(True, 300.0, FakeClock())
    seen: list[tuple[str, str, Any]] = []
    lock.listeners.append(lambda kind, a, prev: seen.append((kind, a.session, prev)))
    lock.check_change(_actor("a"))
    prev = lock.take(_actor("b"))
    assert prev is not None and prev["session"] == "a"
    with pytest.raises(LockHeldError):
        lock.check_change(_actor("a"))
    assert not lock.release(_actor("a"))  # not a's to release
    assert lock.release(_actor("b"))
    assert lock.holder() is None
    lock.check_change(_actor("a"))
    assert [s[0] for s in seen] == ["taken", "taken over", "released", "taken"]
    assert seen[1][2]["session"] == "a"


def test_a_listener_that_raises_does_not_fail_the_change() -> None:
    lock = ControlLock(True, 300.0, FakeClock())

    def boom(*_: Any) -> None:
        raise RuntimeError("listener down")

    lock.listeners.append(boom)
    lock.check_change(_actor("a"))
    assert lock.holder() is not None


def test_a_disabled_lock_lets_every_operator_change() -> None:
    lock = ControlLock(False, 1.0, FakeClock())
    lock.check_change(_actor("a"))
    lock.check_change(_actor("b"))
    assert lock.holder() is None


@pytest.mark.parametrize(
    ("headers", "want"),
    [
        ({}, ("script@10.1.2.3", "script@10.1.2.3")),
        ({"x-pam-session": "tab-1"}, ("tab-1", "tab-1")),
        ({"x-pam-session": "tab-1", "x-pam-name": " Ana "}, ("tab-1", "Ana")),
    ],
)
def test_a_request_is_a_session_by_its_header_or_its_address(
    headers: dict[str, str], want: tuple[str, str]
) -> None:
    actor = actor_from_headers("operator", headers, ("10.1.2.3", 5555))
    assert isinstance(actor, Actor)
    assert (actor.session, actor.name) == want


@pytest.mark.parametrize(
    ("headers", "field"),
    [
        ({"x-pam-session": "a b"}, "x-pam-session"),
        ({"x-pam-session": "x" * 65}, "x-pam-session"),
        ({"x-pam-name": "a\x07"}, "x-pam-name"),
        ({"x-pam-name": "n" * 65}, "x-pam-name"),
        ({"x-pam-name": "  "}, "x-pam-name"),
    ],
)
def test_bad_session_headers_are_refused_naming_the_header(
    headers: dict[str, str], field: str
) -> None:
    why = actor_from_headers("operator", headers, None)
    assert isinstance(why, str) and why.startswith(field)


def test_what_a_viewer_may_send_and_what_the_lock_guards() -> None:
    assert viewer_may("GET", "/api/runs", True)
    assert viewer_may("POST", "/api/estop", True)
    assert not viewer_may("POST", "/api/estop", False)
    assert not viewer_may("PATCH", "/api/controller", True)
    assert not viewer_may("POST", "/api/control/take", True)
    assert is_change("PATCH", "/api/controller")
    assert is_change("DELETE", "/api/runs/3")
    assert not is_change("POST", "/api/estop")  # never held back by the lock
    assert not is_change("POST", "/api/control/take")
    assert not is_change("GET", "/api/status")


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"viewer_token": VIEW}, "needs an operator token"),
        ({"token": OP, "viewer_token": OP}, "must differ"),
        ({"token": OP, "viewer_token": "short"}, "viewer_token must be at least 8"),
        ({"tls_cert": "/x.pem"}, "tls_cert and tls_key go together"),
    ],
)
def test_access_settings_that_cannot_work_are_refused(kw: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        Settings(**kw)


def test_a_token_in_clear_text_beyond_loopback_is_warned_about() -> None:
    why = insecure_warning(Settings(host="10.0.0.5", token=OP))
    assert why is not None and "without TLS" in why and "--tls-cert" in why
    assert insecure_warning(Settings(host="127.0.0.1", token=OP)) is None
    assert insecure_warning(Settings(host="10.0.0.5")) is None  # serve refuses that anyway


# -- a real server -----------------------------------------------------------------------------
class Serve:
    """``pam-control serve`` with extra args; ``scheme`` https when TLS is on."""

    def __init__(
        self,
        tmp: Path,
        *args: str,
        scheme: str = "http",
        verify: Any = True,
        env: dict[str, str] | None = None,
    ) -> None:
        self.port = free_port()
        self.base = f"{scheme}://127.0.0.1:{self.port}"
        self.verify = verify
        extra = env or {}
        env = {k: v for k, v in os.environ.items() if not k.startswith("PAM_")}
        env.update({"PAM_DB": str(tmp / "runs.db"), "PAM_ESTOP_PORT": "0", **extra})
        self.log = tmp / f"serve-{self.port}.log"
        cmd = [sys.executable, "-c", SERVE_MAIN, "serve", "--port", str(self.port), *args]
        with self.log.open("wb") as fh:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=fh, stderr=fh)

        def up() -> bool:
            if self.proc.poll() is not None:
                raise RuntimeError(self.log.read_text())
            try:
                return httpx.get(self.base + "/healthz", verify=verify, timeout=1).is_success
            except httpx.HTTPError:
                return False

        if not wait_until(up, 120):
            self.stop()
            raise RuntimeError("server did not come up:\n" + self.log.read_text())

    def client(self, token: str | None, session: str | None = None) -> httpx.Client:
        h = {"Authorization": f"Bearer {token}"} if token else {}
        if session:
            h.update({"X-PAM-Session": session, "X-PAM-Name": session.title()})
        return httpx.Client(base_url=self.base, headers=h, verify=self.verify, timeout=20)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Any:
    srv = Serve(tmp_path_factory.mktemp("access"), "--token", OP, "--viewer-token", VIEW)
    yield srv
    srv.stop()


def _routes(srv: Serve) -> list[tuple[str, str]]:
    """Every (method, path) of the app's OpenAPI table, path parameters filled in."""
    spec = srv.client(OP).get("/openapi.json").json()
    out = []
    for path, ops in spec["paths"].items():
        concrete = re.sub(r"\{[^}]+\}", "999999", path)
        out += [
            (m.upper(), concrete) for m in ops if m in ("get", "post", "put", "patch", "delete")
        ]
    return sorted(out)


def test_every_route_with_no_token_a_viewer_and_the_operator(shared: Serve) -> None:
    """The role table: no token 401 on the API; a viewer reads and presses E-STOP, and every
    change of its is a 403 naming the role; the operator is never refused for its role."""
    routes = _routes(shared)
    assert len(routes) > 40
    table: dict[str, dict[str, int]] = {}
    anon, viewer = shared.client(None), shared.client(VIEW)
    for method, path in routes:
        api = path.startswith("/api") or path == "/metrics"
        row = table.setdefault(f"{method} {path}", {})
        row["none"] = anon.request(method, path, json={}).status_code
        if api:
            assert row["none"] == 401, (method, path)
        if method in ("GET", "HEAD") and path.endswith("/cancel"):
            continue
        r = viewer.request(method, path, json={})
        row["viewer"] = r.status_code
        if method == "GET" or (method, path) == ("POST", "/api/estop"):
            assert r.status_code not in (401, 403), (method, path, r.text)
        elif api:
            assert r.status_code == 403, (method, path)
            assert r.json()["detail"].startswith("role viewer:"), r.text
    op = shared.client(OP)
    for method, path in routes:
        if method != "GET":
            continue  # operator writes: below, one of each kind (they would drive the rig)
        table[f"{method} {path}"]["operator"] = op.get(path).status_code
        assert table[f"{method} {path}"]["operator"] not in (401, 403), path
    for method, path, body in [
        ("PATCH", "/api/controller", {"lam": 10}),
        ("POST", "/api/load", {"mass_kg": 1.0}),
        ("POST", "/api/estop", None),
        ("POST", "/api/reset", None),
    ]:
        r = op.request(method, path, json=body)
        table[f"{method} {path}"]["operator"] = r.status_code
        assert r.status_code == 200, (method, path, r.text)
    print(json.dumps(table, indent=0))


def test_the_websocket_for_each_role(shared: Serve) -> None:
    async def hello(token: str | None) -> Any:
        url = shared.base.replace("http", "ws") + "/ws" + (f"?token={token}" if token else "")
        try:
            async with websockets.connect(url) as ws:
                return json.loads(await asyncio.wait_for(ws.recv(), 20))["type"]
        except websockets.InvalidStatus as exc:
            return exc.response.status_code

    assert asyncio.run(hello(None)) == 401
    assert asyncio.run(hello(VIEW)) == "hello"
    assert asyncio.run(hello(OP)) == "hello"


def test_the_control_lock_on_a_shared_server(shared: Serve) -> None:
    """Ana drives; Ben's change is a 409 naming her until he takes over; E-STOP is never held
    back; the viewer sees who drives."""
    ana, ben = shared.client(OP, "ana"), shared.client(OP, "ben")
    assert ana.post("/api/control/take").status_code == 200
    assert ana.patch("/api/controller", json={"lam": 11}).status_code == 200
    r = ben.patch("/api/controller", json={"lam": 9})
    assert r.status_code == 409, r.text
    assert r.json()["holder"]["name"] == "Ana" and "POST /api/control/take" in r.json()["detail"]
    assert ben.get("/api/controller").json()["lam"] == 11  # nothing of Ben's was applied
    assert ben.post("/api/estop").status_code == 200  # the lock never holds back E-STOP
    taken = ben.post("/api/control/take").json()
    assert taken["previous"]["session"] == "ana" and taken["you_hold"]
    assert ana.post("/api/reset").status_code == 409
    assert ben.post("/api/reset").status_code == 200
    seen = shared.client(VIEW).get("/api/control").json()
    assert seen["holder"]["name"] == "Ben" and seen["you"]["role"] == "viewer"
    assert seen["enabled"] and seen["viewers"] and seen["viewer_estop"]
    assert ben.post("/api/control/release").status_code == 200
    assert ana.post("/api/control/release").status_code == 409


@pytest.mark.parametrize(
    ("args", "env"),
    [
        (("--token", OP), {"PAM_VIEWER_TOKEN": VIEW}),
        (("--viewer-token", VIEW), {"PAM_TOKEN": OP}),
    ],
    ids=["viewer-token-from-env", "token-from-env"],
)
def test_tokens_half_from_flags_half_from_the_environment(
    tmp_path: Path, args: tuple[str, ...], env: dict[str, str]
) -> None:
    # The loop process once read the tokens it was not given from the environment it inherits:
    # with only the viewer's there its settings were invalid and serve did not start.
    srv = Serve(tmp_path, *args, env=env)
    try:
        assert srv.client(VIEW).get("/api/status").status_code == 200
        assert srv.client(VIEW).post("/api/start").status_code == 403
        r = srv.client(OP).post("/api/start")
        assert r.status_code == 200 and r.json()["state"] == "running"
    finally:
        srv.stop()


def test_viewers_without_estop_are_refused_it_on_both_ports(tmp_path: Path) -> None:
    srv = Serve(tmp_path, "--token", OP, "--viewer-token", VIEW, "--no-viewer-estop")
    try:
        r = srv.client(VIEW).post("/api/estop")
        assert r.status_code == 403 and "switched off for viewers" in r.json()["detail"]
        port = srv.client(OP).get("/api/loop").json().get("estop_port", {}).get("port")
        if port:
            r2 = httpx.post(
                f"http://127.0.0.1:{port}/api/estop",
                headers={"Authorization": f"Bearer {VIEW}"},
                timeout=10,
            )
            assert r2.status_code == 403
            r3 = httpx.post(
                f"http://127.0.0.1:{port}/api/estop",
                headers={"Authorization": f"Bearer {OP}"},
                timeout=10,
            )
            assert r3.status_code == 200
    finally:
        srv.stop()


def _self_signed(tmp: Path) -> tuple[Path, Path]:
    cert, key = tmp / "rig.crt", tmp / "rig.key"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256",
         "-nodes", "-days", "2", "-subj", "/CN=127.0.0.1", "-addext",
         "subjectAltName=IP:127.0.0.1", "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True,
    )  # fmt: skip
    return cert, key


@pytest.mark.skipif(not Path("/usr/bin/openssl").exists(), reason="needs the openssl command")
def test_tls_serves_https_with_the_fingerprint_it_prints(tmp_path: Path) -> None:
    cert, key = _self_signed(tmp_path)
    srv = Serve(
        tmp_path, "--token", OP, "--tls-cert", str(cert), "--tls-key", str(key),
        scheme="https", verify=ssl.create_default_context(cafile=str(cert)),
    )  # fmt: skip
    try:
        c = srv.client(OP)
        body = c.get("/api/control").json()
        assert body["tls"]["enabled"] and body["warning"] is None
        out = subprocess.run(
            ["openssl", "x509", "-in", str(cert), "-noout", "-fingerprint", "-sha256"],
            check=True, capture_output=True, text=True,
        ).stdout  # fmt: skip
        want = out.strip().split("=", 1)[1]
        assert body["tls"]["fingerprint_sha256"] == want
        assert wait_until(lambda: want in srv.log.read_text(), 10)
        assert "https://" in srv.log.read_text()
        with pytest.raises(httpx.HTTPError):  # plain HTTP to a TLS port gets nowhere
            httpx.get(f"http://127.0.0.1:{srv.port}/api/status", timeout=5)
        # The e-stop port speaks TLS with the same certificate; no UDP e-stop (clear token).
        port = c.get("/api/loop").json()["estop_port"]
        assert port["tls"] and port["udp"] is None
        ctx = ssl.create_default_context(cafile=str(cert))
        url = f"https://127.0.0.1:{port['port']}/api/estop"
        r = httpx.post(url, headers={"Authorization": f"Bearer {OP}"}, verify=ctx, timeout=10)
        assert r.status_code == 200, r.text
        assert c.get("/api/status").json()["state"] == "safe"
        with pytest.raises(httpx.HTTPError):
            httpx.post(url.replace("https", "http"), timeout=5)
        # A client that never finishes its handshake does not keep the next e-stop out.
        import socket

        stalled = [socket.create_connection(("127.0.0.1", port["port"])) for _ in range(20)]
        try:
            r = httpx.post(url, headers={"Authorization": f"Bearer {OP}"}, verify=ctx, timeout=10)
            assert r.status_code == 200
        finally:
            for s in stalled:
                s.close()
    finally:
        srv.stop()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--tls-cert", "/nonexistent.pem", "--tls-key", "/nonexistent.key"], "--tls-cert"),
        (["--tls-key", "/nonexistent.key"], "tls_cert and tls_key go together"),
        (["--viewer-token", VIEW], "needs an operator token"),
    ],
)
def test_serve_refuses_access_options_that_cannot_work_in_one_line(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str], monkeypatch: Any
) -> None:
    from pam_control.cli import main

    for name in [k for k in os.environ if k.startswith("PAM_")]:
        monkeypatch.delenv(name)
    assert main(["serve", "--port", str(free_port()), *args]) == 2  # before anything starts
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_every_change_is_an_event_of_the_run_saying_who(shared: Serve) -> None:
    """Who, when, what, applied at k: the controller, load and control events of a recorded run
    carry the session that made them."""
    ana, ben = shared.client(OP, "ana2"), shared.client(OP, "ben2")
    ana.post("/api/control/take").raise_for_status()
    ana.post("/api/reset").raise_for_status()
    ana.post("/api/start").raise_for_status()
    k_patch = ana.patch("/api/controller", json={"lam": 9}).json()["k"]
    ben.post("/api/control/take").raise_for_status()
    k_load = ben.post("/api/load", json={"mass_kg": 1.5}).json()["k"]
    ben.post("/api/stop").raise_for_status()
    ben.post("/api/load", json={"mass_kg": 0.0}).raise_for_status()
    ben.post("/api/control/release").raise_for_status()
    c = shared.client(VIEW)
    rid = c.get("/api/runs?limit=1").json()["runs"][0]["id"]
    assert wait_until(lambda: c.get(f"/api/runs/{rid}").json()["ended"] == "stopped", 30)
    events = c.get(f"/api/runs/{rid}").json()["events"]
    by_kind = {(e["kind"], e.get("k")): e for e in events}
    patch = by_kind[("controller", k_patch)]
    assert patch["by"] == {"role": "operator", "session": "ana2", "name": "Ana2"}
    assert by_kind[("load", k_load)]["by"]["session"] == "ben2"
    control = [e for e in events if e["kind"] == "control"]
    assert [e["action"] for e in control] == ["taken over"]
    assert control[0]["previous"]["session"] == "ana2" and control[0]["by"]["session"] == "ben2"
    assert all(isinstance(e["wall_time"], float) for e in (patch, control[0]))
