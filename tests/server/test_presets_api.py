"""User presets, run labels and notes, what a run list shows, and what a reset keeps (issue 14).

In process with manual ticking for the exact contract (``app_client_factory``), and on a real
``pam-control serve`` (its own loop process, recording) for what must survive a restart, the
label's path through the loop process's recorder, and the ``presets`` command line.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from pam_control.cli import main as cli_main
from pam_control.controllers import PRESETS, key_gains
from server.api.routers.run import RESET_CLEARS, RESET_KEEPS
from server.user_presets import FILE_FORMAT, MAX_PRESETS, UserPresets, presets_path

if TYPE_CHECKING:
    from collections.abc import Callable

    from conftest import AppClient, LiveServer

MINE = {"type": "asmc", "mode": "paper", "k_sw": 0.3, "alpha": 0.2, "phi": 0.01}


def ok(r: Any, code: int = 200) -> Any:
    assert r.status_code == code, (r.status_code, r.text)
    return r.json() if r.content else None


def err(r: Any, code: int) -> dict[str, Any]:
    assert r.status_code == code, (r.status_code, r.text)
    body: dict[str, Any] = r.json()
    assert "message" in body
    return body


@pytest.fixture
def ac(app_client_factory: Callable[..., AppClient]) -> AppClient:
    return app_client_factory()


# -- user presets -----------------------------------------------------------------------------


def test_a_saved_preset_is_listed_and_applied_like_a_built_in_one(
    ac: AppClient, tmp_path: Path
) -> None:
    c = ac.client
    saved = ok(
        c.post(
            "/api/controller/presets",
            json={"name": "mine", "controller": MINE, "description": "lab A"},
        ),
        201,
    )
    assert saved["name"] == "mine" and saved["builtin"] is False
    assert saved["body"]["k_sw"] == 0.3 and saved["body"]["mode"] == "paper"
    listed = ok(c.get("/api/controller/presets"))
    names = [(p["name"], p["builtin"]) for p in listed["presets"]]
    assert names == [*((n, True) for n in PRESETS), ("mine", False)]
    assert listed["file"] == str(tmp_path / "runs.presets.json")
    # Applied exactly as a built-in preset: the body, the preset's name in the reply and status.
    out = ok(c.put("/api/controller", json={"preset": "mine"}))
    assert out["preset"] == "mine" and out["k_sw"] == 0.3 and out["mode"] == "paper"
    ac.step(1)
    assert ok(c.get("/api/status"))["preset"] == "mine"
    # A change of one field leaves the preset (as for a built-in one); applying it again finds it.
    assert ok(c.patch("/api/controller", json={"k_sw": 0.4}))["preset"] is None
    assert ok(c.put("/api/controller", json={"preset": "mine"}))["preset"] == "mine"
    # The file: one entry, the validated body, written whole.
    data = json.loads((tmp_path / "runs.presets.json").read_text())
    assert data["format"] == FILE_FORMAT
    assert [p["name"] for p in data["presets"]] == ["mine"]
    assert not list(tmp_path.glob("*.tmp"))


def test_save_from_current_and_overwrite_and_delete(ac: AppClient) -> None:
    c = ac.client
    ok(c.patch("/api/controller", json={"k_s": 9.5}))
    cur = {"name": "hw-9.5", "from_current": True}
    saved = ok(c.post("/api/controller/presets", json=cur), 201)
    assert saved["body"] == {**PRESETS["hardware"].body(), "k_s": 9.5}
    clash = err(c.post("/api/controller/presets", json=cur), 409)
    assert "exists already" in clash["message"] and "overwrite" in clash["message"]
    again = {"name": "hw-9.5", "controller": MINE, "overwrite": True}
    assert ok(c.post("/api/controller/presets", json=again), 201)["body"]["type"] == "asmc"
    ok(c.delete("/api/controller/presets/hw-9.5"), 204)
    err(c.delete("/api/controller/presets/hw-9.5"), 404)
    assert [p["name"] for p in ok(c.get("/api/controller/presets"))["presets"]] == list(PRESETS)


@pytest.mark.parametrize(
    ("body", "code", "field", "text"),
    [
        ({"name": "paper", "from_current": True}, 409, None, "built-in preset 'paper'"),
        ({"name": "Hardware", "from_current": True}, 409, None, "built-in preset 'hardware'"),
        ({"name": "", "from_current": True}, 422, "name", "at least 1"),
        ({"name": "a" * 41, "from_current": True}, 422, "name", "at most 40"),
        ({"name": "has space", "from_current": True}, 422, "name", "pattern"),
        ({"name": "../etc", "from_current": True}, 422, "name", "pattern"),
        ({"name": "x"}, 422, None, "exactly one of 'controller'"),
        ({"name": "x", "controller": MINE, "from_current": True}, 422, None, "exactly one"),
        ({"name": "x", "controller": {**MINE, "k_sw": 500}}, 422, "controller.k_sw", "90"),
        ({"name": "x", "controller": {"type": "nope"}}, 422, "controller.type", "asmc"),
        ({"name": "x", "from_current": True, "description": "a\nb"}, 422, "description", "pattern"),
        ({"name": "x", "from_current": True, "colour": 1}, 422, "colour", "not allowed"),
    ],
)
def test_bad_preset_saves_name_the_field_and_change_nothing(
    ac: AppClient, body: dict[str, Any], code: int, field: str | None, text: str
) -> None:
    r = err(ac.client.post("/api/controller/presets", json=body), code)
    assert text in r["message"], r
    if field is not None:
        assert field in r["message"]
    assert [p["name"] for p in ok(ac.client.get("/api/controller/presets"))["presets"]] == list(
        PRESETS
    )


def test_unknown_and_built_in_names_on_apply_and_delete(ac: AppClient) -> None:
    c = ac.client
    ok(c.post("/api/controller/presets", json={"name": "mine", "controller": MINE}), 201)
    r = err(c.put("/api/controller", json={"preset": "nope"}), 422)
    assert r["message"].startswith("preset: must be one of 'hardware'") and "'mine'" in r["message"]
    assert "built in" in err(c.delete("/api/controller/presets/paper"), 409)["message"]
    assert "name" in err(c.delete("/api/controller/presets/bad%20name"), 422)["message"]
    assert ok(c.get("/api/controller"))["preset"] == "hardware"  # nothing changed


def test_a_user_preset_in_paper_mode_needs_the_confirmation_on_a_real_rig(
    app_client_factory: Callable[..., AppClient],
) -> None:
    from test_controller_api import RealArx

    ac = app_client_factory(plant=RealArx())
    c = ac.client
    ok(c.post("/api/controller/presets", json={"name": "mine", "controller": MINE}), 201)
    assert "confirm" in err(c.put("/api/controller", json={"preset": "mine"}), 409)["message"]
    assert ok(c.get("/api/controller"))["preset"] == "hardware"
    out = ok(c.put("/api/controller?confirm=paper", json={"preset": "mine"}))
    assert out["preset"] == "mine" and out["mode"] == "paper"


def test_an_unreadable_presets_file_is_reported_and_never_overwritten(
    ac: AppClient, tmp_path: Path
) -> None:
    f = tmp_path / "runs.presets.json"
    f.write_text("{ not json")
    listed = ok(ac.client.get("/api/controller/presets"))
    assert [p["name"] for p in listed["presets"]] == list(PRESETS)
    assert "not JSON" in listed["problem"]
    cur = {"name": "x", "from_current": True}
    r = err(ac.client.post("/api/controller/presets", json=cur), 503)
    assert "left as it is" in r["message"]
    assert f.read_text() == "{ not json"
    assert ok(ac.client.put("/api/controller", json={"preset": "safe"}))["preset"] == "safe"


def test_a_stored_body_that_no_longer_validates_is_listed_but_not_applied(
    ac: AppClient, tmp_path: Path
) -> None:
    entry = {"name": "old", "description": "", "body": {**MINE, "alpha": 5.0}, "saved_at": ""}
    (tmp_path / "runs.presets.json").write_text(
        json.dumps({"format": FILE_FORMAT, "presets": [entry]})
    )
    old = ok(ac.client.get("/api/controller/presets"))["presets"][-1]
    assert old["name"] == "old" and "alpha" in old["problem"]
    r = err(ac.client.put("/api/controller", json={"preset": "old"}), 422)
    assert "alpha" in r["message"]


def test_the_store_caps_the_number_and_writes_atomically(tmp_path: Path) -> None:
    store = UserPresets(presets_path(tmp_path / "x" / "runs.db"))
    cfg = PRESETS["safe"].config
    for i in range(MAX_PRESETS):
        store.save(f"p{i}", cfg)
    with pytest.raises(FileExistsError, match=f"{MAX_PRESETS} user presets"):
        store.save("one-more", cfg)
    assert store.delete("p0") and not store.delete("p0")
    assert len(store.read_all()) == MAX_PRESETS - 1
    assert sorted(p.name for p in (tmp_path / "x").iterdir()) == ["runs.presets.json"]


# -- runs: label, notes, and what a list shows ---------------------------------------------------


def test_label_at_start_notes_after_and_the_list_shows_the_settings(
    app_client_factory: Callable[..., AppClient],
) -> None:
    ac = app_client_factory(record=True)
    c = ac.client
    ok(c.put("/api/controller", json={"preset": "paper"}))
    started = ok(c.post("/api/start", json={"label": "sine 0.5 Hz, 2 kg"}))
    assert started["label"] == "sine 0.5 Hz, 2 kg" and isinstance(started["db_run_id"], int)
    rid = started["db_run_id"]
    ac.step(40)
    # Editable while recording, and after.
    notes = "valve 2 sticky\n\tsecond line"
    out = ok(c.patch(f"/api/runs/{rid}", json={"notes": notes}))
    assert out == {"id": rid, "label": "sine 0.5 Hz, 2 kg", "notes": notes}
    ok(c.post("/api/stop"))
    ac.step(2)
    assert ac.app.state.runs.store.flush(10)
    run = ok(c.get("/api/runs"))["runs"][0]
    assert run["id"] == rid and run["label"] == "sine 0.5 Hz, 2 kg"
    assert (run["controller_type"], run["mode"], run["preset"]) == ("asmc", "paper", "paper")
    assert run["key_gains"] == {"k_sw": 0.5, "alpha": 0.1, "phi": 0.04, "boundary_layer": None}
    assert run["key_gains"] == key_gains(PRESETS["paper"].body())
    assert ok(c.get(f"/api/runs/{rid}"))["notes"] == "valve 2 sticky\n\tsecond line"
    assert ok(c.patch(f"/api/runs/{rid}", json={"label": ""})) == {
        "id": rid,
        "label": None,
        "notes": "valve 2 sticky\n\tsecond line",
    }
    # A run started without a label, and a custom controller: no preset.
    ok(c.patch("/api/controller", json={"k_sw": 0.25}))
    assert "label" not in ok(c.post("/api/start"))
    ac.step(10)
    ok(c.post("/api/stop"))
    ac.step(2)
    assert ac.app.state.runs.store.flush(10)
    newest = ok(c.get("/api/runs"))["runs"][0]
    assert newest["preset"] is None and newest["key_gains"]["k_sw"] == 0.25
    assert newest["label"] is None and newest["notes"] is None


@pytest.mark.parametrize(
    ("body", "field", "text"),
    [
        ({"label": "x" * 81}, "label", "at most 80"),
        ({"label": "two\nlines"}, "label", "pattern"),
        ({"notes": "n" * 4001}, "notes", "at most 4000"),
        ({"notes": "bell\x07"}, "notes", "pattern"),
        ({"label": 3}, "label", "string"),
        ({}, None, "give 'label' and/or 'notes'"),
        ({"ended": "stopped"}, "ended", "not allowed"),
    ],
)
def test_bad_run_labels_and_notes_are_422s_naming_the_field(
    app_client_factory: Callable[..., AppClient], body: dict[str, Any], field: str | None, text: str
) -> None:
    ac = app_client_factory(record=True)
    rid = ok(ac.client.post("/api/start", json={"label": "kept"}))["db_run_id"]
    r = err(ac.client.patch(f"/api/runs/{rid}", json=body), 422)
    assert text in r["message"] and (field is None or field in r["message"]), r
    assert ok(ac.client.get(f"/api/runs/{rid}"))["label"] == "kept"


def test_label_edge_cases(app_client_factory: Callable[..., AppClient]) -> None:
    ac = app_client_factory(record=True)
    c = ac.client
    err(c.patch("/api/runs/999", json={"label": "x"}), 404)
    r = err(c.post("/api/start", json={"label": "x" * 81}), 422)
    assert "label" in r["message"] and ok(c.get("/api/status"))["state"] != "running"
    # Without recording a label cannot be stored: refused before the run starts.
    plain = app_client_factory(record=False)
    r = err(plain.client.post("/api/start", json={"label": "x"}), 409)
    assert "does not record" in r["message"]
    assert ok(plain.client.get("/api/status"))["state"] != "running"
    assert ok(plain.client.post("/api/start"))["state"] == "running"  # no body: as before


# -- reset says what it keeps --------------------------------------------------------------------


def test_reset_lists_what_it_keeps_and_clears_and_does_exactly_that(ac: AppClient) -> None:
    c = ac.client
    ok(c.put("/api/controller", json={"preset": "paper"}))
    ok(c.put("/api/safety", json={"estop": "vent", "start_ramp_s": 0.5}))
    ref = ok(c.put("/api/reference", json={"kind": "step", "amplitude_deg": 10.0}))
    ok(c.post("/api/load", json={"mass_kg": 3.0}))
    ok(c.post("/api/start"))
    ac.step(50)
    ok(c.post("/api/estop"))
    ac.step(1)
    before = ok(c.get("/api/status"))
    assert before["alarms"]
    safety = ok(c.get("/api/safety"))
    out = ok(c.post("/api/reset"))
    assert out["keeps"] == list(RESET_KEEPS) and out["clears"] == list(RESET_CLEARS)
    assert any("preset" in x for x in out["keeps"]) and any("alarms" in x for x in out["clears"])
    ac.step(1)
    after = ok(c.get("/api/status"))
    ctl = ok(c.get("/api/controller"))
    # Kept: the controller settings and preset (so a paper mode set before survives a reset).
    assert (ctl["preset"], ctl["mode"], ctl["k_sw"]) == ("paper", "paper", 0.5)
    assert after["model"] == before["model"]
    got = ok(c.get("/api/safety"))
    assert {k: got[k] for k in ("estop", "ramp_s", "start_ramp_s")} == {
        k: safety[k] for k in ("estop", "ramp_s", "start_ramp_s")
    }
    # (k and changed say when and whether a PUT applied; a GET has neither to say)
    same = {k: v for k, v in ok(c.get("/api/reference")).items() if k not in ("k", "changed")}
    assert same == {k: v for k, v in ref.items() if k not in ("k", "changed")}
    assert after["k"] > before["k"]  # the tick counter goes on
    # Cleared: alarms, the run, the simulated plant's load (to its start-up load), u = 0.
    assert after["alarms"] == [] and after["state"] == "stopped" and after["run_id"] is None
    assert ok(c.get("/api/load"))["mass_kg"] == 0.0
    assert ok(c.get("/api/safety"))["active"]["mode"] == "vent"
    assert ok(c.get("/api/samples", params={"last": 1}))["u"][-1] == 0.0


# -- end to end: a real server, its loop process, a restart, the command line ---------------------


def test_presets_survive_a_restart_and_labels_go_through_the_loop_process(
    live_server_factory: Callable[..., LiveServer],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    srv = live_server_factory("--plant", "arx")
    url = ["--url", srv.base_url]
    body = tmp_path / "mine.json"
    body.write_text(json.dumps(MINE))
    save = ["presets", "save", "mine", "--body", str(body), "--description", "A", *url]
    assert cli_main(save) == 0
    assert cli_main(["presets", "save", "cur", "--from-current", *url]) == 0
    assert cli_main(["presets", "save", "paper", "--from-current", *url]) == 1
    err_out = capsys.readouterr().err
    assert "refused (409)" in err_out and "built-in preset 'paper'" in err_out
    with srv.client() as c:
        assert ok(c.put("/api/controller", json={"preset": "mine"}))["preset"] == "mine"
        started = ok(c.post("/api/start", json={"label": "through the loop"}))
        rid = started["db_run_id"]
        out = ok(c.patch(f"/api/runs/{rid}", json={"notes": "while recording"}))
        assert out["label"] == "through the loop" and out["notes"] == "while recording"
        ok(c.post("/api/stop"))
    srv.restart()
    assert cli_main(["presets", "list", *url]) == 0
    listing = capsys.readouterr().out
    assert "mine" in listing and "user" in listing and "paper" in listing and "built-in" in listing
    with srv.client() as c:
        names = [p["name"] for p in ok(c.get("/api/controller/presets"))["presets"]]
        assert names == [*PRESETS, "mine", "cur"]
        assert ok(c.put("/api/controller", json={"preset": "mine"}))["k_sw"] == 0.3
        run = next(r for r in ok(c.get("/api/runs"))["runs"] if r["id"] == rid)
        assert (run["label"], run["notes"], run["preset"]) == (
            "through the loop",
            "while recording",
            "mine",
        )
    assert cli_main(["presets", "delete", "cur", *url]) == 0
    assert cli_main(["presets", "delete", "cur", *url]) == 1
    db = Path(srv.env["PAM_DB"])
    assert json.loads(presets_path(db).read_text())["presets"][0]["name"] == "mine"
    # `runs list` shows the label, the preset and the key gains.
    capsys.readouterr()
    assert cli_main(["runs", "list", "--db", str(db)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.strip().startswith(str(rid)))
    assert "through the loop" in line and "mine" in line and "k_sw=0.3" in line
    con = sqlite3.connect(db)
    assert con.execute("SELECT label FROM runs WHERE id=?", (rid,)).fetchone() == (
        "through the loop",
    )
    con.close()


def test_a_live_experiment_may_name_a_user_preset(ac: AppClient, tmp_path: Path) -> None:
    c = ac.client
    ok(c.post("/api/controller/presets", json={"name": "mine", "controller": MINE}), 201)
    body = {
        "controller": {"preset": "mine"},
        "reference": {"kind": "constant", "amplitude_deg": 5.0},
        "duration_s": 0.5,
        "events": [],
    }
    ok(c.post("/api/experiments", json=body))
    ac.step(3)
    ctl = ok(c.get("/api/controller"))
    assert {k: ctl[k] for k in ("k_sw", "alpha", "phi", "mode")} == {
        k: MINE[k] for k in ("k_sw", "alpha", "phi", "mode")
    }
    ac.step(200)
    bad = {**body, "controller": {"preset": "nobody"}}
    e = err(c.post("/api/experiments", json=bad), 422)
    assert "controller.preset" in e["message"] and "mine" in e["message"]
    (tmp_path / "runs.presets.json").write_text("not json")
    e = err(c.post("/api/experiments", json=body), 422)
    assert "controller.preset" in e["message"] and "presets file" in e["message"]


def test_presets_save_reads_its_body_file_with_the_servers_bounds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import os

    from test_file_reads import DEEP, bounded

    url = ["--url", "http://127.0.0.1:9"]  # refused before any request
    fifo = tmp_path / "body.json"
    os.mkfifo(fifo)
    save = ["presets", "save", "x", "--body", str(fifo), *url]
    assert bounded(lambda: cli_main(save), fifo) == 2
    err_out = capsys.readouterr().err
    assert f"argument --body: --body file {fifo} is a FIFO" in err_out
    deep = tmp_path / "deep.json"
    deep.write_text(DEEP)
    assert cli_main(["presets", "save", "x", "--body", str(deep), *url]) == 2
    assert "nests deeper than 32 levels" in capsys.readouterr().err
    big = tmp_path / "big.json"
    big.write_text(json.dumps({**MINE, "pad": "x" * (1 << 20)}))
    assert cli_main(["presets", "save", "x", "--body", str(big), *url]) == 2
    assert "at most 1048576 bytes are read" in capsys.readouterr().err
