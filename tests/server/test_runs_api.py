"""The runs, model and identify REST routes on the real app, in-process, with manual ticking.

``timing="manual"``: the loop ticks only when the test says so, and the hub is pumped on the
app's event loop, so every figure here is exact (no wall clock). The real-process tests (kill -9,
timing, the twin) are in ``test_runs_e2e.py``.
"""

from __future__ import annotations

import io
import json
import math
import sqlite3
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from pam_control.cli import main as cli_main
from pam_control.loop import TRACE_COLUMNS
from pam_control.metrics import chattering_index, du_sign_flips_per_s, saturated_fraction
from pam_control.model import PAPER_MODEL
from pam_control.runs.data import load_run_trace
from pam_control.simulate import Trace
from server.api.app import create_app
from server.settings import Settings

BASE = "http://127.0.0.1:8000"


@dataclass
class Live:
    client: TestClient
    app: Any
    db: Path

    @property
    def service(self) -> Any:
        return self.app.state.service

    @property
    def ctx(self) -> Any:
        return self.app.state.runs

    def step(self, n: int) -> None:
        """Tick n times, hand everything to the listeners (on the app's loop), commit."""
        self.service.step(n)
        self.sync()

    def sync(self) -> None:
        portal = self.client.portal
        assert portal is not None
        portal.call(self.app.state.hub.pump)
        assert self.ctx.store.flush(10)

    def history(self, k0: int, k1: int) -> Trace:
        rows = [s for s in self.app.state.hub.history if k0 <= s.k < k1]
        return Trace.from_samples(rows, 0.005)


def _make(tmp_path: Path, **kw: Any) -> Iterator[Live]:
    db = tmp_path / "runs.db"
    settings = Settings(
        timing="manual",
        db=db,
        plant=kw.pop("plant", "arx"),
        web_dir=tmp_path / "no-web",
        gc_freeze=False,
        switch_interval_ms=None,
        **kw,
    )
    app = create_app(settings)
    with TestClient(app, base_url=BASE) as client:
        yield Live(client, app, db)


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    # The paper's law (Table II ASMC, safe mode), whose gains the runs below change by PATCH.
    # The ARX plant without sensor noise: the fits below recover Table I exactly.
    yield from _make(tmp_path, controller="asmc", plant_noise_deg=0.0)


def _ok(r: Any, status: int = 200) -> Any:
    assert r.status_code == status, r.text
    return r.json() if r.content else None


