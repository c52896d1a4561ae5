"""``/api/commission``: the commissioning sequence as a job of the live server (issue 21).

The app runs in process with manual ticks; the test steps the loop only while a stage drives it
(:attr:`LoopService.stage_active`), so no tick happens between two stages -- exactly as offline,
where one stage follows the other on the next tick. So the job on the twin must give *exactly*
the figures :func:`run_commissioning` gives offline on the same plant and seed: the proof that
one tick function (and one set of stage drivers) serves both.
"""

from __future__ import annotations

import time
from typing import Any

import pytest
from conftest import AppClient

from pam_control.commissioning.sequence import STAGES, CommissionSettings, run_commissioning
from pam_control.plants.registry import make_plant
from pam_control.plants.rigfaults import InvertTheta
from pam_control.references import Reference
from server.jsonenc import clean

#: Wall-clock bound of one job in these tests (s): a hang fails, it is no timing assertion.
LIMIT_S = 300.0


class _Listen:
    """Every sample's (k, theta) and every event the loop emits while listening."""

    def __init__(self) -> None:
        self.theta: list[tuple[int, float]] = []
        self.events: list[dict[str, Any]] = []

    def on_samples(self, samples: list[Any]) -> None:
        self.theta.extend((s.k, s.theta) for s in samples)

    def on_event(self, event: Any) -> None:
        self.events.append(dict(event))


def _job(ac: AppClient, job_id: str) -> Any:
    return ac.app.state.commission.get(job_id)


def _drive(
    ac: AppClient, job_id: str, until: Any = None, limit_s: float = LIMIT_S
) -> dict[str, Any]:
    """Step the loop while a stage drives it (one tick at a time), until the job ends or
    ``until(job, svc)`` is true; the job's view."""
    svc = ac.service
    job = _job(ac, job_id)
    t0 = time.monotonic()
    n = 0
    while job.state == "running" and time.monotonic() - t0 < limit_s:
        if until is not None and until(job, svc):
            break
        if svc.stage_active is not None:
            svc.step(1)
            n += 1
            if n % 100 == 0:
                ac.pump()
        else:  # the job computes between two stages (a worker thread): no tick meanwhile
            time.sleep(0.0005)
    ac.pump()
    assert time.monotonic() - t0 < limit_s, "the job did not end"
    body: dict[str, Any] = ac.client.get(f"/api/commission/{job_id}").json()
    return body


def _start(ac: AppClient, body: dict[str, Any] | None = None) -> str:
    r = ac.client.post("/api/commission", json=body or {})
    assert r.status_code == 202, r.text
    v = r.json()
    assert v["state"] == "running" and v["stages_planned"] == list(STAGES)
    assert v["progress"] == 0.0 and v["result"] is None and v["ended_at"] is None
    return str(v["id"])


def test_the_job_on_the_twin_gives_exactly_the_offline_figures(
    app_client_factory: Any,
) -> None:
    ac = app_client_factory(plant=make_plant("twin", seed=0), record=True)
    listen = _Listen()
    ac.service.add_listener(listen)
    assert ac.service.k == 0
    # shorter stages than the defaults (the same for both): equality holds at any length
    short = {"ident_s": 10.0, "small_s": 4.0, "verify_s": 5.0}
    job_id = _start(ac, short)
    v = _drive(ac, job_id)
    assert v["state"] == "done" and v["error"] is None, v["error"]
    assert v["progress"] == 1.0 and v["stage"] is None and v["ended_at"] >= v["started_at"]
    live = v["result"]
    assert live["ok"] is True
    offline = run_commissioning(make_plant("twin", seed=0), CommissionSettings(**short))
    offline.pop("traces")
    want = clean(offline)
    for key in ("sign", "dead_time_ms", "model", "controller", "verification", "window"):
        assert live[key] == want[key], key
    assert [s["name"] for s in live["stages"]] == list(STAGES)
    for got, exp in zip(live["stages"], want["stages"], strict=True):
        assert (got["name"], got["ok"], got["message"]) == (exp["name"], exp["ok"], exp["message"])
        assert got["figures"] == exp["figures"], got["name"]
    assert live["profile_data"]["model"] == want["profile_data"]["model"]
    # each stage that drove the joint is a recorded run; the design is computed, not run
    for st in v["stages"]:
        if st["name"] == "design":
            assert st["run_id"] is None and st["trace"]["t"] == []
            continue
        assert isinstance(st["run_id"], int), st["name"]
        tr = st["trace"]
        assert 0 < len(tr["t"]) <= 400 and len(tr["t"]) == len(tr["theta"]) == len(tr["u"])
        assert tr["t"][0] == 0.0
        run = ac.client.get(f"/api/runs/{st['run_id']}").json()
        assert run["label"].startswith("commission:")
    assert set(v["stages"][-1]["run_ids"]) == {
        "verification_small",
        "verification",
        "preset_hardware",
    }
    assert [s["run_id"] for s in live["stages"]] == [s["run_id"] for s in v["stages"]]
    # the profile and its user preset were saved; the loop is at rest, holding the bias
    assert live["saved"] and live["profile_data"]["invert_theta"] is False
    presets = ac.client.get("/api/controller/presets").json()
    assert "rig" in str(presets)
    st = ac.client.get("/api/status").json()
    assert st["state"] == "stopped" and st["safety"]["active"]["mode"] == "hold"
    # the stream saw the job's progress
    com = [e for e in listen.events if e.get("kind") == "commission"]
    assert [e["action"] for e in com] == ["start", *["stage"] * 7, "end"]
    assert [e["stage"] for e in com[1:-1]] == list(STAGES)
    assert com[-1]["ok"] is True and com[-1]["state"] == "done"
    # apply: the designed controller on the identified model
    r = ac.client.post(f"/api/commission/{job_id}/apply")
    assert r.status_code == 200, r.text
    a = r.json()
    assert a["profile"] == "rig" and a["applied"]["invert_theta"] is False
    assert a["applied"]["preset"] == "rig"
    st = ac.client.get("/api/status").json()
    assert st["model"]["a"] == live["model"]["a"] and st["model"]["b"] == live["model"]["b"]
    assert st["model"]["source"] == "commissioning"
    for key, val in live["controller"].items():
        assert st["controller"][key] == val, key
    assert st["preset"] == "rig"


