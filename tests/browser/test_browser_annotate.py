"""Notes in the record from the page (issue 23): Chromium against a live, recording twin.

**Annotate** notes the current tick of the run in progress and Alt+click on a chart notes the
time clicked; each note is a marker ``N`` on every chart at once (the stream's ``annotation``
event) and is stored with the run (``GET /api/runs/{id}``). In a recorded run's view (the runs
drawer's View) Alt+click notes a run time of that run: its marker shows at once, the run's
events hold it, and after a reload the run view shows it again. Screenshots:
``artifacts/annotate-*.png``.
"""

from __future__ import annotations

import csv
import io
import re
import urllib.request
from collections.abc import Iterator
from typing import Any

import pytest
from conftest import LiveServer
from test_browser import ARTIFACTS, Page, browser, get, recording_twin
from test_browser_runs import newest_run, open_drawer, post, wait_ticks

__all__ = ["browser"]  # the fixture, imported for pytest

CHARTS = ["chart-theta", "chart-e", "chart-s", "chart-p", "chart-u"]
TS = 0.005


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    yield from recording_twin(tmp_path_factory, "annotate-ui")


@pytest.fixture
def dash(browser: Any, server: LiveServer) -> Iterator[Page]:
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = Page(ctx.new_page(), server.base_url)
    page.open()
    yield page
    ctx.close()


#: True once every chart drew a marker of a note with this text.
MARKED_JS = """([charts, text]) => {
  const m = __pam.charts.markersDrawn || {};
  const noted = (e) => e.kind === 'annotation' && e.text.includes(text);
  return charts.every((id) => (m[id] || []).some(noted));
}"""


def wait_marked(dash: Page, text: str) -> None:
    dash.wait(MARKED_JS, [CHARTS, text])


def write_note(dash: Page, text: str) -> str:
    """Type a note into the open note dialog and add it; the dialog's "where" line."""
    dash.wait("() => document.getElementById('dlg-note').open")
    where = str(dash.js("() => document.getElementById('note-where').textContent"))
    assert not dash.js("() => !!document.querySelector('dialog:modal')")  # E-STOP in reach
    dash.page.locator("#note-text").fill(text)
    dash.page.get_by_role("button", name="Add note", exact=True).click()
    dash.wait(
        "() => !document.getElementById('dlg-note').open"
        " || document.getElementById('note-msg').classList.contains('bad')"
    )
    refused = dash.js(
        "() => document.getElementById('dlg-note').open"
        " && document.getElementById('note-msg').textContent"
    )
    assert not refused, refused
    return where


def alt_click_chart(dash: Page, frac: float, live_run: bool = False) -> None:
    """Alt+click on the θ chart at ``frac`` of the x range in view; ``live_run``: of the part
    of it the live run covers (the view may start before the run)."""
    if live_run:
        frac = dash.js(
            "(f) => { const [a, b] = __pam.charts.xRange(), s = __pam.state;"
            " const from = Math.max(a, s.run.from * s.ts);"
            " return (from + f * (b - from) - a) / (b - a); }",
            frac,
        )
    over = dash.page.locator("#chart-theta .u-over")
    box = over.bounding_box()
    assert box is not None
    over.click(modifiers=["Alt"], position={"x": box["width"] * frac, "y": box["height"] / 3})


def notes_of(server: LiveServer, run_id: int) -> dict[str, dict[str, Any]]:
    events = get(server.base_url + f"/api/runs/{run_id}")["events"]
    return {e["text"]: e for e in events if e["kind"] == "annotation"}


def shot(dash: Page, name: str) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    dash.page.screenshot(path=str(ARTIFACTS / f"annotate-{name}.png"))


def test_notes_live_and_in_a_recorded_runs_view(dash: Page, server: LiveServer) -> None:
    post(server, "/api/start")
    wait_ticks(server, 400)
    dash.wait("() => document.getElementById('run-state').textContent === 'RUNNING'")

    # Annotate: the current tick; a marker on every chart from the stream's event
    dash.page.get_by_role("button", name="Annotate", exact=True).click()
    where = write_note(dash, "valve 2 hisses")
    assert "current tick" in where
    wait_marked(dash, "valve 2 hisses")
    assert dash.js(
        "() => /^note added at k=\\d+$/.test(document.getElementById('run-msg').textContent)"
    )

    # Alt+click: the tick clicked (paused, so the time under the pointer stays put)
    dash.page.get_by_role("button", name="Pause", exact=True).click()
    alt_click_chart(dash, 0.5, live_run=True)
    where = write_note(dash, "rope slack here")
    m = re.search(r"k = (\d+)", where)
    assert m, where
    clicked_k = int(m.group(1))
    wait_marked(dash, "rope slack here")
    shot(dash, "live")
    dash.page.get_by_role("button", name="Resume live", exact=True).click()

    post(server, "/api/stop")
    run = newest_run(server, lambda r: r["ended"] == "stopped")
    rid = int(run["id"])
    notes = notes_of(server, rid)
    assert set(notes) == {"valve 2 hisses", "rope slack here"}
    assert notes["rope slack here"]["k"] == clicked_k
    assert run["k_first"] <= clicked_k <= run["k_last"]

    # the recorded run's view: its notes as markers; Alt+click notes a run time of it
    open_drawer(dash, rid)
    dash.page.get_by_role("button", name=f"View run {rid} on the charts", exact=True).click()
    dash.wait(
        "(id) => __pam.state.frozen && __pam.state.frozen.run && __pam.state.frozen.run.id === id",
        rid,
    )
    wait_marked(dash, "valve 2 hisses")
    alt_click_chart(dash, 0.25)
    where = write_note(dash, "after the fact")
    m = re.search(r"In run (\d+) at t = ([\d.]+) s", where)
    assert m and int(m.group(1)) == rid, where
    wait_marked(dash, "after the fact")
    shot(dash, "run-view")
    later = notes_of(server, rid)["after the fact"]
    assert later["t"] == pytest.approx(float(m.group(2)), abs=0.01)
    assert later["k"] == run["k_first"] + round(later["t"] / TS)

    # the run's details link its events as CSV, the notes in them
    dash.page.get_by_role("button", name=f"Show details of run {rid}", exact=True).click()
    link = dash.page.get_by_role("link", name=f"Download the events of run {rid} as CSV")
    link.wait_for()
    href = link.get_attribute("href")
    assert href == f"/api/runs/{rid}/events.csv"
    with urllib.request.urlopen(server.base_url + href, timeout=10) as resp:
        rows = list(csv.DictReader(io.StringIO(resp.read().decode())))
    assert {r["text"] for r in rows if r["kind"] == "annotation"} == set(notes_of(server, rid))

    # a reload: the run view reads the note back from the run
    dash.page.reload()
    dash.wait("() => window.__pam && __pam.state.connected && __pam.stats.draws > 2")
    open_drawer(dash, rid)
    dash.page.get_by_role("button", name=f"View run {rid} on the charts", exact=True).click()
    wait_marked(dash, "after the fact")
    wait_marked(dash, "rope slack here")
    assert dash.problems == []
