"""End to end: a real ``pam-control serve`` (uvicorn) on 127.0.0.1 and real WebSocket clients.

Every tick arrives in order; a gain PATCH, a reference PUT and a load POST each come back as an
event and change the stream at exactly their k; the load step moves theta under SMC and p_hat
toward the new disturbance under ASMC; bad input never disturbs the stream; token and Origin
are enforced on the real transport. The ARX plant is deterministic in k, so what the stream holds
does not depend on wall-clock timing; only the k at which a change lands does, and every check
is made relative to the k the server replied.
"""

from __future__ import annotations

import itertools
import json
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from pam_control.loop import TRACE_COLUMNS
from pam_control.model import PAPER_MODEL
from pam_control.plants.arx import LOAD_V_PER_KG

if TYPE_CHECKING:
    from conftest import LiveServer

from test_server_api import BAD, law_u_raw

B1, B2 = PAPER_MODEL.b


class Stream:
    """Reads a /ws connection on a thread: samples by k (in arrival order), events, gaps."""

    def __init__(self, ws: ClientConnection) -> None:
        self.ws = ws
        self.hello: dict[str, Any] = json.loads(ws.recv(timeout=10))
        self.cols: dict[str, list[Any]] = {c: [] for c in TRACE_COLUMNS}
        self.events: list[dict[str, Any]] = []
        self.gaps: list[dict[str, Any]] = []
        self.other: list[dict[str, Any]] = []
        self.frames = 0
        self.first_frame_at = 0.0
        self.last_frame_at = 0.0
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            for raw in self.ws:
                m = json.loads(raw)
                with self.lock:
                    if m["type"] == "samples":
                        now = time.monotonic()
                        self.first_frame_at = self.first_frame_at or now
                        self.last_frame_at = now
                        self.frames += 1
                        for c in TRACE_COLUMNS:
                            self.cols[c].extend(m[c])
                    elif m["type"] == "event":
                        self.events.append(m)
                    elif m["type"] == "gap":
                        self.gaps.append(m)
                    else:
                        self.other.append(m)
        except Exception:  # the connection closed
            return

    def wait_k(self, k: int, timeout_s: float = 15.0) -> None:
        """Wait until tick k has arrived (polling a thread's progress, not a timed check)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if self.cols["k"] and self.cols["k"][-1] >= k:
                    return
            time.sleep(0.02)
        raise AssertionError(f"tick {k} did not arrive within {timeout_s} s")

    def index(self, k: int) -> int:
        return self.cols["k"].index(k)

    def col(self, name: str, k0: int, k1: int) -> list[Any]:
        """Column ``name`` for ticks k0..k1-1."""
        i0 = self.index(k0)
        return self.cols[name][i0 : i0 + (k1 - k0)]

    def close(self) -> None:
        self.ws.close()
        self.thread.join(5)


@pytest.fixture
def stream(live_server: LiveServer) -> Iterator[Stream]:
    ws = connect(live_server.ws_url, open_timeout=10)
    s = Stream(ws)
    yield s
    s.close()


@pytest.fixture
def api(live_server: LiveServer) -> Iterator[httpx.Client]:
    with live_server.client() as c:
        yield c


def ok(r: httpx.Response) -> dict[str, Any]:
    assert r.status_code == 200, (r.status_code, r.text)
    body: dict[str, Any] = r.json()
    return body


def setup_loop(api: httpx.Client, controller: dict[str, Any], ref_amp: float = 0.0) -> int:
    """Reset, set the controller and a constant reference, start; returns the start k."""
    ok(api.post("/api/reset"))
    ok(api.post("/api/load", json={"mass_kg": 0.0}))
    ok(api.put("/api/controller", json=controller))
    ok(api.put("/api/reference", json={"kind": "constant", "amplitude_deg": ref_amp}))
    return int(ok(api.post("/api/start"))["k"])


SMC = {"type": "smc", "k_sw": 0.75, "alpha": 0.1, "phi": 0.04, "mode": "safe"}
ASMC = {
    "type": "asmc",
    "k_sw": 0.5,
    "alpha": 0.1,
    "phi": 0.04,
    "mode": "safe",
    "boundary_layer": 0.5,
}


def stalled_client(port: int) -> socket.socket:
    """A WebSocket handshake, then never read again (its socket stalls)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connect: a small window
    s.connect(("127.0.0.1", port))
    s.sendall(
        b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    assert s.recv(12).startswith(b"HTTP/1.1 101")
    return s


def test_every_tick_arrives_in_order_at_200_per_second(
    live_server: LiveServer, stream: Stream, api: httpx.Client
) -> None:
    assert stream.hello["type"] == "hello" and stream.hello["status"]["plant"] == "arx"
    stalled = stalled_client(live_server.port)  # must not disturb anyone
    try:
        k0 = setup_loop(api, ASMC, ref_amp=5.0)
        stream.wait_k(k0 + 600)  # 3 s of ticks
        assert ok(api.get("/api/status"))["clients"] >= 2
    finally:
        stalled.close()
    ks = stream.cols["k"]
    assert ks == list(range(ks[0], ks[-1] + 1))  # contiguous: every tick, in order
    # t is run time: s since the run's start (k0); before it, since the reset's tick
    run = [(k, t) for k, t in zip(ks, stream.cols["t"], strict=True) if k >= k0]
    assert run[0][0] == k0 and run[0][1] == 0.0
    assert all(t == pytest.approx((k - k0) * 0.005) for k, t in run)
    assert stream.gaps == []
    st = ok(api.get("/api/status"))
    assert st["running"]
    rate = (len(ks) - 1) / (stream.last_frame_at - stream.first_frame_at)
    frame_hz = stream.frames / (stream.last_frame_at - stream.first_frame_at)
    print(
        f"\nreceived {len(ks)} ticks at {rate:.1f}/s in {stream.frames} frames ({frame_hz:.1f}/s)"
    )
    print(f"server loop: {st['loop']}")
    # loose sanity only (a loaded 2-core machine); the precise figures are in benchmarks/
    assert 50.0 < rate < 300.0 and 10.0 < frame_hz < 60.0


def test_gain_patch_is_an_event_and_changes_the_law_at_k(stream: Stream, api: httpx.Client) -> None:
    setup_loop(api, ASMC, ref_amp=5.0)
    ok(api.put("/api/reference", json={"kind": "pure_sine", "amplitude_deg": 10, "freq_hz": 0.5}))
    k_before = int(ok(api.get("/api/status"))["k"])
    stream.wait_k(k_before + 40)
    body = ok(api.patch("/api/controller", json={"k_sw": 0.9, "boundary_layer": 2.0}))
    k = int(body["k"])
    stream.wait_k(k + 5)
    ev = [e for e in stream.events if e["kind"] == "controller" and e["k"] == k]
    assert ev and ev[0]["controller"]["k_sw"] == 0.9
    i = stream.index(k)
    c = stream.cols

    def u_raw(j: int, k_sw: float, bl: float) -> float:
        return law_u_raw(
            c["ref"][j + 1], c["theta"][j], c["theta"][j - 1], c["u"][j - 1],
            c["p_hat"][j], c["e"][j], c["s"][j], k_sw, 0.1, bl,
        )  # fmt: skip

    assert c["u_raw"][i - 1] == pytest.approx(u_raw(i - 1, 0.5, 0.5), rel=1e-9, abs=1e-9)
    assert c["u_raw"][i] == pytest.approx(u_raw(i, 0.9, 2.0), rel=1e-9, abs=1e-9)


def test_reference_put_is_an_event_and_changes_ref_at_k(stream: Stream, api: httpx.Client) -> None:
    k0 = setup_loop(api, SMC, ref_amp=0.0)
    stream.wait_k(k0 + 20)
    k = int(ok(api.put("/api/reference", json={"kind": "constant", "amplitude_deg": 5.0}))["k"])
    stream.wait_k(k + 120)
    assert [e for e in stream.events if e["kind"] == "reference" and e["k"] == k]
    assert stream.col("ref", k - 10, k) == [0.0] * 10
    # blended in over reference_blend_s (0.5 s = 100 ticks), never a step
    blend = stream.col("ref", k, k + 101)
    assert blend[0] == 0.0 and blend[-1] == pytest.approx(5.0)
    assert all(0.0 <= b - a <= 1.875 * 5.0 / 100 + 1e-9 for a, b in itertools.pairwise(blend))
    assert stream.col("ref", k + 101, k + 120) == [5.0] * 19


def test_load_step_moves_theta_under_smc(stream: Stream, api: httpx.Client) -> None:
    k0 = setup_loop(api, SMC)
    stream.wait_k(k0 + 200)
    k = int(ok(api.post("/api/load", json={"mass_kg": 10.0}))["k"])
    stream.wait_k(k + 300)
    ev = [e for e in stream.events if e["kind"] == "load" and e["k"] == k]
    assert ev and ev[0]["mass_kg"] == 10.0 and ev[0]["previous_kg"] == 0.0
    assert stream.col("load_kg", k - 5, k + 5) == [0.0] * 5 + [10.0] * 5
    before = statistics.fmean(stream.col("theta", k - 100, k))
    after = statistics.fmean(stream.col("theta", k + 50, k + 300))
    print(f"\nSMC: mean theta {before:.3f} deg before the 10 kg step, {after:.3f} deg after")
    assert abs(before) < 0.05 and after < before - 0.2  # SMC has no estimate: the load sags it


def test_load_step_drives_p_hat_to_the_new_disturbance_under_asmc(
    stream: Stream, api: httpx.Client
) -> None:
    k0 = setup_loop(api, ASMC)
    stream.wait_k(k0 + 100)
    k = int(ok(api.post("/api/load", json={"mass_kg": 10.0}))["k"])
    stream.wait_k(k + 300)
    p_true = (B1 + B2) * (-LOAD_V_PER_KG * 10.0)  # eq. (3): a constant load's p, deg per tick
    assert stream.col("p_true", k + 2, k + 3)[0] == pytest.approx(p_true)
    p_before = statistics.fmean(stream.col("p_hat", k - 50, k))
    p_after = statistics.fmean(stream.col("p_hat", k + 250, k + 300))
    print(f"\nASMC: p_hat {p_before:.5f} before, {p_after:.5f} after; true p {p_true:.5f} deg")
    assert abs(p_before) < 0.1 * abs(p_true)
    assert p_after == pytest.approx(p_true, rel=0.1)


def test_bad_input_never_disturbs_the_stream(
    live_server: LiveServer, stream: Stream, api: httpx.Client
) -> None:
    k0 = setup_loop(api, ASMC, ref_amp=5.0)
    stream.wait_k(k0 + 10)
    before = {p: ok(api.get(p)) for p in ("/api/controller", "/api/reference", "/api/load")}
    statuses = []
    for method, path, body, field in BAD:
        if isinstance(body, bytes):
            r = api.request(
                method, path, content=body, headers={"content-type": "application/json"}
            )
        elif body is None:
            r = api.request(method, path)
        else:
            r = api.request(method, path, json=body)
        statuses.append(r.status_code)
        assert 400 <= r.status_code < 500 and field in r.json()["message"], (path, body, r.text)
    assert {p: ok(api.get(p)) for p in before} == before
    k_end = int(ok(api.get("/api/status"))["k"])
    stream.wait_k(k_end + 20)
    ks = stream.cols["k"]
    assert ks == list(range(ks[0], ks[-1] + 1)) and stream.gaps == []
    st = ok(api.get("/api/status"))
    assert st["state"] == "running" and st["loop"]["tick_errors"] == 0
    print(f"\n{len(BAD)} bad requests: statuses {sorted(set(statuses))}; stream contiguous")


def test_samples_endpoint_matches_the_stream(stream: Stream, api: httpx.Client) -> None:
    k0 = setup_loop(api, ASMC, ref_amp=5.0)
    stream.wait_k(k0 + 100)
    d = ok(api.get("/api/samples", params={"last": 50}))
    assert d["n"] == 50 and d["k"] == list(range(d["k"][0], d["k"][0] + 50))
    k_last = d["k"][-1]
    stream.wait_k(k_last)
    for c in ("theta", "u", "p_hat", "ref"):
        assert d[c] == stream.col(c, d["k"][0], k_last + 1)


# -- security on the real transport ---------------------------------------------------------------


@pytest.fixture
def token_server(live_server_factory: Callable[..., LiveServer]) -> LiveServer:
    return live_server_factory("--plant", "arx", "--token", "tok-123456")


def test_token_is_required_on_rest_and_ws(token_server: LiveServer) -> None:
    base = token_server.base_url
    assert httpx.get(base + "/healthz").status_code == 200
    for path in ("/api/status", "/api/controller", "/metrics"):
        assert httpx.get(base + path).status_code == 401
    assert httpx.post(base + "/api/start").status_code == 401
    auth = {"Authorization": "Bearer tok-123456"}
    assert httpx.get(base + "/api/status", headers=auth).status_code == 200
    assert httpx.get(base + "/api/status?token=tok-123456").status_code == 200
    with pytest.raises(InvalidStatus) as exc:
        connect(token_server.ws_url, open_timeout=10)
    assert exc.value.response.status_code == 401
    with pytest.raises(InvalidStatus) as exc:
        connect(token_server.ws_url + "?token=wrong-token", open_timeout=10)
    assert exc.value.response.status_code == 401
    with connect(token_server.ws_url + "?token=tok-123456", open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "hello"
    with connect(token_server.ws_url, additional_headers=auth, open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "hello"


def test_foreign_origin_is_refused_own_origin_accepted(live_server: LiveServer) -> None:
    url = live_server.ws_url
    with pytest.raises(InvalidStatus) as exc:
        connect(url, origin="http://evil.example", open_timeout=10)  # type: ignore[arg-type]
    assert exc.value.response.status_code == 403
    own = f"http://127.0.0.1:{live_server.port}"
    with connect(url, origin=own, open_timeout=10) as ws:  # type: ignore[arg-type]
        assert json.loads(ws.recv(timeout=10))["type"] == "hello"
    r = httpx.post(live_server.base_url + "/api/estop", headers={"Origin": "http://evil.example"})
    assert r.status_code == 403
    assert httpx.get(live_server.base_url + "/api/status").json()["state"] != "safe"


def test_non_loopback_bind_without_token_is_refused() -> None:
    exe = Path(sys.executable).parent / "pam-control"  # the installed entry point
    cmd = [str(exe), "serve", "--host", "0.0.0.0", "--port", "9"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "not a loopback address" in lines[0] and "token" in lines[0]


def test_sigterm_stops_cleanly_and_restart_works(
    live_server_factory: Callable[..., LiveServer],
) -> None:
    srv = live_server_factory("--plant", "arx", "--autostart")
    assert httpx.get(srv.base_url + "/api/status").json()["running"] is True
    with connect(srv.ws_url, open_timeout=10) as ws:
        ws.recv(timeout=10)
        # uvicorn shuts down gracefully, then re-raises the signal: exit status -SIGTERM
        assert srv.stop() in (0, -15)
    log = srv.log()
    assert "Application shutdown complete" in log and "Traceback" not in log
    srv.start()
    st = httpx.get(srv.base_url + "/api/status").json()
    assert st["running"] is True and st["plant"] == "arx"
