"""``/api/commission`` on a real server (``pam-control serve --plant twin`` on loopback, the loop
in its own process, real time).

The job runs every stage through the loop process (the stage specs cross its codec as data, each
stage's outcome comes back through its handle) and ends ``done`` and ready; each stage that drove
the joint is a recorded run with a trace. The stage lengths are the shorter ones
``CommissionSettings`` has (identification 10 s, verification 5 s, small amplitude 4 s): the
whole sequence is then about 46 s of ticks instead of 100.
"""

from __future__ import annotations

from typing import Any

from conftest import LiveServer, wait_until

from pam_control.commissioning.sequence import STAGES

WAIT_S = 240.0  # bound on waiting for the job to end (a loaded 2-CPU machine); not a timing
SHORT: dict[str, Any] = {"ident_s": 10.0, "verify_s": 5.0, "small_s": 4.0}


def test_commissioning_runs_through_the_loop_process(live_server_factory: Any) -> None:
    srv: LiveServer = live_server_factory("--plant", "twin")
    with srv.client() as c:
        r = c.post("/api/commission", json={**SHORT, "save": False})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        r = c.post("/api/commission", json=SHORT)
        assert r.status_code == 409  # one at a time
        seen: dict[str, Any] = {}

        def ended() -> bool:
            v = c.get(f"/api/commission/{job_id}").json()
            seen["v"] = v
            return bool(v["state"] != "running")

        assert wait_until(ended, WAIT_S), seen.get("v", {}).get("stage")
        v = seen["v"]
        assert v["state"] == "done", v["error"]
        res = v["result"]
        assert res["ok"] is True and res["sign"] == "normal", v["stages"][-1]["message"]
        assert [s["name"] for s in v["stages"]] == list(STAGES)
        for st in v["stages"]:
            if st["name"] == "design":
                continue
            assert isinstance(st["run_id"], int), st["name"]
            assert 0 < len(st["trace"]["t"]) <= 400, st["name"]
            run = c.get(f"/api/runs/{st['run_id']}").json()
            assert run["label"].startswith("commission:")
        m = res["model"]
        assert m["b"][0] > 0.0 and m["b"][1] > 0.0 and 15.0 < m["K"] < 40.0
        st = c.get("/api/status").json()
        assert st["state"] == "stopped" and st["safety"]["active"]["mode"] == "hold"
        r = c.post(f"/api/commission/{job_id}/apply")
        assert r.status_code == 200, r.text
        st = c.get("/api/status").json()
        assert st["model"]["a"] == m["a"] and st["model"]["source"] == "commissioning"


def test_estop_and_cancel_end_a_job_through_the_loop_process(live_server_factory: Any) -> None:
    srv: LiveServer = live_server_factory("--plant", "twin")
    with srv.client() as c:

        def view(job_id: str) -> dict[str, Any]:
            v: dict[str, Any] = c.get(f"/api/commission/{job_id}").json()
            return v

        job_id = c.post("/api/commission", json={**SHORT, "save": False}).json()["id"]
        assert wait_until(lambda: view(job_id)["stage"] == "polarity", WAIT_S)
        assert c.post("/api/estop").status_code == 200
        assert wait_until(lambda: view(job_id)["state"] != "running", WAIT_S)
        v = view(job_id)
        assert v["state"] == "failed" and v["error"] == "e-stop"
        assert v["stages"][-1]["name"] == "polarity" and "e-stop" in v["stages"][-1]["message"]
        st = c.get("/api/status").json()
        assert st["state"] == "safe" and any(a["source"] == "estop" for a in st["alarms"])

        job_id = c.post("/api/commission", json={**SHORT, "save": False}).json()["id"]
        assert wait_until(lambda: view(job_id)["stage"] == "sensor", WAIT_S)
        r = c.post(f"/api/commission/{job_id}/cancel")
        assert r.status_code == 200
        assert wait_until(lambda: view(job_id)["state"] != "running", WAIT_S)
        v = view(job_id)
        assert v["state"] == "cancelled" and "cancelled" in v["stages"][-1]["message"]
        st = c.get("/api/status").json()
        assert st["state"] == "stopped"
        active = st["safety"]["active"]
        assert active["mode"] == "hold" and active["u_start"] == v["window"]["bias_v"]
