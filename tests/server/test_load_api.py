"""``POST /api/load``: a change is one event and one new segment; the same mass changes nothing;
on a real rig the reply says the load is only a label (issue 14, defects b and c).

In process (``app_client_factory``: manual ticking, the run database in a temporary directory).
"""

from __future__ import annotations

from typing import Any

from pam_control.plants.arx import ArxPlant


class LabelOnlyRig(ArxPlant):
    """The ARX plant flagged as hardware: what ``UdpPlant`` says of itself (``simulated`` False)."""

    name = "udp"
    simulated = False


def ok(r: Any) -> Any:
    assert r.status_code == 200, r.text
    return r.json()


def test_the_same_mass_is_a_no_op_with_no_event_and_no_segment(app_client_factory: Any) -> None:
    ac = app_client_factory(record=True)
    c = ac.client
    ok(c.post("/api/start"))
    ac.step(100)
    first = ok(c.post("/api/load", json={"mass_kg": 5.0}))
    assert first["changed"] is True and first["mass_kg"] == 5.0 and first["k"] == 100
    ac.step(100)
    again = ok(c.post("/api/load", json={"mass_kg": 5.0}))
    assert again == {
        "mass_kg": 5.0,
        "k": None,
        "changed": False,
        "simulated": True,
        "note": None,
    }
    ac.step(100)
    ok(c.post("/api/stop"))
    ac.step(5)
    assert ac.app.state.runs.store.flush(10)  # the recorder's writes committed
    run_id = ok(c.get("/api/runs"))["runs"][0]["id"]
    d = ok(c.get(f"/api/runs/{run_id}"))
    loads = [e for e in d["events"] if e["kind"] == "load"]
    assert [(e["k"], e["mass_kg"]) for e in loads] == [(100, 5.0)]
    # two segments: before the load and after it; the repeated POST split nothing
    assert [(s["k_from"], s["k_to"]) for s in d["segments"]] == [(0, 100), (100, 300)]


def test_a_change_back_and_forth_is_two_events(app_client_factory: Any) -> None:
    ac = app_client_factory()
    c = ac.client
    assert ok(c.post("/api/load", json={"mass_kg": 2.0}))["changed"] is True
    ac.step(3)
    assert ok(c.post("/api/load", json={"mass_kg": 0.0}))["changed"] is True
    ac.step(3)
    assert ok(c.post("/api/load", json={"mass_kg": 0.0}))["changed"] is False
    assert ok(c.get("/api/load"))["mass_kg"] == 0.0


def test_a_real_rig_says_the_load_is_a_label_only(app_client_factory: Any) -> None:
    ac = app_client_factory(plant=LabelOnlyRig())
    c = ac.client
    got = ok(c.get("/api/load"))
    assert got["simulated"] is False and "label only" in got["note"]
    r = ok(c.post("/api/load", json={"mass_kg": 4.0}))
    assert r["changed"] is True and r["simulated"] is False
    assert "real rig" in r["note"] and "label only" in r["note"]
    st = ok(c.get("/api/status"))
    assert st["plant_noise_deg"] == 0.0  # the injected plant's own figure


def test_status_reports_the_simulated_plants_noise(app_client_factory: Any) -> None:
    ac = app_client_factory(plant_noise_deg=None)  # the plant's own
    assert ok(ac.client.get("/api/status"))["plant_noise_deg"] == 0.05
    ac = app_client_factory(plant_noise_deg=0.0)
    assert ok(ac.client.get("/api/status"))["plant_noise_deg"] == 0.0