def test_a_run_is_recorded_tick_for_tick_with_its_events_and_segments(live: Live) -> None:
    c = live.client
    live.step(37)  # idle ticks before the run are not part of it
    k0 = _ok(c.post("/api/start"))["k"]
    live.step(600)
    k1 = _ok(c.patch("/api/controller", json={"k_sw": 0.7}))["k"]
    live.step(500)
    k2 = _ok(c.post("/api/load", json={"mass_kg": 5.0}))["k"]
    live.step(400)
    k3 = _ok(c.post("/api/stop"))["k"]
    live.step(20)
    assert (k0, k1, k2, k3) == (37, 637, 1137, 1537)

    runs = _ok(c.get("/api/runs"))
    assert runs["total"] == 1
    run = runs["runs"][0]
    assert run["ended"] == "stopped" and not run["incomplete"] and not run["recording"]
    assert (run["k_first"], run["k_last"], run["ticks"]) == (k0, k3 - 1, k3 - k0)
    assert run["duration_s"] == pytest.approx((k3 - k0) * 0.005)
    assert run["plant"] == "arx" and run["controller"]["type"] == "asmc"
    assert run["controller"]["k_sw"] == 0.5  # the settings at the start
    assert run["reference"]["kind"] == "pure_sine"

    # the CSV is exactly what the loop produced (the hub's history), byte for byte
    r = c.get(f"/api/runs/{run['id']}/samples.csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    expected = live.history(k0, k3)
    assert len(expected) == k3 - k0
    assert r.text == expected.to_csv_string()
    back = Trace.from_csv(io.StringIO(r.text))
    assert np.array_equal(back.k, np.arange(k0, k3))

    d = _ok(c.get(f"/api/runs/{run['id']}"))
    kinds = [(e["kind"], e.get("action"), e["k"]) for e in d["events"]]
    assert kinds == [
        ("run", "start", k0),
        ("controller", None, k1),
        ("load", None, k2),
        ("run", "stop", k3),
    ]
    assert d["events"][2]["mass_kg"] == 5.0
    assert d["settings"]["model"]["source"] == "paper"
    segs = d["segments"]
    assert [(s["k_from"], s["k_to"], s["ticks"]) for s in segs] == [
        (k0, k1, k1 - k0),
        (k1, k2, k2 - k1),
        (k2, k3, k3 - k2),
    ]
    assert [s["opened_by"] for s in segs] == [["run:start"], ["controller"], ["load"]]
    e = expected.e
    for s in segs:
        part = e[s["k_from"] - k0 : s["k_to"] - k0]
        assert s["rmse_deg"] == pytest.approx(math.sqrt(float(np.mean(part**2))), rel=1e-9)
        assert s["max_abs_e_deg"] == pytest.approx(float(np.max(np.abs(part))), rel=1e-12)
    assert segs[1]["start_s"] == pytest.approx((k1 - k0) * 0.005)
    assert run["rmse_deg"] == pytest.approx(math.sqrt(float(np.mean(e**2))), rel=1e-9)
    # What the valves saw: the command-health figures, per segment and for the whole run, are
    # pam_control.metrics' on the recorded commands (u_max 2 V throughout).
    u, u_raw = expected.u, expected.u_raw
    for s in segs:
        i, j = s["k_from"] - k0, s["k_to"] - k0
        assert s["saturated_fraction"] == pytest.approx(saturated_fraction(u_raw[i:j], 2.0))
        assert s["chattering_v"] == pytest.approx(chattering_index(u[i:j]), rel=1e-12)
        assert s["du_sign_flips_per_s"] == pytest.approx(du_sign_flips_per_s(u[i:j], 0.005))
    assert d["saturated_fraction"] == pytest.approx(saturated_fraction(u_raw, 2.0))
    assert d["chattering_v"] == pytest.approx(chattering_index(u), rel=1e-12)
    assert d["du_sign_flips_per_s"] == pytest.approx(du_sign_flips_per_s(u, 0.005))
    assert d["chattering_v"] > 0.0 and d["du_sign_flips_per_s"] >= 0.0


def test_endings_estop_trip_and_shutdown(tmp_path: Path) -> None:
    gen = _make(tmp_path, theta_limit_deg=5.0)
    live = next(gen)
    c = live.client
    _ok(c.post("/api/start"))
    live.step(50)
    _ok(c.post("/api/estop"))
    live.step(5)
    _ok(c.post("/api/start"))
    live.step(2000)  # the 20-deg sine crosses the 5-deg limit: a trip
    assert live.service.state == "safe"
    _ok(c.post("/api/start"))
    live.step(10)
    with pytest.raises(StopIteration):
        next(gen)  # leave the app: the open run ends by shutdown
    con = sqlite3.connect(live.db)
    ended = [r[0] for r in con.execute("SELECT ended FROM runs ORDER BY id")]
    con.close()
    assert ended == ["estop", "trip", "shutdown"]


def test_paging_newest_first(live: Live) -> None:
    c = live.client
    for _ in range(5):
        _ok(c.post("/api/start"))
        live.step(3)
        _ok(c.post("/api/stop"))
    live.sync()
    ids = [r["id"] for r in _ok(c.get("/api/runs"))["runs"]]
    assert ids == sorted(ids, reverse=True) and len(ids) == 5
    page = _ok(c.get("/api/runs", params={"limit": 2, "offset": 1}))
    assert [r["id"] for r in page["runs"]] == ids[1:3]
    assert page["total"] == 5 and page["limit"] == 2 and page["offset"] == 1
    assert _ok(c.get("/api/runs", params={"offset": 10}))["runs"] == []


@pytest.mark.parametrize(
    ("path", "params", "field"),
    [
        ("/api/runs", {"limit": 0}, "limit"),
        ("/api/runs", {"limit": 1001}, "limit"),
        ("/api/runs", {"limit": "ten"}, "limit"),
        ("/api/runs", {"offset": -1}, "offset"),
        ("/api/runs/0", {}, "run_id"),
        ("/api/runs/abc", {}, "run_id"),
        ("/api/runs/1/samples", {"step": 0}, "step"),
        ("/api/runs/1/samples", {"limit": 100001}, "limit"),
        ("/api/runs/1/samples", {"columns": "theta,bogus"}, "columns"),
    ],
)
def test_bad_queries_are_422_naming_the_field(
    live: Live, path: str, params: dict[str, Any], field: str
) -> None:
    _ok(live.client.post("/api/start"))
    live.step(5)
    r = live.client.get(path, params=params)
    assert r.status_code == 422, r.text
    assert r.json()["message"].startswith(field)


def test_missing_runs_are_404(live: Live) -> None:
    for path in ("/api/runs/9", "/api/runs/9/samples.csv", "/api/runs/9/samples"):
        r = live.client.get(path)
        assert r.status_code == 404 and "run 9 not found" in r.json()["message"], path
    assert live.client.delete("/api/runs/9").status_code == 404


def test_samples_for_overlay_decimate_and_page(live: Live) -> None:
    c = live.client
    k0 = _ok(c.post("/api/start"))["k"]
    live.step(1000)
    rid = _ok(c.get("/api/runs"))["runs"][0]["id"]
    full = live.history(k0, k0 + 1000)
    got = _ok(c.get(f"/api/runs/{rid}/samples", params={"step": 10, "limit": 40}))
    assert got["k"] == list(range(k0, k0 + 400, 10))
    assert got["theta"] == [float(v) for v in full.theta[:400:10]]
    assert got["next_offset"] == 400
    nxt = _ok(c.get(f"/api/runs/{rid}/samples", params={"step": 10, "offset": 400, "columns": "u"}))
    assert nxt["k"][0] == k0 + 400 and set(nxt) >= {"k", "u"} and "theta" not in nxt
    assert nxt["next_offset"] is None and len(nxt["k"]) == 60


def test_delete(live: Live) -> None:
    c = live.client
    _ok(c.post("/api/start"))
    live.step(10)
    _ok(c.post("/api/stop"))
    _ok(c.post("/api/start"))
    live.step(10)
    old, cur = sorted(r["id"] for r in _ok(c.get("/api/runs"))["runs"])
    r = c.delete(f"/api/runs/{cur}")
    assert r.status_code == 409 and "being recorded" in r.json()["message"]
    assert c.delete(f"/api/runs/{old}").status_code == 204
    assert c.delete(f"/api/runs/{old}").status_code == 404
    assert [r["id"] for r in _ok(c.get("/api/runs"))["runs"]] == [cur]


# -- the model --------------------------------------------------------------------------------
def test_get_model_is_table_one_with_its_plus_minus(live: Live) -> None:
    m = _ok(live.client.get("/api/model"))
    assert m["a"] == list(PAPER_MODEL.a) and m["b"] == list(PAPER_MODEL.b)
    assert m["source"] == "paper" and m["Ts"] == 0.005
    assert m["a_std"] == [0.0092, 0.0128] and m["b_std"] == [0.0013, 0.0049]
    assert m["K"] == pytest.approx(27.8, rel=2e-3) and m["zeta"] == pytest.approx(0.714, rel=2e-3)
    assert m["stable"] and m["pole_radius"] == pytest.approx(math.sqrt(0.9576))


def test_put_model_is_an_event_at_a_tick_boundary_and_in_the_run(live: Live) -> None:
    c = live.client
    k0 = _ok(c.post("/api/start"))["k"]
    live.step(100)
    body = {
        "a": [-1.95, 0.952],
        "b": [0.013, 0.012],
        "source": "lab fit",
        "a_std": [0.001, 0.001],
        "b_std": [0.0005, 0.0005],
    }
    rep = _ok(c.put("/api/model", json=body))
    assert rep["k"] == k0 + 100 and rep["warnings"] == []
    assert rep["model"]["source"] == "lab fit" and rep["model"]["b_std"] == [0.0005, 0.0005]
    live.step(100)
    m = _ok(c.get("/api/model"))
    assert m["a"] == body["a"] and m["b_std"] == body["b_std"]
    assert live.service.controller.model.b == (0.013, 0.012)
    rid = _ok(c.get("/api/runs"))["runs"][0]["id"]
    evs = _ok(c.get(f"/api/runs/{rid}"))["events"]
    model_ev = [e for e in evs if e["kind"] == "model"]
    assert len(model_ev) == 1 and model_ev[0]["k"] == k0 + 100
    assert model_ev[0]["model"]["a"] == body["a"]
    segs = _ok(c.get(f"/api/runs/{rid}"))["segments"]
    assert [s["k_from"] for s in segs] == [k0, k0 + 100]
    # the law really uses it: tick k0+100 on, u_raw follows the new b1
    tr = live.history(k0 + 100, k0 + 101)
    assert math.isfinite(float(tr.u_raw[0]))


def test_put_model_warns_on_a_ringing_command_recursion(live: Live) -> None:
    rep = _ok(live.client.put("/api/model", json={"a": [-1.9567, 0.9576], "b": [0.0126, 0.0124]}))
    assert len(rep["warnings"]) == 1 and "b2/b1" in rep["warnings"][0]


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"a": [-1.9567, 1.2], "b": [0.0126, 0.0124]}, "a"),  # |z| > 1
        ({"a": [-2.0, 1.0], "b": [0.0126, 0.0124]}, "a"),  # a double pole at z = 1
        ({"a": [-1.9567, 0.9576], "b": [0.0001, 0.0124]}, "b"),  # b1 ~ 0
        ({"a": [-1.9567, 0.9576], "b": [0.01, 0.012]}, "b"),  # zero outside: u diverges
        ({"a": [-1.958, 0.959], "b": [-0.14, 0.166]}, "b"),  # a dead-time fit (the twin's)
        ({"a": [-1.9567, 0.9576], "b": [0.0126, 0.0124], "b_std": [0.007, 0.001]}, "b"),
        ({"a": [-1.9567], "b": [0.0126, 0.0124]}, "a"),
        ({"a": [-1.9567, 0.9576, 0.1], "b": [0.0126, 0.0124]}, "a"),
        ({"a": [-1.9567, 0.9576], "b": [0.0126, "x"]}, "b"),
        ({"a": [-1.9567, 0.9576], "b": [0.0126, 0.0124], "Ts": 0.01}, "Ts"),
        ({"a": [-1.9567, 0.9576], "b": [0.0126, 0.0124], "gain": 3}, "gain"),
        ({"a": [-1.9567, 0.9576], "b": [0.0126, 0.0124], "b_std": [-1.0, 0.0]}, "b_std"),
        ({"b": [0.0126, 0.0124]}, "a"),
    ],
)
def test_bad_models_are_refused_and_change_nothing(
    live: Live, body: dict[str, Any], field: str
) -> None:
    r = live.client.put("/api/model", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["message"].startswith(field), r.json()["message"]
    assert live.service.controller.model == PAPER_MODEL
    assert _ok(live.client.get("/api/model"))["source"] == "paper"


@pytest.mark.parametrize(
    "raw", ['{"a": [NaN, 0.9], "b": [0.01, 0.01]}', '{"a": [Infinity, 0.9]', "{"]
)
def test_non_finite_and_malformed_model_bodies_are_4xx(live: Live, raw: str) -> None:
    r = live.client.put("/api/model", content=raw, headers={"content-type": "application/json"})
    assert 400 <= r.status_code < 500, r.text
    assert "message" in r.json()


# -- recording problems -----------------------------------------------------------------------
def test_a_write_error_raises_an_alarm_and_the_loop_keeps_control(live: Live) -> None:
    c = live.client
    k0 = _ok(c.post("/api/start"))["k"]
    live.step(100)
    live.ctx.store.fail_next_commit = sqlite3.OperationalError("database or disk is full")
    live.step(100)  # this batch is lost
    live.step(100)
    # the alarm is raised on the loop at a tick boundary: let the app's loop run it
    portal = c.portal
    assert portal is not None
    for _ in range(100):
        live.step(1)
        if live.service.alarms:
            break
    status = _ok(c.get("/api/status"))
    assert status["state"] == "running"
    alarms = [a for a in status["alarms"] if a["source"] == "recording"]
    assert len(alarms) == 1 and "disk is full" in alarms[0]["reason"]
    k_stop = _ok(c.post("/api/stop"))["k"]
    live.step(1)
    run = _ok(c.get("/api/runs"))["runs"][0]
    assert run["incomplete"] and "disk is full" in run["incomplete_reason"]
    assert run["samples_dropped"] == 100
    assert run["ticks"] == (k_stop - k0) - 100
    evs = _ok(c.get(f"/api/runs/{run['id']}"))["events"]
    assert any(e["kind"] == "alarm" and e.get("source") == "recording" for e in evs)


# -- identification -----------------------------------------------------------------------------
def _identify(live: Live, req: dict[str, Any]) -> dict[str, Any]:
    """POST /api/identify without waiting, tick it through, poll until it is done."""
    c = live.client
    rep = _ok(c.post("/api/identify", json={**req, "wait": False}), 202)
    assert rep["state"] == "running"
    assert c.post("/api/identify", json=req).status_code == 409  # one at a time
    live.step(rep["n"] + 5)
    deadline = time.monotonic() + 60
    job = rep
    while time.monotonic() < deadline:
        job = _ok(c.get("/api/identify"))
        if job["state"] != "running":
            break
        live.step(1)
        time.sleep(0.02)
    assert job["state"] == "done", job
    assert job["result"]["k_start"] == rep["k_start"]
    # the reply as docs/runs.md gives it: fit, models, recommended at the top level too
    for key in ("fit", "models", "recommended"):
        assert job[key] == job["result"][key], key
    assert job["result"]["k_end"] == rep["k_start"] + rep["n"]
    return job["result"]  # type: ignore[no-any-return]


def test_identify_records_a_run_and_fits_it_like_the_cli(
    live: Live, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    c = live.client
    live.step(200)  # at rest, holding
    req = {"duration_s": 6.0, "amplitude_v": 0.3, "seed": 3, "method": "ls", "apply": True}
    res = _identify(live, req)
    run_id, k_start = res["run_id"], res["k_start"]
    fit = res["fit"]
    assert set(fit) >= {"a", "b", "a_std", "b_std", "K", "wn", "zeta", "fit_percent", "n_samples"}
    assert fit["n_samples"] == 1200
    # the ARX plant is Table I: the fit recovers it within its stated uncertainty
    for got, true, sd in zip(
        fit["a"] + fit["b"], PAPER_MODEL.a + PAPER_MODEL.b, fit["a_std"] + fit["b_std"], strict=True
    ):
        assert abs(got - true) <= 4 * sd + 1e-9
    # ... so the fit itself is fit for the law, and it was switched in at a tick boundary
    assert [m["name"] for m in res["models"]] == ["fit", "second_order"]
    assert res["models"][0]["valid"] and res["recommended"] == "fit"
    assert live.service.controller.model.a == tuple(fit["a"])
    k_applied = res["applied"]["k"]
    assert res["applied"]["model"] == "fit" and k_applied >= res["k_end"]
    m = _ok(c.get("/api/model"))
    assert m["source"] == f"identified (run {run_id})" and m["b_std"] == fit["b_std"]
    live.sync()  # the model event to the hub
    assert any(e["kind"] == "model" and e["k"] == k_applied for e in live.app.state.hub.events)
    run = _ok(c.get(f"/api/runs/{run_id}"))
    assert run["kind"] == "identify" and run["ended"] == "stopped" and run["ticks"] == 1200
    assert run["summary"]["identify"]["a"] == fit["a"]
    # identify --run on the recorded run gives the same fit, to the last digit
    out = tmp_path / "fit.json"
    argv = ["identify", "--run", str(run_id), "--db", str(live.db), "--method", "ls"]
    assert cli_main([*argv, "--json", str(out)]) == 0
    assert json.loads(out.read_text())["a"] == fit["a"]
    assert json.loads(out.read_text())["b_std"] == fit["b_std"]
    tr = load_run_trace(str(live.db), run_id)
    assert np.array_equal(tr.u, np.asarray(live.history(k_start, k_start + 1200).u))
    capsys.readouterr()


def test_identify_on_the_twin_offers_the_second_order_model(tmp_path: Path) -> None:
    """The twin's ARX(2, 2) fit (seed 0) has b2 above b1: refused; second order accepted."""
    for live in _make(tmp_path, plant="twin"):
        live.step(200)
        res = _identify(live, {"duration_s": 8.0, "seed": 0})
        fit_m, second = res["models"]
        assert not fit_m["valid"] and "|b2/b1| must be < 1" in fit_m["problems"][0]
        assert second["valid"] and res["recommended"] == "second_order"
        assert second["model"]["a"] == pytest.approx(fit_m["model"]["a"], rel=1e-9)
        assert second["model"]["K"] == pytest.approx(27.8, rel=0.1)
        r = live.client.put("/api/model", json={"a": fit_m["model"]["a"], "b": fit_m["model"]["b"]})
        assert r.status_code == 422 and r.json()["message"].startswith("b")
        m = second["model"]
        body = {k: m[k] for k in ("a", "b", "a_std", "b_std", "run_id")}
        rep = _ok(live.client.put("/api/model", json={**body, "source": m["source"]}))
        live.step(2)
        assert any(e["kind"] == "model" and e["k"] == rep["k"] for e in live.app.state.hub.events)
        assert _ok(live.client.get("/api/model"))["b_std"] == m["b_std"]


def test_identify_refuses_while_running_and_bad_requests(live: Live) -> None:
    c = live.client
    for body, field in [
        ({"duration_s": 1.0}, "duration_s"),
        ({"amplitude_v": 0.0}, "amplitude_v"),
        ({"amplitude_v": 1.5}, "amplitude_v"),
        ({"excitation": "noise"}, "excitation"),
        ({"duration_s": "NaN"}, "duration_s"),
        ({"duration_s": 61.0, "excitation": "multisine"}, "duration_s"),
        ({"what": 1}, "what"),
    ]:
        r = c.post("/api/identify", json=body)
        assert r.status_code == 422 and r.json()["message"].startswith(field), r.text
    _ok(c.post("/api/start"))
    live.step(5)
    r = c.post("/api/identify", json={"duration_s": 5})
    assert r.status_code == 409 and "stop it" in r.json()["message"]
    assert _ok(c.get("/api/identify"))["state"] == "idle"


def test_trace_columns_are_the_contract() -> None:
    assert ",".join(TRACE_COLUMNS) == "k,t,ref,theta,e,s,p_hat,u_raw,u,u1,u2,load_kg,p_true"


def test_the_runs_routes_are_behind_the_token(tmp_path: Path) -> None:
    for live in _make(tmp_path, token="s3cret-token"):
        c = live.client
        for method, path in [
            ("GET", "/api/runs"),
            ("GET", "/api/runs/1"),
            ("GET", "/api/runs/1/samples.csv"),
            ("GET", "/api/runs/1/frequency-response"),
            ("DELETE", "/api/runs/1"),
            ("GET", "/api/model"),
            ("PUT", "/api/model"),
            ("POST", "/api/identify"),
        ]:
            assert c.request(method, path).status_code == 401, (method, path)
        auth = {"Authorization": "Bearer s3cret-token"}
        assert c.get("/api/runs", headers=auth).status_code == 200
        assert c.get("/api/model", params={"token": "s3cret-token"}).status_code == 200
