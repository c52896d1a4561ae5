"""``POST /api/runs/{id}/replay`` on a live twin server (server/api/routers/replay.py).

A real ``pam-control serve`` (uvicorn on 127.0.0.1, the twin at 200 Hz, recording to a temp
database) records a short run with a load step; the route's reply is checked against
:func:`pam_control.replay.replay_run` run here in-process on the same database file (the twin is
deterministic for a seed, so the two must agree exactly), its ``recorded`` columns against the
run's samples over ``GET /api/runs/{id}/samples``, and its metrics against numpy on the two
full-resolution traces. Then the refusals: 404 for no run, 422 naming the field for a bad body
and for a run that cannot be replayed (an identification run), 409 while a replay runs -- which
also shows the server answering its other routes meanwhile.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import LiveServer, wait_until

from pam_control.replay import replay_run
from pam_control.runs.data import load_run_trace


def _ok(r: httpx.Response) -> Any:
    assert r.status_code < 300, (r.request.method, r.request.url, r.status_code, r.text)
    return r.json() if r.content else None


def _ticks(c: httpx.Client, n: int) -> int:
    """Wait for the loop to run ``n`` more ticks; the k reached."""
    k0 = int(c.get("/api/status").json()["k"])
    box = [k0]

    def ran() -> bool:
        box[0] = int(c.get("/api/status").json()["k"])
        return box[0] >= k0 + n

    assert wait_until(ran, 60.0), f"the loop did not run {n} ticks"
    return box[0]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[LiveServer, Path]]:
    db = tmp_path_factory.mktemp("replay-api") / "runs.db"
    srv = LiveServer(args=["--plant", "twin"], env={"PAM_DB": str(db)}).start()
    yield srv, db
    srv.stop()


@pytest.fixture(scope="module")
def recorded(server: tuple[LiveServer, Path]) -> dict[str, Any]:
    """A run of about 600 ticks: the hardware preset on a sine, 2 kg from about tick 300."""
    srv, _db = server
    with srv.client() as c:
        _ok(c.put("/api/controller", json={"preset": "hardware"}))
        _ok(
            c.put(
                "/api/reference", json={"kind": "pure_sine", "amplitude_deg": 12.0, "freq_hz": 0.5}
            )
        )
        k0 = _ok(c.post("/api/start"))["k"]
        _ticks(c, 300)
        kl = _ok(c.post("/api/load", json={"mass_kg": 2.0}))["k"]
        _ticks(c, 300)
        k1 = _ok(c.post("/api/stop"))["k"]
        rid = _ok(c.get("/api/runs?limit=1"))["runs"][0]["id"]
        box: dict[str, Any] = {}

        def stored() -> bool:
            box["run"] = _ok(c.get(f"/api/runs/{rid}"))
            return box["run"]["ended"] == "stopped" and box["run"]["ticks"] == k1 - k0

        assert wait_until(stored, 30.0), box
        _ok(c.post("/api/load", json={"mass_kg": 0.0}))
    return {"id": rid, "k0": k0, "k_load": kl, "k1": k1, "run": box["run"]}


def _client(srv: LiveServer, timeout_s: float) -> httpx.Client:
    return httpx.Client(base_url=srv.base_url, headers=srv.headers(), timeout=timeout_s)


def _nan(v: list[float | None]) -> np.ndarray:
    return np.array([math.nan if x is None else x for x in v], dtype=float)


def test_replay_over_rest_equals_the_replay_in_process(
    server: tuple[LiveServer, Path], recorded: dict[str, Any]
) -> None:
    srv, db = server
    rid, k0 = recorded["id"], recorded["k0"]
    with _client(srv, 60.0) as c:
        rep = _ok(c.post(f"/api/runs/{rid}/replay", json={"max_points": 100}))
        # recorded by this server, read back independently over the samples route
        ticks = recorded["run"]["ticks"]
        step = math.ceil(ticks / 100)
        q = f"/api/runs/{rid}/samples?limit=100000&step={step}&columns=theta,e,u"
        samples = _ok(c.get(q))
    assert rep["ticks"] == ticks and rep["step"] == step
    assert rep["points"] == len(rep["columns"]["t"]) == math.ceil(ticks / step) <= 100
    assert rep["plant"] == "twin" and rep["seed"] == 0
    # the same replay, in this process, on the same database file
    res = replay_run(db, rid, plant="twin", seed=0)
    for col in ("k", "t", "ref", "theta", "e", "u", "load_kg"):
        np.testing.assert_array_equal(_nan(rep["columns"][col]), res.trace[col][::step], col)
    for col in ("theta", "e", "u"):
        np.testing.assert_array_equal(_nan(rep["recorded"][col]), _nan(samples[col]), col)
    assert rep["columns"]["k"] == samples["k"]  # the run's own ticks
    # the load event lands at its recorded tick, in the replay's own load column
    assert [(e["kind"], e["run_tick"]) for e in rep["applied"]] == [
        ("load", recorded["k_load"] - k0)
    ]
    load = np.asarray(res.trace["load_kg"])
    assert (np.flatnonzero(np.diff(load)) + 1).tolist() == [recorded["k_load"] - k0]
    # metrics over every tick, by numpy on the two full traces (the rig's read from the file)
    rig = load_run_trace(str(db), rid)
    d = res.trace.theta - rig.theta
    m = rep["metrics"]
    assert m["ticks"] == ticks
    assert m["theta_rmse_deg"] == pytest.approx(float(np.sqrt(np.mean(d * d))), rel=1e-12)
    assert m["theta_max_abs_deg"] == pytest.approx(float(np.max(np.abs(d))), rel=1e-12)
    assert m["sim_rmse_deg"] == pytest.approx(float(np.sqrt(np.mean(res.trace.e**2))), rel=1e-12)
    assert m["rig_rmse_deg"] == pytest.approx(float(np.sqrt(np.mean(rig.e**2))), rel=1e-12)
    assert m["rig_rmse_deg"] == pytest.approx(recorded["run"]["rmse_deg"], rel=1e-9)
    du = res.trace.u - rig.u
    assert m["u_rmse_v"] == pytest.approx(float(np.sqrt(np.mean(du * du))), rel=1e-12)
    print(
        f"\nreplay of run {rid} ({ticks} ticks) on the twin: theta sim-rig RMSE "
        f"{m['theta_rmse_deg']:.4f} deg (max {m['theta_max_abs_deg']:.3f}); tracking RMSE sim "
        f"{m['sim_rmse_deg']:.3f} vs rig {m['rig_rmse_deg']:.3f} deg"
    )
    # the twin replays the twin: within its noise (tests/test_replay.py's bound)
    assert m["theta_rmse_deg"] < 0.25


def test_another_seed_noise_and_plant(
    server: tuple[LiveServer, Path], recorded: dict[str, Any]
) -> None:
    srv, db = server
    rid = recorded["id"]
    body = {"plant": "arx", "seed": 7, "noise_std_deg": 0.0, "settle_s": 0.5, "max_points": 5000}
    with _client(srv, 60.0) as c:
        rep = _ok(c.post(f"/api/runs/{rid}/replay", json=body))
    assert rep["step"] == 1 and rep["plant"] == "arx" and rep["noise_std_deg"] == 0.0
    res = replay_run(db, rid, plant="arx", seed=7, settle_s=0.5, noise_std_deg=0.0)
    np.testing.assert_array_equal(_nan(rep["columns"]["theta"]), res.trace.theta)
    assert rep["params"]["noise_std_deg"] == 0.0


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"plant": "moon"}, "plant"),
        ({"max_points": 5}, "max_points"),
        ({"max_points": 10**9}, "max_points"),
        ({"seed": -1}, "seed"),
        ({"settle_s": 61}, "settle_s"),
        ({"noise_std_deg": 11.0}, "noise_std_deg"),
        ({"speed": 2}, "speed"),
    ],
)
def test_bad_bodies_are_422_naming_the_field(
    server: tuple[LiveServer, Path], recorded: dict[str, Any], body: dict[str, Any], field: str
) -> None:
    srv, _db = server
    with srv.client() as c:
        r = c.post(f"/api/runs/{recorded['id']}/replay", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["message"].startswith(f"{field}: "), r.json()


def test_no_such_run_is_404(server: tuple[LiveServer, Path], recorded: dict[str, Any]) -> None:
    srv, _db = server
    with srv.client() as c:
        r = c.post("/api/runs/999999/replay", json={})
        assert r.status_code == 404 and r.json()["message"] == "run 999999 not found"
        assert c.post("/api/runs/0/replay").status_code == 422  # the path's bound


def test_an_identification_run_cannot_be_replayed(server: tuple[LiveServer, Path]) -> None:
    srv, _db = server
    with _client(srv, 60.0) as c:
        job = _ok(c.post("/api/identify", json={"duration_s": 2.0, "wait": True}))
        rid = job["run_id"]
        r = c.post(f"/api/runs/{rid}/replay")
    assert r.status_code == 422, r.text
    assert r.json()["message"] == f"run_id: run {rid} is open loop (an identification run): no law"


def test_the_server_keeps_serving_while_a_replay_runs(
    server: tuple[LiveServer, Path], recorded: dict[str, Any]
) -> None:
    # A replay with a 60 s settle (12 000 ticks more on the twin) in a thread; meanwhile a
    # replay of a run that does not exist answers 409 (one at a time) instead of 404, and
    # between two such 409s /api/status answers.
    srv, _db = server
    rid = recorded["id"]
    done: dict[str, Any] = {}

    def long_replay() -> None:
        with _client(srv, 120.0) as c:
            while True:  # our own probe below may hold the lock for an instant
                r = c.post(f"/api/runs/{rid}/replay", json={"settle_s": 60.0, "max_points": 10})
                if r.status_code != 409:
                    done["status"] = r.status_code
                    return

    th = threading.Thread(target=long_replay)
    th.start()
    answered: list[int] = []
    try:
        with srv.client() as c:
            while th.is_alive() and len(answered) < 3:
                if c.post("/api/runs/999999/replay").status_code != 409:
                    continue
                status = c.get("/api/status").status_code
                if c.post("/api/runs/999999/replay").status_code == 409:
                    answered.append(status)  # between two 409s: while the replay ran
    finally:
        th.join(120.0)
    assert done.get("status") == 200
    assert answered and set(answered) == {200}, answered
