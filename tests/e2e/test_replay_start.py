"""A replay starts where the run started (issue 23: "past runs shown as they were").

A real twin server records a run that starts away from rest: 5 kg on the joint, held at +10 deg
by a first run (the valves keep their command after Stop), then a second run on a sine around
that angle. Replayed on the twin with the default ``start="recorded"``, the simulated angle
follows the recorded one within twice the sensor noise; replayed from rest (the old way, the
joint sagging under the load to about -15 deg first), it does not, which is the defect the
issue measured (2.69 deg RMSE, 24.1 deg max).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import LiveServer, wait_until

from pam_control.replay import replay_run
from pam_control.runs.data import load_run_trace

NOISE_DEG = 0.05  # the twin's potentiometer noise (1 sigma), its default


def _ok(r: httpx.Response) -> Any:
    assert r.status_code < 300, (r.request.method, r.request.url, r.status_code, r.text)
    return r.json()


def _ticks(c: httpx.Client, n: int) -> None:
    k0 = int(c.get("/api/status").json()["k"])
    assert wait_until(lambda: int(c.get("/api/status").json()["k"]) >= k0 + n, 60.0)


@pytest.fixture(scope="module")
def away_from_rest(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, int]]:
    db = tmp_path_factory.mktemp("replay-start") / "runs.db"
    srv = LiveServer(args=["--plant", "twin"], env={"PAM_DB": str(db)}).start()
    try:
        with srv.client() as c:
            _ok(c.put("/api/controller", json={"preset": "hardware"}))
            _ok(c.post("/api/load", json={"mass_kg": 5.0}))
            _ok(c.put("/api/reference", json={"kind": "constant", "offset_deg": 10.0}))
            _ok(c.post("/api/start"))
            _ticks(c, 600)
            _ok(c.post("/api/stop"))  # held at +10 deg: the valves keep their command
            _ok(
                c.put(
                    "/api/reference",
                    json={"kind": "pure_sine", "amplitude_deg": 5.0, "freq_hz": 0.5,
                          "offset_deg": 10.0},
                )
            )  # fmt: skip
            _ok(c.post("/api/start"))
            _ticks(c, 800)
            k1 = _ok(c.post("/api/stop"))["k"]
            rid = _ok(c.get("/api/runs?limit=1"))["runs"][0]["id"]
            assert wait_until(lambda: _ok(c.get(f"/api/runs/{rid}"))["ended"] == "stopped", 30.0), (
                k1
            )
        yield db, rid
    finally:
        srv.stop()


def test_the_run_started_away_from_rest(away_from_rest: tuple[Path, int]) -> None:
    db, rid = away_from_rest
    rec = load_run_trace(str(db), rid)
    assert rec.theta[0] > 7.0, rec.theta[0]  # held near +10 deg, not at the loaded rest
    assert rec.params["settings"]["load_kg"] == 5.0


def test_a_replay_from_the_recorded_start_follows_within_twice_the_noise(
    away_from_rest: tuple[Path, int],
) -> None:
    db, rid = away_from_rest
    res = replay_run(db, rid, plant="twin")
    rec = load_run_trace(str(db), rid)
    d = np.asarray(res.trace.theta) - np.asarray(rec.theta)
    rmse = float(np.sqrt(np.mean(d**2)))  # independent of _compare: numpy on the two traces
    assert rmse == pytest.approx(res.comparison["theta_rmse_deg"], rel=1e-9)
    print(f"recorded start: theta sim - rig RMSE {rmse:.4f} deg, max {np.max(np.abs(d)):.3f} deg")
    assert rmse <= 2 * NOISE_DEG, (rmse, float(np.max(np.abs(d))))
    assert res.trace.params["start"] == "recorded"
    assert res.trace.params["theta_start_deg"] == float(rec.theta[0])


def test_a_replay_from_rest_shows_the_start_up_transient(away_from_rest: tuple[Path, int]) -> None:
    db, rid = away_from_rest
    res = replay_run(db, rid, plant="twin", start="rest")
    c = res.comparison
    print(f"from rest: RMSE {c['theta_rmse_deg']:.3f} deg, max {c['theta_max_abs_deg']:.2f} deg")
    assert res.comparison["theta_rmse_deg"] > 10 * NOISE_DEG
    assert res.comparison["theta_max_abs_deg"] > 5.0


def test_start_is_checked() -> None:
    from pam_control.replay import ReplayError

    with pytest.raises(ReplayError, match="start must be"):
        replay_run(None, 1, start="somewhere")
