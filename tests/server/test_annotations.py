"""Annotations (issue 23): ``POST /api/annotations`` on the real app, in process, manual ticking.

A note is an ``annotation`` event of its run: for the run in progress through the loop (the
``Annotate`` command, at a tick of the run), for a recorded run appended to its events in the
database. Checked: the stored event (k, t, text, by), where it shows (``/api/runs/{id}``,
``events.csv``, the Parquet export's events), that it cuts no segment, and every refusal as a
422 naming its field; a viewer's note is a 403.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.settings import Settings

BASE = "http://127.0.0.1:8000"
TS = 0.005
WHO = {"X-PAM-Session": "tab-ann-1", "X-PAM-Name": "Ada"}


@dataclass
class Live:
    client: TestClient
    app: Any

    def step(self, n: int) -> None:
        self.app.state.service.step(n)
        self.sync()

    def sync(self) -> None:
        portal = self.client.portal
        assert portal is not None
        portal.call(self.app.state.hub.pump)
        assert self.app.state.runs.store.flush(10)


def _make(tmp_path: Path, **kw: Any) -> Iterator[Live]:
    settings = Settings(
        timing="manual",
        db=tmp_path / "runs.db",
        plant="arx",
        plant_noise_deg=0.0,
        web_dir=tmp_path / "no-web",
        gc_freeze=False,
        switch_interval_ms=None,
        **kw,
    )
    with TestClient(create_app(settings), base_url=BASE) as client:
        yield Live(client, client.app)


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    yield from _make(tmp_path)


def _ok(r: Any) -> Any:
    assert r.status_code == 200, r.text
    return r.json()


def _refused(r: Any, field: str) -> str:
    assert r.status_code == 422, r.text
    body = r.json()
    assert [d["field"] for d in body["detail"]] == [field], body
    assert body["message"].startswith(f"{field}: "), body
    return str(body["message"])


def _recorded_run(live: Live) -> tuple[int, int, int]:
    """A run from k0 to k1 (exclusive), stopped; (its id, k0, k1)."""
    c = live.client
    live.step(10)
    k0 = _ok(c.post("/api/start"))["k"]
    live.step(400)
    k1 = _ok(c.post("/api/stop"))["k"]
    live.step(5)
    rid = _ok(c.get("/api/runs"))["runs"][0]["id"]
    return int(rid), int(k0), int(k1)


def test_a_live_note_is_an_event_of_the_run_with_who_wrote_it(live: Live) -> None:
    c = live.client
    live.step(10)
    k0 = _ok(c.post("/api/start"))["k"]
    live.step(300)
    now = _ok(c.post("/api/annotations", json={"text": "valve 2 hisses"}, headers=WHO))
    assert now["kind"] == "annotation" and now["live"] is True
    assert now["k"] == k0 + 300 and now["t"] == pytest.approx(300 * TS)
    assert now["by"] == {"role": "operator", "session": "tab-ann-1", "name": "Ada"}
    # an earlier tick of the same run
    back = _ok(c.post("/api/annotations", json={"text": "it began here", "k": k0 + 50}))
    assert back["k"] == k0 + 50 and back["t"] == pytest.approx(50 * TS)
    assert back["noted_k"] == k0 + 300
    live.step(100)
    _ok(c.post("/api/stop"))
    live.step(5)
    rid = _ok(c.get("/api/runs"))["runs"][0]["id"]
    run = _ok(c.get(f"/api/runs/{rid}"))
    notes = [e for e in run["events"] if e["kind"] == "annotation"]
    assert [(e["k"], e["text"]) for e in notes] == [
        (k0 + 300, "valve 2 hisses"),
        (k0 + 50, "it began here"),
    ]
    assert notes[0]["by"]["name"] == "Ada"
    # a note changes nothing: the run is one segment, start to stop
    assert len(run["segments"]) == 1
    assert run["segments"][0]["opened_by"] == ["run:start"]


def test_a_recorded_run_takes_a_note_at_a_run_time_and_shows_it_in_the_exports(
    live: Live,
) -> None:
    pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    c = live.client
    rid, k0, _k1 = _recorded_run(live)
    out = _ok(
        c.post(
            "/api/annotations", json={"text": "slack rope", "run_id": rid, "t": 1.0}, headers=WHO
        )
    )
    assert out["live"] is False and out["run_id"] == rid
    assert out["k"] == k0 + 200 and out["t"] == pytest.approx(1.0)
    assert out["by"]["name"] == "Ada"
    # by tick alone: the recorded run that holds it
    by_k = _ok(c.post("/api/annotations", json={"text": "by tick", "k": k0 + 10}))
    assert by_k["run_id"] == rid and by_k["k"] == k0 + 10 and by_k["live"] is False

    events = _ok(c.get(f"/api/runs/{rid}"))["events"]
    notes = {e["text"]: e for e in events if e["kind"] == "annotation"}
    assert set(notes) == {"slack rope", "by tick"}
    assert notes["slack rope"]["k"] == k0 + 200

    # the events CSV: one row per event, the notes with their text and author
    r = c.get(f"/api/runs/{rid}/events.csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert list(rows[0]) == ["k", "t", "kind", "by", "text", "fields"]
    ann = [row for row in rows if row["kind"] == "annotation"]
    assert [(int(a["k"]), a["text"], a["by"]) for a in ann] == [
        (k0 + 200, "slack rope", "Ada"),
        (k0 + 10, "by tick", "script@testclient"),  # a request without a session: a script
    ]
    assert float(ann[0]["t"]) == pytest.approx(1.0)
    assert [row["kind"] for row in rows if row["kind"] == "run"] == ["run", "run"]

    # the Parquet export carries the run's events: the notes among them
    r = c.get(f"/api/runs/{rid}/export?format=parquet")
    assert r.status_code == 200, r.text
    meta = pq.read_schema(io.BytesIO(r.content)).metadata
    exported = json.loads(meta[b"pam_control.events"])
    assert {e["text"]: e["k"] for e in exported if e["kind"] == "annotation"} == {
        "slack rope": k0 + 200,
        "by tick": k0 + 10,
    }

    # and the MATLAB and MCAP exports, with the other events
    want = {"slack rope": k0 + 200, "by tick": k0 + 10}
    scipy_io = pytest.importorskip("scipy.io")
    r = c.get(f"/api/runs/{rid}/export?format=mat")
    assert r.status_code == 200, r.text
    m = scipy_io.loadmat(io.BytesIO(r.content), squeeze_me=True, chars_as_strings=True)
    mat_events = json.loads(str(m["events_json"]))
    assert {e["text"]: e["k"] for e in mat_events if e["kind"] == "annotation"} == want
    mcap_reader = pytest.importorskip("mcap.reader")
    r = c.get(f"/api/runs/{rid}/export?format=mcap")
    assert r.status_code == 200, r.text
    mcap_notes = {}
    for _schema, _channel, message in mcap_reader.make_reader(io.BytesIO(r.content)).iter_messages(
        topics=["/pam/events"]
    ):
        body = json.loads(message.data)
        if body["kind"] == "annotation":
            mcap_notes[body["text"]] = body["k"]
    assert mcap_notes == want


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"text": ""}, "text"),
        ({"text": "   "}, "text"),
        ({"text": "x" * 501}, "text"),
        ({"text": "bell \u0007"}, "text"),
        ({"k": 5}, "text"),
        ({"text": "a", "k": -1}, "k"),
        ({"text": "a", "t": 1.0}, "t"),
        ({"text": "a", "run_id": 0, "t": 1.0}, "run_id"),
        ({"text": "a", "colour": "red"}, "colour"),
    ],
)
def test_a_bad_body_is_a_422_naming_its_field(live: Live, body: dict[str, Any], field: str) -> None:
    _refused(live.client.post("/api/annotations", json=body), field)


def test_a_lone_surrogate_is_a_422_naming_text(live: Live) -> None:
    raw = b'{"text": "half \\ud800 a pair"}'  # valid JSON, not valid Unicode
    r = live.client.post(
        "/api/annotations", content=raw, headers={"content-type": "application/json"}
    )
    _refused(r, "text")


def test_a_note_outside_every_run_is_refused_naming_the_field(live: Live) -> None:
    c = live.client
    live.step(20)
    msg = _refused(c.post("/api/annotations", json={"text": "nothing runs"}), "k")
    assert "no run is in progress" in msg
    rid, k0, k1 = _recorded_run(live)
    _refused(c.post("/api/annotations", json={"text": "a", "k": k0 - 5}), "k")
    _refused(c.post("/api/annotations", json={"text": "a", "k": k1 + 1000}), "k")
    msg = _refused(
        c.post("/api/annotations", json={"text": "a", "run_id": rid + 7, "t": 0}), "run_id"
    )
    assert f"run {rid + 7} not found" in msg
    msg = _refused(c.post("/api/annotations", json={"text": "a", "run_id": rid, "t": 60.0}), "t")
    assert "outside run" in msg
    _refused(c.post("/api/annotations", json={"text": "a", "run_id": rid, "k": k1 + 50}), "k")
    # the run being recorded takes its notes live, not by run_id
    _ok(c.post("/api/start"))
    live.step(50)
    cur = _ok(c.get("/api/runs"))["runs"][0]["id"]
    msg = _refused(
        c.post("/api/annotations", json={"text": "a", "run_id": cur, "t": 0.1}), "run_id"
    )
    assert "being recorded" in msg
    # a tick of the live run not yet reached
    _refused(c.post("/api/annotations", json={"text": "a", "k": 10**9}), "k")
    events = _ok(c.get(f"/api/runs/{rid}"))["events"]
    assert [e for e in events if e["kind"] == "annotation"] == []


def test_a_viewer_may_not_annotate(tmp_path: Path) -> None:
    for live in _make(tmp_path, token="op-token-123", viewer_token="view-token-456"):
        c = live.client
        op = {"Authorization": "Bearer op-token-123"}
        live.step(5)
        _ok(c.post("/api/start", headers=op))
        live.step(20)
        r = c.post(
            "/api/annotations",
            json={"text": "mine"},
            headers={"Authorization": "Bearer view-token-456"},
        )
        assert r.status_code == 403 and "viewer" in r.json()["message"]
        assert _ok(c.post("/api/annotations", json={"text": "ours"}, headers=op))["live"] is True
