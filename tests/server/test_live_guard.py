"""The live guard in the loop (issue 21): a loop closed the wrong way trips within 0.5 s.

The app in process with manual ticking (k·Ts, no wall clock) on the twin with its potentiometer
wired the other way (``InvertTheta``): Start closes a positive-feedback loop. The guard trips it
to the safe state within 100 ticks (0.5 s), before the true angle has moved 15 deg from rest,
with an alarm that says what it saw, and holds the command in force when the run started. With
the server's sign setting (``invert_theta``) the same rig runs 10 s without a trip, and the
normal twin too.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from conftest import AppClient

from pam_control.plants.registry import make_plant
from pam_control.plants.rigfaults import InvertTheta


def _run(ac: AppClient, ticks: int, chunk: int = 1) -> dict[str, Any]:
    c = ac.client
    assert c.put("/api/controller", json={"preset": "hardware"}).status_code == 200
    r = c.put("/api/reference", json={"kind": "pure_sine", "amplitude_deg": 10, "freq_hz": 0.2})
    assert r.status_code == 200
    ac.step(400)  # at rest (held) for 2 s
    plant = ac.app.state.service.plant
    rest = plant.theta_true
    k0 = c.post("/api/start").json()["k"]
    trip_k = None
    far = 0.0
    for _ in range(ticks // chunk):
        ac.step(chunk)
        far = max(far, abs(plant.theta_true - rest))
        st = c.get("/api/status").json()
        if st["state"] == "safe":
            trip_k = st["k"]
            break
    return {"k0": k0, "trip_k": trip_k, "far": far, "status": c.get("/api/status").json()}


def test_start_on_an_inverted_rig_trips_on_the_live_guard_in_time(
    app_client_factory: Callable[..., AppClient],
) -> None:
    ac = app_client_factory(plant=InvertTheta(make_plant("twin", seed=4)))
    out = _run(ac, 200)
    assert out["trip_k"] is not None, "no trip within 1 s"
    ticks = out["trip_k"] - out["k0"]
    print(f"inverted twin: tripped after {ticks} ticks, true angle {out['far']:.1f} deg from rest")
    assert ticks <= 100  # 0.5 s
    assert out["far"] < 15.0
    alarm = out["status"]["alarms"][-1]
    assert alarm["reason"].startswith("live guard: saturated"), alarm
    assert out["status"]["safety"]["active"]["cause"] == "runaway"
    assert out["status"]["safety"]["active"]["mode"] == "hold"


@pytest.mark.parametrize("inverted", [False, True])
def test_a_rig_the_right_way_round_runs_without_a_trip(
    app_client_factory: Callable[..., AppClient], inverted: bool
) -> None:
    plant = make_plant("twin", seed=4)
    if inverted:  # wired the other way, and fixed by the server's sign setting
        plant = InvertTheta(InvertTheta(plant))
    ac = app_client_factory(plant=plant)
    out = _run(ac, 2000, chunk=50)
    assert out["trip_k"] is None, out["status"]["alarms"]
