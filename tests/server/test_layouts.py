"""``/api/layouts`` (dashboard layouts shared on the server) and ``/api/runs/{id}/envelope``."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pam_control.loop import TRACE_COLUMNS
from pam_control.runs import data as rundata

MINE = {
    "window_s": "run",
    "charts": [
        {"signals": ["theta", "u_raw"], "y": "auto"},
        {"signals": ["load_kg"], "y": {"min": -1.0, "max": 12.5}},
        {"signals": ["p_true", "p_hat", "e"], "y": "auto"},
    ],
    "readouts": True,
}


def _refused(r: Any, field: str) -> str:
    assert r.status_code == 422, r.text
    body = r.json()
    assert field in [d["field"] for d in body["detail"]], body
    assert field in body["message"], body
    return str(body["message"])


def test_signals_are_the_trace_columns_with_units(app_client: Any) -> None:
    body = app_client.client.get("/api/layouts/signals").json()
    names = [s["name"] for s in body["signals"]]
    assert names == [c for c in TRACE_COLUMNS if c not in ("k", "t")]
    units = {s["name"]: s["unit"] for s in body["signals"]}
    assert units["u_raw"] == "V" and units["load_kg"] == "kg" and units["theta"] == "deg"
    assert body["max_charts"] == 12 and body["max_signals"] == 8


def test_a_layout_is_saved_listed_replaced_and_deleted(app_client: Any, tmp_path: Path) -> None:
    c = app_client.client
    assert c.get("/api/layouts").json() == {"layouts": []}
    r = c.put("/api/layouts/bench 8x60", json=MINE)
    assert r.status_code == 201, r.text
    got = c.get("/api/layouts/bench 8x60").json()
    assert {k: got[k] for k in MINE} == MINE and got["name"] == "bench 8x60"
    # beside the run database, in a file of its own
    on_disk = json.loads((tmp_path / "runs.layouts.json").read_text())
    assert [e["name"] for e in on_disk["layouts"]] == ["bench 8x60"]
    r = c.put("/api/layouts/bench 8x60", json={**MINE, "window_s": 600})
    assert r.status_code == 200 and r.json()["window_s"] == 600
    assert c.put("/api/layouts/other", json={"charts": [{"signals": ["u"]}]}).status_code == 201
    listed = c.get("/api/layouts").json()["layouts"]
    assert [e["name"] for e in listed] == ["bench 8x60", "other"]
    assert listed[1]["window_s"] == 10 and listed[1]["charts"][0]["y"] == "auto"
    assert c.delete("/api/layouts/bench 8x60").status_code == 204
    assert c.get("/api/layouts/bench 8x60").status_code == 404
    assert c.delete("/api/layouts/bench 8x60").status_code == 404


def test_bad_layouts_are_422s_naming_the_field(app_client: Any) -> None:
    c = app_client.client
    put = lambda body: c.put("/api/layouts/x", json=body)  # noqa: E731
    msg = _refused(put({"charts": [{"signals": ["theta", "nope"]}]}), "signals")
    assert "u_raw" in msg  # the allowed columns are named
    _refused(put({"charts": []}), "charts")
    _refused(put({"charts": [{"signals": ["u"]}] * 13}), "charts")
    _refused(put({"charts": [{"signals": list(["u", "u1", "u2", "e"] * 3)}]}), "signals")
    _refused(put({"charts": [{"signals": ["u", "u"]}]}), "signals")
    _refused(put({"charts": [{"signals": ["u"], "y": {"min": 2, "max": 1}}]}), "y")
    _refused(put({"charts": [{"signals": ["u"]}], "window_s": 0.5}), "window_s")
    _refused(put({"charts": [{"signals": ["u"]}], "window_s": "hour"}), "window_s")
    _refused(put({"charts": [{"signals": ["u"]}], "colour": "red"}), "colour")
    assert c.put("/api/layouts/" + "n" * 65, json=MINE).status_code == 422
    assert c.put("/api/layouts/a%2Fb", json=MINE).status_code in (404, 405, 422)
    assert c.put("/api/layouts/bad$name", json=MINE).status_code == 422
    assert c.get("/api/layouts").json() == {"layouts": []}


def test_a_viewer_reads_layouts_but_may_not_save_and_the_lock_does_not_apply(
    app_client_factory: Callable[..., Any],
) -> None:
    live = app_client_factory(token="op-token-123", viewer_token="view-token-456")
    c = live.client
    op_a = {"Authorization": "Bearer op-token-123", "X-PAM-Session": "a", "X-PAM-Name": "Ann"}
    op_b = {"Authorization": "Bearer op-token-123", "X-PAM-Session": "b", "X-PAM-Name": "Bo"}
    viewer = {"Authorization": "Bearer view-token-456"}
    assert c.post("/api/start", headers=op_a).status_code == 200  # Ann holds the lock
    assert c.post("/api/stop", headers=op_b).status_code == 409  # a rig change: Bo may not
    r = c.put("/api/layouts/mine", json=MINE, headers=viewer)
    assert r.status_code == 403 and "viewer" in r.json()["message"]
    # Bo may arrange charts while Ann drives; the lock stays Ann's
    assert c.put("/api/layouts/mine", json=MINE, headers=op_b).status_code == 201
    assert c.get("/api/control", headers=op_a).json()["holder"]["session"] == "a"
    assert c.get("/api/layouts/mine", headers=viewer).json()["charts"] == MINE["charts"]
    assert c.get("/api/layouts/signals", headers=viewer).status_code == 200
    assert c.delete("/api/layouts/mine", headers=viewer).status_code == 403
    assert c.delete("/api/layouts/mine", headers=op_b).status_code == 204


def test_a_file_that_is_not_a_layouts_file_is_a_503_and_kept(
    app_client: Any, tmp_path: Path
) -> None:
    f = tmp_path / "runs.layouts.json"
    f.write_text('{"something": "else"}')
    r = app_client.client.put("/api/layouts/x", json=MINE)
    assert r.status_code == 503 and "layouts file" in r.json()["message"]
    assert app_client.client.get("/api/layouts").status_code == 503
    assert f.read_text() == '{"something": "else"}'


def test_envelope_is_each_buckets_min_and_max_of_the_stored_samples(
    app_client_factory: Callable[..., Any],
) -> None:
    live = app_client_factory(record=True)
    c = live.client
    live.step(10)
    assert c.post("/api/start").status_code == 200
    live.step(1500)
    assert c.post("/api/stop").status_code == 200
    live.step(5)
    assert live.app.state.runs.store.flush()
    rid = c.get("/api/runs").json()["runs"][0]["id"]
    cols = ("theta", "u", "load_kg")
    body = c.get(f"/api/runs/{rid}/envelope", params={"columns": ",".join(cols), "buckets": 37})
    assert body.status_code == 200, body.text
    env = body.json()
    con = rundata.connect_ro(live.app.state.runs.db_path)
    try:
        k, vals = rundata.read_columns(con, rid, cols)
    finally:
        con.close()
    assert env["k_from"] == int(k[0]) and env["k_to"] == int(k[-1]) + 1
    assert env["buckets"] == 37 and len(env["k"]) == 37
    # independent: the ticks split into 37 equal stretches, each one's min and max
    edges = [env["k_from"] + -(-b * (env["k_to"] - env["k_from"]) // 37) for b in range(38)]
    for b in range(37):
        inside = (k >= edges[b]) & (k < edges[b + 1])
        assert env["k"][b] == int(k[inside][0])
        for col in cols:
            x = vals[col][inside]
            assert env[col]["min"][b] == float(np.nanmin(x))
            assert env[col]["max"][b] == float(np.nanmax(x))
    # a window inside the run, and bad requests
    part = c.get(
        f"/api/runs/{rid}/envelope",
        params={"columns": "e", "buckets": 10, "k_from": int(k[100]), "k_to": int(k[200])},
    ).json()
    assert part["k"][0] == int(k[100]) and len(part["k"]) == 10
    assert part["e"]["max"][0] == float(np.nanmax(vals_e := rundata_e(live, rid)[100:110]))
    assert vals_e.size == 10
    q = f"/api/runs/{rid}/envelope"
    _refused(c.get(q, params={"columns": "theta,nope"}), "columns")
    _refused(c.get(q, params={"columns": "k"}), "columns")
    _refused(c.get(q, params={"buckets": 0}), "buckets")
    _refused(c.get(q, params={"buckets": 10_001}), "buckets")
    _refused(c.get(q, params={"k_from": 50, "k_to": 50}), "k_to")
    assert c.get("/api/runs/9999/envelope").status_code == 404


def rundata_e(live: Any, rid: int) -> np.ndarray:
    con = rundata.connect_ro(live.app.state.runs.db_path)
    try:
        return rundata.read_columns(con, rid, ("e",))[1]["e"]
    finally:
        con.close()
