"""Run time, bumpless reference changes and experiments scheduled in the loop (in process).

Manual ticking throughout (``step(n)``): every tick and event is placed by k, nothing waits on a
clock. The live path on a real server is in tests/test_experiment_live.py.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from pam_control.references import Reference

if TYPE_CHECKING:
    from conftest import AppClient

SINE = {"kind": "pure_sine", "amplitude_deg": 10.0, "freq_hz": 0.5, "offset_deg": 5.0}

BODY: dict[str, Any] = {
    "name": "short",
    "label": "unit",
    "controller": {"preset": "safe"},
    "reference": SINE,
    "duration_s": 0.5,
    "start_ramp_s": 0.0,
    "events": [
        {"t": 0.1, "load": {"mass_kg": 2.0}},
        {"k": 40, "controller": {"k_sw": 0.3}},
        {"t": 0.3, "reference": {"kind": "constant", "amplitude_deg": 0.0, "offset_deg": 3.0}},
    ],
}


def _ok(r: Any, status: int = 200) -> Any:
    assert r.status_code == status, r.text
    return r.json()


def _samples(ac: AppClient, n: int) -> dict[str, Any]:
    return _ok(ac.client.get(f"/api/samples?last={n}"))


# -- run time ---------------------------------------------------------------------------------


@pytest.mark.parametrize("idle", [0, 1, 1783])
def test_a_run_starts_at_t_0_with_the_reference_at_phase_0(
    app_client_factory: Callable[..., AppClient], idle: int
) -> None:
    ac = app_client_factory(start_ramp_s=0.0)
    _ok(ac.client.put("/api/reference", json=SINE))
    ac.step(idle)
    start = _ok(ac.client.post("/api/start"))
    ac.step(50)
    d = _samples(ac, 50)
    assert d["k"][0] == start["k"] == idle
    assert d["t"][0] == 0.0 and d["t"][49] == pytest.approx(49 * 0.005)
    ref = Reference(**SINE)
    assert d["ref"][0] == pytest.approx(5.0)  # the offset: sin(0) whatever the server's k
    assert d["ref"] == pytest.approx([ref.value(t) for t in d["t"]], abs=1e-12)
    ev = [e for e in d["events"] if e["kind"] == "run" and e["action"] == "start"][-1]
    assert ev["k"] == idle and ev["t"] == 0.0 and ev["wall_time"] > 1e9
    st = _ok(ac.client.get("/api/status"))
    assert st["t_origin_k"] == idle and st["t"] == pytest.approx((st["k"] - idle) * 0.005)


def test_with_a_start_ramp_the_run_starts_at_the_measured_angle(
    app_client_factory: Callable[..., AppClient],
) -> None:
    ac = app_client_factory(start_ramp_s=1.0)
    _ok(ac.client.put("/api/reference", json=SINE))
    _ok(ac.client.post("/api/load", json={"mass_kg": 5.0}))  # the joint sags below 0 deg
    ac.step(1777)
    _ok(ac.client.post("/api/start"))
    ac.step(300)
    d = _samples(ac, 300)
    assert d["t"][0] == 0.0
    assert d["ref"][0] == pytest.approx(d["theta"][0], abs=1e-12)
    # no step: per tick at most the quintic's peak rate over the gap plus the sine's own rate
    gap = abs(5.0 - d["theta"][0])
    bound = 1.875 * gap * 0.005 + 2 * math.pi * 0.5 * 10.0 * 0.005
    assert np.max(np.abs(np.diff(d["ref"]))) < bound
    assert d["ref"][250] == pytest.approx(Reference(**SINE).value(d["t"][250]), abs=1e-12)


def test_t_keeps_counting_from_the_last_start_while_stopped(app_client: AppClient) -> None:
    ac = app_client
    ac.step(100)
    k0 = _ok(ac.client.post("/api/start"))["k"]
    ac.step(20)
    _ok(ac.client.post("/api/stop"))
    ac.step(30)
    d = _samples(ac, 50)
    assert d["t"] == pytest.approx([(k - k0) * 0.005 for k in d["k"]])


# -- bumpless references ----------------------------------------------------------------------


def _run_with(ac: AppClient, resend: bool) -> dict[str, Any]:
    _ok(ac.client.put("/api/reference", json=SINE))
    _ok(ac.client.post("/api/start"))
    ac.step(400)
    if resend:
        r = _ok(ac.client.put("/api/reference", json=SINE))
        assert r["changed"] is False
    ac.step(400)
    return _samples(ac, 800)


def test_an_unchanged_reference_re_sent_mid_run_changes_no_sample(
    app_client_factory: Callable[..., AppClient],
) -> None:
    plain = _run_with(app_client_factory(seed=3), resend=False)
    resent = _run_with(app_client_factory(seed=3), resend=True)
    for col in ("t", "ref", "theta", "u", "u_raw", "e"):
        assert np.array_equal(np.array(plain[col], float), np.array(resent[col], float)), col

    def refs(d: dict[str, Any]) -> list[int]:
        return [e["k"] for e in d["events"] if e["kind"] == "reference"]

    assert refs(resent) == refs(plain)  # and no reference event


def test_a_new_reference_mid_run_is_blended_in_without_a_step(app_client: AppClient) -> None:
    ac = app_client
    _ok(ac.client.put("/api/reference", json=SINE))
    _ok(ac.client.post("/api/start"))
    ac.step(400)
    new = {"kind": "pure_sine", "amplitude_deg": 20.0, "freq_hz": 1.5, "offset_deg": -5.0}
    r = _ok(ac.client.put("/api/reference", json=new))
    assert r["changed"] is True
    ac.step(300)
    d = _samples(ac, 700)
    i = d["k"].index(r["k"])
    ref = np.array(d["ref"])
    old, nxt = Reference(**SINE), Reference(**new)
    assert ref[i - 1] == pytest.approx(old.value(d["t"][i - 1]), abs=1e-12)
    assert ref[i] == pytest.approx(old.value(d["t"][i]), abs=1e-12)  # the blend starts at w = 0
    assert ref[i + 100] == pytest.approx(nxt.value(d["t"][i + 100]), abs=1e-12)  # done at 0.5 s
    # the largest change per tick across the blend is of the order of the new sine's own
    step = np.abs(np.diff(ref))
    assert step[i - 1 : i + 100].max() < 1.5 * 2 * math.pi * 1.5 * 20.0 * 0.005


# -- experiments ------------------------------------------------------------------------------


def _flush(ac: AppClient) -> None:
    ac.pump()
    ctx = ac.app.state.runs
    if hasattr(ac.service, "sync"):
        ac.service.sync()
        ac.pump()
    assert ctx.store.flush(10)


@pytest.mark.parametrize(
    "loop_process",
    [False, pytest.param(True, marks=pytest.mark.slow)],  # a loop process per test: seconds
    ids=["in-process", "loop-process"],
)
def test_an_experiment_applies_its_events_at_exact_ticks_and_is_recorded(
    app_client_factory: Callable[..., AppClient], loop_process: bool
) -> None:
    ac = app_client_factory(record=True, loop_process=loop_process)
    ac.step(123)
    rep = _ok(ac.client.post("/api/experiments", json=BODY))
    k0 = rep["k_start"]
    assert k0 == 123 and rep["n_ticks"] == 100 and rep["state"] == "running"
    assert [(e["k"], e["k_abs"], e["kind"]) for e in rep["events"]] == [
        (20, k0 + 20, "load"),
        (40, k0 + 40, "controller"),
        (60, k0 + 60, "reference"),
    ]
    assert _ok(ac.client.post("/api/experiments", json=BODY), 409)
    ac.step(60)
    cur = _ok(ac.client.get("/api/experiments/current"))["experiment"]
    if loop_process:  # the status crosses as snapshots
        ac.service.sync()
        cur = _ok(ac.client.get("/api/experiments/current"))["experiment"]
    assert [e["applied_k"] for e in cur["events"]] == [20, 40, None]
    ac.step(60)  # past the end: the loop stops the run at k0 + 100 by itself
    _flush(ac)
    cur = _ok(ac.client.get("/api/experiments/current"))["experiment"]
    assert cur["state"] == "ended" and cur["ended"] == "done" and cur["k_end"] == k0 + 100
    assert [e["applied_k"] for e in cur["events"]] == [20, 40, 60]
    assert _ok(ac.client.get("/api/status"))["state"] == "stopped"

    d = _samples(ac, 120)
    # The run's own events (the experiment puts back what it changed at its end tick, after)
    ran = [e for e in d["events"] if k0 <= e["k"] < k0 + 100 or e["kind"] == "run"]
    evs = {(e["kind"], e.get("action")): e for e in ran if e["k"] >= k0}
    after = [(e["kind"], e["k"] - k0) for e in d["events"] if e["k"] >= k0 + 100]
    assert ("controller", 100) in after and ("load", 100) in after, after
    assert evs[("load", None)]["k"] == k0 + 20 and evs[("load", None)]["t"] == pytest.approx(0.1)
    assert evs[("controller", None)]["k"] == k0 + 40
    assert evs[("controller", None)]["controller"]["k_sw"] == 0.3
    assert evs[("reference", None)]["k"] == k0 + 60
    assert evs[("run", "stop")]["k"] == k0 + 100 and evs[("run", "stop")]["ticks"] == 100
    i = d["k"].index(k0 + 20)
    assert d["load_kg"][i - 1] == 0.0 and d["load_kg"][i] == 2.0

    rid = cur["db_run_id"]
    assert isinstance(rid, int)
    run = _ok(ac.client.get(f"/api/runs/{rid}"))
    assert run["ticks"] == 100 and run["k_first"] == k0 and run["ended"] == "stopped"
    exp = run["settings"]["experiment"]
    assert exp["name"] == "short" and exp["label"] == "unit"
    assert [e["k"] for e in exp["events"]] == [20, 40, 60]
    rec = [(e["kind"], e["k"] - k0) for e in run["events"] if e["kind"] in ("load", "controller")]
    assert rec == [("load", 20), ("controller", 40)]
    rows = list(csv.reader(io.StringIO(ac.client.get(f"/api/runs/{rid}/samples.csv").text)))
    assert rows[0][:2] == ["k", "t"]
    assert float(rows[1][1]) == 0.0 and int(rows[1][0]) == k0
    assert float(rows[-1][1]) == pytest.approx(99 * 0.005)


@pytest.mark.parametrize(
    ("change", "field", "match"),
    [
        ({"events": [{"t": 0.7, "load": {"mass_kg": 1.0}}]}, "events[0].t", r"in \[0, 0.495\]"),
        ({"events": [{"t": 0.1, "load": {"mass_kg": 99.0}}]}, "events[0].load.mass_kg", "20"),
        ({"duration_s": -1}, "duration_s", "0.005, 86400"),
        ({"controller": {"type": "asmc", "k_sw": 1.0}}, "controller.alpha", "given"),
        (
            {
                "controller": {
                    "type": "asmc",
                    "k_sw": 500.0,
                    "alpha": 0.1,
                    "phi": 0.04,
                    "mode": "safe",
                }
            },
            "controller.k_sw",
            r"\(0, 90\]",
        ),
        ({"reference": {**SINE, "amplitude_deg": 58.0}}, "reference.amplitude_deg", "peak"),
        ({"speed": 2}, "speed", "one of"),
        ({"events": [{"t": 0.1, "wobble": True}]}, "events[0]", "exactly one of"),
    ],
)
def test_a_bad_experiment_is_a_422_naming_the_entry_and_nothing_changes(
    app_client: AppClient, change: dict[str, Any], field: str, match: str
) -> None:
    before = _ok(app_client.client.get("/api/status"))
    r = app_client.client.post("/api/experiments", json={**BODY, **change})
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["detail"][0]["field"] == field
    assert field in body["message"]
    assert re.search(match, body["message"]), body["message"]
    after = _ok(app_client.client.get("/api/status"))
    assert after["state"] == before["state"] == "stopped" and after["run_id"] is None
    assert after["controller"] == before["controller"]
    assert after["reference"] == before["reference"]


def test_an_experiment_is_refused_while_a_run_is_in_progress_or_for_another_plant(
    app_client: AppClient,
) -> None:
    ac = app_client
    r = ac.client.post("/api/experiments", json={**BODY, "plant": "twin"})
    assert r.status_code == 409 and "expects plant 'twin'" in r.json()["message"]
    _ok(ac.client.post("/api/start"))
    r = ac.client.post("/api/experiments", json=BODY)
    assert r.status_code == 409 and "a run is in progress" in r.json()["message"]
    assert _ok(ac.client.get("/api/experiments/current"))["experiment"] is None


def test_an_estop_event_ends_the_run_and_the_schedule(app_client: AppClient) -> None:
    ac = app_client
    body = {**BODY, "events": [{"k": 10, "estop": True}, {"k": 30, "load": {"mass_kg": 1.0}}]}
    k0 = _ok(ac.client.post("/api/experiments", json=body))["k_start"]
    ac.step(100)
    st = _ok(ac.client.get("/api/status"))
    assert st["state"] == "safe" and st["load_kg"] == 0.0
    cur = _ok(ac.client.get("/api/experiments/current"))["experiment"]
    assert cur["ended"] == "estop" and cur["k_end"] == k0 + 10
    assert [e["applied_k"] for e in cur["events"]] == [10, None]


def test_live_in_process_equals_offline_bit_for_bit_from_rest(
    app_client_factory: Callable[..., AppClient],
) -> None:
    """The loop's run of an experiment is the offline run through the same tick: from a reset
    (the twin at rest, its noise reseeded) with no idle tick between, every sample is equal."""
    from pam_control.experiments import make_plant
    from pam_control.scenario import Experiment, run_offline

    body = {
        "controller": {"preset": "hardware"},
        "reference": {"kind": "pure_sine", "amplitude_deg": 20.0, "freq_hz": 0.1},
        "duration_s": 3.0,
        "events": [{"t": 1.5, "load": {"mass_kg": 5.0}}, {"t": 2.4, "controller": {"lam": 10.0}}],
    }
    ac = app_client_factory(plant="twin")
    ac.step(77)
    _ok(ac.client.post("/api/reset"))
    rep = _ok(ac.client.post("/api/experiments", json=body))
    assert [e["k"] for e in rep["events"]] == [300, 480]
    ac.step(600)
    d = _samples(ac, 600)
    tr, applied = run_offline(Experiment.from_dict(body), make_plant("twin", seed=0))
    assert [a["k"] for a in applied] == [300, 480]
    for col in ("t", "ref", "theta", "u", "load_kg"):
        assert np.array_equal(np.array(d[col], float), getattr(tr, col)), col
