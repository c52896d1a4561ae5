"""Browser test of the replay overlay (web/js/runs/replay.js) on a live twin server.

A real ``pam-control serve`` (the twin, recording to a temp database) records a short run with a
load step over REST; Chromium opens the run's details and presses "Replay on twin". The charts
must then hold, for θ, e and u, the recorded run's own series (its samples over REST) and a
"sim (twin)" series equal to ``POST /api/runs/{id}/replay``'s columns asked for here (the replay
is deterministic for its seed), aligned by the run's ticks; the panel shows the legend (rig vs
sim) and the reply's figures. Screenshot: artifacts/dashboard-replay-overlay.png.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from conftest import LiveServer, wait_until
from test_browser import Page, browser, call, chart_series, dash, get, recording_twin

__all__ = ["browser", "dash"]  # the fixtures, imported for pytest

TS = 0.005


def post(srv: LiveServer, path: str, body: Any = None) -> Any:
    status, data = call("POST", srv.base_url + path, body)
    assert status == 200, (path, status, data)
    return data


def wait_ticks(srv: LiveServer, n: int) -> None:
    k0 = get(srv.base_url + "/api/status")["k"]
    assert wait_until(lambda: get(srv.base_url + "/api/status")["k"] >= k0 + n, 60.0)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    yield from recording_twin(tmp_path_factory, "replay-browser")


@pytest.fixture(scope="module")
def run_id(server: LiveServer) -> int:
    status, _ = call("PUT", server.base_url + "/api/controller", {"preset": "hardware"})
    assert status == 200
    ref = {"kind": "pure_sine", "amplitude_deg": 15.0, "freq_hz": 0.5}
    assert call("PUT", server.base_url + "/api/reference", ref)[0] == 200
    post(server, "/api/start")
    wait_ticks(server, 250)
    post(server, "/api/load", {"mass_kg": 3.0})
    wait_ticks(server, 250)
    post(server, "/api/stop")
    post(server, "/api/load", {"mass_kg": 0.0})
    box: dict[str, Any] = {}

    def stored() -> bool:
        runs = get(server.base_url + "/api/runs?limit=1")["runs"]
        box["run"] = runs[0] if runs else None
        return bool(runs) and runs[0]["ended"] == "stopped"

    assert wait_until(stored, 30.0)
    return int(box["run"]["id"])


def test_replay_on_twin_overlays_sim_on_rig(dash: Page, server: LiveServer, run_id: int) -> None:
    page = dash.page
    page.get_by_role("button", name="Open runs", exact=True).click()
    page.get_by_role("button", name=f"Show details of run {run_id}", exact=True).click()
    page.get_by_role("button", name="Replay on twin", exact=True).click()
    dash.wait(
        "(id) => { const f = __pam.state.frozen; return !!(f && f.replay && f.replay.id === id); }",
        run_id,
    )
    dash.wait("() => !__pam.state.viewDirty")
    assert page.locator("#view-state").inner_text() == f"REPLAY {run_id}"
    # The same replay over REST, as the page asked for it; and the rig's own samples.
    status, rep = call(
        "POST",
        server.base_url + f"/api/runs/{run_id}/replay",
        {"plant": "twin", "max_points": 60000},
    )
    assert status == 200, rep
    assert rep["step"] == 1
    rec = get(server.base_url + f"/api/runs/{run_id}/samples?limit=100000&columns=theta,e,u")
    ks = rep["columns"]["k"]
    assert ks == rec["k"]
    for chart, own, col, unit, name in ((0, 1, "theta", "deg", "θ"), (1, 0, "e", "deg", "e"),
                                        (4, 0, "u", "V", "u")):  # fmt: skip
        got = chart_series(dash, chart)
        assert [round(x / TS) for x in got["x"]] == ks
        assert got["data"][own] == rec[col], col  # rig: as recorded
        assert got["labels"][-1] == f"{name} sim (twin) ({unit})"
        assert got["data"][-1] == rep["columns"][col], col  # sim: the REST reply
        assert got["data"][own] == rep["recorded"][col], col
    # The legend and the figures of the whole run, as the reply has them.
    legend = page.locator("#replay-legend").inner_text()
    assert f"rig: run {run_id} as recorded" in legend and "sim (twin): replayed" in legend
    rows = dash.js(
        "() => Object.fromEntries(Array.from(document.querySelectorAll('#replay-table tr'),"
        " tr => [tr.cells[0].textContent, tr.cells[1].textContent]))"
    )
    m = rep["metrics"]
    assert rows["θ sim − rig RMSE"] == f"{m['theta_rmse_deg']:.3f}°"
    assert rows["RMSE of e, rig"] == f"{m['rig_rmse_deg']:.3f}°"
    assert rows["RMSE of e, sim"] == f"{m['sim_rmse_deg']:.3f}°"
    assert rows["u sim − rig RMSE"] == f"{m['u_rmse_v']:.3f} V"
    assert [(e["kind"]) for e in rep["applied"]] == ["load"]
    assert "events replayed: load@" in page.locator("#replay-out").inner_text()
    dash.shot("dashboard-replay-overlay.png")
    # Resume live takes the sim series off the charts.
    page.get_by_role("button", name="Resume live", exact=True).click()
    dash.wait("() => __pam.charts.charts[0].series.length === 3")
    assert dash.js("() => __pam.charts.charts.map(u => u.series.length)") == [3, 2, 2, 3, 4]
    assert dash.problems == []


def test_a_refused_replay_shows_the_server_message(
    dash: Page, server: LiveServer, run_id: int
) -> None:
    # A run deleted after its details were opened: the page shows the server's 404 message.
    post(server, "/api/start")
    wait_ticks(server, 50)
    post(server, "/api/stop")
    assert wait_until(lambda: get(server.base_url + "/api/runs?limit=1")["runs"][0]["id"] > run_id)
    rid = get(server.base_url + "/api/runs?limit=1")["runs"][0]["id"]
    assert wait_until(lambda: get(server.base_url + f"/api/runs/{rid}")["ended"] == "stopped")
    page = dash.page
    page.get_by_role("button", name="Open runs", exact=True).click()
    page.get_by_role("button", name=f"Show details of run {rid}", exact=True).click()
    button = page.get_by_role("button", name="Replay on twin", exact=True)
    button.wait_for()
    assert call("DELETE", server.base_url + f"/api/runs/{rid}")[0] == 204
    button.click()
    dash.wait("() => document.querySelector('#replay-out .bad') !== null")
    assert page.locator("#replay-out").inner_text() == f"replay of run {rid}: run {rid} not found"
    assert dash.js("() => __pam.state.frozen") is None  # the charts stay live
