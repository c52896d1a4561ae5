"""``pam-control simulate --from-run``: a run recorded on the live twin, replayed offline.

A real server (uvicorn on 127.0.0.1, the twin) records a short run with a load step and a gain
change; the replay runs the same ticks on a fresh twin through the same tick function. The twin
is deterministic but for its potentiometer noise (0.05 deg, then 12-bit quantisation), whose
stream the live server had already drawn from while it idled, so the replay sees another
realisation: theta can agree only within what that noise does through the closed loop.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from pam_control.cli import main
from pam_control.replay import RecordedReference, replay_run
from pam_control.simulate import Trace

#: theta of the replay vs the recording, RMS over the run (deg). The noise is 0.05 deg RMS on
#: each side (independent realisations: sqrt(2) * 0.05 = 0.07 deg in the measured angle alone),
#: and the law feeds it back into the joint; 0.25 deg is 3.5 times the measurement's share.
THETA_RMSE_TOL_DEG = 0.25


def _wait_ticks(c: httpx.Client, n: int) -> int:
    """Poll /api/status until the loop has run ``n`` more ticks (the loop runs in real time)."""
    k0 = int(c.get("/api/status").json()["k"])
    deadline = time.monotonic() + 60.0  # a bound for a loaded machine, not a timing
    while time.monotonic() < deadline:
        k = int(c.get("/api/status").json()["k"])
        if k >= k0 + n:
            return k
        time.sleep(0.05)
    raise AssertionError(f"the loop did not run {n} ticks in 60 s")


def _ok(r: httpx.Response) -> Any:
    assert r.status_code < 300, (r.request.method, r.request.url, r.status_code, r.text)
    return r.json() if r.content else None


@pytest.fixture
def recorded_run(live_server_factory: Any, tmp_path: Path) -> tuple[Path, dict[str, Any]]:
    db = tmp_path / "twin.db"
    srv = live_server_factory("--plant", "twin", env={"PAM_DB": str(db)})
    with httpx.Client(base_url=srv.base_url, timeout=30.0) as c:
        _ok(c.put("/api/controller", json={"preset": "hardware"}))
        ref = {"kind": "pure_sine", "amplitude_deg": 15.0, "freq_hz": 0.5}
        _ok(c.put("/api/reference", json=ref))
        k0 = _ok(c.post("/api/start"))["k"]
        _wait_ticks(c, 300)
        kl = _ok(c.post("/api/load", json={"mass_kg": 3.0}))["k"]
        _wait_ticks(c, 200)
        kc = _ok(c.patch("/api/controller", json={"lam": 12.0}))["k"]
        _wait_ticks(c, 200)
        k1 = _ok(c.post("/api/stop"))["k"]
        rid = _ok(c.get("/api/runs"))["runs"][0]["id"]
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:  # the writer commits within 100 ms of the stop
            run = _ok(c.get(f"/api/runs/{rid}"))
            if run["ended"] == "stopped" and run["ticks"] == k1 - k0:
                break
            time.sleep(0.05)
    srv.stop()
    return db, {"id": rid, "k0": k0, "k_load": kl, "k_ctrl": kc, "k1": k1, "run": run}


def test_replay_on_the_twin_agrees_within_the_noise(
    recorded_run: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db, info = recorded_run
    rid, k0 = info["id"], info["k0"]
    out = tmp_path / "replay.csv"
    argv = ["simulate", "--from-run", str(rid), "--db", str(db), "--plant", "twin"]
    assert main([*argv, "--out", str(out)]) == 0
    line = capsys.readouterr().out.strip()
    print("\n" + line)
    assert line.startswith(f"replayed run {rid} ({info['k1'] - k0} ticks, 2 events) on twin")
    rep = Trace.from_csv(out)
    res = replay_run(db, rid, plant="twin")
    rec = res.recorded
    np.testing.assert_array_equal(rep.k, rec.k)  # the run's own ticks
    np.testing.assert_array_equal(rep.ref, rec.ref)  # the recorded reference, replayed
    # the events land at the same run ticks
    got = [(e["kind"], e["run_tick"]) for e in res.applied]
    assert got == [("load", info["k_load"] - k0), ("controller", info["k_ctrl"] - k0)]
    for col in (rep.load_kg, rec.load_kg):
        steps = np.flatnonzero(np.diff(col)) + 1
        assert steps.tolist() == [info["k_load"] - k0]
    c = res.comparison
    print(
        f"theta RMSE replay vs recorded {c['theta_rmse_deg']:.4f} deg (max "
        f"{c['theta_max_abs_deg']:.3f}), u {c['u_rmse_v']:.4f} V; tracking RMSE "
        f"{c['rmse_deg']:.3f} vs {c['recorded_rmse_deg']:.3f} deg"
    )
    assert c["theta_rmse_deg"] < THETA_RMSE_TOL_DEG
    assert math.isclose(c["rmse_deg"], c["recorded_rmse_deg"], rel_tol=0.25, abs_tol=0.1)
    assert np.sqrt(np.mean((rep.theta - rec.theta) ** 2)) == pytest.approx(c["theta_rmse_deg"])
    # JSON, like simulate's trace
    js = tmp_path / "replay.json"
    assert main([*argv, "--out", str(js)]) == 0
    body = json.loads(js.read_text())
    assert body["params"]["replay_of"] == rid
    assert body["columns"]["theta"] == pytest.approx(rep.theta.tolist())


def test_replay_refuses_what_it_cannot_replay(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["simulate", "--from-run", "7", "--db", str(tmp_path / "none.db"), "--out", "x.csv"]
    assert main(argv) == 2
    assert "argument --db: no run database" in capsys.readouterr().err


def test_recorded_reference_holds_its_ends_and_interpolates() -> None:
    r = RecordedReference(np.array([1.0, 2.0, math.nan, 4.0]), 0.005)
    assert [r.value(t) for t in (-0.01, 0.0, 0.005, 0.010, 0.015, 1.0)] == [1, 1, 2, 2, 4, 4]
    assert r.value(0.0025) == pytest.approx(1.5)
