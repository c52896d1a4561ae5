"""The live server in process, ticking only on ``step(n)``: deterministic to the tick.

Covers the REST contract, changes at tick boundaries (checked against the law computed from the
equations), safety (e-stop, trips, plant faults), the open-loop drive, listeners, the bad-input
table, the in-process WebSocket, the settings and the CLI's refusals.
"""

from __future__ import annotations

import asyncio
import json
import math
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from starlette.websockets import WebSocketDisconnect

from pam_control.loop import TRACE_COLUMNS, Sample
from pam_control.model import PAPER_MODEL
from pam_control.plants.arx import LOAD_V_PER_KG, ArxPlant
from pam_control.references import Reference
from server.port.commands import SetOpenLoop
from server.settings import Settings

if TYPE_CHECKING:
    from conftest import AppClient

A1, A2 = PAPER_MODEL.a
B1, B2 = PAPER_MODEL.b

#: This file checks the loop against the paper's law written out independently (eq. 11), so its
#: servers run that law -- the server's initial controller before presets (Table II ASMC, safe
#: mode, 0.5 deg boundary layer) -- and start without the reference's start ramp. The default
#: (the ``hardware`` preset, a 1 s start ramp) is tested in test_controller_api.py.
PAPER_LAW = {"controller": "asmc", "start_ramp_s": 0.0}


@pytest.fixture
def app_client(app_client_factory: Any) -> AppClient:
    """The app in process, ``--plant arx``, manual ticking, the paper's law in safe mode."""
    ac: AppClient = app_client_factory(**PAPER_LAW)
    return ac


def samples(ac: AppClient, last: int) -> dict[str, Any]:
    r = ac.client.get("/api/samples", params={"last": last})
    assert r.status_code == 200, r.text
    return r.json()


def law_u_raw(
    r_next: float,
    y: float,
    y_prev: float,
    u_prev: float,
    p_hat: float,
    e: float,
    s: float,
    k_sw: float,
    alpha: float,
    bl: float | None,
) -> float:
    """Eq. (11) from docs/design.md section 3, written out independently of the controller code."""
    if bl:
        sw = max(-1.0, min(1.0, s / bl))
    else:
        sw = (s > 0) - (s < 0)
    return (r_next + A1 * y + A2 * y_prev - B2 * u_prev - p_hat + alpha * e - s + k_sw * sw) / B1


# -- status and run control ------------------------------------------------------------------------


