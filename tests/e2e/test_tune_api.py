"""``/api/tune`` on a real server (``pam-control serve`` on loopback, its tuner in a child process).

- a small tune finishes; its progress, polled, is monotone (evaluations and iteration up, best
  cost down) and ends at the result's own figures;
- the result is the one :func:`pam_control.tune.tune` gives in this process for the same
  arguments and seed, number for number (the whole JSON: controller, costs, every evaluation);
- its ``controller`` is accepted unchanged by ``PUT /api/controller``, and the loop then runs it;
- bad fields answer 422 naming the field and its bounds, and start nothing;
- a tune from a user preset starts from its settings (the in-process ``tune(start=...)``'s
  result, number for number);
- a second tune while one runs answers 409; cancelling ends the job ``cancelled``, its process
  gone, and the server then runs the next tune as before;
- the tuner's process ends with the server: stopped (SIGTERM, the shutdown cancels it) or killed
  (SIGKILL: the worker's stdin closes).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from conftest import LiveServer, pid_alive, wait_until

from pam_control.tune import CostWeights, parse_cells, tune

WAIT_S = 120.0  # bound on a condition wait (a loaded 2-CPU machine); not a timing

#: A tune of a few seconds: 6 candidates, one Table III row, 3 variants of 3 s runs.
SMALL: dict[str, Any] = {
    "preset": "hardware",
    "plant": "twin",
    "seed": 2,
    "budget": 6,
    "variants": 1,
    "cells": "pure:0.8",
    "duration_s": 3.0,
    "w_du": 1.5,
}

#: A tune that would run for hours (cancelled long before).
LONG: dict[str, Any] = {**SMALL, "budget": 2000, "duration_s": 20.0}


def small_in_process(budget: int, **kw: Any) -> Any:
    """:data:`SMALL` run in this process (``tune`` with the same settings), ``budget`` as given."""
    kw.setdefault("preset_name", "hardware")
    return tune(
        plant="twin",
        seed=2,
        budget=budget,
        n_variants=1,
        cells=parse_cells("pure:0.8"),
        duration_s=3.0,
        weights=CostWeights(sat=5.0, du=1.5),
        **kw,
    )


@pytest.fixture(scope="module")
def client(live_server: LiveServer) -> Iterator[httpx.Client]:
    with live_server.client() as c:
        yield c


def no_nan(x: Any) -> Any:
    """The server's JSON: non-finite floats are null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: no_nan(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [no_nan(v) for v in x]
    return x


def poll_to_end(client: httpx.Client, job_id: int) -> list[dict[str, Any]]:
    """Every view of job ``job_id`` polled until it is no longer running."""
    views: list[dict[str, Any]] = []

    def ended() -> bool:
        r = client.get(f"/api/tune/{job_id}")
        assert r.status_code == 200, r.text
        views.append(r.json())
        return bool(views[-1]["state"] != "running")

    assert wait_until(ended, WAIT_S), views[-1]
    return views


def wait_idle(client: httpx.Client) -> None:
    assert wait_until(lambda: client.get("/api/tune/current").json()["state"] != "running", WAIT_S)


def test_a_small_tune_finishes_with_the_in_process_result(client: httpx.Client) -> None:
    wait_idle(client)
    r = client.post("/api/tune", json=SMALL)
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["state"] == "running" and job["progress"]["budget"] == SMALL["budget"]
    views = poll_to_end(client, job["id"])
    end = views[-1]
    assert end["state"] == "done", end["error"]
    res = end["result"]

    # Monotone progress, and its last figures are the result's.
    prog = [v["progress"] for v in views]
    evals = [p["evaluations"] for p in prog]
    assert evals == sorted(evals) and 0 <= evals[0] and evals[-1] == res["n_evaluations"]
    its = [p["iteration"] for p in prog]
    assert its == sorted(its)
    bests = [p["best_cost"] for p in prog if p["best_cost"] is not None]
    assert bests == sorted(bests, reverse=True) and bests[-1] == res["cost"]
    assert prog[-1]["start_cost"] == res["start_cost"] and prog[-1]["fraction"] == 1.0
    assert prog[-1]["best_params"] == {
        f["name"]: res["controller"][f["name"]] for f in res["fields"]
    }
    assert end["controller"] == res["controller"] and end["cost"] == res["cost"]

    # The same tune in this process: the same numbers, all of them.
    mine = small_in_process(6).to_dict()
    assert res == no_nan(mine)
    assert res["cost"] <= res["start_cost"]

    # Apply: PUT the result's controller unchanged; the loop then runs exactly it.
    put = client.put("/api/controller", json=res["controller"])
    assert put.status_code == 200, put.text
    now = client.get("/api/controller").json()
    assert {k: now[k] for k in res["controller"]} == res["controller"]
    # The finished job is kept: current and by id give the same
    assert client.get("/api/tune/current").json()["id"] == job["id"]


