"""The page's leftovers of issue 23: Chromium against a live twin recording to a temp database.

Each check failed before this change:

- Tune: a reopened dialog showed the last result with Apply enabled (it now says the result is
  an earlier tune's and Apply is disabled until a new tune), and the plant defaulted to
  ``twin-itv`` while the loop drove ``twin`` (it now defaults to the live plant).
- The runs drawer nested three scroll areas (the list, the comparison, the details, and a run's
  notes): the drawer is now the one element in it that scrolls.
- View and Compare put the loop's clock on the x axis (e.g. 360-372 s); they now use run time
  (k - k_first)·Ts, 0 at the run's first tick.
- A viewed run's legends followed the live controller ("s: none (NaN)" over a plotted s); they
  now read the run's own controller kind's signals (GET /api/runs/{id}, /api/controller/kinds).
- Only CSV could be downloaded from the page; the run's details now link every format of
  ``GET /api/runs/{id}/export`` (read from the server's API description).
"""

from __future__ import annotations

import urllib.request
from collections.abc import Iterator
from typing import Any

import pytest
from conftest import LiveServer
from test_browser import Page, browser, call, get, put_preset, recording_twin
from test_browser_runs import record_run

from pam_control.names import EXPORT_FORMATS

__all__ = ["browser"]  # the fixture, imported for pytest

TS = 0.005


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    yield from recording_twin(tmp_path_factory, "leftovers-ui")


@pytest.fixture
def dash(browser: Any, server: LiveServer) -> Iterator[Page]:
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    p = Page(ctx.new_page(), server.base_url)
    p.open()
    yield p
    ctx.close()


def test_tune_defaults_to_the_live_plant_and_a_reopened_result_is_stale(
    dash: Page, server: LiveServer
) -> None:
    page = dash.page
    assert get(server.base_url + "/api/status")["plant"] == "twin"
    page.get_by_role("button", name="Tune…").click()
    dash.wait("() => document.querySelectorAll('#tune-plant option').length > 1")
    dash.wait("() => document.querySelectorAll('#tune-preset option').length > 1")
    assert page.locator("#tune-plant").input_value() == "twin"
    for sel, v in {"#tune-budget": "2", "#tune-variants": "0", "#tune-cells": "pure:0.8",
                   "#tune-duration": "2", "#tune-preset": "hardware"}.items():  # fmt: skip
        loc = page.locator(sel)
        if sel == "#tune-preset":
            loc.select_option(v)
        else:
            loc.fill(v)
    page.locator("#tune-start").click()
    dash.wait("() => __pamTune.last && __pamTune.last.state === 'done'", None)
    assert page.locator("#tune-apply").is_enabled()
    assert page.locator("#tune-stale").is_hidden()
    page.locator("#tune-close").click()
    dash.wait("() => !document.getElementById('dlg-tune').open")
    # reopened: the old result is marked, and cannot be applied from here
    page.get_by_role("button", name="Tune…").click()
    dash.wait("() => document.getElementById('dlg-tune').open")
    assert page.locator("#tune-stale").is_visible()
    assert "earlier tune" in page.locator("#tune-stale").inner_text()
    assert page.locator("#tune-apply").is_disabled()
    # a reload finds the finished tune on the server: stale as well
    page.reload()
    dash.wait("() => window.__pam && __pam.state.connected")
    page.get_by_role("button", name="Tune…").click()
    dash.wait("() => __pamTune.last && __pamTune.last.state === 'done'", None)
    dash.wait("() => !document.getElementById('tune-stale').hidden")
    assert page.locator("#tune-apply").is_disabled()
    assert page.locator("#tune-plant").input_value() == "twin"
    page.locator("#tune-close").click()
    assert dash.problems == []


SCROLLERS_JS = """() => [document.getElementById('runs-drawer'),
  ...document.querySelectorAll('#runs-drawer *')]
  .filter(e => ['auto', 'scroll'].includes(getComputedStyle(e).overflowY))
  .map(e => e.id || e.className)"""


