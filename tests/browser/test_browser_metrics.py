"""The toolbar's figures cover run ticks only, and a real rig's load is a label (issue 14).

A fresh page on a stopped server showed an RMSE of 14.16 deg: the toolbar summed the hold ticks a
stopped loop streams. Here, against a real ``pam-control serve`` in Chromium: stopped, both
figures read "–"; running, the "since" RMSE is the RMSE of the run's ticks in the page's ring
(computed here from the ring itself, independently of the page's accumulator); stopped again, the
hold ticks add nothing. And on ``--plant udp`` the load form says the load is a label only.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import pytest
from conftest import CHROMIUM, LiveServer
from test_browser import Page, browser, call, real_rig_server  # noqa: F401 - the fixture

__all__: list[str] = []

if not CHROMIUM.exists():  # test_browser has skipped (or, in CI, fails) already
    pytest.skip(f"browser tests need Chromium at {CHROMIUM}", allow_module_level=True)

DASH = "–"


@pytest.fixture
def stopped(browser: Any) -> Iterator[tuple[Page, LiveServer]]:  # noqa: F811
    srv = LiveServer(args=["--no-record"]).start()  # no --autostart: the loop holds
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        dash = Page(ctx.new_page(), srv.base_url)
        dash.open()
        yield dash, srv
    finally:
        ctx.close()
        srv.stop()


def text(dash: Page, el: str) -> str:
    return str(dash.js(f"() => document.getElementById('{el}').textContent"))


def ring_rmse_since(dash: Page, k0: int, k1: float) -> tuple[float, int]:
    """RMSE of e over the ring's ticks k0 <= k < k1, computed from the ring (not the page's)."""
    e: list[float] = dash.js(
        "([k0, k1]) => { const v = __pam.ring.views(); const out = [];"
        " for (let i = 0; i < v.k.length; i++) if (v.k[i] >= k0 && v.k[i] < k1) out.push(v.e[i]);"
        " return out; }",
        [k0, k1 if math.isfinite(k1) else 1e18],
    )
    return math.sqrt(sum(x * x for x in e) / len(e)) if e else math.nan, len(e)


def test_toolbar_rmse_is_blank_while_stopped_and_covers_the_run_only(
    stopped: tuple[Page, LiveServer],
) -> None:
    dash, srv = stopped
    # hold ticks stream in (the ring fills), but no run: both figures are blank
    dash.wait("() => __pam.ring.length > 100")
    dash.wait("() => __pam.stats.draws > 10")
    assert dash.js("() => __pam.since.n") == 0
    dash.wait(f"() => document.getElementById('m-view-rmse').textContent === '{DASH}'")
    assert text(dash, "m-since-rmse") == DASH and text(dash, "m-view-max") == DASH

    st, body = call("POST", srv.base_url + "/api/start")
    assert st == 200, body
    k0 = int(body["k"])
    dash.wait("(k0) => __pam.state.run.from === k0 && __pam.since.n > 200", k0)
    n, rmse = dash.js("() => [__pam.since.n, __pam.since.rmse]")
    want, n_ring = ring_rmse_since(dash, k0, math.inf)
    assert n <= n_ring  # the ring may hold a frame the accumulator has not been shown yet
    dash.wait("() => document.getElementById('m-since-rmse').textContent !== '–'")
    # compare on the same ticks: the accumulator's n are the first n run ticks in the ring
    first: list[float] = dash.js(
        "([k0, n]) => { const v = __pam.ring.views(); const out = [];"
        " for (let i = 0; i < v.k.length && out.length < n; i++)"
        " if (v.k[i] >= k0) out.push(v.e[i]);"
        " return out; }",
        [k0, n],
    )
    assert len(first) == n
    assert rmse == pytest.approx(math.sqrt(sum(x * x for x in first) / n), rel=1e-9)
    assert math.isfinite(want)

    st, body = call("POST", srv.base_url + "/api/stop")
    assert st == 200, body
    k1 = int(body["k"])
    dash.wait("(k1) => __pam.state.run.to === k1", k1)
    dash.wait("(k1) => __pam.ring.lastK > k1 + 100", k1)  # hold ticks after the stop arrived
    assert dash.js("() => __pam.since.n") == 0  # restarted at the stop: no hold tick counted
    dash.wait(f"() => document.getElementById('m-since-rmse').textContent === '{DASH}'")
    assert dash.problems == []


def test_add_load_on_a_real_rig_says_it_is_a_label_only(browser: Any) -> None:  # noqa: F811
    with real_rig_server(browser) as (ctx, srv, _rig_port):
        dash = Page(ctx.new_page(), srv.base_url)
        dash.open()
        note = dash.page.locator("#load-note")
        dash.wait("() => !document.getElementById('load-note').hidden")
        assert "label only" in note.inner_text()
        dash.page.get_by_label("Load mass (kg)", exact=True).fill("2")
        dash.page.get_by_role("button", name="Add load", exact=True).click()
        dash.wait("() => document.getElementById('load-msg').textContent.includes('label')")
        assert "recorded as a label (real rig)" in text(dash, "load-msg")
        st, body = call("POST", srv.base_url + "/api/load", {"mass_kg": 2.0})
        assert st == 200 and body["changed"] is False and body["simulated"] is False
        assert dash.problems == []


def test_a_simulated_plant_shows_no_label_note(stopped: tuple[Page, LiveServer]) -> None:
    dash, _ = stopped
    dash.page.get_by_label("Load mass (kg)", exact=True).fill("1.5")
    dash.page.get_by_role("button", name="Add load", exact=True).click()
    dash.wait("() => document.getElementById('load-msg').textContent.includes('at k=')")
    assert dash.js("() => document.getElementById('load-note').hidden") is True
    dash.page.get_by_role("button", name="Add load", exact=True).click()  # the same mass again
    dash.wait("() => document.getElementById('load-msg').textContent.includes('nothing changed')")
    assert dash.problems == []