@pytest.mark.parametrize(
    ("change", "field", "says"),
    [
        ({"budget": 0}, "budget", "(allowed: an integer >= 1 and <= 2000)"),
        ({"budget": 2001}, "budget", "(allowed: an integer >= 1 and <= 2000)"),
        ({"quantile": 0}, "quantile", "(allowed: a finite number > 0 and <= 1)"),
        ({"seed": -1}, "seed", "(allowed: an integer >= 0 and <= "),
        ({"variants": 101}, "variants", "(allowed: an integer >= 0 and <= 100)"),
        ({"duration_s": 0}, "duration_s", "(allowed: a finite number > 0 and <= 3600 (or null))"),
        ({"plant": "arx"}, "plant", "'twin' or 'twin-itv'"),
        ({"method": "bfgs"}, "method", "'nelder-mead' or 'de'"),
        ({"kind": "nope", "preset": None}, "kind", "asmc_hw, pid2dof, asmc, smc"),
        ({"preset": "nope"}, "preset", "hardware, baseline, paper, paper_smc, safe"),
        ({"preset": "paper", "kind": "asmc_hw"}, "kind", "preset 'paper' is a 'asmc' controller"),
        ({"cells": "pure:0.3"}, "cells", "not a Table III row (one of pure:0.1,"),
        ({"fields": ["lam", "nope"]}, "fields", "among lam, k_s, dist_rate, model_rate"),
        ({"w_sat": -1}, "w_sat", "(allowed: a finite number >= 0 and <= 1000 (or null))"),
        ({"extra": 1}, "extra", "unknown field"),
    ],
)
def test_bad_fields_answer_422_naming_the_field(
    client: httpx.Client, change: dict[str, Any], field: str, says: str
) -> None:
    wait_idle(client)
    before = client.get("/api/tune/current").json()["id"]
    r = client.post("/api/tune", json={**SMALL, **change})
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["message"].startswith(f"{field}:"), body
    assert says in body["message"], body
    assert body["detail"][0]["field"] == field
    assert client.get("/api/tune/current").json()["id"] == before  # nothing started


def test_one_at_a_time_and_cancel_leaves_the_server_well(client: httpx.Client) -> None:
    wait_idle(client)
    r = client.post("/api/tune", json=LONG)
    assert r.status_code == 202, r.text
    job = r.json()
    pid = job["pid"]
    assert pid_alive(pid)
    busy = client.post("/api/tune", json=SMALL)
    assert busy.status_code == 409
    assert f"tune {job['id']} is running" in busy.json()["message"]
    # mid-tune: after its first evaluation
    assert wait_until(
        lambda: client.get(f"/api/tune/{job['id']}").json()["progress"]["evaluations"] >= 1,
        WAIT_S,
    )
    r = client.delete(f"/api/tune/{job['id']}", timeout=60.0)
    assert r.status_code == 200, r.text
    gone = r.json()
    assert gone["state"] == "cancelled" and gone["result"] is None
    assert 1 <= gone["progress"]["evaluations"] < LONG["budget"]
    assert wait_until(lambda: not pid_alive(pid), WAIT_S)
    assert client.get(f"/api/tune/{job['id']}").json()["state"] == "cancelled"
    # nothing left to cancel; an unknown job
    assert client.post(f"/api/tune/{job['id']}/cancel").status_code == 409
    assert client.delete("/api/tune/999999").status_code == 404
    # the server is well: it answers and runs the next tune to the end
    assert client.get("/healthz").json() == {"ok": True}
    r = client.post("/api/tune", json={**SMALL, "budget": 2})
    assert r.status_code == 202, r.text
    second = r.json()
    assert second["id"] == job["id"] + 1
    # ... and POST .../cancel cancels as DELETE does
    r = client.post(f"/api/tune/{second['id']}/cancel", timeout=60.0)
    if r.status_code == 409:  # it finished first (2 candidates): then it is done
        assert poll_to_end(client, second["id"])[-1]["state"] == "done"
    else:
        assert r.status_code == 200 and r.json()["state"] == "cancelled"
    r = client.post("/api/tune", json={**SMALL, "budget": 2})
    assert r.status_code == 202
    assert poll_to_end(client, r.json()["id"])[-1]["state"] == "done"