def test_runs_one_scroll_area_run_time_own_legends_and_every_export(
    dash: Page, server: LiveServer
) -> None:
    base = server.base_url
    page = dash.page
    put_preset(server, "hardware")
    notes = "a note\n" * 40
    a = record_run(server, 600)
    b = record_run(server, 500)
    st, body = call("PATCH", base + f"/api/runs/{a}", {"label": "A", "notes": notes})
    assert st == 200, body
    # the live controller is another kind now: the 2-DOF baseline, with no sliding variable
    put_preset(server, "baseline")
    kinds = {k["type"]: k for k in get(base + "/api/controller/kinds")["kinds"]}
    run_a = get(base + f"/api/runs/{a}")
    assert run_a["controller"]["type"] == "asmc_hw"
    s_meaning = kinds["asmc_hw"]["signals"]["s"]
    assert s_meaning != kinds["pid2dof"]["signals"]["s"]

    page.locator("#btn-runs").click()
    dash.wait("(id) => document.querySelector(`.run-row[data-run='${id}']`) !== null", a)
    page.get_by_role("button", name=f"Show details of run {a}", exact=True).click()
    dash.wait("() => !document.getElementById('run-detail').hidden")
    # every export format, as links the browser downloads
    dash.wait("(id) => document.querySelectorAll(`#run-exports-${id} a`).length > 0", a)
    links = dash.js(
        "(id) => [...document.querySelectorAll(`#run-exports-${id} a`)]"
        ".map(x => [x.dataset.format, x.getAttribute('href')])",
        a,
    )
    assert [f for f, _ in links] == list(EXPORT_FORMATS)
    for fmt, href in links:
        assert href == f"/api/runs/{a}/export?format={fmt}"
        with urllib.request.urlopen(base + href, timeout=30) as resp:
            assert resp.status == 200 and len(resp.read()) > 0, fmt
    with page.expect_download() as dl:
        page.locator(f"#run-exports-{a} a[data-format='csv']").click()
    assert dl.value.suggested_filename == f"run-{a}.csv"
    # compare ticked too: the drawer scrolls, and nothing inside it does
    page.get_by_label(f"Compare run {a}", exact=True).check()
    page.get_by_label(f"Compare run {b}", exact=True).check()
    dash.wait("() => !document.getElementById('run-compare').hidden")
    assert dash.js(SCROLLERS_JS) == ["runs-drawer"]

    # View: run time on the x axis, the run's own legends
    page.get_by_role("button", name=f"View run {a} on the charts", exact=True).click()
    dash.wait(
        "(id) => __pam.state.frozen && __pam.state.frozen.run && __pam.state.frozen.run.id === id",
        a,
    )
    dash.wait("() => !__pam.state.viewDirty")
    x = dash.js("() => Array.from(__pam.charts.charts[0].data[0])")
    ks = get(base + f"/api/runs/{a}/samples?limit=100000&columns=theta")["k"]
    assert x[0] == 0.0
    assert x[-1] == pytest.approx((ks[-1] - run_a["k_first"]) * TS, abs=1e-9)
    lo, hi = dash.js("() => __pam.charts.xRange()")
    assert lo == pytest.approx(0.0) and hi == pytest.approx(x[-1])
    dash.wait("(m) => __pam.charts.legendLabels()[2][0] === `s: ${m}`", s_meaning)
    # the status poll (live: the baseline) does not take it back while the run is shown
    k_now = get(base + "/api/status")["k"]
    dash.wait("(k) => Number(document.getElementById('h-k').textContent) > k + 200", k_now)
    assert dash.js("() => __pam.charts.legendLabels()[2][0]") == f"s: {s_meaning}"
    # Compare: run time too
    page.get_by_role("button", name="Compare on the charts", exact=True).click()
    dash.wait("() => __pam.state.frozen && __pam.state.frozen.compare")
    dash.wait("() => !__pam.state.viewDirty")
    xc = dash.js("() => Array.from(__pam.charts.charts[0].data[0])")
    assert xc[0] == 0.0 and xc[1] == pytest.approx(TS)
    # live again: the live controller's legends
    page.get_by_role("button", name="Resume live", exact=True).click()
    live_s = get(base + "/api/status")["controller_signals"]["s"]
    dash.wait("(m) => __pam.charts.legendLabels()[2][0] === `s: ${m}`", live_s)
    put_preset(server, "hardware")
    assert dash.problems == []
