"""An experiment puts back what it changed when it ends (issue 23's leftovers).

Before: after "ended: done" the experiment's 2 kg load and its gain change stayed in force, and
its controller and reference too. Now the controller (and its preset), the reference and a
simulated plant's load from before the experiment are restored when its run ends, by done or by
E-STOP, as events after the run's end; the experiment's status says what was put back.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from conftest import AppClient

BODY: dict[str, Any] = {
    "controller": {"preset": "hardware"},
    "reference": {"kind": "pure_sine", "amplitude_deg": 5, "freq_hz": 0.5},
    "duration_s": 1.0,
    "events": [{"t": 0.2, "load": {"mass_kg": 2.0}}, {"t": 0.4, "controller": {"lam": 8}}],
}


def _before(ac: AppClient) -> dict[str, Any]:
    c = ac.client
    assert c.put("/api/controller", json={"preset": "baseline"}).status_code == 200
    ref = {"kind": "step", "amplitude_deg": 7.0, "freq_hz": 0.1, "offset_deg": 0.0}
    assert c.put("/api/reference", json=ref).status_code == 200
    assert c.post("/api/load", json={"mass_kg": 0.5}).status_code == 200
    ac.step(2)
    return {
        "controller": c.get("/api/controller").json(),
        "reference": c.get("/api/reference").json(),
        "load": c.get("/api/load").json()["mass_kg"],
    }


@pytest.mark.parametrize("end", ["done", "estop"])
def test_an_ended_experiment_puts_back_the_controller_reference_and_load(
    app_client_factory: Callable[..., AppClient], end: str
) -> None:
    ac = app_client_factory(plant="twin")
    c = ac.client
    before = _before(ac)
    r = c.post("/api/experiments", json=BODY)
    assert r.status_code == 200, r.text
    if end == "done":
        ac.step(260)  # 1 s and a margin: the run ends by itself
    else:
        ac.step(120)  # past both events
        assert c.get("/api/load").json()["mass_kg"] == 2.0
        assert c.post("/api/estop").status_code == 200
        ac.step(2)
    cur = c.get("/api/experiments/current").json()["experiment"]
    assert cur["state"] == "ended" and cur["ended"] == end, cur
    assert c.get("/api/controller").json() == before["controller"]
    assert c.get("/api/reference").json() == before["reference"]
    assert c.get("/api/load").json()["mass_kg"] == before["load"]
    restored = cur["restored"]
    assert restored["load_kg"] == 0.5 and "error" not in restored
    assert restored["controller"]["type"] == before["controller"]["type"]