def test_options_list_the_tuning_space_and_presets(client: httpx.Client) -> None:
    from pam_control.controllers import PRESETS
    from pam_control.tune import TUNE_SPACE

    opts = client.get("/api/tune/options").json()
    assert opts["kinds"] == {
        k: [{"name": f.name, "lo": f.lo, "hi": f.hi, "log": f.log} for f in s]
        for k, s in TUNE_SPACE.items()
    }
    assert opts["presets"] == {
        n: p.config.kind for n, p in PRESETS.items() if p.config.kind in TUNE_SPACE
    }


def test_the_tuner_process_ends_with_the_server(live_server_factory: Any) -> None:
    srv = live_server_factory("--plant", "arx", "--plant-noise-deg", "0")
    for end in ("stop", "kill"):  # SIGTERM: the shutdown cancels it; SIGKILL: its stdin closes
        with srv.client() as c:
            r = c.post("/api/tune", json=LONG)
            assert r.status_code == 202, r.text
            pid = r.json()["pid"]
        assert pid_alive(pid)
        getattr(srv, end)()
        assert wait_until(lambda p=pid: not pid_alive(p), WAIT_S), end
        if end == "stop":
            srv.start()


def test_a_tune_starts_from_a_user_preset(client: httpx.Client) -> None:
    from pam_control.controllers import PRESETS, config_from_dict

    body = {**PRESETS["hardware"].config.to_dict(), "lam": 10.0, "model_rate": 80.0}
    saved = client.post(
        "/api/controller/presets", json={"name": "tune-me", "controller": body, "overwrite": True}
    )
    assert saved.status_code == 201, saved.text
    try:
        opts = client.get("/api/tune/options").json()
        assert opts["presets"]["tune-me"] == "asmc_hw" and "tune-me" in opts["user_presets"]
        wait_idle(client)
        small = {**SMALL, "preset": "tune-me", "budget": 3}
        r = client.post("/api/tune", json=small)
        assert r.status_code == 202, r.text
        end = poll_to_end(client, r.json()["id"])[-1]
        assert end["state"] == "done", end["error"]
        res = end["result"]
        assert res["start_controller"] == saved.json()["body"] and res["preset"] == "tune-me"
        mine = small_in_process(
            3, preset_name="tune-me", start=config_from_dict(saved.json()["body"], whole=True)
        ).to_dict()
        assert res == no_nan(mine)
    finally:
        client.delete("/api/controller/presets/tune-me")
    # once deleted, the name is refused, naming what there is
    r = client.post("/api/tune", json={**SMALL, "preset": "tune-me"})
    assert r.status_code == 422
    assert r.json()["message"].startswith("preset: must be one of hardware, baseline")


def test_a_tune_on_the_current_design_model(client: httpx.Client) -> None:
    """``model: current``: the candidates are built on the model the law uses now (here one
    PUT over REST, as after an identification) -- the same numbers as in this process."""
    from pam_control.model import ArxModel

    wait_idle(client)
    before = client.get("/api/model").json()
    mine_m = {"a": [-1.9567, 0.9576], "b": [0.0140, 0.0137], "source": "test"}
    assert client.put("/api/model", json=mine_m).status_code == 200
    try:
        body = {**SMALL, "budget": 3, "model": "current"}
        r = client.post("/api/tune", json=body)
        assert r.status_code == 202, r.text
        end = poll_to_end(client, r.json()["id"])[-1]
        assert end["state"] == "done", end["error"]
        res = end["result"]
        assert res["model"] == {"a": mine_m["a"], "b": mine_m["b"], "Ts": 0.005}
        mine = small_in_process(
            3, model=ArxModel(a=tuple(mine_m["a"]), b=tuple(mine_m["b"]))
        ).to_dict()
        assert res == no_nan(mine)
        paper = small_in_process(1)
        assert paper.start_cost != res["start_cost"]  # the model is what the candidates ran on
    finally:
        back = {"a": before["a"], "b": before["b"], "source": before.get("source") or "paper"}
        assert client.put("/api/model", json=back).status_code == 200
    r = client.post("/api/tune", json={**SMALL, "model_run": 999999})
    assert r.status_code == 422 and "model_run" in r.text, r.text
    r = client.post("/api/tune", json={**SMALL, "model": "identified"})
    assert r.status_code == 422 and "model" in r.text, r.text