def test_an_inverted_rig_stops_at_polarity_inside_the_window(app_client_factory: Any) -> None:
    ac = app_client_factory(plant=InvertTheta(make_plant("twin", seed=0)))
    listen = _Listen()
    ac.service.add_listener(listen)
    job_id = _start(ac)
    v = _drive(ac, job_id)
    res = v["result"]
    assert v["state"] == "done" and res["ok"] is False
    assert res["failed_stage"] == "polarity" and res["sign"] == "inverted"
    msg = v["stages"][-1]["message"]
    assert "--invert-theta" in msg and "swap the valves" in msg
    assert "polarity" in v["error"]
    assert [s["name"] for s in v["stages"]] == ["link", "sensor", "polarity"]
    w = res["window"]
    assert listen.theta
    assert max(abs(th - w["center_deg"]) for _k, th in listen.theta) < w["half_width_deg"]
    r = ac.client.post(f"/api/commission/{job_id}/apply")
    assert r.status_code == 409 and "not done and ready" in r.json()["detail"]


def test_cancel_mid_stage_holds_the_bias_and_keeps_the_stage_run(
    app_client_factory: Any,
) -> None:
    ac = app_client_factory(plant=make_plant("twin", seed=0), record=True)
    job_id = _start(ac, {"window_deg": 8.0})

    def in_identification(job: Any, svc: Any) -> bool:
        return svc.stage_active == "identification" and svc.k > 7000

    v = _drive(ac, job_id, until=in_identification)
    assert v["state"] == "running" and v["stage"] == "identification"
    assert v["window"]["half_width_deg"] == 8.0
    r = ac.client.post(f"/api/commission/{job_id}/cancel")
    assert r.status_code == 200, r.text
    v = _drive(ac, job_id)
    assert v["state"] == "cancelled" and "cancel" in v["error"]
    assert ac.service.stage_active is None
    last = v["stages"][-1]
    assert last["name"] == "identification" and not last["ok"]
    assert "cancelled" in last["message"]
    assert isinstance(last["run_id"], int)
    run = ac.client.get(f"/api/runs/{last['run_id']}").json()
    assert run["label"] == "commission:identification"
    st = ac.client.get("/api/status").json()
    assert st["state"] == "stopped"
    active = st["safety"]["active"]
    assert active["mode"] == "hold" and active["u_start"] == v["window"]["bias_v"]
    ac.step(50)  # the loop holds the joint where it was
    assert ac.client.get("/api/status").json()["state"] == "stopped"
    r = ac.client.post(f"/api/commission/{job_id}/cancel")
    assert r.status_code == 409


def test_estop_mid_stage_fails_the_job_saying_estop(app_client_factory: Any) -> None:
    ac = app_client_factory(plant=make_plant("twin", seed=0))
    job_id = _start(ac)
    v = _drive(ac, job_id, until=lambda job, svc: svc.stage_active == "dead_time")
    assert v["stage"] == "dead_time"
    ac.step(300)  # well into the pulses
    r = ac.client.post("/api/estop")
    assert r.status_code == 200
    v = _drive(ac, job_id)
    assert v["state"] == "failed" and v["error"] == "e-stop"
    assert v["stages"][-1]["name"] == "dead_time" and "e-stop" in v["stages"][-1]["message"]
    st = ac.client.get("/api/status").json()
    assert st["state"] == "safe" and ac.service.stage_active is None
    assert any(a["source"] == "estop" for a in st["alarms"])


