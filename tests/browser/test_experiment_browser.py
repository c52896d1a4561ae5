"""Browser test of the experiment panel (web/js/experiment.js) on a live twin server.

A real ``pam-control serve`` (the twin at 200 Hz, recording to a temp database); Chromium opens
the panel, pastes an experiment with a load at t = 1.0 s and a gain change at t = 2.0 s, runs it,
and follows it to its end. The page must show each event applied at run ticks 200 and 400 --
checked against ``GET /api/experiments/current`` and, independently, against the recorded run's
own events (``GET /api/runs/{id}``: their k minus the run's first tick). A body the server
refuses, loaded from a file, shows the server's 422 message naming the entry. Screenshot:
artifacts/dashboard-experiment.png.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import LiveServer
from test_browser import Page, browser, call, dash, get, recording_twin

__all__ = ["browser", "dash"]  # the fixtures, imported for pytest

TS = 0.005

EXPERIMENT: dict[str, Any] = {
    "name": "browser-load-and-gain",
    "controller": {"preset": "hardware"},
    "reference": {"kind": "pure_sine", "amplitude_deg": 10.0, "freq_hz": 0.5},
    "duration_s": 3.0,
    "events": [
        {"t": 1.0, "load": {"mass_kg": 2.0}},
        {"t": 2.0, "controller": {"lam": 10.0}},
    ],
}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    yield from recording_twin(tmp_path_factory, "experiment-browser")


def test_an_experiment_runs_and_shows_its_events_at_their_ticks(
    dash: Page, server: LiveServer
) -> None:
    page = dash.page
    page.get_by_role("button", name="Experiment", exact=True).click()
    # the starting point is the server's example (the page names no controller field)
    example = get(server.base_url + "/api/experiments/example")
    dash.wait("() => document.getElementById('exp-text').value !== ''")
    assert json.loads(page.get_by_label("Experiment JSON", exact=True).input_value()) == example
    page.get_by_label("Experiment JSON", exact=True).fill(json.dumps(EXPERIMENT))
    page.get_by_role("button", name="Run experiment", exact=True).click()
    dash.wait(
        "() => /recorded as run \\d+/.test(document.getElementById('exp-status').textContent)"
    )
    status = page.locator("#exp-status").inner_text()
    applied = dash.js(
        "() => Array.from(document.querySelectorAll('#exp-events li'),"
        " li => [li.dataset.appliedK, li.textContent])"
    )
    assert [int(a) for a, _ in applied] == [200, 400]
    assert applied[0][1] == (
        "load mass_kg=2 · due at run tick 200 (t=1.000 s) · applied at run tick 200"
    )
    assert applied[1][1] == (
        "controller lam=10 · due at run tick 400 (t=2.000 s) · applied at run tick 400"
    )
    assert page.locator("#exp-next").inner_text() == "next event: none (all applied)"
    # the server's account
    cur = get(server.base_url + "/api/experiments/current")["experiment"]
    assert cur["state"] == "ended" and cur["ended"] == "done"
    assert [e["applied_k"] for e in cur["events"]] == [200, 400]
    assert status == (
        f"run time 3.00 / 3.00 s (run tick 600 of 600) · ended: done ({cur['reason']}) · "
        f"recorded as run {cur['db_run_id']}"
    )
    assert dash.js("() => document.getElementById('exp-progress').value") == 600
    # the recorded run: 600 ticks, the load and the gain at run ticks 200 and 400
    run = get(server.base_url + f"/api/runs/{cur['db_run_id']}")
    assert run["ticks"] == 600
    k0 = run["k_first"]
    got = [(e["kind"], e["k"] - k0) for e in run["events"] if e["kind"] in ("load", "controller")]
    assert got == [("load", 200), ("controller", 400)]
    load = next(e for e in run["events"] if e["kind"] == "load")
    assert load["mass_kg"] == 2.0
    dash.shot("dashboard-experiment.png")
    assert dash.problems == []


def test_a_refused_experiment_shows_the_field(
    dash: Page, server: LiveServer, tmp_path: Path
) -> None:
    bad = {**EXPERIMENT, "events": [{"t": 1.0, "load": {"mass_kg": 500}}]}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    # the server's own reply to this body (refused: nothing starts)
    status, reply = call("POST", server.base_url + "/api/experiments", bad)
    assert status == 422 and reply["message"].startswith("events[0].load.mass_kg: ")
    page = dash.page
    page.get_by_role("button", name="Experiment", exact=True).click()
    page.get_by_label("Load an experiment file (JSON)", exact=True).set_input_files(str(path))
    dash.wait("() => document.getElementById('exp-msg').textContent === 'loaded bad.json'")
    assert json.loads(page.get_by_label("Experiment JSON", exact=True).input_value()) == bad
    page.get_by_role("button", name="Run experiment", exact=True).click()
    dash.wait("() => document.getElementById('exp-msg').classList.contains('bad')")
    assert page.locator("#exp-msg").inner_text() == f"refused (422): {reply['message']}"
    # not JSON at all: said so in the page, nothing sent
    page.get_by_label("Experiment JSON", exact=True).fill("{nope")
    page.get_by_role("button", name="Run experiment", exact=True).click()
    dash.wait("() => document.getElementById('exp-msg').textContent.startsWith('not JSON: ')")
    # the one refused request, logged by the browser (its 422 and the console's line for it)
    url = f"{server.base_url}/api/experiments"
    assert sorted(dash.problems) == sorted(
        [
            "console error: Failed to load resource: the server responded with a status of 422 "
            "(Unprocessable Entity)",
            f"HTTP 422 {url}",
        ]
    )