def test_status_names_the_plant_and_counts_ticks(app_client: AppClient) -> None:
    st = app_client.client.get("/api/status").json()
    assert st["plant"] == "arx" and st["simulated"] is True
    assert st["state"] == "stopped" and st["running"] is False and st["safe_state"] is False
    assert st["controller"]["type"] == "asmc" and st["controller"]["mode"] == "safe"
    assert st["loop"]["period_ms"] == 5.0
    k0 = st["k"]
    app_client.step(7)
    st = app_client.client.get("/api/status").json()
    assert st["k"] == k0 + 7
    assert st["t"] == pytest.approx((k0 + 7) * 0.005)
    assert st["loop"]["ticks"] == k0 + 7
    for key in ("lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "overruns"):
        assert key in st["loop"]
    assert app_client.client.get("/healthz").json() == {"ok": True}


def test_start_stop_reset_and_run_events(app_client: AppClient) -> None:
    ac = app_client
    seen: list[dict[str, Any]] = []
    ticks: list[int] = []

    class Rec:
        def on_samples(self, batch: list[Sample]) -> None:
            ticks.extend(s.k for s in batch)

        def on_event(self, ev: dict[str, Any]) -> None:
            seen.append(ev)

    ac.service.add_listener(Rec())
    ac.step(3)
    r = ac.client.post("/api/start").json()
    assert r == {"k": 3, "state": "running", "changed": True, "run_id": 1}
    ac.step(10)
    assert ac.client.post("/api/start").json()["changed"] is False
    r = ac.client.post("/api/stop").json()
    assert r["k"] == 13 and r["state"] == "stopped" and r["run_id"] is None
    ac.step(2)
    r = ac.client.post("/api/reset").json()
    assert r["state"] == "stopped"
    ac.step(1)
    runs = [e for e in seen if e["kind"] == "run"]
    assert [(e["action"], e["k"]) for e in runs] == [("start", 3), ("stop", 13), ("reset", 15)]
    assert runs[0]["starts_run"] and runs[1]["ends_run"] and runs[1]["ticks"] == 10
    assert runs[0]["controller"]["type"] == "asmc" and runs[0]["plant"] == "arx"
    assert ticks == list(range(16))  # every tick, in order, to the listener


def test_estop_holds_the_last_command_and_only_start_resumes(app_client: AppClient) -> None:
    ac = app_client
    ac.client.post("/api/start")
    ac.step(50)
    u_last = float(np.mean(samples(ac, 20)["u"]))  # the hold window: the last 0.1 s
    r = ac.client.post("/api/estop").json()
    k_e = r["k"]
    assert r["state"] == "safe"
    ac.step(20)
    st = ac.client.get("/api/status").json()
    assert st["safe_state"] and st["alarms"][0]["source"] == "estop"
    d = samples(ac, 20)
    assert d["k"][0] == k_e
    # the default e-stop safe state is "hold": the valves keep the command last applied (its
    # mean over the hold window)
    assert u_last != 0.0 and all(u == pytest.approx(u_last, abs=1e-12) for u in d["u"])
    assert all(
        u1 == pytest.approx(2.0 + u_last) and u2 == pytest.approx(2.0 - u_last)
        for u1, u2 in zip(d["u1"], d["u2"], strict=True)
    )
    assert all(s is None for s in d["s"])  # no law in the safe state: NaN -> null
    kinds = [(e["kind"], e.get("action")) for e in d["events"]]
    assert ("run", "estop") in kinds and ("alarm", "raise") in kinds
    # stop does not leave the safe state; start does, and clears the alarm
    assert ac.client.post("/api/stop").json()["state"] == "safe"
    assert ac.client.post("/api/start").json()["state"] == "running"
    assert ac.client.get("/api/status").json()["alarms"] == []


class FaultyArx(ArxPlant):
    """The ARX plant with a settable ``fault`` and ``link_stats`` (like the UDP plant)."""

    fault: str | None = None  # a plain attribute over PlantBase's read-only default

    def __init__(self) -> None:
        super().__init__()
        self.nan_from: int | None = None
        self.reads = 0

    def read(self) -> float:
        self.reads += 1
        if self.nan_from is not None and self.reads > self.nan_from:
            return math.nan
        return super().read()

    def link_stats(self) -> dict[str, float]:
        return {"sent": 12, "lost": 1, "rtt_p99_ms": 0.25}


def test_plant_fault_trips_start_is_refused_until_it_clears(app_client_factory: Any) -> None:
    plant = FaultyArx()
    ac = app_client_factory(plant=plant, **PAPER_LAW)
    ac.client.post("/api/start")
    ac.step(10)
    u_last = float(np.mean(samples(ac, 10)["u"] + [0.0] * 10))  # ten ticks run, ten at rest
    plant.fault = "no fresh measurement for 4 ticks"
    ac.step(5)
    st = ac.client.get("/api/status").json()
    assert st["state"] == "safe" and st["plant_fault"] == plant.fault
    assert len(st["alarms"]) == 1
    assert st["alarms"][0]["reason"] == plant.fault and st["alarms"][0]["k"] == 10
    assert st["link"] == {"sent": 12, "lost": 1, "rtt_p99_ms": 0.25}
    d = samples(ac, 5)
    assert u_last != 0.0 and d["u"] == pytest.approx([u_last] * 5, abs=1e-12)  # a fault holds
    trip = [e for e in d["events"] if e["kind"] == "run"]
    assert trip == [] or trip[0]["action"] == "trip"
    r = ac.client.post("/api/start")
    assert r.status_code == 409 and "fault" in r.json()["message"]
    plant.fault = None
    assert ac.client.post("/api/start").json()["state"] == "running"
    metrics = ac.client.get("/metrics").text
    assert "pam_link_rtt_p99_ms 0.25" in metrics and "pam_link_lost 1" in metrics


def test_non_finite_measurement_trips_to_hold(app_client_factory: Any) -> None:
    plant = FaultyArx()
    ac = app_client_factory(plant=plant, **PAPER_LAW)
    events: list[dict[str, Any]] = []

    class Rec:
        def on_samples(self, batch: list[Sample]) -> None:
            pass

        def on_event(self, ev: dict[str, Any]) -> None:
            events.append(ev)

    ac.service.add_listener(Rec())
    ac.client.post("/api/start")
    plant.nan_from = 25
    ac.step(25)
    u_last = float(np.mean(samples(ac, 20)["u"]))
    ac.step(5)
    st = ac.client.get("/api/status").json()
    assert st["state"] == "safe"
    ends = [e for e in events if e["kind"] == "run" and e.get("ends_run")]
    assert len(ends) == 1 and ends[0]["action"] == "trip" and ends[0]["k"] == 25
    assert "non-finite" in ends[0]["reason"]
    d = samples(ac, 5)
    assert d["theta"] == [None] * 5 and u_last != 0.0
    assert d["u"] == pytest.approx([u_last] * 5, abs=1e-12)


def test_theta_beyond_the_limit_trips(app_client_factory: Any) -> None:
    ac = app_client_factory(theta_limit_deg=5.0, **PAPER_LAW)
    ac.client.put("/api/reference", json={"kind": "constant", "amplitude_deg": 0.0})
    ac.client.patch("/api/controller", json={"type": "smc", "k_sw": 0.75})
    ac.client.post("/api/start")
    ac.client.post("/api/load", json={"mass_kg": 20.0})
    ac.client.post("/api/stop")  # open loop under 20 kg: the joint sags past 5 deg
    ac.step(400)
    assert ac.client.get("/api/status").json()["state"] == "stopped"  # no trip while holding
    ac.client.post("/api/start")
    ac.step(1)
    st = ac.client.get("/api/status").json()
    assert st["state"] == "safe" and "beyond the limit 5 deg" in st["alarms"][-1]["reason"]


# -- changes apply at a tick boundary --------------------------------------------------------------


def test_gain_patch_applies_exactly_at_the_replied_k(app_client: AppClient) -> None:
    ac = app_client
    ac.client.put("/api/reference", json={"kind": "pure_sine", "amplitude_deg": 10, "freq_hz": 0.5})
    ac.client.post("/api/start")
    ac.step(200)
    r = ac.client.patch("/api/controller", json={"k_sw": 0.9, "boundary_layer": 2.0})
    assert r.status_code == 200, r.text
    body = r.json()
    k = body["k"]
    assert body["k_sw"] == 0.9 and body["boundary_layer"] == 2.0 and body["alpha"] == 0.1
    ac.step(3)
    d = samples(ac, 6)
    i = d["k"].index(k)
    ev = [e for e in d["events"] if e["kind"] == "controller"]
    assert ev and ev[0]["k"] == k and set(ev[0]["changed"]) == {"k_sw", "boundary_layer"}

    def u_raw_at(j: int, k_sw: float, bl: float) -> float:
        return law_u_raw(
            d["ref"][j + 1], d["theta"][j], d["theta"][j - 1], d["u"][j - 1],
            d["p_hat"][j], d["e"][j], d["s"][j], k_sw, 0.1, bl,
        )  # fmt: skip

    # tick k-1 ran with the old gains, tick k with the new ones
    assert d["u_raw"][i - 1] == pytest.approx(u_raw_at(i - 1, 0.5, 0.5), rel=1e-9, abs=1e-9)
    assert d["u_raw"][i] == pytest.approx(u_raw_at(i, 0.9, 2.0), rel=1e-9, abs=1e-9)
    assert d["u_raw"][i] != pytest.approx(u_raw_at(i, 0.5, 0.5), rel=1e-6)
    assert ac.client.get("/api/controller").json()["k_sw"] == 0.9


def test_reference_put_follows_the_run_clock_from_k(app_client: AppClient) -> None:
    """While stopped a new reference is the one in force from k at once, on the run clock (the
    trace's t), so the next start ramps into it at its phase there; runs: tests/test_run_time.py."""
    ac = app_client
    ac.step(5)
    r = ac.client.put(
        "/api/reference",
        json={"kind": "pure-sine", "amplitude_deg": 15, "freq_hz": 1.0, "offset_deg": 3},
    )
    assert r.status_code == 200, r.text
    k = r.json()["k"]
    assert r.json()["kind"] == "pure_sine"
    ac.step(10)
    d = samples(ac, 10)
    ref = Reference("pure_sine", amplitude_deg=15, freq_hz=1.0, offset_deg=3)
    assert d["k"][0] >= k
    for tt, rv in zip(d["t"], d["ref"], strict=True):
        assert rv == pytest.approx(ref.value(tt), abs=1e-12)
    assert ac.client.get("/api/reference").json()["amplitude_deg"] == 15


def test_load_post_steps_the_plant_at_k(app_client: AppClient) -> None:
    ac = app_client
    ac.step(4)
    r = ac.client.post("/api/load", json={"mass_kg": 5.0}).json()
    assert r["mass_kg"] == 5.0
    ac.step(4)
    d = samples(ac, 8)
    assert d["load_kg"] == [0.0] * 4 + [5.0] * 4 and d["k"][4] == r["k"]
    # p_true follows eq. (3) with the load's input offset: p = b1 d_k + b2 d_{k-1}
    d_l = -LOAD_V_PER_KG * 5.0
    assert d["p_true"][5] == pytest.approx(B1 * d_l + B2 * 0.0)
    assert d["p_true"][6] == pytest.approx((B1 + B2) * d_l)
    assert ac.client.get("/api/load").json()["mass_kg"] == 5.0
    assert ac.client.get("/api/status").json()["load_kg"] == 5.0


def test_put_controller_replaces_the_whole_configuration(app_client: AppClient) -> None:
    ac = app_client
    body = {"type": "smc", "k_sw": 0.75, "alpha": 0.2, "phi": 0.04, "mode": "paper"}
    r = ac.client.put("/api/controller", json=body)
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["type"] == "smc" and got["mode"] == "paper" and got["boundary_layer"] is None
    assert ac.service.status().controller.alpha == 0.2


def test_open_loop_sequence_drives_u_then_holds(app_client: AppClient) -> None:
    ac = app_client
    portal = ac.client.portal
    assert portal is not None
    seq = [0.5] * 10 + [-0.25] * 10
    applied = portal.call(ac.service.send, SetOpenLoop(tuple(seq)))
    handle = applied.value
    assert applied.k == 0 and handle.n == 20
    assert ac.client.get("/api/status").json()["open_loop"] is True
    ac.step(25)

    async def done() -> int:
        return await asyncio.wait_for(asyncio.shield(handle.done), 5.0)

    assert portal.call(done) == 20
    d = samples(ac, 25)
    assert d["u"] == seq + [0.0] * 5
    assert d["s"][:20] == [None] * 20
    kinds = [(e["kind"], e.get("action"), e["k"]) for e in d["events"]]
    assert ("run", "start", 0) in kinds and ("open_loop", "end", 20) in kinds
    assert ("run", "stop", 20) in kinds
    assert ac.client.get("/api/status").json()["state"] == "stopped"
    with pytest.raises(ValueError, match=r"u_sequence\[1\]"):
        portal.call(ac.service.send, SetOpenLoop((0.0, 9.0)))


def test_apply_runs_a_function_at_the_boundary_and_emits(app_client: AppClient) -> None:
    ac = app_client
    portal = ac.client.portal
    assert portal is not None
    ac.step(3)
    applied = portal.call(ac.service.apply, lambda s: s.emit("note", text="hello") and s.k)
    assert applied.k == 3 and applied.value == 3
    ac.step(1)
    ev = samples(ac, 1)["events"]
    assert ev[-1]["kind"] == "note" and ev[-1]["k"] == 3


# -- bad input -------------------------------------------------------------------------------------

J = {"content-type": "application/json"}
BAD: list[tuple[str, str, Any, str]] = [
    # (method, path, body (raw bytes or JSON-able), field the message must name)
    ("PATCH", "/api/controller", {"k_sw": -1}, "k_sw"),
    ("PATCH", "/api/controller", {"k_sw": 0}, "k_sw"),
    ("PATCH", "/api/controller", {"k_sw": 1e6}, "k_sw"),
    ("PATCH", "/api/controller", {"alpha": 1.0}, "alpha"),
    ("PATCH", "/api/controller", {"alpha": 0}, "alpha"),
    ("PATCH", "/api/controller", {"phi": -0.1}, "phi"),
    ("PATCH", "/api/controller", {"phi": "0.1"}, "phi"),
    ("PATCH", "/api/controller", {"k_sw": True}, "k_sw"),
    ("PATCH", "/api/controller", {"k_sw": None}, "k_sw"),
    ("PATCH", "/api/controller", {"type": "pid"}, "type"),
    ("PATCH", "/api/controller", {"mode": "fast"}, "mode"),
    ("PATCH", "/api/controller", {"u_max": 3.0}, "u_max"),
    ("PATCH", "/api/controller", {"gain": 1}, "gain"),
    ("PATCH", "/api/controller", {}, "body"),
    ("PATCH", "/api/controller", [1, 2], "body"),
    ("PATCH", "/api/controller", b'{"k_sw": NaN}', "k_sw"),
    ("PATCH", "/api/controller", b'{"k_sw": Infinity}', "k_sw"),
    ("PATCH", "/api/controller", b'{"alpha": -Infinity}', "alpha"),
    ("PATCH", "/api/controller", b'{"k_sw": 1e999}', "k_sw"),
    ("PATCH", "/api/controller", b'{"k_sw": ', "body"),
    ("PATCH", "/api/controller", b"not json", "body"),
    ("PUT", "/api/controller", {"type": "asmc", "k_sw": 0.5}, "alpha"),
    ("PUT", "/api/reference", {"kind": "sawtooth", "amplitude_deg": 10}, "kind"),
    ("PUT", "/api/reference", {"kind": "pure_sine", "amplitude_deg": 61}, "amplitude_deg"),
    ("PUT", "/api/reference", {"kind": "mixed_sine", "amplitude_deg": 40}, "amplitude_deg"),
    ("PUT", "/api/reference", {"kind": "pure_sine", "amplitude_deg": -1}, "amplitude_deg"),
    ("PUT", "/api/reference", {"kind": "pure_sine", "amplitude_deg": 10, "freq_hz": 0}, "freq_hz"),
    ("PUT", "/api/reference", {"kind": "pure_sine", "amplitude_deg": 10, "freq_hz": 6}, "freq_hz"),
    ("PUT", "/api/reference", {"kind": "pure_sine", "amplitude_deg": 10, "x": 1}, "x"),
    ("PUT", "/api/reference", b'{"kind": "pure_sine", "amplitude_deg": NaN}', "amplitude_deg"),
    ("PUT", "/api/reference", {"amplitude_deg": 10}, "kind"),
    ("POST", "/api/load", {"mass_kg": 21}, "mass_kg"),
    ("POST", "/api/load", {"mass_kg": -0.5}, "mass_kg"),
    ("POST", "/api/load", {"mass_kg": "5"}, "mass_kg"),
    ("POST", "/api/load", {"mass": 5}, "mass"),
    ("POST", "/api/load", b'{"mass_kg": Infinity}', "mass_kg"),
    ("POST", "/api/load", b"", "body"),
    ("GET", "/api/samples?last=0", None, "last"),
    ("GET", "/api/samples?last=-5", None, "last"),
    ("GET", "/api/samples?last=abc", None, "last"),
    ("GET", "/api/samples?last=1e3", None, "last"),
    ("GET", "/api/samples?last=99999999999", None, "last"),
]


@pytest.mark.parametrize(
    ("method", "path", "body", "field"), BAD, ids=[f"{m} {p} {b!r}"[:60] for m, p, b, _ in BAD]
)
def test_bad_input_is_4xx_naming_the_field_and_changes_nothing(
    app_client: AppClient, method: str, path: str, body: Any, field: str
) -> None:
    ac = app_client
    ac.client.post("/api/start")
    ac.step(5)
    before = {
        p: ac.client.get(p).json() for p in ("/api/controller", "/api/reference", "/api/load")
    }
    if isinstance(body, bytes):
        r = ac.client.request(method, path, content=body, headers=J)
    elif body is None:
        r = ac.client.request(method, path)
    else:
        r = ac.client.request(method, path, content=json.dumps(body), headers=J)
    assert 400 <= r.status_code < 500, (r.status_code, r.text)
    msg = r.json()["message"]
    assert field in msg, msg
    if r.status_code == 422 and field not in ("body", "gain", "mass", "x"):
        # the allowed range is stated unless the field is unknown
        assert "allowed" in msg or "must be" in msg or "should" in msg, msg
    after = {p: ac.client.get(p).json() for p in before}
    assert after == before
    k0 = ac.service.k
    ac.step(3)
    d = samples(ac, 8)
    assert d["k"] == list(range(k0 - 5, k0 + 3))  # the stream continues, contiguous
    assert ac.client.get("/api/status").json()["state"] == "running"


def test_unknown_paths_and_methods_are_4xx(app_client: AppClient) -> None:
    c = app_client.client
    assert c.get("/api/nothing").status_code == 404
    assert c.delete("/api/controller").status_code == 405
    assert c.get("/api/start").status_code in (404, 405)  # the dashboard mount answers 404


# -- the WebSocket in process ----------------------------------------------------------------------


def test_ws_hello_then_every_tick_in_order_and_events(app_client: AppClient) -> None:
    ac = app_client
    with ac.client.websocket_connect("/ws") as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello" and hello["status"]["plant"] == "arx"
        # The trace columns, in order: the page takes them from here (it keeps no copy).
        assert hello["columns"] == list(TRACE_COLUMNS)
        ac.step(12)
        ac.client.post("/api/load", json={"mass_kg": 2.0})
        ac.step(8)
        got: list[int] = []
        events: list[dict[str, Any]] = []
        while len(got) < 20:
            m = ws.receive_json()
            if m["type"] == "samples":
                assert set(TRACE_COLUMNS) <= set(m) and isinstance(m["sent_at"], float)
                assert [c for c in m if c in TRACE_COLUMNS] == hello["columns"]
                assert m["k"][0] == m["k0"] and len(m["k"]) == m["n"]
                got.extend(m["k"])
            elif m["type"] == "event":
                events.append(m)
                assert got == list(range(12))  # an event at k comes after the ticks before k
        assert got == list(range(20))
        assert events[0]["kind"] == "load" and events[0]["k"] == 12 and events[0]["mass_kg"] == 2.0
        ws.send_text('{"type": "ping", "id": 7}')
        ws.send_text('{"type": "subscribe"}')
        ws.send_text("garbage")
        ws.send_bytes(b"\x00\x01")
        replies = [ws.receive_json() for _ in range(4)]
        assert replies[0] == {**replies[0], "type": "pong", "id": 7}
        assert [m["type"] for m in replies[1:]] == ["error"] * 3
        assert "subscribe" in replies[1]["message"]
        ac.step(2)
        assert ws.receive_json()["k"] == [20, 21]  # still streaming after the nonsense


def test_ws_foreign_origin_is_refused_own_origin_and_scripts_are_let_in(
    app_client: AppClient,
) -> None:
    c = app_client.client
    evil = {"Origin": "http://evil.example"}
    with pytest.raises(WebSocketDisconnect), c.websocket_connect("/ws", headers=evil) as ws:
        ws.receive_json()
    with c.websocket_connect("/ws", headers={"Origin": "http://testserver"}) as ws:
        assert ws.receive_json()["type"] == "hello"
    with c.websocket_connect("/ws") as ws:
        assert ws.receive_json()["type"] == "hello"


# -- security in process ---------------------------------------------------------------------------


def test_token_guards_rest_and_ws(app_client_factory: Any) -> None:
    ac = app_client_factory(token="s3cret-token")
    c = ac.client
    assert c.get("/healthz").status_code == 200
    r = c.get("/api/status")
    assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer")
    assert c.get("/metrics").status_code == 401
    assert c.get("/api/status", headers={"Authorization": "Bearer wrong-token"}).status_code == 401
    assert c.get("/api/status", headers={"Authorization": "Bearer s3cret-token"}).status_code == 200
    assert c.get("/api/status?token=s3cret-token").status_code == 200
    assert c.post("/api/estop").status_code == 401
    assert ac.service.status().state == "stopped"  # the refused e-stop did nothing
    with pytest.raises(WebSocketDisconnect), c.websocket_connect("/ws") as ws:
        ws.receive_json()
    with c.websocket_connect("/ws?token=s3cret-token") as ws:
        assert ws.receive_json()["type"] == "hello"


def test_cross_site_writes_and_rebinding_are_refused(app_client: AppClient) -> None:
    c = app_client.client
    r = c.post("/api/estop", headers={"Origin": "http://evil.example"})
    assert r.status_code == 403 and "origin" in r.json()["message"]
    assert app_client.service.status().state == "stopped"
    assert c.post("/api/start", headers={"Origin": "http://testserver"}).status_code == 200
    # a foreign page may not GET data either (tests/test_web_limits.py has the whole rule)
    r = c.get("/api/status", headers={"Origin": "http://evil.example"})
    assert r.status_code == 403 and "access-control-allow-origin" not in r.headers
    # DNS rebinding: the page's own name resolved to 127.0.0.1
    r = c.post(
        "/api/estop", headers={"Host": "evil.example:8000", "Origin": "http://evil.example:8000"}
    )
    assert r.status_code == 403
    assert c.get("/api/status", headers={"Host": "evil.example"}).status_code == 403


# -- the dashboard page, settings, CLI -------------------------------------------------------------


def test_root_serves_index_or_says_not_built(app_client_factory: Any, tmp_path: Any) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    ac = app_client_factory(web_dir=empty)
    r = ac.client.get("/")
    assert r.status_code == 200 and "not built" in r.text
    web = tmp_path / "web"
    web.mkdir()
    (web / "index.html").write_text("<!doctype html><title>dash</title>")
    (web / "app.js").write_text("console.log(1)")
    ac = app_client_factory(web_dir=web)
    assert "<title>dash</title>" in ac.client.get("/").text
    assert ac.client.get("/app.js").text == "console.log(1)"
    assert ac.client.get("/docs").status_code == 200
    assert ac.client.get("/openapi.json").json()["info"]["title"] == "pam-control"


def test_the_datasheet_valve_twin_is_a_live_plant(app_client_factory: Any) -> None:
    # serve --plant twin-itv: the twin with the ITV2030 datasheet's valve response, live
    ac = app_client_factory(plant="twin-itv")
    st = ac.client.get("/api/status").json()
    assert st["plant"] == "twin-itv" and st["simulated"] is True
    assert ac.client.post("/api/start").status_code == 200
    ac.step(40)
    last = ac.client.get("/api/samples?last=40").json()
    assert last["k"] == list(range(last["k"][0], last["k"][0] + 40))
    assert ac.service.plant.params.dead_time_s == 0.02


def test_settings_come_from_pam_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PAM_THETA_LIMIT_DEG", "45")
    monkeypatch.setenv("PAM_PLANT", "arx")
    monkeypatch.setenv("PAM_ALLOWED_ORIGINS", '["http://lab.example:8080"]')
    s = Settings()
    assert s.theta_limit_deg == 45 and s.plant == "arx"
    assert s.allowed_origins == ["http://lab.example:8080"]
    monkeypatch.setenv("PAM_RIG", "nonsense")
    with pytest.raises(ValueError, match="HOST:PORT"):
        Settings()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["serve", "--host", "0.0.0.0"], "not a loopback address"),
        (["serve", "--host", "192.168.1.10"], "--token"),
        (["serve", "--plant", "udp"], "--rig HOST:PORT"),
        (["serve", "--port", "70000"], "--port"),
    ],
)
def test_serve_refuses_with_one_line(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from pam_control.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err and "Traceback" not in err
