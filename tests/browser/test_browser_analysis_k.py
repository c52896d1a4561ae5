"""The analysis panel's window is chosen by tick k (issue 23): Chromium against a live twin.

The trace's ``t`` is run time: it starts again at 0 at every Start, while the loop's clock k goes
on. The panel used to search ``t`` for its window ("the last 5 s"), a binary search in a column
that is not sorted once a Start lies in the ring: 2 s after a Start it showed a time axis of
-2.98...62.5 s and ė of ±1729 deg/s, the hold's ticks before the Start included. This test failed
then (the ticks analysed were not the newest ones since the run's start). Now the window is the
newest ``N·Ts`` by k, and no earlier than the start of the run in progress; its time axis is the
charts' clock k·Ts. Checked here against ``/api/samples``: the ticks are exactly the run's first
ones up to the newest, and ė = (e_k - e_{k-1}) / Ts equals the server's samples to 1e-9.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from typing import Any

import pytest
from conftest import LiveServer, wait_until
from test_browser import ARTIFACTS, Page, browser, call, get, serve

__all__ = ["browser"]  # the fixture, imported for pytest

TOL = 1e-9

SNAPSHOT_JS = """() => {
  const a = __pam.analysis.last;
  const c = (x) => Array.from(x, (v) => (Number.isFinite(v) ? v : null));
  return {k: a.k, t: a.t, e: c(a.e), edot: c(a.edot), window_s: a.window_s, clipped: a.clipped,
          k_from: a.k_from, shown: document.getElementById('analysis-frac').textContent};
}"""


@pytest.fixture(scope="module")
def server() -> Iterator[LiveServer]:
    srv = serve()
    yield srv
    srv.stop()


def test_analysis_two_seconds_after_start_is_the_runs_window(
    browser: Any, server: LiveServer
) -> None:
    base = server.base_url
    ts = float(get(base + "/api/status")["model"]["Ts"])
    # A stopped loop for longer than the analysis window: its t goes on counting from the last
    # start, so the ring then holds t values far above the next run's.
    st, body = call("POST", base + "/api/stop")
    assert st == 200, body
    k_stop = int(get(base + "/api/status")["k"])
    assert wait_until(lambda: get(base + "/api/status")["k"] > k_stop + round(7.0 / ts), 60)
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        dash = Page(ctx.new_page(), base)
        dash.open()
        dash.wait("(n) => __pam.ring.length > n", round(7.0 / ts))
        dash.page.click("#btn-analysis")
        st, body = call("POST", base + "/api/start")
        assert st == 200, body
        k_start = int(body["k"])
        # 2 s into the run the view is paused (at once, in the page: a loaded machine may take
        # seconds to answer the test), and the panel analyses the frozen samples' last 5 s.
        n_run = round(2.0 / ts)
        k_end = dash.wait(
            "([k0, n]) => { if (__pam.ring.lastK < k0 + n) return false;"
            " __pam.pause(); return __pam.state.frozen.cols.k.at(-1); }",
            [k_start, n_run],
        ).json_value()
        dash.wait("(k) => { const a = __pam.analysis.last; return a && a.k.at(-1) === k; }", k_end)
        a = dash.js(SNAPSHOT_JS)
        assert k_end - k_start < round(5.0 / ts), "paused too late to test the clipped window"
        k = a["k"]
        assert a["window_s"] == 5
        # the run's ticks only, from its first to the newest, in order
        assert k[0] == k_start, (k[0], k_start)
        assert k == list(range(k_start, k[-1] + 1))
        assert len(k) < round(5.0 / ts)  # the run is younger than the window
        assert a["clipped"] is True and a["k_from"] == k_start
        assert "since the run's start" in a["shown"]
        # the time axis: the charts' clock, increasing, spanning the ticks shown
        t = a["t"]
        assert all(t1 > t0 for t0, t1 in itertools.pairwise(t))
        assert math.isclose(t[-1] - t[0], (k[-1] - k[0]) * ts, rel_tol=1e-9)
        assert math.isclose(t[0], k[0] * ts, rel_tol=1e-12)
        # against the server's samples for the same ticks
        body = get(base + f"/api/samples?last={len(k) + 4000}")
        at = {kk: i for i, kk in enumerate(body["k"])}
        e = [body["e"][at[kk]] for kk in k]
        assert all(abs(x - y) <= TOL for x, y in zip(a["e"], e, strict=True))
        assert a["edot"][0] is None  # no difference across the run's start
        for j in range(1, len(k)):
            want = (e[j] - e[j - 1]) / ts
            assert abs(a["edot"][j] - want) <= TOL * max(1.0, abs(want)), (j, a["edot"][j], want)
        # no jump from the hold into the run: the run's own rates only
        assert max(abs(v) for v in a["edot"][1:]) < 500.0
        dash.page.locator("#analysis").screenshot(
            path=str(ARTIFACTS / "dashboard-analysis-after-start.png")
        )
        assert dash.problems == []
    finally:
        ctx.close()


def test_a_status_poll_in_flight_across_a_start_does_not_move_the_runs_start(
    browser: Any, server: LiveServer
) -> None:
    # On a loaded machine a poll sent before a Start was answered after the Start's event: the
    # page then ended the run at the poll's older k and began it again at the next poll's k, so
    # the analysis window lost the run's first ticks (CI saw k 1918 for a start at 1830).
    base = server.base_url
    st, body = call("POST", base + "/api/stop")
    assert st == 200, body
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        dash = Page(ctx.new_page(), base)
        dash.open()
        dash.wait("() => __pam.state.status && __pam.state.status.running === false")
        before = get(base + "/api/status")  # what a poll sent now would read
        assert before["running"] is False
        held: list[Any] = []
        dash.page.route("**/api/status", held.append)
        for _ in range(300):  # the route's handler runs while Playwright is called
            if held:
                break
            dash.page.wait_for_timeout(100)
        assert held, "no status poll in 30 s"  # a poll now waits in flight
        st, body = call("POST", base + "/api/start")
        assert st == 200, body
        k_start = int(body["k"])
        dash.wait("(k) => __pam.state.run.from === k && __pam.state.run.to === null", k_start)
        for route in held[:1]:  # the old poll's answer arrives after the Start's event
            route.fulfill(json=before)
        dash.page.unroute("**/api/status")
        for route in held[1:]:
            route.continue_()
        dash.wait("(k) => __pam.state.status.running === true && __pam.state.status.k > k", k_start)
        run = dash.js("() => __pam.state.run")
        assert run == {"from": k_start, "to": None}
        assert dash.problems == []
    finally:
        ctx.close()