def test_one_job_at_a_time_and_only_from_rest(app_client_factory: Any) -> None:
    ac = app_client_factory(plant=make_plant("twin", seed=0))
    assert ac.client.get("/api/commission/current").status_code == 404
    assert ac.client.get("/api/commission/99").status_code == 404
    # a run in progress
    assert ac.client.post("/api/start").status_code == 200
    r = ac.client.post("/api/commission", json={})
    assert r.status_code == 409 and "a run is in progress" in r.json()["detail"]
    assert ac.client.post("/api/stop").status_code == 200
    # an identification running
    r = ac.client.post("/api/identify", json={"wait": False, "duration_s": 2.0})
    assert r.status_code == 202, r.text
    r = ac.client.post("/api/commission", json={})
    assert r.status_code == 409 and "identification" in r.json()["detail"]
    ac.step(420)
    for _ in range(500):
        if ac.client.get("/api/identify").json()["state"] != "running":
            break
        time.sleep(0.01)
    # a job running: a second one, a start, an open loop are refused
    job_id = _start(ac)
    assert ac.client.get("/api/commission/current").json()["id"] == job_id
    r = ac.client.post("/api/commission", json={})
    assert r.status_code == 409 and f"commissioning job {job_id}" in r.json()["detail"]
    r = ac.client.post("/api/identify", json={"wait": False, "duration_s": 2.0})
    assert r.status_code == 409
    ac.client.post(f"/api/commission/{job_id}/cancel")
    v = _drive(ac, job_id)
    assert v["state"] == "cancelled"


def test_a_running_tune_job_refuses_commissioning(app_client_factory: Any) -> None:
    from server.jobs.tune import TuneJob, TuneJobs

    ac = app_client_factory(plant=make_plant("twin", seed=0))
    jobs = TuneJobs()
    jobs.jobs[7] = TuneJob(7, {}, state="running")  # as if its process were running
    ac.app.state.tune = jobs
    r = ac.client.post("/api/commission", json={})
    assert r.status_code == 409 and "tune job 7" in r.json()["detail"]


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"window_deg": 0.4}, "window_deg"),
        ({"window_deg": 45.5}, "window_deg"),
        ({"du_limit_v": 0.0}, "du_limit_v"),
        ({"du_limit_v": 2.5}, "du_limit_v"),
        ({"profile": "hardware"}, "profile"),
        ({"profile": ""}, "profile"),
        ({"save": "maybe"}, "save"),
        ({"reference": {"kind": "pure_sine", "amplitude_deg": 500.0}}, "amplitude_deg"),
        ({"bogus": 1}, "bogus"),
        ({"tune_budget": -1}, "tune_budget"),
        ({"tune_budget": 401}, "tune_budget"),
    ],
)
def test_bad_input_is_a_422_naming_the_field(
    app_client_factory: Any, body: dict[str, Any], field: str
) -> None:
    ac = app_client_factory(plant=make_plant("twin", seed=0))
    r = ac.client.post("/api/commission", json=body)
    assert r.status_code == 422, r.text
    assert field in r.text
    if field in ("window_deg", "du_limit_v", "tune_budget"):
        bounds = {
            "window_deg": ("0.5", "45"),
            "du_limit_v": ("0.01", "2"),
            "tune_budget": ("0", "400"),
        }[field]
        assert all(b in r.text for b in bounds), r.text
    assert ac.client.get("/api/commission/current").status_code == 404


def test_a_viewer_may_watch_but_not_commission(app_client_factory: Any) -> None:
    op, viewer = "operator-token-123456", "viewer-token-123456"
    ac = app_client_factory(plant=make_plant("twin", seed=0), token=op, viewer_token=viewer)
    r = ac.client.post("/api/commission", json={}, headers={"Authorization": f"Bearer {viewer}"})
    assert r.status_code == 403
    r = ac.client.get("/api/commission/current", headers={"Authorization": f"Bearer {viewer}"})
    assert r.status_code == 404


def test_the_verification_reference_is_the_operators(app_client_factory: Any) -> None:
    ac = app_client_factory(plant=make_plant("twin", seed=0))
    ref = {"kind": "pure_sine", "amplitude_deg": 8.0, "freq_hz": 0.2}
    # the tuner off: the equality test above covers it (in its worker process, as offline)
    r = ac.client.post("/api/commission", json={"reference": ref, "save": False, "tune_budget": 0})
    assert r.status_code == 202
    v = _drive(ac, r.json()["id"])
    assert v["state"] == "done" and v["result"]["ok"], v["error"]
    assert v["request"]["reference"] == Reference(**ref).to_dict()
    assert v["result"]["saved"] is None
    offline = run_commissioning(
        make_plant("twin", seed=0), CommissionSettings(reference=Reference(**ref), tune_budget=0)
    )
    assert v["result"]["verification"] == clean(offline["verification"])


def test_a_server_shutdown_ends_a_running_job_failed(tmp_path: Any) -> None:
    from fastapi.testclient import TestClient

    from server.api.app import create_app
    from server.settings import Settings

    settings = Settings(
        plant="twin", timing="manual", allowed_hosts=["testserver"], db=tmp_path / "r.db",
        record=False, gc_freeze=False,
    )  # fmt: skip
    app = create_app(settings, plant=make_plant("twin", seed=0))
    with TestClient(app, base_url="http://testserver") as c:
        ac = AppClient(c, app)
        job_id = _start(ac)
        _drive(ac, job_id, until=lambda job, svc: svc.stage_active == "sensor")
        ac.step(100)
    job = app.state.commission.get(job_id)
    assert job.state == "failed" and job.error == "server shutdown"
    assert job.ended_at is not None
