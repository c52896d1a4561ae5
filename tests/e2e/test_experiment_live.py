"""An experiment file run live on a real server (uvicorn on 127.0.0.1, the twin, the loop in its
own process) three times in a row, and offline through the same tick function.

The point is the live path, so this waits for real runs (3 x 8.5 s); every assertion is on
ticks and angles, none on a time. The events are at 5.000 s and 8.000 s as in
examples/load-and-gain.toml; the duration is cut from 10 s to 8.5 s (the last event plus 0.5 s)
to keep the test short.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from conftest import wait_until

from pam_control.cli import main as cli_main
from pam_control.experiments import make_plant
from pam_control.scenario import Experiment, run_offline
from server.loop.core import EVENTS_IN_STATUS

if TYPE_CHECKING:
    from conftest import LiveServer

FILE = """\
name = "load-and-gain-short"
duration_s = 8.5
plant = "twin"
start_ramp_s = 1.0

[controller]
preset = "hardware"

[reference]
kind = "pure_sine"
amplitude_deg = 20.0
freq_hz = 0.1

[[events]]
t = 5.0
load = { mass_kg = 5.0 }

[[events]]
t = 8.0
controller = { lam = 10.0 }
"""

#: The twin's potentiometer noise (deg, TwinParams.noise_std_deg).
NOISE_DEG = 0.05


def _ok(r: Any) -> Any:
    assert r.status_code == 200, r.text
    return r.json()


def test_an_experiment_file_live_three_times_lands_on_the_same_ticks_as_offline(
    live_server_factory: Callable[..., LiveServer], tmp_path: Path
) -> None:
    path = tmp_path / "exp.toml"
    path.write_text(FILE)
    srv = live_server_factory("--plant", "twin")
    runs = []
    with srv.client() as c:
        for i in range(3):
            _ok(c.post("/api/reset"))  # the twin back at rest (and its noise reseeded)
            out = tmp_path / f"live-{i}.json"
            code = cli_main(["experiment", str(path), "--server", srv.base_url, "--json", str(out)])
            assert code == 0, srv.log()[-2000:]
            live = json.loads(out.read_text())["live"]
            assert live["ended"] == "done" and live["n_ticks"] == 1700
            run = _ok(c.get(f"/api/runs/{live['db_run_id']}"))
            k0 = run["k_first"]
            assert k0 == live["k_start"] and run["ticks"] == 1700
            ticks = [
                (e["kind"], e["k"] - k0, e["t"])
                for e in run["events"]
                if e["kind"] in ("load", "controller")
            ]
            assert ticks == [("load", 1000, 5.0), ("controller", 1600, 8.0)], ticks
            assert run["settings"]["experiment"]["name"] == "load-and-gain-short"
            cols = _ok(
                c.get(
                    f"/api/runs/{run['id']}/samples",
                    params={"limit": 2000, "columns": "k,t,theta,load_kg"},
                )
            )
            assert cols["t"][0] == 0.0 and cols["k"][0] == k0
            runs.append((ticks, np.array(cols["theta"], float), np.array(cols["load_kg"], float)))

    exp = Experiment.from_toml(path)
    tr, applied = run_offline(exp, make_plant("twin", seed=0))
    assert [(a["kind"], a["k"]) for a in applied] == [("load", 1000), ("controller", 1600)]
    for ticks, theta, load in runs:
        assert [(kind, k) for kind, k, _t in ticks] == [(a["kind"], a["k"]) for a in applied]
        assert np.array_equal(load, tr.load_kg)
        diff = theta - tr.theta
        # Live and offline differ only by the noise the loop read: the idle ticks between the
        # reset (which reseeds the twin's noise) and the start draw from the noise stream, so
        # the live run reads it shifted by that many ticks, and the law answers to it. With no
        # idle tick the two are equal bit for bit (tests/test_run_time.py). Bound: 6 sigma of
        # the difference of two readings (sqrt(2) * 0.05 deg) on any tick, 2 sigma rms.
        # Measured: max 0.337 deg (4 steps of the 12-bit potentiometer), rms 0.080-0.083 deg.
        assert np.max(np.abs(diff)) < 6 * np.sqrt(2) * NOISE_DEG, np.max(np.abs(diff))
        assert np.sqrt(np.mean(diff**2)) < 2 * np.sqrt(2) * NOISE_DEG
        print(
            f"live vs offline theta: max |d| {np.max(np.abs(diff)):.4f} deg, "
            f"rms {np.sqrt(np.mean(diff**2)):.4f} deg"
        )


# -- bounded work at a tick boundary (issue 19, item 2), on a real server ----------------------
#: The loop's bounds (server.loop.core): commands and events executed at one boundary.
BOUNDARY_ITEMS_MAX = 16 + 16


def _post_raw(c: Any, path: str, body: dict[str, Any]) -> Any:
    """POST ``body`` as compact JSON (``\\ud800`` escapes kept as JSON escapes)."""
    raw = json.dumps(body, separators=(",", ":"))
    return c.post(path, content=raw, headers={"content-type": "application/json"})


def _status(c: Any) -> dict[str, Any]:
    return dict(_ok(c.get("/api/status")))


def _wait_k(c: Any, k: int) -> dict[str, Any]:
    assert wait_until(lambda: _status(c)["k"] >= k, 60.0), "the loop did not reach tick k"
    return _status(c)


def _body(events: list[dict[str, Any]], duration_s: float) -> dict[str, Any]:
    return {
        "controller": {"preset": "hardware"},
        "reference": {"kind": "pure_sine", "amplitude_deg": 10.0, "freq_hz": 0.5},
        "duration_s": duration_s,
        "events": events,
    }


def test_the_issues_1900_gain_changes_at_one_tick_are_a_422_naming_events(
    live_server_factory: Callable[..., LiveServer],
) -> None:
    srv = live_server_factory("--plant", "twin")
    with srv.client() as c:
        body = _body([{"k": 10, "controller": {"lam": 10}}] * 1900, 10.0)
        r = _post_raw(c, "/api/experiments", body)
        assert r.status_code == 422, r.text[:300]
        msg = r.json()["message"]
        assert msg.startswith("events: must be at most 16 at one tick"), msg
        assert "1900 events at run tick 10" in msg
        st = _status(c)
        assert st["state"] == "stopped" and st["experiment"] is None  # nothing was applied
        k = st["k"]
        assert _wait_k(c, k + 20)["state"] == "stopped"  # the loop ticks on


def test_1900_gain_changes_16_a_tick_keep_the_loop_ticking_in_order(
    live_server_factory: Callable[..., LiveServer],
) -> None:
    """1900 events, 16 at each of 119 consecutive ticks (the densest valid schedule, 61 KB).

    On 3e7bf41 each of those boundaries redesigned the hardware law's observer 16 times
    (0.85-4 ms each): 14-64 ms a boundary, so the loop skipped 2-12 ticks at each. Now a gain
    change costs ~50 us and a boundary is bounded; the assertion is on the loop's own counters:
    fewer skipped ticks over the whole schedule than there are busy boundaries (one machine
    hiccup per boundary would already be that many), and every event applied in order.
    """
    srv = live_server_factory("--plant", "twin")
    events = [{"k": 20 + i // 16, "controller": {"lam": 9 - (i // 16) % 2}} for i in range(1900)]
    with srv.client() as c:
        r = _post_raw(c, "/api/experiments", _body(events, 1.5))
        exp = _ok(r)
        k0 = exp["k_start"]
        before = _wait_k(c, k0 + 20)  # the schedule begins at run tick 20
        # It ends at run tick 138, the run at 300.
        assert wait_until(lambda: _status(c)["experiment"]["ended"] is not None, 60.0)
        after = _status(c)
        skipped = after["loop"]["ticks_skipped"] - before["loop"]["ticks_skipped"]
        print(
            f"ticks skipped over the schedule: {skipped}; boundary {after['loop'].get('boundary')}"
        )
        assert skipped < 119, skipped
        fig = after["loop"]["boundary"]
        # Up to 16 events at a boundary; fewer where the 1 ms budget cut it on a slow machine.
        assert 1 <= fig["items_max"] <= BOUNDARY_ITEMS_MAX
        done = after["experiment"]
        assert done["ended"] == "done"
        assert done["events_total"] == done["events_applied"] == 1900
        # The status shows a window of the events (the last ones here); the record has all.
        shown = done["events"]
        assert len(shown) == EVENTS_IN_STATUS
        assert [e["index"] for e in shown] == list(range(1900 - EVENTS_IN_STATUS, 1900))
        assert done["events_from"] == 1900 - EVENTS_IN_STATUS
        assert all(e["applied_k"] >= e["k"] for e in shown)
        assert wait_until(
            lambda: _ok(c.get("/api/experiments/current"))["experiment"]["db_run_id"] is not None
        )
        db_id = _ok(c.get("/api/experiments/current"))["experiment"]["db_run_id"]

        def recorded() -> list[dict[str, Any]]:
            run = c.get(f"/api/runs/{db_id}").json()
            return [e for e in run.get("events", []) if e["kind"] == "controller"]

        # The experiment's own controller is set before its run starts: 1900 in the run.
        assert wait_until(lambda: len(recorded()) >= 1900, 30.0)
        evs = recorded()
        assert [e["controller"]["lam"] for e in evs] == [
            float(ev["controller"]["lam"]) for ev in events
        ]
        applied = [e["k"] - k0 for e in evs]
        assert applied == sorted(applied)
        assert applied[-EVENTS_IN_STATUS:] == [e["applied_k"] for e in shown]
        for e, ev in zip(evs, events, strict=True):  # a late one says when it was due
            assert e.get("scheduled_k", e["k"]) == k0 + ev["k"] <= e["k"]
        assert sum(e["k"] > e.get("scheduled_k", e["k"]) for e in evs) == done["events_late"]


def test_an_estop_during_a_dense_experiment_is_applied_at_once(
    live_server_factory: Callable[..., LiveServer],
) -> None:
    """1900 events, 16 at every 8th tick over run ticks 20-964; an e-stop at run tick ~300."""
    srv = live_server_factory("--plant", "twin")
    events = [
        {"k": 20 + 8 * (i // 16), "controller": {"lam": 9 - (i // 16) % 2}} for i in range(1900)
    ]
    with srv.client() as c:
        exp = _ok(_post_raw(c, "/api/experiments", _body(events, 6.0)))
        k0 = exp["k_start"]
        _wait_k(c, k0 + 300)
        stop = _ok(c.post("/api/estop"))
        assert stop["state"] == "safe"
        st = _status(c)
        assert st["state"] == "safe" and st["safe_state"]
        ran = st["experiment"]
        assert ran["ended"] == "estop"
        n_applied = ran["events_applied"]
        assert 16 <= n_applied < 1900  # it landed during the schedule
        # The window shown starts a few before the first pending event: in order, none skipped.
        shown = ran["events"]
        lo = ran["events_from"]
        assert [e["index"] for e in shown] == list(range(lo, lo + len(shown)))
        assert lo < n_applied < lo + len(shown)
        applied = [e["applied_k"] for e in shown]
        assert all(a is not None for a in applied[: n_applied - lo])
        assert all(a is None for a in applied[n_applied - lo :])
        assert stop["k"] - k0 <= max(a for a in applied if a is not None) + 8 + 1
        fig = st["loop"]["boundary"]
        assert fig["items_max"] <= BOUNDARY_ITEMS_MAX
        print(f"e-stop applied at run tick {stop['k'] - k0}, {n_applied} events applied; {fig}")


def test_an_experiment_label_follows_starts_rule_and_a_surrogate_is_a_clear_422(
    live_server_factory: Callable[..., LiveServer],
) -> None:
    srv = live_server_factory("--plant", "twin")
    with srv.client() as c:
        base = _body([], 1.0)
        for label in ("x" * 81, "two\nlines"):
            r = _post_raw(c, "/api/experiments", {**base, "label": label})
            assert r.status_code == 422, r.text[:300]
            assert r.json()["detail"][0]["field"] == "label"
            assert "one line of at most 80 characters" in r.json()["message"]
        for field in ("label", "name", "notes"):
            r = _post_raw(c, "/api/experiments", {**base, field: "a\ud800b"})
            assert r.status_code == 422, r.text[:300]
            body = r.json()
            assert body["detail"][0]["field"] == field, body
            assert "valid Unicode text" in body["message"]
            assert "codec" not in r.text
        r = _post_raw(c, "/api/start", {"label": "a\ud800"})  # was a 500 and a reset connection
        assert r.status_code == 422, r.text[:300]
        assert r.json()["detail"][0]["field"] == "label" and "codec" not in r.text
        assert _status(c)["state"] == "stopped"
        ok = _ok(_post_raw(c, "/api/experiments", {**base, "label": "é" * 80}))
        assert ok["label"] == "é" * 80
