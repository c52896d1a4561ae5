"""Run time and an unchanged reference on a real server (acceptance 2 of issue 14).

A run started at any server time starts at t = 0 with r at its phase 0 (r = offset_deg with the
start ramp off), and re-sending the reference in force mid-run changes nothing: the reply says
``changed: false``, no event, and every sample's r is the reference's own r(t) on the run's clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from conftest import LiveServer, wait_until

SINE = {"kind": "pure_sine", "amplitude_deg": 10.0, "freq_hz": 0.5, "offset_deg": 5.0}


def test_runs_start_at_phase_0_and_a_re_sent_reference_changes_nothing(
    live_server_factory: Callable[..., LiveServer],
) -> None:
    srv = live_server_factory("--plant", "arx", env={"PAM_START_RAMP_S": "0"})
    with srv.client() as c:
        assert c.put("/api/reference", json=SINE).status_code == 200
        for idle in (37, 411):  # two starts at different server times
            k_now = c.get("/api/status").json()["k"]
            assert wait_until(lambda k=k_now, n=idle: c.get("/api/status").json()["k"] >= k + n)
            k0 = c.post("/api/start").json()["k"]
            assert wait_until(lambda k=k0: c.get("/api/status").json()["k"] > k + 300)
            again = c.put("/api/reference", json=SINE).json()
            assert again["changed"] is False
            k_re = again["k"]
            assert wait_until(lambda k=k_re: c.get("/api/status").json()["k"] > k + 300)
            k1 = c.post("/api/stop").json()["k"]
            assert wait_until(lambda k=k1: c.get("/api/samples").json()["k"][-1] > k)
            hist = c.get("/api/samples").json()
            rows = [i for i, k in enumerate(hist["k"]) if k0 <= k < k1]
            assert hist["k"][rows[0]] == k0 and len(rows) == k1 - k0
            assert hist["t"][rows[0]] == 0.0 and hist["ref"][rows[0]] == SINE["offset_deg"]
            for i in rows:  # r(t) of the reference itself on the run's clock, to rounding
                t = hist["t"][i]
                assert t == (hist["k"][i] - k0) * 0.005
                r = SINE["offset_deg"] + SINE["amplitude_deg"] * math.sin(math.pi * t)
                assert abs(hist["ref"][i] - r) < 1e-9, (hist["k"][i], hist["ref"][i], r)
            evs = [e for e in hist["events"] if k0 <= (e.get("k") or -1) < k1]
            assert not [e for e in evs if e["kind"] == "reference"]
